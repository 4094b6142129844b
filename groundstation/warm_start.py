"""Equilibrium warm start of LMPG's training (not in the paper): regress both networks on MPG's Nash equilibria.

Alg. 1 descends each player's cost ``J^i`` through the QP layer and a triple integrator: the inputs are jerks,
and the positions the cost sees are their third sums, so the problem is badly conditioned (its Hessian in the
inputs spans ~K^6) and first-order gradient play from a random network takes far longer than an hour on two
cores to leave the neighbourhood of "hover and creep" (measured: after 13 000 steps the policy's ``J^i`` was
~300 above the SQP's best response on validation states, and the drone crawled at 0.2 m/s in a race).

The warm start labels random game states (the rollouts' start distribution) with the game's local Nash
equilibrium — the very ``mpg`` planner, its MCP solved without a time budget, against the training's own
cost ``J^i`` — and fits each network to its player's equilibrium inputs by least squares in the inputs
(identity-conditioned). Alg. 1 then starts from a policy that already plays the game, and improves it on the
states its own rollouts visit. The labels are cached (``OUT/warm_start.npz``): a resumed run reuses them.
"""

from __future__ import annotations

import os
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np
import torch

from groundstation.outputs import atomic_path
from groundstation.processes import die_with_parent
from planners.dynamics import ACC, NU, VTHETA
from planners.plan import Observation, PlanStatus, PlayerState

LABEL_FILE = "warm_start.npz"


def inputs_of(states: np.ndarray, dt: float) -> np.ndarray:
    """Inputs (K, 4) of a planner-model trajectory (K + 1, 11): jerk and dv_theta are the differences of the
    acceleration and of v_theta (the model integrates them exactly over a zero-order hold)."""
    u = np.empty((states.shape[0] - 1, NU))
    u[:, 0:3] = np.diff(states[:, ACC], axis=0) / dt
    u[:, 3] = np.diff(states[:, VTHETA]) / dt
    return u


def _label_chunk(args) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    track_source, rules, config, states, attacker = args
    from planners.mpg import MPGPlanner
    from planners.track import load_track

    track = load_track(track_source)
    planner = MPGPlanner(track, rules, config, timed=False)
    n, k = len(states), config.model.horizon
    targets = np.zeros((n, 2, k, NU))
    ok = np.zeros(n, dtype=bool)
    residual = np.full(n, np.nan)
    for b in range(n):
        planner.reset()
        players = tuple(PlayerState(s[0:3].copy(), s[3:6].copy(), s[6:9].copy(), float(s[9])) for s in states[b])
        try:
            plan = planner.plan(Observation(0.0, 0, players, int(attacker[b])))
        except Exception:  # an unlabelled state is skipped, never fatal
            continue
        if plan.status in (PlanStatus.FAILED, PlanStatus.FALLBACK) or plan.opponent is None:
            continue
        targets[b, 0] = plan.inputs
        targets[b, 1] = inputs_of(plan.opponent, config.model.dt_s)
        ok[b] = np.all(np.isfinite(targets[b]))
        residual[b] = float(plan.extras.get("residual", np.nan))
    return targets, ok, residual


def equilibrium_labels(track, rules, config, states: np.ndarray, attacker: np.ndarray, workers: int = 1,
                       chunk: int = 64) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """MPG equilibrium inputs (B, 2, K, 4) of game states (B, 2, 11), which of them were solved (B,) and the MCP's
    natural residual (B,). Chunks run in ``workers`` processes; each state is solved from a cold start, so the
    labels do not depend on the split."""
    jobs = [(track.source, rules, config, states[a:a + chunk], attacker[a:a + chunk])
            for a in range(0, len(states), chunk)]
    if workers <= 1:
        parts = [_label_chunk(job) for job in jobs]
    else:
        with ProcessPoolExecutor(workers, initializer=die_with_parent, initargs=(os.getpid(),)) as pool:
            parts = list(pool.map(_label_chunk, jobs))
    return (np.concatenate([p[0] for p in parts]), np.concatenate([p[1] for p in parts]),
            np.concatenate([p[2] for p in parts]))


