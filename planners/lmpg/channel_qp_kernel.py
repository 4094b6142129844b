"""LMPG's channel QPs in C: the interior point of ``qp_layer._pdip_cumulative``, row by row.

Each row is one channel of one sample::

    min_y 1/2 |D y - u_hat|^2   s.t.   y_lo <= y <= y_hi,   u_lo <= D y <= u_hi

with ``y`` the accumulated inputs and ``D`` the first difference (``u = D y``), whose Newton matrices are
tridiagonal. Mehrotra predictor-corrector, Thomas algorithm, ~20 iterations of O(n) work: a few microseconds a
row, where the same method in torch spends its time in per-operation overhead. Returns ``u = D y``, the masks of
the active constraints (multiplier above slack) that the backward pass needs, and whether the row converged.
The torch implementation in ``qp_layer`` stays as the readable reference; the tests compare the two.
"""

from __future__ import annotations

import ctypes

import numpy as np

from planners.c_kernel import c_function

MAX_N = 64

_SOURCE = r"""
#include <math.h>
#define MAXN 64
#define DMAX 1e12

static void g_apply(int n, const double *y, double g[4][MAXN]) {
    for (int k = 0; k < n; ++k) {
        double d = k ? y[k] - y[k - 1] : y[0];
        g[0][k] = y[k]; g[1][k] = -y[k]; g[2][k] = d; g[3][k] = -d;
    }
}

/* out = v0 - v1 + D^T (v2 - v3) */
static void g_transpose(int n, double v[4][MAXN], double *out) {
    for (int k = 0; k < n; ++k) {
        double w = v[2][k] - v[3][k];
        double wn = k + 1 < n ? v[2][k + 1] - v[3][k + 1] : 0.0;
        out[k] = v[0][k] - v[1][k] + w - wn;
    }
}

static double step_to_boundary(int n, double s[4][MAXN], double ds[4][MAXN], double l[4][MAXN],
                               double dl[4][MAXN]) {
    double a = 1.0;  /* -x / dx < a  <=>  -x > a dx  for dx < 0: divide only when the step shrinks */
    for (int j = 0; j < 4; ++j)
        for (int k = 0; k < n; ++k) {
            if (ds[j][k] < 0.0 && -s[j][k] > a * ds[j][k]) a = -s[j][k] / ds[j][k];
            if (dl[j][k] < 0.0 && -l[j][k] > a * dl[j][k]) a = -l[j][k] / dl[j][k];
        }
    return a;
}

/* Active-set polish: the exact minimiser with the constraints the interior point found active held as
   equalities. Inputs at a bound take it; stages whose accumulated input is at a bound cut the horizon into
   segments, each closed segment's free inputs move by one common offset so that its sum meets the bound.
   Kept only if it is feasible and no worse than the interior point's iterate. */
static void polish(int n, const double *uh, const double **h, double l[4][MAXN], double s[4][MAXN],
                   double scale, double *u) {
    double cand[MAXN];
    int start = 0;
    double y_before = 0.0;  /* accumulated input at the end of the previous closed segment */
    for (int k = 0; k < n; ++k) {
        int up = l[2][k] > s[2][k], lo = l[3][k] > s[3][k];
        cand[k] = up ? h[2][k] : (lo ? -h[3][k] : uh[k]);
    }
    for (int k = 0; k < n; ++k) {
        int pin_hi = l[0][k] > s[0][k], pin_lo = l[1][k] > s[1][k];
        if (!(pin_hi || pin_lo)) continue;
        double target = pin_hi ? h[0][k] : -h[1][k];
        double sum = 0.0; int free = 0;
        for (int j = start; j <= k; ++j) {
            sum += cand[j];
            if (!(l[2][j] > s[2][j] || l[3][j] > s[3][j])) ++free;
        }
        if (free) {
            double shift = (target - y_before - sum) / free;
            for (int j = start; j <= k; ++j)
                if (!(l[2][j] > s[2][j] || l[3][j] > s[3][j])) cand[j] += shift;
        }
        start = k + 1;
        y_before = target;
    }
    double tol = 1e-9 * scale, acc = 0.0, f_c = 0.0, f_u = 0.0;
    for (int k = 0; k < n; ++k) {
        acc += cand[k];
        if (cand[k] > h[2][k] + tol || -cand[k] > h[3][k] + tol || acc > h[0][k] + tol || -acc > h[1][k] + tol)
            return;
        f_c += (cand[k] - uh[k]) * (cand[k] - uh[k]);
        f_u += (u[k] - uh[k]) * (u[k] - uh[k]);
    }
    if (f_c <= f_u + 1e-12 * scale * scale)
        for (int k = 0; k < n; ++k) u[k] = cand[k];
}

/* returns iterations used, negative if not converged */
static int solve_row(int n, const double *uh, const double *h0, const double *h1, const double *h2,
                     const double *h3, double tol, int max_iter, double *u, unsigned char *frozen,
                     unsigned char *pinned) {
    const double *h[4] = {h0, h1, h2, h3};
    double y[MAXN], s[4][MAXN], l[4][MAXN], g[4][MAXN], rp[4][MAXN], rd[MAXN];
    double ds[4][MAXN], dl[4][MAXN], rc[4][MAXN], tmp[4][MAXN], dy[MAXN], rhs[MAXN];
    double mdiag[MAXN], cfac[MAXN], boff[MAXN], z[MAXN], inv_s[4][MAXN];
    double scale = 1.0;
    for (int k = 0; k < n; ++k) {
        y[k] = 0.0;
        if (fabs(uh[k]) + 1.0 > scale) scale = fabs(uh[k]) + 1.0;
        for (int j = 0; j < 4; ++j) if (fabs(h[j][k]) + 1.0 > scale) scale = fabs(h[j][k]) + 1.0;
    }
    g_apply(n, y, g);
    for (int j = 0; j < 4; ++j)
        for (int k = 0; k < n; ++k) {
            double v = h[j][k] - g[j][k];
            s[j][k] = v > 1.0 ? v : 1.0;
            l[j][k] = 1.0;
        }
    const double m_total = 4.0 * n;
    int it, converged = 0;
    for (it = 0; it < max_iter; ++it) {
        g_apply(n, y, g);
        double res_d = 0.0, res_p = 0.0, mu = 0.0;
        /* r_dual = D^T (D y - u_hat) + G^T lam */
        double diff[MAXN];
        for (int k = 0; k < n; ++k) diff[k] = (k ? y[k] - y[k - 1] : y[0]) - uh[k];
        g_transpose(n, l, rd);
        for (int k = 0; k < n; ++k) {
            rd[k] += diff[k] - (k + 1 < n ? diff[k + 1] : 0.0);
            if (fabs(rd[k]) > res_d) res_d = fabs(rd[k]);
        }
        for (int j = 0; j < 4; ++j)
            for (int k = 0; k < n; ++k) {
                rp[j][k] = g[j][k] + s[j][k] - h[j][k];
                if (fabs(rp[j][k]) > res_p) res_p = fabs(rp[j][k]);
                mu += s[j][k] * l[j][k];
            }
        mu /= m_total;
        if (res_d < tol * scale && res_p < tol * scale && mu < tol * scale) { converged = 1; break; }
        /* tridiagonal M = D^T diag(w) D + diag(e): factorise (Thomas) */
        double w[MAXN], e[MAXN];
        for (int j = 0; j < 4; ++j) for (int k = 0; k < n; ++k) inv_s[j][k] = 1.0 / s[j][k];
        for (int k = 0; k < n; ++k) {
            double d0 = fmin(l[0][k] * inv_s[0][k], DMAX), d1 = fmin(l[1][k] * inv_s[1][k], DMAX);
            double d2 = fmin(l[2][k] * inv_s[2][k], DMAX), d3 = fmin(l[3][k] * inv_s[3][k], DMAX);
            w[k] = 1.0 + d2 + d3; e[k] = d0 + d1;
        }
        /* mdiag holds the reciprocal pivots */
        for (int k = 0; k < n; ++k) {
            double a = e[k] + w[k] + (k + 1 < n ? w[k + 1] : 0.0);
            if (k + 1 < n) boff[k] = -w[k + 1];
            if (k == 0) mdiag[0] = 1.0 / a;
            else { cfac[k - 1] = boff[k - 1] * mdiag[k - 1]; mdiag[k] = 1.0 / (a - boff[k - 1] * cfac[k - 1]); }
        }
        double sds_aff[4][MAXN], sdl_aff[4][MAXN];
        for (int pass = 0; pass < 2; ++pass) {
            if (pass == 0) {
                for (int j = 0; j < 4; ++j) for (int k = 0; k < n; ++k) rc[j][k] = -s[j][k] * l[j][k];
            } else {
                double alpha = step_to_boundary(n, s, ds, l, dl);
                double mu_aff = 0.0;
                for (int j = 0; j < 4; ++j)
                    for (int k = 0; k < n; ++k)
                        mu_aff += (s[j][k] + alpha * ds[j][k]) * (l[j][k] + alpha * dl[j][k]);
                mu_aff /= m_total;
                double sigma = mu > 0.0 ? mu_aff / mu : 0.0;
                sigma = sigma < 0.0 ? 0.0 : (sigma > 1.0 ? 1.0 : sigma);
                sigma = sigma * sigma * sigma;
                for (int j = 0; j < 4; ++j)
                    for (int k = 0; k < n; ++k) {
                        sds_aff[j][k] = ds[j][k]; sdl_aff[j][k] = dl[j][k];
                        rc[j][k] = -s[j][k] * l[j][k] - sds_aff[j][k] * sdl_aff[j][k] + sigma * mu;
                    }
            }
            for (int j = 0; j < 4; ++j)
                for (int k = 0; k < n; ++k) tmp[j][k] = (rc[j][k] + l[j][k] * rp[j][k]) * inv_s[j][k];
            g_transpose(n, tmp, rhs);
            for (int k = 0; k < n; ++k) rhs[k] = -rd[k] - rhs[k];
            z[0] = rhs[0] * mdiag[0];
            for (int k = 1; k < n; ++k) z[k] = (rhs[k] - boff[k - 1] * z[k - 1]) * mdiag[k];
            dy[n - 1] = z[n - 1];
            for (int k = n - 2; k >= 0; --k) dy[k] = z[k] - cfac[k] * dy[k + 1];
            double gd[4][MAXN];
            g_apply(n, dy, gd);
            for (int j = 0; j < 4; ++j)
                for (int k = 0; k < n; ++k) {
                    ds[j][k] = -rp[j][k] - gd[j][k];
                    dl[j][k] = (rc[j][k] - l[j][k] * ds[j][k]) * inv_s[j][k];
                }
        }
        double alpha = 0.99 * step_to_boundary(n, s, ds, l, dl);
        for (int k = 0; k < n; ++k) y[k] += alpha * dy[k];
        for (int j = 0; j < 4; ++j)
            for (int k = 0; k < n; ++k) { s[j][k] += alpha * ds[j][k]; l[j][k] += alpha * dl[j][k]; }
    }
    for (int k = 0; k < n; ++k) {
        u[k] = k ? y[k] - y[k - 1] : y[0];
        frozen[k] = (l[2][k] > s[2][k]) || (l[3][k] > s[3][k]);
        pinned[k] = (l[0][k] > s[0][k]) || (l[1][k] > s[1][k]);
    }
    if (converged) polish(n, uh, h, l, s, scale, u);
    return converged ? it : -it - 1;
}

/* rows of n: u_hat, and the four right-hand sides y_hi, -y_lo, u_hi, -u_lo */
void channel_qp(long rows, int n, const double *uh, const double *h0, const double *h1, const double *h2,
                const double *h3, double tol, int max_iter, double *u, unsigned char *frozen,
                unsigned char *pinned, int *iters) {
    for (long r = 0; r < rows; ++r) {
        long o = r * n;
        iters[r] = solve_row(n, uh + o, h0 + o, h1 + o, h2 + o, h3 + o, tol, max_iter, u + o, frozen + o,
                             pinned + o);
    }
}
"""

