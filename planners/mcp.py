"""A mixed complementarity problem solver: semismooth Newton on the Fischer-Burmeister reformulation.

Problem (MCP): find ``z`` with ``lb <= z <= ub`` and, for every ``i``,

    z_i = lb_i  =>  F_i(z) >= 0,      z_i = ub_i  =>  F_i(z) <= 0,      lb_i < z_i < ub_i  =>  F_i(z) = 0

(bounds may be infinite: a free variable asks ``F_i = 0``). This is the KKT system of an optimisation problem
or, stacked over players, of a Nash equilibrium problem.

Method (the PATH family, De Luca-Facchinei-Kanzow 1996 with Billups' box extension): with
``phi(a, b) = a + b - sqrt(a^2 + b^2)`` (zero iff ``a >= 0, b >= 0, ab = 0``) the MCP is ``Phi(z) = 0`` for

    Phi_i = F_i                                   both bounds infinite
    Phi_i = phi(z_i - lb_i, F_i)                  lower bound only
    Phi_i = -phi(ub_i - z_i, -F_i)                upper bound only
    Phi_i = phi(z_i - lb_i, -phi(ub_i - z_i, -F_i))  both bounds

``Phi`` is semismooth; its generalised Jacobian is ``diag(Da) + diag(Db) J``. Each iteration takes the Newton
step ``(diag(Da) + diag(Db) J) d = -Phi``, globalised by an Armijo line search on the merit
``Psi = |Phi|^2 / 2``. Rows where ``Db`` vanishes (a variable held at a bound, an inactive constraint's
multiplier) only fix ``d_i``; they are eliminated before the linear solve, which therefore involves only the
"free" part of the problem: for a game's KKT system that is the decisions and the active constraints'
multipliers. A singular or non-descending Newton system falls back to a Levenberg-Marquardt step on ``Psi``,
and a failed line search to the steepest-descent step.

Convergence is declared on the natural residual ``|z - clip(z - F(z), lb, ub)|_inf`` (zero iff ``z`` solves
the MCP), the measure reported as ``MCPResult.residual``.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from scipy.linalg import lapack

ArrayFn = Callable[[np.ndarray], np.ndarray]

_ARMIJO = 1e-4
_BACKTRACK = 0.5
_ELIMINATE = 1e-9     # rows with Db <= this * Da are held (d_i = -Phi_i / Da_i) rather than solved for


@dataclass
class MCPResult:
    z: np.ndarray          # the solution; if not solved, the iterate with the lowest natural residual
    status: str            # "solved", "max_iter", "time_limit", "failed"
    iterations: int
    residual: float        # natural residual |z - clip(z - F(z), lb, ub)|_inf at z
    solve_time: float      # wall seconds
    message: str = ""
    newton_steps: int = 0
    fallback_steps: int = 0

    @property
    def solved(self) -> bool:
        return self.status == "solved"


def natural_residual(z: np.ndarray, fz: np.ndarray, lb: np.ndarray, ub: np.ndarray) -> float:
    """``|z - clip(z - F(z), lb, ub)|_inf``: zero exactly at solutions of the MCP."""
    return float(np.max(np.abs(z - np.clip(z - fz, lb, ub)))) if len(z) else 0.0


def _phi(a: np.ndarray, b: np.ndarray):
    """Fischer-Burmeister phi(a, b) = a + b - sqrt(a^2 + b^2) and its partial derivatives.

    At (0, 0), where phi is not differentiable, the element (1 - 1/sqrt 2, 1 - 1/sqrt 2) of its generalised
    gradient is used.
    """
    r = np.sqrt(a * a + b * b)
    tiny = r < 1e-300
    if tiny.any():
        safe = np.where(tiny, 1.0, r)
        da = np.where(tiny, 1.0 - 1.0 / np.sqrt(2.0), 1.0 - a / safe)
        db = np.where(tiny, 1.0 - 1.0 / np.sqrt(2.0), 1.0 - b / safe)
    else:
        da = 1.0 - a / r
        db = 1.0 - b / r
    return a + b - r, da, db


class _Reformulation:
    """``Phi``, ``Da``, ``Db`` for fixed bounds (the four bound patterns handled vectorised, by index arrays)."""

    def __init__(self, lb: np.ndarray, ub: np.ndarray):
        self.lb, self.ub = lb, ub
        fin_l, fin_u = np.isfinite(lb), np.isfinite(ub)
        self.free = np.flatnonzero(~fin_l & ~fin_u)
        self.low = np.flatnonzero(fin_l & ~fin_u)
        self.up = np.flatnonzero(~fin_l & fin_u)
        self.box = np.flatnonzero(fin_l & fin_u)
        self.lb_low, self.ub_up = lb[self.low], ub[self.up]
        self.lb_box, self.ub_box = lb[self.box], ub[self.box]

    def __call__(self, z: np.ndarray, f: np.ndarray):
        phi = np.empty_like(z)
        da = np.zeros_like(z)
        db = np.ones_like(z)
        if len(self.free):
            phi[self.free] = f[self.free]
        i = self.low
        if len(i):
            phi[i], da[i], db[i] = _phi(z[i] - self.lb_low, f[i])
        i = self.up
        if len(i):
            p, a2, b2 = _phi(self.ub_up - z[i], -f[i])
            phi[i], da[i], db[i] = -p, a2, b2
        i = self.box
        if len(i):
            zi = z[i]
            inner, a2, b2 = _phi(self.ub_box - zi, -f[i])
            outer, a1, b1 = _phi(zi - self.lb_box, -inner)
            phi[i] = outer
            da[i] = a1 + b1 * a2
            db[i] = b1 * b2
        return phi, da, db


def _newton_direction(jac, phi, da, db):
    """Solve (diag(da) + diag(db) J) d = -phi, eliminating the rows that only fix d_i. None if singular."""
    n = len(phi)
    held = db <= _ELIMINATE * np.maximum(da, 1e-300)
    d = np.empty(n)
    d[held] = -phi[held] / da[held]
    keep = np.flatnonzero(~held)
    if len(keep) == 0:
        return d
    hold_idx = np.flatnonzero(held)
    rhs = -phi[keep]
    if sp.issparse(jac):
        jac = jac.tocsr()
        jk = jac[keep]
        m = sp.diags(da[keep]) + sp.diags(db[keep]) @ jk[:, keep]
        if len(hold_idx):
            rhs = rhs - db[keep] * (jk[:, hold_idx] @ d[hold_idx])
        try:
            sol = spla.spsolve(m.tocsc(), rhs)
        except RuntimeError:
            return None
    else:
        jk = jac[keep]
        m = jk[:, keep]
        m *= db[keep, None]
        m[np.diag_indices_from(m)] += da[keep]
        if len(hold_idx):
            d_held = np.zeros(n)
            d_held[hold_idx] = d[hold_idx]
            rhs = rhs - db[keep] * (jk @ d_held)
        _, _, sol, info = lapack.dgesv(m, rhs, overwrite_a=1)  # np.linalg.solve's LU, without its overhead
        if info != 0:
            return None
    if not np.all(np.isfinite(sol)):
        return None
    d[keep] = sol
    return d


def _generalised_jacobian(jac, da, db):
    if sp.issparse(jac):
        return (sp.diags(da) + sp.diags(db) @ jac).toarray()
    h = db[:, None] * jac
    h[np.diag_indices_from(h)] += da
    return h


def solve_mcp(F: ArrayFn, J: ArrayFn, lb, ub, z0, *, tol: float = 1e-8, max_iter: int = 100,
              time_limit: float | None = None, max_backtracks: int = 30, proximal: bool = False) -> MCPResult:
    """Solve the MCP ``F(z) _|_ lb <= z <= ub`` from ``z0``.

    ``F(z)`` returns an (n,) array, ``J(z)`` its Jacobian (dense (n, n) array or scipy sparse matrix).
    ``tol`` bounds the natural residual at the answer; ``max_iter`` bounds the Newton iterations (inner ones
    included); ``time_limit`` (seconds) stops early with status ``"time_limit"``.

    When the semismooth Newton iteration stalls — steps cut short again and again, as near a point where ``J``
    is singular and the merit has a stationary point that is no solution — and ``proximal`` is set, it
    continues as a proximal-point method: a sequence of regularised MCPs ``F(z) + nu (z - z_k)``, each solved by
    the same Newton iteration from the last answer ``z_k``, with ``nu`` lowered while they make progress (back
    to plain Newton, and its fast local convergence) and raised when not. For an optimisation problem's KKT
    conditions this adds ``nu/2 |z - z_k|^2`` to the objective, which makes each subproblem well conditioned.

    Bad input (shapes, ``lb > ub``, non-finite ``z0``) raises ``ValueError``; a failure to converge is reported
    in the result (with the best iterate), never raised.
    """
    start = time.perf_counter()
    lb = np.asarray(lb, dtype=float).ravel()
    ub = np.asarray(ub, dtype=float).ravel()
    z = np.asarray(z0, dtype=float).ravel().copy()
    n = len(z)
    if lb.shape != (n,) or ub.shape != (n,):
        raise ValueError(f"lb and ub must have the shape of z0 ({n},), got {lb.shape} and {ub.shape}")
    if np.any(lb > ub) or np.any(np.isnan(lb)) or np.any(np.isnan(ub)):
        raise ValueError("every lower bound must be <= its upper bound (and not NaN)")
    if not np.all(np.isfinite(z)):
        raise ValueError("z0 must be finite")
    z = np.clip(z, lb, ub)
    deadline = None if time_limit is None else start + time_limit
    reform = _Reformulation(lb, ub)

    def checked(fn):
        def wrapped(point):
            fz = np.asarray(fn(point), dtype=float).ravel()
            if fz.shape != (n,):
                raise ValueError(f"F(z) must return shape ({n},), got {fz.shape}")
            return fz
        return wrapped

    f = checked(F)
    run = _newton(f, J, lb, ub, reform, z, tol, max_iter, deadline, max_backtracks, stall=proximal)
    iterations, newton_steps, fallback_steps = run.iterations, run.newton_steps, run.fallback_steps
    best_z, best_res = run.z, run.residual
    status, message = run.status, run.message
    if status == "stalled":
        anchor = best_z
        jac0 = J(anchor)
        diag = np.abs(jac0.diagonal()) if sp.issparse(jac0) else np.abs(np.diag(jac0))
        scale = float(np.median(diag[diag > 0])) if np.any(diag > 0) else 1.0
        nu = 1e-2 * scale
        status, message = "max_iter", f"natural residual {best_res:.2e} after {iterations} iterations"
        while iterations < max_iter and (deadline is None or time.perf_counter() < deadline):
            a, mu = anchor.copy(), nu
            inner_f = (lambda p, a=a, mu=mu: f(p) + mu * (p - a))  # noqa: E731
            inner_j = ((lambda p, mu=mu: J(p) + mu * sp.identity(n, format="csr")) if sp.issparse(jac0)
                       else (lambda p, mu=mu: J(p) + mu * np.eye(n)))
            inner_tol = max(tol, 0.1 * best_res)
            inner = _newton(f if nu == 0.0 else inner_f, J if nu == 0.0 else inner_j, lb, ub, reform, anchor,
                            inner_tol, min(max_iter - iterations, 15), deadline, max_backtracks, stall=nu > 0.0)
            iterations += inner.iterations
            newton_steps += inner.newton_steps
            fallback_steps += inner.fallback_steps
            point = inner.z
            fp = f(point)
            res = natural_residual(point, fp, lb, ub) if np.all(np.isfinite(fp)) else np.inf
            progress = res < best_res
            if res < best_res:
                best_z, best_res, anchor = point, res, point
            if best_res <= tol:
                status, message = "solved", ""
                break
            if nu == 0.0:
                nu = 1e-2 * scale  # plain Newton stalled again: regularise again
            elif progress:
                nu = 0.0 if nu < 1e-6 * scale else 0.1 * nu
            else:
                nu *= 4.0
                if nu > 1e6 * scale:
                    status, message = "failed", "proximal regularisation made no progress"
                    break
        else:
            status = "max_iter" if iterations >= max_iter else "time_limit"
            message = f"natural residual {best_res:.2e} ({status}, after a stall of the Newton iteration)"
    return MCPResult(best_z, status, iterations, best_res, time.perf_counter() - start, message, newton_steps,
                     fallback_steps)


@dataclass
class _Run:
    z: np.ndarray
    status: str
    iterations: int
    residual: float
    message: str
    newton_steps: int
    fallback_steps: int


def _newton(f, J, lb, ub, reform, z, tol, max_iter, deadline, max_backtracks, stall: bool) -> _Run:
    """The globalised semismooth Newton iteration; ``stall=True`` returns status "stalled" after three short
    steps in a row or a failed line search."""
    n = len(z)
    fz = f(z)
    best_z, best_res = z, np.inf
    newton_steps = fallback_steps = iterations = short = 0
    status, message = "max_iter", ""
    while True:
        if not np.all(np.isfinite(fz)):
            status, message = "failed", "F is not finite at the current point"
            break
        res = natural_residual(z, fz, lb, ub)
        if res < best_res:
            best_z, best_res = z, res
        if res <= tol:
            status = "solved"
            break
        if iterations >= max_iter:
            status, message = "max_iter", f"natural residual {res:.2e} after {iterations} iterations"
            break
        if deadline is not None and time.perf_counter() > deadline:
            status, message = "time_limit", f"natural residual {res:.2e} at the time limit"
            break
        if stall and short >= 3:
            status = "stalled"
            break
        iterations += 1
        phi, da, db = reform(z, fz)
        merit = 0.5 * float(phi @ phi)
        jac = J(z)
        grad = np.asarray(da * phi + jac.T @ (db * phi)).ravel()  # grad Psi = H^T phi, H = Da + Db J
        d = _newton_direction(jac, phi, da, db)
        if d is not None:
            # For the exact Newton direction grad . d = -|phi|^2; insist on a clear descent.
            slope = float(grad @ d)
            if not slope < -1e-12 * max(1.0, float(np.linalg.norm(d)) ** 2.1):
                d = None
        if d is None:
            h = _generalised_jacobian(jac, da, db)
            # Levenberg-Marquardt on Psi: a descent direction whenever grad != 0.
            lm = h.T @ h
            lm[np.diag_indices_from(lm)] += min(1.0, np.sqrt(2.0 * merit))
            try:
                d = -np.linalg.solve(lm, grad)
            except np.linalg.LinAlgError:
                d = -grad
            fallback_steps += 1
        else:
            newton_steps += 1
        slope = float(grad @ d)
        step, accepted = 1.0, False
        for _ in range(max_backtracks):
            # Projected search: iterates stay within the bounds, where the solution is (Kanzow 2001); a step
            # far outside the box would otherwise be cut down to nothing by the merit's curvature there.
            trial = np.clip(z + step * d, lb, ub)
            f_trial = f(trial)
            if np.all(np.isfinite(f_trial)):
                phi_t, _, _ = reform(trial, f_trial)
                if 0.5 * float(phi_t @ phi_t) <= merit + _ARMIJO * step * slope:
                    accepted = True
                    break
            step *= _BACKTRACK
        short = short + 1 if (not accepted or step < 0.1) else 0
        if not accepted:
            if stall:
                status = "stalled"
                break
            # Steepest descent on Psi with its own line search; if even that fails we are stuck.
            d = -grad
            slope = -float(grad @ grad)
            step = 1.0 / max(1.0, float(np.linalg.norm(grad)))
            for _ in range(max_backtracks):
                trial = np.clip(z + step * d, lb, ub)
                f_trial = f(trial)
                if np.all(np.isfinite(f_trial)):
                    phi_t, _, _ = reform(trial, f_trial)
                    if 0.5 * float(phi_t @ phi_t) <= merit + _ARMIJO * step * slope:
                        accepted = True
                        break
                step *= _BACKTRACK
            fallback_steps += 1
            if not accepted:
                status, message = "failed", "line search failed: no decrease of the merit function"
                break
        z, fz = trial, f_trial
    del n
    if status == "solved":
        best_z, best_res = z, res
    return _Run(best_z, status, iterations, best_res, message, newton_steps, fallback_steps)
