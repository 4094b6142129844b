"""The racing cost J^i of paper Eq. 4 — defined once, symbolically, for every planner.

Per stage ``k = 0..K-1`` (on the state ``x[k+1]`` that input ``u[k]`` produces, and the opponent's position at
the same time)::

    J^i = sum_k  q_l e_l^2 + q_c(theta) |e_c|^2                 contouring and lag error (Romero et al. 2022)
               + q_jerk |j|^2 + q_dv_theta dv_theta^2            input regularisation
               + mu (v_theta_opp - v_theta)                      progress
               + [attacker] q_col S(max(0, r_col - |p - p_opp|))    collision penalty Omega (attacker only)
               + q_vel S(max(0, |v|^2 - v_max^2))                  velocity-limit penalty Psi

The paper leaves the shapes of Omega and Psi open; ``S`` (:func:`smoothed_square`) is the square, made twice
continuously differentiable at zero over a small width, which the game's Newton method (planners.mpg) needs.

with ``e = p - p_d(theta)``, ``t = p_d'(theta) / |p_d'(theta)|``, lag ``e_l = t . e`` and contouring
``e_c = e - e_l t``. Everything but the progress term is a sum of squares, so the cost is written as
``sum_i q_i e_i^2 + l`` with a residual vector ``e`` (10 per stage), its weights ``q`` and a linear part ``l``:
the MPC's Gauss-Newton SQP uses ``r = sqrt(q) e`` and its Jacobians, the game (MPG) and the IPOPT reference
differentiate the same expression twice.

The track enters as parameters, not as code, so one compiled function serves every track: per stage the
centre line's Taylor cubic ``p_d(theta) = c0 + c1 d + c2 d^2 + c3 d^3`` with ``d = theta - theta_bar``.
:meth:`RacingCost.track_params` fills it from the arc-length spline at ``theta_bar``; evaluated with
``theta_bar`` equal to the current ``theta``, value and first three derivatives in ``theta`` are exactly
those of the spline. ``q_c(theta)`` is scheduled: raised near gates, evaluated at the start of each solve.
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np

from planners.dynamics import NU, NX, THETA, VTHETA
from planners.planner_config import CostWeights
from planners.track import Track

N_TRACK = 13     # theta_bar, c0(3), c1(3), c2(3), c3(3)
N_RES = 10       # residuals per stage
# Stage weight vector layout.
W_QC, W_QL, W_QJ, W_QDV, W_MU, W_QCOL, W_RCOL, W_QVEL, W_VMAX, W_VTHETA_OPP, W_DCOL, W_DVEL = range(12)
N_W = 12
DIST_SMOOTHING_M2 = 1e-6  # Omega uses sqrt(|p - p_opp|^2 + this): smooth at 0, m^2


def smoothed_square(m, delta):
    """The penalty shape of Omega and Psi: ``m^2`` made twice continuously differentiable at ``m = 0``.

    ``m^3 / (3 delta)`` for ``0 <= m < delta``, ``m^2 - delta m + delta^2 / 3`` beyond (value, slope and
    curvature agree at ``delta``). A plain ``max(0, m)^2`` has a curvature jump where a drone reaches its
    speed limit or the collision radius, and the game's Newton method (planners.mpg) crawls along such kinks.
    """
    return ca.if_else(m < delta, m**3 / (3.0 * delta), m * m - delta * m + delta * delta / 3.0)


def _smoothed_root(m, delta):
    """``sqrt(smoothed_square(m, delta))`` with finite derivatives at ``m = 0`` (a Gauss-Newton residual)."""
    below = m * ca.sqrt(m / (3.0 * delta) + 1e-12)
    return ca.if_else(m < delta, below, ca.sqrt(m * m - delta * m + delta * delta / 3.0))


def _penalty_arguments(x, p_opp, w):
    dist = ca.sqrt(ca.sumsqr(x[0:3] - p_opp) + DIST_SMOOTHING_M2)
    overlap = ca.fmax(0.0, w[W_RCOL] - dist)                    # m inside the planned collision radius
    overspeed = ca.fmax(0.0, ca.sumsqr(x[3:6]) - w[W_VMAX] ** 2)  # m^2/s^2 over the planned speed
    return overlap, overspeed


def stage_terms(x, u, p_opp, track, w):
    """Symbolic terms of one stage: residuals ``e`` (10,), their weights ``q`` (10,) and the linear part ``l``;
    the stage cost is ``sum(q * e**2) + l`` (the last two residuals are square roots of the smoothed penalties,
    which :func:`stage_cost` evaluates directly).

    ``x`` (11) state, ``u`` (4) input, ``p_opp`` (3) opponent position, ``track`` (13) local centre line,
    ``w`` (10) weights (layout ``W_*``). Works on CasADi SX or MX. The weights stay outside any square root,
    so derivatives in every input are finite even where a weight is zero.
    """
    p = x[0:3]
    theta, v_theta = x[THETA], x[VTHETA]
    d = theta - track[0]
    c0, c1, c2, c3 = track[1:4], track[4:7], track[7:10], track[10:13]
    p_d = c0 + d * (c1 + d * (c2 + d * c3))
    dp_d = c1 + d * (2.0 * c2 + 3.0 * d * c3)
    t = dp_d / ca.sqrt(ca.sumsqr(dp_d))
    err = p - p_d
    e_l = ca.dot(t, err)
    e_c = err - e_l * t
    overlap, overspeed = _penalty_arguments(x, p_opp, w)
    e = ca.vertcat(e_l, e_c, u[0:3], u[3], _smoothed_root(overlap, w[W_DCOL]), _smoothed_root(overspeed, w[W_DVEL]))
    q = ca.vertcat(w[W_QL], w[W_QC], w[W_QC], w[W_QC], w[W_QJ], w[W_QJ], w[W_QJ], w[W_QDV], w[W_QCOL], w[W_QVEL])
    lin = w[W_MU] * (w[W_VTHETA_OPP] - v_theta)
    return e, q, lin


def stage_cost(x, u, p_opp, track, w):
    """The stage cost of Eq. 4 (symbolic): the quadratic terms of :func:`stage_terms`, the two smoothed
    penalties evaluated directly (no square root: exact second derivatives everywhere), the progress term."""
    e, q, lin = stage_terms(x, u, p_opp, track, w)
    overlap, overspeed = _penalty_arguments(x, p_opp, w)
    quadratic = ca.dot(q[:8], e[:8] * e[:8])
    return (quadratic + w[W_QCOL] * smoothed_square(overlap, w[W_DCOL])
            + w[W_QVEL] * smoothed_square(overspeed, w[W_DVEL]) + lin)


def residual_weights(weights: np.ndarray) -> np.ndarray:
    """Numeric ``q`` of :func:`stage_terms` from stage weight rows (K, 10) -> (K, 10)."""
    idx = [W_QL, W_QC, W_QC, W_QC, W_QJ, W_QJ, W_QJ, W_QDV, W_QCOL, W_QVEL]
    return weights[:, idx]


def stage_symbols():
    """Fresh SX symbols ``(x, u, p_opp, track, w)`` for one stage."""
    return (ca.SX.sym("x", NX), ca.SX.sym("u", NU), ca.SX.sym("p_opp", 3), ca.SX.sym("track", N_TRACK),
            ca.SX.sym("w", N_W))


def stage_cost_function() -> ca.Function:
    """``stage(x, u, p_opp, track, w) -> J_k``, the stage cost."""
    args = stage_symbols()
    return ca.Function("stage_cost", list(args), [stage_cost(*args)], ["x", "u", "p_opp", "track", "w"], ["J"])


def stage_residual_function() -> ca.Function:
    """``(x, u, p_opp, track, w) -> (e, q, l)``: the stage's unweighted residuals, weights and linear part."""
    args = stage_symbols()
    return ca.Function("stage_terms", list(args), list(stage_terms(*args)), ["x", "u", "p_opp", "track", "w"],
                       ["e", "q", "l"])


