"""LMPG: the QP layer against finite differences, proxsuite's QP layer and the exact active-set solver; the
encoding's invariances; the batched cost against the planners' cost; a short training run; the planner."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from planners.dynamics import NX
from planners.lmpg.batch_cost import BatchRacingCost
from planners.lmpg.encoding import ObservationSpec, encode, encode_one
from planners.lmpg.qp_layer import CHANNEL_STATES, ChannelProjector, TrajectoryQPLayer, _cumulation, channel_bounds
from planners.planner_config import load_planner_config
from planners.rules import load_rules
from planners.track import load_track, track_from_mapping

K, DT = 20, 0.1


@pytest.fixture(scope="module")
def limits():
    return load_planner_config().actuation_limits(load_rules("high"))


def _scene(rng, b, scale):
    x0 = np.zeros((b, NX))
    x0[:, 6:9] = rng.normal(scale=3.0, size=(b, 3))
    x0[:, 10] = rng.uniform(0.0, 3.5, b)
    return x0, rng.normal(scale=scale, size=(b, K, 4))


@pytest.mark.parametrize(("method", "atol"), [("kernel", 1e-9), ("tridiagonal", 2e-3), ("dense", 2e-3)])
def test_qp_layer_output_is_feasible_and_matches_the_exact_solver(limits, method, atol):
    """Against the active-set QP of planners.qp. The C kernel polishes its interior point on the active set and
    is exact; the torch interior points stop at a duality gap of ~1e-5 (|u - u*| <= sqrt(2 gap))."""
    rng = np.random.default_rng(0)
    x0, u_hat = _scene(rng, 32, 40.0)
    bounds = channel_bounds(limits, DT, K, x0)
    u = TrajectoryQPLayer(limits, DT, K)(torch.as_tensor(u_hat), bounds, method).numpy()
    projector = ChannelProjector(limits, DT, K, exact=True)
    exact = np.stack([projector(u_hat[i], x0[i]) for i in range(32)])
    np.testing.assert_allclose(u, exact, atol=atol)
    fast = ChannelProjector(limits, DT, K)  # the planner's path
    np.testing.assert_allclose(np.stack([fast(u_hat[i], x0[i]) for i in range(32)]), exact, atol=1e-9)
    cum = _cumulation(DT, K)
    for c, comp in enumerate(CHANNEL_STATES):
        states = x0[:, comp:comp + 1] + u[:, :, c] @ cum.T
        assert np.all(states >= bounds.lo[:, c] + x0[:, comp:comp + 1] - 1e-6)
        assert np.all(states <= bounds.hi[:, c] + x0[:, comp:comp + 1] + 1e-6)
        assert np.all(u[:, :, c] >= bounds.u_lo[c] - 1e-6) and np.all(u[:, :, c] <= bounds.u_hi[c] + 1e-6)


@pytest.mark.parametrize("method", ["kernel", "tridiagonal", "dense"])
@pytest.mark.parametrize("scale", [4.0, 40.0])  # limits mostly inactive / many active
def test_qp_layer_gradients_match_finite_differences(limits, scale, method):
    rng = np.random.default_rng(1)
    x0, u_hat = _scene(rng, 8, scale)
    bounds = channel_bounds(limits, DT, K, x0)
    layer = TrajectoryQPLayer(limits, DT, K)
    w = rng.normal(size=(8, K, 4))
    t = torch.tensor(u_hat, requires_grad=True)
    (layer(t, bounds, method) * torch.as_tensor(w)).sum().backward()
    grad = t.grad.numpy()
    projector = ChannelProjector(limits, DT, K, exact=True)

    def exact_loss(uh):  # the exact active-set projection: an independent forward for the differences
        return sum(float((projector(uh[i], x0[i]) * w[i]).sum()) for i in range(8))

    h = 1e-6
    checked = 0
    for _ in range(40):
        i, k, c = rng.integers(8), rng.integers(K), rng.integers(4)
        e = np.zeros_like(u_hat)
        e[i, k, c] = h
        fd_small = (exact_loss(u_hat + e) - exact_loss(u_hat - e)) / (2 * h)
        fd_large = (exact_loss(u_hat + 100 * e) - exact_loss(u_hat - 100 * e)) / (200 * h)
        if abs(fd_small - fd_large) > 1e-4 * max(1.0, abs(fd_small)):
            continue  # an active-set change within the step: the loss has a kink here
        assert grad[i, k, c] == pytest.approx(fd_small, rel=1e-4, abs=1e-5)
        checked += 1
    assert checked >= 25


def test_qp_layer_agrees_with_proxsuites_qp_layer(limits):
    """proxsuite's differentiable QP layer (one QP at a time, the reference) on the dense formulation."""
    from proxsuite.torch.qplayer import QPFunction

    rng = np.random.default_rng(2)
    x0, u_hat = _scene(rng, 4, 20.0)
    bounds = channel_bounds(limits, DT, K, x0)
    ours = torch.tensor(u_hat, requires_grad=True)
    w = torch.as_tensor(rng.normal(size=(4, K, 4)))
    (TrajectoryQPLayer(limits, DT, K)(ours, bounds) * w).sum().backward()
    cum = torch.as_tensor(_cumulation(DT, K))
    eye = torch.eye(K, dtype=torch.float64)
    ref_grad = np.zeros_like(u_hat)
    for c in range(4):
        p = torch.tensor(-u_hat[:, :, c], requires_grad=True)
        g = torch.cat([eye, cum]).expand(4, 2 * K, K)
        lo = torch.as_tensor(np.concatenate([np.full((4, K), bounds.u_lo[c]), bounds.lo[:, c]], axis=1))
        hi = torch.as_tensor(np.concatenate([np.full((4, K), bounds.u_hi[c]), bounds.hi[:, c]], axis=1))
        none_a, none_b = torch.empty(4, 0, K, dtype=torch.float64), torch.empty(4, 0, dtype=torch.float64)
        z, _, _ = QPFunction(eps=1e-12)(eye.expand(4, K, K), p, none_a, none_b, g, lo, hi)
        layer_u = TrajectoryQPLayer(limits, DT, K)(torch.as_tensor(u_hat), bounds).numpy()[:, :, c]
        np.testing.assert_allclose(z.detach().numpy(), layer_u, atol=1e-4)
        (z * w[:, :, c]).sum().backward()
        ref_grad[:, :, c] = -p.grad.numpy()
    np.testing.assert_allclose(ours.grad.numpy(), ref_grad, atol=5e-3)


def _transformed_track(base, rot, shift):
    spec = base.spec
    return track_from_mapping({
        "name": "moved", "waypoints": [list(rot @ np.array(w) + shift) for w in spec.waypoints],
        "gates": [{"s": g.s, "width": g.width, "height": g.height} for g in spec.gates],
        "track_limit": spec.track_limit, "start": {"s": spec.start.s}})


#: the lemniscate model shipped until 2026-12-22 (583ad2c), before the distilled one: its networks plan past R6 from
#: race states and predict the defender past it, which the tests of the guard's repairs and prediction need
GUARD_FIXTURE = Path(__file__).parent / "data" / "lmpg_lemniscate_583ad2c.pt"


def _random_states(rng, track):
    s = rng.uniform(0, track.length, 2)
    out = np.zeros((2, NX))
    for i in range(2):
        out[i, 0:3] = track.position(s[i]) + rng.normal(scale=0.3, size=3)
        out[i, 3:6], out[i, 6:9] = rng.normal(size=3), rng.normal(size=3)
        out[i, 9], out[i, 10] = s[i], 2.0
    return out


def _transform_states(states, rot, shift):
    out = states.copy()
    out[:, 0:3] = states[:, 0:3] @ rot.T + shift
    out[:, 3:6] = states[:, 3:6] @ rot.T
    out[:, 6:9] = states[:, 6:9] @ rot.T
    return out


def test_encoding_is_invariant_to_moving_and_turning_the_scene():
    """Translate the whole scene (track and both drones) and turn it about the vertical: every ego-frame part
    of H is unchanged. Turning it upside down changes it: the direction of gravity is observed."""
    rng = np.random.default_rng(3)
    base = load_track("trefoil")
    yaw, shift = 0.7, np.array([5.0, -3.0, 2.0])
    rot = np.array([[np.cos(yaw), -np.sin(yaw), 0.0], [np.sin(yaw), np.cos(yaw), 0.0], [0.0, 0.0, 1.0]])
    moved = _transformed_track(base, rot, shift)
    assert abs(moved.length - base.length) < 1e-6
    for _ in range(10):
        a = _random_states(rng, base)
        b = _transform_states(a, rot, shift)
        np.testing.assert_allclose(encode(base, a[0][None], a[1][None], [True]),
                                   encode(moved, b[0][None], b[1][None], [True]), atol=1e-6)
        with_acc = ObservationSpec(opponent_acceleration=True)
        h_a = encode(base, a[0][None], a[1][None], [True], with_acc)
        np.testing.assert_allclose(h_a, encode(moved, b[0][None], b[1][None], [True], with_acc), atol=1e-6)
        # the opponent's acceleration, turned into the ego frame: its length and vertical part are kept
        acc = h_a[0, 6:9] / h_a[0, 6:9].dot(h_a[0, 6:9]) ** 0.5 * np.linalg.norm(a[1, 6:9])
        assert acc[2] == pytest.approx(a[1, 8], abs=1e-9)
    flip = np.diag([1.0, -1.0, -1.0])
    flipped = _transformed_track(base, flip, np.zeros(3))
    a = _random_states(rng, base)
    b = _transform_states(a, flip, np.zeros(3))
    h_a, h_b = encode(base, a[0][None], a[1][None], [True]), encode(flipped, b[0][None], b[1][None], [True])
    assert not np.allclose(h_a[0, 21:24], h_b[0, 21:24])  # the acceleration relative to gravity differs


