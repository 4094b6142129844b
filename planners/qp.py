"""One small dense QP, solved again and again, exactly and deterministically:

    min_x 1/2 x^T H x + g^T x   s.t.  l <= C x <= u,   lb <= x <= ub        (H positive definite)

The planners solve thousands of these per race (the SQP's steps, the tracker's commands), usually with no or a
handful of active bounds. :class:`DenseQP` solves them with a primal-dual **active-set** method, warm-started
from the previous solve's active set:

* with working set ``W`` (rows of ``A = [I; C]`` held at one of their bounds ``b_W``) the equality-constrained
  problem is solved through the Cholesky factor of ``H``: ``Y = L^-1 A_W^T`` (triangular solves), multipliers
  ``lambda = -(Y^T Y)^-1 (b_W + Y^T L^-1 g)``, ``x = -L^-T (L^-1 g + Y lambda)``;
* then the most violated bound is added, or (first) a bound whose multiplier has the wrong sign is dropped,
  one change at a time, until the KKT conditions hold. An empty working set is the unconstrained minimiser.

The answer is the exact solution of the QP (to rounding), and the same inputs give bit-identical outputs: the
race's reproducibility rests on that. (proxsuite's dense solver, used before, is iterative, answers to a
tolerance, and gave answers differing in the 10th digit for identical inputs depending on earlier calls and
memory alignment.) If the active-set iteration does not settle (degenerate, dependent bounds), proxsuite
solves the QP and its active set is polished by one more exact solve.

The iteration runs in C (``planners.qp_kernel``, the same steps; ~10x faster on the planners' 60-100 variable QPs)
where a compiler is present, else in numpy (``DenseQP._active_set_numpy``, the reference the tests compare it to).
"""

from __future__ import annotations

import numpy as np
import proxsuite
from scipy.linalg import lapack

from planners import qp_kernel

_FEAS_TOL = 1e-9   # bound violation accepted, relative to max(1, |bound|)
_DUAL_TOL = 1e-10  # multiplier of the wrong sign accepted
_PROXSUITE_MAX_ITER, _PROXSUITE_MAX_ITER_IN = 1000, 100  # the fallback's work bound (outer x inner iterations)


def _solve_small(a: np.ndarray, b: np.ndarray) -> np.ndarray | None:
    """``a^-1 b`` by LAPACK's LU (``gesv``, as ``np.linalg.solve``, without its per-call overhead, which dominated
    these small working-set systems); None if ``a`` is singular."""
    _, _, x, info = lapack.dgesv(a, b)
    return x if info == 0 else None


def aligned_empty(shape, align: int = 64) -> np.ndarray:
    """A float64 array whose data starts at a multiple of ``align`` bytes."""
    count = int(np.prod(shape))
    raw = np.empty(count * 8 + align, dtype=np.uint8)
    offset = (-raw.ctypes.data) % align
    return raw[offset:offset + count * 8].view(np.float64).reshape(shape)


