"""The racing cost (paper Eq. 4): the compiled CasADi definition against an independent numpy transcription,
and its gradient / Gauss-Newton Hessian against finite differences and dense linear algebra."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from planners.cost import DIST_SMOOTHING_M2, RacingCost, residual_weights, stage_residual_function
from planners.dynamics import NX
from planners.mpc import SinglePlayerProblem
from planners.planner_config import load_planner_config
from planners.rules import load_rules
from planners.track import load_track


def smoothed_square(m, delta):
    if m <= 0.0:
        return 0.0
    return m**3 / (3 * delta) if m < delta else m * m - delta * m + delta * delta / 3


def eq4_by_hand(track, w, xs, us, p_opp, attacker, v_max, r_col, v_theta_opp, q_c_stage):
    """Paper Eq. 4 written out directly with the exact spline (no Taylor cubic, no residual form)."""
    total = 0.0
    for k in range(len(us)):
        p, v, theta, v_theta = xs[k, 0:3], xs[k, 3:6], xs[k, 9], xs[k, 10]
        t = track.tangent(theta)
        e = p - track.position(theta)
        e_l = t @ e
        e_c = e - e_l * t
        total += w.q_l * e_l**2 + q_c_stage[k] * e_c @ e_c
        total += w.q_jerk * us[k, :3] @ us[k, :3] + w.q_dv_theta * us[k, 3] ** 2
        total += w.mu * (v_theta_opp[k] - v_theta)
        if attacker:
            dist = np.sqrt(np.sum((p - p_opp[k]) ** 2) + DIST_SMOOTHING_M2)
            total += w.q_col * smoothed_square(r_col - dist, w.collision_smoothing_m)
        total += w.q_vel * smoothed_square(v @ v - v_max**2, w.speed_smoothing_m2_s2)
    return total


@pytest.fixture(scope="module")
def setup():
    track = load_track("trefoil")
    cfg = load_planner_config()
    return track, cfg, RacingCost(track, cfg.cost, cfg.model.horizon)


def _random_horizon(track, rng, k=20, offset=0.3, speed=2.9):
    s = rng.uniform(0, track.length) + np.cumsum(np.full(k, 0.28))
    xs = np.zeros((k, NX))
    xs[:, 0:3] = track.position(s) + offset * rng.normal(size=(k, 3))
    xs[:, 3:6] = speed * track.tangent(s) + 0.5 * rng.normal(size=(k, 3))
    xs[:, 6:9] = rng.normal(size=(k, 3))
    xs[:, 9] = s + 0.1 * rng.normal(size=k)
    xs[:, 10] = rng.uniform(1, 3, size=k)
    us = 10 * rng.normal(size=(k, 4))
    return xs, us


@pytest.mark.parametrize("attacker", [True, False])
def test_compiled_cost_equals_eq4_by_hand(setup, attacker):
    track, cfg, cost = setup
    rng = np.random.default_rng(7)
    for _ in range(5):
        xs, us = _random_horizon(track, rng)
        p_opp = xs[:, 0:3] + rng.normal(scale=0.3, size=(20, 3))  # some stages inside r_col, some not
        v_opp = rng.uniform(1, 3, size=20)
        ctx = cost.context(xs[:, 9], p_opp, attacker=attacker, v_max=2.75, r_col=0.5, v_theta_opp=v_opp)
        q_c = cost.contour_weight(xs[:, 9])
        expected = eq4_by_hand(track, cfg.cost, xs, us, p_opp, attacker, 2.75, 0.5, v_opp, q_c)
        assert cost.value(xs, us, ctx) == pytest.approx(expected, rel=1e-10)


def test_collision_term_only_for_the_attacker_and_velocity_term_only_over_the_limit(setup):
    track, cfg, cost = setup
    rng = np.random.default_rng(8)
    xs, us = _random_horizon(track, rng, speed=1.0, offset=0.0)
    xs[:, 3:6] = 1.0 * track.tangent(xs[:, 9])
    p_opp = xs[:, 0:3].copy()  # the opponent on top of the ego at every stage
    att = cost.context(xs[:, 9], p_opp, attacker=True, v_max=2.0, r_col=0.5)
    dfd = cost.context(xs[:, 9], p_opp, attacker=False, v_max=2.0, r_col=0.5)
    # ~ q_col * r_col^2 per stage for the attacker, nothing for the defender
    gap = cost.value(xs, us, att) - cost.value(xs, us, dfd)
    expected = smoothed_square(0.5 - np.sqrt(DIST_SMOOTHING_M2), cfg.cost.collision_smoothing_m)
    assert gap == pytest.approx(20 * cfg.cost.q_col * expected, rel=1e-9)
    slow = cost.value(xs, us, dfd)
    faster = cost.context(xs[:, 9], p_opp, attacker=False, v_max=0.9, r_col=0.5)
    over = cost.value(xs, us, faster) - slow
    assert over == pytest.approx(20 * cfg.cost.q_vel * smoothed_square(1.0 - 0.81, cfg.cost.speed_smoothing_m2_s2),
                                 rel=1e-9)


def test_contour_weight_rises_at_gates(setup):
    track, cfg, cost = setup
    at_gate = cost.contour_weight(np.array([g.s for g in track.gates]))
    np.testing.assert_allclose(at_gate, cfg.cost.q_c * (1 + cfg.cost.q_c_gate_gain), rtol=1e-6)
    between = cost.contour_weight(np.array([0.5 * (track.gates[0].s + track.gates[1].s)]))
    assert cfg.cost.q_c <= between[0] < at_gate[0]


def test_gradient_matches_finite_differences_and_hessian_matches_dense_gauss_newton():
    track = load_track("lemniscate")
    cfg = load_planner_config()
    rules = load_rules("high")
    problem = SinglePlayerProblem(track, rules, cfg)
    sqp = problem.sqp
    rng = np.random.default_rng(11)
    s0 = 2.0
    x0 = np.zeros(NX)
    x0[0:3] = track.position(s0) + np.array([0.1, -0.2, 0.05])
    x0[3:6] = 2.5 * track.tangent(s0)
    x0[9], x0[10] = s0, 2.4
    us = rng.normal(scale=8.0, size=(20, 4))
    xs = sqp.rollout(x0, us)
    # an opponent close enough that the collision penalty is active on part of the horizon
    p_opp = xs[:, 0:3] + np.array([0.3, 0.1, 0.0])
    ctx = problem.cost.context(xs[:, 9], p_opp, attacker=True, v_max=2.2, r_col=0.5)

    def total(u_flat):
        u = u_flat.reshape(20, 4)
        return problem.cost.value(sqp.rollout(x0, u), u, ctx)

    grad, hess = sqp.linearise(xs, us, ctx)
    h = 1e-6
    fd = np.array([(total(us.ravel() + h * e) - total(us.ravel() - h * e)) / (2 * h) for e in np.eye(80)])
    np.testing.assert_allclose(grad, fd, rtol=1e-5, atol=1e-5 * np.abs(fd).max())
    # Gauss-Newton Hessian: 2 J^T J of all residuals, J by finite differences of the residual vector.
    stage = stage_residual_function().map(20)
    root = np.sqrt(residual_weights(ctx.weights))

    def residuals(u_flat):
        u = u_flat.reshape(20, 4)
        x = sqp.rollout(x0, u)
        e, _, _ = stage(x.T, u.T, ctx.p_opp.T, problem.cost.track_params(x[:, 9]).T, ctx.weights.T)
        return (np.array(e).T * root).ravel()

    jac = np.array([(residuals(us.ravel() + h * e) - residuals(us.ravel() - h * e)) / (2 * h) for e in np.eye(80)]).T
    dense = 2 * jac.T @ jac + cfg.sqp.regularisation * np.eye(80)
    np.testing.assert_allclose(hess, dense, rtol=1e-4, atol=1e-6 * np.abs(dense).max())


def test_track_enters_as_parameters_so_one_compiled_function_serves_every_track():
    cfg = load_planner_config()
    a = RacingCost(load_track("lemniscate"), cfg.cost, 20)
    b = RacingCost(load_track("trefoil"), replace(cfg.cost, mu=1.0), 20)
    assert a._value.fn.name() == b._value.fn.name()
