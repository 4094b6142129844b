"""The HIL emulator: every drone's rigid body, flight controller and the mocap system, in one process on the
wall clock (``time.monotonic_ns``, shared by every process of a race on one machine).

One loop, paced by the IMU period: it sleeps in ``select`` on the flight controllers' MAVLink sockets; at each
IMU tick it lets each flight controller send its sensor messages, publishes the ground truth, and then
integrates the physics in ``physics_dt_s`` steps one IMU period ahead with the commands received so far (they
act from the next tick on, as a flight controller's motor update does). The mocap cameras run on their own
clock, ``phase_s`` after the IMU's samples: a frame's pose is the body's at the frame's instant (interpolated
between the two physics steps around it), published over Zenoh ``latency_s`` after that instant. When the machine
stalls the loop it catches up (at most ``max_catch_up_steps`` steps at once, then it slips the clock and counts
the slip), at ``catch_up_priority``: above the onboard loops, whose control steps on each caught-up tick's IMU frame
would otherwise preempt the catch-up all along (the world it stands for never falls behind).

    sim_hil run --drone d0:0,0,0:14550:14551 --drone d1:1,0,0:14552:14553 --zenoh-listen tcp/127.0.0.1:7447
"""

from __future__ import annotations

import heapq
import json
import os
import select
import signal
import sys
import time
from collections import deque
from dataclasses import dataclass

import numpy as np

from onboard import protocol as P
from onboard.cli import set_realtime
from onboard.settings import VehicleModel
from sim_hil.flight_controller import FlightControllerEmulator
from sim_hil.hil_config import EmulatorConfig
from sim_hil.quadrotor import Quadrotor


def _pct(values_ns) -> dict:
    if len(values_ns) == 0:
        return {"n": 0}
    a = np.asarray(values_ns, dtype=float) * 1e-6
    p50, p90, p99 = np.percentile(a, [50, 90, 99])
    return {"n": int(a.size), "p50": round(float(p50), 4), "p90": round(float(p90), 4),
            "p99": round(float(p99), 4), "max": round(float(a.max()), 4)}


@dataclass(frozen=True)
class DroneSpec:
    """One emulated drone: its name, where it stands (m, rad) and its MAVLink ports (FC side, companion side)."""

    name: str
    position: tuple[float, float, float]
    yaw: float
    fc_port: int
    companion_port: int

    @classmethod
    def parse(cls, text: str) -> DroneSpec:
        """``NAME:X,Y,Z[,YAW]:FC_PORT:COMPANION_PORT``."""
        parts = text.split(":")
        if len(parts) != 4:
            raise ValueError(f"--drone {text!r}: expected NAME:X,Y,Z[,YAW]:FC_PORT:COMPANION_PORT")
        try:
            xyz = [float(x) for x in parts[1].split(",")]
            fc, comp = int(parts[2]), int(parts[3])
        except ValueError:
            raise ValueError(f"--drone {text!r}: position must be numbers and ports integers") from None
        if len(xyz) not in (3, 4):
            raise ValueError(f"--drone {text!r}: position is X,Y,Z or X,Y,Z,YAW")
        if not (1024 <= fc <= 65535 and 1024 <= comp <= 65535) or fc == comp:
            raise ValueError(f"--drone {text!r}: ports must be two different numbers in 1024..65535")
        return cls(P.check_name(parts[0]), (xyz[0], xyz[1], xyz[2]), xyz[3] if len(xyz) == 4 else 0.0, fc, comp)


class _Drone:
    def __init__(self, spec: DroneSpec, cfg: EmulatorConfig, vehicle: VehicleModel, rng: np.random.Generator,
                 session, on_event):
        self.spec = spec
        self.quad = Quadrotor(vehicle, np.array(spec.position), spec.yaw, cfg.ground_z_m, cfg.crash_speed_mps)
        self.fc = FlightControllerEmulator(spec.name, self.quad, vehicle, cfg.flight_controller, cfg.imu,
                                           spec.fc_port, spec.companion_port, rng, on_event)
        self.pose_pub = P.fast_publisher(session, P.mocap_pose_key(spec.name))
        self.truth_pub = P.fast_publisher(session, P.sim_truth_key(spec.name))
        self.outage_ns = (0, 0)     # mocap outage: frames captured in [from, until) are lost
        self.pose_seq = 0
        self.truth_seq = 0


