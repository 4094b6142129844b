"""The flight state machine and its safety rules (design.md §8, after Agilicious' pilot and guard).

Modes ``OFF -> ARMED -> TAKEOFF -> HOVER -> TRACKING -> LAND -> OFF``. The supervisor owns the trajectory being
flown (a planner's :class:`Reference` or one of the drone's own, :mod:`onboard.trajectories`) and turns every
control step into a :class:`Setpoint`. Its rules:

* no arming without a fresh estimate (a pose within ``arm_freshness_s``), and only on the ground;
* a planner reference that runs out (the drone samples it on its own clock; no newer one came) -> hover at
  its end (``REFERENCE_LOST``), then land after ``hover_before_land_s``; a new reference in time resumes;
* the estimate outside the geofence box -> hover at the nearest point inside (by ``geofence_margin_m``), then
  land; references are refused from then on;
* a stale estimate (no pose for ``pose_timeout_s``) or a diverged one while airborne -> land on inertial data
  only: no position feedback, descend at ``land_speed_mps`` on the estimated velocity; never fly on it;
* kill -> motors off at once (a forced disarm), whatever the mode;
* nothing heard from the flight controller for ``fc_link_timeout_s`` while airborne (its IMU and state are
  lost) -> ``FC_LINK_LOST``, land on the mocap estimate (commands still go out, paced by the poses); the flag
  clears when the link is back, the landing goes on; no arming without the link;
* landed (the flight controller says on ground for ``landed_confirm_s``) in LAND -> disarm -> OFF.

Pure logic: time and every input are arguments, so it is tested without processes.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

import numpy as np

from onboard import trajectories
from onboard.protocol import Command, CommandKind, CommandResult, FlightMode, Reference, ReferenceFlag, StateFlag
from onboard.settings import SafetySettings

AIRBORNE_MODES = (FlightMode.TAKEOFF, FlightMode.HOVER, FlightMode.TRACKING, FlightMode.LAND)
LATCHED = StateFlag.GEOFENCE | StateFlag.DIVERGED | StateFlag.ESTIMATE_STALE | StateFlag.KILLED


class Action(enum.Enum):
    """What the flight controller must be told."""

    ARM = "arm"
    DISARM = "disarm"
    KILL = "kill"


class Motors(enum.Enum):
    OFF = "off"
    IDLE = "idle"
    FLY = "fly"


@dataclass
class Setpoint:
    motors: Motors
    p: np.ndarray
    v: np.ndarray
    a: np.ndarray
    j: np.ndarray
    yaw: float = 0.0
    position_feedback: bool = True


@dataclass
class EstimateView:
    """What the supervisor needs from the estimator at one instant."""

    p: np.ndarray
    v: np.ndarray
    fresh: bool            # a pose within pose_timeout_s
    arm_fresh: bool        # a pose within arm_freshness_s
    diverged: bool


class Supervisor:
    def __init__(self, safety: SafetySettings, lead_s: float = 0.0):
        self.s = safety
        self.lead_s = lead_s
        self.mode = FlightMode.OFF
        self.flags = StateFlag(0)
        self.reference: Reference | None = None
        self.external = False            # the reference is a planner's
        self.land_at_ns: int | None = None
        self.on_ground = True
        self.crashed = False
        self._ground_since: int | None = None
        self._inertial = False
        self.fc_heard_ns: int | None = None
        self.last_command_seq = 0
        self.last_command_result = CommandResult.NONE
        self.references_accepted = 0
        self.references_refused = 0
        self.lo = np.asarray(safety.geofence_min_m)
        self.hi = np.asarray(safety.geofence_max_m)

    # ------------------------------------------------------------------------------------------ inputs
    def on_command(self, cmd: Command, now: int, est: EstimateView) -> list[Action]:
        result, actions = self._command(cmd, now, est)
        self.last_command_seq, self.last_command_result = cmd.seq, result
        return actions

    def _command(self, cmd: Command, now: int, est: EstimateView) -> tuple[CommandResult, list[Action]]:
        kind = cmd.kind
        if kind is CommandKind.KILL:
            self.mode = FlightMode.OFF
            self.flags |= StateFlag.KILLED
            self.reference = None
            return CommandResult.ACCEPTED, [Action.KILL]
        if kind is CommandKind.ARM:
            if self.mode is not FlightMode.OFF or not self.on_ground or self.crashed:
                return CommandResult.REJECTED_MODE, []
            if not est.arm_fresh or est.diverged:
                return CommandResult.REJECTED_NO_ESTIMATE, []
            if not self._fc_alive(now):
                return CommandResult.REJECTED_MODE, []
            self.mode = FlightMode.ARMED
            self.flags = StateFlag(0)
            self._inertial = False
            self.reference = trajectories.hover(now, est.p)
            return CommandResult.ACCEPTED, [Action.ARM]
        if kind is CommandKind.DISARM:
            if self.mode in AIRBORNE_MODES and not self.on_ground:
                return CommandResult.REJECTED_MODE, []
            self.mode = FlightMode.OFF
            return CommandResult.ACCEPTED, [Action.DISARM]
        if kind is CommandKind.TAKEOFF:
            if self.mode is not FlightMode.ARMED:
                return CommandResult.REJECTED_MODE, []
            if not est.fresh:
                return CommandResult.REJECTED_NO_ESTIMATE, []
            height = float(cmd.target[2])
            if not 0.1 <= height <= self.hi[2] - est.p[2]:
                return CommandResult.REJECTED_INVALID, []
            p0 = est.p.copy()
            self.reference = trajectories.transfer(now, p0, p0 + np.array([0.0, 0.0, height]),
                                                   height / self.s.takeoff_speed_mps, yaw=cmd.yaw)
            self.external = False
            self.mode = FlightMode.TAKEOFF
            return CommandResult.ACCEPTED, []
        if kind is CommandKind.LAND:
            if self.mode not in AIRBORNE_MODES:
                return CommandResult.REJECTED_MODE, []
            self._start_land(now, est)
            return CommandResult.ACCEPTED, []
        if kind in (CommandKind.GOTO, CommandKind.HOVER):
            if self.mode not in (FlightMode.HOVER, FlightMode.TRACKING) or self.flags & LATCHED:
                return CommandResult.REJECTED_MODE, []
            sp = self.sample(now)
            if kind is CommandKind.HOVER:
                self._hover(now, sp.p, land=False)
                return CommandResult.ACCEPTED, []
            target = np.asarray(cmd.target, dtype=float)
            if not self.inside(target, self.s.geofence_margin_m) or cmd.duration_s <= 0:
                return CommandResult.REJECTED_INVALID, []
            self.reference = trajectories.transfer(now, sp.p, target, cmd.duration_s, sp.v, sp.a, cmd.yaw)
            self.external = False
            self.mode = FlightMode.TRACKING
            self.land_at_ns = None
            return CommandResult.ACCEPTED, []
        return CommandResult.REJECTED_INVALID, []

    def on_reference(self, ref: Reference, now: int) -> bool:
        """A planner's trajectory; accepted while hovering or tracking with no safety latch set."""
        ok = (self.mode in (FlightMode.HOVER, FlightMode.TRACKING) and not self.flags & LATCHED
              and not self.on_ground and ref.t_end_ns > now
              and -self.s.reference_max_lead_s <= (now - ref.t0_ns) * 1e-9 <= self.s.reference_max_age_s)
        if not ok:
            self.references_refused += 1
            return False
        self.references_accepted += 1
        self.reference = ref
        self.external = True
        self.mode = FlightMode.TRACKING
        self.flags &= ~StateFlag.REFERENCE_LOST
        self.land_at_ns = None
        return True

    def on_flight_controller(self, on_ground: bool, crashed: bool, now: int, heard_ns: int | None = None) -> None:
        """The flight controller's latest landed/crash state; ``heard_ns``: when it was last heard from."""
        if heard_ns is not None:
            self.fc_heard_ns = heard_ns
        if on_ground and not self.on_ground:
            self._ground_since = now
        self.on_ground = on_ground
        if crashed and not self.crashed:
            self.crashed = True
            self.flags |= StateFlag.CRASHED
            self.mode = FlightMode.OFF
            self.reference = None

    # ------------------------------------------------------------------------------------------ step
    def step(self, now: int, est: EstimateView) -> tuple[Setpoint, list[Action]]:
        """Apply the safety rules at ``now`` and give the setpoint to fly."""
        actions: list[Action] = []
        mode = self.mode
        if mode in AIRBORNE_MODES:
            if (not est.fresh or est.diverged) and not self._inertial:
                self.flags |= StateFlag.DIVERGED if est.diverged else StateFlag.ESTIMATE_STALE
                self._inertial = True
                self._start_land(now, est)
            elif self._inertial and est.fresh and not est.diverged:
                self._inertial = False          # poses are back: land on the full estimate from here
                self._start_land(now, est)
            elif not self._fc_alive(now) and not self.flags & StateFlag.FC_LINK_LOST:
                self.flags |= StateFlag.FC_LINK_LOST
                if self.mode is not FlightMode.LAND:
                    self._start_land(now, est)
            elif self.flags & StateFlag.FC_LINK_LOST and self._fc_alive(now):
                # the link is back (a stalled machine looks like a lost link): keep landing, with the
                # flight controller's IMU and INDI again
                self.flags &= ~StateFlag.FC_LINK_LOST
            elif est.fresh and not self.inside(est.p) and not self.flags & StateFlag.GEOFENCE:
                self.flags |= StateFlag.GEOFENCE
                if self.mode is not FlightMode.LAND:
                    self._hover(now, np.clip(est.p, self.lo + self.s.geofence_margin_m,
                                             self.hi - self.s.geofence_margin_m), land=True)
            if self.mode in (FlightMode.TRACKING, FlightMode.TAKEOFF) and self.reference is not None \
                    and now >= self.reference.t_end_ns:
                end = self.reference.p[-1]
                if self.reference.flags & ReferenceFlag.HOLD_AT_END:
                    self._hover(now, end, land=False, yaw=self.reference.yaw)
                else:
                    self.flags |= StateFlag.REFERENCE_LOST
                    self._hover(now, end, land=True, yaw=self.reference.yaw)
            if self.mode is FlightMode.HOVER and self.land_at_ns is not None and now >= self.land_at_ns:
                self._start_land(now, est)
            if self.mode is FlightMode.LAND and self.on_ground and self._ground_since is not None \
                    and (now - self._ground_since) * 1e-9 >= self.s.landed_confirm_s:
                self.mode = FlightMode.OFF
                self.reference = None
                actions.append(Action.DISARM)
        sp = self.sample(now)
        return sp, actions

    def sample(self, now: int) -> Setpoint:
        mode = self.mode
        if mode is FlightMode.OFF or self.reference is None:
            z = np.zeros(3)
            return Setpoint(Motors.OFF, z, z, z, z)
        ref = self.reference
        t = (now - ref.t0_ns) * 1e-9
        p, v, _, _ = ref.sample(t)
        _, _, a, j = ref.sample(t + self.lead_s) if self.lead_s > 0 else ref.sample(t)
        motors = Motors.IDLE if mode is FlightMode.ARMED else Motors.FLY
        return Setpoint(motors, p, v, a, j, ref.yaw, position_feedback=not self._inertial)

    # ------------------------------------------------------------------------------------------ helpers
    def _fc_alive(self, now: int) -> bool:
        """Heard from the flight controller within ``fc_link_timeout_s`` (or never told: no link supervision)."""
        return self.fc_heard_ns is None or (now - self.fc_heard_ns) * 1e-9 <= self.s.fc_link_timeout_s

    def inside(self, p: np.ndarray, margin: float = 0.0) -> bool:
        return bool(np.all(p >= self.lo + margin) and np.all(p <= self.hi - margin))

    def _hover(self, now: int, p: np.ndarray, land: bool, yaw: float | None = None) -> None:
        if yaw is None:
            yaw = self.reference.yaw if self.reference is not None else 0.0
        self.reference = trajectories.hover(now, p, yaw)
        self.external = False
        self.mode = FlightMode.HOVER
        self.land_at_ns = now + int(self.s.hover_before_land_s * 1e9) if land else None

    def _start_land(self, now: int, est: EstimateView) -> None:
        yaw = self.reference.yaw if self.reference is not None else 0.0
        start = est.p if not self._inertial else (self.reference.p[-1] if self.reference is not None else est.p)
        speed = self.s.fc_link_lost_land_speed_mps if self.flags & StateFlag.FC_LINK_LOST else self.s.land_speed_mps
        self.reference = trajectories.descent(now, start, speed, start[2] - 10.0, yaw)
        self.external = False
        self.mode = FlightMode.LAND
        self.land_at_ns = None
        self._ground_since = now if self.on_ground else None

    @property
    def state_flags(self) -> StateFlag:
        return self.flags | (StateFlag(0) if self.on_ground else StateFlag.AIRBORNE)
