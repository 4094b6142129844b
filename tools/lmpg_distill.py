"""Distil ``lmpg``'s guarded planner into its own networks: an experiment on issue 4's targets 1 and 3
(docs/results.md, "Distilling the guard into the policy").

The shipped ``lmpg`` wins target 1 with plans that are, nine in ten, its guard's SQP repair (warm-started by the
policy, against the opponent predicted at constant acceleration), and so its latency is the SQP's. Here a student
network is fitted to that SQP's answers on the states races visit, in rounds of DAgger:

1. race the student (round 0: the teacher) against ``--opponent`` in the fast world, async mode, ``--seeds``
   starts from ``--seed`` on (roles swapped; other seeds than the targets' 0-19), and keep every player's state
   at each 50 ms planning step;
2. label each state from both seats with the teacher's guard repairing every plan (``lmpg_guard.margin_mps``
   5 m/s: every plan is "over" R6 less the margin, so the SQP answers every state; ``timed=False``, no wall-clock
   budget, so the labels do not depend on the machine's load; ``--labels as_flown``: the teacher's guard as
   configured, so its policy's plan wherever the guard accepts it; either way the guard repairs by its SQP, not
   by the projection, ``lmpg_guard.projection_iterations`` 0);
3. fit both networks of the student (starting from the previous round's) on all labels so far, each state from
   both seats (the planner flies network 0 from either), by the warm start's least squares in the inputs
   (``groundstation.warm_start.fit``).

``--model lmpg_gen`` distils the generalist the same way on the four ``train_*`` tracks (against ``mpc_sopt``,
target 2's opponent), and evaluates it on the paper's tracks, which it never saw. Each round writes
``OUT/round_<r>/checkpoint.pt``, ``states_<track>.npz`` and ``labels_<track>.npz``. ``--student-config F`` fits
fresh networks of the LMPG settings ``F`` in round 0 instead of the teacher's (another observation, say
``opponent_acceleration``). ``--eval-starts N`` then races
the last student (``lmpg@CHECKPOINT``) against the opponent, 2 N races a track, and prints the tournament's table.

``--hil-seeds N`` then races it on the emulator too (``groundstation race --world hil``, seeds 1..N on each
evaluation track, 2 laps, against ``--hil-opponent``, default ``mpc_sopt``: ``make race``'s pairing) and exits
with 3 if it broke a rule there: the fast world flies a
plan exactly, the emulated drone lags it, and a student that won its fast-world races has missed gates on the
emulator (docs/results.md, the lissajous student).

    python -m tools.lmpg_distill --out runs/distill --rounds 5 --eval-starts 20
    python -m tools.lmpg_distill --model lmpg_gen --out runs/distill_gen --rounds 3 --seeds 5 --eval-starts 5
    python -m tools.lmpg_distill --labels as_flown --out runs/distill_flown --rounds 5 --eval-starts 20 --hil-seeds 3
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import hashlib  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from concurrent.futures import ProcessPoolExecutor  # noqa: E402
from dataclasses import replace  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

from groundstation.processes import die_with_parent  # noqa: E402
from groundstation.warm_start import save_labels  # noqa: E402

#: the guard's margin (m/s) under R6 at which every plan counts as too fast: the teacher's SQP answers each state
REPAIR_EVERY_STEP_MPS = 5.0
_PLANNING_STRIDE = 5     # world steps (10 ms) per planning step of the fast world (50 ms)


def _race_states(job) -> tuple[dict, str]:
    model, checkpoint, opponent, track, seed, swap, laps = job
    import torch

    from groundstation.race import RaceSetup, run_race
    from sim_hil.execution import ExecutionMode

    torch.set_num_threads(1)
    out = run_race(RaceSetup((f"{model}@{checkpoint}", opponent), track, "high", ExecutionMode("async"), seed=seed,
                             swap=swap, laps=laps))
    log, k = out.log, slice(None, None, _PLANNING_STRIDE)
    r = out.result
    states = {"t": log.t[k], "p": log.p[k], "v": log.v[k], "a": log.a[k], "progress": log.progress[k],
              "attacker": log.attacker[k]}
    return states, (f"{track} seed {seed}{' swapped' if swap else ''}: winner {r.winner} ({r.reason}) after "
                    f"{r.duration:.1f} s")


def race_states(model: str, checkpoint: Path, opponent: str, tracks: list[str], seeds: range, laps: int,
                workers: int, log=print) -> list[dict[str, np.ndarray]]:
    """Per track, every player's state at each planning step of the races of ``model@checkpoint`` against
    ``opponent`` (``t`` (N,), ``p`` / ``v`` / ``a`` (N, 2, 3), ``progress`` (N, 2), ``attacker`` (N,)), one race per
    seed and role assignment."""
    jobs = [(model, checkpoint, opponent, track, s, swap, laps) for track in tracks for s in seeds
            for swap in (False, True)]
    if workers <= 1:
        results = [_race_states(j) for j in jobs]
    else:
        with ProcessPoolExecutor(workers, initializer=die_with_parent, initargs=(os.getpid(),)) as pool:
            results = list(pool.map(_race_states, jobs))
    for _, line in results:
        log(f"  race {line}")
    per = len(jobs) // len(tracks)
    return [{key: np.concatenate([r[0][key] for r in results[i * per:(i + 1) * per]]) for key in results[0][0]}
            for i in range(len(tracks))]


def _label_chunk(job) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    teacher, track_name, chunk, margin, collision_m = job
    import torch

    from planners.lmpg.planner import LMPGPlanner
    from planners.plan import Observation, PlanStatus, PlayerState
    from planners.planner_config import load_planner_config
    from planners.rules import load_rules
    from planners.track import load_track

    torch.set_num_threads(1)
    track, rules, config = load_track(track_name), load_rules("high"), load_planner_config()
    # the labels are the guard's SQP repairs (the recipe the shipped model was distilled with): its projection
    # stays next to the policy's own reference, and a student fitted to that would learn little it does not know
    config = replace(config, lmpg_guard=replace(config.lmpg_guard, projection_iterations=0))
    if margin is not None:
        config = replace(config, lmpg_guard=replace(config.lmpg_guard, margin_mps=margin))
    if collision_m is not None:
        config = replace(config, margins=replace(config.margins, collision_m=collision_m))
    planner = LMPGPlanner(track, rules, config, Path(teacher), "lmpg_teacher", timed=False)
    n, k = len(chunk["t"]), planner.model.horizon
    x, y, ok = np.zeros((n, 2, 11)), np.zeros((n, 2, k, 4)), np.ones(n, dtype=bool)
    for b in range(n):
        players = tuple(PlayerState(chunk["p"][b, i], chunk["v"][b, i], chunk["a"][b, i],
                                    float(chunk["progress"][b, i])) for i in range(2))
        for ego in range(2):
            planner.reset()
            plan = planner.plan(Observation(float(chunk["t"][b]), ego, players, int(chunk["attacker"][b])))
            x[b, ego] = planner._state(players[ego])[0]
            y[b, ego] = plan.inputs
            # every-step labels: a state the SQP did not solve is left out, never a policy plan in its place
            ok[b] &= plan.status is PlanStatus.OK and (margin is None or (plan.extras or {}).get("repair") == "sqp")
        ok[b] &= bool(np.isfinite(y[b]).all())
    return x, y, ok


def teacher_labels(teacher: Path, track: str, states: dict[str, np.ndarray], workers: int, chunk: int = 128,
                   margin_mps: float | None = REPAIR_EVERY_STEP_MPS,
                   collision_margin_m: float | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The teacher's plan of every state from both seats: planner-model states ``x`` (N, 2, 11), inputs ``y``
    (N, 2, K, 4) (seat ``i``'s plan when player ``i`` is the ego) and which states both seats solved (N,). With
    ``margin_mps`` the guard's margin (default: every plan repaired by the SQP); None: the configured guard, so the
    plan the teacher flies (its policy's where the guard accepts it). ``collision_margin_m``: the distance beyond
    R3's radius the teacher's repair plans with (``margins.collision_m``; default: the configured one, 0.15 m)."""
    n = len(states["t"])
    jobs = [(teacher, track, {key: v[a:a + chunk] for key, v in states.items()}, margin_mps, collision_margin_m)
            for a in range(0, n, chunk)]
    if workers <= 1:
        parts = [_label_chunk(j) for j in jobs]
    else:
        with ProcessPoolExecutor(workers, initializer=die_with_parent, initargs=(os.getpid(),)) as pool:
            parts = list(pool.map(_label_chunk, jobs))
    return tuple(np.concatenate([p[i] for p in parts]) for i in range(3))


