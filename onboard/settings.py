"""Onboard settings (``configs/onboard.yaml``) and the vehicle model the controller uses
(``configs/vehicles/*.yaml``), as typed, frozen, validated dataclasses (:mod:`onboard.config`)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from onboard.config import CONFIG_DIR, load, require, resolve


@dataclass(frozen=True)
class VehicleModel:
    """A quadrotor airframe (``configs/vehicles/*.yaml``): rigid body, four rotors (thrust and drag torque ~
    omega^2, first-order lag), linear drag. The controller's model of it and the emulator's truth
    (``sim_hil``) are this one class; a test flies the onboard on a model that differs from the truth by
    giving the two different files."""

    name: str
    mass_kg: float
    inertia_kgm2: tuple[float, float, float]
    rotor_positions_m: tuple[tuple[float, float, float], ...]
    rotor_yaw_signs: tuple[float, ...]
    thrust_coeff: float
    torque_coeff: float
    omega_min_radps: float
    omega_max_radps: float
    motor_time_constant_s: float
    drag_coeff: tuple[float, float, float]

    def __post_init__(self):
        require(self.mass_kg > 0, "mass_kg", "must be positive")
        require(all(i > 0 for i in self.inertia_kgm2), "inertia_kgm2", "moments must be positive")
        require(len(self.rotor_positions_m) == 4, "rotor_positions_m", "a quadrotor has 4 rotors")
        require(len(self.rotor_yaw_signs) == 4 and all(abs(s) == 1 for s in self.rotor_yaw_signs)
                and sum(self.rotor_yaw_signs) == 0, "rotor_yaw_signs", "four signs (1 or -1), two each way")
        require(self.thrust_coeff > 0 and self.torque_coeff > 0, "thrust_coeff", "coefficients must be positive")
        require(0 <= self.omega_min_radps < self.omega_max_radps, "omega_max_radps", "must exceed omega_min_radps")
        require(self.motor_time_constant_s > 0, "motor_time_constant_s", "must be positive")
        require(len(self.drag_coeff) == 3 and all(d >= 0 for d in self.drag_coeff), "drag_coeff",
                "three coefficients, each >= 0")
        require(4 * self.thrust_coeff * self.omega_max_radps**2 > 9.81 * self.mass_kg, "omega_max_radps",
                "the rotors cannot lift the vehicle")

    @property
    def allocation(self) -> np.ndarray:
        """(4, 4): rotor thrusts (N) -> [collective thrust N, body torque x, y, z N m] (FLU)."""
        r = np.asarray(self.rotor_positions_m)
        kappa = self.torque_coeff / self.thrust_coeff
        return np.vstack([np.ones(4), r[:, 1], -r[:, 0], kappa * np.asarray(self.rotor_yaw_signs, float)])

    @property
    def thrust_max_n(self) -> float:
        """Per rotor, N."""
        return self.thrust_coeff * self.omega_max_radps**2

    @property
    def thrust_min_n(self) -> float:
        return self.thrust_coeff * self.omega_min_radps**2


@dataclass(frozen=True)
class LoopSettings:
    nominal_rate_hz: float
    state_rate_hz: float
    max_dt_s: float
    scheduling_priority: int
    zenoh_thread_priority: int

    def __post_init__(self):
        require(self.nominal_rate_hz > 0, "nominal_rate_hz", "must be positive")
        require(0 <= self.zenoh_thread_priority <= 99, "zenoh_thread_priority", "must be in 0..99 (0: the loop's)")
        require(self.state_rate_hz > 0, "state_rate_hz", "must be positive")
        require(self.max_dt_s > 0, "max_dt_s", "must be positive")
        require(0 <= self.scheduling_priority <= 99, "scheduling_priority", "must be in 0..99 (0: normal)")


@dataclass(frozen=True)
class EstimatorSettings:
    accel_noise_std_mps2: float
    gyro_noise_std_radps: float
    accel_bias_walk_mps2_sqrts: float
    gyro_bias_walk_radps_sqrts: float
    mocap_position_std_m: float
    mocap_attitude_std: float
    initial_velocity_std_mps: float
    initial_accel_bias_std_mps2: float
    initial_gyro_bias_std_radps: float
    history_s: float
    pose_timeout_s: float
    arm_freshness_s: float
    gate_sigma: float
    divergence_rejections: int
    max_position_std_m: float
    accel_filter_hz: float
    no_imu_accel_std_mps2: float
    no_imu_rate_std_radps: float
    max_pose_lead_s: float

    def __post_init__(self):
        require(self.max_pose_lead_s >= 0, "max_pose_lead_s", "must be >= 0")
        for name in ("no_imu_accel_std_mps2", "no_imu_rate_std_radps", "accel_noise_std_mps2",
                     "gyro_noise_std_radps", "mocap_position_std_m", "mocap_attitude_std",
                     "history_s", "pose_timeout_s", "arm_freshness_s", "gate_sigma", "max_position_std_m",
                     "accel_filter_hz", "initial_velocity_std_mps"):
            require(getattr(self, name) > 0, name, "must be positive")
        require(self.divergence_rejections >= 1, "divergence_rejections", "must be >= 1")
        require(self.arm_freshness_s <= self.pose_timeout_s, "arm_freshness_s", "must be <= pose_timeout_s")


@dataclass(frozen=True)
class ControllerSettings:
    kp: tuple[float, float, float]
    kv: tuple[float, float, float]
    ki: tuple[float, float, float]
    integral_limit_mps2: float
    max_tilt_deg: float
    max_accel_mps2: float
    k_att: tuple[float, float, float]
    k_rate: tuple[float, float, float]
    max_rate_radps: tuple[float, float, float]
    gyro_filter_hz: float
    feedforward_lead_s: float
    drag_compensation: bool
    yaw_torque_share: float

    def __post_init__(self):
        for name in ("kp", "kv", "k_att", "k_rate", "max_rate_radps"):
            require(all(g > 0 for g in getattr(self, name)), name, "gains must be positive")
        require(all(g >= 0 for g in self.ki), "ki", "must be >= 0")
        require(0 < self.max_tilt_deg < 90, "max_tilt_deg", "must be in (0, 90)")
        require(self.max_accel_mps2 > 0, "max_accel_mps2", "must be positive")
        require(self.gyro_filter_hz > 0, "gyro_filter_hz", "must be positive")
        require(0 <= self.feedforward_lead_s <= 0.2, "feedforward_lead_s", "must be in [0, 0.2] s")
        require(0 < self.yaw_torque_share <= 1, "yaw_torque_share", "must be in (0, 1]")


@dataclass(frozen=True)
class SafetySettings:
    geofence_min_m: tuple[float, float, float]
    geofence_max_m: tuple[float, float, float]
    geofence_margin_m: float
    hover_before_land_s: float
    takeoff_speed_mps: float
    land_speed_mps: float
    landed_confirm_s: float
    reference_max_age_s: float
    reference_max_lead_s: float
    idle_command: float
    fc_link_timeout_s: float
    fc_link_lost_land_speed_mps: float

    def __post_init__(self):
        require(all(a < b for a, b in zip(self.geofence_min_m, self.geofence_max_m, strict=True)),
                "geofence_max_m", "every max must exceed its min")
        require(self.geofence_margin_m >= 0, "geofence_margin_m", "must be >= 0")
        require(self.hover_before_land_s >= 0, "hover_before_land_s", "must be >= 0")
        require(self.takeoff_speed_mps > 0, "takeoff_speed_mps", "must be positive")
        require(0 < self.land_speed_mps < 1.0, "land_speed_mps", "must be in (0, 1) m/s (a touchdown at 1 m/s "
                "is a crash)")
        require(self.landed_confirm_s >= 0, "landed_confirm_s", "must be >= 0")
        require(self.reference_max_age_s > 0, "reference_max_age_s", "must be positive")
        require(self.reference_max_lead_s > 0, "reference_max_lead_s", "must be positive")
        require(0 <= self.idle_command < 0.5, "idle_command", "must be in [0, 0.5)")
        require(self.fc_link_timeout_s > 0, "fc_link_timeout_s", "must be positive")
        require(0 < self.fc_link_lost_land_speed_mps < 1.0, "fc_link_lost_land_speed_mps", "must be in (0, 1) m/s")


@dataclass(frozen=True)
class LinkSettings:
    """The MAVLink link to the flight controller: values beyond these are corrupt and dropped (counted)."""

    imu_max_accel_mps2: float
    imu_max_rate_radps: float
    max_rotor_radps: float

    def __post_init__(self):
        for name in ("imu_max_accel_mps2", "imu_max_rate_radps", "max_rotor_radps"):
            require(getattr(self, name) > 0, name, "must be positive")


@dataclass(frozen=True)
class ClockSyncSettings:
    """The drone clock's offset and rate difference to the ground clock (:mod:`onboard.clock_sync`)."""

    rate_hz: float          # requests per second
    window: int             # the estimate: the shortest round trip among this many last exchanges
    min_samples: int        # exchanges before the drone counts as synchronised (and fuses poses, takes references)
    max_rtt_s: float        # an exchange with a longer round trip is not used (its error bound is rtt / 2)
    rate_min_span_s: float  # the window's exchanges span this long before the rate difference is fitted (0: never)

    def __post_init__(self):
        require(0 < self.rate_hz <= 100, "rate_hz", "must be in (0, 100]")
        require(self.window >= 1, "window", "must be at least 1")
        require(1 <= self.min_samples <= self.window, "min_samples", "must be in 1..window")
        require(0 < self.max_rtt_s <= 1.0, "max_rtt_s", "must be in (0, 1] s")
        require(0 <= self.rate_min_span_s < self.window / self.rate_hz, "rate_min_span_s",
                f"must be in [0, window / rate_hz = {self.window / self.rate_hz:g} s) (the window's span)")


@dataclass(frozen=True)
class OnboardConfig:
    vehicle: str
    loop: LoopSettings
    link: LinkSettings
    clock_sync: ClockSyncSettings
    estimator: EstimatorSettings
    controller: ControllerSettings
    safety: SafetySettings

    def __post_init__(self):
        # a synchronised clock is off by up to half the round trip; a pose whose converted stamp lands further
        # ahead of its arrival than max_pose_lead_s is rejected, so a looser bound would refuse every pose
        require(self.clock_sync.max_rtt_s / 2 <= self.estimator.max_pose_lead_s, "clock_sync.max_rtt_s",
                f"must be at most twice estimator.max_pose_lead_s ({self.estimator.max_pose_lead_s} s)")


def load_onboard_config(path: str | Path | None = None) -> OnboardConfig:
    return load(OnboardConfig, path if path is not None else CONFIG_DIR / "onboard.yaml")


def load_vehicle_model(name_or_path: str | Path) -> VehicleModel:
    return load(VehicleModel, resolve("vehicles", name_or_path))
