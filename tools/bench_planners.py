"""Planner solve times on the states of a recorded race: p50/p90/p99/max, iterations, failures; JSON out.

Every planner answers the observation sequence of a race as it would during that race (from each player's
seat, warm starts carried from one replanning step to the next). The baseline, run in the same process, is
IPOPT on the very problems the contouring MPC solves (``planners.mpc_reference``), on a subsample.

    python -m tools.bench_planners                                  # records a race first (lemniscate, high)
    python -m tools.bench_planners --race runs/make-race --out bench.json
    python -m tools.bench_planners --planners mpc_cvel mpc_sopt --ipopt-samples 50
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import numpy as np  # noqa: E402
from threadpoolctl import threadpool_limits  # noqa: E402

from groundstation.outputs import percentiles_ms, write_json_atomic  # noqa: E402
from groundstation.race import RaceLog, RaceSetup, run_race  # noqa: E402
from planners.mpc import constant_velocity_prediction  # noqa: E402
from planners.mpc_reference import IpoptReference  # noqa: E402
from planners.plan import Observation, PlanStatus, PlayerState  # noqa: E402
from planners.planner_config import load_planner_config  # noqa: E402
from planners.registry import PlannerContext, make_planner  # noqa: E402
from planners.rules import load_rules  # noqa: E402
from planners.track import load_track  # noqa: E402
from sim_hil.execution import ExecutionMode  # noqa: E402


def observations(log: RaceLog, stride: int) -> list[tuple[float, tuple[PlayerState, ...], int]]:
    out = []
    for k in range(0, len(log.t), stride):
        states = tuple(PlayerState(log.p[k, i], log.v[k, i], log.a[k, i], float(log.progress[k, i]))
                       for i in range(log.p.shape[1]))
        out.append((float(log.t[k]), states, int(log.attacker[k])))
    return out


def solve_sequence(name: str, ctx: PlannerContext, obs_seq, players: int) -> dict:
    """Raw per-solve records of planner ``name`` answering ``obs_seq`` from every player's seat: wall and thread
    time (s), iterations, status and how the plan was repaired (``lmpg``'s guard: "sqp" or "projection"; ""
    for a plan flown as its planner made it)."""
    times, cpu, iters, statuses, repairs = [], [], [], [], []
    for ego in range(players):
        planner = make_planner(name, ctx)
        planner.reset()
        for t, states, attacker in obs_seq:
            obs = Observation(t, ego, states, attacker)
            c0, w0 = time.thread_time(), time.perf_counter()
            plan = planner.plan(obs)
            times.append(time.perf_counter() - w0)
            cpu.append(time.thread_time() - c0)
            iters.append(plan.iterations)
            statuses.append(plan.status.value)
            repairs.append(str((plan.extras or {}).get("repair", "")))
    return {"times": times, "cpu": cpu, "iterations": iters, "statuses": statuses, "repairs": repairs}


def summarise(name: str, records: dict) -> dict:
    statuses = records["statuses"]
    failures = sum(s in (PlanStatus.FALLBACK.value, PlanStatus.FAILED.value) for s in statuses)
    return {"planner": name, "solves": len(records["times"]), "solve_time_ms": percentiles_ms(records["times"]),
            "cpu_time_ms": percentiles_ms(records["cpu"]), "mean_iterations": float(np.mean(records["iterations"])),
            "failures": int(failures), "statuses": {s: statuses.count(s) for s in sorted(set(statuses))},
            "repaired": sum(bool(r) for r in records.get("repairs", [])),
            "repairs": {r: records.get("repairs", []).count(r) for r in sorted(set(records.get("repairs", []))) if r}}


def bench_planner(name: str, ctx: PlannerContext, obs_seq, players: int) -> dict:
    return summarise(name, solve_sequence(name, ctx, obs_seq, players))


def bench_ipopt(ctx: PlannerContext, obs_seq, samples: int, rng: np.random.Generator) -> dict:
    """IPOPT (tolerance 1e-6; the track's local cubics fixed at the guess, as in one SQP iteration) on the
    attacker's mpc_cvel problem at ``samples`` of the recorded states, warm-started exactly as the SQP is there:
    an mpc_cvel planner flies the whole sequence, and at the sampled states IPOPT gets its warm start first."""
    mpc = make_planner("mpc_cvel", ctx)
    mpc.reset()
    problem = mpc.ego
    reference = IpoptReference(problem.sqp, tol=1e-6)  # built once, outside the timing
    picks = set(rng.choice(len(obs_seq), size=min(samples, len(obs_seq)), replace=False).tolist())
    times = []
    for idx, (t, states, attacker) in enumerate(obs_seq):
        obs = Observation(t, attacker, states, attacker)
        if idx in picks:
            x0 = problem.state_of(states[attacker])
            if len(states) > 1:
                p_opp = constant_velocity_prediction(problem.state_of(states[1 - attacker]), problem.times)[1:, 0:3]
            else:
                p_opp = np.tile([0.0, 0.0, 1e3], (problem.model.horizon, 1))
            us0, _ = problem.warm_start(t, x0)
            theta = problem.sqp.rollout(x0, problem.sqp.make_feasible(x0, us0))[:, 9]
            cctx = problem.cost.context(theta, p_opp, attacker=len(states) > 1,
                                        v_max=ctx.config.planned_speed(ctx.rules, True),
                                        r_col=ctx.config.planned_collision_radius(ctx.rules))
            w0 = time.perf_counter()
            reference.solve(x0, us0, cctx, max_recentrings=1)
            times.append(time.perf_counter() - w0)
        mpc.plan(obs)
    return {"planner": "ipopt_reference", "solves": len(times), "solve_time_ms": percentiles_ms(times),
            "mean_iterations": float("nan"), "failures": 0}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--race", help="folder of a recorded race (trajectories.npz + result.json)")
    parser.add_argument("--track", default="lemniscate")
    parser.add_argument("--speed", default="high")
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--laps", type=int, default=2, help="laps of the race recorded when --race is not given")
    parser.add_argument("--planners", nargs="+", default=["mpc_cvel", "mpc_sopt"])
    parser.add_argument("--stride", type=int, default=5, help="use every N-th world step (5 = every 50 ms)")
    parser.add_argument("--ipopt-samples", type=int, default=40, help="states for the IPOPT baseline (0: none)")
    parser.add_argument("--out", help="write the table as JSON here")
    args = parser.parse_args(argv)
    with threadpool_limits(limits=1):
        if args.race:
            folder = Path(args.race)
            meta = json.loads((folder / "result.json").read_text())
            log = RaceLog.load(folder / "trajectories.npz")
            track, speed = load_track(meta["track_file"]), meta["speed"]
            source = str(folder)
        else:
            setup = RaceSetup(("mpc_sopt", "mpc_cvel"), args.track, args.speed, ExecutionMode("sync"), args.seed,
                              laps=args.laps)
            print(f"recording a race: {args.track}, {args.speed} speed, seed {args.seed}, {args.laps} laps ...",
                  file=sys.stderr)
            outcome = run_race(setup)
            log, track, speed = outcome.log, outcome.track, args.speed
            source = f"race {args.track}/{args.speed}/seed {args.seed}"
        ctx = PlannerContext(track, load_rules(speed), load_planner_config())
        obs_seq = observations(log, args.stride)
        rows = [bench_planner(name, ctx, obs_seq, log.p.shape[1]) for name in args.planners]
        if args.ipopt_samples > 0:
            rows.append(bench_ipopt(ctx, obs_seq, args.ipopt_samples, np.random.default_rng(0)))
    baseline = next((r for r in rows if r["planner"] == "ipopt_reference"), None)
    print(f"\nPlanner solve times on {len(obs_seq)} recorded states of {source} ({track.name}, {speed} speed), "
          "each from both players' seats")
    head = f"{'planner':16s} {'solves':>6s} {'p50 ms':>8s} {'p90 ms':>8s} {'p99 ms':>8s} {'max ms':>8s} " \
           f"{'iters':>6s} {'failures':>8s} {'p50 / IPOPT':>11s}"
    print(head)
    print("-" * len(head))
    for r in rows:
        s = r["solve_time_ms"]
        ratio = f"{s['p50'] / baseline['solve_time_ms']['p50']:.3f}" if baseline else "-"
        print(f"{r['planner']:16s} {r['solves']:6d} {s['p50']:8.2f} {s['p90']:8.2f} {s['p99']:8.2f} {s['max']:8.2f} "
              f"{r['mean_iterations']:6.2f} {r['failures']:8d} {ratio:>11s}")
    if args.out:
        write_json_atomic(args.out, {"source": source, "track": track.name, "speed": speed, "states": len(obs_seq),
                                     "rows": rows})
        print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
