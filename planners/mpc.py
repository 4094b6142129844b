"""Predict-then-plan contouring MPC (paper Eq. 3): ``mpc_cvel``, ``mpc_sopt`` and ``mpc_cacc``.

Each solves the player's own problem of Eq. 2 with the opponent fixed to a prediction ``F_pred``:

* ``mpc_cvel`` — the opponent moves at its current velocity (a dynamic obstacle, as Kaufmann et al. 2023);
* ``mpc_sopt`` — the opponent follows the solution of its own single-agent contouring problem: the same
  cost (4) without the collision term, with its own role's speed limit and ``v_theta`` of the ego fixed
  (paper Sec. VI), solved by the same SQP;
* ``mpc_cacc`` — the opponent keeps its measured acceleration up to the speed the MPCs plan in its role
  (:func:`constant_acceleration_prediction`; not in the paper): the prediction ``lmpg``'s guard checks and repairs
  against, so that a race of ``mpc_cacc`` tells what the guard's SQP wins without the policy.

The collision term is active only while the ego is the attacker (rule R3), so as defender every variant
plans as in a time trial. Each solve is warm-started from the previous plan shifted to the new time; a
failed solve returns the previous plan with status FALLBACK.
"""

from __future__ import annotations

import math
import time

import numpy as np

from planners.cost import RacingCost
from planners.dynamics import ACC, NX, POS, THETA, VEL, VTHETA
from planners.plan import Observation, Plan, PlanStatus, PlayerState, initial_state
from planners.planner_config import PlannerConfig
from planners.rules import Rules
from planners.sqp import GaussNewtonSQP, SQPResult
from planners.track import Track

#: Where an absent opponent is put (a time trial): far above the arena, outside any collision radius.
_NO_OPPONENT = np.array([0.0, 0.0, 1.0e3])


class SinglePlayerProblem:
    """One player's contouring problem on a track: the cost, the SQP, and the warm start between calls."""

    def __init__(self, track: Track, rules: Rules, config: PlannerConfig, timed: bool = True):
        self.timed = timed  # False: no wall-clock budget (see PlannerContext)
        self.track = track
        self.rules = rules
        self.config = config
        self.model = config.point_mass()
        self.limits = config.actuation_limits(rules)
        self.cost = RacingCost(track, config.cost, self.model.horizon)
        self.sqp = GaussNewtonSQP(self.model, self.limits, self.cost, config.sqp)
        self.times = self.model.dt * np.arange(1, self.model.horizon + 1)
        self.last: Plan | None = None

    def reset(self) -> None:
        self.last = None

    def state_of(self, player: PlayerState) -> np.ndarray:
        tangent = self.track.tangent(player.progress)
        return initial_state(player, tangent, self.limits.v_theta_max)

    def warm_start(self, t: float, x0: np.ndarray) -> tuple[np.ndarray, bool]:
        k = self.model.horizon
        if self.last is None or t >= self.last.t_end:
            return np.zeros((k, 4)), True
        return self.last.shifted_inputs(t, k, x0), False

    def solve(self, t: float, x0: np.ndarray, p_opp: np.ndarray, *, attacker: bool, collision: bool,
              v_theta_opp, us_guess: np.ndarray | None = None, time_budget_s: float | None = None) -> SQPResult:
        """Best response to an opponent at positions ``p_opp`` (K, 3) over the horizon.

        ``attacker`` sets the role's speed limit, ``collision`` whether the collision term is on. The SQP starts
        from ``us_guess`` if given (inputs on the knots ``t + k dt``), else from the previous plan shifted.
        ``time_budget_s`` replaces the configured SQP budget (when timed).
        """
        if us_guess is not None:
            us0, cold = us_guess, not np.any(us_guess)
        else:
            us0, cold = self.warm_start(t, x0)
        theta_guess = self.sqp.rollout(x0, self.sqp.make_feasible(x0, us0))[:, THETA]
        ctx = self.cost.context(
            theta_guess, p_opp, attacker=collision,
            v_max=self.config.planned_speed(self.rules, attacker),
            r_col=self.config.planned_collision_radius(self.rules), v_theta_opp=v_theta_opp)
        s = self.config.sqp
        return self.sqp.solve(x0, us0, ctx, s.max_iterations_cold if cold else s.max_iterations,
                              time_budget_s if self.timed else float("inf"))

    def to_plan(self, t: float, result: SQPResult, solve_time: float, opponent: np.ndarray | None) -> Plan:
        """Turn a solve into a plan; a failed solve becomes the previous plan (FALLBACK) or FAILED."""
        if result.status.has_new_plan:
            plan = Plan(t, self.model.dt, result.xs, result.us, result.status, opponent, result.iterations,
                        solve_time, result.cost, result.message)
            self.last = plan
            return plan
        if self.last is not None and t < self.last.t_end:
            old = self.last
            return Plan(old.t0, old.dt, old.states, old.inputs, PlanStatus.FALLBACK, old.opponent,
                        result.iterations, solve_time, old.cost, result.message)
        return Plan(t, self.model.dt, result.xs, result.us, PlanStatus.FAILED, opponent, result.iterations,
                    solve_time, result.cost, result.message)


