"""The contouring MPC: its Gauss-Newton SQP against IPOPT on the same problem, limits, warm start, fallback,
and the two opponent predictions."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from planners.dynamics import NX
from planners.mpc import (
    ContouringMPC,
    SinglePlayerProblem,
    constant_acceleration_prediction,
    constant_velocity_prediction,
)
from planners.mpc_reference import solve_with_ipopt
from planners.plan import Observation, PlanStatus, PlayerState
from planners.planner_config import load_planner_config
from planners.registry import PlannerContext, make_planner, planner_names
from planners.rules import load_rules
from planners.track import load_track


@pytest.fixture(scope="module")
def problem():
    return SinglePlayerProblem(load_track("lemniscate"), load_rules("high"), load_planner_config())


def _random_state(track, rng):
    s0 = rng.uniform(0, track.length)
    x0 = np.zeros(NX)
    x0[0:3] = track.position(s0) + rng.normal(scale=0.2, size=3)
    x0[3:6] = rng.uniform(0.5, 2.5) * track.tangent(s0) + rng.normal(scale=0.2, size=3)
    x0[6:9] = rng.normal(scale=1.0, size=3)
    x0[9] = track.project(x0[0:3], s0)
    x0[10] = max(0.0, x0[3:6] @ track.tangent(x0[9]))
    return x0


def _solve_tight(problem, x0, ctx, exact_hessian=False):
    sqp = problem.sqp
    original = sqp.settings
    sqp.settings = replace(original, step_tolerance=1e-10, cost_tolerance=1e-14, line_search_steps=40,
                           exact_hessian=exact_hessian)
    try:
        return sqp.solve(x0, np.zeros((20, 4)), ctx, max_iterations=500, time_budget_s=30.0)
    finally:
        sqp.settings = original


@pytest.mark.parametrize("exact_hessian", [False, True], ids=["gauss-newton", "newton"])
@pytest.mark.parametrize("seed", range(4))
def test_sqp_reaches_the_ipopt_optimum_without_opponent(problem, seed, exact_hessian):
    """Without the (nonconvex) collision term the problem has one optimum: both solvers must find it."""
    rng = np.random.default_rng(seed)
    x0 = _random_state(problem.track, rng)
    ctx = problem.cost.context(x0[9] + 2.0 * problem.times, np.tile([0, 0, 1e3], (20, 1)), attacker=True,
                               v_max=2.75, r_col=0.5)
    ours = _solve_tight(problem, x0, ctx, exact_hessian)
    ref = solve_with_ipopt(problem.sqp, x0, np.zeros((20, 4)), ctx)
    assert ref.status == "Solve_Succeeded" and ours.status is PlanStatus.OK
    assert ours.cost == pytest.approx(ref.cost, rel=1e-8, abs=1e-8)
    assert np.max(np.abs(ours.xs[:, 0:3] - ref.xs[:, 0:3])) < 1e-4
    assert np.all(problem.limits.h(ours.xs[1:], ours.us) >= -1e-7)


@pytest.mark.parametrize("exact_hessian", [False, True], ids=["gauss-newton", "newton"])
@pytest.mark.parametrize("seed", range(4))
def test_sqp_solution_is_a_local_optimum_for_ipopt_with_an_opponent(problem, seed, exact_hessian):
    """With an opponent close ahead the collision term makes the problem nonconvex, and the two solvers may
    settle in different local optima from the same guess; IPOPT started at the SQP's answer must find no
    better point nearby (it satisfies the KKT conditions)."""
    rng = np.random.default_rng(100 + seed)
    track = problem.track
    x0 = _random_state(track, rng)
    p_opp = track.position(x0[9] + 0.8 + 2.0 * problem.times) + np.array([0.05, -0.05, 0.0])
    ctx = problem.cost.context(x0[9] + 2.0 * problem.times, p_opp, attacker=True, v_max=2.75, r_col=0.5)
    ours = _solve_tight(problem, x0, ctx, exact_hessian)
    assert ours.status is PlanStatus.OK
    check = solve_with_ipopt(problem.sqp, x0, ours.us, ctx)
    assert check.status == "Solve_Succeeded"
    assert check.cost == pytest.approx(ours.cost, rel=1e-8, abs=1e-8)
    assert np.max(np.abs(check.xs[:, 0:3] - ours.xs[:, 0:3])) < 1e-4
    # the collision penalty is really in play
    gaps = np.linalg.norm(ours.xs[1:, 0:3] - p_opp, axis=1)
    assert gaps.min() < 1.0


def test_the_newton_model_is_the_costs_gradient_and_hessian(problem):
    """The exact model (compiled second derivatives, condensed) against the Gauss-Newton path's gradient and
    central finite differences, with the (nonconvex) collision term in play."""
    sqp, track = problem.sqp, problem.track
    rng = np.random.default_rng(7)
    x0 = _random_state(track, rng)
    us = rng.normal(scale=2.0, size=(20, 4))
    p_opp = sqp.rollout(x0, us)[:, 0:3] + np.array([0.3, -0.2, 0.1])
    ctx = problem.cost.context(x0[9] + 2.0 * problem.times, p_opp, attacker=True, v_max=2.75, r_col=0.5)
    grad, hess = sqp.newton_model(sqp.rollout(x0, us), us, ctx)
    hess = hess - sqp.settings.regularisation * np.eye(80)
    grad_gn, _ = sqp.linearise(sqp.rollout(x0, us), us, ctx)
    np.testing.assert_allclose(grad, grad_gn, rtol=1e-9, atol=1e-9)
    h = 1e-5
    fd_grad, fd_hess = np.empty(80), np.empty((80, 80))
    for i in range(80):
        e = np.zeros(80)
        e[i] = h
        up, down = us + e.reshape(20, 4), us - e.reshape(20, 4)
        fd_grad[i] = (problem.cost.value(sqp.rollout(x0, up), up, ctx)
                      - problem.cost.value(sqp.rollout(x0, down), down, ctx)) / (2 * h)
        fd_hess[:, i] = (sqp.newton_model(sqp.rollout(x0, up), up, ctx)[0]
                         - sqp.newton_model(sqp.rollout(x0, down), down, ctx)[0]) / (2 * h)
    np.testing.assert_allclose(grad, fd_grad, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(hess, fd_hess, rtol=1e-5, atol=1e-5 * np.abs(hess).max())
    assert np.linalg.eigvalsh(hess)[0] < 0  # indefinite here (the collision term): not only a convex model


def test_default_tolerances_are_close_to_the_optimum(problem):
    rng = np.random.default_rng(42)
    gaps = []
    for _ in range(4):
        x0 = _random_state(problem.track, rng)
        p_opp = np.tile([0.0, 0.0, 1e3], (20, 1))
        ctx = problem.cost.context(x0[9] + 2.0 * problem.times, p_opp, attacker=False, v_max=1.75, r_col=0.5)
        ours = problem.sqp.solve(x0, np.zeros((20, 4)), ctx, max_iterations=40)
        ref = solve_with_ipopt(problem.sqp, x0, np.zeros((20, 4)), ctx)
        gaps.append((ours.cost - ref.cost) / abs(ref.cost))
    # The default stop (predicted decrease under 0.1 % of the cost) lands within 0.5 % of the optimum.
    assert max(gaps) < 5e-3 and min(gaps) > -1e-9


def test_initial_acceleration_outside_the_box_is_recovered_at_the_jerk_limit(problem):
    track = problem.track
    x0 = np.zeros(NX)
    x0[0:3] = track.position(1.0)
    x0[3:6] = 1.0 * track.tangent(1.0)
    x0[6:9] = [9.5, 0.0, -8.0]  # beyond |a_x| <= 8 and a_z >= -7
    x0[9], x0[10] = 1.0, 1.0
    ctx = problem.cost.context(1.0 + problem.times, np.tile([0, 0, 1e3], (20, 1)), attacker=False, v_max=1.75,
                               r_col=0.5)
    res = problem.sqp.solve(x0, np.zeros((20, 4)), ctx, max_iterations=40)
    assert res.status.has_new_plan
    lb, ub = problem.sqp.state_bounds(x0)
    c = res.xs[1:, problem.sqp._idx]
    assert np.all(c >= lb - 1e-7) and np.all(c <= ub + 1e-7)
    assert res.xs[-1, 6] <= 8.0 + 1e-7 and res.xs[-1, 8] >= -7.0 - 1e-7  # back inside within the horizon


def _obs(track, t, s_ego, s_opp, attacker=0, speed=2.0):
    def player(s):
        return PlayerState(track.position(s), speed * track.tangent(s), np.zeros(3), s)

    return Observation(t, 0, (player(s_ego), player(s_opp)), attacker)


def test_warm_start_saves_iterations_and_plans_respect_the_limits():
    track, rules, cfg = load_track("lemniscate"), load_rules("high"), load_planner_config()
    cfg = replace(cfg, sqp=replace(cfg.sqp, time_budget_s=10.0))  # no timing in a test's verdict
    mpc = ContouringMPC(track, rules, cfg, "cvel")
    first = mpc.plan(_obs(track, 0.0, 1.0, 4.0))
    assert first.status.has_new_plan
    # Advance along the first plan by one replanning period and plan again.
    x = first.sample(0.05)
    obs = Observation(0.05, 0, (PlayerState(x[0:3], x[3:6], x[6:9], track.project(x[0:3], 1.0)),
                                _obs(track, 0.05, 1.0, 4.1).players[1]), 0)
    second = mpc.plan(obs)
    assert second.status.has_new_plan
    assert second.iterations < first.iterations
    assert np.all(mpc.ego.limits.h(second.states[1:], second.inputs) >= -1e-7)


def test_a_failed_solve_falls_back_to_the_previous_plan_and_says_so(monkeypatch):
    track, rules, cfg = load_track("lemniscate"), load_rules("high"), load_planner_config()
    mpc = ContouringMPC(track, rules, cfg, "cvel")
    good = mpc.plan(_obs(track, 0.0, 1.0, 4.0))
    monkeypatch.setattr(mpc.ego.sqp, "_qp_step", lambda *a, **k: None)
    bad = mpc.plan(_obs(track, 0.05, 1.1, 4.1))
    assert bad.status is PlanStatus.FALLBACK and "QP" in bad.message
    assert bad.t0 == good.t0 and np.array_equal(bad.states, good.states)
    late = mpc.plan(_obs(track, good.t_end + 0.1, 1.1, 4.1))  # the previous plan has run out
    assert late.status is PlanStatus.FAILED

    def boom(*a, **k):
        raise RuntimeError("solver exploded")

    fresh = ContouringMPC(track, rules, cfg, "cvel")
    monkeypatch.setattr(fresh.ego.sqp, "solve", boom)
    out = fresh.plan(_obs(track, 0.0, 1.0, 4.0))  # must not raise
    assert out.status is PlanStatus.FAILED and "exploded" in out.message


def test_cvel_predicts_constant_velocity_and_sopt_the_opponents_own_optimum():
    track, rules, cfg = load_track("trefoil"), load_rules("high"), load_planner_config()
    obs = _obs(track, 0.0, 2.0, 3.5, attacker=0, speed=1.5)
    cvel = ContouringMPC(track, rules, cfg, "cvel")
    plan = cvel.plan(obs)
    opp = obs.players[1]
    times = 0.1 * np.arange(21)
    np.testing.assert_allclose(plan.opponent[:, 0:3], opp.p + times[:, None] * opp.v, atol=1e-12)
    sopt = ContouringMPC(track, rules, cfg, "sopt")
    plan = sopt.plan(obs)
    # Independently: the opponent (the defender) solving its own problem, no collision term, defender speed.
    own = SinglePlayerProblem(track, rules, cfg)
    x_opp = own.state_of(opp)
    res = own.solve(0.0, x_opp, np.tile([0, 0, 1e3], (20, 1)), attacker=False, collision=False, v_theta_opp=0.0)
    np.testing.assert_allclose(plan.opponent, res.xs, atol=1e-9)
    assert constant_velocity_prediction(x_opp, times[1:]).shape == (21, NX)


def test_the_constant_acceleration_prediction_against_closed_forms():
    """``constant_acceleration_prediction`` on 0.1 s knots against kinematics in closed form: without acceleration
    it is the constant-velocity prediction; from rest at 2 m/s^2 with a 2 m/s limit, x = t^2 until t = 1 s, then
    1 + 2 (t - 1); braking from 2 m/s at 4 m/s^2, it stops after 0.5 s and 0.5 m and hovers there; a drone over
    the limit is at the limit from the first knot, and one accelerating sideways at the limit turns toward its
    acceleration; progress advances by the distance flown times v_theta / |v|."""
    times = 0.1 * np.arange(1, 21)
    t = np.concatenate(([0.0], times))
    x = np.zeros(NX)
    x[0:3], x[3:6], x[9], x[10] = [1.0, -2.0, 1.5], [1.2, -0.5, 0.1], 3.0, 1.1
    np.testing.assert_allclose(constant_acceleration_prediction(x, times, 5.0),
                               constant_velocity_prediction(x, times), atol=1e-12)
    rest = np.zeros(NX)
    rest[6] = 2.0
    xs = constant_acceleration_prediction(rest, times, 2.0)
    expected = np.where(t <= 1.0, t**2, 1.0 + 2.0 * (t - 1.0))
    np.testing.assert_allclose(xs[:, 0], expected, atol=1e-12)
    np.testing.assert_allclose(xs[:, 1:3], 0.0)
    np.testing.assert_allclose(np.linalg.norm(xs[:, 3:6], axis=1), np.minimum(2.0 * t, 2.0), atol=1e-12)
    np.testing.assert_allclose(xs[:, 9], expected, atol=1e-12)          # from rest: v_theta / |v| counts as 1
    braking = np.zeros(NX)
    braking[3], braking[6], braking[10] = 2.0, -4.0, 1.0                # v_theta half the speed
    xs = constant_acceleration_prediction(braking, times, 2.0)
    stop = np.minimum(t, 0.5)
    np.testing.assert_allclose(xs[:, 0], 2.0 * stop - 2.0 * stop**2, atol=1e-12)
    np.testing.assert_allclose(xs[t >= 0.5, 3:6], 0.0, atol=1e-12)     # no flying backwards
    np.testing.assert_allclose(xs[t > 0.55, 6:9], 0.0, atol=1e-12)     # (a knot's: that of the step to it)
    np.testing.assert_allclose(xs[:, 9], 0.5 * xs[:, 0], atol=1e-12)
    fast = np.zeros(NX)
    fast[3:6] = [0.0, 2.7, 0.0]
    xs = constant_acceleration_prediction(fast, times, 2.0)
    np.testing.assert_allclose(np.linalg.norm(xs[1:, 3:6], axis=1), 2.0, atol=1e-12)
    np.testing.assert_allclose(xs[1:, 1], 0.235 + 2.0 * (t[1:] - 0.1), atol=1e-12)   # (2.7 + 2) / 2 * 0.1 first
    # at the limit with a sideways acceleration it curves: each knot's velocity is the one before plus a dt, scaled
    # back to the limit, and the positions are its trapezoid
    curving = np.zeros(NX)
    curving[3], curving[7] = 2.0, 2.0
    xs = constant_acceleration_prediction(curving, times, 2.0)
    for k in range(1, len(t)):
        v = xs[k - 1, 3:6] + np.array([0.0, 0.2, 0.0])
        np.testing.assert_allclose(xs[k, 3:6], 2.0 * v / np.linalg.norm(v), atol=1e-12)
    np.testing.assert_allclose(xs[1:, 0:3], xs[:-1, 0:3] + 0.05 * (xs[:-1, 3:6] + xs[1:, 3:6]), atol=1e-12)
    assert xs[-1, 4] > 1.9                                              # turned nearly onto the acceleration


def test_registry_builds_the_mpcs_and_rejects_unknown_names():
    ctx = PlannerContext(load_track("lemniscate"), load_rules("low"), load_planner_config())
    assert {"mpc_cvel", "mpc_sopt", "mpc_cacc"} <= set(planner_names())
    assert make_planner("mpc_sopt", ctx).name == "mpc_sopt"
    assert make_planner("mpc_cacc", ctx).name == "mpc_cacc"
    with pytest.raises(KeyError, match="known planners"):
        make_planner("teleport", ctx)


def test_mpc_cacc_predicts_the_opponent_at_constant_acceleration_up_to_its_roles_planned_speed():
    """``mpc_cacc``'s prediction is ``constant_acceleration_prediction`` of the opponent's planner-model state, capped
    at the speed the MPCs plan in the opponent's role (R6 less ``margins.speed_mps``); an opponent that does not
    accelerate is predicted as ``mpc_cvel`` predicts it. Its plan is a solved contouring MPC like the others'."""
    track, rules, config = load_track("lemniscate"), load_rules("high"), load_planner_config()
    ctx = PlannerContext(track, rules, config, timed=False)
    cacc, cvel = make_planner("mpc_cacc", ctx), make_planner("mpc_cvel", ctx)
    s = 4.0
    braking = PlayerState(track.position(s + 1.0), 2.5 * track.tangent(s + 1.0), -6.0 * track.tangent(s + 1.0),
                          s + 1.0)
    ego = PlayerState(track.position(s), 2.0 * track.tangent(s), np.zeros(3), s)
    obs = Observation(0.0, 0, (ego, braking), 0)       # the opponent defends: its planned speed 1.75 m/s
    x_opp = cacc.ego.state_of(braking)
    expected = constant_acceleration_prediction(x_opp, cacc.ego.times, config.planned_speed(rules, False))
    np.testing.assert_allclose(cacc.predict(obs, 1), expected, atol=1e-12)
    speeds = np.linalg.norm(expected[1:, 3:6], axis=1)
    assert speeds[0] < 2.5 and np.all(np.diff(speeds) <= 1e-12)    # it brakes (a constant velocity would not)
    steady = PlayerState(braking.p, 1.5 * track.tangent(s + 1.0), np.zeros(3), s + 1.0)
    obs = Observation(0.0, 0, (ego, steady), 0)
    np.testing.assert_allclose(cacc.predict(obs, 1), cvel.predict(obs, 1), atol=1e-12)
    plan = cacc.plan(obs)
    assert plan.status is PlanStatus.OK
    np.testing.assert_allclose(plan.opponent, cvel.predict(obs, 1), atol=1e-12)