_ARGTYPES = (ctypes.c_long, ctypes.c_int, *[ctypes.c_void_p] * 5, ctypes.c_double, ctypes.c_int,
             *[ctypes.c_void_p] * 4)


def _load():
    return c_function("lmpg_channel_qp", _SOURCE, "channel_qp", _ARGTYPES, None)


def available() -> bool:
    return _load() is not None


def solve_channels(u_hat: np.ndarray, u_lo: np.ndarray, u_hi: np.ndarray, y_lo: np.ndarray, y_hi: np.ndarray,
                   tol: float = 1e-9, max_iter: int = 60):
    """All rows (N, n) at once: inputs ``u`` (N, n), masks ``frozen`` (inputs at a bound) and ``pinned``
    (accumulated inputs at a bound) (N, n) bool, and ``converged`` (N,) bool. Needs the compiled kernel
    (:func:`available`)."""
    fn = _load()
    if fn is None:
        raise RuntimeError("the channel-QP kernel needs a C compiler")
    rows, n = u_hat.shape
    if n > MAX_N:
        raise ValueError(f"horizon {n} exceeds the kernel's {MAX_N} stages")
    args = [np.ascontiguousarray(a, dtype=np.float64) for a in (u_hat, y_hi, -y_lo, u_hi, -u_lo)]
    u = np.empty((rows, n))
    frozen = np.empty((rows, n), dtype=np.uint8)
    pinned = np.empty((rows, n), dtype=np.uint8)
    iters = np.empty(rows, dtype=np.int32)
    fn(rows, n, *[a.ctypes.data for a in args], tol, max_iter, u.ctypes.data, frozen.ctypes.data,
       pinned.ctypes.data, iters.ctypes.data)
    return u, frozen.astype(bool), pinned.astype(bool), iters >= 0


