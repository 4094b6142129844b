"""LMPG's inference latency next to mpc_cvel and MPG on the same race states, and its training throughput.

Latency: a race of two mpc_cvel players is recorded (so the states are the ones a race visits); every planner
answers that sequence from both players' seats (``tools.bench_planners.solve_sequence``), one thread, budgets on
as in async mode. Ratios are to mpc_cvel, run in the same process. ``repaired``: the plans ``lmpg``'s guard did
not fly as the policy made them (``by SQP``: of those, the ones its SQP replaced, the rest its projection
repaired): the guarded planner's latency is the repair's wherever that count is high.

Throughput: gradient steps per second of simultaneous gradient play (``groundstation.train.Trainer.update``) on
one epoch's rollout data, at the configured batch size, one thread; and rollout states per second.

    python -m tools.bench_lmpg                                   # shipped lmpg for the lemniscate
    python -m tools.bench_lmpg --lmpg lmpg@runs/train/checkpoint.pt --out runs/bench_lmpg.json
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

from threadpoolctl import threadpool_limits  # noqa: E402

from groundstation.outputs import write_json_atomic  # noqa: E402
from groundstation.race import RaceSetup, run_race  # noqa: E402
from planners.planner_config import load_planner_config  # noqa: E402
from planners.registry import PlannerContext  # noqa: E402
from planners.rules import load_rules  # noqa: E402
from sim_hil.execution import ExecutionMode  # noqa: E402
from tools.bench_planners import observations, solve_sequence, summarise  # noqa: E402


def register_variants(name: str) -> list[str]:
    """``lmpg_unguarded``: the same checkpoint with the guard off (the bare policy's latency); ``lmpg_sqp`` and
    ``lmpg_projected``: its guard repairing by the SQP only, or by the projection first
    (``lmpg_guard.projection_iterations`` 0 or 4), whichever the configuration's default is. Returns the names
    registered."""
    from dataclasses import replace

    from planners.lmpg.planner import LMPGPlanner, model_path
    from planners.registry import register

    def checkpoint(ctx) -> Path:
        base, _, path = name.partition("@")
        return Path(path) if path else model_path("lmpg_gen" if base == "lmpg_gen" else f"lmpg_{ctx.track.name}")

    def unguarded(ctx):
        return LMPGPlanner(ctx.track, ctx.rules, ctx.config, checkpoint(ctx), "lmpg_unguarded", guard=False)

    def repairing(label: str, iterations: int):
        def make(ctx):
            guard = replace(ctx.config.lmpg_guard, projection_iterations=iterations)
            return LMPGPlanner(ctx.track, ctx.rules, replace(ctx.config, lmpg_guard=guard), checkpoint(ctx), label)
        return make

    register("lmpg_unguarded", unguarded)
    register("lmpg_sqp", repairing("lmpg_sqp", 0))
    register("lmpg_projected", repairing("lmpg_projected", 4))
    return ["lmpg_unguarded", "lmpg_sqp", "lmpg_projected"]


def bench_training(track: str, seconds: float) -> dict:
    """Gradient steps per second and rollout states per second of the configured training, from scratch."""
    import torch

    from groundstation.train import Trainer, TrainSetup

    torch.set_num_threads(1)
    with tempfile.TemporaryDirectory() as tmp:
        trainer = Trainer(TrainSetup((track,), out=tmp, quiet=True, eval_every=0))
        collect_s = update_s = 0.0
        states = steps = 0
        while collect_s + update_s < seconds:
            t0 = time.perf_counter()
            data = trainer.collect()
            t1 = time.perf_counter()
            _, n = trainer.update(data)
            t2 = time.perf_counter()
            collect_s, update_s = collect_s + t1 - t0, update_s + t2 - t1
            states += sum(len(d) for d in data)
            steps += n
        batch = trainer.settings.training.batch_size
    return {"gradient_steps": steps, "batch_size": batch, "update_s": round(update_s, 3),
            "steps_per_s": round(steps / update_s, 2), "samples_per_s": round(steps * batch / update_s, 1),
            "rollout_states": states, "collect_s": round(collect_s, 3),
            "rollout_states_per_s": round(states / collect_s, 1)}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--track", default="lemniscate")
    parser.add_argument("--speed", default="high")
    parser.add_argument("--laps", type=int, default=2)
    parser.add_argument("--seed", type=int, default=3)
    parser.add_argument("--stride", type=int, default=5, help="every N-th world step (5 = every 50 ms)")
    parser.add_argument("--lmpg", default="lmpg", help="the LMPG planner: lmpg, lmpg_gen or lmpg@CHECKPOINT")
    parser.add_argument("--planners", nargs="+", default=["mpc_cvel", "mpg"], help="the others")
    parser.add_argument("--train-seconds", type=float, default=30.0, help="throughput measurement (0: skip)")
    parser.add_argument("--out", help="write the tables as JSON here")
    args = parser.parse_args(argv)
    cfg = load_planner_config()
    with threadpool_limits(limits=1):
        print(f"recording a race: {args.track}, {args.speed} speed, seed {args.seed}, {args.laps} laps ...",
              file=sys.stderr)
        outcome = run_race(RaceSetup(("mpc_cvel", "mpc_cvel"), args.track, args.speed, ExecutionMode("sync"),
                                     args.seed, laps=args.laps))
        obs_seq = observations(outcome.log, args.stride)
        ctx = PlannerContext(outcome.track, load_rules(args.speed), cfg, timed=True)
        names = [args.lmpg, *register_variants(args.lmpg), *args.planners]
        rows = [summarise(name, solve_sequence(name, ctx, obs_seq, 2)) for name in names]
        training = bench_training(args.track, args.train_seconds) if args.train_seconds > 0 else None
    base = next((r for r in rows if r["planner"] == "mpc_cvel"), None)
    print(f"\nSolve times on {len(obs_seq)} race states ({args.track}, {args.speed}), both seats, one thread")
    head = (f"{'planner':28s} {'solves':>6s} {'p50 ms':>8s} {'p90 ms':>8s} {'p99 ms':>8s} {'max ms':>8s} "
            f"{'failures':>8s} {'repaired':>8s} {'by SQP':>8s} {'p50/cvel':>8s}")
    print(head)
    print("-" * len(head))
    for r in rows:
        s = r["solve_time_ms"]
        ratio = f"{s['p50'] / base['solve_time_ms']['p50']:.3f}" if base else "-"
        print(f"{r['planner'][:28]:28s} {r['solves']:6d} {s['p50']:8.3f} {s['p90']:8.3f} {s['p99']:8.3f} "
              f"{s['max']:8.3f} {r['failures']:8d} {r['repaired']:8d} {r['repairs'].get('sqp', 0):8d} {ratio:>8s}")
    if training:
        print(f"\nTraining ({args.track}, from scratch, one thread): {training['steps_per_s']} gradient steps/s "
              f"at batch {training['batch_size']} ({training['samples_per_s']} samples/s); rollouts "
              f"{training['rollout_states_per_s']} states/s")
    if args.out:
        write_json_atomic(args.out, {"track": args.track, "speed": args.speed, "states": len(obs_seq),
                                     "planners": rows, "training": training})
        print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
