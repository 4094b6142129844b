"""The active-set QP: exact against proxsuite at tight tolerance and against the KKT conditions; bit-identical
answers for identical inputs (what a seeded race's reproducibility rests on)."""

from __future__ import annotations

import numpy as np
import proxsuite
import pytest

from planners.qp import DenseQP


def _random_qp(rng, n=24, m=18, active_scale=1.0):
    a = rng.normal(size=(n, n))
    h = a @ a.T + 0.5 * np.eye(n)
    g = rng.normal(size=n) * 5
    c = rng.normal(size=(m, n))
    inside = 0.1 * rng.normal(size=n)  # a feasible point: every problem has a solution
    centre = c @ inside
    l_, u_ = centre - active_scale * rng.uniform(0.1, 1.0, m), centre + active_scale * rng.uniform(0.1, 1.0, m)
    lb, ub = inside - active_scale * rng.uniform(0.2, 1.0, n), inside + active_scale * rng.uniform(0.2, 1.0, n)
    return h, g, c, l_, u_, lb, ub


def _kkt_residual(h, g, c, l_, u_, lb, ub, x):
    """Max violation of primal feasibility, and of stationarity with sign-correct multipliers found by NNLS."""
    from scipy.optimize import lsq_linear

    n = len(x)
    a = np.vstack([np.eye(n), c])
    lo, hi = np.concatenate([lb, l_]), np.concatenate([ub, u_])
    ax = a @ x
    primal = max(np.max(lo - ax), np.max(ax - hi), 0.0)
    tol = 1e-7
    at_hi, at_lo = np.abs(ax - hi) < tol, np.abs(ax - lo) < tol
    cols = np.vstack([a[at_hi], -a[at_lo]]).T  # grad f + sum(mu_hi a) - sum(mu_lo a) = 0, mu >= 0
    grad = h @ x + g
    if cols.shape[1] == 0:
        return primal, float(np.max(np.abs(grad)))
    mu = lsq_linear(cols, -grad, bounds=(0, np.inf), tol=1e-12).x
    return primal, float(np.max(np.abs(grad + cols @ mu)))


@pytest.mark.parametrize("seed", range(30))
def test_active_set_solution_is_exact(seed):
    rng = np.random.default_rng(seed)
    h, g, c, l_, u_, lb, ub = _random_qp(rng, active_scale=[0.05, 0.3, 3.0][seed % 3])
    qp = DenseQP(len(g), c)
    x = qp.solve(g, l_, u_, lb, ub, h=h)
    assert x is not None
    primal, stationarity = _kkt_residual(h, g, c, l_, u_, lb, ub, x)
    assert primal < 1e-9 and stationarity < 1e-7
    ref = proxsuite.proxqp.dense.QP(len(g), 0, len(l_), True)
    ref.settings.eps_abs, ref.settings.eps_rel = 1e-11, 0.0
    ref.init(h, g, None, None, c, l_, u_, lb, ub)
    ref.solve()
    f = lambda z: 0.5 * z @ h @ z + g @ z  # noqa: E731
    assert f(x) == pytest.approx(f(np.array(ref.results.x)), rel=1e-8, abs=1e-8)


def test_warm_started_sequence_and_bit_identical_answers():
    rng = np.random.default_rng(5)
    h, g, c, l_, u_, lb, ub = _random_qp(rng, n=40, m=30, active_scale=0.3)
    sequence = [(g + 0.1 * rng.normal(size=40), l_, u_, lb, ub, h + 0.01 * np.eye(40) * k) for k in range(20)]
    first, second = DenseQP(40, c), DenseQP(40, c)
    other = DenseQP(40, c)
    out1, out2 = [], []
    for args in sequence:
        out1.append(first.solve(*args[:5], h=args[5]))
        other.solve(*_random_qp(rng, n=40, m=30)[1:2], l_, u_, lb, ub, h=h)  # interleaved, unrelated use
    for args in sequence:
        out2.append(second.solve(*args[:5], h=args[5]))
    for a, b in zip(out1, out2, strict=True):
        assert np.array_equal(a, b)
    assert first.fallbacks == 0


def test_constant_hessian_shortcut_and_infeasible_problem():
    rng = np.random.default_rng(8)
    h, g, c, l_, u_, lb, ub = _random_qp(rng, n=10, m=6, active_scale=100.0)
    qp = DenseQP(10, c, constant_hessian=h)
    np.testing.assert_allclose(qp.solve(g, l_, u_, lb, ub), -np.linalg.solve(h, g), rtol=1e-10, atol=1e-12)
    with pytest.raises(ValueError):
        DenseQP(10, c).solve(g, l_, u_, lb, ub)
    # an empty box: no solution
    assert DenseQP(10, c).solve(g, l_, u_, np.ones(10), -np.ones(10), h=h) is None
    # not positive definite
    assert DenseQP(10, c).solve(g, l_, u_, lb, ub, h=-h) is None


def test_an_infeasible_problem_is_answered_none_and_the_fallback_is_bounded():
    """Rows that are zero with bounds excluding zero (as the MPG's multiplier fit met them in a HIL race): no
    solution. The proxsuite fallback's work is bounded (it spun for seconds on this one, hanging a planner),
    and without the fallback the active set alone answers."""
    h = 0.02 * np.minimum.outer(np.arange(1, 6), np.arange(1, 6)).astype(float)
    h[4, :4] = h[:4, 4] = -h[4, :4]
    h[4, 4] = 0.4
    h += 1e-12 * np.eye(5)
    g = np.array([0.0654, 0.2107, 0.6003, 1.1867, -5.8679])
    c = np.zeros((3, 5))
    lo, hi = np.array([-25.9, 3.01, 3.16]), np.full(3, np.inf)
    bare = DenseQP(5, c, fallback=False)
    assert bare.solve(g, lo, hi, np.zeros(5), np.full(5, np.inf), h=h) is None and bare.fallbacks == 0
    qp = DenseQP(5, c)
    assert qp.solve(g, lo, hi, np.zeros(5), np.full(5, np.inf), h=h) is None and qp.fallbacks == 1
    info = qp._fallback.results.info
    assert info.iter_ext <= 1000 and info.iter <= 1000 * 100 + 1000