class ChannelSolver:
    """:func:`solve_channels` for a fixed shape (rows, n) with its buffers allocated once: the planner's
    inference path, where the per-call allocations cost more than the kernel. Same kernel, same numbers."""

    def __init__(self, rows: int, n: int, tol: float = 1e-9, max_iter: int = 60):
        self._fn = _load()
        if self._fn is None:
            raise RuntimeError("the channel-QP kernel needs a C compiler")
        if n > MAX_N:
            raise ValueError(f"horizon {n} exceeds the kernel's {MAX_N} stages")
        self.rows, self.n, self.tol, self.max_iter = rows, n, tol, max_iter
        self._in = np.empty((5, rows, n))            # u_hat, y_hi, -y_lo, u_hi, -u_lo
        self._u = np.empty((rows, n))
        self._frozen = np.empty((rows, n), dtype=np.uint8)
        self._pinned = np.empty((rows, n), dtype=np.uint8)
        self._iters = np.empty(rows, dtype=np.int32)
        self._ptrs = [a.ctypes.data for a in self._in] + [self._u.ctypes.data, self._frozen.ctypes.data,
                                                          self._pinned.ctypes.data, self._iters.ctypes.data]

    def __call__(self, u_hat: np.ndarray, u_lo: np.ndarray, u_hi: np.ndarray, y_lo: np.ndarray,
                 y_hi: np.ndarray) -> tuple[np.ndarray, bool]:
        """Inputs ``u`` (rows, n) (a view of this solver's buffer: copy to keep) and whether all converged."""
        buf = self._in
        buf[0], buf[1], buf[3] = u_hat, y_hi, u_hi
        np.negative(y_lo, out=buf[2])
        np.negative(u_lo, out=buf[4])
        p = self._ptrs
        self._fn(self.rows, self.n, p[0], p[1], p[2], p[3], p[4], self.tol, self.max_iter, p[5], p[6], p[7],
                 p[8])
        return self._u, bool((self._iters >= 0).all())
