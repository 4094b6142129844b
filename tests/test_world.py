"""The fast world: tracker, drift, plan activation and execution modes, start grid."""

from __future__ import annotations

import numpy as np
import pytest

from planners.dynamics import NX, PointMassModel
from planners.plan import Plan, PlanStatus
from planners.planner_config import load_planner_config
from planners.rules import load_rules
from planners.track import load_track
from sim_hil.execution import ExecutionMode, quantise_up
from sim_hil.fast_world import FastWorld, start_grid
from sim_hil.tracker import translational_zoh
from sim_hil.world_config import load_world_config


@pytest.fixture(scope="module")
def parts():
    cfg = load_planner_config()
    return cfg.actuation_limits(load_rules("high")), load_world_config()


def _smooth_plan(t0=0.0, horizon=40):
    """A feasible plan: gentle sinusoidal jerk from rest."""
    model = PointMassModel(0.1, horizon)
    ts = 0.1 * np.arange(horizon)
    us = np.zeros((horizon, 4))
    us[:, 0] = 6.0 * np.sin(2.0 * ts)
    us[:, 1] = 4.0 * np.cos(1.5 * ts)
    x0 = np.zeros(NX)
    x0[0:3] = [0.0, 0.0, 1.5]
    return Plan(t0, 0.1, model.rollout(x0, us), us, PlanStatus.OK)


def test_tracker_follows_a_feasible_plan(parts):
    limits, wcfg = parts
    plan = _smooth_plan()
    world = FastWorld(wcfg, limits, plan.states[0, :9][None], np.random.default_rng(0))
    world.submit(0, plan, 0.0)
    errors = []
    while world.t < plan.t_end - 0.3:
        world.step()
        errors.append(np.linalg.norm(world.positions[0] - plan.sample(world.t)[0:3]))
    assert max(errors) < 2e-3


def test_a_drone_without_a_plan_drifts_with_zero_jerk(parts):
    limits, wcfg = parts
    x0 = np.zeros(9)
    x0[3:6] = [1.0, 0.5, 0.0]
    x0[6:9] = [0.2, -0.1, 0.05]
    world = FastWorld(wcfg, limits, x0[None], np.random.default_rng(0))
    for _ in range(100):
        world.step()
    t = world.t
    p = x0[0:3] + x0[3:6] * t + 0.5 * x0[6:9] * t**2
    np.testing.assert_allclose(world.positions[0], p, atol=1e-9)
    assert world.drift_steps[0] == 100
    # the same after a plan has run out
    plan = _smooth_plan(t0=world.t, horizon=3)
    world.submit(0, plan, world.t)
    for _ in range(60):
        world.step()
    assert world.drift_steps[0] > 100 and not world.has_valid_plan(0)


def test_plans_take_effect_at_their_activation_time(parts):
    limits, wcfg = parts
    first, second = _smooth_plan(), _smooth_plan(t0=0.3)
    world = FastWorld(wcfg, limits, first.states[0, :9][None], np.random.default_rng(0))
    world.submit(0, first, 0.0)
    world.submit(0, second, quantise_up(0.3 + 0.137, world.dt))
    while world.t < 0.44 - 1e-9:
        world.step()
        assert world.active[0] is first
    world.step()
    assert world.active[0] is second


def test_execution_modes():
    sync = ExecutionMode("sync")
    assert sync.activation_delay(0, 0.5) == 0.0 and sync.next_observation(1.0, 1.0, 0.05) == 1.05
    delay = ExecutionMode("delay", (0.2, 0.0))
    assert delay.activation_delay(0, 0.001) == 0.2 and delay.activation_delay(1, 0.3) == 0.0
    asyn = ExecutionMode("async", compute_scale=3.0)
    assert asyn.activation_delay(1, 0.01) == pytest.approx(0.03)
    assert asyn.next_observation(1.0, 1.12, 0.05) == 1.12  # busy: observes when done
    assert asyn.next_observation(1.0, 1.01, 0.05) == 1.05  # fast: not more often than the period
    with pytest.raises(ValueError):
        ExecutionMode("lockstep")
    with pytest.raises(ValueError):
        ExecutionMode("async", compute_scale=0.0)
    assert quantise_up(0.1234, 0.01) == pytest.approx(0.13) and quantise_up(0.13, 0.01) == pytest.approx(0.13)


def test_exact_plant_step(parts):
    a, b = translational_zoh(0.01)
    x = np.arange(9.0)
    j = np.array([3.0, -2.0, 1.0])
    t = 0.01
    expected = np.concatenate([x[0:3] + x[3:6] * t + x[6:9] * t**2 / 2 + j * t**3 / 6,
                               x[3:6] + x[6:9] * t + j * t**2 / 2, x[6:9] + j * t])
    np.testing.assert_allclose(a @ x + b @ j, expected, atol=1e-14)


def test_start_grid_is_seeded_behind_the_line_and_swap_exchanges_roles(parts):
    _, wcfg = parts
    track = load_track("lemniscate")
    a = start_grid(track, wcfg.start, np.random.default_rng(5))
    b = start_grid(track, wcfg.start, np.random.default_rng(5))
    s = start_grid(track, wcfg.start, np.random.default_rng(5), swap=True)
    np.testing.assert_array_equal(a.states, b.states)
    assert a.attacker0 == 0 and s.attacker0 == 1
    np.testing.assert_array_equal(s.states[::-1], a.states)
    for role, behind in ((0, wcfg.start.attacker_behind_m), (1, wcfg.start.defender_behind_m)):
        centre = track.position(track.start_s - behind)
        assert np.linalg.norm(a.states[role, 0:3] - centre) <= wcfg.start.radius_m + 1e-12
        assert track.project(a.states[role, 0:3], a.progress[role]) < track.start_s
    draws = [start_grid(track, wcfg.start, np.random.default_rng(k)).states[0, 0:3] for k in range(200)]
    spread = np.linalg.norm(np.array(draws) - track.position(track.start_s - wcfg.start.attacker_behind_m), axis=1)
    assert spread.max() <= wcfg.start.radius_m and spread.max() > 0.8 * wcfg.start.radius_m


def test_input_noise_is_seeded(parts):
    limits, wcfg = parts
    runs = []
    for _ in range(2):
        world = FastWorld(wcfg, limits, np.zeros((1, 9)), np.random.default_rng(9), input_noise_std=2.0)
        for _ in range(50):
            world.step()
        runs.append(world.states.copy())
    np.testing.assert_array_equal(runs[0], runs[1])
    assert np.abs(runs[0]).max() > 0
