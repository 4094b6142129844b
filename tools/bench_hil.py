"""HIL figures (issue 6): onboard loop rate and period jitter, mocap-to-command latency, Zenoh reference latency,
and the CPU of every process of a two-drone HIL race. Real processes on loopback (``sim_hil run``, ``onboard
run``, planner nodes), real MAVLink 2 and Zenoh; each prints a table of p50/p90/p99/max and can write JSON.

    python -m tools.bench_hil onboard --seconds 20               # one drone hovering, references streamed at 20 Hz
    python -m tools.bench_hil race --players mpc_cvel mpc_sopt   # a two-drone race: CPU per process + the above
    python -m tools.bench_hil onboard --seconds 600 --out runs/bench_hil_soak.json    # a soak run

What is measured, on the monotonic clock every process of one machine shares:

- loop period: time between consecutive IMU-driven control steps of the onboard loop (nominal 2 ms at 500 Hz);
  jitter is |period - nominal|;
- mocap-to-command: a pose's capture stamp to the MAVLink rotor command computed from it. ``onboard`` runs the
  emulator with zero mocap latency (``--mocap-latency``, default 0), so capture = publication and this is the
  stack's own latency (Zenoh transport + EKF update + control + MAVLink send); ``arrival-to-command`` starts at
  the onboard's Zenoh callback;
- mocap phase (``--mocap-phase``, one or more values, s): where the cameras' frame clock stands against the
  IMU's samples (configs/hil.yaml ``emulator.mocap.phase_s``; real mocap and flight controller clocks are not
  aligned). At phase 0 a pose and an IMU sample reach the onboard together and the pose waits for the IMU
  sample's control step; several phases run one after the other and a summary compares them;
- reference latency: a reference's publication stamp (just before ``put``) to its arrival in the onboard's
  callback;
- CPU per process: user + system time over the race's wall time (100% = one core).

The machine this was written on has two cores shared with other work, so figures vary from run to run.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from groundstation.hil_link import DroneLink
from groundstation.hil_world import DronePlacement, Mesh, start_hil
from groundstation.outputs import write_json_atomic
from groundstation.processes import ProcessGroup
from onboard import protocol as P
from onboard.node import _pct
from tools.cpu_thief import CpuThief

ROWS = (("loop period", "period_ms"), ("loop period jitter", "period_jitter_ms"), ("control compute", "compute_ms"),
        ("mocap-to-command", "mocap_to_command_ms"), ("  capture to callback", "mocap_transport_ms"),
        ("mocap arrival-to-command", "mocap_arrival_to_command_ms"), ("  callback to loop", "mocap_arrival_to_loop_ms"),
        ("  EKF pose fusion", "pose_fusion_ms"),
        ("reference latency", "reference_latency_ms"), ("mocap-to-idle-process", "mocap_to_bench_process_ms"))
_EMULATOR_FIGURES = ("ticks", "slips", "catch_up_boosts", "late_ticks", "tick_lateness_ms", "pose_publish_delay_ms")
TARGETS = {"period_jitter_ms": ("p99", 1.0), "mocap_to_command_ms": ("p99", 2.0), "reference_latency_ms": ("p50", 0.3)}


def table(metrics: dict[str, dict]) -> str:
    """One block per onboard process: its loop rate and a p50/p90/p99/max row per figure (ms)."""
    lines = []
    for name, m in sorted(metrics.items()):
        lines.append(f"{name}: loop rate {m.get('loop_rate_hz')} Hz over {m.get('control_steps')} control steps; IMU "
                     f"samples handled {m.get('imu_rate_hz')} Hz ({m.get('imu_merged_iterations')} iterations read "
                     f"two or more)")
        lines.append(f"  {'ms':<26}{'n':>8}{'p50':>9}{'p90':>9}{'p99':>9}{'max':>9}   target")
        for label, key in ROWS:
            row = m.get(key, {})
            if not row.get("n"):
                continue
            target = ""
            if key in TARGETS:
                q, limit = TARGETS[key]
                target = f"{q} <= {limit} ms: {'met' if row[q] <= limit else 'MISSED'}"
            lines.append(f"  {label:<26}{row['n']:>8}{row['p50']:>9.3f}{row['p90']:>9.3f}{row['p99']:>9.3f}"
                         f"{row['max']:>9.3f}   {target}")
    return "\n".join(lines)


def _circle_reference(t0_ns: int, t_from: float, duration: float, radius: float, speed: float, height: float,
                      dt: float = 0.05) -> P.Reference:
    """A window of a horizontal circle through the origin (centre (radius, 0)), exact derivatives."""
    w = speed / radius
    t = t_from + dt * np.arange(round(duration / dt) + 1)
    c, s = np.cos(w * t), np.sin(w * t)
    p = np.stack([radius - radius * c, radius * s, np.full_like(t, height)], axis=1)
    v = np.stack([radius * w * s, radius * w * c, 0 * t], axis=1)
    a = np.stack([radius * w**2 * c, -radius * w**2 * s, 0 * t], axis=1)
    jk = np.stack([-radius * w**3 * s, -radius * w**3 * c, 0 * t], axis=1)
    return P.Reference(t0_ns + round(t_from * 1e9), dt, p, v, a, 0.5 * (jk[1:] + jk[:-1]),
                       stamp_ns=time.monotonic_ns())


def bench_onboard(seconds: float, mocap_latency_s: float, speed: float, work: Path, hil_config: str | None = None,
                  onboard_config: str | None = None) -> dict:
    """One drone: take off, fly a circle from streamed references (20 Hz, 2 s windows) for ``seconds``, land."""
    group = ProcessGroup(work / "logs", stop_timeout_s=5.0)
    mesh = Mesh()
    listen, connect = mesh.next()
    session = P.open_session(listen, connect)
    link = None
    cpu = {}
    try:
        start_hil(group, mesh, [DronePlacement("d0", (0.0, 0.0, 0.0))], 0, hil_config, onboard_config, work,
                  mocap_latency_s)
        link = DroneLink(session, ["d0"])
        link.wait_alive(["d0"], 60)
        link.wait_states(lambda s: s.has(P.StateFlag.ESTIMATE_FRESH), 30, "a fresh estimate")
        assert link.command("d0", P.CommandKind.ARM) is P.CommandResult.ACCEPTED
        assert link.command("d0", P.CommandKind.TAKEOFF, target=(0.0, 0.0, 1.0)) is P.CommandResult.ACCEPTED
        link.wait_states(lambda s: s.mode is P.FlightMode.HOVER, 20, "hover")
        pub = P.reliable_publisher(session, P.reference_key("d0"))
        # the same poses as seen by this (otherwise idle) process: how much of mocap-to-command is transport
        pose_ages: list[int] = []
        decode = P.Decoder(P.MocapPose)

        def on_pose(sample) -> None:
            arrival = time.monotonic_ns()
            msg = decode(sample.payload.to_bytes())
            if msg is not None:
                pose_ages.append(arrival - msg.stamp_ns)

        pose_sub = session.declare_subscriber(P.mocap_pose_key("d0"), on_pose)
        cpu0 = {c.name: c.cpu_seconds() for c in group.children}
        t0 = time.monotonic_ns()
        wall0 = time.monotonic()
        while time.monotonic() - wall0 < seconds:
            t_from = (time.monotonic_ns() - t0) * 1e-9
            pub.put(P.restamp(_circle_reference(t0, t_from, 2.0, 1.0, speed, 1.0).encode(), time.monotonic_ns()))
            time.sleep(0.05)
            if link.state["d0"].mode is not P.FlightMode.TRACKING and time.monotonic() - wall0 > 1.0:
                raise RuntimeError(f"the drone left tracking: {link.state['d0'].mode.name} {link.state['d0'].flags!r}")
        wall = time.monotonic() - wall0
        cpu = {c.name: round(100 * (c.cpu_seconds() - cpu0[c.name]) / wall, 1) for c in group.children}
        pose_sub.undeclare()
        link.command("d0", P.CommandKind.LAND)
        link.wait_states(lambda s: s.mode is P.FlightMode.OFF, 20, "landing")
    finally:
        if link is not None:
            link.close()
        group.stop_all()
        session.close()
    metrics = {"onboard-d0": json.loads((work / "onboard-d0-metrics.json").read_text())}
    metrics["onboard-d0"]["mocap_to_bench_process_ms"] = _pct(pose_ages)
    emulator = json.loads((work / "emulator-metrics.json").read_text())
    return {"kind": "onboard", "seconds": seconds, "mocap_latency_s": mocap_latency_s, "speed_mps": speed,
            "metrics": metrics, "cpu_percent": cpu, "emulator": {k: emulator[k] for k in _EMULATOR_FIGURES}}


def bench_race(players: list[str], laps: int, seed: int, track: str, mocap_latency_s: float, work: Path,
               hil_config: str | None = None, onboard_config: str | None = None) -> dict:
    """The race ``groundstation race --world hil`` runs (:func:`groundstation.hil_race.run_hil_race`, the same
    processes), with the emulated mocap latency set (default 0, so mocap-to-command is the stack's own)."""
    from groundstation.hil_race import HilOptions, run_hil_race
    from groundstation.outputs import percentiles_ms
    from groundstation.race import RaceSetup

    out = work / "race"
    setup = RaceSetup(tuple(players), track=track, laps=laps, seed=seed)
    outcome = run_hil_race(setup, HilOptions("hil", out, hil_config=hil_config, onboard_config=onboard_config,
                                             mocap_latency_s=mocap_latency_s))
    hil = outcome.hil
    emulator = json.loads((out / "emulator-metrics.json").read_text())
    return {"kind": "race", "players": players, "laps": laps, "seed": seed, "track": track,
            "mocap_latency_s": mocap_latency_s, "winner": outcome.result.winner, "reason": outcome.result.reason,
            "finish": next((e.detail for e in outcome.result.events if e.kind == "finish"), None),
            "race_s": hil["timings_s"].get("race_s"), "timings_s": hil["timings_s"], "cpu_percent": hil["cpu_percent"],
            "crashes": hil["crashes"], "landed": hil["landed"],
            "metrics": {k: v for k, v in hil["metrics"].items() if k.startswith("onboard")},
            "solve_ms": {f"P{i} {pl.planner}": percentiles_ms(pl.solve_times_s)
                         for i, pl in enumerate(outcome.players)},
            "referee": hil["referee"], "emulator": {k: emulator[k] for k in _EMULATOR_FIGURES}}


def with_mocap_phase(hil_config: str | None, phase_s: float | None, work: Path) -> tuple[str | None, float]:
    """The emulator settings to run (``hil_config`` or configs/hil.yaml) and their mocap phase: with ``phase_s``
    a copy with the phase set (validated when the emulator loads it), without it the file as it is."""
    import yaml

    import configs
    from sim_hil.hil_config import load_emulator_config

    if phase_s is None:
        return hil_config, load_emulator_config(hil_config).mocap.phase_s
    source = Path(hil_config) if hil_config else configs.CONFIG_DIR / "hil.yaml"
    data = yaml.safe_load(source.read_text())
    data["emulator"]["mocap"]["phase_s"] = phase_s
    path = work / f"hil-phase-{phase_s * 1e3:g}ms.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return str(path), phase_s


def phase_summary(runs: list[dict]) -> str:
    """One row per mocap phase: the targets' figures (ms) of each run's onboard."""
    lines = [f"  {'phase ms':<10}{'m2c p50':>9}{'m2c p90':>9}{'m2c p99':>9}{'jitter p99':>12}{'ref p50':>9}"]
    for run in runs:
        m = run["metrics"]["onboard-d0"]
        m2c, jit, ref = m["mocap_to_command_ms"], m["period_jitter_ms"], m["reference_latency_ms"]
        lines.append(f"  {run['mocap_phase_s'] * 1e3:<10g}{m2c['p50']:>9.3f}{m2c['p90']:>9.3f}{m2c['p99']:>9.3f}"
                     f"{jit['p99']:>12.3f}{ref['p50']:>9.3f}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="bench_hil", description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="kind", required=True)
    ob = sub.add_parser("onboard", help="one drone flying streamed references")
    ob.add_argument("--seconds", type=float, default=20.0)
    ob.add_argument("--mocap-latency", type=float, default=0.0, help="emulated mocap latency, s (default 0)")
    ob.add_argument("--speed", type=float, default=2.0, help="circle speed, m/s")
    ob.add_argument("--mocap-phase", type=float, nargs="+", default=None, metavar="S",
                    help="mocap frame clock after the IMU samples, s (several: one run each; default: the config's)")
    race = sub.add_parser("race", help="a two-drone HIL race through groundstation race --world hil")
    race.add_argument("--players", nargs=2, default=["mpc_cvel", "mpc_sopt"])
    race.add_argument("--laps", type=int, default=1)
    race.add_argument("--seed", type=int, default=0)
    race.add_argument("--track", default="lemniscate")
    race.add_argument("--mocap-latency", type=float, default=0.0, help="emulated mocap latency, s (default 0)")
    race.add_argument("--mocap-phase", type=float, default=None, metavar="S",
                      help="mocap frame clock after the IMU samples, s (default: the config's)")
    for p in (ob, race):
        p.add_argument("--out", default=None, help="write the figures as JSON here")
        p.add_argument("--keep", default=None, help="keep the process logs and metrics in this folder")
        p.add_argument("--hil-config", default=None, help="emulator settings (default configs/hil.yaml)")
        p.add_argument("--onboard-config", default=None, help="onboard settings (default configs/onboard.yaml)")
        p.add_argument("--steal", type=float, default=0.0, metavar="FRACTION",
                       help="take this share of every core away meanwhile, as a throttling VM host does "
                            "(tools/cpu_thief.py; needs real-time privileges)")
        p.add_argument("--steal-period", type=float, default=0.1, metavar="S", help="in bursts of this period, s")
    args = parser.parse_args(argv)
    try:
        thief = CpuThief(args.steal, args.steal_period)
    except ValueError as exc:
        parser.error(str(exc))
    with tempfile.TemporaryDirectory(prefix="bench_hil_") as tmp, thief:
        work = Path(args.keep) if args.keep else Path(tmp)
        work.mkdir(parents=True, exist_ok=True)
        if args.kind == "onboard":
            runs = []
            for phase in args.mocap_phase or [None]:
                hil_config, phase_s = with_mocap_phase(args.hil_config, phase, work)
                run = bench_onboard(args.seconds, args.mocap_latency, args.speed, work, hil_config,
                                    args.onboard_config)
                run["mocap_phase_s"] = phase_s
                runs.append(run)
                if len(args.mocap_phase or []) > 1:
                    print(f"mocap phase {run['mocap_phase_s'] * 1e3:g} ms:")
                    print(table(run["metrics"]), flush=True)
            res = runs[-1] if len(runs) == 1 else {**runs[-1], "runs": runs}
        else:
            hil_config, phase_s = with_mocap_phase(args.hil_config, args.mocap_phase, work)
            res = bench_race(args.players, args.laps, args.seed, args.track, args.mocap_latency, work, hil_config,
                             args.onboard_config)
            res["mocap_phase_s"] = phase_s
    res["machine"] = {"cpus": os.cpu_count(), "load_1min": round(os.getloadavg()[0], 2),
                      "stolen": {"fraction": args.steal, "period_s": args.steal_period} if args.steal else None}
    if "runs" in res:
        print("by mocap phase (ms):")
        print(phase_summary(res["runs"]))
    else:
        print(table(res["metrics"]))
    print("CPU per process (100% = one core): " + ", ".join(f"{k} {v}%" for k, v in res["cpu_percent"].items()))
    if args.kind == "race":
        print(f"race: {res['race_s']} s, winner {res['winner']} ({res['reason']}: {res['finish']}); crashes "
              f"{res['crashes'] or 'none'}; landed {res['landed']}")
        print("planner solve ms: " + "; ".join(f"{k} p50 {v['p50']} p99 {v['p99']} max {v['max']}"
                                               for k, v in res["solve_ms"].items()))
        ref = res["referee"]
        print("referee ms: " + "; ".join(f"{name} p50 {ref[key]['p50']} p99 {ref[key]['p99']} max {ref[key]['max']}"
                                         for name, key in (("judged after its tick", "lag_ms"),
                                                           ("on estimates older by", "state_age_ms")))
              + f"; ticks not judged {ref['stale_ticks']}")
    print(f"emulator: {res['emulator']}")
    print(f"machine: {res['machine']}")
    if args.out:
        write_json_atomic(args.out, res)
        print(f"Wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
