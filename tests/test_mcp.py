"""The MCP solver on problems with known answers: LQ games (a linear system), P-matrix LCPs (enumeration of
all complementary bases), classic NCPs (Kojima-Shindo, Nash-Cournot), bounds active / degenerate / infinite."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
import scipy.sparse as sp

from planners.mcp import natural_residual, solve_mcp

INF = np.inf


def test_static_lq_game_equals_its_linear_system():
    """Two players, quadratic costs, each over its own 3 variables (unconstrained): the Nash equilibrium
    solves the stacked stationarity conditions, a linear system."""
    rng = np.random.default_rng(0)
    n0, n1 = 3, 3
    a = rng.normal(size=(6, 6))
    q0 = a @ a.T + 6 * np.eye(6)
    b = rng.normal(size=(6, 6))
    q1 = b @ b.T + 6 * np.eye(6)
    c0, c1 = rng.normal(size=6), rng.normal(size=6)
    # rows: d/dx0 of player 0's cost, d/dx1 of player 1's cost
    m = np.vstack([q0[:n0], q1[n0:]])
    r = np.concatenate([c0[:n0], c1[n0:]])
    res = solve_mcp(lambda z: m @ z + r, lambda z: m, np.full(6, -INF), np.full(6, INF), np.zeros(6))
    assert res.status == "solved" and res.iterations <= 2
    np.testing.assert_allclose(res.z, np.linalg.solve(m, -r), atol=1e-10)
    assert n0 + n1 == 6


def test_dynamic_lq_game_with_dynamics_multipliers():
    """Open-loop Nash of a 2-player LQ game over 6 stages, posed with states, inputs and dynamics multipliers
    as MCP variables; compared with the condensed stationarity system solved directly (another formulation)."""
    rng = np.random.default_rng(1)
    nx, nu, k = 4, 2, 6
    a = np.eye(nx) + 0.1 * rng.normal(size=(nx, nx))
    bs = [rng.normal(size=(nx, nu)) for _ in range(2)]
    qs = [np.diag(rng.uniform(0.5, 2.0, nx)) for _ in range(2)]
    rs = [np.diag(rng.uniform(0.5, 2.0, nu)) for _ in range(2)]
    x0 = rng.normal(size=nx)
    # condensed: x = Sx x0 + S0 U0 + S1 U1 over stages 1..k
    sx = np.vstack([np.linalg.matrix_power(a, j + 1) for j in range(k)])
    ss = []
    for bi in bs:
        s = np.zeros((k * nx, k * nu))
        for j in range(k):
            for i in range(j + 1):
                s[j * nx:(j + 1) * nx, i * nu:(i + 1) * nu] = np.linalg.matrix_power(a, j - i) @ bi
        ss.append(s)
    qbar = [np.kron(np.eye(k), q) for q in qs]
    rbar = [np.kron(np.eye(k), r) for r in rs]
    # player i: d/dU_i [ 1/2 x^T Qi x + 1/2 Ui^T Ri Ui ] = Si^T Qi x + Ri Ui = 0
    rows, rhs = [], []
    for i in range(2):
        rows.append(np.hstack([ss[i].T @ qbar[i] @ ss[j] + (rbar[i] if i == j else 0) for j in range(2)]))
        rhs.append(-ss[i].T @ qbar[i] @ sx @ x0)
    u_star = np.linalg.solve(np.vstack(rows), np.concatenate(rhs))
    # MCP variables per player: X_i (k nx, its copy of the shared state), U_i, lambda_i (dynamics multipliers).
    # Each player's own Lagrangian: 1/2 X^T Q X + 1/2 U^T R U + lambda^T (X - A_shift X - B_i U_i - B_j U_j - c)
    shift = np.kron(np.eye(k, k, -1), a)
    c = np.concatenate([a @ x0, np.zeros((k - 1) * nx)])
    nxk, nuk = k * nx, k * nu
    size = 2 * (2 * nxk + nuk)

    def split(z):
        out, p = [], 0
        for _ in range(2):
            xi, ui, li = z[p:p + nxk], z[p + nxk:p + nxk + nuk], z[p + nxk + nuk:p + 2 * nxk + nuk]
            out.append((xi, ui, li))
            p += 2 * nxk + nuk
        return out

    def big_b(i):
        return np.kron(np.eye(k), bs[i])

    def F(z):
        parts = split(z)
        out = []
        for i in range(2):
            xi, ui, li = parts[i]
            uj = parts[1 - i][1]
            dyn = xi - shift @ xi - big_b(i) @ ui - big_b(1 - i) @ uj - c
            out += [qbar[i] @ xi + (np.eye(nxk) - shift).T @ li, rbar[i] @ ui - big_b(i).T @ li, dyn]
        return np.concatenate(out)

    def J(z):
        h = 1e-7
        return np.column_stack([(F(z + h * e) - F(z - h * e)) / (2 * h) for e in np.eye(size)])

    jac = J(np.zeros(size))  # F is affine: its Jacobian is constant
    res = solve_mcp(F, lambda z: jac, np.full(size, -INF), np.full(size, INF), np.zeros(size))
    assert res.status == "solved"
    parts = split(res.z)
    np.testing.assert_allclose(np.concatenate([parts[0][1], parts[1][1]]), u_star, atol=1e-8)
    np.testing.assert_allclose(parts[0][0], parts[1][0], atol=1e-8)  # both see the same state trajectory


def _lcp_by_enumeration(m, q):
    """All 2^n complementary bases: z_B = -M_BB^-1 q_B, z_N = 0; keep the one with z >= 0 and w = Mz + q >= 0."""
    n = len(q)
    found = []
    for mask in itertools.product([0, 1], repeat=n):
        basis = np.flatnonzero(mask)
        z = np.zeros(n)
        if len(basis):
            z[basis] = np.linalg.solve(m[np.ix_(basis, basis)], -q[basis])
        w = m @ z + q
        if np.all(z >= -1e-12) and np.all(w >= -1e-12):
            found.append(z)
    return found


@pytest.mark.parametrize("seed", range(6))
def test_p_matrix_lcp_has_the_enumerated_unique_solution(seed):
    rng = np.random.default_rng(seed)
    n = 8
    a = rng.normal(size=(n, n))
    m = a @ a.T / n + 0.3 * np.eye(n) + 0.8 * (lambda s: s - s.T)(rng.normal(size=(n, n)))  # PD => P-matrix
    q = rng.normal(size=n) * 2
    solutions = _lcp_by_enumeration(m, q)
    assert len(solutions) == 1
    res = solve_mcp(lambda z: m @ z + q, lambda z: m, np.zeros(n), np.full(n, INF), np.ones(n))
    assert res.status == "solved" and res.residual <= 1e-8
    np.testing.assert_allclose(res.z, solutions[0], atol=1e-8)
    # the same with a sparse Jacobian
    res_sp = solve_mcp(lambda z: m @ z + q, lambda z: sp.csr_matrix(m), np.zeros(n), np.full(n, INF), np.ones(n))
    np.testing.assert_allclose(res_sp.z, solutions[0], atol=1e-8)


def _kojima_shindo(x):
    x1, x2, x3, x4 = x
    return np.array([3 * x1**2 + 2 * x1 * x2 + 2 * x2**2 + x3 + 3 * x4 - 6,
                     2 * x1**2 + x1 + x2**2 + 3 * x3 + 2 * x4 - 2,
                     3 * x1**2 + x1 * x2 + 2 * x2**2 + 2 * x3 + 3 * x4 - 1,
                     x1**2 + 3 * x2**2 + 2 * x3 + 3 * x4 - 3])


def _kojima_shindo_jac(x):
    x1, x2, _, _ = x
    return np.array([[6 * x1 + 2 * x2, 2 * x1 + 4 * x2, 1, 3],
                     [4 * x1 + 1, 2 * x2, 3, 2],
                     [6 * x1 + x2, x1 + 4 * x2, 2, 3],
                     [2 * x1, 6 * x2, 2, 3]], dtype=float)


@pytest.mark.parametrize("start", [np.zeros(4), np.ones(4), np.array([1.0, 0.0, 1.0, 0.0]), np.full(4, 3.0)])
def test_kojima_shindo(start):
    """NCP with two solutions, one of them degenerate (Kojima & Shindo 1986; Dirkse & Ferris' MCPLIB)."""
    res = solve_mcp(_kojima_shindo, _kojima_shindo_jac, np.zeros(4), np.full(4, INF), start)
    assert res.status == "solved" and res.residual <= 1e-8
    known = [np.array([1.0, 0.0, 3.0, 0.0]), np.array([np.sqrt(6) / 2, 0.0, 0.0, 0.5])]
    assert min(np.max(np.abs(res.z - k)) for k in known) < 1e-7


def test_nash_cournot_oligopoly():
    """Murphy, Sherali & Soyster (1982): five firms, iso-elastic demand, known equilibrium outputs.

    Firm i's cost c_i q + beta_i / (beta_i + 1) L_i^(1/beta_i) q^((beta_i + 1) / beta_i), price
    p(Q) = 5000^(1/eta) Q^(-1/eta); the NCP is marginal cost minus marginal revenue, q >= 0."""
    c = np.array([10.0, 8.0, 6.0, 4.0, 2.0])
    big_l = np.full(5, 5.0)
    beta = np.array([1.2, 1.1, 1.0, 0.9, 0.8])
    eta = 1.1

    def price(total):
        return 5000.0 ** (1 / eta) * total ** (-1 / eta)

    def F(q):
        total = q.sum()
        p = price(total)
        dp = -p / (eta * total)
        marginal_cost = c + (big_l * q) ** (1 / beta)
        return marginal_cost - p - q * dp

    def J(q):
        h = 1e-7
        return np.column_stack([(F(q + h * e) - F(q - h * e)) / (2 * h) for e in np.eye(5)])

    res = solve_mcp(F, J, np.zeros(5), np.full(5, INF), np.full(5, 10.0))
    assert res.status == "solved" and res.residual <= 1e-8
    np.testing.assert_allclose(res.z, [15.4293, 12.4986, 9.6635, 7.1651, 5.1326], atol=2e-4)


def test_box_mcp_with_active_degenerate_and_infinite_bounds():
    """An affine MCP built around a chosen solution: variables at a lower bound (F > 0), at an upper bound
    (F < 0), interior (F = 0), degenerate (at a bound with F = 0), free (infinite bounds), half-bounded."""
    rng = np.random.default_rng(3)
    n = 9
    a = rng.normal(size=(n, n))
    m = a @ a.T + np.eye(n)
    z_star = np.array([0.0, 1.0, 0.3, 0.0, -2.0, 5.0, 0.7, 1.0, -0.4])
    lb = np.array([0.0, -1.0, 0.0, 0.0, -INF, -INF, 0.0, -INF, -1.0])
    ub = np.array([1.0, 1.0, 1.0, INF, INF, 5.0, INF, 1.0, 1.0])
    f_star = np.array([2.0, -3.0, 0.0, 0.0, 0.0, -1.0, 0.0, -0.5, 0.0])  # index 3: degenerate (z = lb, F = 0)
    q = f_star - m @ z_star

    def F(z):
        return m @ z + q

    assert natural_residual(z_star, F(z_star), lb, ub) < 1e-12
    res = solve_mcp(F, lambda z: m, lb, ub, np.zeros(n))
    assert res.status == "solved" and res.residual <= 1e-8
    np.testing.assert_allclose(res.z, z_star, atol=1e-7)


def test_limits_and_bad_input():
    f, j = _kojima_shindo, _kojima_shindo_jac
    lb, ub = np.zeros(4), np.full(4, INF)
    assert solve_mcp(f, j, lb, ub, np.full(4, 3.0), max_iter=1).status == "max_iter"
    assert solve_mcp(f, j, lb, ub, np.full(4, 3.0), time_limit=0.0).status == "time_limit"
    with pytest.raises(ValueError):
        solve_mcp(f, j, np.ones(4), np.zeros(4), np.zeros(4))
    with pytest.raises(ValueError):
        solve_mcp(f, j, lb, ub, np.zeros(3))
    with pytest.raises(ValueError):
        solve_mcp(f, j, lb, ub, np.array([0.0, np.nan, 0.0, 0.0]))
    # an MCP with no solution: F = 1 on a variable that must be free -> reported, never raised
    out = solve_mcp(lambda z: z * 0 + 1.0, lambda z: np.zeros((1, 1)), [-INF], [INF], [0.0], max_iter=20)
    assert out.status in ("failed", "max_iter") and out.residual > 0.5
