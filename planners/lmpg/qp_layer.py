"""LMPG's trajectory-optimisation layer: the feasible strategy closest to the network's reference inputs.

    min_U  sum_k |u_k - u_hat_k|^2   s.t.  x[k+1] = A x[k] + B u[k],  h(u) >= 0      (paper Sec. V)

with the planner model and the actuation limits of every other planner (``planners.dynamics``). The dynamics
are satisfied exactly by construction (states follow from the inputs by the exact discretisation). The limits
are a box on every input (jerk, ``dv_theta``) and bounds on the accelerations and ``v_theta`` of every stage,
which are ``s0 + dt * cumsum(u_channel)``: each of the four input channels (jerk x, y, z, ``dv_theta``) is
constrained by itself. The QP therefore splits exactly into four independent 20-variable QPs per sample,

    min_u 1/2 |u - u_hat|^2   s.t.  G u <= h,   G = [I; -I; L; -L],  L = dt * lower-triangular ones,

which this module solves for a whole batch at once:

* forward: a primal-dual interior-point method (Mehrotra predictor-corrector) in the accumulated inputs
  ``y = cumsum(u)``, whose Newton matrices are tridiagonal, polished on the active set it finds to the exact
  solution — in C, row by row (``channel_qp_kernel``, ~15 us a row), with the same method in torch
  (``method="tridiagonal"``) and the general dense formulation (``method="dense"``) kept as references;
* backward: implicit differentiation of the KKT conditions at the solution (as OptNet, Amos & Kolter 2017),
  exactly on its active set. With Q = I the derivative ``du*/du_hat`` is the orthogonal projection onto the
  directions the active constraints leave free, and for this G it has a closed form (:func:`active_projection`):
  inputs at their bound are frozen, and between two stages whose accumulated value is at its bound the free
  inputs may only move with zero sum — O(K) per channel, no factorisation. (The interior point's own Newton
  matrix ``I + G^T diag(lambda/s) G`` only approximates it, by ~ s/lambda, too coarsely for the tests.)

For one state at a time (the planner's inference) :class:`ChannelProjector` solves the same four QPs with the
C kernel, or the exact active-set solver of ``planners.qp`` where the kernel is unavailable or does not
converge; tests hold all of them to the active-set solver and proxsuite's QP layer.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from planners.dynamics import NU, ActuationLimits
from planners.lmpg import channel_qp_kernel
from planners.qp import DenseQP

CHANNEL_STATES = (6, 7, 8, 10)  # the state each input channel drives: a_x, a_y, a_z, v_theta
_D_MAX = 1e12  # cap of lambda / s in the Newton matrix: keeps its Cholesky factorisable in float64


@dataclass(frozen=True)
class ChannelBounds:
    """Per-sample bounds of the four channel QPs: inputs ``u_lo/u_hi`` (4,), cumulated rows ``lo/hi`` (B, 4, K)
    (already minus the initial value ``s0``)."""

    u_lo: np.ndarray
    u_hi: np.ndarray
    lo: np.ndarray
    hi: np.ndarray


def channel_bounds(limits: ActuationLimits, dt: float, horizon: int, x0: np.ndarray,
                   relax: float = 0.0) -> ChannelBounds:
    """Bounds of the channel QPs for initial states ``x0`` (B, 11), every limit relaxed by the fraction ``relax``
    of its size (the margin epsilon of Alg. 1's data collection: ``h(u) >= -epsilon``). A bound the initial state
    already violates is relaxed to what the rate limit can reach, as in the SQP
    (``planners.sqp.GaussNewtonSQP.state_bounds``)."""
    x0 = np.atleast_2d(x0)
    ulb, uub = limits.input_bounds()
    xlb, xub = limits.state_bounds()
    idx = list(CHANNEL_STATES)
    s_lo, s_hi = xlb[idx], xub[idx]
    widen = relax * (s_hi - s_lo)
    s_lo, s_hi = s_lo - widen, s_hi + widen
    u_lo, u_hi = ulb - relax * (uub - ulb) / 2, uub + relax * (uub - ulb) / 2
    s0 = x0[:, idx]                                                   # (B, 4)
    rate = u_hi * dt                                                  # (4,) per-stage reach
    steps = np.arange(1, horizon + 1)[None, None, :] * rate[None, :, None]  # (1, 4, K)
    lo = np.minimum(s_lo[None, :, None], s0[:, :, None] + steps) - s0[:, :, None]
    hi = np.maximum(s_hi[None, :, None], s0[:, :, None] - steps) - s0[:, :, None]
    return ChannelBounds(u_lo, u_hi, lo, hi)


def _cumulation(dt: float, horizon: int) -> np.ndarray:
    return dt * np.tril(np.ones((horizon, horizon)))


# ----------------------------------------------------------------------------- batched interior point
def _pdip(u_hat: torch.Tensor, g: torch.Tensor, h: torch.Tensor, tol: float = 1e-10, max_iter: int = 50):
    """Solve min 1/2 |u - u_hat|^2 s.t. G u <= h for a batch: u_hat (N, n), G (m, n), h (N, m).

    Returns the solution, slacks and multipliers.
    """
    n_batch, n = u_hat.shape
    m = g.shape[0]
    eye = torch.eye(n, dtype=u_hat.dtype)
    gt = g.T
    # Start: u = 0 is strictly feasible for the unrelaxed problem only when bounds straddle 0; use a generic
    # start and positive slacks instead (infeasible-start interior point).
    u = torch.zeros_like(u_hat)
    s = torch.clamp(h - u @ gt, min=1.0)
    lam = torch.ones(n_batch, m, dtype=u_hat.dtype)
    scale = 1.0 + torch.maximum(u_hat.abs().amax(1, keepdim=True), h.abs().amax(1, keepdim=True))
    for _ in range(max_iter):
        r_dual = u - u_hat + lam @ g                     # Q u + p + G^T lam   (Q = I, p = -u_hat)
        r_prim = u @ gt + s - h                          # G u + s - h
        mu = (s * lam).sum(1, keepdim=True) / m
        done = ((r_dual.abs().amax(1, keepdim=True) < tol * scale) & (r_prim.abs().amax(1, keepdim=True) < tol * scale)
                & (mu < tol * scale))
        if bool(done.all()):
            break
        d = torch.where(done, 1.0, lam / s)  # converged rows do not move: keep their matrix benign
        chol = _cholesky(eye + torch.matmul(gt[None] * d[:, None, :], g))

        def solve_direction(r_d, r_p, r_c, lam=lam, s=s, chol=chol):
            # Newton on [u, s, lam] (du + G^T dlam = -r_d, G du + ds = -r_p, lam ds + s dlam = r_c), reduced to
            # (I + G^T D G) du = -r_d - G^T (r_c + lam r_p) / s
            rhs = -r_d - ((r_c + lam * r_p) / s) @ g
            du = torch.cholesky_solve(rhs.unsqueeze(-1), chol).squeeze(-1)
            ds = -r_p - du @ gt
            dlam = (r_c - lam * ds) / s
            return du, ds, dlam

        # predictor (affine scaling)
        du, ds, dlam = solve_direction(r_dual, r_prim, -s * lam)
        alpha = _step_to_boundary(s, ds, lam, dlam)
        mu_aff = ((s + alpha * ds) * (lam + alpha * dlam)).sum(1, keepdim=True) / m
        sigma = (mu_aff / mu).clamp(min=0.0, max=1.0) ** 3
        # corrector
        du, ds, dlam = solve_direction(r_dual, r_prim, -s * lam - ds * dlam + sigma * mu)
        alpha = torch.where(done, 0.0, 0.99 * _step_to_boundary(s, ds, lam, dlam))  # converged rows stay put
        u = u + alpha * du
        s = s + alpha * ds
        lam = lam + alpha * dlam
    return u, s, lam


def _active(s: torch.Tensor, lam: torch.Tensor) -> torch.Tensor:
    """The constraints the interior point's solution holds: multiplier above slack (both tend to their limits,
    one to zero, as mu -> 0; a constraint with both ~0 is degenerate, where either choice is a valid
    one-sided derivative)."""
    return lam > s


def active_projection(g: torch.Tensor, frozen: torch.Tensor, pinned: torch.Tensor) -> torch.Tensor:
    """Project ``g`` (N, K) onto {du : du_k = 0 where ``frozen``, sum_{j<=k} du_j = 0 where ``pinned``}.

    ``frozen`` (N, K) marks inputs at a bound, ``pinned`` (N, K) stages whose accumulated input is at a bound.
    The pinned stages cut the horizon into segments; the cumulative constraints say each segment that ends at a
    pinned stage has zero sum, so the constraint sets of different segments have disjoint supports and the
    projection is separable: in a closed segment the free entries lose their mean, frozen entries become 0.
    """
    frozen = frozen.to(torch.bool)
    pinned_i = pinned.to(torch.int64)
    seg = torch.cumsum(pinned_i, 1) - pinned_i                        # segment of stage k: pinned stages before it
    closed = seg < pinned_i.sum(1, keepdim=True)                      # the segment ends at a pinned stage
    free = (~frozen).to(g.dtype)
    n_seg = g.shape[1] + 1
    total = torch.zeros(g.shape[0], n_seg, dtype=g.dtype).scatter_add_(1, seg, g * free)
    count = torch.zeros(g.shape[0], n_seg, dtype=g.dtype).scatter_add_(1, seg, free)
    mean = torch.gather(total / count.clamp(min=1.0), 1, seg)
    return torch.where(frozen, torch.zeros_like(g), g - torch.where(closed, mean, torch.zeros_like(g)))


def _cholesky(mat: torch.Tensor) -> torch.Tensor:
    """Batched Cholesky; a factorisation lost to rounding (a huge lambda / s) is redone with a tiny jitter."""
    chol, info = torch.linalg.cholesky_ex(mat)
    bad = info != 0
    if bool(bad.any()):
        jitter = 1e-10 * mat[bad].diagonal(dim1=-2, dim2=-1).amax(-1)
        fixed = mat[bad] + jitter[:, None, None] * torch.eye(mat.shape[-1], dtype=mat.dtype)
        chol[bad] = torch.linalg.cholesky(fixed)
    return chol


def _step_to_boundary(s, ds, lam, dlam):
    ratio_s = torch.where(ds < 0, -s / ds, torch.full_like(s, np.inf))
    ratio_l = torch.where(dlam < 0, -lam / dlam, torch.full_like(lam, np.inf))
    return torch.clamp(torch.minimum(ratio_s.amin(1, keepdim=True), ratio_l.amin(1, keepdim=True)), max=1.0)


class _ChannelQP(torch.autograd.Function):
    """Dense formulation: G = [I; -I; L; -L] (the layout of ``TrajectoryQPLayer.g``)."""

    @staticmethod
    def forward(ctx, u_hat, g, h):
        u, s, lam = _pdip(u_hat.detach(), g, h)
        act = _active(s, lam).reshape(u.shape[0], 4, u.shape[1])
        ctx.save_for_backward(act[:, 0] | act[:, 1], act[:, 2] | act[:, 3])
        return u

    @staticmethod
    def backward(ctx, grad_u):
        frozen, pinned = ctx.saved_tensors
        return active_projection(grad_u, frozen, pinned), None, None


# ----------------------------------------------------------------------------- tridiagonal interior point
def _diff(y: torch.Tensor) -> torch.Tensor:
    """D y: u_0 = y_0, u_k = y_k - y_{k-1} (inputs from cumulated inputs)."""
    return torch.cat([y[:, :1], y[:, 1:] - y[:, :-1]], dim=1)


def _diff_t(v: torch.Tensor) -> torch.Tensor:
    """D^T v."""
    return torch.cat([v[:, :-1] - v[:, 1:], v[:, -1:]], dim=1)


class _Tridiagonal:
    """Factorisation of the SPD tridiagonal M = D^T diag(w) D + diag(e), batched (N, n) (Thomas algorithm)."""

    def __init__(self, w: torch.Tensor, e: torch.Tensor):
        n = w.shape[1]
        a = e.clone()
        a[:, :-1] += w[:, :-1] + w[:, 1:]
        a[:, -1] += w[:, -1]
        b = -w[:, 1:]                                                 # M[k, k+1]
        self.b = b
        m = [a[:, 0]]
        c = []
        for i in range(1, n):
            c.append(b[:, i - 1] / m[-1])
            m.append(a[:, i] - b[:, i - 1] * c[-1])
        self.m = torch.stack(m, dim=1)
        self.c = torch.stack(c, dim=1) if c else a[:, :0]

    def solve(self, r: torch.Tensor) -> torch.Tensor:
        n = r.shape[1]
        z = [r[:, 0] / self.m[:, 0]]
        for i in range(1, n):
            z.append((r[:, i] - self.b[:, i - 1] * z[-1]) / self.m[:, i])
        x = [z[-1]]
        for i in range(n - 2, -1, -1):
            x.append(z[i] - self.c[:, i] * x[-1])
        return torch.stack(x[::-1], dim=1)


def _pdip_cumulative(u_hat, u_lo, u_hi, y_lo, y_hi, tol: float = 1e-9, max_iter: int = 60):
    """min 1/2 |D y - u_hat|^2 s.t. y_lo <= y <= y_hi, u_lo <= D y <= u_hi, batched (N, n) — the channel QP
    in cumulated inputs ``y = cumsum(u)``, where its Newton matrices are tridiagonal.

    Returns ``u = D y`` and the masks of the active input bounds and accumulated-input bounds.
    """
    y = torch.zeros_like(u_hat)
    bounds = [y_hi, -y_lo, u_hi, -u_lo]

    def g_apply(yy):  # G y for the four constraint blocks
        dy = _diff(yy)
        return [yy, -yy, dy, -dy]

    def g_t(v):  # G^T v
        return v[0] - v[1] + _diff_t(v[2] - v[3])

    gy = g_apply(y)
    s = [torch.clamp(h - gv, min=1.0) for h, gv in zip(bounds, gy, strict=True)]
    lam = [torch.ones_like(u_hat) for _ in range(4)]
    m_total = 4 * u_hat.shape[1]
    scale = 1.0 + torch.maximum(u_hat.abs().amax(1, keepdim=True),
                                torch.stack([h.abs().amax(1) for h in bounds], 1).amax(1, keepdim=True))
    done = torch.zeros(u_hat.shape[0], 1, dtype=torch.bool)
    for _ in range(max_iter):
        gy = g_apply(y)
        r_dual = _diff_t(_diff(y) - u_hat) + g_t(lam)
        r_prim = [gv + sj - h for gv, sj, h in zip(gy, s, bounds, strict=True)]
        mu = sum((sj * lj).sum(1, keepdim=True) for sj, lj in zip(s, lam, strict=True)) / m_total
        res_p = torch.stack([r.abs().amax(1) for r in r_prim], 1).amax(1, keepdim=True)
        done = (r_dual.abs().amax(1, keepdim=True) < tol * scale) & (res_p < tol * scale) & (mu < tol * scale)
        if bool(done.all()):
            break
        d = [torch.where(done, 1.0, (lj / sj).clamp(max=_D_MAX)) for lj, sj in zip(lam, s, strict=True)]
        fac = _Tridiagonal(1.0 + d[2] + d[3], d[0] + d[1])

        def direction(r_c, fac=fac, r_prim=r_prim, r_dual=r_dual, lam=lam, s=s):
            rhs = -r_dual - g_t([(rc + lj * rp) / sj for rc, lj, rp, sj in zip(r_c, lam, r_prim, s, strict=True)])
            dy = fac.solve(rhs)
            gdy = g_apply(dy)
            ds = [-rp - gd for rp, gd in zip(r_prim, gdy, strict=True)]
            dl = [(rc - lj * dsj) / sj for rc, lj, dsj, sj in zip(r_c, lam, ds, s, strict=True)]
            return dy, ds, dl

        dy, ds, dl = direction([-sj * lj for sj, lj in zip(s, lam, strict=True)])
        alpha = _step_multi(s, ds, lam, dl)
        mu_aff = sum(((sj + alpha * dsj) * (lj + alpha * dlj)).sum(1, keepdim=True)
                     for sj, dsj, lj, dlj in zip(s, ds, lam, dl, strict=True)) / m_total
        sigma = (mu_aff / mu.clamp(min=1e-300)).clamp(min=0.0, max=1.0) ** 3
        r_c = [-sj * lj - dsj * dlj + sigma * mu for sj, lj, dsj, dlj in zip(s, lam, ds, dl, strict=True)]
        dy, ds, dl = direction(r_c)
        alpha = 0.99 * _step_multi(s, ds, lam, dl)
        # converged rows stay exactly where they are (and a NaN in their direction cannot leak in)
        y = torch.where(done, y, y + alpha * dy)
        s = [torch.where(done, sj, sj + alpha * dsj) for sj, dsj in zip(s, ds, strict=True)]
        lam = [torch.where(done, lj, lj + alpha * dlj) for lj, dlj in zip(lam, dl, strict=True)]
    act = [_active(sj, lj) for sj, lj in zip(s, lam, strict=True)]
    return _diff(y), act[2] | act[3], act[0] | act[1]


def _step_multi(s, ds, lam, dl):
    alphas = [_step_to_boundary(sj, dsj, lj, dlj) for sj, dsj, lj, dlj in zip(s, ds, lam, dl, strict=True)]
    return torch.stack(alphas, 0).amin(0)


class _CumulativeQP(torch.autograd.Function):
    @staticmethod
    def forward(ctx, u_hat, u_lo, u_hi, y_lo, y_hi):
        u, frozen, pinned = _pdip_cumulative(u_hat.detach(), u_lo, u_hi, y_lo, y_hi)
        ctx.save_for_backward(frozen, pinned)
        return u

    @staticmethod
    def backward(ctx, grad_u):
        frozen, pinned = ctx.saved_tensors
        return active_projection(grad_u, frozen, pinned), None, None, None, None


class _KernelQP(torch.autograd.Function):
    """The same interior point in C (``channel_qp_kernel``), polished to the exact active-set solution."""

    @staticmethod
    def forward(ctx, u_hat, u_lo, u_hi, y_lo, y_hi):
        u, frozen, pinned, converged = channel_qp_kernel.solve_channels(
            u_hat.detach().numpy(), u_lo.numpy(), u_hi.numpy(), y_lo.numpy(), y_hi.numpy())
        if not converged.all():  # rare: those rows go through the torch implementation
            bad = torch.as_tensor(~converged)
            u_t, fr_t, pi_t = _pdip_cumulative(u_hat.detach()[bad], u_lo[bad], u_hi[bad], y_lo[bad], y_hi[bad])
            u[~converged], frozen[~converged], pinned[~converged] = u_t.numpy(), fr_t.numpy(), pi_t.numpy()
        ctx.save_for_backward(torch.as_tensor(frozen), torch.as_tensor(pinned))
        return torch.as_tensor(u)

    @staticmethod
    def backward(ctx, grad_u):
        frozen, pinned = ctx.saved_tensors
        return active_projection(grad_u, frozen, pinned), None, None, None, None


class TrajectoryQPLayer:
    """The batched, differentiable layer: ``u_hat (B, K, 4) -> u (B, K, 4)`` given each sample's bounds."""

    def __init__(self, limits: ActuationLimits, dt: float, horizon: int):
        self.limits, self.dt, self.k = limits, dt, horizon
        cum = torch.as_tensor(_cumulation(dt, horizon))
        eye = torch.eye(horizon, dtype=torch.float64)
        self.g = torch.cat([eye, -eye, cum, -cum], dim=0)             # (4K, K)

    def h(self, bounds: ChannelBounds) -> torch.Tensor:
        """Right-hand sides (B * 4, 4K) for the bounds of each sample and channel."""
        b = bounds.lo.shape[0]
        k = self.k
        u_hi = np.broadcast_to(bounds.u_hi[None, :, None], (b, NU, k))
        u_lo = np.broadcast_to(bounds.u_lo[None, :, None], (b, NU, k))
        rows = np.concatenate([u_hi, -u_lo, bounds.hi, -bounds.lo], axis=2)   # (B, 4, 4K)
        return torch.as_tensor(rows.reshape(b * NU, 4 * k).copy())

    def __call__(self, u_hat: torch.Tensor, bounds: ChannelBounds, method: str = "auto") -> torch.Tensor:
        """``method``: "kernel" (C), "tridiagonal" (the same method in torch), "dense" (the general formulation
        in torch), "auto" (the kernel where it could be compiled). The last two are kept for the tests."""
        b, k, nu = u_hat.shape
        flat = u_hat.to(torch.float64).permute(0, 2, 1).reshape(b * nu, k)  # channel-major rows
        if method == "auto":
            method = "kernel" if channel_qp_kernel.available() else "tridiagonal"
        if method == "dense":
            u = _ChannelQP.apply(flat, self.g, self.h(bounds))
        else:
            u_lo = torch.as_tensor(np.repeat(np.tile(bounds.u_lo, b)[:, None], k, axis=1))
            u_hi = torch.as_tensor(np.repeat(np.tile(bounds.u_hi, b)[:, None], k, axis=1))
            y_lo = torch.as_tensor(bounds.lo.reshape(b * nu, k) / self.dt)
            y_hi = torch.as_tensor(bounds.hi.reshape(b * nu, k) / self.dt)
            fn = _KernelQP if method == "kernel" else _CumulativeQP
            u = fn.apply(flat, u_lo, u_hi, y_lo, y_hi)
        return u.reshape(b, nu, k).permute(0, 2, 1)