@pytest.mark.parametrize("spec", [ObservationSpec(), ObservationSpec(5, 0.75, True),
                                  ObservationSpec(4, 0.5, False, True)])
def test_one_state_encoding_equals_the_batch_encoding(spec):
    """The planner's one-state path (``encode_one``, matrix products on one frame) and the training's batch path
    (``encode``, einsums over frames) give the same H, with and without an opponent (a time trial)."""
    rng = np.random.default_rng(5)
    track = load_track("trefoil")
    for k in range(50):
        ego, opp = _random_states(rng, track)
        opp = None if k % 5 == 0 else opp
        batch = encode(track, ego[None], None if opp is None else opp[None], [k % 2 == 0], spec)[0]
        np.testing.assert_allclose(encode_one(track, ego, opp, k % 2 == 0, spec), batch, atol=1e-12, rtol=0)


def test_batched_cost_equals_the_planners_cost_and_its_gradient_the_finite_difference():
    track = load_track("lemniscate")
    cfg = load_planner_config()
    from planners.cost import RacingCost

    cost = RacingCost(track, cfg.cost, K)
    model = cfg.point_mass()
    batch = BatchRacingCost(cost, model)
    rng = np.random.default_rng(4)
    b = 6
    x0 = np.zeros((b, NX))
    s = rng.uniform(0, track.length, b)
    x0[:, 0:3] = track.position(s) + rng.normal(scale=0.2, size=(b, 3))
    x0[:, 3:6] = 2.0 * track.tangent(s)
    x0[:, 9], x0[:, 10] = s, 2.0
    us = torch.tensor(rng.normal(scale=5.0, size=(b, K, 4)), requires_grad=True)
    xs = np.stack([model.rollout(x0[i], us.detach().numpy()[i])[1:] for i in range(b)])
    p_opp = xs[:, :, 0:3] + rng.normal(scale=0.3, size=(b, K, 3))
    weights = cost.weight_rows(xs[:, :, 9], np.array([True, False] * 3), np.full(b, 2.75), 0.5)
    values = batch(x0, us, p_opp, weights)
    from planners.cost import StageContext

    for i in range(b):
        ctx = StageContext(np.ascontiguousarray(p_opp[i]), weights[i])
        assert float(values[i].detach()) == pytest.approx(cost.value(xs[i], us.detach().numpy()[i], ctx), rel=1e-12)
    values.sum().backward()
    grad = us.grad.numpy()
    h = 1e-6
    for i, k, c in [(0, 0, 0), (1, 7, 3), (2, 19, 1), (3, 4, 2)]:
        e = np.zeros((b, K, 4))
        e[i, k, c] = h
        plus = float(batch(x0, torch.as_tensor(us.detach().numpy() + e), p_opp, weights).sum())
        minus = float(batch(x0, torch.as_tensor(us.detach().numpy() - e), p_opp, weights).sum())
        assert grad[i, k, c] == pytest.approx((plus - minus) / (2 * h), rel=1e-5, abs=1e-5)


# ----------------------------------------------------------------------------- training and the planner
def _tiny_trainer(out, seed=0, epochs=2, resume=None, warm_states=0, eval_every=0, eval_races=0):
    from dataclasses import replace

    from groundstation.train import Trainer, TrainSetup
    from planners.lmpg.settings import load_lmpg_settings

    base = load_lmpg_settings()
    tr = replace(base.training, episodes_per_epoch=2, start_states_per_epoch=160, batch_size=32, passes_per_epoch=3,
                 validation_states=64, eval_every=eval_every, eval_races=eval_races, eval_laps=1, epochs=epochs,
                 warm_start=replace(base.training.warm_start, states_per_track=warm_states, passes=100, workers=1,
                                            dagger_rounds=1, dagger_episodes=1))
    settings = replace(base, network=replace(base.network, hidden=(64, 64)), training=tr)
    return Trainer(TrainSetup(("lemniscate",), seed=seed, out=str(out), quiet=True, resume=resume), settings)


def test_a_run_without_alg1_epochs_still_evaluates_its_checkpoint(tmp_path, monkeypatch):
    """The shipped recipe is the warm start alone (no epochs): its checkpoint gets the evaluation races too, in
    metrics.csv and in the checkpoint's history; the two races share a start with the roles swapped."""
    import csv

    from groundstation.train import Trainer

    calls = []
    original = Trainer.evaluate

    def counted(self):
        calls.append(self.epoch)
        return original(self)

    trainer = _tiny_trainer(tmp_path, epochs=0, eval_every=10, eval_races=2)
    monkeypatch.setattr(Trainer, "evaluate", counted)
    history = trainer.run()
    assert calls == [0] and len(history) == 1
    row = history[0]
    assert row["epoch"] == 0 and row["eval_races"] == 2 and 0 <= row["eval_wins_vs_mpc_cvel"] <= 2
    assert np.isfinite(row["val_cost_0"]) and np.isfinite(row["val_cost_1"])
    with open(tmp_path / "metrics.csv") as fh:
        assert [int(r["eval_races"]) for r in csv.DictReader(fh)] == [2]
    saved = torch.load(tmp_path / "checkpoint.pt", map_location="cpu", weights_only=False)
    assert saved["history"] == history


def test_a_short_training_run_lowers_both_players_costs_on_the_validation_states(tmp_path):
    trainer = _tiny_trainer(tmp_path, epochs=12)
    before = trainer.validate()
    trainer.run()
    after = trainer.validate()
    assert after[0] < 0.7 * before[0] and after[1] < 0.7 * before[1], (before, after)
    assert (tmp_path / "checkpoint.pt").is_file() and (tmp_path / "metrics.csv").is_file()


def test_the_defenders_best_response_does_not_depend_on_the_attackers_strategy():
    """The paper's J^i (Eq. 4): the collision term is the attacker's, and the opponent's progress enters as a
    constant, so the defender's cost changes with the attacker's strategy by a term its own inputs do not move.
    Its gradient in its own inputs is therefore the same against any attacker, and its equilibrium strategy is its
    own contouring optimum, the problem ``mpc_sopt`` solves as its prediction (docs/results.md, target 2). The
    attacker's gradient does change with the defender's strategy (its collision term), which the test checks too."""
    from planners.lmpg.planner import model_path
    from tools.lmpg_nash_gap import game_of, validation_states

    game = game_of(model_path("lmpg_lemniscate"), "lemniscate", "high")
    states, attacker = validation_states(game, 16, seed=3)
    rng = np.random.default_rng(0)
    limit = game._limit.numpy()

    def strategies():
        return rng.uniform(-0.5, 0.5, size=(len(states), 2, game.model.horizon, 4)) * limit

    base = strategies()
    changed_attacker = []
    for keep in range(2):
        # the other player's inputs change, player ``keep``'s stay
        moved = base.copy()
        moved[:, 1 - keep] = strategies()[:, 1 - keep]
        grad, cost = [], []
        for trial in (base, moved):
            us = torch.tensor(trial, requires_grad=True)
            j = game.losses(0, states, attacker, us)
            (g,) = torch.autograd.grad(j[:, keep].sum(), us)
            grad.append(g[:, keep].numpy())
            cost.append(j[:, keep].detach().numpy())
        defends = attacker != keep
        np.testing.assert_allclose(grad[0][defends], grad[1][defends], rtol=1e-9, atol=1e-9)
        assert np.abs(cost[0][defends] - cost[1][defends]).max() > 1e-3    # the opponent's progress term moved
        changed_attacker.append(np.abs(grad[0][~defends] - grad[1][~defends]).max())
    assert max(changed_attacker) > 1e-3, changed_attacker


def test_the_nash_gap_is_zero_at_the_equilibrium_and_positive_for_an_untrained_policy(tmp_path):
    """tools.lmpg_nash_gap: at MPG's equilibrium strategies (a second solver's answer to the same game) neither
    player's SQP best response gains anything; an untrained policy's players both gain; gaps are never negative,
    and the best response's J is what the training's loss gives for it."""
    from groundstation.warm_start import equilibrium_labels
    from tools.lmpg_nash_gap import game_of, nash_gaps, validation_states

    trainer = _tiny_trainer(tmp_path, epochs=1)
    trainer.epoch = 0
    trainer._save(tmp_path / "checkpoint.pt")
    game = game_of(tmp_path / "checkpoint.pt", "lemniscate", "high")
    states, attacker = validation_states(game, 6, seed=4)
    untrained = nash_gaps(game, states, attacker)
    assert (untrained["gap"] >= 0).all()
    assert np.all(untrained["gap"].mean(0) > 0.05 * np.abs(untrained["j_policy"]).mean(0)), untrained
    np.testing.assert_array_equal(untrained["j_best"], np.minimum(untrained["j_policy"], untrained["j_best"]))
    labels, solved, _ = equilibrium_labels(game.tracks[0], game.rules, game.config, states, attacker)
    assert solved.sum() >= 4
    eq = nash_gaps(game, states[solved], attacker[solved], labels[solved])
    assert (eq["gap"] >= 0).all() and np.all(eq["gap"] <= 0.1 + 0.01 * np.abs(eq["j_policy"])), eq


def test_inputs_are_recovered_exactly_from_a_trajectory():
    from groundstation.warm_start import inputs_of

    model = load_planner_config().point_mass()
    rng = np.random.default_rng(1)
    x0, us = rng.normal(size=NX), rng.normal(size=(model.horizon, 4))
    assert np.allclose(inputs_of(model.rollout(x0, us), model.dt), us, atol=1e-9)


