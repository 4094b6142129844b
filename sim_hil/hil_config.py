"""Settings of the HIL emulator (``configs/hil.yaml``, section ``emulator``): typed, frozen, validated
(``planners.config``). The vehicle it simulates (``configs/vehicles/*.yaml``) is the onboard's
:class:`onboard.settings.VehicleModel`, read by the onboard's loader: one definition of the airframe for the
emulator's truth and the controller's model.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import configs
from onboard.config import ConfigError as OnboardConfigError
from onboard.settings import VehicleModel, load_vehicle_model
from planners.config import ConfigError, load_config, require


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
    catch_up_priority: int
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
        require(self.catch_up_priority == 0 or self.scheduling_priority < self.catch_up_priority <= 99,
                "catch_up_priority", "must be 0 (none) or above scheduling_priority, at most 99")
        require(0 <= self.zenoh_thread_priority <= 99, "zenoh_thread_priority", "must be in 0..99 (0: the loop's)")
        ratio = 1.0 / (self.imu.rate_hz * self.physics_dt_s)
        require(abs(ratio - round(ratio)) < 1e-6 and round(ratio) >= 1, "imu.rate_hz",
                f"the IMU period must be a whole number of physics steps ({self.physics_dt_s} s)")

    @property
    def substeps(self) -> int:
        """Physics steps per IMU period."""
        return round(1.0 / (self.imu.rate_hz * self.physics_dt_s))


def load_vehicle(name_or_path: str | Path) -> VehicleModel:
    """The vehicle file (a shipped name or a path), by the onboard's loader; a bad file raises this package's
    :class:`planners.config.ConfigError` (file, field, reason) like every other config of the groundstation."""
    try:
        return load_vehicle_model(name_or_path)
    except OnboardConfigError as exc:
        raise ConfigError(exc.file, exc.field, exc.reason) from None


def load_emulator_config(path: str | Path | None = None) -> EmulatorConfig:
    return load_config(EmulatorConfig, path if path is not None else configs.CONFIG_DIR / "hil.yaml", "emulator")
