"""The referee as a node of a HIL or live race: it judges the drones' published state estimates at a fixed
rate with :class:`groundstation.referee.Referee` (rules R1-R8, positions and velocities only) and announces
roles (``race/referee/roles``, every tick) and events (``race/referee/events``) over Zenoh.

It runs on its own Zenoh session in a thread of the groundstation process; the race clock is the monotonic
clock from ``race_t0_ns``, and the ticks lie on its ``1 / rate_hz`` grid. A tick is judged on the drones'
estimates around it (their stamps, not their arrival): interpolated between the two either side, or extrapolated
at constant velocity from the newest if no newer one has arrived and it is at most ``max_state_age_s`` old; a
tick with a drone's estimates further apart than that is not judged (counted in :meth:`timing`). A judging
thread that wakes late judges every tick it missed, in order. Before, a starved groundstation judged whatever
state it held at the time it woke: states 0.25-1.6 s old, extrapolated off the track (verdicts R4 and R5 that no
drone had earned), and ticks up to 1.8 s apart (a gate checked on the chord between them). A judging thread
more than ``max_lag_s`` behind ends the race: its roles would reach the planners too late to race on.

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

import bisect
import sys
import threading
import time
from collections import deque

import numpy as np

from groundstation.outputs import percentiles_ms
from groundstation.referee import Referee
from onboard import protocol as P
from planners.rules import Rules
from planners.track import Track

#: estimates kept per drone (2.56 s at 100 Hz): a stall of the judging thread up to that long is judged afterwards
_HISTORY = 256


def _stamp(estimate: P.StateEstimate) -> int:
    return estimate.stamp_ns


class RefereeNode:
    def __init__(self, session, track: Track, rules: Rules, drones: list[str], attacker0: int,
                 start_progress, rate_hz: float = 100.0, on_sample=None, no_plan_timeout_s: float | None = None,
                 max_state_age_s: float | None = None, max_lag_s: float | None = None):
        self.session = session
        self.on_sample = on_sample
        self.drones = drones
        self.n = len(drones)
        self.referee = Referee(track, rules, attacker0, self.n, start_progress)
        self.period_ns = int(1e9 / rate_hz)
        self._lock = threading.Lock()
        # each drone's recent estimates in stamp order: the ticks are judged on them, also after a stall
        self._history: dict[str, deque[P.StateEstimate]] = {d: deque(maxlen=_HISTORY) for d in drones}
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
        self.state_age_ns: list[int] = []   # per judged tick: how far from it the estimates it was judged on lie
        self.lag_ns: list[int] = []         # per judged tick: how long after the tick it was judged
        self.max_state_age_ns = None if max_state_age_s is None else round(max_state_age_s * 1e9)
        self.stale_ticks = 0                # ticks not judged: no estimate of a drone within max_state_age_s
        self.max_lag_ns = None if max_lag_s is None else round(max_lag_s * 1e9)
        self.finished_at_ns: int | None = None

    def _on_state(self, drone: str):
        def callback(sample) -> None:
            msg = self._dec(sample.payload.to_bytes())
            if msg is not None:
                with self._lock:
                    history = self._history[drone]
                    if history and msg.stamp_ns <= history[-1].stamp_ns:
                        return      # older than what this drone already said (reordered, or replayed): dropped
                    history.append(msg)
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
        next_wake = tick = self.race_t0_ns     # tick: the next tick to judge, on the race clock's 1 / rate grid
        while not self._stop.is_set():
            now = time.monotonic_ns()
            if now < next_wake:
                time.sleep((next_wake - now) * 1e-9)
                continue
            next_wake += self.period_ns
            if next_wake < now:
                next_wake = now + self.period_ns
            samples = []
            with self._lock:
                # every tick up to now, in order: after a stall (this process starved) the ticks it missed are
                # judged late on the estimates the drones published around them, not skipped or extrapolated
                while tick <= now and not self.referee.finished:
                    at = self._states_at(tick)
                    if at == "wait":
                        break
                    if self.max_lag_ns is not None and now - tick > self.max_lag_ns:
                        # roles announced this late misinform the planners (the attacker avoids collisions): no race
                        behind = (now - tick) * 1e-9
                        self.referee.finish((tick - self.race_t0_ns) * 1e-9, f"the referee fell {behind:.2f} s behind "
                                            "the race (this computer starved the groundstation)")
                        self._publish_event(self.referee.events[-1])
                        break
                    if at == "stale":
                        self.stale_ticks += 1
                    else:
                        samples.append(self._judge(tick, now, *at))
                    tick += self.period_ns
                if self.referee.finished and self.state is P.RaceState.RUNNING:
                    self.state = P.RaceState.FINISHED
                    self.finished_at_ns = now
            self._publish_roles(now)
            for sample in samples:
                if self.on_sample is None:
                    break
                t, p, v, a, events = sample
                try:
                    self.on_sample(t, p, v, a, self.referee, events)
                except Exception as exc:  # a failing hook (e.g. a full disk) must not stop the judging
                    print(f"referee node: on_sample failed, disabled: {exc!r}", file=sys.stderr)
                    self.on_sample = None

    def _states_at(self, tick: int):
        """Every drone's position, velocity and acceleration (each (n, 3)) at ``tick`` (ns) and how far (ns) the
        estimates they come from lie before it: interpolated between the two estimates around the tick, or
        extrapolated at constant velocity from the newest one if none is newer yet. ``"wait"``: a drone's newest
        estimate is older than ``max_state_age_s``, or it has none yet (a newer one may be on its way);
        ``"stale"``: the estimates around the tick are further apart than that (a drone went silent), or the tick
        is older than every estimate kept. Without ``max_state_age_s`` any gap is bridged."""
        limit = self.max_state_age_ns
        p, v, a, age = [], [], [], 0
        for d in self.drones:
            history = self._history[d]
            if not history:
                return "wait"                              # its first estimate may be on its way
            k = bisect.bisect_right(history, tick, key=_stamp) - 1   # the newest estimate at or before the tick
            if k < 0:
                return "stale"
            before = history[k]
            gap = tick - before.stamp_ns
            if k == len(history) - 1:
                if limit is not None and gap > limit:
                    return "wait"
                p.append(before.p + before.v * (gap * 1e-9))
                v.append(before.v)
                a.append(before.a)
            else:
                after = history[k + 1]
                span = after.stamp_ns - before.stamp_ns
                if limit is not None and span > limit:
                    return "stale"
                w = gap / span
                p.append((1 - w) * before.p + w * after.p)
                v.append((1 - w) * before.v + w * after.v)
                a.append((1 - w) * before.a + w * after.a)
            age = max(age, gap)
        return np.array(p), np.array(v), np.array(a), age

    def _judge(self, tick: int, now: int, p: np.ndarray, v: np.ndarray, a: np.ndarray, age: int):
        """Judge the tick at ``tick`` (ns, race clock) at ``now``; ``(t, p, v, a, events)`` of it."""
        t = (tick - self.race_t0_ns) * 1e-9
        self.state_age_ns.append(age)
        self.lag_ns.append(now - tick)
        events = self.referee.update(t, p, v)
        if self.no_plan_timeout_ns is not None:
            for i, d in enumerate(self.drones):
                end = self.plan_end_ns[d]
                if end is not None and tick - end >= self.no_plan_timeout_ns:
                    events += self.referee.no_valid_plan(
                        t, i, f"{d}: no valid plan for {(tick - end) * 1e-9:.2f} s (its last reference ran out)")
        for event in events:
            self._publish_event(event)
        self.log_t.append(t)
        self.log_p.append(p)
        self.log_v.append(v)
        self.log_a.append(a)
        self.log_progress.append(self.referee.progress.copy())
        self.log_attacker.append(self.referee.attacker)
        return t, p, v, a, events

    def timing(self) -> dict:
        """How the judging kept time (ms, p50/p90/p99/max): the interval between judged ticks (``1000 /
        rate_hz`` but where ticks went unjudged), how long after its time each tick was judged (far more than a
        tick: this process was starved), how far before each tick the estimates it was judged on lie (the drones
        publish at 100 Hz: under 10 ms but for transport), and the ticks not judged (``stale_ticks``)."""
        return {"tick_interval_ms": percentiles_ms(np.diff(self.log_t)),
                "lag_ms": percentiles_ms(np.asarray(self.lag_ns) * 1e-9),
                "state_age_ms": percentiles_ms(np.asarray(self.state_age_ns) * 1e-9),
                "stale_ticks": self.stale_ticks}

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