def test_equilibrium_labels_are_the_mpg_solution_and_each_a_best_response():
    """The warm start's targets, MPG's equilibrium inputs of both players, checked against a second solver: for
    each player, the SQP's best response to the other's equilibrium trajectory, from the equilibrium and from a
    cold start, finds nothing better and stays at the equilibrium strategy."""
    from groundstation.train import sample_game_state
    from groundstation.warm_start import equilibrium_labels
    from planners.lmpg.game import LMPGGame
    from planners.lmpg.settings import load_lmpg_settings
    from planners.mpc import SinglePlayerProblem

    settings = load_lmpg_settings()
    track, rules, config = load_track("lemniscate"), load_rules("high"), load_planner_config()
    game = LMPGGame([track], rules, config, settings.network.shape(), 0)
    rng = np.random.default_rng(3)
    draws = [sample_game_state(track, game, settings.training, rng) for _ in range(4)]
    states, attacker = np.stack([d[0] for d in draws]), np.array([d[1] for d in draws])
    targets, ok, residual = equilibrium_labels(track, rules, config, states, attacker)
    assert ok.sum() >= 3, (ok, residual)
    model = config.point_mass()
    problem = SinglePlayerProblem(track, rules, config, timed=False)
    limit = config.actuation_limits(rules).input_bounds()[1]
    for b in np.flatnonzero(ok & (residual <= config.mpg.tolerance)):
        xs = [model.rollout(problem.state_of(_player(states[b, i])), targets[b, i]) for i in range(2)]
        for i in range(2):
            other = xs[1 - i]
            att = bool(attacker[b] == i)
            kw = dict(attacker=att, collision=att, v_theta_opp=0.0)
            ref = problem.solve(0.0, xs[i][0], other[1:, 0:3], us_guess=targets[b, i], **kw)
            fresh = problem.solve(0.0, xs[i][0], other[1:, 0:3], us_guess=np.zeros_like(targets[b, i]), **kw)
            assert ref.cost <= fresh.cost + 1e-6 + 0.05 * abs(fresh.cost), (b, i, ref.cost, fresh.cost)
            # the SQP started at the equilibrium strategy barely moves: its first-order conditions hold already
            assert np.max(np.abs(ref.us - targets[b, i]) / limit) < 0.05, (b, i)


def _player(x):
    from planners.plan import PlayerState

    return PlayerState(x[0:3], x[3:6], x[6:9], float(x[9]))


def test_the_warm_start_fits_the_networks_to_the_equilibria(tmp_path):
    trainer = _tiny_trainer(tmp_path, warm_states=24)
    log = trainer.warm_start(log=lambda _: None)
    assert log["states"] >= 20
    assert log["fit_loss_last"] < 0.5 * log["fit_loss_first"], log
    assert (tmp_path / "warm_start.npz").is_file()
    again = _tiny_trainer(tmp_path, warm_states=24)  # the cached labels are reused, not recomputed
    assert again.warm_start(log=lambda _: None)["label_s"] < 0.5 * max(log["label_s"], 0.2)


def test_training_is_deterministic_and_resumes_where_it_stopped(tmp_path):
    a = _tiny_trainer(tmp_path / "a", epochs=2)
    a.run()
    b = _tiny_trainer(tmp_path / "b", epochs=1)
    b.run()
    c = _tiny_trainer(tmp_path / "c", epochs=2, resume=str(tmp_path / "b" / "checkpoint.pt"))
    assert c.epoch == 1
    c.run()
    for net_a, net_c in zip(a.game.nets, c.game.nets, strict=True):
        for (name, pa), (_, pc) in zip(net_a.state_dict().items(), net_c.state_dict().items(), strict=True):
            assert torch.equal(pa, pc), name


def test_the_planner_plays_the_trained_policy_on_its_fast_path(tmp_path):
    """The planner (numpy MLP + C projection) against the training graph (torch MLP + QP layer) on one state."""
    from planners.lmpg.planner import LMPGPlanner
    from planners.plan import Observation, PlanStatus, PlayerState

    trainer = _tiny_trainer(tmp_path, epochs=1)
    trainer.run()
    game = trainer.game
    states, attacker = trainer.validation[0][3]
    with torch.no_grad():
        expected = game.strategies(0, states[None], np.array([attacker]))[0].numpy()
    planner = LMPGPlanner(game.tracks[0], game.rules, game.config, tmp_path / "checkpoint.pt", guard=False)
    players = tuple(PlayerState(s[0:3], s[3:6], s[6:9], float(s[9])) for s in states)
    obs = Observation(0.0, 0, players, attacker)
    plan = planner.plan(obs)
    assert plan.status is PlanStatus.OK
    ego = planner.strategy(0, states[0], states[1], attacker == 0)
    np.testing.assert_allclose(ego, expected[0], atol=1e-8)
    np.testing.assert_allclose(plan.inputs, expected[0], atol=1e-8)
    np.testing.assert_allclose(plan.opponent[1:], game.model.rollout(states[1], expected[1])[1:], atol=1e-8)
    lo, hi = game.limits.input_bounds()
    assert np.all(plan.inputs >= lo - 1e-9) and np.all(plan.inputs <= hi + 1e-9)


def test_the_speed_guard_repairs_a_plan_that_would_break_the_speed_limit(tmp_path):
    """An untrained policy plans too fast from a fast start; the guard's SQP (the projection off) repairs the
    plan: a lower cost J than the policy's plan (the SQP's problem: the same cost against the policy's own
    prediction) and no stage of the next second over the limit (later stages are replanned before they are
    flown)."""
    from dataclasses import replace

    from planners.lmpg.planner import LMPGPlanner
    from planners.plan import Observation, PlayerState

    trainer = _tiny_trainer(tmp_path, epochs=1)
    trainer.epoch = 0
    trainer._save(tmp_path / "checkpoint.pt")
    game = trainer.game
    track = game.tracks[0]
    rng = np.random.default_rng(7)
    bare = LMPGPlanner(track, game.rules, game.config, tmp_path / "checkpoint.pt", guard=False, timed=False)
    sqp_only = replace(game.config, lmpg_guard=replace(game.config.lmpg_guard, projection_iterations=0))
    guarded = LMPGPlanner(track, game.rules, sqp_only, tmp_path / "checkpoint.pt", timed=False)
    tested = 0
    for _ in range(120):
        s = rng.uniform(0, track.length, 2)
        players = tuple(PlayerState(track.position(si), 2.6 * track.tangent(si) + rng.normal(scale=0.1, size=3),
                                    rng.normal(scale=0.5, size=3), float(si)) for si in (s[0], s[0] + 1.5))
        obs = Observation(0.0, 0, players, 0)
        limit = game.rules.max_speed(True) - guarded.guard_margin
        if np.max(np.linalg.norm(bare.plan(obs).states[1:1 + guarded._guard_stages, 3:6], axis=1)) <= limit:
            continue
        plan = guarded.plan(obs)
        assert plan.extras["guarded"]
        flown = plan.states[1:1 + guarded._guard_stages, 3:6]
        assert np.max(np.linalg.norm(flown, axis=1)) <= game.rules.max_speed(True)
        repair = guarded._repair
        theta = bare.plan(obs).states[1:, 9]
        ctx = repair.cost.context(theta, plan.opponent[1:, 0:3], attacker=True,
                                  v_max=game.config.planned_speed(game.rules, True),
                                  r_col=game.config.planned_collision_radius(game.rules),
                                  v_theta_opp=plan.opponent[1:, 10])
        bare_plan = bare.plan(obs)
        assert repair.cost.value(plan.states[1:], plan.inputs, ctx) < \
            repair.cost.value(bare_plan.states[1:], bare_plan.inputs, ctx)
        tested += 1
    assert tested >= 5 and guarded.guarded == tested


def _shortfall(planner, obs, states):
    """How far ``states`` break the guard's rules within its horizon: (speed over the role's limit less the guard's
    margin, m/s; distance short of R3's radius plus the margin from the predicted defender, m), 0 where met."""
    g = planner._guard_stages
    limit = planner.rules.max_speed(obs.ego_is_attacker) - planner.guard_margin
    speed = float(np.max(np.linalg.norm(states[1:1 + g, 3:6], axis=1)) - limit)
    gap = 0.0
    if obs.ego_is_attacker:
        opp_state = planner._state(obs.players[obs.opponent])[0]
        defender = planner.predict(opp_state, planner._state(obs.players[obs.ego])[0], False)
        gap = planner.guard_distance - planner._gap(states, defender)
    return max(speed, 0.0), max(gap, 0.0)