def stage_gauss_newton_function() -> ca.Function:
    """``(x, u, p_opp, track, w) -> (e, de/dx, de/du, dl/dx)``, all dense, residuals unweighted."""
    args = stage_symbols()
    x, u = args[0], args[1]
    e, _, lin = stage_terms(*args)
    outs = [e, ca.jacobian(e, x), ca.jacobian(e, u), ca.gradient(lin, x)]
    return ca.Function("stage_gn", list(args), [ca.densify(o) for o in outs],
                       ["x", "u", "p_opp", "track", "w"], ["e", "e_x", "e_u", "l_x"])


def stage_gradient_function() -> ca.Function:
    """``(x, u, p_opp, track, w) -> (dJ/dx, dJ/du)`` of the stage cost: a player's KKT stationarity terms."""
    args = stage_symbols()
    x, u = args[0], args[1]
    j = stage_cost(*args)
    return ca.Function("stage_grad", list(args), [ca.densify(ca.gradient(j, x)), ca.densify(ca.gradient(j, u))],
                       ["x", "u", "p_opp", "track", "w"], ["j_x", "j_u"])


def stage_hessian_function() -> ca.Function:
    """``(x, u, p_opp, track, w) -> (J_x, J_u, J_xx, J_xu, J_uu, J_xp)``: gradient and exact second derivatives
    of the stage cost, ``J_xp`` the mixed derivative in the state and the opponent's position (the coupling of
    the game)."""
    args = stage_symbols()
    x, u, p_opp = args[0], args[1], args[2]
    j = stage_cost(*args)
    j_x, j_u = ca.gradient(j, x), ca.gradient(j, u)
    outs = [j_x, j_u, ca.jacobian(j_x, x), ca.jacobian(j_x, u), ca.jacobian(j_u, u), ca.jacobian(j_x, p_opp)]
    return ca.Function("stage_hess", list(args), [ca.densify(o) for o in outs], ["x", "u", "p_opp", "track", "w"],
                       ["j_x", "j_u", "j_xx", "j_xu", "j_uu", "j_xp"])


