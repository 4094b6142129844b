"""``groundstation train``: LMPG's training, paper Algorithm 1.

Each epoch: (1) data aggregation — closed-loop rollouts of the current policies in the fast world from random
game states, each player each step either keeping its previous strategy (Bernoulli delay: the plan, timed, runs
on one step) or planning anew with Gaussian input noise, the limits relaxed by epsilon; every visited game state
is stored; (2) simultaneous gradient play — shuffled minibatches of the stored states, each network descending
its own cost (``planners.lmpg.game``). Metrics per epoch go to ``metrics.csv`` and TensorBoard, a checkpoint
with the full configuration to ``checkpoint.pt`` (atomically), and every ``eval_every`` epochs a few races
against ``mpc_cvel`` are run (and on the final checkpoint, the warm start's alone too). Deterministic for a
given seed on one thread.
"""

from __future__ import annotations

import csv
import io
import json
import os
import platform
import sys
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np
import torch

from groundstation.outputs import atomic_path, write_json_atomic
from groundstation.referee import Referee
from planners.config import ConfigError, to_mapping
from planners.dynamics import NX
from planners.lmpg.encoding import encode
from planners.lmpg.game import LMPGGame
from planners.lmpg.policy import NumpyMLP
from planners.lmpg.qp_layer import ChannelProjector
from planners.lmpg.settings import LMPGSettings, load_lmpg_settings
from planners.plan import Plan, PlanStatus, initial_state
from planners.planner_config import PlannerConfig, load_planner_config
from planners.rules import load_rules
from planners.track import Track, load_track
from sim_hil.fast_world import FastWorld
from sim_hil.world_config import load_world_config


@dataclass(frozen=True)
class TrainSetup:
    tracks: tuple[str, ...]
    speed: str = "high"
    seed: int = 0
    out: str = "runs/train"
    resume: str | None = None
    epochs: int | None = None
    episodes: int | None = None
    learning_rate: float | None = None
    eval_every: int | None = None
    quiet: bool = False
    config: str | None = None     # LMPG settings file (default configs/lmpg.yaml)
    time_limit_min: float | None = None  # stop after the epoch that reaches this wall time


# ----------------------------------------------------------------------------- data aggregation
def sample_game_state(track: Track, game: LMPGGame, settings, rng: np.random.Generator):
    """Random game state (2, 11) and the attacker's index (Alg. 1 line 6): the defender ahead by a random gap."""
    st = settings.start
    s_att = rng.uniform(0.0, track.length)
    far = rng.uniform() < st.far_fraction
    s_def = s_att + rng.uniform(st.gap_max_m, max(st.gap_max_m, 0.5 * track.length)) if far else \
        s_att + rng.uniform(st.gap_min_m, st.gap_max_m)
    attacker = int(rng.integers(2))
    states = np.zeros((2, NX))
    for i, s in ((attacker, s_att), (1 - attacker, s_def)):
        t = track.tangent(s)
        side = np.cross([0.0, 0.0, 1.0], t)
        side /= max(np.linalg.norm(side), 1e-9)
        offset = rng.uniform(-st.lateral_m, st.lateral_m, size=2)
        limit = game.config.planned_speed(game.rules, i == attacker)  # the speed the planners aim for
        speed = limit * rng.uniform(st.speed_min_fraction, st.speed_max_fraction)
        states[i, 0:3] = track.position(s) + offset[0] * side + np.array([0.0, 0.0, offset[1]])
        states[i, 3:6] = speed * t
        states[i, 9] = s
        states[i, 10] = min(speed, game.limits.v_theta_max)
        if st.accel_std_mps2 > 0:
            lim = game.limits
            a = rng.normal(scale=st.accel_std_mps2, size=3)
            states[i, 6:9] = np.clip(a, [-lim.accel_xy_max, -lim.accel_xy_max, lim.accel_z_min],
                                     [lim.accel_xy_max, lim.accel_xy_max, lim.accel_z_max])
    return states, attacker


class RolloutPolicy:
    """The current networks on the inference path (numpy MLP, exact projection), limits relaxed by epsilon."""

    def __init__(self, game: LMPGGame, relax: float):
        self.game = game
        self.mlps = [NumpyMLP(net) for net in game.nets]
        self.projectors = [ChannelProjector(game.limits, game.model.dt, game.model.horizon) for _ in range(2)]
        self.relax = relax

    def __call__(self, track: Track, i: int, states: np.ndarray, attacker: int) -> np.ndarray | None:
        obs = encode(track, states[i][None], states[1 - i][None], np.array([attacker == i]), self.game.observation)[0]
        return self.projectors[i](self.mlps[i](obs), states[i], self.relax)