class Emulator:
    def __init__(self, cfg: EmulatorConfig, vehicle: VehicleModel, specs: list[DroneSpec], session, seed: int = 0):
        if not specs:
            raise ValueError("the emulator needs at least one --drone")
        if len({s.name for s in specs}) != len(specs):
            raise ValueError("drone names must be unique")
        self.cfg = cfg
        self.session = session
        self.rng = np.random.default_rng(seed)
        self._event_pubs = {s.name: P.reliable_publisher(session, P.sim_event_key(s.name)) for s in specs}
        self._event_seq = 0
        self.events: list[dict] = []
        self.drones = [_Drone(s, cfg, vehicle, self.rng, session, self._event) for s in specs]
        self._fault = P.Decoder(P.SimFault)
        self._subs = [session.declare_subscriber(P.sim_fault_key(d.spec.name), self._fault_callback(d))
                      for d in self.drones]
        self._pending: list[tuple[int, int, _Drone, int, bytes]] = []  # (publish at, tie, drone, capture, payload)
        self._period_ns = round(1e9 / cfg.imu.rate_hz)
        self._frame_period_ns = round(1e9 / cfg.mocap.rate_hz)
        self._next_frame_ns = 0      # the mocap clock's next frame (set when the loop starts)
        self._tie = 0
        self._stop_requested = False   # set by request_stop (a signal handler: a plain flag, no lock)
        self.lateness_ns: list[int] = []
        self.pose_delay_ns: deque = deque(maxlen=200_000)    # a pose's put: how late after capture + latency
        self.slips = 0
        self.ticks = 0
        self.boosts = 0             # catch-ups run at catch_up_priority
        self._can_boost = cfg.catch_up_priority > 0

    def _fault_callback(self, drone: _Drone):
        def callback(sample) -> None:
            msg = self._fault(sample.payload.to_bytes())
            if msg is None:
                return
            now = time.monotonic_ns()
            until = now + int(msg.duration_s * 1e9)
            if msg.kind is P.FaultKind.MOCAP_OUTAGE:
                drone.outage_ns = (now, until)
            elif msg.kind is P.FaultKind.MAVLINK_DOWNLINK:
                drone.fc.downlink_lost_until_ns = until
            elif msg.kind is P.FaultKind.MAVLINK_UPLINK:
                drone.fc.uplink_lost_until_ns = until
        return callback

    def _event(self, name: str, kind: P.SimEventKind, value: float, detail: str, stamp_ns: int) -> None:
        self._event_seq += 1
        self.events.append({"drone": name, "kind": kind.name.lower(), "value": round(float(value), 4),
                            "stamp_ns": int(stamp_ns)})
        self._event_pubs[name].put(P.SimEvent(stamp_ns, kind, value, detail, self._event_seq).encode())

    # ------------------------------------------------------------------------------------------- loop
    def run(self) -> None:
        cfg = self.cfg
        period = self._period_ns
        truth_period = round(1e9 / cfg.truth_rate_hz)
        dt, sub = cfg.physics_dt_s, cfg.substeps
        max_ticks = max(1, cfg.max_catch_up_steps // sub)
        socks = {d.fc.fileno(): d for d in self.drones}
        start = time.monotonic_ns()
        next_tick = start + period
        self._next_frame_ns = next_tick + round(cfg.mocap.phase_s * 1e9)
        next_truth = next_tick
        self._integrate(dt, sub, start, start)  # the bodies are integrated one IMU period ahead: to next_tick
        while not self._stop_requested:
            now = time.monotonic_ns()
            deadline = next_tick if not self._pending else min(next_tick, self._pending[0][0])
            if deadline > now:
                ready, _, _ = select.select(list(socks), [], [], (deadline - now) * 1e-9)
                now = time.monotonic_ns()
                for fd in ready:
                    socks[fd].fc.receive(now)
            else:
                # Behind (catching up after a stall): read what the companions sent all the same. A flight
                # controller reads its link continuously; one that judged its watchdog without reading would
                # cut the motors of a drone whose commands are waiting in its socket, if catching up took longer
                # than the watchdog's timeout (seen: both drones cut together on a loaded CI machine).
                for d in self.drones:
                    d.fc.receive(now)
            # Poses first: a frame due at a tick goes out before the flight controllers encode their sensor
            # messages, as a mocap system does not wait for the IMU.
            self._publish_due(now)
            if now < next_tick:
                continue
            behind = (now - next_tick) // period + 1
            if behind > max_ticks:
                self.slips += 1
                next_tick += (behind - max_ticks) * period
                next_truth = max(next_truth, next_tick)
                if self._next_frame_ns <= next_tick:  # the frames of the lost time are lost
                    skipped = (next_tick - self._next_frame_ns) // self._frame_period_ns + 1
                    self._next_frame_ns += skipped * self._frame_period_ns
            # more than a period behind: catch up above the onboard loops, whose wake-ups on each caught-up
            # tick's IMU frame would otherwise preempt every tick of it (the world must not fall behind)
            boosted = self._boost() if now - next_tick >= period else None
            while next_tick <= now:
                # Commands that arrive during a period act from the next tick on: causal, as a flight
                # controller's motor update, where integrating up to the tick afterwards applied them early.
                for d in self.drones:
                    d.fc.tick(next_tick, now)
                if next_tick >= next_truth:
                    next_truth += truth_period
                    for d in self.drones:
                        self._publish_truth(d, next_tick)
                self.lateness_ns.append(now - next_tick)
                self.ticks += 1
                self._integrate(dt, sub, now, next_tick)
                next_tick += period
            if boosted is not None:
                os.sched_setscheduler(0, *boosted)
            if len(self.lateness_ns) > 200_000:
                del self.lateness_ns[:100_000]

    def _boost(self) -> tuple | None:
        """The loop's thread at ``catch_up_priority``; its scheduling before (to restore), or None where there is
        no boost: none configured, or a loop that does not run real-time (configured off, refused, or in a test's
        thread) and so has nothing to be above."""
        if not self._can_boost:
            return None
        before = (os.sched_getscheduler(0), os.sched_getparam(0))
        if before[0] != os.SCHED_FIFO:
            self._can_boost = False
            return None
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(self.cfg.catch_up_priority))
        except OSError:
            self._can_boost = False
            return None
        self.boosts += 1
        return before

    def _integrate(self, dt: float, substeps: int, now: int, t_from: int) -> None:
        """Every body one IMU period further, from ``t_from`` (ns; ``substeps`` physics steps of ``dt``) with the
        commands held now; the mocap frames of that period are captured on the way."""
        period = self._period_ns
        for j in range(substeps):
            t0, t1 = t_from + j * period // substeps, t_from + (j + 1) * period // substeps
            before = [(d.quad.p.copy(), d.quad.quaternion) for d in self.drones] \
                if self._next_frame_ns <= t1 else None
            for d in self.drones:
                report = d.quad.step(dt)
                if report.touchdown_speed is not None:
                    self._touchdown(d, report.touchdown_speed, report.crashed, now)
            while self._next_frame_ns <= t1:
                w = (self._next_frame_ns - t0) / (t1 - t0)
                for d, (p0, q0) in zip(self.drones, before, strict=True):
                    self._capture(d, self._next_frame_ns, p0, q0, w)
                self._next_frame_ns += self._frame_period_ns

    def _touchdown(self, d: _Drone, speed: float, crashed: bool, now: int) -> None:
        if crashed:
            d.fc.report_crash(speed)
            self._event(d.spec.name, P.SimEventKind.CRASH, speed,
                        f"touchdown at {speed:.2f} m/s (crash above {self.cfg.crash_speed_mps} m/s)", now)
        else:
            self._event(d.spec.name, P.SimEventKind.TOUCHDOWN, speed, f"touchdown at {speed:.2f} m/s", now)

    def _publish_due(self, now: int) -> None:
        """Publish the queued poses due by ``now``; a frame captured during its drone's outage is lost."""
        while self._pending and self._pending[0][0] <= now:
            due, _, drone, captured, payload = heapq.heappop(self._pending)
            lost_from, lost_until = drone.outage_ns
            if lost_from <= captured < lost_until:
                continue
            self.pose_delay_ns.append(time.monotonic_ns() - due)
            drone.pose_pub.put(payload)

    def _capture(self, d: _Drone, stamp_ns: int, p0: np.ndarray, q0: np.ndarray, w: float) -> None:
        """A mocap frame at ``stamp_ns``, a fraction ``w`` of the last physics step after the state (p0, q0): the
        pose interpolated to it (linear in position, normalised linear in the quaternion: at 1 kHz the step is
        <= 3 mrad, where this is slerp to 1e-9), noise added, queued for publication ``latency_s`` later."""
        m = self.cfg.mocap
        if m.dropout_probability > 0 and self.rng.uniform() < m.dropout_probability:
            return
        q1 = d.quad.quaternion
        if q0 @ q1 < 0:
            q1 = -q1
        q = (1.0 - w) * q0 + w * q1
        q /= np.linalg.norm(q)
        p = (1.0 - w) * p0 + w * d.quad.p + self.rng.normal(scale=m.position_noise_std_m, size=3)
        if m.attitude_noise_std_rad > 0:
            e = self.rng.normal(scale=0.5 * m.attitude_noise_std_rad, size=3)
            dq = np.array([1.0, *e]) / np.sqrt(1.0 + e @ e)
            w0, x0, y0, z0 = q
            w1, x1, y1, z1 = dq
            q = np.array([w0 * w1 - x0 * x1 - y0 * y1 - z0 * z1, w0 * x1 + x0 * w1 + y0 * z1 - z0 * y1,
                          w0 * y1 - x0 * z1 + y0 * w1 + z0 * x1, w0 * z1 + x0 * y1 - y0 * x1 + z0 * w1])
        d.pose_seq += 1
        self._tie += 1
        heapq.heappush(self._pending, (stamp_ns + round(m.latency_s * 1e9), self._tie, d, stamp_ns,
                                       P.MocapPose(stamp_ns, p, q, d.pose_seq).encode()))

    def _publish_truth(self, d: _Drone, sim_ns: int) -> None:
        q = d.quad
        flags = ((P.TruthFlag.ARMED if d.fc.armed else 0) | (P.TruthFlag.ON_GROUND if q.on_ground else 0)
                 | (P.TruthFlag.CRASHED if q.crashed else 0))
        d.truth_seq += 1
        d.truth_pub.put(P.SimTruth(sim_ns, q.p, q.v, q.quaternion, q.omega, q.rotors, P.TruthFlag(flags),
                                   d.truth_seq).encode())

    def close(self) -> None:
        for d in self.drones:
            d.fc.close()

    def request_stop(self) -> None:
        """End ``run`` from a signal handler: a plain flag, seen within one IMU period. (``stop.set()`` there takes
        the Event's lock, and a second signal's handler, run nested inside the first one's, then waits for that
        lock forever: 2 of 10 emulators hung on a burst of SIGINT and SIGTERM.)"""
        self._stop_requested = True

    def metrics(self) -> dict:
        late = np.asarray(self.lateness_ns, dtype=float) * 1e-6
        pct = (lambda q: round(float(np.percentile(late, q)), 4)) if late.size else (lambda q: None)
        return {"ticks": self.ticks, "slips": self.slips, "catch_up_boosts": self.boosts,
                "tick_lateness_ms": {"p50": pct(50), "p99": pct(99),
                                     "max": round(float(late.max()), 4) if late.size else None},
                # ticks whose sensor frames went out more than one IMU period late: sent back to back with the next
                "late_ticks": int(np.sum(late > self._period_ns * 1e-6)),
                "pose_publish_delay_ms": _pct(self.pose_delay_ns),
                "fault_rejected": dict(self._fault.rejected),
                "commands": {d.spec.name: d.fc.commands_received for d in self.drones},
                "commands_rejected": {d.spec.name: d.fc.rejected_commands for d in self.drones},
                "mavlink_parse_errors": {d.spec.name: d.fc.parse_errors for d in self.drones},
                "events": self.events[-1000:]}


