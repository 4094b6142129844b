"""The centre line's Taylor coefficients in C: the hot path of every cost evaluation.

Every evaluation of the cost (SQP line searches, the game's ``F`` and ``J``) needs the spline's value and three
derivatives at each stage's ``theta``. In numpy that is ~15 array operations of a few elements, ~30-50 us; this
kernel does it in a loop in C (~2 us plus the call), compiled once and cached (``planners.c_kernel``); without
a compiler the numpy path is used.
"""

from __future__ import annotations

import ctypes

import numpy as np

from planners.c_kernel import load_c_kernel

_SOURCE = r"""
#include <math.h>
/* coef: m intervals x 12 (c0 xyz, c1 xyz, c2 xyz, c3 xyz) of c0 t^3 + c1 t^2 + c2 t + c3;
   out: n rows x 13: theta, p(3), p'(3), p''/2 (3), p'''/6 (3). */
void track_taylor(const double *coef, long m, double h, double length, const double *s, long n, double *out) {
    for (long i = 0; i < n; ++i) {
        double sm = fmod(s[i], length);
        if (sm < 0.0) sm += length;
        long k = (long)(sm / h);
        if (k > m - 1) k = m - 1;
        if (k < 0) k = 0;
        double t = sm - (double)k * h;
        const double *c = coef + 12 * k;
        double *o = out + 13 * i;
        o[0] = s[i];
        for (int d = 0; d < 3; ++d) {
            double c0 = c[d], c1 = c[3 + d], c2 = c[6 + d], c3 = c[9 + d];
            o[1 + d] = ((c0 * t + c1) * t + c2) * t + c3;
            o[4 + d] = (3.0 * c0 * t + 2.0 * c1) * t + c2;
            o[7 + d] = 3.0 * c0 * t + c1;
            o[10 + d] = c0;
        }
    }
}

/* Track.project's local Newton (Track._newton_from) for n points in turn, each from the previous one's answer
   (the first from s_hint): out[i] the arc length, or NAN where it did not converge to a local minimum within
   window of its start and lost_distance of the point (the caller then searches as Track.project does, and the
   points after it start again from that answer). Returns the index of the first NAN, or n. */
long track_newton_chain(const double *coef, long m, double h, double length, const double *p, long n,
                        double s_hint, double window, double lost_distance, double *out) {
    double s = s_hint, max_step = 0.25 * window;
    for (long k = 0; k < n; ++k) {
        double px = p[3 * k], py = p[3 * k + 1], pz = p[3 * k + 2], s0 = s;
        int done = 0;
        for (int it = 0; it < 12; ++it) {
            double sm = fmod(s, length);
            if (sm < 0.0) sm += length;
            long i = (long)(sm / h);
            if (i > m - 1) i = m - 1;
            double t = sm - (double)i * h, t2 = t * t;
            const double *c = coef + 12 * i;
            double cx = c[0] * t2 * t + c[3] * t2 + c[6] * t + c[9];
            double cy = c[1] * t2 * t + c[4] * t2 + c[7] * t + c[10];
            double cz = c[2] * t2 * t + c[5] * t2 + c[8] * t + c[11];
            double dx = 3.0 * c[0] * t2 + 2.0 * c[3] * t + c[6];
            double dy = 3.0 * c[1] * t2 + 2.0 * c[4] * t + c[7];
            double dz = 3.0 * c[2] * t2 + 2.0 * c[5] * t + c[8];
            double ddx = 6.0 * c[0] * t + 2.0 * c[3], ddy = 6.0 * c[1] * t + 2.0 * c[4];
            double ddz = 6.0 * c[2] * t + 2.0 * c[5];
            double ex = px - cx, ey = py - cy, ez = pz - cz;
            double g = -(ex * dx + ey * dy + ez * dz);
            double hess = dx * dx + dy * dy + dz * dz - (ex * ddx + ey * ddy + ez * ddz);
            if (hess <= 1e-9) break;
            double ds = -g / hess;
            if (ds > max_step) ds = max_step;
            if (ds < -max_step) ds = -max_step;
            s += ds;
            if (fabs(ds) < 1e-9) {
                done = !(fabs(s - s0) > window || ex * ex + ey * ey + ez * ez > lost_distance * lost_distance);
                break;
            }
        }
        if (!done) { out[k] = NAN; return k; }
        out[k] = s;
    }
    return n;
}
"""

_lib = None
_chain = None
_tried = False


def _load():
    global _lib, _chain, _tried
    if _tried:
        return _lib
    _tried = True
    lib = load_c_kernel("track_taylor", _SOURCE)
    if lib is None:
        return None
    chain = lib.track_newton_chain
    chain.argtypes = [ctypes.c_void_p, ctypes.c_long, ctypes.c_double, ctypes.c_double, ctypes.c_void_p,
                      ctypes.c_long, ctypes.c_double, ctypes.c_double, ctypes.c_double, ctypes.c_void_p]
    chain.restype = ctypes.c_long
    _chain = chain
    fn = lib.track_taylor
    # Raw pointers: ndpointer's per-call checks cost more than the kernel itself.
    fn.argtypes = [ctypes.c_void_p, ctypes.c_long, ctypes.c_double, ctypes.c_double, ctypes.c_void_p, ctypes.c_long,
                   ctypes.c_void_p]
    fn.restype = None
    _lib = fn
    return _lib


class TaylorKernel:
    """Bound to one track's coefficient table ((m, 12) float64, C order, kept alive here)."""

    def __init__(self, coef12: np.ndarray, h: float, length: float):
        self.fn = _load()
        self.coef = np.ascontiguousarray(coef12, dtype=np.float64)
        self._args = (self.coef.ctypes.data, self.coef.shape[0], float(h), float(length))

    @property
    def available(self) -> bool:
        return self.fn is not None

    def __call__(self, s: np.ndarray) -> np.ndarray:
        """(n, 13) rows [theta, p, p', p''/2, p'''/6] at s."""
        s = np.ascontiguousarray(s, dtype=np.float64).ravel()
        out = np.empty((len(s), 13))
        c, m, h, length = self._args
        self.fn(c, m, h, length, s.ctypes.data, len(s), out.ctypes.data)
        return out

    def newton_chain(self, points: np.ndarray, s_hint: float, window: float,
                     lost_distance: float) -> tuple[np.ndarray, int]:
        """Arc lengths (n,) of ``points`` (n, 3) by the local Newton of ``Track.project``, each from the previous
        one's (the first from ``s_hint``), and the index of the first that did not converge (n if all did; its
        entry and the later ones are then not computed)."""
        p = np.ascontiguousarray(points, dtype=np.float64)
        out = np.empty(len(p))
        c, m, h, length = self._args
        done = _chain(c, m, h, length, p.ctypes.data, len(p), float(s_hint), float(window), float(lost_distance),
                      out.ctypes.data)
        return out, int(done)
