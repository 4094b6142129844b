"""The guard's projection (planners.lmpg.safety_projection): against the layer's own QP where no rule binds,
against proxsuite on the same linearised QP built here from rollouts, and the rules it must leave met."""

from __future__ import annotations

import numpy as np
import proxsuite
import pytest

from planners.dynamics import NX, PointMassModel
from planners.lmpg.qp_layer import ChannelProjector
from planners.lmpg.safety_projection import _SLACK_WEIGHT, SafetyProjection
from planners.planner_config import load_planner_config
from planners.rules import load_rules

K, DT, G = 20, 0.1, 10


@pytest.fixture(scope="module")
def setup():
    limits = load_planner_config().actuation_limits(load_rules("high"))
    return PointMassModel(DT, K), limits


def _state(v, a=(0.0, 0.0, 0.0)):
    x0 = np.zeros(NX)
    x0[2] = 1.0
    x0[3:6], x0[6:9], x0[10] = v, a, 2.0
    return x0


def _tools(setup, seed: int, iterations: int):
    """The model, limits, a seeded generator, the layer's projector and a projection of ``iterations``."""
    model, limits = setup
    return (model, limits, np.random.default_rng(seed), ChannelProjector(limits, DT, K),
            SafetyProjection(model, limits, G, iterations=iterations))


def _speeds(xs):
    return np.linalg.norm(xs[1:1 + G, 3:6], axis=1)


def test_where_no_rule_binds_it_is_the_layers_projection(setup):
    _, _, rng, layer, proj = _tools(setup, 0, 1)
    for _ in range(10):
        x0 = _state(rng.normal(scale=0.5, size=3), rng.normal(scale=2.0, size=3))
        u_hat = rng.normal(scale=20.0, size=(K, 4))
        us = layer(u_hat, x0)
        out = proj(x0, u_hat, us, 1e3, None, 0.0, lambda xs: True)
        np.testing.assert_allclose(out, us, atol=1e-8)