def load_student(trainer, checkpoint: Path) -> None:
    """The two networks of ``checkpoint`` into ``trainer``'s game (shipped models carry no optimiser state)."""
    import torch

    data = torch.load(checkpoint, map_location="cpu", weights_only=False)
    for net, state in zip(trainer.game.nets, data["networks"], strict=True):
        state = dict(state)
        if state["scale"].numel() != 4:   # checkpoints before the output basis stored the scale per stage
            state["scale"] = state["scale"].reshape(-1, 4)[0]
        net.load_state_dict(state)


def fit_student(start: Path | None, tracks: list[str], x: list[np.ndarray], y: list[np.ndarray],
                attacker: list[np.ndarray], out: Path, passes: int, seed: int, config: str | None = None,
                log=print, distillation: dict | None = None, started: float | None = None) -> list[float]:
    """Both networks of ``start`` (None: fresh networks of ``config``) fitted to the labels of each track
    (``groundstation.warm_start.fit``, inputs only; ``config``: the LMPG settings of the student's network, default
    ``configs/lmpg.yaml``), saved as
    ``out/checkpoint.pt`` with the training's metadata (its tracks: ``tracks``) and, under "distillation", the
    ``distillation`` dict with the fit's states and losses added (and, given ``started``, the ``time.perf_counter()``
    reading at the distillation's start, its wall time so far): what a model card says of it. Returns the loss per
    pass."""
    from groundstation.train import Trainer, TrainSetup
    from groundstation.warm_start import fit

    trainer = Trainer(TrainSetup(tuple(tracks), "high", seed, str(out), epochs=0, eval_every=0, quiet=True,
                                 config=config))
    if start is not None:
        load_student(trainer, start)
    ws = replace(trainer.settings.training.warm_start, passes=passes)
    history = fit(trainer.game, x, attacker, y, ws, trainer.settings.training.batch_size,
                  np.random.default_rng(seed), None)
    states = int(sum(len(a) for a in x))
    log(f"  fit {states} states, {passes} passes: |du/limit|^2 {history[0]:.3f} -> {history[-1]:.3f}")
    meta = {**(distillation or {}), "passes": passes, "fit_loss": [float(history[0]), float(history[-1])],
            "states": states}
    if started is not None:
        meta["wall_time_s"] = round(time.perf_counter() - started, 1)
    trainer._save(out / "checkpoint.pt", {"distillation": meta})
    return history


