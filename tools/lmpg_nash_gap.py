"""How far a learned game policy is from a Nash equilibrium of its own game: each player's best-response gain.

For game states drawn as training draws its validation states (``groundstation.train.sample_game_state``, a fixed
seed), both networks give their strategies (MLP and QP layer, as in training). For each player ``i`` the MPC's SQP
then answers the other's strategy (``planners.mpc.SinglePlayerProblem``: the same cost ``J^i``, the other's
trajectory as data, warm-started from ``i``'s own strategy, cold-start iterations, no time budget), and

    gap_i = J^i(U^i, U^-i) - min(J^i(U^i, U^-i), J^i(BR^i, U^-i))

both evaluated by the training's loss (``LMPGGame.losses``). A gap of 0 means no better answer was found near the
policy's own strategy: a local Nash equilibrium has 0 for both players; the SQP is local, so the gaps are lower
bounds of the policy's exploitability. Unlike win rates against one opponent, this does not depend on how a race
unfolds (docs/results.md: target 1 is a knife edge of the prediction).

    python -m tools.lmpg_nash_gap                                  # the shipped lmpg_lemniscate
    python -m tools.lmpg_nash_gap --models lmpg_lemniscate runs/train/checkpoint.pt --states 128 --out F.json
"""

from __future__ import annotations

import argparse
import os
import sys
from dataclasses import replace
from pathlib import Path

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import numpy as np  # noqa: E402
import torch  # noqa: E402

from groundstation.outputs import write_json_atomic  # noqa: E402
from groundstation.train import sample_game_state  # noqa: E402
from planners.lmpg.game import LMPGGame  # noqa: E402
from planners.lmpg.planner import load_networks, model_path  # noqa: E402
from planners.lmpg.settings import load_lmpg_settings  # noqa: E402
from planners.mpc import SinglePlayerProblem  # noqa: E402
from planners.planner_config import PlannerConfig, load_planner_config  # noqa: E402
from planners.rules import load_rules  # noqa: E402
from planners.track import load_track  # noqa: E402


def game_of(checkpoint: Path, track: str, speed: str, config: PlannerConfig | None = None) -> LMPGGame:
    """The game a checkpoint's two networks play on ``track``: its networks, and the planner settings with the
    speed margin it was trained with (as the guard's repair uses)."""
    base = config or load_planner_config()
    nets, meta = load_networks(checkpoint, base.model.horizon)
    margin = (meta.get("planner_config") or {}).get("margins", {}).get("speed_mps")
    if margin is not None:
        base = replace(base, margins=replace(base.margins, speed_mps=float(margin)))
    shape = load_lmpg_settings().network.shape()
    game = LMPGGame([load_track(track)], load_rules(speed), base, replace(shape, observation=nets[0].observation),
                    seed=0)
    game.nets = nets
    return game


def nash_gaps(game: LMPGGame, states: np.ndarray, attacker: np.ndarray, strategies: np.ndarray | None = None
              ) -> dict:
    """Per state and player (B, 2): ``J`` of the policy's strategies (or of the given ``strategies`` (B, 2, K, 4)),
    ``J`` of the best response, the gap, and whether the SQP's answer was no better (``no_gain``)."""
    torch.set_num_threads(1)
    with torch.no_grad():
        us = game.strategies(0, states, attacker) if strategies is None else torch.as_tensor(strategies)
        j_policy = game.losses(0, states, attacker, us).numpy()
        xs = [game.batch_costs[0].states(states[:, i], us[:, i]).numpy() for i in range(2)]
    config = game.config
    cold = replace(config.sqp, max_iterations=config.sqp.max_iterations_cold)
    problem = SinglePlayerProblem(game.tracks[0], game.rules, replace(config, sqp=cold), timed=False)
    j_best = np.empty_like(j_policy)
    for i in range(2):
        answers = us.clone()
        for b in range(len(states)):
            other = xs[1 - i][b]
            role = bool(attacker[b] == i)
            result = problem.solve(0.0, states[b, i], other[:, 0:3], attacker=role, collision=role,
                                   v_theta_opp=other[:, 10], us_guess=us[b, i].numpy().astype(float))
            if result.status.has_new_plan:
                answers[b, i] = torch.as_tensor(result.us, dtype=answers.dtype)
        with torch.no_grad():
            j_best[:, i] = game.losses(0, states, attacker, answers)[:, i].numpy()
    best = np.minimum(j_policy, j_best)
    return {"j_policy": j_policy, "j_best": best, "gap": j_policy - best, "no_gain": j_best >= j_policy}


