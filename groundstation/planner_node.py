"""A planner as its own process in a HIL or live race: true asynchrony, each publishes when it is done.

It observes both drones' latest state estimates (``race/<drone>/state``) and the referee's roles
(``race/referee/roles``), plans from the ego's estimate at its stamp (the opponent's extrapolated to that
instant at constant velocity; progress by projection on the track, seeded with the start progress), and
publishes the plan as a timed trajectory on ``race/<ego>/reference``, stamped on the drone's own clock: the
drone samples it at its own time, so a slow solve flies a stale plan, as in the paper's asynchronous mode.
It plans again as soon as it is done, but not more often than the replanning period. It runs while the
referee says RUNNING and exits on FINISHED or SIGINT, writing its solve times (``--metrics``).

    python -m groundstation.planner_node --planner mpc_cvel --drones d0 d1 --index 0 --track lemniscate ...
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import sys
import threading
import time
from collections import Counter

import numpy as np


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="planner_node", description="One planner of a HIL/live race.")
    parser.add_argument("--planner", required=True)
    parser.add_argument("--drones", nargs="+", required=True, help="drone of player 0 (and of player 1)")
    parser.add_argument("--index", type=int, required=True, help="the player this planner flies")
    parser.add_argument("--track", default="lemniscate")
    parser.add_argument("--speed", default="high")
    parser.add_argument("--laps", type=int, default=None)
    parser.add_argument("--planner-config", default=None)
    parser.add_argument("--progress", nargs="+", type=float, required=True, help="start progress per player, m")
    parser.add_argument("--zenoh-listen", action="append", default=[])
    parser.add_argument("--zenoh-connect", action="append", default=[])
    parser.add_argument("--zenoh-config", default=None, help="Zenoh config file (default configs/zenoh/peer.json5)")
    parser.add_argument("--metrics", default=None)
    parser.add_argument("--nice", type=int, default=0, help="scheduling niceness increment (negative: higher "
                        "priority; needs the privilege, else ignored with a warning)")
    return parser


def reference_of(plan, race_t0_ns: int, stamp_ns: int, seq: int):
    """The timed trajectory a drone flies for ``plan`` (its knots on the race clock from ``race_t0_ns``): only the
    part the planner vouches for (``Plan.checked_s``): past its end a drone whose planner stalls hovers and then
    lands (the onboard's lost-reference rule) instead of flying on into an unchecked plan."""
    from onboard import protocol as P

    knots = plan.horizon + 1
    if plan.checked_s is not None:
        knots = min(knots, max(2, int(np.ceil(plan.checked_s / plan.dt - 1e-9)) + 1))
    return P.Reference(race_t0_ns + round(plan.t0 * 1e9), plan.dt, plan.states[:knots, 0:3],
                       plan.states[:knots, 3:6], plan.states[:knots, 6:9], plan.inputs[:knots - 1, 0:3], 0.0,
                       P.ReferenceFlag(0), stamp_ns, seq)


class PlannerNode:
    def __init__(self, args, session):
        from dataclasses import replace

        from onboard import protocol as P
        from planners.planner_config import load_planner_config
        from planners.registry import PlannerContext, make_planner
        from planners.rules import load_rules
        from planners.track import load_track

        self.P = P
        self.drones = [P.check_name(d) for d in args.drones]
        self.index = args.index
        self.ego = self.drones[args.index]
        self.track = load_track(args.track)
        rules = load_rules(args.speed)
        if args.laps is not None:
            rules = replace(rules, laps=args.laps)
        self.config = load_planner_config(args.planner_config)
        self.planner = make_planner(args.planner, PlannerContext(self.track, rules, self.config, timed=True))
        self.period_s = self.config.model.replan_period_s
        self.progress = list(args.progress)
        self.session = session
        self.stop = threading.Event()
        self._stop_requested = False   # set by request_stop (a signal handler): no lock
        self._lock = threading.Lock()
        self.states: dict[str, object] = dict.fromkeys(self.drones)
        self.roles = None
        self._dec_state = P.Decoder(P.StateEstimate)
        self._dec_roles = P.Decoder(P.Roles)
        self._subs = [session.declare_subscriber(P.state_key(d), self._on_state(d)) for d in self.drones]
        self._subs.append(session.declare_subscriber(P.ROLES_KEY, self._on_roles))
        self._pub = P.reliable_publisher(session, P.reference_key(self.ego))
        self._restamp = P.restamp
        self.solve_times: list[float] = []
        self.cpu_times: list[float] = []
        self.iterations: list[int] = []
        self.statuses: Counter = Counter()
        self.messages: Counter = Counter()
        self.published = 0
        self.guarded = 0
        self.projected = 0
        self._seq = 0
        self._warm_up()
        self._token = session.liveliness().declare_token(P.alive_key(f"{self.ego}-planner"))

    def _on_state(self, drone: str):
        def callback(sample) -> None:
            msg = self._dec_state(sample.payload.to_bytes())
            if msg is not None:
                with self._lock:
                    self.states[drone] = msg
        return callback

    def _on_roles(self, sample) -> None:
        msg = self._dec_roles(sample.payload.to_bytes())
        if msg is not None:
            with self._lock:
                self.roles = msg
            if msg.state is self.P.RaceState.FINISHED:
                self.stop.set()

    def _warm_up(self) -> None:
        """One solve from the start grid (both drones hovering at their start positions) before announcing
        readiness: it loads compiled code and caches, and its plan stays as the first race solve's warm start.
        (Reset, the MPCs' first race solve started cold: 70-170 ms of wall time in HIL here against 1-10 ms for
        ``lmpg``, so the MPC's drone left the grid that much later, and the attacker ran into it.)"""
        from planners.plan import Observation, PlayerState

        players = tuple(PlayerState(self.track.position(s), np.zeros(3), np.zeros(3), s) for s in self.progress)
        self.planner.plan(Observation(0.0, self.index, players, 0))

    def run(self) -> None:
        from planners.plan import Observation, PlanStatus, PlayerState

        P = self.P
        last_obs_ns = 0
        racing = False
        while not self._stopping:
            with self._lock:
                roles = self.roles
                states = [self.states[d] for d in self.drones]
            if roles is None or roles.state is not P.RaceState.RUNNING or any(s is None for s in states):
                time.sleep(0.002)
                continue
            if not racing:
                racing = True
                print(f"planner_node: {self.ego} racing", file=sys.stderr, flush=True)
            ego = states[self.index]
            if ego.stamp_ns <= last_obs_ns:
                time.sleep(0.001)
                continue
            wall0 = time.monotonic()
            t_ns = ego.stamp_ns
            players = []
            for i, s in enumerate(states):
                lag = (t_ns - s.stamp_ns) * 1e-9
                p = s.p + s.v * lag
                self.progress[i] = self.track.project(p, self.progress[i])
                players.append(PlayerState(p, s.v.copy(), s.a.copy(), self.progress[i]))
            attacker = roles.attacker if roles.attacker != P.NO_PLAYER else 0
            obs = Observation((t_ns - roles.race_t0_ns) * 1e-9, self.index, tuple(players), attacker)
            cpu0, w0 = time.thread_time(), time.perf_counter()
            plan = self.planner.plan(obs)
            self.solve_times.append(time.perf_counter() - w0)
            self.cpu_times.append(time.thread_time() - cpu0)
            self.iterations.append(plan.iterations)
            self.statuses[plan.status.value] += 1
            self.guarded += bool(plan.extras.get("guarded", False))
            self.projected += plan.extras.get("repair") == "projection"
            if plan.message and not plan.status.has_new_plan:
                self.messages[plan.message] += 1
            if plan.status is not PlanStatus.FAILED and not self._stopping:
                self._publish(plan, roles.race_t0_ns)
            last_obs_ns = t_ns
            rest = self.period_s - (time.monotonic() - wall0)
            if rest > 0:
                self.stop.wait(rest)

    def _publish(self, plan, race_t0_ns: int) -> None:
        self._seq += 1
        # stamped at its publication, after the encoding (the reference's latency is then the transport's)
        self._pub.put(self._restamp(reference_of(plan, race_t0_ns, 0, self._seq).encode(), time.monotonic_ns()))
        self.published += 1

    def metrics(self) -> dict:
        return {"planner": self.planner.name, "drone": self.ego, "solve_times_s": self.solve_times,
                "cpu_times_s": self.cpu_times, "iterations": self.iterations, "statuses": dict(self.statuses),
                "messages": dict(self.messages), "published": self.published, "guarded": self.guarded,
                "projected": self.projected}

    @property
    def _stopping(self) -> bool:
        """The race finished (``stop``, set by the roles callback) or a signal asked to stop."""
        return self.stop.is_set() or self._stop_requested

    def request_stop(self) -> None:
        """End ``run`` from a signal handler: a plain flag, seen within one replanning period. (``stop.set()``
        there takes the Event's lock, which the main thread may hold in ``stop.wait``, or a first signal's handler
        when a second one runs nested: a planner whose groundstation was killed hung like that.)"""
        self._stop_requested = True

    def close(self) -> None:
        self._token.undeclare()
        for sub in self._subs:
            sub.undeclare()


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(var, "1")
    from onboard import protocol as P

    if args.nice:
        try:
            os.nice(args.nice)
        except PermissionError as exc:
            print(f"planner_node: warning: niceness {args.nice} refused ({exc})", file=sys.stderr)
    if not 0 <= args.index < len(args.drones) or len(args.progress) != len(args.drones):
        print("planner_node: error: --index must name one of --drones, one --progress per drone", file=sys.stderr)
        return 2
    session = P.open_session(args.zenoh_listen, args.zenoh_connect, args.zenoh_config)
    try:
        node = PlannerNode(args, session)
    except (KeyError, ValueError, FileNotFoundError) as exc:
        print(f"planner_node: error: {exc}", file=sys.stderr)
        session.close()
        return 2

    def on_signal(signum, frame):
        node.request_stop()

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    try:
        node.run()
    finally:
        if args.metrics:
            with open(args.metrics, "w") as fh:
                json.dump(node.metrics(), fh)
        node.close()
        session.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
