"""What recording costs the fast world: the same seeded race with and without ``race.mcap``, in this process.

Races alternate (baseline, recorded, recorded, baseline, ...) so that drift in the machine's load falls on both.
A world step's wall time is the time between two referee samples (planning, world step and, when recording,
the recorder's hooks). The overhead is ``1 - throughput(recorded) / throughput(baseline)``, throughput being
race seconds per wall second; on a shared machine wall time moves with the other load, so the same is reported
per CPU second of this process (``time.process_time``), which counts only the work done. The recorder also
counts the wall time spent in its own hooks.

    python -m tools.bench_recording                                  # mpc_cvel vs mpc_sopt, 1 lap, 3 pairs
    python -m tools.bench_recording --players lmpg lmpg --pairs 5 --out runs/bench_recording.json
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

import numpy as np  # noqa: E402

from groundstation.outputs import percentiles_ms, write_json_atomic  # noqa: E402
from groundstation.race import RaceSetup, run_race  # noqa: E402
from groundstation.recording.recorder import mcap_recorder  # noqa: E402
from sim_hil.execution import ExecutionMode  # noqa: E402


def one_race(setup: RaceSetup, path: Path | None) -> dict:
    """Run ``setup``, recording to ``path`` if given: step wall times (s), throughput, recorder busy time."""
    stamps: list[float] = []
    cpu0 = time.process_time()
    recorder = mcap_recorder(path) if path is not None else None
    outcome = run_race(setup, on_tick=lambda *_: stamps.append(time.perf_counter()), recorder=recorder)
    cpu_s = time.process_time() - cpu0
    steps = np.diff(stamps)
    return {"steps_s": steps.tolist(), "race_s": outcome.result.duration, "wall_s": outcome.wall_time_s,
            "cpu_s": cpu_s,
            "throughput": outcome.result.duration / outcome.wall_time_s,
            "busy_s": recorder.busy_s if recorder is not None else 0.0,
            "bytes": path.stat().st_size if path is not None else 0, "winner": outcome.result.winner}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--players", nargs="+", default=["mpc_cvel", "mpc_sopt"])
    parser.add_argument("--track", default="lemniscate")
    parser.add_argument("--speed", default="high")
    parser.add_argument("--laps", type=int, default=1)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--pairs", type=int, default=3, help="baseline/recorded pairs (after one warm-up race)")
    parser.add_argument("--out", help="write the table as JSON here")
    args = parser.parse_args(argv)
    setup = RaceSetup(tuple(args.players), args.track, args.speed, ExecutionMode("sync"), args.seed, laps=args.laps)
    runs: dict[str, list[dict]] = {"baseline": [], "recorded": []}
    with tempfile.TemporaryDirectory(prefix="bench_recording_") as tmp:
        print("warm-up race ...", file=sys.stderr)
        one_race(setup, None)
        for k in range(args.pairs):
            order = ("baseline", "recorded") if k % 2 == 0 else ("recorded", "baseline")
            for cond in order:
                path = Path(tmp) / f"race{k}.mcap" if cond == "recorded" else None
                runs[cond].append(one_race(setup, path))
                print(f"pair {k + 1}/{args.pairs} {cond}: {runs[cond][-1]['wall_s']:.2f} s", file=sys.stderr)
    rows = {}
    for cond, races in runs.items():
        steps = [s for r in races for s in r["steps_s"]]
        race_s = sum(r["race_s"] for r in races)
        wall_s = sum(r["wall_s"] for r in races)
        cpu_s = sum(r["cpu_s"] for r in races)
        rows[cond] = {"races": len(races), "steps": len(steps), "step_ms": percentiles_ms(steps),
                      "mean_step_ms": round(1e3 * float(np.mean(steps)), 4), "throughput": race_s / wall_s,
                      "cpu_throughput": race_s / cpu_s,
                      "busy_fraction": sum(r["busy_s"] for r in races) / wall_s,
                      "bytes_per_race_s": sum(r["bytes"] for r in races) / race_s}
    base = rows["baseline"]["throughput"]
    overhead = 1.0 - rows["recorded"]["throughput"] / base
    cpu_base = rows["baseline"]["cpu_throughput"]
    cpu_overhead = 1.0 - rows["recorded"]["cpu_throughput"] / cpu_base
    same = all(r["winner"] == runs["baseline"][0]["winner"] for rs in runs.values() for r in rs)
    print(f"\n{' '.join(args.players)} on {args.track} ({args.speed}), {args.laps} lap(s), seed {args.seed}, "
          f"sync mode; {args.pairs} pairs; world step wall time")
    head = (f"{'':9s} {'races':>5s} {'steps':>6s} {'p50 ms':>7s} {'p90 ms':>7s} {'p99 ms':>7s} {'max ms':>7s} "
            f"{'mean ms':>8s} {'race s / wall s':>15s} {'ratio':>6s} {'race s / CPU s':>14s} {'ratio':>6s} "
            f"{'in recorder':>11s} {'kB / race s':>11s}")
    print(head)
    print("-" * len(head))
    for cond, r in rows.items():
        s = r["step_ms"]
        print(f"{cond:9s} {r['races']:5d} {r['steps']:6d} {s['p50']:7.2f} {s['p90']:7.2f} {s['p99']:7.2f} "
              f"{s['max']:7.2f} {r['mean_step_ms']:8.3f} {r['throughput']:15.2f} {r['throughput'] / base:6.3f} "
              f"{r['cpu_throughput']:14.2f} {r['cpu_throughput'] / cpu_base:6.3f} "
              f"{100 * r['busy_fraction']:10.1f}% {r['bytes_per_race_s'] / 1e3:11.1f}")
    print(f"recording overhead: {100 * overhead:.1f} % of race throughput per wall second, "
          f"{100 * cpu_overhead:.1f} % per CPU second (target <= 10 %); same verdict in every race: {same}")
    if args.out:
        write_json_atomic(args.out, {"setup": {"players": args.players, "track": args.track, "speed": args.speed,
                                               "laps": args.laps, "seed": args.seed, "pairs": args.pairs},
                                     "rows": rows, "overhead": overhead, "cpu_overhead": cpu_overhead,
                                     "same_verdict": same})
        print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
