"""The guard's first repair: the policy's reference projected onto the rules it checks, not replaced.

LMPG's layer (paper Sec. V) returns the feasible strategy closest to the network's reference inputs ``u_hat``
under the dynamics and the actuation limits. Where that plan breaks a rule the guard checks
(``planners.lmpg.planner``) within its first ``g`` stages — the role's speed limit (R6) or, for the attacker,
the distance to the predicted defender (R3) — this module solves the same projection with those rules added as
constraints, linearised about the current plan (sequential convex projection):

    min_J  1/2 |J - J_hat|^2   s.t.  a_lo <= a_k(J) <= a_hi                        (actuation, every stage)
                                     n_k . v_k(J) <= v_max            k <= g, n_k = v_k / |v_k|   (R6)
                                     m_k . (p_k(J) - q_k) >= r        k <= g, m_k = (p_k - q_k) / |p_k - q_k|  (R3)
                                     |e . (p_k(J) - c_k)| <= w        k <= g, e: the centre line's normals at
                                                                      c_k, the point nearest the layer's p_k
                                                                      (corridor)

over the three jerk channels ``J`` (K, 3) (``dv_theta`` does not move the drone and keeps the layer's value);
``p_k, v_k, a_k`` are exact linear functions of ``J`` (the condensed planner model). The loop re-linearises
until the plan passes the guard's own check or ``iterations`` are spent. R3's row is a supporting half-space of
the (non-convex) outside of the ball, so meeting it meets R3; R6's row is a cut of the convex ball, which a
plan that turns can meet while still too fast, so the cuts of every iterate are kept (Kelley's cutting planes:
the polyhedron closes in on the ball).

R3's and R6's rows are elastic: each has a slack of its own, penalised by ``_SLACK_WEIGHT`` (1e6 against the
jerk's unit weight), so a rule the actuation limits cannot meet (the drone already too close or too fast in the
first stages) is met as nearly as they allow, jointly with the other. Such an iterate reports what the rules
could attain (``Attainable``, per stage) and may be flown if the guard's check relaxed to those values passes
(``tolerate``): on 368 race states (``tools.bench_lmpg``) the SQP the guard would run instead came no nearer to
the rules in any of the 27 such states. (Hard, those rows left 36 of 90 repairs infeasible, their active set
spending up to 30 ms to say so.) The corridor's rows stay hard (a row the jerk box cannot meet asks for the most
it allows): elastic, they traded the gates against the speed margin, and a slowed plan cut a gate at its frame
in an emulator race. One dense QP of 3K jerks and a slack per R3 and R6 row, by the exact active-set solver of
``planners.qp``, warm-started from the previous iteration's active set.

Measured (docs/results.md, "The guard's projection, elastic"): on the bench's 368 states it repairs 73 of the 90
refused plans (the other 17, the attacker already 0.5-0.7 m off the centre line before a gate, go to the SQP);
40 async races against ``mpc_cvel`` on the lemniscate: see there.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from planners.dynamics import NU, NX, ActuationLimits, PointMassModel
from planners.qp import DenseQP

_JERK = 3
# a rule row's slack (m or m/s) costs this against a unit of (jerk change)^2. A row of a late stage that can be
# met is met to ~1e-4; one of the first stages, where a millimetre takes several m/s^3 of jerk, is held about as
# firmly as the SQP's penalties hold it (the same attained distances in the 27 states of the module docstring).
# Rows scaled to unit jerk gradients (a uniform hardness) made the active set cycle in 19 of 90 repairs
_SLACK_WEIGHT = 1.0e6
_SLACK_TOL = 1.0e-3     # a slack above this (m or m/s): the row could not be met within the actuation limits
_MAX_CHANGES = 120      # active-set changes per QP (the QP is feasible; more is cycling)


@dataclass(frozen=True)
class Attainable:
    """What the linearised rules could attain within the actuation limits where some could not be met, per
    stage 1..g (values of the rows at the QP's solution, to the linearisation's accuracy): the least distance
    (m) from the defender (+inf without one) and the most speed (m/s)."""

    gap_m: np.ndarray
    speed_mps: np.ndarray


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
        # rows: accelerations (3K), R3 (g), corridor (2g), R6 cuts (g per iteration); unused rows are unbounded.
        # R3's and R6's rows have a slack variable each (columns n.. in that order), penalised by _SLACK_WEIGHT;
        # the corridor's rows stay hard: a slack there would trade the gate (R4) against the speed margin, and
        # the slowed plans then cut gates (R4 in an emulator race)
        self._r3, self._corridor, self._r6 = n, n + g, n + 3 * g
        slacks = g + g * self.iterations
        self._n = n + slacks
        self._c = np.zeros((n + 3 * g + g * self.iterations, self._n))
        self._c[:n, :n] = su[self._acc]
        self._c[self._r3 + np.arange(g), n + np.arange(g)] = 1.0
        self._c[self._r6 + np.arange(g * self.iterations), n + g + np.arange(g * self.iterations)] = 1.0
        hessian = np.diag(np.concatenate([np.ones(n), np.full(slacks, _SLACK_WEIGHT)]))
        self._box_lo = np.concatenate([self._j_lo, np.full(slacks, -np.inf)])
        self._box_hi = np.concatenate([self._j_hi, np.full(slacks, np.inf)])
        self._qp = DenseQP(self._n, self._c, constant_hessian=hessian, fallback=False, max_changes=_MAX_CHANGES)
        self.tolerated = False

    def __call__(self, x0: np.ndarray, u_hat: np.ndarray, us: np.ndarray, v_max: float | np.ndarray,
                 defender: np.ndarray | None, radius: float, safe: Callable[[np.ndarray], bool],
                 centre: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]] | None = None,
                 corridor_m: float = 0.0,
                 tolerate: Callable[[np.ndarray, Attainable], bool] | None = None) -> np.ndarray | None:
        """Inputs (K, 4) closest to ``u_hat`` (K, 4) within the limits and the linearised rules, starting from the
        layer's plan ``us`` (K, 4) from state ``x0`` (11,): speed at most ``v_max`` m/s (or per stage, (g,)); with
        ``defender`` (K + 1, 3), its predicted positions, at least ``radius`` m from them; with
        ``centre(positions) -> (points, tangents)`` (the centre line nearest to (g, 3) positions) and
        ``corridor_m`` > 0, within that box around it. ``safe(states) -> bool`` is the guard's own check of a
        rolled-out plan (K + 1, 11); where an iterate fails it because the limits could not meet the rules,
        ``tolerate(states, attainable) -> bool`` (if given) judges it against what they could attain. None if
        no iterate passes (``self.tolerated``: whether the last answer was a tolerated one)."""
        self.tolerated = False
        k, g, n = self.k, self.g, _JERK * self.k
        free = self._sx @ x0                                       # (11K,): the states with J = 0
        a0 = free[self._acc]
        v_free = free[self._vel].reshape(k, 3)[:g]
        p_free = free[self._pos].reshape(k, 3)[:g]
        c = self._c
        c[n:, :n] = 0.0
        lo, hi = np.full(c.shape[0], -np.inf), np.full(c.shape[0], np.inf)
        lo[:n] = np.minimum(self._a_lo, a0 + self._a_reach) - a0
        hi[:n] = np.maximum(self._a_hi, a0 - self._a_reach) - a0
        target = np.ascontiguousarray(u_hat[:, :_JERK]).ravel()
        gradient = np.concatenate([-target, np.zeros(self._n - n)])   # the slacks' own terms are 0
        jerk = np.ascontiguousarray(us[:, :_JERK]).ravel()
        out = np.array(us, dtype=float)
        if centre is not None and corridor_m > 0:
            # the corridor's rows once, about the layer's plan: its nearest centre-line points barely move between
            # iterates, and each costs a projection onto the track
            points, t = centre(p_free + self._su_pos @ jerk)
            e = np.empty((2, g, 3))                       # the normals: tangent x up (sideways), tangent x that
            e[0, :, 0], e[0, :, 1], e[0, :, 2] = t[:, 1], -t[:, 0], 0.0
            e[0] /= np.maximum(np.sqrt(e[0, :, 0] ** 2 + e[0, :, 1] ** 2), 1e-9)[:, None]
            e[1, :, 0], e[1, :, 1] = -t[:, 2] * e[0, :, 1], t[:, 2] * e[0, :, 0]
            e[1, :, 2] = t[:, 0] * e[0, :, 1] - t[:, 1] * e[0, :, 0]
            rows = slice(self._corridor, self._corridor + 2 * g)
            c[rows, :n] = np.einsum("dki,kij->dkj", e, self._su_pos).reshape(2 * g, n)
            mid = np.einsum("dki,ki->dk", e, points - p_free).ravel()
            # a row no jerk in the box can meet (the plan already that far out in the first stages) asks for the
            # most the box allows
            reach = np.abs(c[rows, :n]) @ self._j_hi
            lo[rows], hi[rows] = np.minimum(mid - corridor_m, reach), np.maximum(mid + corridor_m, -reach)
        for i in range(self.iterations):
            v = v_free + self._su_vel @ jerk
            p = p_free + self._su_pos @ jerk
            speed = np.linalg.norm(v, axis=1)
            moving = speed > 1e-9
            nv = v / np.where(moving, speed, 1.0)[:, None]
            rows = slice(self._r6 + i * g, self._r6 + (i + 1) * g)
            c[rows, :n] = np.einsum("ki,kij->kj", nv, self._su_vel)
            hi[rows] = np.where(moving, v_max - np.einsum("ki,ki->k", nv, v_free), np.inf)
            if defender is not None:
                gap = p - defender[1:1 + g]
                dist = np.linalg.norm(gap, axis=1)
                apart = dist > 1e-9
                m = gap / np.where(apart, dist, 1.0)[:, None]
                rows = slice(self._r3, self._r3 + g)
                c[rows, :n] = np.einsum("ki,kij->kj", m, self._su_pos)
                lo[rows] = np.where(apart, radius + np.einsum("ki,ki->k", m, defender[1:1 + g] - p_free), -np.inf)
            self._qp.set_rows(c)
            solution = self._qp.solve(gradient, lo, hi, self._box_lo, self._box_hi)
            if solution is None:
                return None
            jerk = solution[:n]
            out[:, :_JERK] = jerk.reshape(k, _JERK)
            xs = self.model.rollout(x0, out)
            if safe(xs):
                return out
            attainable = self._attainable(solution[n:], i, v_max, radius if defender is not None else None)
            if tolerate is not None and attainable is not None and tolerate(xs, attainable):
                self.tolerated = True
                return out
        return None

    def _attainable(self, slack: np.ndarray, iteration: int, v_max: float | np.ndarray,
                    radius: float | None) -> Attainable | None:
        """The rules' attainable values (``Attainable``) from the slacks at the solution of iteration
        ``iteration`` (a row holds as ``bound - slack``); None if every slack is within ``_SLACK_TOL`` (the rows
        were met: an iterate that still fails the guard's check is the linearisation's error, not the limits')."""
        g = self.g
        if np.max(np.abs(slack)) <= _SLACK_TOL:
            return None
        # slack columns: R3 (g), then R6's cuts (g per iteration so far)
        gap = np.full(g, np.inf) if radius is None else radius - np.maximum(slack[:g], 0.0)
        cuts = slack[g:g + g * (iteration + 1)].reshape(iteration + 1, g)
        speed = v_max + np.maximum(-cuts, 0.0).max(axis=0)
        return Attainable(gap, speed)