def rollout(track: Track, game: LMPGGame, policy: RolloutPolicy, world_cfg, rng: np.random.Generator,
            settings) -> list[tuple[np.ndarray, int]]:
    """One closed-loop episode in the fast world; the game states it visits (one per planning step)."""
    model, limits = game.model, game.limits
    states, attacker = sample_game_state(track, game, settings, rng)
    world = FastWorld(world_cfg, limits, states[:, 0:9], rng, input_noise_std=0.0)
    # The referee tracks progress and roles; any violation (R3-R6) ends the episode, as it ends a race: the
    # states after it are outside anything a race reaches, and their penalties would swamp the rest.
    race_rules = replace(game.rules, laps=100, max_race_time_s=1e9)
    referee = Referee(track, race_rules, attacker, 2, states[:, 9])
    period = game.config.model.replan_period_s
    steps_per_plan = max(1, round(period / world.dt))
    noise_std = settings.noise_fraction * limits.input_bounds()[1]
    plans: list[Plan | None] = [None, None]
    visited = []
    for _ in range(round(settings.episode_s / period)):
        referee.update(world.t, world.positions, world.velocities)
        if referee.finished:
            break
        game_state = np.stack([
            initial_state(_player(world, referee, i), track.tangent(referee.progress[i]), limits.v_theta_max)
            for i in range(2)])
        visited.append((game_state, referee.attacker))
        for i in range(2):
            delayed = plans[i] is not None and rng.uniform() < settings.delay_probability
            if delayed and world.t < plans[i].t_end:
                continue  # the previous strategy, advanced one step (the plan is timed)
            us = policy(track, i, game_state, referee.attacker)
            if us is None:
                continue
            us = us + rng.normal(size=us.shape) * noise_std
            plans[i] = Plan(world.t, model.dt, model.rollout(game_state[i], us), us, PlanStatus.OK)
            world.submit(i, plans[i], world.t)
        for _ in range(steps_per_plan):
            world.step()
    return visited


def _player(world: FastWorld, referee: Referee, i: int):
    from planners.plan import PlayerState

    return PlayerState(world.positions[i].copy(), world.velocities[i].copy(), world.accelerations[i].copy(),
                       float(referee.progress[i]))


