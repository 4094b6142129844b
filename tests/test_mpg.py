"""The model predictive game: its MCP against finite differences and against the non-condensed KKT system
built independently by CasADi, the equilibrium against IPOPT best responses on race states, the planner."""

from __future__ import annotations

from dataclasses import replace

import casadi as ca
import numpy as np
import pytest

from groundstation.race import RaceSetup, run_race
from planners.cost import N_TRACK, N_W, stage_cost_function
from planners.dynamics import NU, NX
from planners.mcp import natural_residual, solve_mcp
from planners.mpc_reference import IpoptReference, solve_with_ipopt
from planners.mpg import MPGPlanner
from planners.plan import Observation, PlanStatus, PlayerState
from planners.planner_config import load_planner_config
from planners.rules import load_rules
from planners.track import load_track
from sim_hil.execution import ExecutionMode


def _patient(cfg):
    """More iterations than a race allows (planners are built untimed below: no wall clock in a verdict)."""
    return replace(cfg, mpg=replace(cfg.mpg, max_iterations=400))


def _player(track, s, speed, lateral=0.0, up=0.0):
    side = np.cross([0.0, 0.0, 1.0], track.tangent(s))
    side /= np.linalg.norm(side)
    return PlayerState(track.position(s) + lateral * side + np.array([0.0, 0.0, up]), speed * track.tangent(s),
                       np.zeros(3), s)


@pytest.fixture(scope="module")
def close_game():
    """An attacker 0.45 m behind and 0.15 m beside the defender: the collision coupling is active."""
    track = load_track("lemniscate")
    planner = MPGPlanner(track, load_rules("high"), _patient(load_planner_config()), timed=False)
    obs = Observation(0.0, 0, (_player(track, 2.0, 2.6, 0.15), _player(track, 2.45, 2.0)), attacker=0)
    return planner, obs, planner.build_mcp(obs)


def test_game_jacobian_matches_finite_differences(close_game):
    _, _, mcp = close_game
    z = mcp.z0 + 0.01 * np.random.default_rng(0).normal(size=mcp.n)
    jac = mcp.J(z)
    h = 1e-6
    cols = list(range(0, 80, 7)) + list(range(80, 160, 9)) + [165, 240, 330, 470]
    for c in cols:
        e = np.zeros(mcp.n)
        e[c] = h
        fd = (mcp.F(z + e) - mcp.F(z - e)) / (2 * h)
        np.testing.assert_allclose(jac[:, c], fd, atol=1e-5 * max(1.0, np.abs(fd).max()))
    # the coupling is there: the attacker's conditions depend on the defender's inputs, not the other way
    assert np.abs(jac[0:80, 80:160]).max() > 1.0 and np.abs(jac[80:160, 0:80]).max() == 0.0
    assert mcp.coupled(0) and not mcp.coupled(1)


def _full_kkt_residual(mcp, z, i):
    """The KKT conditions of player i's own problem in the non-condensed form (states, inputs, dynamics and
    state-limit multipliers as separate unknowns), built symbolically by CasADi from the stage cost alone and
    evaluated at the condensed solution lifted by the recovered dynamics multipliers."""
    k = mcp.k
    pb = mcp.problem
    a, b = pb.model.A, pb.model.B
    xs = ca.SX.sym("x", NX, k)       # x[1..K]
    us = ca.SX.sym("u", NU, k)
    lam = ca.SX.sym("lam", NX, k)    # dynamics x[k+1] = A x[k] + B u[k], k = 0..K-1
    nmu = len(pb.sqp._idx)
    mu = ca.SX.sym("mu", nmu, k)     # mu_lo - mu_hi on the bounded state components
    track_p, p_opp, w = ca.SX.sym("t", N_TRACK, k), ca.SX.sym("o", 3, k), ca.SX.sym("w", N_W, k)
    x0 = mcp.players[i].x0
    cost = ca.sum2(stage_cost_function().map(k)(xs, us, p_opp, track_p, w))
    prev = ca.horzcat(ca.DM(x0), xs[:, :-1])
    dyn = xs - (ca.DM(a) @ prev + ca.DM(b) @ us)
    lagrangian = cost - ca.sum1(ca.sum2(lam * dyn)) - ca.sum1(ca.sum2(mu * xs[pb.sqp._idx.tolist(), :]))
    grad = ca.Function("g", [xs, us, lam, mu, track_p, p_opp, w],
                       [ca.gradient(lagrangian, xs), ca.gradient(lagrangian, us), dyn])
    _, xs_all, us_all, ctx = mcp._stage_args(z)
    sl = slice(i * k, (i + 1) * k)
    x_num, u_num = xs_all[sl], us_all[sl]
    mu_lo, mu_hi = mcp.multipliers(z, i)
    g_x, g_u, dyn_num = grad(x_num.T, u_num.T, mcp.dynamics_multipliers(z, i).T,
                             (mu_lo - mu_hi).reshape(k, nmu).T, mcp._cost.track_params(x_num[:, 9]).T,
                             ctx.p_opp[sl].T, ctx.weights[sl].T)
    g_u = np.array(g_u).T.ravel()
    ulb, uub = pb.limits.input_bounds()
    u_flat = u_num.ravel()
    stationarity_u = np.abs(u_flat - np.clip(u_flat - g_u, np.tile(ulb, k), np.tile(uub, k)))  # boxed inputs
    return float(np.abs(np.array(g_x)).max()), float(stationarity_u.max()), float(np.abs(np.array(dyn_num)).max())


