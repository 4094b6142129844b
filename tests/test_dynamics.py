"""The planner model: exact discretisation against an ODE integration, condensing, limits, plan sampling."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from planners.dynamics import NX, ActuationLimits, PointMassModel, continuous_matrices, zoh, zoh_expm
from planners.plan import Plan, PlanStatus


def _ode_step(x0, u, dt):
    ac, bc = continuous_matrices()
    sol = solve_ivp(lambda t, x: ac @ x + bc @ u, (0.0, dt), x0, rtol=1e-12, atol=1e-12, method="DOP853")
    return sol.y[:, -1]


@pytest.mark.parametrize("dt", [0.01, 0.05, 0.1, 0.37])
def test_exact_discretisation_matches_ode_integration(dt):
    rng = np.random.default_rng(1)
    a, b = zoh(dt)
    for _ in range(5):
        x0, u = rng.normal(size=NX), rng.normal(size=4) * 20
        np.testing.assert_allclose(a @ x0 + b @ u, _ode_step(x0, u, dt), rtol=1e-9, atol=1e-9)
    ae, be = zoh_expm(dt)
    np.testing.assert_allclose(a, ae, atol=1e-12)
    np.testing.assert_allclose(b, be, atol=1e-12)


def test_vectorised_zoh_and_condensed_rollout():
    model = PointMassModel(0.1, 20)
    rng = np.random.default_rng(2)
    x0, us = rng.normal(size=NX), rng.normal(size=(20, 4))
    xs = model.rollout(x0, us)
    sx, su = model.condensed
    np.testing.assert_allclose((sx @ x0 + su @ us.ravel()).reshape(20, NX), xs[1:], atol=1e-10)
    taus = np.array([0.0, 0.03, 0.1])
    a, b = zoh(taus)
    for k, tau in enumerate(taus):
        np.testing.assert_allclose(a[k], zoh(tau)[0])
        np.testing.assert_allclose(b[k], zoh(tau)[1])


def test_plan_sampling_is_exact_between_knots():
    model = PointMassModel(0.1, 20)
    rng = np.random.default_rng(3)
    x0, us = rng.normal(size=NX), rng.normal(size=(20, 4)) * 10
    plan = Plan(2.0, 0.1, model.rollout(x0, us), us, PlanStatus.OK)
    for t in (2.0, 2.04, 2.1, 2.555, 3.999, 4.0):
        k = min(int((t - 2.0) / 0.1 + 1e-9), 19)
        expected = _ode_step(plan.states[k], us[k], t - 2.0 - k * 0.1) if t > 2.0 + k * 0.1 else plan.states[k]
        np.testing.assert_allclose(plan.sample(t), expected, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(plan.sample(np.array([2.04, 2.555])), np.stack([plan.sample(2.04), plan.sample(2.555)]))
    np.testing.assert_allclose(plan.sample(10.0), plan.states[-1], atol=1e-9)  # clamped at the end


def test_warm_start_shift_reproduces_the_plan():
    """Shifting by half a stage: the new inputs reproduce the old plan's accelerations and v_theta at the knots."""
    model = PointMassModel(0.1, 20)
    rng = np.random.default_rng(4)
    x0, us = rng.normal(size=NX), rng.normal(size=(20, 4)) * 10
    plan = Plan(0.0, 0.1, model.rollout(x0, us), us, PlanStatus.OK)
    x_new = plan.sample(0.05)
    shifted = plan.shifted_inputs(0.05, 20, x_new)
    xs = model.rollout(x_new, shifted)
    knots = 0.05 + 0.1 * np.arange(20)
    inside = knots <= plan.t_end
    np.testing.assert_allclose(xs[:20][inside][:, [6, 7, 8, 10]], plan.sample(knots[inside])[:, [6, 7, 8, 10]],
                               atol=1e-9)


def test_actuation_limits_vector():
    lim = ActuationLimits(50.0, 8.0, -7.0, 5.0, 7.0, 3.9)
    xs = np.zeros((3, NX))
    us = np.zeros((3, 4))
    assert np.all(lim.h(xs, us) >= 0)
    xs[1, 8] = 5.01  # a_z above its limit
    us[2, 0] = -50.5  # jerk below
    h = lim.h(xs, us)
    assert np.sum(h < 0) == 2
    xs[1, 8], us[2, 0] = 5.0, -50.0  # exactly at the limits is allowed
    assert np.all(lim.h(xs, us) >= 0)
