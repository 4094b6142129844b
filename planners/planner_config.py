"""Planner settings shared by every planner: model, limits, cost weights, margins, solver options.

Loaded from ``configs/planner.yaml`` (or a user file) by :func:`load_planner_config`. The speed setting's
rules (``planners.rules``) complete them: the speed a player plans for is its role's limit minus
``margins.speed_mps``, the collision radius it plans with is ``r_col + margins.collision_m``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import configs
from planners.config import load_config, require
from planners.dynamics import ActuationLimits, PointMassModel
from planners.rules import Rules


@dataclass(frozen=True)
class ModelSettings:
    horizon: int              # K, planner stages
    dt_s: float               # planner stage length, s
    replan_period_s: float    # how often a planner is asked for a new plan, s

    def __post_init__(self):
        require(self.horizon >= 2, "horizon", "must be at least 2 stages")
        require(self.dt_s > 0, "dt_s", "must be positive")
        require(self.replan_period_s > 0, "replan_period_s", "must be positive")


@dataclass(frozen=True)
class LimitSettings:
    jerk_max: float             # |j_i| <= jerk_max, m/s^3
    accel_xy_max: float         # |a_x|, |a_y| <= accel_xy_max, m/s^2
    accel_z_min: float          # a_z >= accel_z_min, m/s^2 (gravity-compensated: thrust limits)
    accel_z_max: float          # a_z <= accel_z_max, m/s^2
    dv_theta_max: float         # |dv_theta| <= dv_theta_max, m/s^2
    v_theta_max_factor: float   # 0 <= v_theta <= factor * attacker speed limit

    def __post_init__(self):
        for name in ("jerk_max", "accel_xy_max", "accel_z_max", "dv_theta_max", "v_theta_max_factor"):
            require(getattr(self, name) > 0, name, "must be positive")
        require(self.accel_z_min < 0, "accel_z_min", "must be negative (the drone must be able to descend)")


@dataclass(frozen=True)
class CostWeights:
    """Weights of the racing cost J^i (paper Eq. 4)."""

    q_c: float              # contouring error weight, 1/m^2
    q_c_gate_gain: float    # q_c rises to q_c (1 + gain) at a gate ...
    q_c_gate_width_m: float # ... with a Gaussian profile of this standard deviation along the track
    q_l: float              # lag error weight
    q_jerk: float           # input regularisation, jerk
    q_dv_theta: float       # input regularisation, progress acceleration
    mu: float               # progress reward per (m/s) of v_theta
    q_col: float            # attacker-only collision penalty
    q_vel: float            # velocity-limit penalty
    collision_smoothing_m: float   # the collision penalty's square is smoothed over its first this many metres
    speed_smoothing_m2_s2: float   # the speed penalty's square is smoothed over this much of |v|^2 - v_max^2

    def __post_init__(self):
        for name in ("q_c", "q_l", "q_jerk", "q_dv_theta", "q_c_gate_width_m", "collision_smoothing_m",
                     "speed_smoothing_m2_s2"):
            require(getattr(self, name) > 0, name, "must be positive")
        for name in ("q_c_gate_gain", "mu", "q_col", "q_vel"):
            require(getattr(self, name) >= 0, name, "must be >= 0")


@dataclass(frozen=True)
class Margins:
    collision_m: float   # planned collision radius = r_col + this
    speed_mps: float     # planned speed limit = role's limit - this

    def __post_init__(self):
        require(self.collision_m >= 0, "collision_m", "must be >= 0")
        require(self.speed_mps >= 0, "speed_mps", "must be >= 0")


@dataclass(frozen=True)
class LMPGGuardSettings:
    """The ``lmpg`` speed guard (``planners.lmpg.planner``): a plan whose first ``horizon_s`` exceed the role's
    limit minus ``margin_mps``, or (attacker) come within R3's radius plus ``collision_margin_m`` of the predicted
    defender, or leave ``corridor_m`` around the centre line (``unseen_track_corridor_m`` on a track the model was
    not trained on), is repaired: first by projecting the network's
    reference onto those rules (``projection_iterations`` linearisations, ``planners.lmpg.safety_projection``),
    where that does not pass the check by the MPC's SQP. Only the start of a
    plan is checked (a new one replaces it every replanning period, delays included; a learned policy's error
    grows along the horizon), so an unrepaired plan says so (``Plan.checked_s``) and a HIL drone is sent only
    that part."""

    enabled: bool
    margin_mps: float
    collision_margin_m: float
    corridor_m: float
    unseen_track_corridor_m: float  # the corridor on a track the model was not trained on (0: corridor_m there too)
    horizon_s: float
    repair_time_budget_s: float   # the repair's SQP wall-clock budget (an unconverged, still unsafe one is refused)
    projection_iterations: int    # linearisations of the projection tried before the SQP (0: SQP only)
    projection_corridor_m: float  # the projection keeps the plan within this of the centre line (0: no rows)
    prediction: Literal["network", "constant_acceleration"]  # the opponent's future the guard checks and repairs
    # against: its network's strategy, or its measured acceleration kept (``constant_acceleration_prediction``)
    predict_within_r6: bool       # the network's prediction slowed along its path to the opponent's R6 limit
    repair_at_trained_speed: bool  # the repair plans at the policy's training speed margin, not margins.speed_mps
    check_constant_velocity_defender: bool  # the attacker also keeps R3's distance from a constant-velocity defender
    repair_warm_start: Literal["policy", "previous"]  # the repair's SQP starts from the policy's strategy, or
    # from the previous plan shifted to now (as the MPCs warm-start), the policy's where there is none
    hold_speed_in_r6_grace: bool  # a new defender within R6's grace is held to no faster than now (not the limit)
    r6_grace_margin_s: float      # ... until this long before the grace ends, to the limit from then on

    def __post_init__(self):
        require(self.margin_mps >= 0, "margin_mps", "must be >= 0")
        require(self.horizon_s > 0, "horizon_s", "must be positive")
        require(self.repair_time_budget_s > 0, "repair_time_budget_s", "must be positive")
        require(self.collision_margin_m >= 0, "collision_margin_m", "must be >= 0")
        require(self.corridor_m >= 0, "corridor_m", "must be >= 0 (0: no corridor check)")
        require(self.unseen_track_corridor_m >= 0, "unseen_track_corridor_m", "must be >= 0 (0: corridor_m)")
        require(self.projection_iterations >= 0, "projection_iterations", "must be >= 0 (0: the SQP repairs)")
        require(self.projection_corridor_m >= 0, "projection_corridor_m", "must be >= 0 (0: no corridor rows)")
        require(self.r6_grace_margin_s >= 0, "r6_grace_margin_s", "must be >= 0")


@dataclass(frozen=True)
class SQPSettings:
    """Gauss-Newton SQP of the contouring MPC."""

    max_iterations: int        # per warm-started solve
    max_iterations_cold: int   # for the first solve of a race
    step_tolerance: float      # stop when the max input change of a step is below this
    cost_tolerance: float      # ... or the relative cost decrease is below this
    time_budget_s: float       # stop (with the best iterate so far) after this much wall time
    regularisation: float      # added to the Gauss-Newton Hessian's diagonal
    line_search_steps: int     # backtracking halvings before a step is rejected
    qp_eps_abs: float          # proxsuite absolute tolerance
    exact_hessian: bool        # Newton steps (the exact Hessian where positive definite), else Gauss-Newton

    def __post_init__(self):
        require(self.max_iterations >= 1, "max_iterations", "must be >= 1")
        require(self.max_iterations_cold >= self.max_iterations, "max_iterations_cold", "must be >= max_iterations")
        require(self.time_budget_s > 0, "time_budget_s", "must be positive")
        require(self.regularisation >= 0, "regularisation", "must be >= 0")
        require(self.line_search_steps >= 0, "line_search_steps", "must be >= 0")
        require(self.qp_eps_abs > 0, "qp_eps_abs", "must be positive")


@dataclass(frozen=True)
class MPGSettings:
    """The model predictive game (planners.mpg)."""

    tolerance: float              # natural residual of the game's MCP at which it counts as solved
    max_iterations: int           # semismooth Newton iterations per planning step
    time_budget_s: float          # wall time of one planning step, crash included
    best_response_sweeps: int     # Gauss-Seidel sweeps of SQP best responses for the crash point
    best_response_iterations: int         # SQP iterations per best response
    best_response_cost_tolerance: float   # the SQP's relative stopping tolerance there (tighter than the MPC's)
    best_response_exact_hessian: bool     # the SQP takes Newton steps there (SQPSettings.exact_hessian)
    best_response_step_tolerance: float   # ... and stops when its steps are below this (m/s^3)
    reschedule_tolerance: float   # a best response is solved again along its own q_c schedule when that
                                  # moved by more than this fraction of the largest q_c
    multistart_distance_m: float  # the attacker's best response is also started afresh when its plan comes
                                  # within the planned collision radius plus this of the defender

    def __post_init__(self):
        require(self.tolerance > 0, "tolerance", "must be positive")
        require(self.max_iterations >= 1, "max_iterations", "must be >= 1")
        require(self.time_budget_s > 0, "time_budget_s", "must be positive")
        require(self.best_response_sweeps >= 1, "best_response_sweeps", "must be >= 1")
        require(self.best_response_iterations >= 1, "best_response_iterations", "must be >= 1")
        require(self.best_response_cost_tolerance > 0, "best_response_cost_tolerance", "must be positive")
        require(self.best_response_step_tolerance > 0, "best_response_step_tolerance", "must be positive")
        require(self.reschedule_tolerance >= 0, "reschedule_tolerance", "must be >= 0")
        require(self.multistart_distance_m >= 0, "multistart_distance_m", "must be >= 0")


@dataclass(frozen=True)
class PlannerConfig:
    model: ModelSettings
    limits: LimitSettings
    cost: CostWeights
    margins: Margins
    sqp: SQPSettings
    mpg: MPGSettings
    lmpg_guard: LMPGGuardSettings

    def point_mass(self) -> PointMassModel:
        return PointMassModel(self.model.dt_s, self.model.horizon)

    def actuation_limits(self, rules: Rules) -> ActuationLimits:
        lim = self.limits
        return ActuationLimits(lim.jerk_max, lim.accel_xy_max, lim.accel_z_min, lim.accel_z_max, lim.dv_theta_max,
                               lim.v_theta_max_factor * rules.attacker_max_speed_mps)

    def planned_speed(self, rules: Rules, attacker: bool) -> float:
        return max(0.1, rules.max_speed(attacker) - self.margins.speed_mps)

    def planned_collision_radius(self, rules: Rules) -> float:
        return rules.collision_radius_m + self.margins.collision_m


def load_planner_config(path: str | Path | None = None) -> PlannerConfig:
    """``configs/planner.yaml`` or the given file."""
    return load_config(PlannerConfig, path if path is not None else configs.CONFIG_DIR / "planner.yaml")