# ----------------------------------------------------------------------------- training
class Trainer:
    def __init__(self, setup: TrainSetup, settings: LMPGSettings | None = None,
                 planner_config: PlannerConfig | None = None):
        torch.set_num_threads(1)
        self.setup = setup
        base = settings or load_lmpg_settings(setup.config)
        tr = base.training
        tr = replace(tr, epochs=tr.epochs if setup.epochs is None else setup.epochs,
                     episodes_per_epoch=setup.episodes or tr.episodes_per_epoch,
                     learning_rate=setup.learning_rate or tr.learning_rate,
                     eval_every=tr.eval_every if setup.eval_every is None else setup.eval_every)
        self.settings = replace(base, training=tr)
        base_config = planner_config or load_planner_config()
        # the game's J^i plans further below the speed limit than the exact solvers do (settings.py)
        self.config = replace(base_config, margins=replace(base_config.margins, speed_mps=tr.speed_margin_mps))
        self.rules = load_rules(setup.speed)
        self.tracks = [load_track(name) for name in setup.tracks]
        self.world_cfg = load_world_config()
        shape = self.settings.network.shape()
        self.game = LMPGGame(self.tracks, self.rules, self.config, shape, setup.seed)
        self.optimizers = [torch.optim.Adam(self.game.parameters(i), lr=tr.learning_rate) for i in range(2)]
        self.rng = np.random.default_rng(setup.seed)
        self.epoch = 0
        self.steps = 0  # gradient steps so far
        self.wall_s = 0.0  # time in rollouts and updates so far, s (over resumes)
        self.history: list[dict] = []
        self.warm_start_log: dict | None = None  # what the equilibrium warm start did (None: not run)
        self.out = Path(setup.out)
        self.out.mkdir(parents=True, exist_ok=True)
        val_rng = np.random.default_rng(10_000 + setup.seed)  # fixed, independent of training's draws
        self.validation = [[sample_game_state(track, self.game, tr, val_rng) for _ in range(tr.validation_states)]
                           for track in self.tracks]
        if setup.resume:
            self._load(Path(setup.resume))

    # ------------------------------------------------------------------ warm start
    def warm_start(self, log=print) -> dict:
        """Fit both networks to MPG's equilibria (``groundstation.warm_start``): first on random game states, then,
        for ``dagger_rounds``, also on the states the fitted policy's own rollouts visit (DAgger: a fit is only
        good where its data was, and a closed loop drifts from there)."""
        from groundstation.warm_start import LABEL_FILE, equilibrium_labels, fit, save_labels

        ws, tr = self.settings.training.warm_start, self.settings.training
        started = time.perf_counter()
        path = self.out / LABEL_FILE
        cached = dict(np.load(path)) if path.is_file() else {}
        rng = np.random.default_rng(20_000 + self.setup.seed)  # its own stream: Alg. 1's draws stay as they were
        data = [[np.zeros((0, 2, NX)), np.zeros(0, dtype=int), None] for _ in self.tracks]
        label_s, history = 0.0, []

        def label(tid: int, key: str, s: np.ndarray, a: np.ndarray) -> None:
            nonlocal label_s
            t0 = time.perf_counter()
            if key + "states" in cached and np.array_equal(cached[key + "states"], s):
                y, ok = cached[key + "targets"], cached[key + "ok"]
            else:
                y, ok, res = equilibrium_labels(self.tracks[tid], self.rules, self.config, s, a, ws.workers)
                log(f"warm start: {self.tracks[tid].name}: MPG labelled {ok.sum()}/{len(ok)} states in "
                    f"{time.perf_counter() - t0:.0f} s (median residual {np.nanmedian(res):.2g})")
                cached.update({key + "states": s, key + "targets": y, key + "ok": ok, key + "residual": res})
                save_labels(path, cached)
            d = data[tid]
            d[0], d[1] = np.concatenate([d[0], s[ok]]), np.concatenate([d[1], a[ok]])
            d[2] = y[ok] if d[2] is None else np.concatenate([d[2], y[ok]])
            label_s += time.perf_counter() - t0

        for tid, track in enumerate(self.tracks):
            draws = [sample_game_state(track, self.game, tr, rng) for _ in range(ws.states_per_track)]
            label(tid, f"track{tid}_", np.stack([d[0] for d in draws]), np.array([d[1] for d in draws]))
        for r in range(ws.dagger_rounds + 1):
            history += fit(self.game, [d[0] for d in data], [d[1] for d in data], [d[2] for d in data], ws,
                           tr.batch_size, rng, None if self.setup.quiet else log)
            if r == ws.dagger_rounds:
                break
            policy = RolloutPolicy(self.game, 0.0)
            visited: list[list] = [[] for _ in self.tracks]
            for m in range(ws.dagger_episodes):
                tid = m % len(self.tracks)
                visited[tid] += rollout(self.tracks[tid], self.game, policy, self.world_cfg, rng, tr)
            for tid, v in enumerate(visited):
                if v:
                    label(tid, f"track{tid}_dagger{r + 1}_", np.stack([x[0] for x in v]), np.array([x[1] for x in v]))
        wall = time.perf_counter() - started
        self.wall_s += wall
        self.warm_start_log = {"states": int(sum(len(d[0]) for d in data)), "label_s": round(label_s, 1),
                               "fit_s": round(wall - label_s, 1), "fit_loss_first": history[0],
                               "fit_loss_last": history[-1], "dagger_rounds": ws.dagger_rounds}
        return self.warm_start_log

    # ------------------------------------------------------------------ one epoch
    def collect(self) -> list[list[tuple[np.ndarray, int]]]:
        tr = self.settings.training
        policy = RolloutPolicy(self.game, tr.relax_fraction)
        data: list[list] = [[] for _ in self.tracks]
        for m in range(tr.episodes_per_epoch):
            tid = m % len(self.tracks)
            data[tid] += rollout(self.tracks[tid], self.game, policy, self.world_cfg, self.rng, tr)
        for m in range(tr.start_states_per_epoch):
            tid = m % len(self.tracks)
            data[tid].append(sample_game_state(self.tracks[tid], self.game, tr, self.rng))
        return data

    def update(self, data) -> tuple[np.ndarray, int]:
        tr = self.settings.training
        batches = []
        for _ in range(tr.passes_per_epoch):
            for tid, states in enumerate(data):
                order = self.rng.permutation(len(states))
                for a in range(0, len(order), tr.batch_size):
                    batches.append((tid, order[a:a + tr.batch_size]))
        self.rng.shuffle(batches)
        costs, steps = [], 0
        for tid, idx in batches:
            if len(idx) < 2:
                continue
            states = np.stack([data[tid][j][0] for j in idx])
            attacker = np.array([data[tid][j][1] for j in idx])
            us, residual = self.game.strategies(tid, states, attacker, with_residual=True)
            losses = self.game.losses(tid, states, attacker, us)
            for opt in self.optimizers:
                opt.zero_grad()
            # each network receives the gradient of its own J^i only (Eq. 8); see game.py for the residual
            weighted = losses
            if tr.loss_scale > 0:  # a state whose cost exceeds loss_scale counts as if it were loss_scale
                weighted = losses / torch.clamp(losses.detach().abs() / tr.loss_scale, min=1.0)
            (weighted + tr.projection_weight * residual).mean(0).sum().backward()
            lr = tr.learning_rate * min(1.0, (self.steps + 1) / max(tr.warmup_steps, 1))
            if tr.lr_half_life_steps:
                lr *= 0.5 ** (max(0, self.steps - tr.warmup_steps) / tr.lr_half_life_steps)
            for i, opt in enumerate(self.optimizers):
                torch.nn.utils.clip_grad_norm_(self.game.parameters(i), tr.max_grad_norm)
                for group in opt.param_groups:
                    group["lr"] = lr
                opt.step()
            self.steps += 1
            costs.append(losses.detach().mean(0).numpy())
            steps += 1
        return (np.mean(costs, axis=0) if costs else np.full(2, np.nan)), steps

    def validate(self) -> np.ndarray:
        """Mean J^0, J^1 on the fixed validation states."""
        out = []
        with torch.no_grad():
            for tid, val in enumerate(self.validation):
                states = np.stack([s for s, _ in val])
                attacker = np.array([a for _, a in val])
                out.append(self.game.losses(tid, states, attacker, self.game.strategies(tid, states, attacker))
                           .mean(0).numpy())
        return np.mean(out, axis=0)

    def evaluate(self) -> dict:
        """Races against mpc_cvel from the current checkpoint (async, the paper's harder setting)."""
        from groundstation.race import RaceSetup, run_race
        from planners.lmpg.planner import LMPGPlanner
        from planners.registry import register
        from sim_hil.execution import ExecutionMode

        checkpoint = self.out / "checkpoint.pt"
        register("lmpg_training", lambda ctx: LMPGPlanner(ctx.track, ctx.rules, ctx.config, checkpoint,
                                                           "lmpg_training"))
        tr = self.settings.training
        wins = 0
        for k in range(tr.eval_races):  # a start per pair of races, both role assignments (as a tournament)
            track = self.tracks[(k // 2) % len(self.tracks)].source
            res = run_race(RaceSetup(("lmpg_training", "mpc_cvel"), track, self.setup.speed, ExecutionMode("async"),
                                     seed=1000 + k // 2, swap=bool(k % 2), laps=tr.eval_laps)).result
            wins += res.winner == 0
        return {"eval_races": tr.eval_races, "eval_wins_vs_mpc_cvel": wins}

    def run(self) -> list[dict]:
        from tqdm import tqdm

        tr = self.settings.training
        writer = _tensorboard(self.out)
        if self.epoch == 0 and self.warm_start_log is None and tr.warm_start.states_per_track > 0:
            self.warm_start()
            val = self.validate()
            self.warm_start_log.update(val_cost_0=float(val[0]), val_cost_1=float(val[1]))
            self._save(self.out / "checkpoint.pt")
        start_epoch = self.epoch
        bar = tqdm(range(start_epoch, tr.epochs), desc="epochs", disable=self.setup.quiet, initial=start_epoch,
                   total=tr.epochs)
        started = time.perf_counter()
        for _ in bar:
            if self.setup.time_limit_min is not None and time.perf_counter() - started > 60 * self.setup.time_limit_min:
                break
            t0 = time.perf_counter()
            data = self.collect()
            t1 = time.perf_counter()
            train_cost, steps = self.update(data)
            t2 = time.perf_counter()
            self.epoch += 1
            self.wall_s += time.perf_counter() - t0
            val = self.validate()
            row = {"epoch": self.epoch, "states": sum(len(d) for d in data), "steps": steps,
                   "train_cost_0": float(train_cost[0]), "train_cost_1": float(train_cost[1]),
                   "val_cost_0": float(val[0]), "val_cost_1": float(val[1]),
                   "collect_s": round(t1 - t0, 3), "update_s": round(t2 - t1, 3),
                   "steps_per_s": round(steps / max(t2 - t1, 1e-9), 3)}
            self._save(self.out / "checkpoint.pt")
            if tr.eval_every and self.epoch % tr.eval_every == 0 and tr.eval_races:
                row.update(self.evaluate())
            self.history.append(row)
            self._write_metrics()
            if writer is not None:
                for key, value in row.items():
                    if key != "epoch":
                        writer.add_scalar(key, value, self.epoch)
                writer.flush()
            bar.set_postfix(val0=f"{val[0]:.1f}", val1=f"{val[1]:.1f}", steps_s=row["steps_per_s"])
        if writer is not None:
            writer.close()
        if tr.eval_every and tr.eval_races and (not self.history or "eval_races" not in self.history[-1]):
            # the final checkpoint is always evaluated, the warm start alone (the shipped recipe) too
            if not self.history:
                val = self.validate()
                self.history.append({"epoch": self.epoch, "val_cost_0": float(val[0]), "val_cost_1": float(val[1])})
                self._save(self.out / "checkpoint.pt")
            self.history[-1].update(self.evaluate())
            self._write_metrics()
            self._save(self.out / "checkpoint.pt")  # its history holds the evaluation
        return self.history

    # ------------------------------------------------------------------ files
    def checkpoint_dict(self) -> dict:
        return {
            "format": 1,
            "networks": [net.state_dict() for net in self.game.nets],
            "optimizers": [opt.state_dict() for opt in self.optimizers],
            "network": to_mapping(self.settings.network),
            "horizon": self.game.model.horizon,
            "epoch": self.epoch,
            "steps": self.steps,
            "wall_time_s": self.wall_s,
            "rng": self.rng.bit_generator.state,
            "setup": asdict(self.setup),
            "lmpg_settings": to_mapping(self.settings),
            "planner_config": to_mapping(self.config),
            "tracks": [t.name for t in self.tracks],
            "speed": self.setup.speed,
            "history": self.history,
            "warm_start": self.warm_start_log,
            "machine": f"{platform.node()} ({platform.processor() or platform.machine()}, {os.cpu_count()} cores)",
        }

    def _save(self, path: Path, extra: dict | None = None) -> None:
        """The checkpoint, written atomically; ``extra``: more metadata keys (e.g. a distillation's)."""
        buffer = io.BytesIO()
        torch.save({**self.checkpoint_dict(), **(extra or {})}, buffer)
        with atomic_path(path) as tmp:
            tmp.write_bytes(buffer.getvalue())

    def _load(self, path: Path) -> None:
        data = torch.load(path, map_location="cpu", weights_only=False)
        for net, state in zip(self.game.nets, data["networks"], strict=True):
            net.load_state_dict(state)
        for opt, state in zip(self.optimizers, data["optimizers"], strict=True):
            opt.load_state_dict(state)
        self.epoch = int(data["epoch"])
        self.steps = int(data.get("steps", 0))
        self.wall_s = float(data.get("wall_time_s", 0.0))
        self.rng.bit_generator.state = data["rng"]
        self.history = list(data.get("history", []))
        self.warm_start_log = data.get("warm_start")

    def _write_metrics(self) -> None:
        keys = sorted({k for row in self.history for k in row}, key=lambda k: (k != "epoch", k))
        with atomic_path(self.out / "metrics.csv") as tmp, open(tmp, "w", newline="") as fh:
            writer = csv.DictWriter(fh, fieldnames=keys)
            writer.writeheader()
            writer.writerows(self.history)
        write_json_atomic(self.out / "metrics.json", self.history)


def _tensorboard(folder: Path):
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError:  # tensorboard is in the "train" extra; CSV is always written
        return None
    return SummaryWriter(log_dir=str(folder / "tensorboard"))


def main_train(args) -> int:
    setup = TrainSetup(tuple(args.tracks), args.speed, args.seed, args.out, args.resume, args.epochs, args.episodes,
                       args.lr, args.eval_every, args.quiet, args.config, args.time_limit_min)
    try:
        trainer = Trainer(setup)
    except ConfigError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except (KeyError, FileNotFoundError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    started = time.perf_counter()
    history = trainer.run()
    wall = time.perf_counter() - started
    last = history[-1] if history else {}
    print(json.dumps({"epochs": trainer.epoch, "wall_time_s": round(wall, 1), **last}, indent=1))
    print(f"checkpoint: {trainer.out / 'checkpoint.pt'}; metrics: {trainer.out / 'metrics.csv'}")
    return 0