def describe_checkpoint(path: Path) -> str:
    """A checkpoint's name for a model card: its path (relative to the repository when inside it) and the first
    12 hex digits of its SHA-256, which identify it after the file is replaced (a shipped teacher is)."""
    path = Path(path).resolve()
    root = Path(__file__).resolve().parents[1]
    name = str(path.relative_to(root)) if path.is_relative_to(root) else str(path)
    return f"{name} (sha256 {hashlib.sha256(path.read_bytes()).hexdigest()[:12]})"


def own_violations(results: list[dict], player: int = 0) -> tuple[list[str], int]:
    """One line per race result (``result.json`` of ``groundstation race``: its winner, reason and violations) and
    how many races ``player`` lost by breaking a rule itself."""
    lines, broken = [], 0
    for r in results:
        own = [v for v in r.get("violations", []) if v.get("player") == player]
        broken += bool(own)
        rules = ", ".join(f"{v.get('rule')} at {v.get('t', float('nan')):.2f} s" for v in own) or "none"
        lines.append(f"{r.get('track')} seed {r.get('seed')}: winner {r.get('winner')} ({r.get('reason')}) after "
                     f"{r.get('duration', float('nan')):.1f} s; player {player}'s own violations: {rules}")
    return lines, broken


def hil_check(player: str, opponent: str, tracks: list[str], seeds: int, laps: int, out: Path, log=print) -> int:
    """Race ``player`` (player 0) against ``opponent`` on the emulator (``groundstation race --world hil``), seeds
    1..``seeds`` on each track; 0 if it broke no rule in any, 3 if it did (2: a race did not run)."""
    import json

    from groundstation.cli import main as groundstation

    results = []
    for track in tracks:
        for seed in range(1, seeds + 1):
            folder = out / f"{track}-seed{seed}"
            rc = groundstation(["race", "--world", "hil", "--players", player, opponent, "--track", track, "--speed",
                                "high", "--laps", str(laps), "--seed", str(seed), "--out", str(folder)])
            if rc != 0 or not (folder / "result.json").is_file():
                log(f"HIL race on {track}, seed {seed}: exit code {rc}, no result")
                return 2
            results.append(json.loads((folder / "result.json").read_text()))
    lines, broken = own_violations(results)
    for line in lines:
        log(f"  HIL {line}")
    log(f"HIL: {player} broke a rule itself in {broken} of {len(results)} races")
    return 3 if broken else 0