class ContouringMPC:
    """``mpc_cvel`` (``prediction="cvel"``), ``mpc_sopt`` (``"sopt"``) or ``mpc_cacc`` (``"cacc"``)."""

    def __init__(self, track: Track, rules: Rules, config: PlannerConfig, prediction: str = "cvel",
                 timed: bool = True):
        if prediction not in ("cvel", "sopt", "cacc"):
            raise ValueError(f"prediction must be 'cvel', 'sopt' or 'cacc', got {prediction!r}")
        self.name = f"mpc_{prediction}"
        self.prediction = prediction
        self.ego = SinglePlayerProblem(track, rules, config, timed)
        self.opp = SinglePlayerProblem(track, rules, config, timed) if prediction == "sopt" else None

    def reset(self) -> None:
        self.ego.reset()
        if self.opp is not None:
            self.opp.reset()

    def plan(self, obs: Observation) -> Plan:
        start = time.perf_counter()
        ego = self.ego
        x0 = ego.state_of(obs.players[obs.ego])
        opp_index = obs.opponent
        if opp_index is None:
            k = ego.model.horizon
            p_opp = np.tile(_NO_OPPONENT, (k, 1))
            prediction, v_theta_opp = None, 0.0
        else:
            prediction = self.predict(obs, opp_index)
            p_opp = prediction[1:, POS]
            v_theta_opp = prediction[1:, VTHETA]
        attacker = obs.ego_is_attacker
        collision = attacker and opp_index is not None
        try:
            result = ego.solve(obs.t, x0, p_opp, attacker=attacker, collision=collision, v_theta_opp=v_theta_opp)
        except Exception as exc:  # a solver exception must never crash a race
            result = SQPResult(np.zeros((ego.model.horizon, 4)), np.tile(x0, (ego.model.horizon + 1, 1)),
                               float("nan"), 0, PlanStatus.FAILED, f"solver raised {type(exc).__name__}: {exc}")
        return ego.to_plan(obs.t, result, time.perf_counter() - start, prediction)

    def predict(self, obs: Observation, opp_index: int) -> np.ndarray:
        """Predicted opponent states (K + 1, 11) over the ego's horizon."""
        opp_state = obs.players[opp_index]
        x_opp = self.ego.state_of(opp_state)
        if self.prediction == "cacc":
            return constant_acceleration_prediction(
                x_opp, self.ego.times, self.ego.config.planned_speed(self.ego.rules, obs.attacker == opp_index))
        if self.opp is None:
            return constant_velocity_prediction(x_opp, self.ego.times)
        # The opponent's own problem without the collision term, with its role's speed limit; the ego's
        # v_theta is a constant there and does not change the solution.
        result = self.opp.solve(obs.t, x_opp, np.tile(_NO_OPPONENT, (self.ego.model.horizon, 1)),
                                attacker=obs.attacker == opp_index, collision=False, v_theta_opp=0.0)
        if not result.status.has_new_plan:
            return constant_velocity_prediction(x_opp, self.ego.times)
        self.opp.last = Plan(obs.t, self.opp.model.dt, result.xs, result.us, result.status)
        return result.xs


