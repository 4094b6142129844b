"""The racing cost J^i of paper Eq. 4 — defined once, symbolically, for every planner.

Per stage ``k = 0..K-1`` (on the state ``x[k+1]`` that input ``u[k]`` produces, and the opponent's position at
the same time)::

    J^i = sum_k  q_l e_l^2 + q_c(theta) |e_c|^2                 contouring and lag error (Romero et al. 2022)
               + q_jerk |j|^2 + q_dv_theta dv_theta^2            input regularisation
               + mu (v_theta_opp - v_theta)                      progress
               + [attacker] q_col max(0, r_col - |p - p_opp|)^2  collision penalty Omega (attacker only)
               + q_vel max(0, |v|^2 - v_max^2)^2                 velocity-limit penalty Psi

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
W_QC, W_QL, W_QJ, W_QDV, W_MU, W_QCOL, W_RCOL, W_QVEL, W_VMAX, W_VTHETA_OPP = range(10)
N_W = 10
DIST_SMOOTHING_M2 = 1e-6  # Omega uses sqrt(|p - p_opp|^2 + this): smooth at 0, m^2


def stage_terms(x, u, p_opp, track, w):
    """Symbolic terms of one stage: residuals ``e`` (10,), their weights ``q`` (10,) and the linear part ``l``;
    the stage cost is ``sum(q * e**2) + l``.

    ``x`` (11) state, ``u`` (4) input, ``p_opp`` (3) opponent position, ``track`` (13) local centre line,
    ``w`` (10) weights (layout ``W_*``). Works on CasADi SX or MX. The weights stay outside any square root,
    so derivatives in every input are finite even where a weight is zero.
    """
    p, v = x[0:3], x[3:6]
    theta, v_theta = x[THETA], x[VTHETA]
    d = theta - track[0]
    c0, c1, c2, c3 = track[1:4], track[4:7], track[7:10], track[10:13]
    p_d = c0 + d * (c1 + d * (c2 + d * c3))
    dp_d = c1 + d * (2.0 * c2 + 3.0 * d * c3)
    t = dp_d / ca.sqrt(ca.sumsqr(dp_d))
    err = p - p_d
    e_l = ca.dot(t, err)
    e_c = err - e_l * t
    dist = ca.sqrt(ca.sumsqr(p - p_opp) + DIST_SMOOTHING_M2)
    overlap = ca.fmax(0.0, w[W_RCOL] - dist)
    overspeed = ca.fmax(0.0, ca.sumsqr(v) - w[W_VMAX] ** 2)
    e = ca.vertcat(e_l, e_c, u[0:3], u[3], overlap, overspeed)
    q = ca.vertcat(w[W_QL], w[W_QC], w[W_QC], w[W_QC], w[W_QJ], w[W_QJ], w[W_QJ], w[W_QDV], w[W_QCOL], w[W_QVEL])
    lin = w[W_MU] * (w[W_VTHETA_OPP] - v_theta)
    return e, q, lin


def stage_cost(x, u, p_opp, track, w):
    """The stage cost of Eq. 4 (symbolic): ``sum(q * e**2) + l``."""
    e, q, lin = stage_terms(x, u, p_opp, track, w)
    return ca.dot(q, e * e) + lin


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
        gates = np.array([g.s for g in track.gates]) if track.gates else np.zeros(0)
        self._gate_s = gates

    # ------------------------------------------------------------------ parameters
    def track_params(self, theta: np.ndarray) -> np.ndarray:
        """(K, 13): the centre line's Taylor cubic at each ``theta`` (exact spline value and derivatives)."""
        out = np.empty((len(theta), N_TRACK))
        out[:, 0] = theta
        out[:, 1:] = self.track.taylor(theta).reshape(len(theta), 12)
        return out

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
        w = self.weights
        k = self.horizon
        weights = np.empty((k, N_W))
        weights[:, W_QC] = self.contour_weight(theta_guess)
        weights[:, W_QL] = w.q_l
        weights[:, W_QJ] = w.q_jerk
        weights[:, W_QDV] = w.q_dv_theta
        weights[:, W_MU] = w.mu
        weights[:, W_QCOL] = w.q_col if attacker else 0.0
        weights[:, W_RCOL] = r_col
        weights[:, W_QVEL] = w.q_vel
        weights[:, W_VMAX] = v_max
        weights[:, W_VTHETA_OPP] = v_theta_opp
        return StageContext(np.ascontiguousarray(p_opp, dtype=float), weights)

    # ------------------------------------------------------------------ evaluation
    def value(self, xs: np.ndarray, us: np.ndarray, ctx: StageContext) -> float:
        """J^i of a horizon: ``xs`` (K, 11) = x[1..K], ``us`` (K, 4) = u[0..K-1]."""
        (stage,) = self._value(xs, us, ctx.p_opp, self.track_params(xs[:, THETA]), ctx.weights)
        return float(np.sum(stage))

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
