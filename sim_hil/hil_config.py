"""Settings of the HIL emulator (``configs/hil.yaml``, section ``emulator``) and the vehicle it simulates
(``configs/vehicles/*.yaml``): typed, frozen, validated (``planners.config``).

The vehicle file is read here for the emulator's truth model and, independently, by ``onboard.settings`` for
the controller's model, so a test can fly the onboard on a model that differs from the true vehicle.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

import configs
from planners.config import load_config, require


@dataclass(frozen=True)
class VehicleParams:
    """A quadrotor: rigid body, four rotors (thrust and drag torque ~ omega^2, first-order lag), linear drag."""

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
        require(len(self.rotor_yaw_signs) == 4 and all(abs(s) == 1 for s in self.rotor_yaw_signs),
                "rotor_yaw_signs", "four signs, each 1 or -1")
        require(sum(self.rotor_yaw_signs) == 0, "rotor_yaw_signs", "two rotors must spin each way")
        require(self.thrust_coeff > 0 and self.torque_coeff > 0, "thrust_coeff", "coefficients must be positive")
        require(0 <= self.omega_min_radps < self.omega_max_radps, "omega_max_radps", "must exceed omega_min_radps")
        require(self.motor_time_constant_s > 0, "motor_time_constant_s", "must be positive")
        require(all(d >= 0 for d in self.drag_coeff), "drag_coeff", "must be >= 0")
        require(4 * self.thrust_coeff * self.omega_max_radps**2 > 9.81 * self.mass_kg, "omega_max_radps",
                "the rotors cannot lift the vehicle")

    @property
    def allocation(self) -> np.ndarray:
        """(4, 4) map from rotor thrusts (N) to [collective thrust N, torque x, y, z N m] (body FLU)."""
        r = np.asarray(self.rotor_positions_m)
        kappa = self.torque_coeff / self.thrust_coeff
        return np.vstack([np.ones(4), r[:, 1], -r[:, 0], kappa * np.asarray(self.rotor_yaw_signs, float)])


@dataclass(frozen=True)
class ImuSettings:
    rate_hz: float
    accel_noise_std_mps2: float
    gyro_noise_std_radps: float
    accel_bias_walk_mps2_sqrts: float
    gyro_bias_walk_radps_sqrts: float
    accel_bias_init_std_mps2: float
    gyro_bias_init_std_radps: float

    def __post_init__(self):
        require(self.rate_hz > 0, "rate_hz", "must be positive")
        for name in ("accel_noise_std_mps2", "gyro_noise_std_radps", "accel_bias_walk_mps2_sqrts",
                     "gyro_bias_walk_radps_sqrts", "accel_bias_init_std_mps2", "gyro_bias_init_std_radps"):
            require(getattr(self, name) >= 0, name, "must be >= 0")


@dataclass(frozen=True)
class FlightControllerSettings:
    command_timeout_s: float
    heartbeat_rate_hz: float
    landed_state_rate_hz: float
    rate_gain: tuple[float, float, float]

    def __post_init__(self):
        require(self.command_timeout_s > 0, "command_timeout_s", "must be positive")
        require(self.heartbeat_rate_hz > 0, "heartbeat_rate_hz", "must be positive")
        require(self.landed_state_rate_hz > 0, "landed_state_rate_hz", "must be positive")
        require(all(g > 0 for g in self.rate_gain), "rate_gain", "must be positive")


@dataclass(frozen=True)
class MocapSettings:
    rate_hz: float
    position_noise_std_m: float
    attitude_noise_std_rad: float
    latency_s: float
    dropout_probability: float
    phase_s: float = 0.0

    def __post_init__(self):
        require(self.rate_hz > 0, "rate_hz", "must be positive")
        require(0 <= self.phase_s < 1.0 / self.rate_hz, "phase_s", "must be in [0, 1 / rate_hz) s")
        require(self.position_noise_std_m >= 0, "position_noise_std_m", "must be >= 0")
        require(self.attitude_noise_std_rad >= 0, "attitude_noise_std_rad", "must be >= 0")
        require(0 <= self.latency_s < 1.0, "latency_s", "must be in [0, 1) s")
        require(0 <= self.dropout_probability < 1, "dropout_probability", "must be in [0, 1)")


@dataclass(frozen=True)
class EmulatorConfig:
    vehicle: str
    physics_dt_s: float
    ground_z_m: float
    crash_speed_mps: float
    truth_rate_hz: float
    max_catch_up_steps: int
    scheduling_priority: int
    zenoh_thread_priority: int
    imu: ImuSettings
    flight_controller: FlightControllerSettings
    mocap: MocapSettings

    def __post_init__(self):
        require(0 < self.physics_dt_s <= 0.001, "physics_dt_s", "must be in (0, 0.001] s (1 kHz or finer)")
        require(self.crash_speed_mps > 0, "crash_speed_mps", "must be positive")
        require(self.truth_rate_hz > 0, "truth_rate_hz", "must be positive")
        require(self.max_catch_up_steps >= 1, "max_catch_up_steps", "must be >= 1")
        require(0 <= self.scheduling_priority <= 99, "scheduling_priority", "must be in 0..99 (0: normal)")
        require(0 <= self.zenoh_thread_priority <= 99, "zenoh_thread_priority", "must be in 0..99 (0: the loop's)")
        ratio = 1.0 / (self.imu.rate_hz * self.physics_dt_s)
        require(abs(ratio - round(ratio)) < 1e-6 and round(ratio) >= 1, "imu.rate_hz",
                f"the IMU period must be a whole number of physics steps ({self.physics_dt_s} s)")

    @property
    def substeps(self) -> int:
        """Physics steps per IMU period."""
        return round(1.0 / (self.imu.rate_hz * self.physics_dt_s))


def load_vehicle(name_or_path: str | Path) -> VehicleParams:
    return load_config(VehicleParams, configs.resolve("vehicles", name_or_path))


def load_emulator_config(path: str | Path | None = None) -> EmulatorConfig:
    return load_config(EmulatorConfig, path if path is not None else configs.CONFIG_DIR / "hil.yaml", "emulator")
