"""Settings of the fast point-mass world (``configs/world.yaml``): plant step, tracker, noise, start grid."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import configs
from planners.config import load_config, require


@dataclass(frozen=True)
class TrackerSettings:
    """The low-level reference-tracking linear MPC (paper Fig. 2c)."""

    horizon: int        # stages
    dt_s: float         # stage length, s
    q_pos: float        # weight of position error, 1/m^2
    q_vel: float        # weight of velocity error
    q_acc: float        # weight of acceleration error
    r_jerk: float       # weight of deviation from the reference jerk

    def __post_init__(self):
        require(self.horizon >= 1, "horizon", "must be >= 1")
        require(self.dt_s > 0, "dt_s", "must be positive")
        for name in ("q_pos", "q_vel", "q_acc", "r_jerk"):
            require(getattr(self, name) >= 0, name, "must be >= 0")
        require(self.r_jerk > 0, "r_jerk", "must be positive (the QP must be strictly convex)")


@dataclass(frozen=True)
class StartSettings:
    """Where the drones start: on the centre line behind the start line, each drawn in a sphere."""

    attacker_behind_m: float
    defender_behind_m: float
    radius_m: float     # each start is drawn uniformly in a ball of this radius (paper: 0.15 m)

    def __post_init__(self):
        require(self.attacker_behind_m > self.defender_behind_m, "attacker_behind_m",
                "the attacker must start behind the defender")
        require(self.defender_behind_m >= 0, "defender_behind_m", "must be >= 0")
        require(self.radius_m >= 0, "radius_m", "must be >= 0")


@dataclass(frozen=True)
class WorldConfig:
    sim_dt_s: float             # plant and tracker step, s (100 Hz)
    input_noise_std: float      # Gaussian noise on the applied jerk, m/s^3 per axis (0: none)
    no_plan_timeout_s: float    # a drone whose last plan ran out this long ago loses the race ("no valid plan")
    tracker: TrackerSettings
    start: StartSettings

    def __post_init__(self):
        require(self.sim_dt_s > 0, "sim_dt_s", "must be positive")
        require(self.input_noise_std >= 0, "input_noise_std", "must be >= 0")
        require(self.no_plan_timeout_s >= 0, "no_plan_timeout_s", "must be >= 0")


def load_world_config(path: str | Path | None = None) -> WorldConfig:
    return load_config(WorldConfig, path if path is not None else configs.CONFIG_DIR / "world.yaml")