def save_labels(path: Path, data: dict[str, np.ndarray]) -> None:
    with atomic_path(path) as tmp, open(tmp, "wb") as fh:
        np.savez(fh, **data)


def fit(game, states: list[np.ndarray], attacker: list[np.ndarray], targets: list[np.ndarray], settings,
        batch_size: int, rng: np.random.Generator, log=None) -> list[float]:
    """Least squares of each network's raw output to its player's equilibrium: the inputs scaled by their limits,
    and the trajectory they produce — positions and velocities (with ``v_theta``) scaled by
    ``settings.position_scale_m`` / ``velocity_scale_mps``. The states are linear in the inputs, so this stays a
    linear least-squares problem in the network's output; without them a jerk error of a few per cent of its
    limit integrates to ~0.5 m/s of speed over the horizon, and R6 is a hard limit. ``states[t]`` (B_t, 2, 11),
    ``targets[t]`` (B_t, 2, K, 4) per track ``t``. Returns the mean loss per pass."""
    from planners.dynamics import POS, VEL, VTHETA
    from planners.lmpg.encoding import encode

    passes, learning_rate = settings.passes, settings.learning_rate
    limit = game._limit
    w_p = 1.0 / settings.position_scale_m ** 2 if settings.position_scale_m > 0 else 0.0
    w_v = 1.0 / settings.velocity_scale_mps ** 2 if settings.velocity_scale_mps > 0 else 0.0

    def trajectory(t, i, x0, u):
        xs = game.batch_costs[t].states(x0, u)
        return xs[:, :, POS], torch.cat([xs[:, :, VEL], xs[:, :, VTHETA:VTHETA + 1]], dim=2)

    optimizers = [torch.optim.Adam(game.parameters(i), lr=learning_rate) for i in range(2)]
    obs = [[torch.as_tensor(encode(game.tracks[t], s[:, i], s[:, 1 - i], a == i, game.observation))
            for i in range(2)] for t, (s, a) in enumerate(zip(states, attacker, strict=True))]
    goal = [[torch.as_tensor(y[:, i]) for i in range(2)] for y in targets]
    with torch.no_grad():
        goal_xs = [[trajectory(t, i, s[:, i], goal[t][i]) for i in range(2)] for t, s in enumerate(states)]
    history = []
    for p in range(passes):
        batches = [(t, order[a:a + batch_size]) for t, y in enumerate(targets)
                   for order in [rng.permutation(len(y))] for a in range(0, len(y), batch_size)]
        rng.shuffle(batches)
        lr = learning_rate * 0.5 * (1.0 + np.cos(np.pi * p / max(passes, 1)))  # cosine decay to 0
        losses = []
        started = time.perf_counter()
        for t, idx in batches:
            idx_t = torch.as_tensor(idx)
            for i, opt in enumerate(optimizers):
                for group in opt.param_groups:
                    group["lr"] = lr
                opt.zero_grad()
                u = game.nets[i](obs[t][i][idx_t])
                loss = (((u - goal[t][i][idx_t]) / limit) ** 2).sum((1, 2))
                if w_p or w_v:
                    p, v = trajectory(t, i, states[t][idx, i], u)
                    p_goal, v_goal = goal_xs[t][i]
                    loss = loss + w_p * ((p - p_goal[idx_t]) ** 2).sum((1, 2)) \
                        + w_v * ((v - v_goal[idx_t]) ** 2).sum((1, 2))
                loss = loss.mean()
                loss.backward()
                opt.step()
                losses.append(float(loss.detach()))
        history.append(float(np.mean(losses)))
        if log is not None:
            log(f"warm start pass {p + 1}/{passes}: |du/limit|^2 {history[-1]:.3f} "
                f"({time.perf_counter() - started:.1f} s)")
    return history
