"""The onboard process: one event loop that ties the flight controller link, the estimator, the supervisor and
the controller together, and talks Zenoh to the rest of the stack.

The loop sleeps in ``select`` on the MAVLink socket and a wake-up pipe. Every IMU sample (500 Hz) is
propagated and triggers a control step; a mocap pose, a command or a reference arriving over Zenoh (their
callbacks only queue the message and write to the pipe) triggers one at once, so a pose reaches the rotors
without waiting for the next IMU sample and a kill stops them within one control period. The estimate is
published at ``state_rate_hz`` with the mode and flags; a liveliness token ``race/<drone>/alive`` says the
process is up.

Clocks: the loop runs on this computer's ``time.monotonic_ns()`` (plus ``clock_offset_ns`` and ``clock_rate``, a
test's stand-in for a drone computer whose clock has another origin and rate); every stamp on the wire is the
ground clock's. The node measures the offset and the rate difference (:mod:`onboard.clock_sync`, 10 Hz requests
the groundstation answers) and converts at its
boundary: a pose's capture time, a reference's times and a command's stamp in, the state's stamp out. Until the
offset is known it fuses no pose and takes no reference, so its estimate is never fresh and it does not arm;
commands (a kill above all) act at once, whatever the clock.

Measured (``metrics()``, written as JSON on exit with ``--metrics``): the control period and its jitter, the
compute time per step, mocap-to-command latency (from the pose's capture stamp and from its arrival) and its
parts (capture stamp to the Zenoh callback, callback to the loop, the EKF's pose fusion), the reference
latency (publication stamp to arrival) and the kill-to-command time.
"""

from __future__ import annotations

import dataclasses
import os
import select
import sys
import time
from collections import deque

import numpy as np

from onboard import protocol as P
from onboard.clock_sync import ClockSyncEstimator
from onboard.controller import Controller
from onboard.estimator import Estimator
from onboard.mavlink_link import FlightControllerLink
from onboard.settings import OnboardConfig, VehicleModel
from onboard.supervisor import Action, EstimateView, Motors, Supervisor

_MAX_SAMPLES = 200_000
_UNSYNCED_WARN_S = 5.0       # seconds of requests without a synchronised clock before the warning


def _pct(values, scale: float = 1e-6) -> dict:
    """p50/p90/p99/max of ``values`` (ns by default) in ms."""
    if len(values) == 0:
        return {"n": 0}
    a = np.asarray(values, dtype=float) * scale
    p50, p90, p99 = np.percentile(a, [50, 90, 99])
    return {"n": int(a.size), "p50": round(float(p50), 4), "p90": round(float(p90), 4),
            "p99": round(float(p99), 4), "max": round(float(a.max()), 4)}


