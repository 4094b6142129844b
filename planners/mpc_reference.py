"""IPOPT on the very problem the Gauss-Newton SQP solves: the reference the MPC is tested against.

Same decision variables (inputs ``U``), same condensed linear dynamics, same cost expression
(``planners.cost.stage_terms``), same bounds. The track enters through the per-stage Taylor cubic
(``planners.cost``); IPOPT solves with it fixed, then it is re-centred at IPOPT's solution and the solve
repeated until ``theta`` stops moving, which is the exact-spline problem's stationary point. Too slow
for racing (tens of milliseconds, design.md §10); used by tests and benchmarks.
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np

from planners.cost import StageContext, stage_cost_function
from planners.dynamics import NU, NX, THETA
from planners.sqp import GaussNewtonSQP


@dataclass
class ReferenceSolution:
    us: np.ndarray
    xs: np.ndarray     # (K + 1, 11)
    cost: float        # exact cost (spline evaluated at the solution)
    recentrings: int
    status: str


def solve_with_ipopt(sqp: GaussNewtonSQP, x0: np.ndarray, us0: np.ndarray, ctx: StageContext,
                     tol: float = 1e-10, max_recentrings: int = 20) -> ReferenceSolution:
    """Solve ``min_U J`` s.t. the actuation limits with IPOPT, from the guess ``us0``."""
    k = sqp.k
    u = ca.MX.sym("U", k * NU)
    track_p = ca.MX.sym("track", k, 13)
    xs = ca.reshape(ca.DM(sqp.sx) @ x0 + ca.DM(sqp.su) @ u, NX, k)  # column k = x[k+1]
    us = ca.reshape(u, NU, k)
    stage = stage_cost_function().map(k)
    cost = ca.sum2(stage(xs, us, ca.DM(ctx.p_opp.T), track_p.T, ca.DM(ctx.weights.T)))
    c_rows = ca.DM(sqp._c) @ u
    lb, ub = sqp.state_bounds(x0)
    free = (sqp.sx @ x0)[(np.arange(k)[:, None] * NX + sqp._idx[None, :]).ravel()]  # bounded rows of Sx x0
    nlp = {"x": u, "p": ca.vec(track_p), "f": cost, "g": c_rows}
    opts = {"ipopt.print_level": 0, "print_time": False, "ipopt.tol": tol, "ipopt.max_iter": 3000,
            "ipopt.acceptable_tol": tol, "ipopt.mu_strategy": "adaptive"}
    solver = ca.nlpsol("mpc_reference", "ipopt", nlp, opts)
    ulb, uub = sqp.limits.input_bounds()
    guess = sqp.make_feasible(x0, us0).ravel()
    theta = sqp.rollout(x0, guess.reshape(k, NU))[:, THETA]
    status = ""
    rounds = 0
    for rounds in range(1, max_recentrings + 1):  # noqa: B007 - reported
        params = sqp.cost.track_params(theta)
        sol = solver(x0=guess, p=ca.vec(ca.DM(params)),
                     lbx=np.tile(ulb, k), ubx=np.tile(uub, k), lbg=lb.ravel() - free, ubg=ub.ravel() - free)
        status = solver.stats()["return_status"]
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
