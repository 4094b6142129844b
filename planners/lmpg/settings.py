"""LMPG settings (``configs/lmpg.yaml``): network shape and the training procedure of paper Alg. 1."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import configs
from planners.config import load_config, require
from planners.lmpg.encoding import ObservationSpec
from planners.lmpg.policy import NetworkShape


@dataclass(frozen=True)
class ObservationSettings:
    """The observation H^i (``planners.lmpg.encoding.ObservationSpec``)."""

    lookahead_points: int      # centre-line points ahead (paper: 3)
    spacing_m: float           # between them (paper: 0.75 m)
    world_position: bool       # also the ego's arena position
    opponent_acceleration: bool = False  # also the opponent's acceleration (not in the paper's H^i)

    def __post_init__(self):
        require(1 <= self.lookahead_points <= 32, "lookahead_points", "must be in [1, 32]")
        require(self.spacing_m > 0, "spacing_m", "must be positive")

    def spec(self) -> ObservationSpec:
        return ObservationSpec(self.lookahead_points, self.spacing_m, self.world_position, self.opponent_acceleration)


@dataclass(frozen=True)
class NetworkSettings:
    hidden: tuple[int, ...]    # hidden layer widths
    output_gain: float         # u_hat reaches this many times the input limits
    observation: ObservationSettings
    basis: int                 # 0: an output per stage; m: m B-spline coefficients per input (policy.py)

    def __post_init__(self):
        require(len(self.hidden) >= 1 and all(h > 0 for h in self.hidden), "hidden", "positive widths")
        require(self.output_gain > 0, "output_gain", "must be positive")
        require(self.basis == 0 or self.basis >= 2, "basis", "0 or at least 2 coefficients")

    def shape(self) -> NetworkShape:
        return NetworkShape(tuple(self.hidden), self.output_gain, self.observation.spec(), self.basis)


@dataclass(frozen=True)
class StartSampling:
    """Random initial game states of the rollouts (Alg. 1 line 6)."""

    gap_min_m: float           # defender ahead of the attacker by a progress gap in [min, max]
    gap_max_m: float
    far_fraction: float        # this share of starts has the defender far ahead instead (up to half a lap): the
                               # situation of a time trial and of a race whose drones are far apart
    lateral_m: float           # each drone's offset from the centre line, uniform in +-this (horizontal and up)
    speed_min_fraction: float  # initial speed, uniform between these fractions of the role's limit
    speed_max_fraction: float
    accel_std_mps2: float      # initial acceleration, Gaussian per axis, clipped to the thrust box (a race's
                               # drones always accelerate; a policy that only saw a = 0 extrapolates from there)

    def __post_init__(self):
        require(0 <= self.gap_min_m <= self.gap_max_m, "gap_max_m", "needs 0 <= gap_min_m <= gap_max_m")
        require(0 <= self.far_fraction <= 1, "far_fraction", "must be in [0, 1]")
        require(self.lateral_m >= 0, "lateral_m", "must be >= 0")
        require(0 <= self.speed_min_fraction <= self.speed_max_fraction <= 1.2, "speed_max_fraction",
                "needs 0 <= min <= max <= 1.2")
        require(self.accel_std_mps2 >= 0, "accel_std_mps2", "must be >= 0")


@dataclass(frozen=True)
class WarmStartSettings:
    """Equilibrium warm start (``groundstation.warm_start``; not in the paper): fit the networks to MPG's Nash
    equilibria on random game states before Alg. 1."""

    states_per_track: int      # game states labelled by MPG per track (0: no warm start)
    passes: int                # least-squares passes over them
    learning_rate: float       # Adam's, decayed to 0 by a cosine over the passes
    position_scale_m: float    # the fit also matches the trajectory: a position error of this size costs as much
    velocity_scale_mps: float  # as an input error of its limit, and so does this velocity error (0: inputs only)
    dagger_rounds: int         # then this many rounds of: roll the fitted policy out, label what it visits, refit
    dagger_episodes: int       # rollouts per round (each ``episode_s`` long)
    workers: int               # labelling processes

    def __post_init__(self):
        require(self.states_per_track >= 0, "states_per_track", "must be >= 0")
        require(self.passes >= 1, "passes", "must be >= 1")
        require(self.learning_rate > 0, "learning_rate", "must be positive")
        require(self.workers >= 1, "workers", "must be >= 1")
        require(self.dagger_rounds >= 0 and self.dagger_episodes >= 0, "dagger_rounds", "must be >= 0")
        require(self.position_scale_m >= 0, "position_scale_m", "must be >= 0")
        require(self.velocity_scale_mps >= 0, "velocity_scale_mps", "must be >= 0")


@dataclass(frozen=True)
class TrainingSettings:
    epochs: int
    episodes_per_epoch: int
    episode_s: float              # rollout length, s
    start_states_per_epoch: int   # random initial states added to each epoch's data beside the rollouts' states
    loss_scale: float             # a state's J^i counts fully up to this size, beyond it is scaled down to it (0: off)
    batch_size: int
    passes_per_epoch: int         # shuffled passes over each epoch's data (Alg. 1: one)
    learning_rate: float
    lr_half_life_steps: int       # after the warmup the learning rate halves every this many steps (0: constant)
    warmup_steps: int             # the learning rate ramps up linearly over the first steps (Adam's first steps
                                  # move every weight by ~lr at once: ~6 m/s^3 of jerk at the output)
    max_grad_norm: float          # each network's gradient is clipped to this norm (a collision's penalty spikes)
    projection_weight: float      # weight of |(u_hat - u) / limit|^2 in each loss (planners.lmpg.game)
    delay_probability: float      # Bernoulli delay: keep the previous strategy, advanced one step
    noise_fraction: float         # Gaussian input noise, std as a fraction of each input's limit
    relax_fraction: float         # epsilon: limits relaxed by this fraction during collection
    validation_states: int        # a fixed set, to report expected costs every epoch
    speed_margin_mps: float       # J^i's planned speed = role's limit - this (planner.yaml's margin is for exact
                                  # solvers; a learned policy's error needs more room below R6's hard limit)
    eval_every: int               # epochs between evaluation races against mpc_cvel (0: never)
    eval_races: int
    eval_laps: int
    start: StartSampling
    warm_start: WarmStartSettings

    def __post_init__(self):
        require(self.epochs >= 0, "epochs", "must be >= 0 (0: the warm start only)")
        for name in ("episodes_per_epoch", "batch_size", "passes_per_epoch", "validation_states"):
            require(getattr(self, name) >= 1, name, "must be >= 1")
        require(self.episode_s > 0, "episode_s", "must be positive")
        require(self.start_states_per_epoch >= 0, "start_states_per_epoch", "must be >= 0")
        require(self.loss_scale >= 0, "loss_scale", "must be >= 0")
        require(self.learning_rate > 0, "learning_rate", "must be positive")
        require(self.max_grad_norm > 0, "max_grad_norm", "must be positive")
        require(self.warmup_steps >= 0, "warmup_steps", "must be >= 0")
        require(self.lr_half_life_steps >= 0, "lr_half_life_steps", "must be >= 0")
        require(self.projection_weight >= 0, "projection_weight", "must be >= 0")
        require(0 <= self.delay_probability <= 1, "delay_probability", "must be in [0, 1]")
        require(self.noise_fraction >= 0, "noise_fraction", "must be >= 0")
        require(self.speed_margin_mps >= 0, "speed_margin_mps", "must be >= 0")
        require(self.relax_fraction >= 0, "relax_fraction", "must be >= 0")
        require(self.eval_every >= 0 and self.eval_races >= 0 and self.eval_laps >= 1, "eval_every",
                "eval_every, eval_races >= 0 and eval_laps >= 1")


@dataclass(frozen=True)
class LMPGSettings:
    network: NetworkSettings
    training: TrainingSettings


def load_lmpg_settings(path: str | Path | None = None) -> LMPGSettings:
    return load_config(LMPGSettings, path if path is not None else configs.CONFIG_DIR / "lmpg.yaml")
