"""MPG solve times over recorded race states, with mpc_cvel on the very same states for a ratio.

States come from races of two mpc_cvel players (so that they are the states a race actually visits), on each
track and speed asked for, every ``--stride`` world steps; MPG and mpc_cvel then answer that sequence from both
players' seats, with warm starts carried along and their real-time budgets on (as in async mode).

    python -m tools.bench_mpg                       # lemniscate + trefoil, high + low: > 500 states
    python -m tools.bench_mpg --tracks lemniscate --speeds high --out runs/bench_mpg.json
"""

from __future__ import annotations

import argparse
import os
import sys

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

from groundstation.outputs import write_json_atomic  # noqa: E402
from groundstation.race import RaceSetup, run_race  # noqa: E402
from planners.planner_config import load_planner_config  # noqa: E402
from planners.registry import PlannerContext  # noqa: E402
from planners.rules import load_rules  # noqa: E402
from sim_hil.execution import ExecutionMode  # noqa: E402
from tools.bench_planners import observations, solve_sequence, summarise  # noqa: E402


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tracks", nargs="+", default=["lemniscate", "trefoil"])
    parser.add_argument("--speeds", nargs="+", default=["high", "low"])
    parser.add_argument("--laps", type=int, default=1)
    parser.add_argument("--seed", type=int, default=3)
    parser.add_argument("--stride", type=int, default=10, help="every N-th world step (10 = every 100 ms)")
    parser.add_argument("--planners", nargs="+", default=["mpg", "mpc_cvel"])
    parser.add_argument("--out", help="write the table as JSON here")
    args = parser.parse_args(argv)
    cfg = load_planner_config()
    merged = {name: {"times": [], "cpu": [], "iterations": [], "statuses": [], "repairs": []} for name in args.planners}
    per_race = []
    states = 0
    for track in args.tracks:
        for speed in args.speeds:
            print(f"recording {track} / {speed} ...", file=sys.stderr)
            outcome = run_race(RaceSetup(("mpc_cvel", "mpc_cvel"), track, speed, ExecutionMode("sync"), args.seed,
                                         laps=args.laps))
            seq = observations(outcome.log, args.stride)
            states += len(seq)
            ctx = PlannerContext(outcome.track, load_rules(speed), cfg, timed=True)
            for name in args.planners:
                rec = solve_sequence(name, ctx, seq, 2)
                for key in merged[name]:
                    merged[name][key] += rec[key]
                per_race.append({"track": track, "speed": speed, "states": len(seq), **summarise(name, rec)})
    rows = [summarise(name, merged[name]) for name in args.planners]
    base = rows[-1]["solve_time_ms"]["p50"]
    print(f"\n{states} recorded states ({', '.join(args.tracks)}; {', '.join(args.speeds)} speed), each planned from "
          "both seats; real-time budgets on")
    head = (f"{'planner':10s} {'solves':>6s} {'p50 ms':>8s} {'p90 ms':>8s} {'p99 ms':>8s} {'max ms':>8s} {'iters':>6s} "
            f"{'failures':>8s} {'not converged':>13s} {'p50 ratio':>9s}")
    print(head)
    print("-" * len(head))
    for r in rows:
        s = r["solve_time_ms"]
        unconverged = sum(v for k, v in r["statuses"].items() if k in ("max_iter", "time_limit"))
        print(f"{r['planner']:10s} {r['solves']:6d} {s['p50']:8.2f} {s['p90']:8.2f} {s['p99']:8.2f} {s['max']:8.2f} "
              f"{r['mean_iterations']:6.2f} {r['failures']:8d} {unconverged:13d} {s['p50'] / base:9.2f}")
    print("failures: steps that fell back to the previous plan; not converged: played the best iterate")
    if args.out:
        write_json_atomic(args.out, {"states": states, "rows": rows, "per_race": per_race,
                                     "stride": args.stride, "tracks": args.tracks, "speeds": args.speeds})
        print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
