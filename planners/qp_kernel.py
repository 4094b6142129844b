"""``planners.qp.DenseQP``'s active-set iteration in C: the same method, step for step, without numpy's per-call
overhead (~80 us an active-set change in numpy against a few us here, for the 60-100 variable QPs of the
planners).

Same rules as the numpy reference ``DenseQP._active_set_numpy``: solve the equality problem of the working set
through the Cholesky factor ``L`` of ``H`` (columns ``Y = L^-1 A_W^T`` kept per working row), drop the bound whose
multiplier has the most wrong sign, else add the most violated bound, first removing the working bound a pure dual
step drives to zero when the new row depends on the working ones (Goldfarb-Idnani). Ties go to the lowest index,
as ``np.argmax`` / ``np.argmin``. Small systems by LU with partial pivoting, as LAPACK's ``gesv``. The answer
agrees with the numpy path to rounding (``tests/test_qp.py``); for identical inputs it is bit-identical. Where the
numpy path would need a least-squares fit (a singular working-set Gram matrix, which independent working rows
never give) the kernel says so and the caller runs the numpy path.
"""

from __future__ import annotations

import ctypes

import numpy as np

from planners.c_kernel import c_function

SOLVED, FAILED, USE_NUMPY = 1, 0, 2

_SOURCE = r"""
#include <math.h>
#include <string.h>

#define FEAS_TOL 1e-9
#define DUAL_TOL 1e-10

static int DIAG;  /* L is diagonal (set per call): the substitutions are divisions */

/* y <- L^-1 y for lower-triangular L (row-major n x n); y[j] = 0 for j < start */
static void forward(int n, const double *L, double *y, int start) {
    if (DIAG) {
        for (int i = start; i < n; ++i) y[i] /= L[(long)i * n + i];
        return;
    }
    for (int i = start; i < n; ++i) {
        const double *row = L + (long)i * n;
        double s = y[i];
        for (int j = start; j < i; ++j) s -= row[j] * y[j];
        y[i] = s / row[i];
    }
}

/* x <- L^-T x */
static void backward(int n, const double *L, double *x) {
    if (DIAG) {
        for (int i = 0; i < n; ++i) x[i] /= L[(long)i * n + i];
        return;
    }
    for (int i = n - 1; i >= 0; --i) {
        double s = x[i];
        for (int j = i + 1; j < n; ++j) s -= L[(long)j * n + i] * x[j];
        x[i] = s / L[(long)i * n + i];
    }
}

/* b <- a^-1 b by LU with partial pivoting (a, w x w row-major, is overwritten); 0 if a pivot is exactly zero */
static int lu_solve(int w, double *a, double *b) {
    for (int k = 0; k < w; ++k) {
        int p = k;
        double best = fabs(a[(long)k * w + k]);
        for (int i = k + 1; i < w; ++i) {
            double v = fabs(a[(long)i * w + k]);
            if (v > best) { best = v; p = i; }
        }
        if (best == 0.0) return 0;
        if (p != k) {
            for (int j = 0; j < w; ++j) {
                double t = a[(long)k * w + j]; a[(long)k * w + j] = a[(long)p * w + j]; a[(long)p * w + j] = t;
            }
            double t = b[k]; b[k] = b[p]; b[p] = t;
        }
        double piv = a[(long)k * w + k];
        for (int i = k + 1; i < w; ++i) {
            double f = a[(long)i * w + k] / piv;
            if (f == 0.0) continue;
            for (int j = k + 1; j < w; ++j) a[(long)i * w + j] -= f * a[(long)k * w + j];
            b[i] -= f * b[k];
        }
    }
    for (int i = w - 1; i >= 0; --i) {
        double s = b[i];
        for (int j = i + 1; j < w; ++j) s -= a[(long)i * w + j] * b[j];
        b[i] = s / a[(long)i * w + i];
    }
    return 1;
}

static double dot(int n, const double *a, const double *b) {
    double s = 0.0;
    for (int i = 0; i < n; ++i) s += a[i] * b[i];
    return s;
}

/* column y = L^-1 a_r of row r of A = [I; C] */
static void row_column(int n, const double *A, const double *L, int r, double *y) {
    if (r < n) {
        memset(y, 0, sizeof(double) * n);
        y[r] = 1.0;
        forward(n, L, y, r);
    } else {
        memcpy(y, A + (long)r * n, sizeof(double) * n);
        forward(n, L, y, 0);
    }
}

static void drop(int n, int *w, int k, int *rows, int *sides, double *Y, double *G, double *yq) {
    for (int j = k; j + 1 < *w; ++j) {
        rows[j] = rows[j + 1];
        sides[j] = sides[j + 1];
        yq[j] = yq[j + 1];
        memcpy(Y + (long)j * n, Y + (long)(j + 1) * n, sizeof(double) * n);
    }
    --*w;
    for (int i = k; i < *w; ++i)  /* rows up */
        memcpy(G + (long)i * n, G + (long)(i + 1) * n, sizeof(double) * (*w + 1));
    for (int i = 0; i < *w; ++i)  /* columns left */
        for (int j = k; j < *w; ++j) G[(long)i * n + j] = G[(long)i * n + j + 1];
}

/* append column y (its Gram entries with the working columns in gy, w of them) */
static void append(int n, int *w, int r, int side, const double *y, const double *gy, const double *q, int *rows,
                   int *sides, double *Y, double *G, double *yq) {
    int k = *w;
    rows[k] = r; sides[k] = side;
    memcpy(Y + (long)k * n, y, sizeof(double) * n);
    for (int j = 0; j < k; ++j) G[(long)j * n + k] = G[(long)k * n + j] = gy[j];
    G[(long)k * n + k] = dot(n, y, y);
    yq[k] = dot(n, y, q);
    *w = k + 1;
}

/* S (w x w, contiguous) <- the Gram matrix G (stride n) */
static void gram_copy(int n, int w, const double *G, double *S) {
    for (int i = 0; i < w; ++i) memcpy(S + (long)i * w, G + (long)i * n, sizeof(double) * w);
}

/* The active-set iteration of DenseQP._active_set_numpy. A (n+m) x n, L n x n row-major; q = L^-1 g; working set
   rows/sides/count in and (solved) out, capacity n. work: 3 n^2 + 8 n + 2 (n + m) doubles, iwork: m (n + 1) + 1
   ints. The Gram matrix of the working columns is kept up to date (not rebuilt each change) and the general rows
   are read as sparse rows: the sums are the dense ones without their zero terms, so the answers are the same.
   Returns 1 solved (x), 0 failed (infeasible, singular, or max_changes spent), 2 the numpy path is needed. */
int active_set(int n, int m, const double *A, const double *L, int diag, const double *q, const double *lo,
               const double *hi, int *rows, int *sides, int *count, int max_changes, double *x, long *changes,
               double *work, int *iwork) {
    int nm = n + m;
    DIAG = diag;
    double *Y = work, *S = Y + (long)n * n, *G = S + (long)n * n, *lam = G + (long)n * n, *rhs = lam + n,
           *yr = rhs + n, *coef = yr + n, *tmp = coef + n, *ratio = tmp + n, *gy = ratio + n, *yq = gy + n,
           *ax = yq + n, *tol = ax + nm;
    int *ptr = iwork, *idx = iwork + m + 1;
    int wr[4096], ws[4096];
    if (n > 4096) return 2;
    /* the general rows' nonzeros (rows unbounded both ways are never read) */
    ptr[0] = 0;
    for (int i = 0; i < m; ++i) {
        int k = ptr[i];
        if (isfinite(lo[n + i]) || isfinite(hi[n + i])) {
            const double *a = A + (long)(n + i) * n;
            for (int j = 0; j < n; ++j) if (a[j] != 0.0) idx[k++] = j;
        }
        ptr[i + 1] = k;
    }
    int w = 0;
    for (int j = 0; j < *count && w < n; ++j) {
        int r = rows[j], s = sides[j];
        double b = s > 0 ? hi[r] : lo[r];
        if (!isfinite(b)) continue;
        row_column(n, A, L, r, yr);
        for (int i = 0; i < w; ++i) gy[i] = dot(n, Y + (long)i * n, yr);
        append(n, &w, r, s, yr, gy, q, wr, ws, Y, G, yq);
    }
    for (int i = 0; i < nm; ++i) {
        double a = isfinite(lo[i]) ? fabs(lo[i]) : 0.0, b = isfinite(hi[i]) ? fabs(hi[i]) : 0.0;
        double big = a > b ? a : b;
        tol[i] = FEAS_TOL * (big > 1.0 ? big : 1.0);
    }
    long changed = 0;
    int status = 0;
    for (int it = 0; it < max_changes; ++it) {
        /* the equality problem of the working set */
        memcpy(tmp, q, sizeof(double) * n);
        if (w > 0) {
            gram_copy(n, w, G, S);
            for (int j = 0; j < w; ++j) rhs[j] = (ws[j] > 0 ? hi[wr[j]] : lo[wr[j]]) + yq[j];
            if (!lu_solve(w, S, rhs)) { status = 0; goto out; }
            for (int j = 0; j < w; ++j) {
                lam[j] = -rhs[j];
                if (!isfinite(lam[j])) { status = 0; goto out; }
            }
            for (int j = 0; j < w; ++j) {
                const double *y = Y + (long)j * n;
                double l = lam[j];
                for (int i = 0; i < n; ++i) tmp[i] += y[i] * l;
            }
        }
        backward(n, L, tmp);
        for (int i = 0; i < n; ++i) x[i] = -tmp[i];
        /* drop first: a bound pulling the wrong way */
        if (w > 0) {
            int k = 0;
            double worst = lam[0] * ws[0], big = fabs(lam[0]);
            for (int j = 1; j < w; ++j) {
                double v = lam[j] * ws[j];
                if (v < worst) { worst = v; k = j; }
                if (fabs(lam[j]) > big) big = fabs(lam[j]);
            }
            if (worst < -DUAL_TOL * (big > 1.0 ? big : 1.0)) {
                drop(n, &w, k, wr, ws, Y, G, yq);
                ++changed;
                continue;
            }
        }
        /* the most violated bound */
        int r = -1;
        double worst = -INFINITY, below_r = 0.0, above_r = 0.0;
        for (int i = 0; i < n; ++i) ax[i] = x[i];
        for (int i = 0; i < m; ++i) {
            if (ptr[i + 1] == ptr[i] && !(isfinite(lo[n + i]) || isfinite(hi[n + i]))) {
                ax[n + i] = NAN;  /* a row unbounded both ways can never be violated */
                continue;
            }
            const double *a = A + (long)(n + i) * n;
            double v = 0.0;
            for (int k = ptr[i]; k < ptr[i + 1]; ++k) v += a[idx[k]] * x[idx[k]];
            ax[n + i] = v;
        }
        for (int j = 0; j < w; ++j) ax[wr[j]] = NAN;  /* working rows take no part */
        for (int i = 0; i < nm; ++i) {
            if (isnan(ax[i])) continue;
            double below = lo[i] - ax[i], above = ax[i] - hi[i];
            double v = below > above ? below : above;
            if (r < 0 || v > worst) { worst = v; r = i; below_r = below; above_r = above; }
        }
        if (r < 0 || worst <= tol[r]) { status = 1; goto out; }
        int side = above_r > below_r ? 1 : -1;
        row_column(n, A, L, r, yr);
        for (int j = 0; j < w; ++j) gy[j] = dot(n, Y + (long)j * n, yr);
        if (w > 0) {
            /* does row r depend on the working rows? normal equations of Y coef = yr */
            gram_copy(n, w, G, S);
            memcpy(coef, gy, sizeof(double) * w);
            if (!lu_solve(w, S, coef)) { status = 2; goto out; }
            double res = 0.0, norm = 0.0;
            for (int i = 0; i < n; ++i) {
                double s = -yr[i];
                for (int j = 0; j < w; ++j) s += Y[(long)j * n + i] * coef[j];
                res += s * s;
                norm += yr[i] * yr[i];
            }
            res = sqrt(res); norm = sqrt(norm);
            if (!(res > 1e-9 * (norm > 1.0 ? norm : 1.0))) {
                int block = -1;
                double best = 0.0;
                for (int j = 0; j < w; ++j) {
                    ratio[j] = side * coef[j] * ws[j];
                    if (ratio[j] > 1e-12) {
                        double v = ws[j] * lam[j] / ratio[j];
                        if (block < 0 || v < best) { best = v; block = j; }
                    }
                }
                if (block < 0) { status = 0; goto out; }  /* no point meets them all: infeasible */
                drop(n, &w, block, wr, ws, Y, G, yq);
                for (int j = block; j < w; ++j) gy[j] = gy[j + 1];
                ++changed;
            }
        }
        if (w >= n) { status = 2; goto out; }
        append(n, &w, r, side, yr, gy, q, wr, ws, Y, G, yq);
        ++changed;
    }
out:
    *changes = changed;
    if (status == 1) {
        for (int j = 0; j < w; ++j) { rows[j] = wr[j]; sides[j] = ws[j]; }
        *count = w;
    }
    return status;
}
"""

