"""The planner model: an 11-state jerk-controlled point mass with track progress (paper Eq. 3).

State ``x = [p(3), v(3), a(3), theta, v_theta]`` (world ENU, SI units; ``theta`` is arc length along the
track in metres, ``v_theta`` its rate), input ``u = [j(3), dv_theta]``. The continuous model
``x_dot = [v, a, j, v_theta, dv_theta]`` is linear; :class:`PointMassModel` holds its exact zero-order-hold
discretisation, for the planner step ``dt`` and for any sub-interval (to sample a plan at arbitrary times).

The actuation limits ``h(u) >= 0`` of paper Eq. 2 (design.md §4) are :class:`ActuationLimits`: a jerk box and a
``dv_theta`` box on the input, and, through the dynamics, an acceleration box (thrust limits) and
``0 <= v_theta <= v_theta_max`` on the states the inputs produce.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np
from scipy.linalg import expm

NX = 11
NU = 4
POS = slice(0, 3)
VEL = slice(3, 6)
ACC = slice(6, 9)
THETA = 9
VTHETA = 10
JERK = slice(0, 3)
DVTHETA = 3


def continuous_matrices() -> tuple[np.ndarray, np.ndarray]:
    """``(Ac, Bc)`` of ``x_dot = Ac x + Bc u``."""
    ac = np.zeros((NX, NX))
    bc = np.zeros((NX, NU))
    ac[POS, VEL] = np.eye(3)
    ac[VEL, ACC] = np.eye(3)
    bc[ACC, JERK] = np.eye(3)
    ac[THETA, VTHETA] = 1.0
    bc[VTHETA, DVTHETA] = 1.0
    return ac, bc


def zoh(tau) -> tuple[np.ndarray, np.ndarray]:
    """Exact ZOH transition over ``tau`` seconds, in closed form (chains of integrators).

    ``tau`` scalar -> ``(A (11, 11), B (11, 4))``; ``tau`` of shape (n,) -> ``(A (n, 11, 11), B (n, 11, 4))``.
    """
    t = np.atleast_1d(np.asarray(tau, dtype=float))
    n = t.shape[0]
    a = np.broadcast_to(np.eye(NX), (n, NX, NX)).copy()
    b = np.zeros((n, NX, NU))
    i3 = np.eye(3)
    a[:, POS, VEL] = t[:, None, None] * i3
    a[:, POS, ACC] = (0.5 * t**2)[:, None, None] * i3
    a[:, VEL, ACC] = t[:, None, None] * i3
    b[:, POS, JERK] = (t**3 / 6.0)[:, None, None] * i3
    b[:, VEL, JERK] = (0.5 * t**2)[:, None, None] * i3
    b[:, ACC, JERK] = t[:, None, None] * i3
    a[:, THETA, VTHETA] = t
    b[:, THETA, DVTHETA] = 0.5 * t**2
    b[:, VTHETA, DVTHETA] = t
    if np.ndim(tau) == 0:
        return a[0], b[0]
    return a, b


def zoh_expm(dt: float) -> tuple[np.ndarray, np.ndarray]:
    """The same discretisation from the matrix exponential (Van Loan); an independent check of :func:`zoh`."""
    ac, bc = continuous_matrices()
    m = np.zeros((NX + NU, NX + NU))
    m[:NX, :NX] = ac
    m[:NX, NX:] = bc
    e = expm(m * dt)
    return e[:NX, :NX], e[:NX, NX:]


@dataclass(frozen=True)
class PointMassModel:
    """Discrete planner model ``x[k+1] = A x[k] + B u[k]`` with step ``dt`` seconds over ``horizon`` stages."""

    dt: float
    horizon: int

    @cached_property
    def A(self) -> np.ndarray:
        return zoh(self.dt)[0]

    @cached_property
    def B(self) -> np.ndarray:
        return zoh(self.dt)[1]

    def step(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        return self.A @ x + self.B @ u

    def rollout(self, x0: np.ndarray, us: np.ndarray) -> np.ndarray:
        """States ``(len(us) + 1, 11)`` from ``x0`` under inputs ``us`` of shape (n, 4)."""
        xs = np.empty((len(us) + 1, NX))
        xs[0] = x0
        if len(us) == self.horizon:  # one product with the condensed matrices: ~20x faster than the loop
            sx, su = self.condensed
            xs[1:] = (sx @ x0 + su @ np.ravel(us)).reshape(self.horizon, NX)
            return xs
        for k, u in enumerate(us):
            xs[k + 1] = self.A @ xs[k] + self.B @ u
        return xs

    @cached_property
    def condensed(self) -> tuple[np.ndarray, np.ndarray]:
        """``(Sx, Su)`` with ``X = Sx x0 + Su U``: ``X`` stacks x[1..K] (11K,), ``U`` stacks u[0..K-1] (4K,)."""
        k_ = self.horizon
        sx = np.zeros((k_ * NX, NX))
        su = np.zeros((k_ * NX, k_ * NU))
        power = np.eye(NX)
        powers = []
        for _ in range(k_ + 1):
            powers.append(power)
            power = self.A @ power
        for k in range(k_):
            sx[k * NX:(k + 1) * NX] = powers[k + 1]
            for j in range(k + 1):
                su[k * NX:(k + 1) * NX, j * NU:(j + 1) * NU] = powers[k - j] @ self.B
        return sx, su

    def propagate(self, x: np.ndarray, u: np.ndarray, tau) -> np.ndarray:
        """Exact state after ``tau`` seconds (scalar or (n,)) holding input ``u`` from state ``x``."""
        a, b = zoh(tau)
        return a @ x + b @ u


@dataclass(frozen=True)
class ActuationLimits:
    """Hard limits ``h(u) >= 0`` (SI units): input boxes and, via the dynamics, state boxes."""

    jerk_max: float
    accel_xy_max: float
    accel_z_min: float
    accel_z_max: float
    dv_theta_max: float
    v_theta_max: float

    def input_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        ub = np.array([self.jerk_max] * 3 + [self.dv_theta_max])
        return -ub, ub

    def state_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Per-component bounds on x[1..K]; unconstrained components are +-inf."""
        lb = np.full(NX, -np.inf)
        ub = np.full(NX, np.inf)
        lb[ACC] = [-self.accel_xy_max, -self.accel_xy_max, self.accel_z_min]
        ub[ACC] = [self.accel_xy_max, self.accel_xy_max, self.accel_z_max]
        lb[VTHETA], ub[VTHETA] = 0.0, self.v_theta_max
        return lb, ub

    @staticmethod
    def constrained_states() -> np.ndarray:
        """Indices of the state components that carry bounds (acceleration, v_theta)."""
        return np.array([6, 7, 8, VTHETA])

    def h(self, xs: np.ndarray, us: np.ndarray) -> np.ndarray:
        """All limits as one vector that is >= 0 when satisfied: inputs ``us`` (K, 4), states ``xs`` (K, 11)."""
        ulb, uub = self.input_bounds()
        xlb, xub = self.state_bounds()
        idx = self.constrained_states()
        return np.concatenate([
            (us - ulb).ravel(), (uub - us).ravel(),
            (xs[:, idx] - xlb[idx]).ravel(), (xub[idx] - xs[:, idx]).ravel(),
        ])