def test_the_projection_repairs_first_and_the_sqp_takes_what_it_cannot(tmp_path):
    """With ``projection_iterations`` set, a plan the guard refuses is first projected (the network's reference
    onto the rules, ``planners.lmpg.safety_projection``): what goes out passes the guard's check, keeps the
    network's ``dv_theta`` and is marked checked over the guard's horizon only. Where the actuation limits cannot
    meet the rules it is flown short of them ("tolerated"), and the SQP repair (a second solver, the
    projection switched off) comes no nearer from the same state. Plans the projection cannot repair go to the
    SQP as before."""
    from dataclasses import replace

    from planners.lmpg.planner import LMPGPlanner
    from planners.plan import Observation, PlanStatus, PlayerState

    trainer = _tiny_trainer(tmp_path, epochs=1)
    trainer.epoch = 0
    trainer._save(tmp_path / "checkpoint.pt")
    game = trainer.game
    track = game.tracks[0]
    guard = replace(game.config.lmpg_guard, projection_iterations=4, projection_corridor_m=0.4)
    projecting = replace(game.config, lmpg_guard=guard)
    planner = LMPGPlanner(track, game.rules, projecting, tmp_path / "checkpoint.pt", timed=False)
    sqp_only = replace(game.config, lmpg_guard=replace(guard, projection_iterations=0))
    bare = LMPGPlanner(track, game.rules, game.config, tmp_path / "checkpoint.pt", guard=False, timed=False)
    rng = np.random.default_rng(11)
    repairs = {"projection": 0, "sqp": 0}
    tolerated = 0
    for trial in range(160):
        s = rng.uniform(0, track.length)
        players = tuple(PlayerState(track.position(si), 2.6 * track.tangent(si) + rng.normal(scale=0.1, size=3),
                                    rng.normal(scale=0.5, size=3), float(si)) for si in (s, s + 1.5))
        obs = Observation(0.0, trial % 2, players, 0)
        plan = planner.plan(obs)
        if plan.status is not PlanStatus.OK:
            continue
        opp_state = planner._state(players[obs.opponent])[0]
        unsafe = planner._unsafe(obs, plan.states, planner._defenders(obs, opp_state, plan.opponent))
        if plan.extras["tolerated"]:
            tolerated += 1
            assert plan.extras["repair"] == "projection" and unsafe
            repaired = LMPGPlanner(track, game.rules, sqp_only, tmp_path / "checkpoint.pt", timed=False).plan(obs)
            assert repaired.extras["repair"] == "sqp"
            ours, theirs = _shortfall(planner, obs, plan.states), _shortfall(planner, obs, repaired.states)
            assert ours[0] <= theirs[0] + 0.02 and ours[1] <= theirs[1] + 0.02, (unsafe, ours, theirs)
        elif plan.extras["repair"] != "sqp":      # (a converged SQP repair is flown as the MPC would fly it)
            assert unsafe == ""
        if not plan.extras["guarded"]:
            continue
        repairs[plan.extras["repair"]] += 1
        if plan.extras["repair"] == "projection":
            assert plan.checked_s == pytest.approx(guard.horizon_s)
            np.testing.assert_allclose(plan.inputs[:, 3], bare.plan(obs).inputs[:, 3])   # dv_theta: the layer's
            np.testing.assert_allclose(plan.states, planner.model.rollout(plan.states[0], plan.inputs), atol=1e-9)
    assert repairs["projection"] >= 20 and tolerated >= 3, (repairs, tolerated)
    assert planner.projected == repairs["projection"] and planner.guarded == sum(repairs.values())
    assert planner.tolerated == tolerated

    # a projection that fails hands the plan to the SQP
    planner = LMPGPlanner(track, game.rules, projecting, tmp_path / "checkpoint.pt", timed=False)
    planner._projection = lambda *args, **kwargs: None
    for _ in range(40):
        s = rng.uniform(0, track.length)
        players = tuple(PlayerState(track.position(si), 2.6 * track.tangent(si), np.zeros(3), float(si))
                        for si in (s, s + 1.5))
        plan = planner.plan(Observation(0.0, 1, players, 0))
        if plan.extras and plan.extras.get("guarded"):
            assert plan.extras["repair"] == "sqp"
    assert planner.guarded >= 5 and planner.projected == 0


def test_a_repair_stopped_by_its_time_budget_is_not_flown_while_still_too_fast(tmp_path):
    """On a starved machine the guard's SQP stops at its wall-clock budget after one iteration, with a plan
    barely changed from the policy's (HIL races on this 2-core machine flew such plans into R6). Such a repair,
    still over the speed limit, is refused: the planner keeps its previous plan (FALLBACK) or, without one,
    reports FAILED; a planner given the time repairs the same states (OK, within the limit)."""
    from dataclasses import replace

    from planners.lmpg.planner import LMPGPlanner
    from planners.plan import Observation, PlanStatus, PlayerState

    trainer = _tiny_trainer(tmp_path, epochs=1)
    trainer.epoch = 0
    trainer._save(tmp_path / "checkpoint.pt")
    game = trainer.game
    track = game.tracks[0]
    sqp_only = replace(game.config, lmpg_guard=replace(game.config.lmpg_guard, projection_iterations=0))
    starved_cfg = replace(sqp_only, lmpg_guard=replace(sqp_only.lmpg_guard, repair_time_budget_s=1e-9))
    starved = LMPGPlanner(track, game.rules, starved_cfg, tmp_path / "checkpoint.pt", timed=True)
    patient = LMPGPlanner(track, game.rules, sqp_only, tmp_path / "checkpoint.pt", timed=False)
    limit = game.rules.max_speed(True) - starved.guard_margin
    g = starved._guard_stages
    rng = np.random.default_rng(7)
    refused = 0
    for trial in range(60):
        s = rng.uniform(0, track.length)
        players = tuple(PlayerState(track.position(si), 2.6 * track.tangent(si) + rng.normal(scale=0.1, size=3),
                                    rng.normal(scale=0.5, size=3), float(si)) for si in (s, s + 1.5))
        obs = Observation(0.1 * trial, 0, players, 0)
        previous = starved.last
        plan = starved.plan(obs)
        fast = np.max(np.linalg.norm(plan.states[1:1 + g, 3:6], axis=1)) > limit
        if plan.status is PlanStatus.OK:
            assert not fast, "a plan over the guard's limit went out as OK"
            continue
        refused += 1
        assert "stopped unconverged" in plan.message and "speed" in plan.message
        if previous is not None and obs.t < previous.t_end:
            assert plan.status is PlanStatus.FALLBACK and plan.t0 == previous.t0
            np.testing.assert_array_equal(plan.states, previous.states)
        else:
            assert plan.status is PlanStatus.FAILED
        good = patient.plan(obs)
        assert good.status is PlanStatus.OK and good.extras["guarded"]
        assert np.max(np.linalg.norm(good.states[1:1 + g, 3:6], axis=1)) <= game.rules.max_speed(True)
    assert refused >= 5 and starved.guard_rejections == refused