def test_dependent_bounds_are_handled():
    """A general row equal to a box row (linearly dependent when both are active) still gives the optimum."""
    n = 6
    h = np.eye(n)
    g = -10.0 * np.ones(n)  # pulls every variable up to its bounds
    c = np.vstack([np.eye(n)[0], np.eye(n)[0] + np.eye(n)[1]])
    qp = DenseQP(n, c)
    x = qp.solve(g, np.array([-5.0, -5.0]), np.array([1.0, 2.0]), -np.ones(n), np.ones(n), h=h)
    np.testing.assert_allclose(x, np.ones(n), atol=1e-9)


def test_projection_onto_inputs_and_their_running_sums_with_many_dependent_bounds():
    """LMPG's channel QP (min |u - u_hat|^2, boxes on u and on dt * cumsum(u)) with u_hat far outside the limits:
    twenty and more bounds compete for twenty variables, and the working set must swap dependent ones
    (Goldfarb-Idnani's dual step) instead of failing. Checked against the KKT conditions."""
    k, dt = 20, 0.1
    c = dt * np.tril(np.ones((k, k)))
    rng = np.random.default_rng(11)
    qp = DenseQP(k, c, constant_hessian=np.eye(k))
    for _ in range(300):
        u_hat = rng.normal(scale=40.0, size=k)
        s0 = rng.uniform(0.0, 3.9)
        lo, hi = np.full(k, 0.0 - s0), np.full(k, 3.9 - s0)
        x = qp.solve(-u_hat, lo, hi, np.full(k, -7.0), np.full(k, 7.0))
        assert x is not None
        primal, stationarity = _kkt_residual(np.eye(k), -u_hat, c, lo, hi, np.full(k, -7.0), np.full(k, 7.0), x)
        assert primal < 1e-9 and stationarity < 1e-6
    assert qp.fallbacks == 0


def _paired_solves(c, h, problems, constant=False):
    """Each problem solved in sequence (warm starts carried) by the C iteration and by the numpy reference: their
    answers (None where a QP failed) and final working sets."""
    kw = {"constant_hessian": h} if constant else {}
    native, reference = DenseQP(c.shape[1], c, **kw), DenseQP(c.shape[1], c, native=False, **kw)
    assert native._kernel is not None and reference._kernel is None
    out = []
    for g, l_, u_, lb, ub in problems:
        hh = None if constant else h
        out.append((native.solve(g, l_, u_, lb, ub, h=hh), reference.solve(g, l_, u_, lb, ub, h=hh),
                    sorted(native._working), sorted(reference._working)))
    return out


@pytest.mark.parametrize("seed", range(12))
def test_the_c_iteration_takes_the_numpy_references_steps(seed):
    """planners.qp_kernel against DenseQP._active_set_numpy on the same warm-started sequences: random QPs with few
    to many active bounds, a diagonal constant Hessian (the guard's projection), dependent rows (the LMPG layer's
    channel QP) and an infeasible box. Same answers to rounding, the same working sets where they are unique, the
    same failures."""
    from planners import qp_kernel

    if not qp_kernel.available():
        pytest.skip("no C compiler: the numpy path is the only one")
    rng = np.random.default_rng(seed)
    scale = [0.05, 0.3, 3.0][seed % 3]
    h, g, c, l_, u_, lb, ub = _random_qp(rng, n=30, m=24, active_scale=scale)
    problems = [(g + rng.normal(size=30), l_, u_, lb, ub) for _ in range(8)]
    problems.append((g, l_, u_, np.ones(30), -np.ones(30)))                     # an empty box: None from both
    cases = [_paired_solves(c, h, problems)]
    d = np.diag(np.concatenate([np.ones(20), np.full(10, 1e6)]))                 # jerks and heavy slacks
    cases.append(_paired_solves(c, d, problems[:-1], constant=True))
    k, dt = 20, 0.1
    cum = dt * np.tril(np.ones((k, k)))
    channel = [(-rng.normal(scale=40.0, size=k), np.full(k, -s0), np.full(k, 3.9 - s0), np.full(k, -7.0),
                np.full(k, 7.0)) for s0 in rng.uniform(0.0, 3.9, 20)]
    cases.append(_paired_solves(cum, np.eye(k), channel, constant=True))
    # rounding differs (loops against BLAS): to 1e-12 relative, 1e-8 with the slacks' 1e6 conditioning; where
    # bounds are dependent (the channel QP) a tie between equally valid working sets may break either way
    for case, rtol, same_working in zip(cases, (1e-12, 1e-8, 1e-12), (True, True, False), strict=True):
        for x_c, x_np, w_c, w_np in case:
            assert (x_c is None) == (x_np is None)
            if x_c is not None:
                np.testing.assert_allclose(x_c, x_np, rtol=rtol, atol=rtol)
                assert w_c == w_np or not same_working
    assert any(x is None for x, *_ in cases[0]) and all(x is not None for x, *_ in cases[2])