class DenseQP:
    """Repeated solves of QPs of one shape: ``n`` variables, general rows ``C`` (m, n), a box on every variable."""

    def __init__(self, n: int, c: np.ndarray, eps_abs: float = 1e-7, constant_hessian: np.ndarray | None = None,
                 max_changes: int | None = None, fallback: bool = True, native: bool = True):
        self.n, self.m = n, c.shape[0]
        self._a = np.vstack([np.eye(n), np.asarray(c, dtype=float)])  # all constraint rows
        self._c = aligned_empty(c.shape)
        self._c[...] = c
        self.eps_abs = eps_abs
        self.max_changes = max_changes if max_changes is not None else 4 * n
        self._working: list[tuple[int, int]] = []  # (row, side): side +1 upper bound, -1 lower bound
        self._linv_const = self._factor(constant_hessian) if constant_hessian is not None else None
        self._h_const = None if constant_hessian is None else np.array(constant_hessian, dtype=float)
        self._fallback = None
        self._use_fallback = fallback  # False: None when the active set does not settle (no proxsuite)
        self.changes = 0
        self.fallbacks = 0
        # the C kernel (None: numpy), and the row-major Cholesky factor it takes, per factor
        self._kernel = qp_kernel.ActiveSetKernel(n, self.m) if native and qp_kernel.available() else None
        self._linv_rowmajor = (None if self._linv_const is None or self._kernel is None
                               else np.ascontiguousarray(self._linv_const))
        self._linv_diagonal = self._linv_rowmajor is not None and not np.any(np.tril(self._linv_rowmajor, -1))
        self._diag = np.diag(self._linv_rowmajor).copy() if self._linv_diagonal else None

    def set_rows(self, c: np.ndarray) -> None:
        """New general rows ``C`` of the same shape (a linearisation that moved); the working set is kept as the
        next solve's warm start."""
        if c.shape != self._c.shape:
            raise ValueError(f"rows of shape {c.shape}, this QP has {self._c.shape}")
        self._c[...] = c
        self._a[self.n:] = c

    @staticmethod
    def _factor(h: np.ndarray) -> np.ndarray | None:
        """The Cholesky factor L (H = L L^T), or None if H is not positive definite."""
        chol, info = lapack.dpotrf(np.asarray(h, dtype=float), lower=1, clean=1)
        return chol if info == 0 else None

    @staticmethod
    def _forward(chol: np.ndarray, b: np.ndarray) -> np.ndarray:
        """L^-1 b."""
        return lapack.dtrtrs(chol, b, lower=1)[0]

    @staticmethod
    def _backward(chol: np.ndarray, b: np.ndarray) -> np.ndarray:
        """L^-T b."""
        return lapack.dtrtrs(chol, b, lower=1, trans=1)[0]

    def solve(self, g: np.ndarray, l: np.ndarray, u: np.ndarray, lb: np.ndarray, ub: np.ndarray,
              h: np.ndarray | None = None) -> np.ndarray | None:
        """The minimiser (a fresh array), or None when the QP cannot be solved (infeasible, H not PD).

        ``h`` is required unless the Hessian was given as constant.
        """
        if h is None and self._linv_const is None:
            raise ValueError("this QP needs a Hessian on every solve")
        linv = self._linv_const if h is None else self._factor(h)
        if linv is None:
            return None
        lo = np.concatenate([lb, l])
        hi = np.concatenate([ub, u])
        if (lo > hi).any():
            return None  # an empty interval: infeasible
        q = g / self._diag if h is None and self._diag is not None else self._forward(linv, g)   # L^-1 g
        x = self._active_set(linv, q, lo, hi)
        if x is None and self._working:
            self._working = []  # a working set carried over from a different problem can mislead: start cold
            x = self._active_set(linv, q, lo, hi)
        if x is not None or not self._use_fallback:
            return x
        self.fallbacks += 1
        return self._with_proxsuite(self._h_const if h is None else h, g, lo, hi, linv, q)

    # ------------------------------------------------------------------ active set
    def _equality_solve(self, linv, q, working, lo, hi):
        """Minimiser and multipliers with the working bounds held; also ``Y = L^-1 A_W^T`` (None if empty)."""
        if not working:
            return -self._backward(linv, q), np.zeros(0), None
        rows = np.fromiter((r for r, _ in working), dtype=np.int64, count=len(working))
        sides = np.fromiter((s for _, s in working), dtype=np.int64, count=len(working))
        b = np.where(sides > 0, hi[rows], lo[rows])
        y = self._forward(linv, np.ascontiguousarray(self._a[rows].T))
        s = y.T @ y
        lam = _solve_small(s, b + y.T @ q)
        if lam is None:
            return None, None, None
        lam = -lam
        if not np.all(np.isfinite(lam)):
            return None, None, None
        return -self._backward(linv, q + y @ lam), lam, y

    def _active_set(self, linv, q, lo, hi) -> np.ndarray | None:
        """The active-set iteration from the kept working set: the minimiser, or None (the working set is kept
        only when it solved). In C where built, else (or where the kernel asks for it) in numpy."""
        if self._kernel is not None:
            constant = linv is self._linv_const
            chol = self._linv_rowmajor if constant else np.ascontiguousarray(linv)
            status, x, working, changes = self._kernel(self._a, chol, q, lo, hi, self._working, self.max_changes,
                                                       constant and self._linv_diagonal)
            self.changes += changes
            if status == qp_kernel.SOLVED:
                self._working = working
                return x
            if status == qp_kernel.FAILED:
                return None
        return self._active_set_numpy(linv, q, lo, hi)

    def _active_set_numpy(self, linv, q, lo, hi) -> np.ndarray | None:
        working = [(r, s) for r, s in self._working if np.isfinite(hi[r] if s > 0 else lo[r])]
        tol = _FEAS_TOL * np.maximum(1.0, np.maximum(np.abs(np.where(np.isfinite(lo), lo, 0.0)),
                                                    np.abs(np.where(np.isfinite(hi), hi, 0.0))))
        for _ in range(self.max_changes):
            x, lam, y_w = self._equality_solve(linv, q, working, lo, hi)
            if x is None:
                return None
            # Drop first: a bound pulling the wrong way (its multiplier has the wrong sign).
            if len(lam):
                wrong = lam * np.fromiter((s for _, s in working), dtype=float, count=len(working))
                k = int(np.argmin(wrong))
                if wrong[k] < -_DUAL_TOL * max(1.0, float(np.max(np.abs(lam)))):
                    working.pop(k)
                    self.changes += 1
                    continue
            ax = self._a @ x
            below = lo - ax
            above = ax - hi
            viol = np.maximum(below, above)
            if working:
                viol[[r for r, _ in working]] = -np.inf
            r = int(np.argmax(viol))
            if viol[r] <= tol[r]:
                self._working = working
                return x
            side = 1 if above[r] > below[r] else -1
            if working:
                blocking = self._dependent_block(linv, y_w, working, lam, r, side)
                if blocking is None:
                    return None  # the new bound cannot be met together with the working ones: infeasible
                if blocking >= 0:
                    working.pop(blocking)  # Goldfarb-Idnani: the bound a pure dual step drives to zero
                    self.changes += 1
            working.append((r, side))
            self.changes += 1
        return None

    def _dependent_block(self, linv, y_w, working, lam, r, side) -> int | None:
        """If row ``r`` depends linearly on the working rows (``y_w = L^-1 A_W^T``), the index (in ``working``)
        of the bound to drop before adding it — the first whose multiplier a dual step along the representation
        of row ``r`` drives to zero — or None if there is none (no point satisfies them all). -1 if ``r`` is
        independent."""
        y_r = self._forward(linv, self._a[r])
        # normal equations with the working set's Gram matrix (regular: the working rows are independent)
        coef = _solve_small(y_w.T @ y_w, y_w.T @ y_r)
        if coef is None:
            coef, *_ = np.linalg.lstsq(y_w, y_r, rcond=None)
        if np.linalg.norm(y_w @ coef - y_r) > 1e-9 * max(1.0, float(np.linalg.norm(y_r))):
            return -1
        sides = np.fromiter((s for _, s in working), dtype=float, count=len(working))
        mu = sides * lam                 # oriented multipliers, >= 0
        ratio_dir = side * coef * sides  # n_r = sum(ratio_dir_j n_j) with oriented normals n_j = s_j a_j
        positive = ratio_dir > 1e-12
        if not positive.any():
            return None
        candidates = np.flatnonzero(positive)
        return int(candidates[np.argmin(mu[candidates] / ratio_dir[candidates])])

    # ------------------------------------------------------------------ fallback
    def _with_proxsuite(self, h, g, lo, hi, linv, q) -> np.ndarray | None:
        n, m = self.n, self.m
        if self._fallback is None:
            self._fallback = proxsuite.proxqp.dense.QP(n, 0, m, True)
            self._fallback.settings.eps_abs = self.eps_abs
            self._fallback.settings.eps_rel = 0.0
            self._fallback.settings.verbose = False
            # An infeasible problem must fail fast, not spin: proxsuite counts max_iter outer iterations of up to
            # max_iter_in inner ones each; 20 000 x its default 1500 spun for seconds on a 5-variable infeasible
            # QP (and hung a planner); 1000 x 100 answers that one in ~5 ms.
            self._fallback.settings.max_iter = _PROXSUITE_MAX_ITER
            self._fallback.settings.max_iter_in = _PROXSUITE_MAX_ITER_IN
        qp = self._fallback
        qp.init(np.asarray(h, dtype=float), g, None, None, self._c, lo[n:], hi[n:], lo[:n], hi[:n])
        qp.solve()
        if qp.results.info.status != proxsuite.proxqp.QPSolverOutput.PROXQP_SOLVED:
            return None
        x = np.array(qp.results.x)
        if not np.all(np.isfinite(x)):
            return None
        # Polish: the active set proxsuite found, solved exactly (keeps the answer exact where it is regular).
        z = np.concatenate([np.array(qp.results.z)[m:], np.array(qp.results.z)[:m]])
        threshold = 1e-7 * max(1.0, float(np.max(np.abs(z))))
        working = [(int(r), 1 if z[r] > 0 else -1) for r in np.flatnonzero(np.abs(z) > threshold)]
        self._working = working
        polished = self._active_set(linv, q, lo, hi)
        return polished if polished is not None else x