def validation_states(game: LMPGGame, count: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """``count`` game states (B, 2, 11) and attacker indices (B,) drawn as training's validation states."""
    settings = load_lmpg_settings().training
    rng = np.random.default_rng(seed)
    draws = [sample_game_state(game.tracks[0], game, settings, rng) for _ in range(count)]
    return np.stack([s for s, _ in draws]), np.array([a for _, a in draws])


def summarise(name: str, attacker: np.ndarray, gaps: dict) -> list[dict]:
    """One row per role: the policy's mean J, the gap's p50 / p90 / mean, and the share of states with a gain."""
    rows = []
    for role, label in ((True, "attacker"), (False, "defender")):
        sel = [(b, i) for b in range(len(attacker)) for i in range(2) if (attacker[b] == i) == role]
        g = np.array([gaps["gap"][b, i] for b, i in sel])
        j = np.array([gaps["j_policy"][b, i] for b, i in sel])
        rows.append({"model": name, "role": label, "n": len(sel), "j_policy_mean": round(float(j.mean()), 4),
                     "gap_p50": round(float(np.percentile(g, 50)), 4), "gap_p90": round(float(np.percentile(g, 90)), 4),
                     "gap_mean": round(float(g.mean()), 4),
                     "gain_share": round(float(np.mean([not gaps["no_gain"][b, i] for b, i in sel])), 3)})
    return rows


def _checkpoint(name: str) -> Path:
    path = Path(name)
    return path if path.suffix == ".pt" or path.is_file() else model_path(name)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--models", nargs="+", default=["lmpg_lemniscate"],
                        help="shipped model names (planners/lmpg/models) or checkpoint files")
    parser.add_argument("--track", default="lemniscate")
    parser.add_argument("--speed", default="high")
    parser.add_argument("--states", type=int, default=128, help="game states (both players answer in each)")
    parser.add_argument("--seed", type=int, default=10_000, help="the states' draw (training validates on 10000)")
    parser.add_argument("--with-mpg", action="store_true",
                        help="also MPG's equilibrium strategies of the same states (the reference: gaps ~0)")
    parser.add_argument("--out", help="write the rows as JSON here")
    args = parser.parse_args(argv)
    rows = []
    for name in args.models:
        game = game_of(_checkpoint(name), args.track, args.speed)
        states, attacker = validation_states(game, args.states, args.seed)
        print(f"{name}: best responses to {args.states} states ...", file=sys.stderr)
        rows += summarise(name, attacker, nash_gaps(game, states, attacker))
    if args.with_mpg:
        from groundstation.warm_start import equilibrium_labels

        print(f"mpg: equilibria of the same {args.states} states ...", file=sys.stderr)
        labels, solved, _ = equilibrium_labels(game.tracks[0], game.rules, game.config, states, attacker)
        keep = np.flatnonzero(solved)
        rows += summarise("mpg (equilibrium)", attacker[keep],
                          nash_gaps(game, states[keep], attacker[keep], labels[keep]))
    head = (f"{'model':30s} {'role':9s} {'n':>5s} {'J policy':>9s} {'gap p50':>8s} {'gap p90':>8s} {'gap mean':>9s} "
            f"{'gain share':>10s}")
    print(f"Best-response gain per player ({args.track}, {args.speed}; J as in training, lower is better)")
    print(head)
    print("-" * len(head))
    for r in rows:
        print(f"{r['model'][:30]:30s} {r['role']:9s} {r['n']:5d} {r['j_policy_mean']:9.3f} {r['gap_p50']:8.3f} "
              f"{r['gap_p90']:8.3f} {r['gap_mean']:9.3f} {r['gain_share']:10.3f}")
    if args.out:
        write_json_atomic(args.out, {"track": args.track, "speed": args.speed, "states": args.states,
                                     "seed": args.seed, "rows": rows})
        print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