def test_a_drone_is_sent_only_the_part_of_an_lmpg_plan_its_guard_checked(tmp_path):
    """The guard checks the policy's own plan over ``horizon_s`` only (beyond, most run over the limits), so the
    reference a HIL drone gets ends there, as it does for a projected plan (the rules only over that horizon); an
    SQP repair goes out whole, and so does any MPC plan.
    The drone's sampler of the reference as received (onboard.protocol, float32 on the wire) against the
    planner's (Plan.sample)."""
    from dataclasses import replace

    from groundstation.planner_node import reference_of
    from onboard import protocol as P
    from planners.lmpg.planner import LMPGPlanner
    from planners.plan import Observation, PlayerState

    trainer = _tiny_trainer(tmp_path, epochs=1)
    trainer.epoch = 0
    trainer._save(tmp_path / "checkpoint.pt")
    game = trainer.game
    track = game.tracks[0]
    planners = [LMPGPlanner(track, game.rules, replace(game.config, lmpg_guard=replace(
        game.config.lmpg_guard, projection_iterations=iterations)), tmp_path / "checkpoint.pt", timed=False)
        for iterations in (4, 0)]
    rng = np.random.default_rng(3)
    seen = {"": 0, "projection": 0, "sqp": 0}
    for trial in range(160):
        s = rng.uniform(0, track.length)
        speed, acc = (0.3, 0.0) if trial % 2 else (2.6, 0.5)
        players = tuple(PlayerState(track.position(si), speed * track.tangent(si) + rng.normal(scale=0.1, size=3),
                                    rng.normal(scale=acc, size=3), float(si)) for si in (s, s + 1.5))
        plan = planners[(trial // 2) % 2].plan(Observation(0.0, 0, players, 0))
        repair = plan.extras["repair"]
        seen[repair] += 1
        ref = P.Reference.decode(reference_of(plan, 10**9, 0, 1).encode())
        if repair == "sqp":
            assert plan.checked_s is None and ref.knots == plan.horizon + 1
        else:       # the policy's plan, or its reference projected onto the guard's rules over its horizon
            assert plan.checked_s == pytest.approx(game.config.lmpg_guard.horizon_s)
            assert ref.duration_s == pytest.approx(plan.checked_s)
        for t in np.linspace(0.0, ref.duration_s, 23):
            p, v, a, _ = ref.sample(t)
            x = plan.sample(plan.t0 + t)
            np.testing.assert_allclose(np.concatenate([p, v, a]), x[0:9], atol=2e-5 * (1 + np.abs(x[0:9]).max()))
    assert min(seen.values()) >= 3, seen


def test_a_missing_model_names_the_shipped_ones_and_the_command():
    from planners.lmpg.planner import ModelNotFound, model_path

    with pytest.raises(ModelNotFound, match="groundstation train"):
        model_path("lmpg_no_such_track")


def test_start_states_with_accelerations_stay_inside_the_thrust_box():
    from dataclasses import replace

    from groundstation.train import sample_game_state
    from planners.lmpg.game import LMPGGame
    from planners.lmpg.settings import load_lmpg_settings

    settings = load_lmpg_settings()
    track, rules, config = load_track("lemniscate"), load_rules("high"), load_planner_config()
    game = LMPGGame([track], rules, config, settings.network.shape(), 0)
    tr = replace(settings.training, start=replace(settings.training.start, accel_std_mps2=4.0))
    rng = np.random.default_rng(0)
    acc = np.concatenate([sample_game_state(track, game, tr, rng)[0][:, 6:9] for _ in range(200)])
    lim = game.limits
    assert np.all(np.abs(acc[:, 0:2]) <= lim.accel_xy_max + 1e-12)
    assert np.all((acc[:, 2] >= lim.accel_z_min - 1e-12) & (acc[:, 2] <= lim.accel_z_max + 1e-12))
    assert 2.0 < np.std(acc[:, 0]) < 4.5  # drawn, not zero
    rng = np.random.default_rng(0)
    assert np.all(sample_game_state(track, game, settings.training, rng)[0][:, 6:9] == 0.0)  # default: a = 0


def test_the_shipped_models_load_by_name_and_race_with_their_guard_counted():
    """``lmpg`` picks the race track's model, ``lmpg_gen`` the generalist; the race log counts guarded plans."""
    from groundstation.outputs import result_dict
    from groundstation.race import RaceSetup, run_race
    from planners.registry import checkpoint_path

    for track in ("lemniscate", "lissajous", "lemniscate3d", "trefoil"):
        assert checkpoint_path("lmpg", track).name == f"lmpg_{track}.pt"
    assert checkpoint_path("lmpg_gen", "lemniscate").name == "lmpg_gen.pt"
    out = run_race(RaceSetup(("lmpg", "mpc_cvel"), "lemniscate", "high", laps=1, seed=2))
    players = result_dict(out)["players"]
    assert players[0]["failures"] == 0 and 0 <= players[0]["guarded"] <= players[0]["plans"]
    assert players[1]["guarded"] == 0
    assert out.result.reason in ("lead_time", "opponent_collision", "opponent_speed_limit", "opponent_track_limit",
                                 "opponent_gate", "equal_lead_time")


def test_the_guard_corridor_is_the_distance_to_the_centre_line():
    from dataclasses import replace

    from planners.lmpg.planner import LMPGPlanner, model_path

    track, rules, config = load_track("lemniscate"), load_rules("high"), load_planner_config()
    config = replace(config, lmpg_guard=replace(config.lmpg_guard, corridor_m=0.6))
    planner = LMPGPlanner(track, rules, config, model_path("lmpg_lemniscate"), timed=False)
    s = np.linspace(3.0, 4.0, 5)
    normal = np.cross(track.tangent(3.5), [0.0, 0.0, 1.0])
    normal /= np.linalg.norm(normal)
    centre = np.stack([track.position(x) for x in s])
    inside = centre + (config.lmpg_guard.corridor_m - 0.05) * normal
    outside = centre + (config.lmpg_guard.corridor_m + 0.05) * normal
    assert not planner._off_corridor(centre, 3.0)
    assert not planner._off_corridor(inside, 3.0)
    assert planner._off_corridor(outside, 3.0)


def test_a_model_off_the_tracks_it_was_trained_on_gets_the_unseen_track_corridor():
    """``lmpg_guard.unseen_track_corridor_m``: the generalist on a paper track and a track model on another track
    check the corridor; a track model on its own track keeps ``corridor_m`` (off by default)."""
    from dataclasses import replace

    from planners.lmpg.planner import LMPGPlanner, model_path

    rules, config = load_rules("high"), load_planner_config()
    guard = config.lmpg_guard
    assert guard.corridor_m == 0.0 < guard.unseen_track_corridor_m
    lemniscate, trefoil = load_track("lemniscate"), load_track("trefoil")
    own = LMPGPlanner(lemniscate, rules, config, model_path("lmpg_lemniscate"), timed=False)
    other = LMPGPlanner(trefoil, rules, config, model_path("lmpg_lemniscate"), timed=False)
    generalist = LMPGPlanner(lemniscate, rules, config, model_path("lmpg_gen"), "lmpg_gen", timed=False)
    trained = LMPGPlanner(load_track("train_oval"), rules, config, model_path("lmpg_gen"), "lmpg_gen", timed=False)
    assert own.on_trained_track and trained.on_trained_track
    assert not other.on_trained_track and not generalist.on_trained_track
    assert own.guard_corridor == trained.guard_corridor == 0.0
    assert other.guard_corridor == generalist.guard_corridor == guard.unseen_track_corridor_m
    # where the corridor is checked, a plan 0.1 m beyond it is off the corridor; on the trained track it is not
    s = np.linspace(3.0, 4.0, 5)
    normal = np.cross(lemniscate.tangent(3.5), [0.0, 0.0, 1.0])
    normal /= np.linalg.norm(normal)
    wide = np.stack([lemniscate.position(x) for x in s]) + (guard.unseen_track_corridor_m + 0.1) * normal
    assert generalist._off_corridor(wide, 3.0) and not own._off_corridor(wide, 3.0)
    off = LMPGPlanner(lemniscate, rules, replace(config, lmpg_guard=replace(guard, unseen_track_corridor_m=0.0)),
                      model_path("lmpg_gen"), "lmpg_gen", timed=False)
    assert off.guard_corridor == guard.corridor_m


def test_the_ablation_variants_change_only_what_they_name():
    """tools/lmpg_ablation: ``lmpg_mix`` predicts with the other checkpoint's opponent network and plans with its
    own ego network; ``lmpg_cvel_prediction`` predicts p + v t; ``lmpg_cold_repair`` hands the repair zeros;
    ``lmpg_wide_prediction`` moves a predicted defender away from the centre line by the ramp it names;
    ``lmpg_sopt_prediction`` predicts as ``mpc_sopt``; ``lmpg_network_prediction`` by its opponent network."""
    from planners.lmpg.planner import LMPGPlanner, model_path
    from planners.plan import Observation, PlayerState
    from planners.registry import PlannerContext, make_planner
    from tools.lmpg_ablation import network_prediction, register_variants

    track, rules, default = load_track("lemniscate"), load_rules("high"), load_planner_config()
    config = network_prediction(default)
    other = model_path("lmpg_lissajous")
    register_variants(prediction=str(other))
    ctx = PlannerContext(track, rules, default, timed=False)
    shipped = LMPGPlanner(track, rules, config, model_path("lmpg_lemniscate"))
    lissajous = LMPGPlanner(track, rules, config, other)
    mix, cvel = make_planner("lmpg_mix", ctx), make_planner("lmpg_cvel_prediction", ctx)
    p0 = track.position(1.0)
    players = (PlayerState(p0, 1.5 * track.tangent(1.0), np.zeros(3), 1.0),
               PlayerState(track.position(1.6), 1.8 * track.tangent(1.6), np.zeros(3), 1.6))
    ego, _ = shipped._state(players[0])
    opp, _ = shipped._state(players[1])
    assert np.allclose(mix.predict(opp, ego, False), lissajous.predict(opp, ego, False))
    assert not np.allclose(mix.predict(opp, ego, False), shipped.predict(opp, ego, False))
    assert np.allclose(mix.strategy(0, ego, opp, True), shipped.strategy(0, ego, opp, True))
    assert np.array_equal(make_planner("lmpg_network_prediction", ctx).predict(opp, ego, False),
                          shipped.predict(opp, ego, False))
    assert not np.allclose(LMPGPlanner(track, rules, default, model_path("lmpg_lemniscate")).predict(opp, ego, False),
                           shipped.predict(opp, ego, False))
    xs = cvel.predict(opp, ego, False)
    t = shipped.model.dt * np.arange(shipped.model.horizon + 1)
    assert np.allclose(xs[:, 0:3], players[1].p + t[:, None] * players[1].v)
    cold = make_planner("lmpg_cold_repair", ctx)
    seen = []
    cold._repair.solve = lambda *a, us_guess, **k: seen.append(us_guess.copy()) or shipped._repair.solve(
        *a, us_guess=us_guess, **k)
    cold._guard(Observation(0.0, 0, players, 0), ego, np.ones((shipped.model.horizon, 4)), None)
    assert len(seen) == 1 and not seen[0].any()
    # lmpg_wide_prediction: a defender's predicted distance from the centre line grows by widen * k / K, along
    # the same side; an attacker's prediction and the ego's strategy are the shipped model's
    wide = make_planner("lmpg_wide_prediction", ctx)
    base, pushed = shipped.predict(opp, ego, False), wide.predict(opp, ego, False)
    k = shipped.model.horizon
    centre = np.array([track.position(float(th)) for th in base[:, 9]])
    grown = np.linalg.norm(pushed[:, 0:3] - centre, axis=1) - np.linalg.norm(base[:, 0:3] - centre, axis=1)
    np.testing.assert_allclose(grown, wide.widen * np.arange(k + 1) / k, atol=1e-9)
    np.testing.assert_array_equal(pushed[:, 3:], base[:, 3:])
    assert wide.widen == 0.2
    assert np.array_equal(wide.predict(opp, ego, True), shipped.predict(opp, ego, True))
    assert np.allclose(wide.strategy(0, ego, opp, True), shipped.strategy(0, ego, opp, True))
    # lmpg_sopt_prediction: the prediction in its plan is mpc_sopt's of the same observation, its ego network the
    # shipped one's
    from planners.mpc import ContouringMPC

    sopt = make_planner("lmpg_sopt_prediction", ctx)
    obs = Observation(0.0, 0, players, 0)
    plan = sopt.plan(obs)
    np.testing.assert_allclose(plan.opponent, ContouringMPC(track, rules, config, "sopt", False).predict(obs, 1),
                               atol=1e-9)
    assert not np.allclose(plan.opponent[:, 0:3], shipped.predict(opp, ego, False)[:, 0:3], atol=1e-3)
    assert np.allclose(sopt.strategy(0, ego, opp, True), shipped.strategy(0, ego, opp, True))


def test_a_model_card_names_the_trainings_own_evaluation():
    """tools/ship_model: the card's table has the final checkpoint's evaluation races when the history has them."""
    from tools.ship_model import card

    data = {"network": {"hidden": [8]}, "tracks": ["lemniscate"], "speed": "high", "setup": {"seed": 3},
            "epoch": 0, "steps": 0, "wall_time_s": 60.0, "machine": "m",
            "history": [{"epoch": 0, "val_cost_0": 1.0, "val_cost_1": 2.0, "eval_races": 4,
                         "eval_wins_vs_mpc_cvel": 3}]}
    text = card("lmpg_test", data, "groundstation train", [])
    assert "| training's evaluation of the final checkpoint (async, against mpc_cvel) | 3 of 4 races won |" in text
    assert "| final validation J^0 / J^1 | 1.0 / 2.0 |" in text
    del data["history"][0]["eval_races"]
    assert "training's evaluation" not in card("lmpg_test", data, "", [])


def test_a_distilled_models_card_shows_its_distillation_not_empty_training_rows():
    """tools/ship_model: a checkpoint of ``tools/lmpg_distill`` (its "distillation" metadata, no Alg. 1 history) gets
    its teacher, labels and fit on the card, no epochs or validation costs it never had, and its evaluation rows
    show the ``lmpg@PATH`` player by the given name."""
    from tools.ship_model import card

    data = {"network": {"hidden": [8]}, "tracks": ["lissajous"], "speed": "high", "setup": {"seed": 100},
            "epoch": 0, "steps": 0, "wall_time_s": 0.0, "machine": "m", "history": [],
            "distillation": {"teacher": "t.pt", "labels": "as_flown", "opponent": "mpc_cvel", "rounds": 5,
                             "seeds": [100, 149], "wall_time_s": 840.0, "passes": 20, "states": 1234,
                             "fit_loss": [0.5, 0.25]}}
    row = {"a": "lmpg@/tmp/x/checkpoint.pt", "b": "mpc_cvel", "n": 40, "wins": 30, "win_rate": 0.75,
           "ci95": [0.6, 0.86], "p_value_vs_50pct": 0.002}
    text = card("lmpg_lissajous", data, "python -m tools.lmpg_distill", [("eval", [row])], planner_name="lmpg")
    assert "labels as_flown, 5 rounds against mpc_cvel" in text
    assert "| fit | 1234 labelled states, 20 passes, \\|du/limit\\|^2 0.500 -> 0.250 |" in text
    assert "| wall time (races, labels, fits) | 14.0 min |" in text
    assert "Alg. 1" not in text and "validation" not in text and "nan" not in text
    assert "| lmpg | mpc_cvel | 40 | 30 |" in text
    assert "| lmpg@/tmp/x/checkpoint.pt |" in card("lmpg_lissajous", data, "", [("eval", [row])])


def test_the_distillations_hil_check_counts_only_the_students_own_violations():
    """tools/lmpg_distill --hil-seeds: a race lost by the student's own R4 counts, one won by the opponent's R3 (a
    violation of player 1) or by lead time does not; result.json's fields as ``groundstation race`` writes them."""
    from tools.lmpg_distill import own_violations

    results = [
        {"track": "lissajous", "seed": 1, "winner": 1, "reason": "opponent_gate", "duration": 3.0,
         "violations": [{"player": 0, "rule": "R4", "t": 2.98, "detail": "crossed gate 1's plane outside its frame"}]},
        {"track": "lissajous", "seed": 2, "winner": 0, "reason": "opponent_collision", "duration": 18.1,
         "violations": [{"player": 1, "rule": "R3", "t": 18.05, "detail": "attacker 0.35 m from the defender"}]},
        {"track": "lissajous", "seed": 3, "winner": 1, "reason": "lead_time", "duration": 13.4, "violations": []},
    ]
    lines, broken = own_violations(results)
    assert broken == 1 and len(lines) == 3
    assert "own violations: R4 at 2.98 s" in lines[0] and lines[1].endswith("none") and lines[2].endswith("none")
    assert own_violations(results, player=1)[1] == 1


def test_a_prediction_slowed_to_a_speed_limit_keeps_its_path():
    """``slow_to_speed`` against a closed form: a trajectory accelerating at 2 m/s^2 from rest along a curve is
    retimed so that no knot interval is covered faster than 2 m/s: the same points in the same order (on the
    original polyline), the closed-form distance while it was slower (s = t^2) and v_max dt per interval after;
    unchanged where it was within the limit."""
    from planners.lmpg.planner import slow_to_speed

    dt, k, v_max = 0.1, 20, 2.0
    t = dt * np.arange(k + 1)
    s = t**2                                        # 1/2 * 2 m/s^2 * t^2: 2 m/s at t = 1 s
    radius = 3.0
    states = np.zeros((k + 1, 11))
    states[:, 0], states[:, 1] = radius * np.sin(s / radius), radius * (1 - np.cos(s / radius))
    states[:, 3:6] = np.gradient(states[:, 0:3], dt, axis=0)
    states[:, 9], states[:, 10] = s, 2 * t
    out = slow_to_speed(states, dt, v_max)
    seg = np.linalg.norm(np.diff(out[:, 0:3], axis=0), axis=1)
    assert np.all(seg <= v_max * dt + 1e-12)
    np.testing.assert_array_equal(out[0], states[0])
    a, b = states[:-1, 0:3], states[1:, 0:3]
    chords = np.concatenate(([0.0], np.cumsum(np.linalg.norm(b - a, axis=1))))
    along = []                                      # each point's distance along the original polyline
    for p in out[:, 0:3]:                           # ... on which every point lies
        w = np.clip(np.einsum("ij,ij->i", p - a, b - a) / np.einsum("ij,ij->i", b - a, b - a).clip(1e-18), 0, 1)
        gaps = np.linalg.norm(a + w[:, None] * (b - a) - p, axis=1)
        i = int(np.argmin(gaps))
        assert gaps[i] < 1e-12
        along.append(chords[i] + w[i] * np.linalg.norm(b[i] - a[i]))
    along = np.array(along)
    slow = t <= 1.0 + 1e-9                          # until 2 m/s the trajectory is unchanged ...
    np.testing.assert_allclose(out[slow, 0:3], states[slow, 0:3], atol=1e-12)
    after = np.arange(k + 1)[~slow]                 # ... then it advances v_max dt along the same polyline
    np.testing.assert_allclose(along[after], chords[slow][-1] + v_max * dt * (after - np.sum(slow) + 1), atol=1e-9)
    assert np.all(np.diff(out[:, 9]) >= 0) and out[-1, 9] < states[-1, 9]
    assert np.all(np.linalg.norm(out[1:, 3:6], axis=1) <= v_max + 1e-9)   # the knots' velocities too
    slow_states = states.copy()
    slow_states[:, 0:3] *= 0.1                      # within the limit everywhere: returned as it is
    assert slow_to_speed(slow_states, dt, v_max) is slow_states


def test_the_guarded_planner_predicts_the_defender_within_its_speed_limit():
    """The lemniscate model shipped until 2026-12-22 (``GUARD_FIXTURE``): its opponent network predicts a defender
    accelerating past R6's 2 m/s from a HIL race's start (attacker 0.8 m behind, both accelerating): the attacker
    that believed it rammed the real defender in 4 of 5 HIL races. With ``lmpg_guard.prediction: network`` and
    ``predict_within_r6`` the guarded planner's prediction stays within the limit on every knot interval; the
    network's own (the guard off) does not. The default prediction is the defender's measured acceleration kept up
    to the speed the MPCs plan."""
    from dataclasses import replace

    from planners.lmpg.planner import LMPGPlanner
    from planners.mpc import constant_acceleration_prediction
    from planners.plan import Observation, PlayerState

    track, rules, default = load_track("lemniscate"), load_rules("high"), load_planner_config()
    assert default.lmpg_guard.predict_within_r6 and default.lmpg_guard.prediction == "constant_acceleration"
    config = replace(default, lmpg_guard=replace(default.lmpg_guard, prediction="network"))
    guarded = LMPGPlanner(track, rules, config, GUARD_FIXTURE)
    unguarded = LMPGPlanner(track, rules, config, GUARD_FIXTURE, guard=False)
    # the drones 0.52 s into `make race` (seed 2), as the referee recorded them; 1.1 s later the attacker hit R3
    players = (PlayerState(np.array([-0.973, -1.06, 1.453]), np.array([-1.495, -0.757, -0.034]),
                           np.array([-4.036, -0.922, 0.242]), -1.171),
               PlayerState(np.array([-1.708, -1.418, 1.48]), np.array([-1.248, 0.007, -0.052]),
                           np.array([-2.555, 0.925, 0.191]), -0.327))
    obs = Observation(0.52, 0, players, 0)
    limit = rules.max_speed(False)
    dt = guarded.model.dt

    def fastest(states):
        return float(np.max(np.linalg.norm(np.diff(states[:, 0:3], axis=0), axis=1)) / dt)

    assert fastest(unguarded.plan(obs).opponent) > limit + 0.5
    assert fastest(guarded.plan(obs).opponent) <= limit + 1e-9
    off = replace(config, lmpg_guard=replace(config.lmpg_guard, predict_within_r6=False))
    assert fastest(LMPGPlanner(track, rules, off, GUARD_FIXTURE).plan(obs).opponent) > limit + 0.5
    planner = LMPGPlanner(track, rules, default, GUARD_FIXTURE)
    kinematic = planner.plan(obs).opponent
    opp, _ = planner._state(players[1])
    planned = limit - default.margins.speed_mps                    # as the MPCs plan a defender: 1.75 m/s
    np.testing.assert_array_equal(kinematic, constant_acceleration_prediction(opp, planner._times, planned))
    assert fastest(kinematic) <= planned + 1e-9


def test_the_guard_repairs_a_defender_to_the_speed_the_mpcs_plan():
    """A defender's plan over R6 is repaired by the SQP to the speed the MPCs plan (``margins.speed_mps`` under
    the limit: 1.75 m/s at high speed), not to the policy's training margin (0.5 for the shipped models: 1.5 m/s)
    unless ``lmpg_guard.repair_at_trained_speed`` says so. The state: `lmpg` (player 0) 0.8 m ahead of
    `mpc_cvel` right after overtaking it, still at 2.6 m/s, in a fast-world race on the lemniscate; the network of
    ``GUARD_FIXTURE`` plans 2.84 m/s."""
    from dataclasses import replace

    from planners.lmpg.planner import LMPGPlanner
    from planners.plan import Observation, PlayerState

    track, rules, config = load_track("lemniscate"), load_rules("high"), load_planner_config()
    assert not config.lmpg_guard.repair_at_trained_speed
    players = (PlayerState(np.array([2.031, -1.283, 1.441]), np.array([2.212, -1.318, -0.388]),
                           np.array([0.774, 4.113, -1.065]), 9.93),
               PlayerState(np.array([1.33, -1.213, 1.5]), np.array([1.585, -0.773, 0.001]),
                           np.array([0.844, 1.755, -0.002]), 9.136))
    obs = Observation(5.3, 0, players, 1)
    bare = LMPGPlanner(track, rules, config, GUARD_FIXTURE, guard=False, timed=False)
    assert np.max(np.linalg.norm(bare.plan(obs).states[1:6, 3:6], axis=1)) > rules.max_speed(False) + 0.5
    trained = LMPGPlanner(track, rules, config, GUARD_FIXTURE, timed=False).meta
    trained_margin = trained["planner_config"]["margins"]["speed_mps"]
    assert trained_margin > config.margins.speed_mps + 0.2
    for flag, expected in ((False, config.planned_speed(rules, False)),
                           (True, rules.max_speed(False) - trained_margin)):
        cfg = replace(config, lmpg_guard=replace(config.lmpg_guard, repair_at_trained_speed=flag,
                                                 projection_iterations=0))
        plan = LMPGPlanner(track, rules, cfg, GUARD_FIXTURE, timed=False).plan(obs)
        assert plan.extras["guarded"] and plan.extras["repair"] == "sqp"
        cruise = np.linalg.norm(plan.states[10:, 3:6], axis=1)     # from 1 s on, slowed from the overtake
        assert np.all(np.abs(cruise - expected) < 0.1), (flag, cruise, expected)


def test_the_repair_can_start_from_the_previous_plan_instead_of_the_policys():
    """``lmpg_guard.repair_warm_start: previous``: the guard's SQP starts from the plan flown so far, shifted to now
    (``Plan.shifted_inputs``, as the MPCs warm-start), not from the policy's strategy. Checked against the SQP run
    directly from each start on the same problem (untimed, so deterministic): the planner's repair is the solve
    from the previous plan, and the two starts give different plans. The state: the post-overtake one above."""
    from dataclasses import replace

    from planners.lmpg.planner import LMPGPlanner, model_path
    from planners.plan import Observation, PlayerState

    track, rules, default = load_track("lemniscate"), load_rules("high"), load_planner_config()
    assert default.lmpg_guard.repair_warm_start == "policy"
    players = (PlayerState(np.array([2.031, -1.283, 1.441]), np.array([2.212, -1.318, -0.388]),
                           np.array([0.774, 4.113, -1.065]), 9.93),
               PlayerState(np.array([1.33, -1.213, 1.5]), np.array([1.585, -0.773, 0.001]),
                           np.array([0.844, 1.755, -0.002]), 9.136))
    plans = {}
    for start in ("policy", "previous"):
        cfg = replace(default, lmpg_guard=replace(default.lmpg_guard, repair_warm_start=start, projection_iterations=0))
        planner = LMPGPlanner(track, rules, cfg, model_path("lmpg_lemniscate"), timed=False)
        first = planner.plan(Observation(5.3, 0, players, 1))
        obs = Observation(5.35, 0, players, 1)
        x0, rows = planner._state(players[0])
        opp, _ = planner._state(players[1])
        u_policy = planner.strategy(0, x0, opp, False, rows)
        plan = planner.plan(obs)
        assert first.extras["repair"] == plan.extras["repair"] == "sqp"
        guess = u_policy if start == "policy" else first.shifted_inputs(obs.t, planner.model.horizon, x0)
        prediction = plan.opponent
        direct = planner._repair.solve(obs.t, x0, prediction[1:, 0:3], attacker=False, collision=False,
                                       v_theta_opp=prediction[1:, 10], us_guess=guess)
        np.testing.assert_allclose(plan.inputs, direct.us, atol=1e-9)
        plans[start] = plan
    assert np.max(np.abs(plans["policy"].inputs - plans["previous"].inputs)) > 1e-3


def test_a_new_defender_within_r6_grace_is_held_to_its_speed_now_then_to_the_limit():
    """R6 gives a new defender ``speed_limit_grace_s`` to slow to its limit. With ``hold_speed_in_r6_grace`` the
    guard holds it to no faster than it flies now until ``r6_grace_margin_s`` before that grace ends (counted from
    its last plan as the attacker), to the limit less the guard's margin from then on. Scripted plans from 2.6 m/s
    right after an overtake (the state of the test above): braking at 5 m/s^2 passes; holding 2.6 m/s passes only
    while the deadline is past the guard's horizon; speeding up never passes; and a planner that never planned as
    the attacker (or by default, without the hold) holds every stage to the limit, which the braking plan breaks
    at once."""
    from dataclasses import replace

    from planners.lmpg.planner import LMPGPlanner, model_path
    from planners.plan import Observation, PlayerState

    track, rules, default = load_track("lemniscate"), load_rules("high"), load_planner_config()
    assert not default.lmpg_guard.hold_speed_in_r6_grace
    config = replace(default, lmpg_guard=replace(default.lmpg_guard, hold_speed_in_r6_grace=True))
    players = (PlayerState(np.array([2.031, -1.283, 1.441]), np.array([2.212, -1.318, -0.388]),
                           np.array([0.774, 4.113, -1.065]), 9.93),
               PlayerState(np.array([1.33, -1.213, 1.5]), np.array([1.585, -0.773, 0.001]),
                           np.array([0.844, 1.755, -0.002]), 9.136))
    now = float(np.linalg.norm(players[0].v))
    limit = rules.max_speed(False) - config.lmpg_guard.margin_mps
    assert now > limit + 0.6
    direction = players[0].v / now

    def plan_at(speeds):                       # states (K + 1, 11) with these speeds along the drone's direction
        states = np.zeros((len(speeds) + 1, NX))
        states[0, 3:6] = players[0].v
        states[1:, 3:6] = np.asarray(speeds)[:, None] * direction
        return states

    planner = LMPGPlanner(track, rules, config, model_path("lmpg_lemniscate"), timed=False)
    times = planner._times
    braking = plan_at(np.maximum(now - 5.0 * times, limit - 0.1))
    holding = plan_at(np.full(times.size, now))
    speeding = plan_at(now + 0.5 * times)
    t_attacking, grace, margin = 5.25, rules.speed_limit_grace_s, config.lmpg_guard.r6_grace_margin_s
    deadline = t_attacking + grace - margin
    assert 0 < margin < grace and planner._guard_stages * planner.model.dt < deadline - 5.3
    defending = Observation(5.3, 0, players, 1)
    assert planner._unsafe(defending, braking, [])              # no switch seen: the limit from the first stage
    planner.plan(Observation(t_attacking, 0, players, 0))        # its last plan as the attacker
    assert planner._unsafe(defending, braking, []) == ""
    assert planner._unsafe(defending, holding, []) == ""         # the deadline is past the guard's horizon
    assert "within R6's grace" in planner._unsafe(defending, speeding, [])
    late = Observation(deadline - 0.2, 0, players, 1)             # now the deadline is within the horizon
    assert planner._unsafe(late, braking, []) == ""
    assert "R6 less the guard's margin" in planner._unsafe(late, holding, [])
    np.testing.assert_allclose(planner._speed_limits(late, limit),
                               np.where(late.t + times[:planner._guard_stages] < deadline, now, limit))
    assert planner._unsafe(Observation(t_attacking + grace, 0, players, 1), braking, [])   # the grace is over
    planner.reset()
    assert planner._unsafe(defending, braking, [])
    no_grace = LMPGPlanner(track, rules, default, model_path("lmpg_lemniscate"), timed=False)
    no_grace.plan(Observation(t_attacking, 0, players, 0))
    assert no_grace._unsafe(defending, braking, [])


def test_the_attacker_can_keep_clear_of_a_constant_velocity_defender_too():
    """With ``lmpg_guard.check_constant_velocity_defender`` the attacker's plan keeps R3's distance plus the
    guard's margin over the guard's horizon from the defender flying on at its measured velocity (positions
    ``p + t v``, computed here), not only from the network's prediction. The state is the HIL start of the test
    above (the defender slower than predicted): checked against the network's prediction only
    (``lmpg_guard.prediction: network``) the plan passes 0.32 m from that defender, inside R3."""
    from dataclasses import replace

    from planners.lmpg.planner import LMPGPlanner, model_path
    from planners.plan import Observation, PlayerState
    from tools.lmpg_ablation import network_prediction

    track, rules, config = load_track("lemniscate"), load_rules("high"), network_prediction(load_planner_config())
    players = (PlayerState(np.array([-0.973, -1.06, 1.453]), np.array([-1.495, -0.757, -0.034]),
                           np.array([-4.036, -0.922, 0.242]), -1.171),
               PlayerState(np.array([-1.708, -1.418, 1.48]), np.array([-1.248, 0.007, -0.052]),
                           np.array([-2.555, 0.925, 0.191]), -0.327))
    obs = Observation(0.52, 0, players, 0)
    assert not config.lmpg_guard.check_constant_velocity_defender
    on = replace(config, lmpg_guard=replace(config.lmpg_guard, check_constant_velocity_defender=True))
    default = LMPGPlanner(track, rules, config, model_path("lmpg_lemniscate"), timed=False)
    checked = LMPGPlanner(track, rules, on, model_path("lmpg_lemniscate"), timed=False)
    g = checked._guard_stages
    flying_on = players[1].p + checked.model.dt * np.arange(1, g + 1)[:, None] * players[1].v

    def gaps(plan):
        return (float(np.min(np.linalg.norm(plan.states[1:1 + g, 0:3] - flying_on, axis=1))),
                float(np.min(np.linalg.norm(plan.states[1:1 + g, 0:3] - plan.opponent[1:1 + g, 0:3], axis=1))))

    plan = default.plan(obs)
    assert gaps(plan)[0] < rules.collision_radius_m < checked.guard_distance <= gaps(plan)[1]
    plan = checked.plan(obs)
    assert plan.status.value == "ok" and plan.extras["guarded"]
    assert min(gaps(plan)) >= checked.guard_distance


def test_distillation_labels_are_the_guards_sqp_plans_and_the_fit_moves_the_student_to_them(tmp_path):
    """tools/lmpg_distill: each label is the teacher's SQP repair of that seat's plan (what ``lmpg`` with its guard
    repairing every plan flies from that seat), on the seat's own planner-model state, and a plan the default guard
    accepts as it is; and a short fit brings the student's strategy closer to the labels than the teacher's."""
    import hashlib
    from dataclasses import replace

    from planners.lmpg.planner import LMPGPlanner, model_path
    from planners.plan import Observation, PlayerState
    from tools.lmpg_distill import REPAIR_EVERY_STEP_MPS, describe_checkpoint, fit_student, teacher_labels

    track, rules, config = load_track("lemniscate"), load_rules("high"), load_planner_config()
    # the tool's teacher repairs by its SQP, the projection off
    config = replace(config, lmpg_guard=replace(config.lmpg_guard, projection_iterations=0))
    teacher = model_path("lmpg_lemniscate")
    rng = np.random.default_rng(5)
    n, s = 4, np.array([1.0, 3.0, 6.5, 9.0])
    gap = np.array([0.6, 0.9, 1.2, 0.5])
    p = np.stack([[track.position(a), track.position(a + g)] for a, g in zip(s, gap, strict=True)])
    v = np.stack([[1.8 * track.tangent(a), 1.6 * track.tangent(a + g)] for a, g in zip(s, gap, strict=True)])
    states = {"t": np.arange(n) * 0.05, "p": p, "v": v, "a": rng.normal(scale=2.0, size=(n, 2, 3)),
              "progress": np.stack([s, s + gap], axis=1), "attacker": np.array([0, 1, 0, 1])}
    x, y, ok = teacher_labels(teacher, "lemniscate", states, workers=1)
    assert ok.all()
    every = replace(config, lmpg_guard=replace(config.lmpg_guard, margin_mps=REPAIR_EVERY_STEP_MPS))
    direct = LMPGPlanner(track, rules, every, teacher, timed=False)
    bare = LMPGPlanner(track, rules, config, teacher, guard=False, timed=False)
    guarded = LMPGPlanner(track, rules, config, teacher, timed=False)
    model = config.point_mass()

    def observation(b, ego):
        players = tuple(PlayerState(p[b, i], v[b, i], states["a"][b, i], float(states["progress"][b, i]))
                        for i in range(2))
        return Observation(float(states["t"][b]), ego, players, int(states["attacker"][b]))

    before = after = 0.0
    for b in range(n):
        for ego in range(2):
            direct.reset()
            obs = observation(b, ego)
            plan = direct.plan(obs)
            assert plan.extras["repair"] == "sqp"
            assert np.array_equal(y[b, ego], plan.inputs)
            assert np.allclose(x[b, ego], direct._state(obs.players[ego])[0])
            other = x[b, 1 - ego]
            att = bool(states["attacker"][b] == ego)
            # a plan the default guard would fly as it is (R6 less its margin, R3 from the predicted defender)
            defenders = guarded._defenders(obs, other, guarded.predict(other, x[b, ego], not att))
            assert guarded._unsafe(obs, model.rollout(x[b, ego], y[b, ego]), defenders) == "", (b, ego)
            before += float(np.sum((bare.strategy(0, x[b, ego], other, att) - y[b, ego]) ** 2))
    # labels as flown: the default guard's plan, its policy's where it accepts it
    x2, y2, ok2 = teacher_labels(teacher, "lemniscate", states, workers=1, margin_mps=None)
    assert ok2.all() and np.array_equal(x2, x)
    for b in range(n):
        for ego in range(2):
            guarded.reset()
            assert np.array_equal(y2[b, ego], guarded.plan(observation(b, ego)).inputs)
    # ... with the repairs planned further from the defender: the guarded planner of that margin, and other plans
    # than the default's where the attacker (player 0, 2.6 m/s) closes on a slow defender (1.0 m/s) 0.6 m ahead
    wide = LMPGPlanner(track, rules, replace(config, margins=replace(config.margins, collision_m=0.3)), teacher,
                       timed=False)
    v[0] = [2.6 * track.tangent(s[0]), 1.0 * track.tangent(s[0] + gap[0])]
    _, y3, ok3 = teacher_labels(teacher, "lemniscate", states, workers=1, margin_mps=None, collision_margin_m=0.3)
    _, y4, _ = teacher_labels(teacher, "lemniscate", states, workers=1, margin_mps=None)
    assert ok3.all() and not np.array_equal(y3[0, 0], y4[0, 0])
    for b in range(n):
        for ego in range(2):
            wide.reset()
            assert np.array_equal(y3[b, ego], wide.plan(observation(b, ego)).inputs)
    v[0] = [1.8 * track.tangent(s[0]), 1.6 * track.tangent(s[0] + gap[0])]
    # both seats of every state, as the tool fits them
    xx, yy = np.concatenate([x, x[:, ::-1]]), np.concatenate([y, y[:, ::-1]])
    aa = np.concatenate([states["attacker"], 1 - states["attacker"]])
    history = fit_student(teacher, ["lemniscate"], [xx], [yy], [aa], tmp_path, passes=30, seed=0, log=lambda _: None,
                          distillation={"teacher": str(teacher), "labels": "as_flown"})
    assert history[-1] < history[0]
    meta = torch.load(tmp_path / "checkpoint.pt", map_location="cpu", weights_only=False)["distillation"]
    digest = hashlib.sha256(teacher.read_bytes()).hexdigest()[:12]
    assert describe_checkpoint(teacher) == f"planners/lmpg/models/lmpg_lemniscate.pt (sha256 {digest})"
    assert meta == {"teacher": str(teacher), "labels": "as_flown", "passes": 30, "states": 2 * n,
                    "fit_loss": [history[0], history[-1]]}
    student = LMPGPlanner(track, rules, config, tmp_path / "checkpoint.pt", guard=False, timed=False)
    for b in range(n):
        for ego in range(2):
            att = bool(states["attacker"][b] == ego)
            after += float(np.sum((student.strategy(0, x[b, ego], x[b, 1 - ego], att) - y[b, ego]) ** 2))
    assert after < 0.5 * before, (before, after)


def test_a_network_observing_the_opponents_acceleration_is_trained_saved_and_flown_with_it(tmp_path):
    """``network.observation.opponent_acceleration``: a checkpoint of such settings keeps the option, and the planner
    it loads into plans differently when only the opponent's acceleration changes (the shipped model does not see
    it, so its plan stays the same)."""
    import yaml

    from configs import CONFIG_DIR
    from groundstation.train import Trainer, TrainSetup
    from planners.lmpg.planner import LMPGPlanner, load_networks, model_path

    settings = yaml.safe_load((CONFIG_DIR / "lmpg.yaml").read_text())
    settings["network"]["observation"]["opponent_acceleration"] = True
    path = tmp_path / "lmpg_acc.yaml"
    path.write_text(yaml.safe_dump(settings))
    trainer = Trainer(TrainSetup(("lemniscate",), "high", 0, str(tmp_path), epochs=0, eval_every=0, quiet=True,
                                 config=str(path)))
    trainer._save(tmp_path / "checkpoint.pt")
    nets, _ = load_networks(tmp_path / "checkpoint.pt", trainer.game.model.horizon)
    assert nets[0].observation.opponent_acceleration
    assert nets[0].observation.size == ObservationSpec(8, 0.75, True).size + 3
    track, rules, config = load_track("lemniscate"), load_rules("high"), load_planner_config()
    ego, opp = _random_states(np.random.default_rng(2), track)
    pushed = opp.copy()
    pushed[6:9] += np.array([3.0, -2.0, 1.0])
    sees = LMPGPlanner(track, rules, config, tmp_path / "checkpoint.pt", guard=False, timed=False)
    blind = LMPGPlanner(track, rules, config, model_path("lmpg_lemniscate"), guard=False, timed=False)
    assert not np.allclose(sees.reference(0, ego, opp, True), sees.reference(0, ego, pushed, True))
    np.testing.assert_array_equal(blind.reference(0, ego, opp, True), blind.reference(0, ego, pushed, True))