# ----------------------------------------------------------------------------- one state at a time
class ChannelProjector:
    """The same projection for one state (the inference path): the C kernel, polished to the exact solution,
    or, where it is not available or a row does not converge, the exact active-set QP of ``planners.qp``
    (``exact=True`` always takes that one)."""

    def __init__(self, limits: ActuationLimits, dt: float, horizon: int, exact: bool = False):
        self.k = horizon
        self.limits, self.dt = limits, dt
        cum = _cumulation(dt, horizon)
        self._qps = [DenseQP(horizon, cum, constant_hessian=np.eye(horizon)) for _ in range(NU)]
        self._kernel = not exact and channel_qp_kernel.available()
        ulb, uub = limits.input_bounds()
        self._u_box = (np.repeat(ulb[:, None], horizon, 1), np.repeat(uub[:, None], horizon, 1))
        if self._kernel:
            self._solver = channel_qp_kernel.ChannelSolver(NU, horizon)
            # channel_bounds' unrelaxed constants, for the one-state path (the same arithmetic)
            xlb, xub = limits.state_bounds()
            idx = list(CHANNEL_STATES)
            self._s_lo, self._s_hi = xlb[idx][:, None], xub[idx][:, None]
            self._steps = np.arange(1, horizon + 1)[None, :] * (uub * dt)[:, None]     # (4, K)

    def __call__(self, u_hat: np.ndarray, x0: np.ndarray, relax: float = 0.0) -> np.ndarray | None:
        """Feasible inputs (K, 4) closest to ``u_hat`` (K, 4) from state ``x0``; None if a QP fails."""
        if self._kernel and not relax:
            s0 = x0[list(CHANNEL_STATES)][:, None]
            lo = np.minimum(self._s_lo, s0 + self._steps) - s0
            hi = np.maximum(self._s_hi, s0 - self._steps) - s0
            u, converged = self._solver(u_hat.T, self._u_box[0], self._u_box[1], lo / self.dt, hi / self.dt)
            if converged:
                return u.T.copy()
        bounds = channel_bounds(self.limits, self.dt, self.k, x0[None], relax)
        if self._kernel and relax:
            u_lo = np.repeat(bounds.u_lo[:, None], self.k, 1)
            u_hi = np.repeat(bounds.u_hi[:, None], self.k, 1)
            u, _, _, converged = channel_qp_kernel.solve_channels(
                u_hat.T, u_lo, u_hi, bounds.lo[0] / self.dt, bounds.hi[0] / self.dt)
            if converged.all():
                return u.T.copy()
        out = np.empty((self.k, NU))
        for c in range(NU):
            lb = np.full(self.k, bounds.u_lo[c])
            ub = np.full(self.k, bounds.u_hi[c])
            x = self._qps[c].solve(-u_hat[:, c], bounds.lo[0, c], bounds.hi[0, c], lb, ub)
            if x is None:
                return None
            out[:, c] = x
        return out
