"""The referee as a node of a HIL or live race: it judges the drones' published state estimates at a fixed
rate with :class:`groundstation.referee.Referee` (rules R1-R8, positions and velocities only) and announces
roles (``race/referee/roles``, every tick) and events (``race/referee/events``) over Zenoh.

It runs on its own Zenoh session in a thread of the groundstation process; the race clock is the monotonic
clock from ``race_t0_ns``. Each drone's last estimate is extrapolated at constant velocity to the tick time.

Rule NP, as in the fast world (:func:`groundstation.race.run_race`): the node also listens to every drone's
``race/<drone>/reference``; once a drone has flown a planner reference, a drone whose latest reference ran out
(its ``t_end_ns``, on the race clock the planners stamp with) ``no_plan_timeout_s`` ago loses the race — a
planner that hangs or dies leaves its drone hovering on the onboard safety, and the race ends with the verdict
"no valid plan". References published before the race started (``t0_ns`` before ``race_t0_ns``: the
groundstation's transfers to the start) do not count.

``on_sample(t, p, v, a, referee, events)`` (optional, e.g. a race recorder's ``sample``) sees every judged tick,
in the judging thread, after the lock is released and the tick's roles are published: a slow hook delays the
next tick, never the state callbacks or this tick's roles.
"""

from __future__ import annotations

import sys
import threading
import time

import numpy as np

from groundstation.referee import Referee
from onboard import protocol as P
from planners.rules import Rules
from planners.track import Track


