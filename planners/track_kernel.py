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
"""

_lib = None
_tried = False


def _load():
    global _lib, _tried
    if _tried:
        return _lib
    _tried = True
    lib = load_c_kernel("track_taylor", _SOURCE)
    if lib is None:
        return None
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