def test_equilibrium_satisfies_the_non_condensed_kkt_conditions(close_game):
    _, _, mcp = close_game
    res = solve_mcp(mcp.F, mcp.J, mcp.lb, mcp.ub, mcp.z0, tol=1e-9, max_iter=400)
    assert res.status == "solved"
    for i in range(2):
        g_x, g_u, dyn = _full_kkt_residual(mcp, res.z, i)
        assert g_x < 1e-8 and g_u < 1e-7 and dyn < 1e-10


def _recorded_states(speed: str, n: int, seed: int):
    out = run_race(RaceSetup(("mpc_cvel", "mpc_cvel"), "lemniscate", speed, ExecutionMode("sync"), seed, laps=1))
    log = out.log
    picks = np.linspace(30, len(log.t) - 1, n).astype(int)
    return [(float(log.t[k]), tuple(PlayerState(log.p[k, j], log.v[k, j], log.a[k, j], float(log.progress[k, j]))
                                    for j in range(2)), int(log.attacker[k])) for k in picks]


def _ipopt_cost(mcp, player, ctx, u0: np.ndarray) -> float:
    """The cost IPOPT reaches on ``player``'s own problem from ``u0`` (its solver built once per problem: a build
    costs as much as ~2 solves)."""
    return solve_with_ipopt(mcp.problem.sqp, player.x0, u0, ctx, tol=1e-9).cost


@pytest.mark.slow
@pytest.mark.parametrize("speed", ["high", "low"])
def test_each_players_plan_is_a_best_response(speed):
    """On 30 race states per speed (the ego alternates, so both roles plan), fix the opponent's equilibrium
    trajectory and solve each player's own problem with IPOPT.

    * Local: from the equilibrium and from two perturbations of it IPOPT must not find a cost lower by more
      than 1e-4 relative — the answer is a local Nash equilibrium. Checked on every state where the MCP
      converged, which must be at least 25 of the 30 (up to 400 Newton iterations, no wall clock).
    * Global: IPOPT from zero inputs may settle in another basin of the attacker's nonconvex problem (which
      side to pass on); it must not find a better one on more than 10 % of the players checked.
    """
    track, rules = load_track("lemniscate"), load_rules(speed)
    planner = MPGPlanner(track, rules, _patient(load_planner_config()), timed=False)
    rng = np.random.default_rng(1)
    converged, players_checked, better_elsewhere = 0, 0, []
    states = _recorded_states(speed, 30, seed=2)
    for n, (t, players, attacker) in enumerate(states):
        planner.reset()
        plan = planner.plan(Observation(t, n % 2, players, attacker))
        if plan.status is not PlanStatus.OK:
            continue
        converged += 1
        mcp, z = planner._last_mcp, planner._last_z
        trajectories, costs = mcp.trajectories(z), mcp.costs(z)
        for i in range(2):
            player = mcp.players[i]
            ctx = type(player.ctx)(np.ascontiguousarray(trajectories[1 - i][1:, 0:3]), player.ctx.weights)
            u_eq = mcp.inputs(z, i)
            margin = 1e-4 * abs(costs[i]) + 1e-6
            local = [u_eq, u_eq + rng.normal(scale=1.0, size=u_eq.shape), u_eq + rng.normal(scale=3.0, size=u_eq.shape)]
            best_local = min(_ipopt_cost(mcp, player, ctx, u0) for u0 in local)
            assert best_local >= costs[i] - margin, (
                f"state {n}, player {i} ({'attacker' if player.attacker else 'defender'}): IPOPT found "
                f"{best_local:.6f} < {costs[i]:.6f} next to the equilibrium")
            if _ipopt_cost(mcp, player, ctx, np.zeros_like(u_eq)) < costs[i] - margin:
                better_elsewhere.append((n, i))
            players_checked += 1
    assert converged >= 25, f"the MCP converged on only {converged} of {len(states)} states"
    assert len(better_elsewhere) <= 0.1 * players_checked, f"better basins at {better_elsewhere}"