class OnboardNode:
    def __init__(self, drone: str, cfg: OnboardConfig, vehicle: VehicleModel, link: FlightControllerLink,
                 session, clock_offset_ns: int = 0, clock_rate: float = 0.0):
        self.drone = P.check_name(drone)
        self._clock_offset_ns = int(clock_offset_ns)
        self._clock_rate = float(clock_rate)             # this clock runs (1 + clock_rate) times the machine's
        self._clock_origin_ns = time.monotonic_ns()
        self.clock = ClockSyncEstimator(cfg.clock_sync)
        self._clock_replies: list = []                   # (reply, arrival) drained, not yet handed to the clock
        self._safety_reported = P.StateFlag(0)           # the estimate's latched safety flags last said on stderr
        self.cfg = cfg
        self.vehicle = vehicle
        self.link = link
        self.session = session
        rate = cfg.loop.nominal_rate_hz
        self.est = Estimator(cfg.estimator, rate, cfg.loop.max_dt_s)
        self.ctrl = Controller(cfg.controller, vehicle, rate)
        self.sup = Supervisor(cfg.safety, cfg.controller.feedforward_lead_s)
        self._stop_requested = False   # set by request_stop (a signal handler: a plain flag, no lock)
        self._inbox: deque = deque()
        self._wake_r, self._wake_w = os.pipe()
        os.set_blocking(self._wake_r, False)
        os.set_blocking(self._wake_w, False)
        self._decoders = {"pose": P.Decoder(P.MocapPose), "reference": P.Decoder(P.Reference),
                          "command": P.Decoder(P.Command), "clock": P.Decoder(P.ClockSync)}
        self._subs = [session.declare_subscriber(P.mocap_pose_key(drone), self._callback("pose")),
                      session.declare_subscriber(P.reference_key(drone), self._callback("reference")),
                      session.declare_subscriber(P.command_key(drone), self._callback("command")),
                      session.declare_subscriber(P.clock_reply_key(drone), self._callback("clock"))]
        self._state_pub = P.fast_publisher(session, P.state_key(drone))
        self._clock_pub = P.fast_publisher(session, P.clock_request_key(drone))
        self.unsynced_drops = {"pose": 0, "reference": 0}   # refused before the clock offset was known
        self._clock_reported = self._unsynced_warned = False
        self._token = session.liveliness().declare_token(P.alive_key(drone))
        self._state_seq = 0
        self._last_control_ns: int | None = None
        self._last_imu_control_ns: int | None = None
        # metrics
        self.periods_ns: deque = deque(maxlen=_MAX_SAMPLES)
        self.compute_ns: deque = deque(maxlen=_MAX_SAMPLES)
        self.pose_age_ns: deque = deque(maxlen=_MAX_SAMPLES)
        self.pose_arrival_ns: deque = deque(maxlen=_MAX_SAMPLES)
        self.pose_transport_ns: deque = deque(maxlen=_MAX_SAMPLES)    # capture stamp -> Zenoh callback
        self.pose_fusion_ns: deque = deque(maxlen=_MAX_SAMPLES)       # the EKF's add_pose
        self.reference_latency_ns: deque = deque(maxlen=_MAX_SAMPLES)
        self.kill_latency_ns: list[int] = []
        self.pose_wake_ns: deque = deque(maxlen=_MAX_SAMPLES)
        self.kill_arrivals_ns: list[int] = []
        self.controls = 0
        self.imu_samples = 0            # IMU samples handled, and loop iterations that read two or more at once
        self.imu_merged_iterations = 0  # (the flight controller's frames arrived in a burst, or the loop stalled)
        self._first_imu_ns: int | None = None
        self._first_imu_samples = 0
        self._max_thrust = 4 * vehicle.thrust_max_n
        self.estimator_resets = 0

    def _callback(self, kind: str):
        decode = self._decoders[kind]

        def callback(sample) -> None:
            arrival = self.now_ns()
            msg = decode(sample.payload.to_bytes())
            if msg is None:
                return
            self._inbox.append((kind, msg, arrival))
            try:
                os.write(self._wake_w, b"\0")
            except BlockingIOError:
                pass
        return callback

    def now_ns(self) -> int:
        """This computer's clock (the loop's time base), ns."""
        t = time.monotonic_ns()
        if self._clock_rate:
            t += round((t - self._clock_origin_ns) * self._clock_rate)
        return t + self._clock_offset_ns

    # ------------------------------------------------------------------------------------------ loop
    def run(self) -> None:
        state_period = int(1e9 / self.cfg.loop.state_rate_hz)
        sync_period = int(1e9 / self.cfg.clock_sync.rate_hz)
        next_state = next_sync = 0
        next_heartbeat = 0
        fds = [self.link.fileno(), self._wake_r]
        while not self._stop_requested:
            ready, _, _ = select.select(fds, [], [], 0.05)
            now = self.now_ns()
            imu = self.link.receive(now) if self.link.fileno() in ready else []
            if self._wake_r in ready:
                try:
                    while os.read(self._wake_r, 4096):
                        pass
                except BlockingIOError:
                    pass
            triggered, poses = self._drain(now)
            if triggered and not imu:
                # an IMU frame that arrived while the pose was fused joins this control step: one step for both,
                # and the sample is not kept waiting behind a pose-triggered step (a pose and an IMU frame of
                # the same tick otherwise cost two steps and ~0.4 ms of period jitter)
                now = self.now_ns()
                imu = self.link.receive(now)
            for sample in imu:
                self.est.add_imu(sample.t_ns, sample.acc, sample.gyro)
                self.ctrl.on_imu(sample.gyro - self.est.gyro_bias, self.link.rotors)
            self.sup.on_flight_controller(self.link.on_ground, self.link.crashed, now, self.link.heard_ns)
            if imu:
                if self._last_imu_control_ns is not None:
                    self.periods_ns.append(now - self._last_imu_control_ns)
                else:
                    self._first_imu_ns, self._first_imu_samples = now, len(imu)
                self._last_imu_control_ns = now
                self.imu_samples += len(imu)
                self.imu_merged_iterations += len(imu) > 1
            if imu or triggered:
                t0 = time.perf_counter_ns()
                sent = self._control(now)
                self.compute_ns.append(time.perf_counter_ns() - t0)
                if sent is not None:
                    for pose, arrival in poses:
                        self.pose_age_ns.append(sent - pose.stamp_ns)     # both on this clock
                        self.pose_arrival_ns.append(sent - arrival)
                        self.pose_transport_ns.append(arrival - pose.stamp_ns)
            self._report_safety(now)
            for reply, arrival in self._clock_replies:
                self.clock.on_reply(reply, arrival)
            self._clock_replies.clear()
            if now >= next_state:
                next_state = now + state_period
                self._publish_state(now)
            if now >= next_sync:
                next_sync = now + sync_period
                self._clock_pub.put(self.clock.request(self.now_ns()).encode())
                self._report_clock()
            if now >= next_heartbeat:
                next_heartbeat = now + 1_000_000_000
                self.link.heartbeat()

    def _drain(self, now: int) -> tuple[bool, list]:
        triggered = False
        poses = []
        est_view = None
        while self._inbox:
            kind, msg, arrival = self._inbox.popleft()
            if kind == "clock":        # fitted after the control step: not on a pose's way to the rotors
                self._clock_replies.append((msg, arrival))
                continue
            triggered = True
            if kind != "command" and not self.clock.synced:
                self.unsynced_drops[kind] += 1
                continue
            msg = self._to_local(kind, msg, arrival)
            if kind == "command":
                if msg.kind is P.CommandKind.KILL:
                    self.kill_arrivals_ns.append(self.clock.to_ground(arrival))
                est_view = est_view or self._view(now)
                actions = self.sup.on_command(msg, now, est_view)
                self._execute(actions, msg)
            elif kind == "pose":
                self.pose_wake_ns.append(now - arrival)
                t0 = time.perf_counter_ns()
                fused = self.est.add_pose(msg, arrival)
                self.pose_fusion_ns.append(time.perf_counter_ns() - t0)
                if fused:
                    poses.append((msg, arrival))
            else:
                self.reference_latency_ns.append(arrival - msg.stamp_ns)
                self.sup.on_reference(msg, now)
        return triggered, poses

    def _report_clock(self) -> None:
        """One line on stderr when the clock synchronises, and one if it has not after ``_UNSYNCED_WARN_S``: the
        operator at the drone computer learns why it does not arm."""
        if self.clock.synced and not self._clock_reported:
            self._clock_reported = True
            print(f"onboard run: {self.drone}: clock synchronised with the ground clock: offset "
                  f"{self.clock.offset_ns * 1e-6:+.3f} ms (best round trip {self.clock.rtt_ns * 1e-6:.3f} ms; "
                  f"the clocks' rate difference is fitted after {self.cfg.clock_sync.rate_min_span_s:g} s)",
                  file=sys.stderr, flush=True)
        elif (not self.clock.synced and not self._unsynced_warned
              and self.clock.counts["requests"] >= _UNSYNCED_WARN_S * self.cfg.clock_sync.rate_hz):
            self._unsynced_warned = True
            c = self.clock.counts
            print(f"onboard run: {self.drone}: warning: clock not synchronised after {_UNSYNCED_WARN_S:.0f} s "
                  f"({c['requests']} requests on {P.clock_request_key(self.drone)}, {c['replies']} replies, "
                  f"{c['slow']} too slow): no pose is fused and it will not arm until the groundstation answers",
                  file=sys.stderr, flush=True)

    def _report_safety(self, now: int) -> None:
        """One stderr line when the estimate's safety flags latch (stale, diverged): what the estimator had seen,
        so that an operator (and a race's log) can tell a mocap outage from refused poses."""
        latched = self.sup.flags & (P.StateFlag.ESTIMATE_STALE | P.StateFlag.DIVERGED)
        if latched == self._safety_reported:
            return
        self._safety_reported = latched
        if not latched:
            return
        est = self.est
        age = "none fused" if est.last_pose_ns is None else f"{(now - est.last_pose_ns) * 1e-6:.1f} ms ago"
        print(f"onboard run: {self.drone}: {latched.name} in mode {self.sup.mode.name}: last pose {age}; "
              f"estimator {dict(est.counts)}", file=sys.stderr, flush=True)

    def _to_local(self, kind: str, msg, arrival_ns: int):
        """A message's ground-clock times on this computer's clock (at the offset of its arrival: its stamps are
        within milliseconds of it, where the clocks' rate difference moves the offset by nanoseconds)."""
        off = self.clock.offset_at(arrival_ns)
        if off == 0:
            return msg
        if kind == "pose":      # on the latency path: the constructor, not dataclasses.replace (~3x slower)
            return P.MocapPose(msg.stamp_ns - off, msg.p, msg.q, msg.seq)
        if kind == "reference":
            return dataclasses.replace(msg, t0_ns=msg.t0_ns - off, stamp_ns=msg.stamp_ns - off)
        return dataclasses.replace(msg, stamp_ns=msg.stamp_ns - off)

    def _execute(self, actions: list[Action], cmd: P.Command | None = None) -> None:
        for action in actions:
            if action is Action.KILL:
                self.link.send_rotors(np.zeros(4), self.now_ns())
                self.link.disarm(force=True)
                if cmd is not None:
                    self.kill_latency_ns.append(self.now_ns() - cmd.stamp_ns)
            elif action is Action.ARM:
                self.ctrl.reset()
                self.link.arm()
            elif action is Action.DISARM:
                self.link.send_rotors(np.zeros(4), self.now_ns())
                self.link.disarm()

    def _view(self, now: int) -> EstimateView:
        if not self.est.initialized:
            z = np.zeros(3)
            return EstimateView(z, z, False, False, False)
        return EstimateView(self.est.p.copy(), self.est.v.copy(), self.est.fresh(now),
                            self.est.fresh(now, self.cfg.estimator.arm_freshness_s), self.est.diverged)

    def _control(self, now: int) -> int | None:
        """One control step; the time the rotor command went out, or None if none was sent."""
        view = self._view(now)
        sp, actions = self.sup.step(now, view)
        self._execute(actions)
        dt = 0.0 if self._last_control_ns is None else min((now - self._last_control_ns) * 1e-9,
                                                            self.cfg.loop.max_dt_s)
        self._last_control_ns = now
        if sp.motors is Motors.OFF or not self.est.initialized:
            if sp.motors is Motors.OFF and self.est.diverged and self.sup.on_ground:
                self.est.reset()   # a diverged filter on the ground starts afresh from the next pose
                self.estimator_resets += 1
            return None
        if sp.motors is Motors.IDLE:
            self.link.send_rotors(np.full(4, self.cfg.safety.idle_command), now)
            return self.now_ns()
        rotors = self.ctrl.command(self.est.p, self.est.v, self.est.q, sp.p, sp.v, sp.a, sp.j, sp.yaw, dt,
                                   sp.position_feedback)
        if self.sup.flags & P.StateFlag.FC_LINK_LOST:
            # no gyro or rotor speeds from the flight controller: INDI is blind; let its rate loop fly the
            # geometric controller's thrust and body rates (attitude from the mocap-updated estimate)
            self.link.send_rates(np.asarray(self.ctrl.last["w_des"]), self.ctrl.last["thrust"] / self._max_thrust, now)
        else:
            self.link.send_rotors(rotors / self.vehicle.omega_max_radps, now)
        self.controls += 1
        return self.now_ns()

    def _publish_state(self, now: int) -> None:
        est = self.est
        flags = self.sup.state_flags
        if est.fresh(now):
            flags |= P.StateFlag.ESTIMATE_FRESH
        if est.diverged:
            flags |= P.StateFlag.DIVERGED
        if self.clock.synced:
            flags |= P.StateFlag.CLOCK_SYNCED
        if est.initialized:
            p, v, q = est.p, est.v, est.q
            omega = self.ctrl.omega_f
            a = est.acc_filtered
            std = min(est.position_std, P.MAX_POSITION_M)
        else:
            p = v = a = omega = np.zeros(3)
            q = np.array([1.0, 0.0, 0.0, 0.0])
            std = P.MAX_POSITION_M
        if not (np.isfinite(p).all() and np.isfinite(v).all() and np.isfinite(q).all()):
            return
        self._state_seq += 1
        msg = P.StateEstimate(self.clock.to_ground(now), p, v, a, q, omega, std, self.sup.mode, flags,
                              self.sup.last_command_seq, self.sup.last_command_result, self._state_seq)
        self._state_pub.put(msg.encode())

    def request_stop(self) -> None:
        """End ``run`` from a signal handler: a plain flag and a byte on the wake-up pipe. (``stop.set()`` there
        takes the Event's lock, and a second signal's handler, run nested inside the first one's, then waits for
        that lock forever: a burst of SIGINT and SIGTERM hung the process's shutdown.)"""
        self._stop_requested = True
        try:
            os.write(self._wake_w, b"\0")
        except OSError:
            pass

    def close(self) -> None:
        self._token.undeclare()
        for sub in self._subs:
            sub.undeclare()
        os.close(self._wake_r)
        os.close(self._wake_w)

    def _imu_rate_hz(self) -> float | None:
        """IMU samples handled per second of wall clock, between the first and the last loop iteration that read
        one (the first iteration's samples start the span)."""
        if self._first_imu_ns is None or self._last_imu_control_ns == self._first_imu_ns:
            return None
        span = (self._last_imu_control_ns - self._first_imu_ns) * 1e-9
        return round((self.imu_samples - self._first_imu_samples) / span, 2)

    def metrics(self) -> dict:
        periods = np.asarray(self.periods_ns, dtype=float)
        nominal = 1e9 / self.cfg.loop.nominal_rate_hz
        return {
            "drone": self.drone,
            "control_steps": self.controls,
            "loop_rate_hz": round(1e9 / float(np.mean(periods)), 2) if periods.size else None,
            # every IMU sample is propagated and controlled on; the loop rate above counts the iterations, and one
            # that reads two samples at once (a burst from the flight controller or a stall) counts once
            "imu_rate_hz": self._imu_rate_hz(),
            "imu_samples": self.imu_samples,
            "imu_merged_iterations": self.imu_merged_iterations,
            "period_ms": _pct(periods),
            "period_jitter_ms": _pct(np.abs(periods - nominal)),
            "overruns": int(np.sum(periods > 2 * nominal)),     # control periods longer than two nominal ones
            "compute_ms": _pct(self.compute_ns),
            "mocap_to_command_ms": _pct(self.pose_age_ns),
            "mocap_arrival_to_command_ms": _pct(self.pose_arrival_ns),
            "mocap_arrival_to_loop_ms": _pct(self.pose_wake_ns),
            "mocap_transport_ms": _pct(self.pose_transport_ns),
            "pose_fusion_ms": _pct(self.pose_fusion_ns),
            "reference_latency_ms": _pct(self.reference_latency_ns),
            "kill_to_command_ms": _pct(self.kill_latency_ns),
            "kill_arrivals_ns": self.kill_arrivals_ns,       # the ground clock: comparable with the emulator's
            "clock_sync": {**self.clock.metrics(self.now_ns()), "unsynced_drops": dict(self.unsynced_drops)},
            "estimator": dict(self.est.counts),        # since the last reset
            "estimator_resets": self.estimator_resets,
            "rejected_messages": {k: dict(d.rejected) for k, d in self._decoders.items()},
            "references": {"accepted": self.sup.references_accepted, "refused": self.sup.references_refused},
            "mavlink_imu": self.link.imu_count,
            "mavlink_rejected": {"parse_errors": self.link.parse_errors, "values": self.link.rejected_values},
        }