class RefereeNode:
    def __init__(self, session, track: Track, rules: Rules, drones: list[str], attacker0: int,
                 start_progress, rate_hz: float = 100.0, on_sample=None, no_plan_timeout_s: float | None = None):
        self.session = session
        self.on_sample = on_sample
        self.drones = drones
        self.n = len(drones)
        self.referee = Referee(track, rules, attacker0, self.n, start_progress)
        self.period_ns = int(1e9 / rate_hz)
        self._lock = threading.Lock()
        self.states: dict[str, P.StateEstimate | None] = dict.fromkeys(drones)
        self._dec = P.Decoder(P.StateEstimate)
        self._subs = [session.declare_subscriber(P.state_key(d), self._on_state(d)) for d in drones]
        self.no_plan_timeout_ns = None if no_plan_timeout_s is None else round(no_plan_timeout_s * 1e9)
        self.plan_end_ns: dict[str, int | None] = dict.fromkeys(drones)   # race clock; None: no plan yet
        self._ref_dec = P.Decoder(P.Reference)
        if self.no_plan_timeout_ns is not None:
            self._subs += [session.declare_subscriber(P.reference_key(d), self._on_reference(d)) for d in drones]
        self._roles = P.fast_publisher(session, P.ROLES_KEY)
        self._events = P.reliable_publisher(session, P.EVENTS_KEY)
        self._seq = 0
        self.race_t0_ns = 0
        self.state = P.RaceState.WAITING
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.log_t: list[float] = []
        self.log_p: list[np.ndarray] = []
        self.log_v: list[np.ndarray] = []
        self.log_a: list[np.ndarray] = []
        self.log_progress: list[np.ndarray] = []
        self.log_attacker: list[int] = []
        self.finished_at_ns: int | None = None

    def _on_state(self, drone: str):
        def callback(sample) -> None:
            msg = self._dec(sample.payload.to_bytes())
            if msg is not None:
                with self._lock:
                    self.states[drone] = msg
        return callback

    def _on_reference(self, drone: str):
        def callback(sample) -> None:
            ref = self._ref_dec(sample.payload.to_bytes())
            if ref is None or self.state is P.RaceState.WAITING or ref.t0_ns < self.race_t0_ns:
                return
            with self._lock:
                end = self.plan_end_ns[drone]
                self.plan_end_ns[drone] = ref.t_end_ns if end is None else max(end, ref.t_end_ns)
        return callback

    def planner_lost(self, player: int) -> None:
        """``player``'s planner process died: its latest reference is its last. If it never published one, it
        ran out now (rule NP then ends the race ``no_plan_timeout_s`` later)."""
        with self._lock:
            d = self.drones[player]
            if self.plan_end_ns[d] is None:
                self.plan_end_ns[d] = time.monotonic_ns()

    def start(self) -> None:
        """Start the race clock now and judge in a background thread."""
        self.race_t0_ns = time.monotonic_ns()
        self.state = P.RaceState.RUNNING
        self._thread = threading.Thread(target=self._loop, name="referee", daemon=True)
        self._thread.start()

    def finish(self, reason: str) -> None:
        """End the race from outside (a crash, a drone leaving the race, a timeout)."""
        with self._lock:
            t = (time.monotonic_ns() - self.race_t0_ns) * 1e-9
            if not self.referee.finished:
                self.referee.finish(t, reason)
                self._publish_event(self.referee.events[-1])

    @property
    def finished(self) -> bool:
        return self.referee.finished

    def _loop(self) -> None:
        next_tick = self.race_t0_ns
        while not self._stop.is_set():
            now = time.monotonic_ns()
            if now < next_tick:
                time.sleep((next_tick - now) * 1e-9)
                continue
            next_tick += self.period_ns
            if next_tick < now:
                next_tick = now + self.period_ns
            sample = None
            with self._lock:
                states = [self.states[d] for d in self.drones]
                if any(s is None for s in states):
                    continue
                if not self.referee.finished:
                    sample = self._judge(now, states)
                elif self.state is P.RaceState.RUNNING:
                    self.state = P.RaceState.FINISHED
                    self.finished_at_ns = now
            self._publish_roles(now)
            if sample is not None and self.on_sample is not None:
                t, p, v, a, events = sample
                try:
                    self.on_sample(t, p, v, a, self.referee, events)
                except Exception as exc:  # a failing hook (e.g. a full disk) must not stop the judging
                    print(f"referee node: on_sample failed, disabled: {exc!r}", file=sys.stderr)
                    self.on_sample = None

    def _judge(self, now: int, states: list[P.StateEstimate]):
        """Judge one tick; ``(t, p, v, a, events)`` of it."""
        t = (now - self.race_t0_ns) * 1e-9
        p = np.array([s.p + s.v * ((now - s.stamp_ns) * 1e-9) for s in states])
        v = np.array([s.v for s in states])
        a = np.array([s.a for s in states])
        events = self.referee.update(t, p, v)
        if self.no_plan_timeout_ns is not None:
            for i, d in enumerate(self.drones):
                end = self.plan_end_ns[d]
                if end is not None and now - end >= self.no_plan_timeout_ns:
                    events += self.referee.no_valid_plan(
                        t, i, f"{d}: no valid plan for {(now - end) * 1e-9:.2f} s (its last reference ran out)")
        for event in events:
            self._publish_event(event)
        self.log_t.append(t)
        self.log_p.append(p)
        self.log_v.append(v)
        self.log_a.append(a)
        self.log_progress.append(self.referee.progress.copy())
        self.log_attacker.append(self.referee.attacker)
        return t, p, v, a, events

    def _publish_event(self, event) -> None:
        self._seq += 1
        kind = event.kind if event.kind in P.RACE_EVENT_KINDS else "finish"
        self._events.put(P.RaceEventMsg(time.monotonic_ns(), event.t, kind, event.player, event.detail,
                                        self._seq).encode())

    def _publish_roles(self, now: int) -> None:
        ref = self.referee
        attacker = ref.attacker if self.n == 2 else P.NO_PLAYER
        laps = tuple(min(ref.laps_completed(i), 255) for i in range(self.n))
        self._seq += 1
        self._roles.put(P.Roles(now, attacker, self.state, self.race_t0_ns, tuple(map(float, ref.progress)), laps,
                                self._seq).encode())

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        for sub in self._subs:
            sub.undeclare()
