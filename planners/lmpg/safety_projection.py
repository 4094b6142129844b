"""The guard's first repair: the policy's reference projected onto the rules it checks, not replaced.

LMPG's layer (paper Sec. V) returns the feasible strategy closest to the network's reference inputs ``u_hat``
under the dynamics and the actuation limits. Where that plan breaks a rule the guard checks
(``planners.lmpg.planner``) within its first ``g`` stages — the role's speed limit (R6) or, for the attacker,
the distance to the predicted defender (R3) — this module solves the same projection with those rules added as
hard constraints, linearised about the current plan (sequential convex projection):

    min_J  1/2 |J - J_hat|^2   s.t.  a_lo <= a_k(J) <= a_hi                        (actuation, every stage)
                                     n_k . v_k(J) <= v_max            k <= g, n_k = v_k / |v_k|   (R6)
                                     m_k . (p_k(J) - q_k) >= r        k <= g, m_k = (p_k - q_k) / |p_k - q_k|  (R3)
                                     |e . (p_k(J) - c_k)| <= w        k <= g, e: the centre line's normals at
                                                                      c_k, the point nearest p_k (corridor)

over the three jerk channels ``J`` (K, 3) (``dv_theta`` does not move the drone and keeps the layer's value);
``p_k, v_k, a_k`` are exact linear functions of ``J`` (the condensed planner model). The loop re-linearises
until the plan passes the guard's own check or ``iterations`` are spent. R3's row is a supporting half-space of
the (non-convex) outside of the ball, so meeting it meets R3; R6's row is a cut of the convex ball, which a
plan that turns can meet while still too fast, so the cuts of every iterate are kept (Kelley's cutting planes:
the polyhedron closes in on the ball). A rule row no jerk in the box can meet (the drone already too close,
too fast or too wide in the first stages) asks for what the box allows. One dense 60-variable QP per iteration
with the exact active-set solver of ``planners.qp``, warm-started from the previous iteration's active set.

Measured (docs/results.md, 40 async races against ``mpc_cvel`` on the lemniscate, load ~2): lmpg's solve p50
1.25 ms against 4.7 ms with the SQP repairing every guarded plan; 70-75 % won against 80-88 % (the SQP
repairs the 16-20 % of guarded plans the projection cannot).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from planners.dynamics import NU, NX, ActuationLimits, PointMassModel
from planners.qp import DenseQP

_JERK = 3


class SafetyProjection:
    """Projection of the network's jerk references onto the actuation limits and the guard's linearised rules,
    for one player's plans (the model's horizon ``K``; the rules over stages ``1..stages``)."""

    def __init__(self, model: PointMassModel, limits: ActuationLimits, stages: int, iterations: int = 3):
        k = model.horizon
        self.model, self.k, self.g, self.iterations = model, k, max(1, min(stages, k)), max(1, iterations)
        g, n = self.g, _JERK * k
        sx, su = model.condensed
        jerk_cols = np.array([j * NU + c for j in range(k) for c in range(_JERK)])
        su = su[:, jerk_cols]                                     # (11K, 3K): states of stages 1..K from J
        self._sx = sx
        rows = lambda comp: np.array([s * NX + c for s in range(k) for c in comp])  # noqa: E731
        self._pos, self._vel, self._acc = rows(range(0, 3)), rows(range(3, 6)), rows(range(6, 9))
        self._su_pos = su[self._pos].reshape(k, 3, -1)[:g]        # (g, 3, 3K)
        self._su_vel = su[self._vel].reshape(k, 3, -1)[:g]
        ulb, uub = limits.input_bounds()
        self._j_lo, self._j_hi = np.tile(ulb[:_JERK], k), np.tile(uub[:_JERK], k)
        xlb, xub = limits.state_bounds()
        self._a_lo, self._a_hi = np.tile(xlb[6:9], k), np.tile(xub[6:9], k)
        # the most the jerk box can move each stage's acceleration from the initial state's (a bound the initial
        # state already breaks is relaxed to what is reachable, as the layer's ``channel_bounds``)
        self._a_reach = np.repeat(np.arange(1, k + 1) * model.dt, _JERK) * np.tile(uub[:_JERK], k)
        # rows: accelerations (3K), R3 (g), corridor (2g), R6 cuts (g per iteration); unused rows are unbounded
        self._r3, self._corridor, self._r6 = n, n + g, n + 3 * g
        self._c = np.zeros((n + 3 * g + g * self.iterations, n))
        self._c[:n] = su[self._acc]
        # no proxsuite fallback: a QP the active set cannot settle is (nearly always) infeasible, and proxsuite took
        # 80-180 ms to say so; the guard's SQP takes over instead
        self._qp = DenseQP(n, self._c, constant_hessian=np.eye(n), fallback=False)

    def __call__(self, x0: np.ndarray, u_hat: np.ndarray, us: np.ndarray, v_max: float | np.ndarray,
                 defender: np.ndarray | None, radius: float, safe: Callable[[np.ndarray], bool],
                 centre: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]] | None = None,
                 corridor_m: float = 0.0) -> np.ndarray | None:
        """Inputs (K, 4) closest to ``u_hat`` (K, 4) within the limits and the linearised rules, starting from the
        layer's plan ``us`` (K, 4) from state ``x0`` (11,): speed at most ``v_max`` m/s (or per stage, (g,)); with
        ``defender`` (K + 1, 3), its predicted positions, at least ``radius`` m from them; with
        ``centre(positions) -> (points, tangents)`` (the centre line nearest to (g, 3) positions) and
        ``corridor_m`` > 0, within that box around it. ``safe(states) -> bool`` is the guard's own check of a
        rolled-out plan (K + 1, 11). None if a QP is infeasible or no iterate passes ``safe``."""
        k, g, n = self.k, self.g, _JERK * self.k
        free = self._sx @ x0                                       # (11K,): the states with J = 0
        a0 = free[self._acc]
        v_free = free[self._vel].reshape(k, 3)[:g]
        p_free = free[self._pos].reshape(k, 3)[:g]
        c = self._c
        c[n:] = 0.0
        lo, hi = np.full(c.shape[0], -np.inf), np.full(c.shape[0], np.inf)
        lo[:n] = np.minimum(self._a_lo, a0 + self._a_reach) - a0
        hi[:n] = np.maximum(self._a_hi, a0 - self._a_reach) - a0
        target = np.ascontiguousarray(u_hat[:, :_JERK]).ravel()
        jerk = np.ascontiguousarray(us[:, :_JERK]).ravel()
        out = np.array(us, dtype=float)
        for i in range(self.iterations):
            v = v_free + self._su_vel @ jerk
            p = p_free + self._su_pos @ jerk
            speed = np.linalg.norm(v, axis=1)
            moving = speed > 1e-9
            nv = v / np.where(moving, speed, 1.0)[:, None]
            rows = slice(self._r6 + i * g, self._r6 + (i + 1) * g)
            c[rows] = np.einsum("ki,kij->kj", nv, self._su_vel)
            hi[rows] = np.where(moving, v_max - np.einsum("ki,ki->k", nv, v_free), np.inf)
            if defender is not None:
                gap = p - defender[1:1 + g]
                dist = np.linalg.norm(gap, axis=1)
                apart = dist > 1e-9
                m = gap / np.where(apart, dist, 1.0)[:, None]
                rows = slice(self._r3, self._r3 + g)
                c[rows] = np.einsum("ki,kij->kj", m, self._su_pos)
                lo[rows] = np.where(apart, radius + np.einsum("ki,ki->k", m, defender[1:1 + g] - p_free), -np.inf)
            if centre is not None and corridor_m > 0:
                points, tangents = centre(p)
                e1 = np.cross(tangents, [0.0, 0.0, 1.0])
                e1 /= np.maximum(np.linalg.norm(e1, axis=1), 1e-9)[:, None]
                for j, e in enumerate((e1, np.cross(tangents, e1))):
                    rows = slice(self._corridor + j * g, self._corridor + (j + 1) * g)
                    c[rows] = np.einsum("ki,kij->kj", e, self._su_pos)
                    mid = np.einsum("ki,ki->k", e, points - p_free)
                    lo[rows], hi[rows] = mid - corridor_m, mid + corridor_m
            # a rule row no jerk in the box can meet (the drone already too close, too fast or too wide at the
            # first stages) asks for the most the box allows instead; the guard's check judges the outcome
            reach = np.abs(c[n:]) @ self._j_hi
            lo[n:] = np.minimum(lo[n:], reach)
            hi[n:] = np.maximum(hi[n:], -reach)
            self._qp.set_rows(c)
            solution = self._qp.solve(-target, lo, hi, self._j_lo, self._j_hi)
            if solution is None:
                return None
            jerk = solution
            out[:, :_JERK] = jerk.reshape(k, _JERK)
            if safe(self.model.rollout(x0, out)):
                return out
        return None