def constant_velocity_prediction(x: np.ndarray, times: np.ndarray) -> np.ndarray:
    """States (len(times) + 1, 11) of a drone moving on at its current velocity (zero acceleration)."""
    out = np.zeros((len(times) + 1, NX))
    out[:] = x
    out[:, 6:9] = 0.0
    out[1:, POS] = x[POS] + times[:, None] * x[VEL]
    out[1:, THETA] = x[THETA] + times * x[VTHETA]
    return out


def make_mpc_cvel(ctx) -> ContouringMPC:
    """Registry factory of ``mpc_cvel``."""
    return ContouringMPC(ctx.track, ctx.rules, ctx.config, "cvel", ctx.timed)


def make_mpc_sopt(ctx) -> ContouringMPC:
    """Registry factory of ``mpc_sopt``."""
    return ContouringMPC(ctx.track, ctx.rules, ctx.config, "sopt", ctx.timed)


def make_mpc_cacc(ctx) -> ContouringMPC:
    """Registry factory of ``mpc_cacc``."""
    return ContouringMPC(ctx.track, ctx.rules, ctx.config, "cacc", ctx.timed)


def constant_acceleration_prediction(x: np.ndarray, times: np.ndarray, v_max: float) -> np.ndarray:
    """States (len(times) + 1, 11) of a drone keeping its current acceleration (world frame) until its speed
    reaches ``v_max`` (m/s; then it holds its direction at that speed) or it has braked to a stop (then it
    hovers: a braking drone does not fly backwards). A speed over ``v_max`` now is cut to ``v_max`` at once.

    Positions integrate the velocity by the trapezoidal rule, exact for a constant acceleration. Progress advances
    by the distance flown times the state's ``v_theta / |v|`` (1 from rest), so that with zero acceleration and a
    speed within ``v_max`` this is :func:`constant_velocity_prediction`. Unlike that, it follows a drone that
    accelerates from rest, brakes, or curves (the centripetal part of its acceleration) over a short horizon."""
    # scalar arithmetic on Python floats: numpy's per-call overhead on 3-vectors was ~0.5 ms of the guard's 0.6
    vx, vy, vz = (float(c) for c in x[VEL])
    ax, ay, az = (float(c) for c in x[ACC])
    px, py, pz = (float(c) for c in x[POS])
    v0x, v0y, v0z = vx, vy, vz
    speed0 = math.sqrt(vx * vx + vy * vy + vz * vz)
    ratio = float(x[VTHETA]) / speed0 if speed0 > 1e-6 else 1.0
    theta0 = float(x[THETA])
    rows = []
    s, t_prev, stopped = 0.0, 0.0, False
    for t in np.asarray(times, dtype=float).tolist():
        dt = t - t_prev
        t_prev = t
        if stopped:
            nx = ny = nz = 0.0
        else:
            nx, ny, nz = vx + ax * dt, vy + ay * dt, vz + az * dt
            if nx * v0x + ny * v0y + nz * v0z < 0.0:      # braked through zero within this step
                nx = ny = nz = 0.0
                stopped = True
        n = math.sqrt(nx * nx + ny * ny + nz * nz)
        if n > v_max:
            f = v_max / n
            nx, ny, nz, n = nx * f, ny * f, nz * f, v_max
        sx, sy, sz = 0.5 * (vx + nx) * dt, 0.5 * (vy + ny) * dt, 0.5 * (vz + nz) * dt
        px, py, pz = px + sx, py + sy, pz + sz
        s += math.sqrt(sx * sx + sy * sy + sz * sz)
        if dt > 0:
            acc = ((nx - vx) / dt, (ny - vy) / dt, (nz - vz) / dt)
        else:
            acc = (0.0, 0.0, 0.0)
        rows.append((px, py, pz, nx, ny, nz, *acc, theta0 + ratio * s, ratio * n))
        vx, vy, vz = nx, ny, nz
    out = np.empty((len(rows) + 1, NX))
    out[0] = x
    if rows:
        out[1:] = rows
    return out