def _linearised_qp_by_rollouts(model, limits, x0, u_hat, us, v_max, defender, radius, slack_weight=None):
    """The first linearisation's QP, built from rollouts of unit jerks (the model is linear), as proxsuite's; with
    ``slack_weight``, every rule row elastic (a slack of its own, costing ``slack_weight / 2`` its square).
    Returns its jerks (K, 3) and the rule rows' violations there (m, m/s; without their slacks)."""
    n = 3 * K
    base = model.rollout(x0, np.column_stack([np.zeros((K, 3)), us[:, 3]]))
    cols = []
    for j in range(n):
        u = np.column_stack([np.zeros((K, 3)), us[:, 3]])
        u[j // 3, j % 3] = 1.0
        cols.append((model.rollout(x0, u) - base)[1:])
    d = np.stack(cols, axis=-1)                                     # (K, 11, n): d state / d jerk
    xs = model.rollout(x0, us)
    rows, lo, hi = [], [], []
    xlb, xub = limits.state_bounds()
    reach = np.arange(1, K + 1)[:, None] * DT * limits.jerk_max
    a_lo = np.minimum(xlb[6:9], x0[6:9] + reach)
    a_hi = np.maximum(xub[6:9], x0[6:9] - reach)
    for k in range(K):
        for c in range(3):
            rows.append(d[k, 6 + c])
            lo.append(a_lo[k, c] - base[k + 1, 6 + c])
            hi.append(a_hi[k, c] - base[k + 1, 6 + c])
    for k in range(G):
        nv = xs[k + 1, 3:6] / np.linalg.norm(xs[k + 1, 3:6])
        rows.append(nv @ d[k, 3:6])
        lo.append(-np.inf)
        hi.append(v_max - nv @ base[k + 1, 3:6])
        if defender is not None:
            gap = xs[k + 1, 0:3] - defender[k + 1]
            m = gap / np.linalg.norm(gap)
            rows.append(m @ d[k, 0:3])
            lo.append(radius - m @ (base[k + 1, 0:3] - defender[k + 1]))
            hi.append(np.inf)
    rows, box = np.array(rows), np.full(n, limits.jerk_max)
    hess, grad = np.eye(n), -u_hat[:, :3].ravel()
    if slack_weight is not None:
        rule = np.arange(3 * K, len(rows))
        elastic = np.zeros((len(rows), len(rule)))
        elastic[rule, np.arange(len(rule))] = 1.0
        rows = np.hstack([rows, elastic])
        hess = np.diag(np.concatenate([np.ones(n), np.full(len(rule), slack_weight)]))
        grad = np.concatenate([grad, np.zeros(len(rule))])
        box = np.concatenate([box, np.full(len(rule), 1e20)])
    qp = proxsuite.proxqp.dense.QP(len(grad), 0, len(rows), True)
    qp.settings.eps_abs = 1e-10
    qp.settings.eps_rel = 0.0
    qp.init(hess, grad, None, None, rows, np.array(lo), np.array(hi), -box, box)
    qp.solve()
    jerk = np.array(qp.results.x)[:n]
    value = rows[3 * K:, :n] @ jerk
    violation = np.maximum(np.array(lo)[3 * K:] - value, value - np.array(hi)[3 * K:])
    return jerk.reshape(K, 3), violation


def test_one_linearisation_matches_proxsuite_on_the_qp_built_from_rollouts(setup):
    """The elastic QP against proxsuite on the same QP built from rollouts; its rule rows met to 1 cm (cm/s) where
    the hard-constrained QP meets them: well inside the guard's margins beyond the projection's targets (5 cm,
    12.5 cm/s). The first stages give: a millimetre there takes several m/s^3 of jerk (6.6 mm/s in one trial)."""
    model, limits, rng, layer, proj = _tools(setup, 1, 1)
    for trial in range(6):
        x0 = _state([2.7, 0.3, 0.0], rng.normal(scale=1.0, size=3))
        u_hat = rng.normal(scale=10.0, size=(K, 4))
        u_hat[:, 0] += 15.0                                          # accelerating along x: over the limit
        us = layer(u_hat, x0)
        defender = None
        if trial % 2:
            closing = np.minimum(0.6, 0.7 - 0.05 * np.arange(K + 1))[:, None] * np.array([0.0, 1.0, 0.0])
            defender = model.rollout(x0, us)[:, 0:3] + closing              # closing in beside the plan
        out = proj(x0, u_hat, us, 2.75, defender, 0.5, lambda xs: True)
        reference, violation = _linearised_qp_by_rollouts(model, limits, x0, u_hat, us, 2.75, defender, 0.5,
                                                          _SLACK_WEIGHT)
        np.testing.assert_allclose(out[:, :3], reference, atol=1e-6)
        _, hard_violation = _linearised_qp_by_rollouts(model, limits, x0, u_hat, us, 2.75, defender, 0.5)
        assert hard_violation.max() < 1e-6 and violation.max() < 1e-2
        np.testing.assert_array_equal(out[:, 3], us[:, 3])               # dv_theta: the layer's


def test_what_it_returns_meets_the_limits_and_the_rules(setup):
    model, limits, rng, layer, proj = _tools(setup, 2, 8)
    v_max, radius = 2.75, 0.5
    returned = 0
    for trial in range(20):
        x0 = _state([2.6, rng.normal(scale=0.3), 0.0], np.array([2.0, 0.0, 0.0]) + rng.normal(scale=1.0, size=3))
        u_hat = rng.normal(scale=10.0, size=(K, 4))
        u_hat[:, 0] += 30.0
        us = layer(u_hat, x0)
        assert _speeds(model.rollout(x0, us)).max() > v_max
        defender = None
        if trial % 2:       # a slower defender ahead, on the attacker's line
            t = np.arange(K + 1)[:, None] * DT
            defender = x0[0:3] + np.array([1.5, 0.05, 0.0]) + t * np.array([1.5, 0.0, 0.0])

        def safe(xs, defender=defender):
            ok = _speeds(xs).max() <= v_max + 1e-3
            if defender is not None:
                ok &= np.linalg.norm(xs[1:1 + G, 0:3] - defender[1:1 + G], axis=1).min() >= radius - 1e-3
            return bool(ok)

        out = proj(x0, u_hat, us, v_max, defender, radius, safe)
        if out is None:
            continue
        returned += 1
        xs = model.rollout(x0, out)
        assert safe(xs)
        assert limits.h(xs[1:], out).min() >= -1e-6 or _reachable_only(x0, xs, limits)
    assert returned >= 15


def _reachable_only(x0, xs, limits):
    """Acceleration bounds the initial state breaks are relaxed to the reachable (as the layer's)."""
    xlb, xub = limits.state_bounds()
    return bool(np.all(xs[1:, 6:9] >= np.minimum(xlb[6:9], x0[6:9]) - 1e-6)
                and np.all(xs[1:, 6:9] <= np.maximum(xub[6:9], x0[6:9]) + 1e-6))


def test_the_corridor_rows_keep_the_plan_near_the_centre_line(setup):
    model, _, rng, layer, proj = _tools(setup, 3, 4)

    def centre(p):          # the centre line is the x axis at height 1
        return np.column_stack([p[:, 0], np.zeros(len(p)), np.ones(len(p))]), np.tile([1.0, 0.0, 0.0], (len(p), 1))

    width = 0.3
    for _ in range(10):
        x0 = _state([2.0, 0.0, 0.0])
        u_hat = rng.normal(scale=5.0, size=(K, 4))
        u_hat[:, 1] += 25.0                                          # veering off to +y
        us = layer(u_hat, x0)
        assert np.abs(model.rollout(x0, us)[1:1 + G, 1]).max() > width

        def inside(xs):
            off = np.abs(np.column_stack([xs[1:1 + G, 1], xs[1:1 + G, 2] - 1.0]))
            return bool(off.max() <= width + 1e-9)

        # asked for 1 cm inside the check, as the planner asks for its margins inside the guard's: an elastic row is
        # met to the slack its weight leaves (well under a millimetre here)
        out = proj(x0, u_hat, us, 1e3, None, 0.0, inside, centre, width - 0.01)
        assert out is not None and inside(model.rollout(x0, out))