@dataclass(frozen=True)
class StageContext:
    """Everything but the decision variables that a horizon's cost needs, per stage (K rows each)."""

    p_opp: np.ndarray    # (K, 3) opponent positions at t_1..t_K
    weights: np.ndarray  # (K, 10) stage weights


class RacingCost:
    """Numeric side of the cost: stage parameters from a track and weights, and fast evaluation."""

    def __init__(self, track: Track, weights: CostWeights, horizon: int):
        from planners.casadi_fast import FastFunction, compile_function

        self.track = track
        self.weights = weights
        self.horizon = horizon
        self._value = FastFunction(compile_function(stage_cost_function().map(horizon)))
        self._gn = FastFunction(compile_function(stage_gauss_newton_function().map(horizon)))
        self._grad = None  # the game's kernels: compiled (or loaded) by load_game_kernels, else on first use
        self._hess = None
        gates = np.array([g.s for g in track.gates]) if track.gates else np.zeros(0)
        self._gate_s = gates

    # ------------------------------------------------------------------ parameters
    def track_params(self, theta: np.ndarray) -> np.ndarray:
        """(K, 13): the centre line's Taylor cubic at each ``theta`` (exact spline value and derivatives)."""
        return self.track.taylor_rows(theta)

    def contour_weight(self, theta: np.ndarray) -> np.ndarray:
        """q_c(theta): the contouring weight, raised with a Gaussian profile around each gate."""
        w = self.weights
        if len(self._gate_s) == 0 or w.q_c_gate_gain == 0.0:
            return np.full(np.shape(theta), w.q_c)
        length = self.track.length
        delta = (np.asarray(theta)[:, None] - self._gate_s[None, :] + 0.5 * length) % length - 0.5 * length
        bump = np.exp(-0.5 * (delta / w.q_c_gate_width_m) ** 2).max(axis=1)
        return w.q_c * (1.0 + w.q_c_gate_gain * bump)

    def context(self, theta_guess: np.ndarray, p_opp: np.ndarray, *, attacker: bool, v_max: float,
                r_col: float, v_theta_opp: np.ndarray | float = 0.0) -> StageContext:
        """Stage context for a solve: ``theta_guess`` (K,) schedules q_c; ``p_opp`` (K, 3) the opponent."""
        weights = self.weight_rows(np.asarray(theta_guess)[None], np.array([attacker]), np.array([v_max]), r_col,
                                   np.broadcast_to(np.asarray(v_theta_opp, dtype=float), (1, len(theta_guess))))[0]
        return StageContext(np.ascontiguousarray(p_opp, dtype=float), weights)

    def weight_rows(self, theta: np.ndarray, attacker: np.ndarray, v_max: np.ndarray, r_col: float,
                    v_theta_opp: np.ndarray | float = 0.0) -> np.ndarray:
        """Stage weights (B, S, 12) for B horizons of S stages: ``theta`` (B, S) schedules q_c, ``attacker``
        (B,) switches the collision term, ``v_max`` (B,) is each horizon's planned speed limit."""
        w = self.weights
        b, n = theta.shape
        weights = np.empty((b, n, N_W))
        weights[:, :, W_QC] = self.contour_weight(theta.ravel()).reshape(b, n)
        weights[:, :, W_QL] = w.q_l
        weights[:, :, W_QJ] = w.q_jerk
        weights[:, :, W_QDV] = w.q_dv_theta
        weights[:, :, W_MU] = w.mu
        weights[:, :, W_QCOL] = np.where(np.asarray(attacker, dtype=bool), w.q_col, 0.0)[:, None]
        weights[:, :, W_RCOL] = r_col
        weights[:, :, W_QVEL] = w.q_vel
        weights[:, :, W_VMAX] = np.asarray(v_max, dtype=float)[:, None]
        weights[:, :, W_VTHETA_OPP] = v_theta_opp
        weights[:, :, W_DCOL] = w.collision_smoothing_m
        weights[:, :, W_DVEL] = w.speed_smoothing_m2_s2
        return weights

    # ------------------------------------------------------------------ evaluation
    def value(self, xs: np.ndarray, us: np.ndarray, ctx: StageContext) -> float:
        """J^i of a horizon: ``xs`` (K, 11) = x[1..K], ``us`` (K, 4) = u[0..K-1]."""
        return float(np.sum(self.stage_values(xs, us, ctx)))

    def stage_values(self, xs: np.ndarray, us: np.ndarray, ctx: StageContext) -> np.ndarray:
        """The stage costs (K,) of a horizon."""
        (stage,) = self._value(xs, us, ctx.p_opp, self.track_params(xs[:, THETA]), ctx.weights)
        return stage.ravel().copy()

    def gauss_newton(self, xs: np.ndarray, us: np.ndarray, ctx: StageContext):
        """Residuals and Jacobians per stage: ``r (K, 10)``, ``r_x (K, 10, 11)``, ``r_u (K, 10, 4)``, ``l_x (K, 11)``.

        Returned arrays are fresh copies.
        """
        k = self.horizon
        e, e_x, e_u, l_x = self._gn(xs, us, ctx.p_opp, self.track_params(xs[:, THETA]), ctx.weights)
        root = np.sqrt(residual_weights(ctx.weights))  # (K, 10), computed here: no sqrt(0) in the AD graph
        # CasADi column-major: e_x is 10 x (11K), i.e. memory (11K, 10) -> (K, 11, 10) -> transpose.
        r_x = e_x.reshape(k, NX, N_RES).transpose(0, 2, 1) * root[:, :, None]
        r_u = e_u.reshape(k, NU, N_RES).transpose(0, 2, 1) * root[:, :, None]
        return e * root, r_x, r_u, l_x.copy()

    def load_game_kernels(self) -> None:
        """Compile (first time on this machine, ~0.3 s) or load the cached gradient and Hessian kernels the game
        needs, so that a planner pays it at construction and not inside its first timed planning step."""
        from planners.casadi_fast import FastFunction, compile_function

        if self._grad is None:
            self._grad = FastFunction(compile_function(stage_gradient_function().map(self.horizon)))
        if self._hess is None:
            self._hess = FastFunction(compile_function(stage_hessian_function().map(self.horizon)))

    def gradients(self, xs: np.ndarray, us: np.ndarray, ctx: StageContext) -> tuple[np.ndarray, np.ndarray]:
        """Per-stage ``dJ/dx`` (K, 11) and ``dJ/du`` (K, 4) at ``(xs = x[1..K], us)`` (fresh arrays)."""
        if self._grad is None:
            self.load_game_kernels()
        j_x, j_u = self._grad(xs, us, ctx.p_opp, self.track_params(xs[:, THETA]), ctx.weights)
        return j_x.copy(), j_u.copy()

    def hessians(self, xs: np.ndarray, us: np.ndarray, ctx: StageContext):
        """Per-stage gradient and exact second derivatives: ``j_x (K, 11)``, ``j_u (K, 4)``, ``j_xx (K, 11, 11)``,
        ``j_xu (K, 11, 4)``, ``j_uu (K, 4, 4)``, ``j_xp (K, 11, 3)`` (fresh arrays)."""
        if self._hess is None:
            self.load_game_kernels()
        k = self.horizon
        j_x, j_u, j_xx, j_xu, j_uu, j_xp = self._hess(xs, us, ctx.p_opp, self.track_params(xs[:, THETA]),
                                                      ctx.weights)
        # CasADi is column-major: an (r x c K) output is memory (c K, r) -> (K, c, r) -> transpose to (K, r, c).
        return (j_x.copy(), j_u.copy(), j_xx.reshape(k, NX, NX).transpose(0, 2, 1).copy(),
                j_xu.reshape(k, NU, NX).transpose(0, 2, 1).copy(), j_uu.reshape(k, NU, NU).transpose(0, 2, 1).copy(),
                j_xp.reshape(k, 3, NX).transpose(0, 2, 1).copy())
