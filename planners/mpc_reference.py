"""IPOPT on the very problem the Gauss-Newton SQP solves: the reference the MPC is tested against.

Same decision variables (inputs ``U``), same condensed linear dynamics, same cost expression
(``planners.cost.stage_cost``), same bounds. The track enters through the per-stage Taylor cubic
(``planners.cost``); IPOPT solves with it fixed, then it is re-centred at IPOPT's solution and the solve
repeated until ``theta`` stops moving, which is the exact-spline problem's stationary point. Too slow
for racing (tens of milliseconds, design.md §10); used by tests and benchmarks.
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np

from planners.cost import N_TRACK, N_W, StageContext, stage_cost_function
from planners.dynamics import NU, NX, THETA
from planners.sqp import GaussNewtonSQP


@dataclass
class ReferenceSolution:
    us: np.ndarray
    xs: np.ndarray     # (K + 1, 11)
    cost: float        # exact cost (spline evaluated at the solution)
    recentrings: int
    status: str


class IpoptReference:
    """An IPOPT solver for one SQP's problem shape, built once; everything that changes is a parameter."""

    def __init__(self, sqp: GaussNewtonSQP, tol: float = 1e-10):
        self.sqp = sqp
        k = sqp.k
        u = ca.MX.sym("U", k * NU)
        x0 = ca.MX.sym("x0", NX)
        track_p = ca.MX.sym("track", N_TRACK, k)
        p_opp = ca.MX.sym("p_opp", 3, k)
        weights = ca.MX.sym("w", N_W, k)
        xs = ca.reshape(ca.DM(sqp.sx) @ x0 + ca.DM(sqp.su) @ u, NX, k)  # column k = x[k+1]
        cost = ca.sum2(stage_cost_function().map(k)(xs, ca.reshape(u, NU, k), p_opp, track_p, weights))
        params = ca.vertcat(x0, ca.vec(track_p), ca.vec(p_opp), ca.vec(weights))
        opts = {"ipopt.print_level": 0, "print_time": False, "ipopt.tol": tol, "ipopt.max_iter": 3000,
                "ipopt.acceptable_tol": tol, "ipopt.mu_strategy": "adaptive", "ipopt.sb": "yes",
                "expand": True}
        self._solver = ca.nlpsol("mpc_reference", "ipopt", {"x": u, "p": params, "f": cost,
                                                            "g": ca.DM(sqp._c) @ u}, opts)
        self._rows = (np.arange(k)[:, None] * NX + sqp._idx[None, :]).ravel()

    def solve(self, x0: np.ndarray, us0: np.ndarray, ctx: StageContext, max_recentrings: int = 20) -> ReferenceSolution:
        """Solve ``min_U J`` s.t. the actuation limits from the guess ``us0``."""
        sqp, k = self.sqp, self.sqp.k
        lb, ub = sqp.state_bounds(x0)
        free = (sqp.sx @ x0)[self._rows]  # the bounded rows of Sx x0
        ulb, uub = sqp.limits.input_bounds()
        guess = sqp.make_feasible(x0, us0).ravel()
        theta = sqp.rollout(x0, guess.reshape(k, NU))[:, THETA]
        status, rounds = "", 0
        for rounds in range(1, max_recentrings + 1):  # noqa: B007 - reported
            params = np.concatenate([x0, sqp.cost.track_params(theta).ravel(), ctx.p_opp.ravel(),
                                     ctx.weights.ravel()])
            sol = self._solver(x0=guess, p=params, lbx=np.tile(ulb, k), ubx=np.tile(uub, k),
                               lbg=lb.ravel() - free, ubg=ub.ravel() - free)
            status = self._solver.stats()["return_status"]
            guess = np.array(sol["x"]).ravel()
            new_theta = sqp.rollout(x0, guess.reshape(k, NU))[:, THETA]
            moved = float(np.max(np.abs(new_theta - theta)))
            theta = new_theta
            if moved < 1e-9:
                break
        us_opt = guess.reshape(k, NU)
        xs_opt = sqp.rollout(x0, us_opt)
        return ReferenceSolution(us_opt, np.vstack([x0[None], xs_opt]), sqp.cost.value(xs_opt, us_opt, ctx), rounds,
                                 status)


def solve_with_ipopt(sqp: GaussNewtonSQP, x0: np.ndarray, us0: np.ndarray, ctx: StageContext,
                     tol: float = 1e-10, max_recentrings: int = 20) -> ReferenceSolution:
    """One-off solve (builds the solver, cached per SQP instance and tolerance)."""
    cache = sqp.__dict__.setdefault("_ipopt_reference", {})
    if tol not in cache:
        cache[tol] = IpoptReference(sqp, tol)
    return cache[tol].solve(x0, us0, ctx, max_recentrings)