_PAPER_TRACKS = ["lemniscate", "lissajous", "lemniscate3d", "trefoil"]
_TRAIN_TRACKS = ["train_hill", "train_oval", "train_peanut", "train_slalom"]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="lmpg_distill", description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", required=True)
    parser.add_argument("--model", choices=("lmpg", "lmpg_gen"), default="lmpg",
                        help="lmpg: one track's model (default); lmpg_gen: the generalist, on the train_* tracks")
    parser.add_argument("--tracks", nargs="+", default=None,
                        help="where the races and labels are (default: lemniscate; lmpg_gen: the train_* tracks)")
    parser.add_argument("--teacher", default=None, help="checkpoint (default: the shipped model)")
    parser.add_argument("--student-config", default=None,
                        help="LMPG settings YAML of a fresh student network (e.g. another observation); default: "
                             "the student starts from the teacher's networks")
    parser.add_argument("--opponent", default=None, help="default: mpc_cvel (lmpg), mpc_sopt (lmpg_gen)")
    parser.add_argument("--labels", choices=("sqp", "as_flown"), default="sqp",
                        help="sqp: the guard's SQP repairs every state (default); as_flown: the teacher's plans as "
                             "it races them (its policy's where the guard accepts them)")
    parser.add_argument("--label-collision-margin", type=float, default=None, metavar="M",
                        help="the teacher's repairs plan M m beyond R3's radius (margins.collision_m; default: the "
                             "configured 0.15), so that the student's fit error stays outside the guard's 0.1")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--seeds", type=int, default=10,
                        help="starts per round and track (each raced twice, roles swapped)")
    parser.add_argument("--seed", type=int, default=100, help="the first start's seed (targets use 0-19)")
    parser.add_argument("--laps", type=int, default=2)
    parser.add_argument("--passes", type=int, default=20)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--eval-starts", type=int, default=0,
                        help="then race the last student from this many starts per evaluation track")
    parser.add_argument("--hil-seeds", type=int, default=0,
                        help="then race it on the emulator from seeds 1..N per evaluation track; exit 3 if it broke "
                             "a rule there")
    parser.add_argument("--hil-opponent", default="mpc_sopt",
                        help="the emulator races' opponent (default mpc_sopt: against mpc_cvel the lissajous student "
                             "that missed gate 1 against mpc_sopt in 3 of 4 races flew 2 of 2 clean)")
    parser.add_argument("--eval-tracks", nargs="+", default=None,
                        help="default: the training track (lmpg), the paper's four tracks (lmpg_gen)")
    args = parser.parse_args(argv)
    from configs import CONFIG_DIR
    from planners.lmpg.planner import model_path

    gen = args.model == "lmpg_gen"
    tracks = args.tracks or (_TRAIN_TRACKS if gen else ["lemniscate"])
    if not gen and len(tracks) != 1:
        parser.error("--model lmpg learns one track: give one in --tracks (or --model lmpg_gen)")
    teacher = Path(args.teacher) if args.teacher else model_path("lmpg_gen" if gen else f"lmpg_{tracks[0]}")
    opponent = args.opponent or ("mpc_sopt" if gen else "mpc_cvel")
    config = args.student_config or (str(CONFIG_DIR / "lmpg_gen.yaml") if gen else None)
    out = Path(args.out)
    student = teacher
    data: list[list[tuple]] = [[] for _ in tracks]
    started = time.perf_counter()
    for r in range(args.rounds):
        folder = out / f"round_{r}"
        folder.mkdir(parents=True, exist_ok=True)
        print(f"round {r}: racing {args.model}@{student} against {opponent} on {', '.join(tracks)}")
        seeds = range(args.seed + r * args.seeds, args.seed + (r + 1) * args.seeds)
        per_track = race_states(args.model, student, opponent, tracks, seeds, args.laps, args.workers)
        for tid, (track, states) in enumerate(zip(tracks, per_track, strict=True)):
            save_labels(folder / f"states_{track}.npz", states)
            t0 = time.perf_counter()
            x, y, ok = teacher_labels(teacher, track, states, args.workers,
                                      margin_mps=REPAIR_EVERY_STEP_MPS if args.labels == "sqp" else None,
                                      collision_margin_m=args.label_collision_margin)
            save_labels(folder / f"labels_{track}.npz", {"x": x, "y": y, "ok": ok, "attacker": states["attacker"]})
            print(f"  {track}: the teacher labelled {ok.sum()} of {len(ok)} states in {time.perf_counter() - t0:.0f} s")
            # the planner flies network 0 from either seat (network 1 is its opponent prediction): both networks
            # learn every label, the state seen from each seat
            a = states["attacker"][ok]
            data[tid] += [(x[ok], y[ok], a), (x[ok][:, ::-1], y[ok][:, ::-1], 1 - a)]
        stacked = [[np.concatenate([d[i] for d in track_data]) for track_data in data] for i in range(3)]
        fresh = r == 0 and args.student_config is not None
        about = {"teacher": describe_checkpoint(teacher), "labels": args.labels,
                 "label_collision_margin_m": args.label_collision_margin, "opponent": opponent, "rounds": r + 1,
                 "seeds": [args.seed, seeds[-1]]}
        fit_student(None if fresh else student, tracks, stacked[0], stacked[1], stacked[2], folder, args.passes,
                    args.seed, config, distillation=about, started=started)
        student = folder / "checkpoint.pt"
    print(f"{args.rounds} rounds in {time.perf_counter() - started:.0f} s; the student: {student}")
    eval_tracks = args.eval_tracks or (_PAPER_TRACKS if gen else tracks)
    if args.eval_starts > 0:
        from groundstation.cli import main as groundstation

        rc = groundstation(["tournament", "--players", f"{args.model}@{student}", opponent, "--tracks",
                            *eval_tracks, "--mode", "async", "--starts", str(args.eval_starts), "--laps",
                            str(args.laps), "--workers", str(args.workers), "--out", str(out / "evaluation")])
        if rc != 0:
            return rc
    if args.hil_seeds > 0:
        return hil_check(f"{args.model}@{student}", args.hil_opponent, eval_tracks, args.hil_seeds, args.laps,
                         out / "hil")
    return 0


if __name__ == "__main__":
    sys.exit(main())
