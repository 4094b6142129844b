"""The drone's own trajectories (takeoff, transfers, hover, landing), as :class:`onboard.protocol.Reference`
objects so that the controller samples them exactly like a planner's.

A transfer is the quintic (minimum-jerk) polynomial per axis from ``(p0, v0, a0)`` to rest at ``p1``; its
knots carry the polynomial's p, v and a, and the jerk held over each knot interval is the one that takes
the acceleration from knot to knot.
"""

from __future__ import annotations

import numpy as np

from onboard.protocol import MAX_KNOTS, Reference, ReferenceFlag

MIN_KNOT_DT_S = 0.02


def quintic_coefficients(p0: np.ndarray, v0: np.ndarray, a0: np.ndarray, p1: np.ndarray,
                         duration: float) -> np.ndarray:
    """(6, 3) coefficients c of p(t) = sum c_k t^k with p, v, a = (p0, v0, a0) at 0 and (p1, 0, 0) at T."""
    t = duration
    c = np.zeros((6, 3))
    c[0], c[1], c[2] = p0, v0, 0.5 * a0
    m = np.array([[t**3, t**4, t**5], [3 * t**2, 4 * t**3, 5 * t**4], [6 * t, 12 * t**2, 20 * t**3]])
    rhs = np.vstack([p1 - (p0 + v0 * t + 0.5 * a0 * t * t), -(v0 + a0 * t), -a0])
    c[3:6] = np.linalg.solve(m, rhs)
    return c


def transfer(t0_ns: int, p0: np.ndarray, p1: np.ndarray, duration: float, v0: np.ndarray | None = None,
             a0: np.ndarray | None = None, yaw: float = 0.0) -> Reference:
    """Minimum-jerk transfer to rest at ``p1`` in ``duration`` s, then hold there (``HOLD_AT_END``)."""
    if duration <= 0:
        raise ValueError(f"a transfer needs a positive duration, got {duration}")
    v0 = np.zeros(3) if v0 is None else np.asarray(v0, float)
    a0 = np.zeros(3) if a0 is None else np.asarray(a0, float)
    c = quintic_coefficients(np.asarray(p0, float), v0, a0, np.asarray(p1, float), duration)
    n = min(MAX_KNOTS, max(2, int(np.ceil(duration / MIN_KNOT_DT_S)) + 1))
    t = np.linspace(0.0, duration, n)
    powers = np.vstack([t**k for k in range(6)]).T
    d1 = np.vstack([k * t ** max(k - 1, 0) for k in range(6)]).T
    d2 = np.vstack([k * (k - 1) * t ** max(k - 2, 0) for k in range(6)]).T
    p, v, a = powers @ c, d1 @ c, d2 @ c
    dt = duration / (n - 1)
    j = np.diff(a, axis=0) / dt
    return Reference(t0_ns, dt, p, v, a, j, yaw, ReferenceFlag.HOLD_AT_END)


def hover(t0_ns: int, p: np.ndarray, yaw: float = 0.0) -> Reference:
    """Hold ``p`` from ``t0_ns`` on."""
    p = np.asarray(p, dtype=float)
    z = np.zeros((2, 3))
    return Reference(t0_ns, 1.0, np.vstack([p, p]), z, z.copy(), np.zeros((1, 3)), yaw, ReferenceFlag.HOLD_AT_END)


def descent(t0_ns: int, p0: np.ndarray, speed: float, floor_z: float, yaw: float = 0.0) -> Reference:
    """Straight down at ``speed`` m/s from ``p0`` to ``floor_z`` (below the ground: it presses down), then hold."""
    p0 = np.asarray(p0, dtype=float)
    depth = max(p0[2] - floor_z, 0.05)
    duration = depth / speed
    p1 = p0 - np.array([0.0, 0.0, depth])
    v = np.array([0.0, 0.0, -speed])
    z = np.zeros((2, 3))
    # The last knot's velocity is only what the drone holds past the end: rest, pressing on the ground.
    return Reference(t0_ns, duration, np.vstack([p0, p1]), np.vstack([v, np.zeros(3)]), z, np.zeros((1, 3)), yaw,
                     ReferenceFlag.HOLD_AT_END)