def test_planner_plans_predicts_and_falls_back(monkeypatch):
    track, rules = load_track("trefoil"), load_rules("low")
    planner = MPGPlanner(track, rules, _patient(load_planner_config()), timed=False)
    obs = Observation(0.0, 1, (_player(track, 1.0, 1.5), _player(track, 2.0, 1.0)), attacker=0)
    plan = planner.plan(obs)
    assert plan.status is PlanStatus.OK and plan.extras["residual"] <= planner.settings.tolerance
    assert plan.states.shape == (21, NX) and plan.opponent.shape == (21, NX)
    np.testing.assert_allclose(plan.states[0, 0:3], obs.players[1].p)       # the ego's own trajectory ...
    np.testing.assert_allclose(plan.opponent[0, 0:3], obs.players[0].p)     # ... and its prediction
    assert np.all(planner.problem.limits.h(plan.states[1:], plan.inputs) >= -1e-7)

    def boom(*a, **k):
        raise RuntimeError("MCP exploded")

    monkeypatch.setattr(planner, "_solve", boom)
    again = planner.plan(Observation(0.05, 1, obs.players, 0))
    assert again.status is PlanStatus.FALLBACK and "exploded" in again.message and again.t0 == plan.t0


def test_multiplier_estimates_recover_the_equilibriums_multipliers():
    """At an equilibrium with active state limits and inputs at their bounds, the first-order multiplier
    estimate (what the crash hands the MCP with its SQP answers) is the MCP's own multipliers."""
    track = load_track("lemniscate")
    planner = MPGPlanner(track, load_rules("high"), _patient(load_planner_config()), timed=False)
    obs = Observation(0.0, 0, (_player(track, 2.0, 5.0, 0.15), _player(track, 2.45, 2.0)), attacker=0)
    mcp = planner.build_mcp(obs)
    res = solve_mcp(mcp.F, mcp.J, mcp.lb, mcp.ub, mcp.z0, tol=1e-10, max_iter=400)
    assert res.status == "solved"
    nu = mcp.n_players * mcp.nu
    assert np.count_nonzero(res.z[nu:] > 1e-6) >= 2                                     # limits active ...
    assert np.count_nonzero((res.z[:nu] <= mcp.lb[:nu]) | (res.z[:nu] >= mcp.ub[:nu])) >= 1  # ... and bounds
    dropped = res.z.copy()
    dropped[nu:] = 0.0
    assert natural_residual(dropped, mcp.F(dropped), mcp.lb, mcp.ub) > 1e-2
    est = mcp.with_multiplier_estimates(dropped)
    np.testing.assert_allclose(est[nu:], res.z[nu:], rtol=1e-9, atol=1e-6)  # multipliers up to ~1e3 here
    assert natural_residual(est, mcp.F(est), mcp.lb, mcp.ub) <= 1e-7
    # Away from a KKT point (the first two stages' inputs pushed to their bounds) the sign conditions cannot all
    # hold: still an answer, non-negative (a HIL planner hung on such a point while the fit's QP fell back to
    # proxsuite).
    off = dropped.copy()
    for i in range(mcp.n_players):
        first = slice(i * mcp.nu, i * mcp.nu + 8)
        off[first] = np.where(np.arange(8) % 2, mcp.ub[first], mcp.lb[first])
    est_off = mcp.with_multiplier_estimates(off)
    assert np.all(np.isfinite(est_off)) and np.all(est_off[nu:] >= 0)


def test_the_planner_compiles_everything_it_needs_before_its_first_step(monkeypatch):
    """A kernel compiled (or even dlopen-ed) inside ``plan()`` made the first planning step ~0.5 s."""
    import planners.casadi_fast as casadi_fast

    track, rules = load_track("trefoil"), load_rules("low")
    planner = MPGPlanner(track, rules, load_planner_config(), timed=True)
    built = []
    real = casadi_fast.compile_function
    monkeypatch.setattr(casadi_fast, "compile_function",
                        lambda fn, *a, **k: built.append(fn.name()) or real(fn, *a, **k))
    for ego in (0, 1):  # one and two players, both roles
        planner.plan(Observation(0.0, ego, (_player(track, 1.0, 1.5), _player(track, 1.6, 1.0)), attacker=0))
    planner.plan(Observation(0.0, 0, (_player(track, 1.0, 1.5),), attacker=0))
    assert built == []


def test_time_trial_game_is_the_single_player_problem():
    """With one player the game is that player's optimal-control problem: its MCP solution is the MPC's."""
    track, rules = load_track("train_oval"), load_rules("high")
    cfg = _patient(load_planner_config())
    planner = MPGPlanner(track, rules, cfg, timed=False)
    obs = Observation(0.0, 0, (_player(track, 3.0, 2.0),), attacker=0)
    mcp = planner.build_mcp(obs)
    assert mcp.n_players == 1
    res = solve_mcp(mcp.F, mcp.J, mcp.lb, mcp.ub, mcp.z0, tol=1e-8, max_iter=400)
    assert res.status == "solved" and natural_residual(res.z, mcp.F(res.z), mcp.lb, mcp.ub) <= 1e-8
    ref = IpoptReference(mcp.problem.sqp, tol=1e-10).solve(mcp.players[0].x0, mcp.inputs(res.z, 0),
                                                          mcp.players[0].ctx)
    assert mcp.costs(res.z)[0] == pytest.approx(ref.cost, rel=1e-8, abs=1e-8)
