"""Gauss-Newton SQP for one player's contouring problem (paper Eq. 2 with a fixed opponent, i.e. Eq. 3).

Decision variables are the inputs ``U = u[0..K-1]`` (4K); states follow exactly from the linear model,
``X = Sx x0 + Su U`` (condensing). The cost ``|r(X, U)|^2 + l(X)`` (``planners.cost``) is linearised at each
iterate; the step solves the convex QP

    min_d  1/2 d^T (2 J^T J + rho I) d + g^T d   s.t.  u_lb <= U + d <= u_ub,  x_lb <= X + Su d <= x_ub

(the actuation limits ``h(u) >= 0``) with the exact active-set solver of ``planners.qp``, warm-started, then an
Armijo backtracking line search on the exact cost. Iterates stay feasible: the warm start is first made feasible by a
saturating rollout, and the feasible set is convex. If the initial state already violates a state bound
(noise), that bound is relaxed for the first stages to what the rate limits can reach.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from planners.cost import W_QDV, W_QJ, RacingCost, StageContext
from planners.dynamics import NU, NX, ActuationLimits, PointMassModel
from planners.plan import PlanStatus
from planners.planner_config import SQPSettings
from planners.qp import DenseQP

#: Residual rows (planners.cost.stage_terms) that depend on the states; rows 4-7 are sqrt(q) * u.
_STATE_RESIDUALS = np.array([0, 1, 2, 3, 8, 9])
#: The state components the residuals and the linear term depend on (position, velocity, progress, its rate).
_COST_STATES = np.array([0, 1, 2, 3, 4, 5, 9, 10])


@dataclass
class SQPResult:
    us: np.ndarray        # (K, 4)
    xs: np.ndarray        # (K + 1, 11), x[0] = x0
    cost: float
    iterations: int
    status: PlanStatus
    message: str = ""


def condensed_hessian(j_xx_cost: np.ndarray, j_uu: np.ndarray, su_cost: np.ndarray, su_cost3: np.ndarray
                      ) -> np.ndarray:
    """``d^2 J / dU^2`` of ``J = sum_k l_k(x_k(U), u_k)`` with the states affine in ``U`` (``x = Sx x0 + Su U``) and
    no state-input cross terms: ``Su_C^T blockdiag(l_xx) Su_C + blockdiag(l_uu)`` (4K, 4K).

    ``j_xx_cost`` (K, c, c): per-stage Hessians in the state components the cost involves (``_COST_STATES``);
    ``su_cost`` (K c, 4K) and ``su_cost3`` (K, c, 4K) those rows of ``Su``; ``j_uu`` (K, 4, 4). The one
    condensation of the exact Hessian: the SQP's Newton model and the game's Jacobian blocks both use it.
    """
    k, c, _ = j_xx_cost.shape
    n = su_cost.shape[1]
    own = su_cost.T @ np.matmul(j_xx_cost, su_cost3).reshape(k * c, n)
    stage = np.arange(k)
    own.reshape(k, NU, k, NU)[stage, :, stage, :] += j_uu
    return own


class GaussNewtonSQP:
    """Solver for ``min_U J(X(U), U)`` subject to the actuation limits; one instance per problem shape."""

    def __init__(self, model: PointMassModel, limits: ActuationLimits, cost: RacingCost, settings: SQPSettings):
        self.model = model
        self.limits = limits
        self.cost = cost
        self.settings = settings
        k = model.horizon
        self.k = k
        self.sx, self.su = model.condensed
        self._su3 = self.su.reshape(k, NX, k * NU)
        self._su3_cost = np.ascontiguousarray(self._su3[:, _COST_STATES, :])
        self._su_cost = self._su3_cost.reshape(-1, k * NU)
        if settings.exact_hessian:
            cost.load_game_kernels()  # the Hessian kernels, at construction rather than in the first solve
        self._idx = limits.constrained_states()
        rows = (np.arange(k)[:, None] * NX + self._idx[None, :]).ravel()
        self._c = np.ascontiguousarray(self.su[rows])
        self._ulb, self._uub = limits.input_bounds()
        xlb, xub = limits.state_bounds()
        self._xlb, self._xub = xlb[self._idx], xub[self._idx]
        dt = model.dt
        self._rate = np.array([limits.jerk_max * dt] * 3 + [limits.dv_theta_max * dt])
        n = k * NU
        self._qp = DenseQP(n, self._c, settings.qp_eps_abs)
        self._ulb_all, self._uub_all = np.tile(self._ulb, k), np.tile(self._uub, k)
        self._diag = np.diag_indices(n)

    # ------------------------------------------------------------------ constraints
    def state_bounds(self, x0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(K, 4) lower/upper bounds of the constrained states, relaxed where x0 starts outside them."""
        c0 = x0[self._idx]
        steps = np.arange(1, self.k + 1)[:, None] * self._rate[None, :]
        lb = np.minimum(self._xlb[None, :], c0[None, :] + steps)
        ub = np.maximum(self._xub[None, :], c0[None, :] - steps)
        return lb, ub

    def rollout(self, x0: np.ndarray, us: np.ndarray) -> np.ndarray:
        """States x[1..K] as (K, 11)."""
        return (self.sx @ x0 + self.su @ us.ravel()).reshape(self.k, NX)

    def make_feasible(self, x0: np.ndarray, us: np.ndarray) -> np.ndarray:
        """Clip ``us`` to the input box and, stage by stage, to inputs that keep the states in bounds."""
        us = np.clip(us, self._ulb, self._uub)
        lb, ub = self.state_bounds(x0)
        xs = self.rollout(x0, us)
        c = xs[:, self._idx]
        if np.all(c >= lb - 1e-9) and np.all(c <= ub + 1e-9):
            return us
        dt = self.model.dt
        us = us.copy()
        cur = x0[self._idx].copy()  # accelerations and v_theta are pure integrators of the inputs
        for k in range(self.k):
            lo = np.maximum(self._ulb, (lb[k] - cur) / dt)
            hi = np.minimum(self._uub, (ub[k] - cur) / dt)
            us[k] = np.clip(us[k], lo, np.maximum(lo, hi))
            cur = cur + us[k] * dt
        return us

    # ------------------------------------------------------------------ solve
    def solve(self, x0: np.ndarray, us_guess: np.ndarray, ctx: StageContext, max_iterations: int,
              time_budget_s: float | None = None) -> SQPResult:
        start = time.perf_counter()
        budget = self.settings.time_budget_s if time_budget_s is None else time_budget_s
        s = self.settings
        us = self.make_feasible(x0, us_guess)
        xs = self.rollout(x0, us)
        cost = self.cost.value(xs, us, ctx)
        if not np.isfinite(cost):
            return SQPResult(us, self._with_x0(x0, xs), cost, 0, PlanStatus.FAILED, "cost is not finite")
        lb, ub = self.state_bounds(x0)
        status, message = PlanStatus.MAX_ITER, ""
        iterations = 0
        for iterations in range(1, max_iterations + 1):
            c_now = xs[:, self._idx]
            step = None
            if s.exact_hessian:
                # Newton where the exact Hessian is positive definite (the QP's Cholesky succeeds), else
                # Gauss-Newton, which neglects the track's curvature and crawled near some minima. (Raising the
                # negative curvature to a floor, or shifting the whole Hessian, measured slower in MPG's crash.)
                grad, hess = self.newton_model(xs, us, ctx)
                step = self._qp_step(hess, grad, us, (lb - c_now).ravel(), (ub - c_now).ravel())
            if step is None:
                grad, hess = self.linearise(xs, us, ctx)
                step = self._qp_step(hess, grad, us, (lb - c_now).ravel(), (ub - c_now).ravel())
            if step is None:
                if iterations == 1:
                    return SQPResult(us, self._with_x0(x0, xs), cost, iterations, PlanStatus.FAILED,
                                     "the QP subproblem failed")
                status, message = PlanStatus.MAX_ITER, "QP subproblem failed; kept the last iterate"
                break
            if np.max(np.abs(step)) < s.step_tolerance:
                status = PlanStatus.OK
                break
            slope = float(grad @ step.ravel())
            if -slope < s.cost_tolerance * (1.0 + abs(cost)):
                status = PlanStatus.OK  # the model predicts no meaningful decrease: stationary
                break
            alpha, accepted = 1.0, False
            for _ in range(s.line_search_steps + 1):
                us_try = us + alpha * step
                xs_try = self.rollout(x0, us_try)
                cost_try = self.cost.value(xs_try, us_try, ctx)
                if np.isfinite(cost_try) and cost_try <= cost + 1e-4 * alpha * min(slope, 0.0):
                    accepted = True
                    break
                alpha *= 0.5
            if not accepted:
                status, message = PlanStatus.OK, "no descent along the QP step: stationary to line-search accuracy"
                break
            decrease = cost - cost_try
            us, xs, cost = us_try, xs_try, cost_try
            if alpha * np.max(np.abs(step)) < s.step_tolerance or decrease < s.cost_tolerance * (1.0 + abs(cost)):
                status = PlanStatus.OK
                break
            if time.perf_counter() - start > budget:
                status, message = PlanStatus.TIME_LIMIT, f"time budget {budget * 1e3:.0f} ms reached"
                break
        return SQPResult(us, self._with_x0(x0, xs), cost, iterations, status, message)

    def linearise(self, xs: np.ndarray, us: np.ndarray, ctx: StageContext) -> tuple[np.ndarray, np.ndarray]:
        """Gradient (4K,) of the cost in ``U`` at ``(xs = x[1..K], us)`` and its regularised Gauss-Newton
        Hessian ``2 J^T J + rho I`` (4K, 4K), ``J`` the residuals' Jacobian through the condensed dynamics."""
        r, r_x, r_u, l_x = self.cost.gauss_newton(xs, us, ctx)
        # Only the state-dependent residual rows go through the condensed dynamics (the input rows sqrt(q) u
        # have r_x = 0 and their J^T J is a constant diagonal, added below), and only through the state
        # components the cost involves (r_x's other columns are zero): J_s = r_x[:, S, C] Su[C].
        jac = np.matmul(r_x[:, _STATE_RESIDUALS[:, None], _COST_STATES[None, :]], self._su3_cost)  # (K, 6, 4K)
        state_rows = jac.reshape(-1, self.k * NU)
        grad = 2.0 * (state_rows.T @ r[:, _STATE_RESIDUALS].ravel()) + self.su.T @ l_x.ravel()
        grad += 2.0 * np.einsum("kri,kr->ki", r_u, r).ravel()  # the inputs' own rows: d r_k / d u_k
        hess = 2.0 * (state_rows.T @ state_rows)
        q_input = np.empty((self.k, NU))
        q_input[:, :3] = ctx.weights[:, W_QJ, None]
        q_input[:, 3] = ctx.weights[:, W_QDV]
        hess[self._diag] += 2.0 * q_input.ravel() + self.settings.regularisation
        return grad, hess

    def newton_model(self, xs: np.ndarray, us: np.ndarray, ctx: StageContext) -> tuple[np.ndarray, np.ndarray]:
        """Gradient (4K,) of the cost in ``U`` and its exact Hessian (4K, 4K) plus the regularisation, at
        ``(xs = x[1..K], us)``; not necessarily positive definite."""
        j_x, j_u, j_xx, _, j_uu, _ = self.cost.hessians(xs, us, ctx)
        grad = self.su.T @ j_x.ravel() + j_u.ravel()
        hess = condensed_hessian(j_xx[:, _COST_STATES[:, None], _COST_STATES[None, :]], j_uu,
                                 self._su_cost, self._su3_cost)
        hess[self._diag] += self.settings.regularisation
        return grad, hess

    def _qp_step(self, hess, grad, us, c_lb, c_ub) -> np.ndarray | None:
        u = us.ravel()
        step = self._qp.solve(grad, c_lb, c_ub, self._ulb_all - u, self._uub_all - u, h=hess)
        return None if step is None else step.reshape(self.k, NU)

    @staticmethod
    def _with_x0(x0, xs):
        return np.vstack([x0[None, :], xs])