# ------------------------------------------------------------------------------------------------ command line


def main(argv: list[str] | None = None) -> int:
    import argparse

    from planners.config import ConfigError
    from sim_hil.hil_config import load_emulator_config, load_vehicle

    parser = argparse.ArgumentParser(prog="sim_hil", description="HIL emulator: quadrotors, flight controllers "
                                     "(MAVLink 2 over UDP) and mocap (Zenoh), on the wall clock.")
    sub = parser.add_subparsers(dest="command", required=True)
    run = sub.add_parser("run", help="run the emulator until SIGINT/SIGTERM")
    run.add_argument("--drone", action="append", required=True, metavar="NAME:X,Y,Z[,YAW]:FC_PORT:COMPANION_PORT",
                     help="one emulated drone (repeat per drone)")
    run.add_argument("--config", default=None, help="emulator settings (default configs/hil.yaml, section emulator)")
    run.add_argument("--vehicle", default=None, help="vehicle file or name (default: the config's)")
    run.add_argument("--zenoh-listen", action="append", default=[], metavar="ENDPOINT")
    run.add_argument("--zenoh-connect", action="append", default=[], metavar="ENDPOINT")
    run.add_argument("--zenoh-config", default=None, metavar="PATH",
                     help="Zenoh config file (default configs/zenoh/peer.json5; tools/zenoh_secure.py writes "
                          "authenticated ones)")
    run.add_argument("--seed", type=int, default=0)
    run.add_argument("--mocap-latency", type=float, default=None, help="override the mocap latency, s")
    run.add_argument("--metrics", default=None, help="write loop metrics (JSON) here on exit")
    args = parser.parse_args(argv)

    def fail(message: str) -> int:
        print(f"sim_hil run: error: {message}", file=sys.stderr)
        return 2

    try:
        specs = [DroneSpec.parse(text) for text in args.drone]
        cfg = load_emulator_config(args.config)
        if args.mocap_latency is not None:
            from dataclasses import replace

            if not 0 <= args.mocap_latency < 1:
                return fail("--mocap-latency must be in [0, 1) s")
            cfg = replace(cfg, mocap=replace(cfg.mocap, latency_s=args.mocap_latency))
        vehicle = load_vehicle(args.vehicle or cfg.vehicle)
    except (ConfigError, FileNotFoundError, ValueError) as exc:
        return fail(str(exc))
    # Zenoh threads inherit the creating thread's scheduling: create them (session, subscribers) at
    # zenoh_thread_priority, then run the loop at scheduling_priority. Import zenoh first: module loading at a
    # real-time priority would starve the other real-time processes of the machine.
    import zenoh  # noqa: F401

    warning = set_realtime(cfg.zenoh_thread_priority or cfg.scheduling_priority)
    try:
        session = P.open_session(args.zenoh_listen, args.zenoh_connect, args.zenoh_config)
    except Exception as exc:  # zenoh raises its own error type for a bad config file
        return fail(f"Zenoh session: {exc}")
    try:
        emulator = Emulator(cfg, vehicle, specs, session, args.seed)
    except OSError as exc:
        session.close()
        return fail(f"cannot open a MAVLink port: {exc}")
    warning = warning or set_realtime(cfg.scheduling_priority)
    if warning:
        print(f"sim_hil run: warning: {warning}", file=sys.stderr)

    def on_signal(signum, frame):
        emulator.request_stop()

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    print(f"sim_hil run: {len(specs)} drone(s): " + ", ".join(f"{s.name} fc:{s.fc_port}" for s in specs),
          file=sys.stderr, flush=True)
    try:
        emulator.run()
    finally:
        emulator.close()
        if args.metrics:
            with open(args.metrics, "w") as fh:
                json.dump(emulator.metrics(), fh, indent=2)
        session.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