_ARGTYPES = (ctypes.c_int, ctypes.c_int, ctypes.c_void_p, ctypes.c_void_p, ctypes.c_int, *[ctypes.c_void_p] * 6,
             ctypes.c_int, *[ctypes.c_void_p] * 4)


def _load():
    return c_function("dense_qp_active_set", _SOURCE, "active_set", _ARGTYPES, ctypes.c_int)


def available() -> bool:
    """Whether the kernel could be built (a C compiler is present)."""
    return _load() is not None


class ActiveSetKernel:
    """The kernel for QPs of ``n`` variables and ``m`` general rows, with its buffers allocated once."""

    def __init__(self, n: int, m: int):
        if _load() is None:
            raise RuntimeError("the active-set kernel needs a C compiler")
        self.n, self.m = n, m
        self._work = np.empty(3 * n * n + 8 * n + 2 * (n + m))
        self._iwork = np.empty(m * (n + 1) + 1, dtype=np.int32)
        self._rows = np.empty(n, dtype=np.int32)
        self._sides = np.empty(n, dtype=np.int32)
        self._count = ctypes.c_int(0)
        self._changes = ctypes.c_long(0)
        # the per-call arguments that never move: pointers taken once (each attribute access costs ~1 us)
        self._fn = _load()
        self._fixed = (ctypes.byref(self._count), ctypes.byref(self._changes), self._work.ctypes.data,
                       self._rows.ctypes.data, self._sides.ctypes.data, self._iwork.ctypes.data)

    def __call__(self, a: np.ndarray, chol_rowmajor: np.ndarray, q: np.ndarray, lo: np.ndarray, hi: np.ndarray,
                 working: list[tuple[int, int]], max_changes: int,
                 diagonal: bool = False) -> tuple[int, np.ndarray, list[tuple[int, int]], int]:
        """(status, x, working set, changes) for ``A = [I; C]`` (n + m, n) C-contiguous, the row-major Cholesky
        factor of ``H`` (``diagonal``: it is, and the substitutions are divisions), ``q = L^-1 g`` and the bounds
        (n + m,), all float64 and C-contiguous; ``working``: the warm start."""
        count = min(len(working), self.n)
        rows, sides = self._rows, self._sides
        for j in range(count):
            rows[j], sides[j] = working[j]
        self._count.value = count
        x = np.empty(self.n)
        count_p, changes_p, work_p, rows_p, sides_p, iwork_p = self._fixed
        status = self._fn(self.n, self.m, a.ctypes.data, chol_rowmajor.ctypes.data, diagonal, q.ctypes.data,
                     lo.ctypes.data, hi.ctypes.data, rows_p, sides_p, count_p, max_changes, x.ctypes.data,
                     changes_p, work_p, iwork_p)
        solved = []
        if status == SOLVED:
            solved = list(zip(rows[:self._count.value].tolist(), sides[:self._count.value].tolist(), strict=True))
        return status, x, solved, self._changes.value
