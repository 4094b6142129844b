"""The low-level reference-tracking linear MPC of the fast world (paper Fig. 2c), one QP per 100 Hz step.

Plant and tracker model: the planner model's translational part, a triple integrator per axis
(``x = [p, v, a]``, input jerk), discretised exactly. The tracker follows a plan's states over a short
horizon and its jerk as feed-forward:

    min_U  sum_k |x[k+1] - x_ref(t + (k+1) dt)|^2_Q + |u[k] - j_ref(t + k dt)|^2_R
    s.t.   jerk box, acceleration box (the planner's actuation limits)

condensed in ``U``; the Hessian is constant, so each step only updates the gradient and bounds of a
warm-started QP (``planners.qp``), and most steps are answered by the unconstrained minimiser.
"""

from __future__ import annotations

import numpy as np

from planners.dynamics import ActuationLimits, zoh
from planners.plan import Plan
from planners.qp import DenseQP
from sim_hil.world_config import TrackerSettings

NXT = 9   # p, v, a
NUT = 3   # jerk


def translational_zoh(dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact discretisation of the triple integrator (the planner model without progress states)."""
    a, b = zoh(dt)
    return a[:NXT, :NXT], b[:NXT, :NUT]


class LinearMPCTracker:
    def __init__(self, settings: TrackerSettings, limits: ActuationLimits):
        self.settings = settings
        n = settings.horizon
        self.n = n
        a, b = translational_zoh(settings.dt_s)
        sx = np.zeros((n * NXT, NXT))
        su = np.zeros((n * NXT, n * NUT))
        powers = [np.eye(NXT)]
        for _ in range(n):
            powers.append(a @ powers[-1])
        for k in range(n):
            sx[k * NXT:(k + 1) * NXT] = powers[k + 1]
            for j in range(k + 1):
                su[k * NXT:(k + 1) * NXT, j * NUT:(j + 1) * NUT] = powers[k - j] @ b
        self.sx, self.su = sx, su
        qdiag = np.tile(np.r_[[settings.q_pos] * 3, [settings.q_vel] * 3, [settings.q_acc] * 3], n)
        self._qsu = qdiag[:, None] * su
        self._q = qdiag
        hess = su.T @ self._qsu + settings.r_jerk * np.eye(n * NUT)
        acc_rows = (np.arange(n)[:, None] * NXT + np.arange(6, 9)[None, :]).ravel()
        self._acc_rows = acc_rows
        self._c = su[acc_rows]
        self._alb = np.array([-limits.accel_xy_max, -limits.accel_xy_max, limits.accel_z_min])
        self._aub = np.array([limits.accel_xy_max, limits.accel_xy_max, limits.accel_z_max])
        self._rate = limits.jerk_max * settings.dt_s
        self._jmax = limits.jerk_max
        self._qp = DenseQP(n * NUT, self._c, eps_abs=1e-6, constant_hessian=hess)
        self._box = np.full(n * NUT, self._jmax)
        self._times = settings.dt_s * np.arange(n + 1)

    def command(self, x: np.ndarray, plan: Plan, t: float) -> np.ndarray:
        """Jerk (3,) to apply now to follow ``plan`` from the plant state ``x = [p, v, a]`` at time ``t``."""
        times = t + self._times
        ref = plan.sample(times[1:])[:, :NXT]
        j_ref = plan.input_at(times[:-1])[:, :NUT]
        free = (self.sx @ x).reshape(self.n, NXT)
        err = (free - ref).ravel()
        grad = self._qsu.T @ err - self.settings.r_jerk * j_ref.ravel()
        a0 = x[6:9]
        steps = np.arange(1, self.n + 1)[:, None] * self._rate
        lb = (np.minimum(self._alb, a0 + steps) - free[:, 6:9]).ravel()
        ub = (np.maximum(self._aub, a0 - steps) - free[:, 6:9]).ravel()
        jerks = self._qp.solve(grad, lb, ub, -self._box, self._box)
        if jerks is None:
            # Never leave the drone without a command: fall back to the plan's own jerk, saturated.
            return np.clip(j_ref[0], -self._jmax, self._jmax)
        return jerks[:NUT]
