"""LMPG settings (``configs/lmpg.yaml``): network shape and the training procedure of paper Alg. 1."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import configs
from planners.config import load_config, require


@dataclass(frozen=True)
class NetworkSettings:
    hidden: tuple[int, ...]    # hidden layer widths
    output_gain: float         # u_hat reaches this many times the input limits

    def __post_init__(self):
        require(len(self.hidden) >= 1 and all(h > 0 for h in self.hidden), "hidden", "positive widths")
        require(self.output_gain > 0, "output_gain", "must be positive")


@dataclass(frozen=True)
class StartSampling:
    """Random initial game states of the rollouts (Alg. 1 line 6)."""

    gap_min_m: float           # defender ahead of the attacker by a progress gap in [min, max]
    gap_max_m: float
    lateral_m: float           # each drone's offset from the centre line, uniform in +-this (horizontal and up)
    speed_min_fraction: float  # initial speed, uniform between these fractions of the role's limit
    speed_max_fraction: float

    def __post_init__(self):
        require(0 <= self.gap_min_m <= self.gap_max_m, "gap_max_m", "needs 0 <= gap_min_m <= gap_max_m")
        require(self.lateral_m >= 0, "lateral_m", "must be >= 0")
        require(0 <= self.speed_min_fraction <= self.speed_max_fraction <= 1.2, "speed_max_fraction",
                "needs 0 <= min <= max <= 1.2")


@dataclass(frozen=True)
class TrainingSettings:
    epochs: int
    episodes_per_epoch: int
    episode_s: float              # rollout length, s
    batch_size: int
    learning_rate: float
    delay_probability: float      # Bernoulli delay: keep the previous strategy, advanced one step
    noise_fraction: float         # Gaussian input noise, std as a fraction of each input's limit
    relax_fraction: float         # epsilon: limits relaxed by this fraction during collection
    validation_states: int        # a fixed set, to report expected costs every epoch
    eval_every: int               # epochs between evaluation races against mpc_cvel (0: never)
    eval_races: int
    eval_laps: int
    start: StartSampling

    def __post_init__(self):
        for name in ("epochs", "episodes_per_epoch", "batch_size", "validation_states"):
            require(getattr(self, name) >= 1, name, "must be >= 1")
        require(self.episode_s > 0, "episode_s", "must be positive")
        require(self.learning_rate > 0, "learning_rate", "must be positive")
        require(0 <= self.delay_probability <= 1, "delay_probability", "must be in [0, 1]")
        require(self.noise_fraction >= 0, "noise_fraction", "must be >= 0")
        require(self.relax_fraction >= 0, "relax_fraction", "must be >= 0")
        require(self.eval_every >= 0 and self.eval_races >= 0 and self.eval_laps >= 1, "eval_every",
                "eval_every, eval_races >= 0 and eval_laps >= 1")


@dataclass(frozen=True)
class LMPGSettings:
    network: NetworkSettings
    training: TrainingSettings


def load_lmpg_settings(path: str | Path | None = None) -> LMPGSettings:
    return load_config(LMPGSettings, path if path is not None else configs.CONFIG_DIR / "lmpg.yaml")
