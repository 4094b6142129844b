"""``groundstation race --world hil|live``: run the race with :func:`groundstation.hil_race.run_hil_race` and
write the same outputs as the fast world (``result.json``, ``trajectories.npz``, ``trajectories.png``), with
the HIL figures under ``result.json``'s ``hil`` key and every process's log under ``OUT/logs``. With ``--record``
(the default) also ``OUT/race.mcap``: the referee's samples, events and verdict and the raw wire traffic of the
race (``--view``: the same served live)."""

from __future__ import annotations

import sys
import time
from pathlib import Path


def race_hil(args, setup, out: Path, fail) -> int:
    from groundstation.hil_race import HilOptions, RaceAborted, run_hil_race
    from groundstation.outputs import result_dict, summary_table, write_json_atomic
    from groundstation.plots import plot_trajectories
    from groundstation.recording.commands import race_recorder
    from planners.config import ConfigError

    if args.world == "live" and not args.zenoh_connect:
        return fail("--world live needs --zenoh-connect ENDPOINT of the running drones")
    drones = tuple(args.drones) if args.drones else ("d0", "d1")
    if len(drones) < len(args.players):
        return fail(f"--drones names {len(drones)} drone(s) for {len(args.players)} players")

    def tick(referee, link):
        if args.quiet:
            return
        ref = referee.referee
        parts = [f"t={ref.t:6.1f} s"]
        for i, d in enumerate(link.drones):
            st = link.state[d]
            mode = st.mode.name if st is not None else "?"
            parts.append(f"P{i} {d} {mode} lap {ref.laps_completed(i)}/{ref.rules.laps}")
        sys.stderr.write(" | ".join(parts) + "\n")

    from dataclasses import replace

    from sim_hil.execution import ExecutionMode

    setup = replace(setup, mode=ExecutionMode("async"))
    if args.view and args.view_rate not in (None, 0.0):
        print("groundstation race: note: --view-rate applies to the fast world; a hil or live race is viewed as it "
              "flies", file=sys.stderr)
    args.view_rate = 0.0   # the wall clock paces the race: the live view must not (it would hold up the referee)
    try:
        recorder, _ = race_recorder(args, out)
    except (ConfigError, OSError) as exc:
        return fail(str(exc))
    options = HilOptions(args.world, out, drones, tuple(args.zenoh_connect), args.hil_config, args.onboard_config,
                         on_tick=tick, zenoh_secure_dir=getattr(args, "zenoh_secure", None), recorder=recorder)
    wall0 = time.monotonic()
    try:
        outcome = run_hil_race(setup, options)
    except (ConfigError, FileNotFoundError) as exc:
        return fail(str(exc))
    except (RaceAborted, TimeoutError, RuntimeError) as exc:
        print(f"groundstation race: the {args.world} race failed: {exc}\n(process logs in {out / 'logs'})",
              file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("groundstation race: interrupted; every drone was told to land and every process was stopped",
              file=sys.stderr)
        return 130
    finally:
        if recorder is not None:
            recorder.close()
    result = result_dict(outcome)
    result["mode"] = "wall_clock"
    result["world"] = args.world
    result["hil"] = outcome.hil
    write_json_atomic(out / "result.json", result)
    outcome.log.save(out / "trajectories.npz")
    title = f"{outcome.track.name}, {outcome.rules.speed} speed, {args.world} world, seed {setup.seed}"
    if len(outcome.log.t):
        plot_trajectories(outcome.track, outcome.log.t, outcome.log.p, outcome.result, list(args.players),
                          out / "trajectories.png", title)
    print(summary_table(outcome).replace("async mode", f"{args.world} world, wall clock"))
    hil = outcome.hil
    cpu = ", ".join(f"{k} {v}%" for k, v in hil["cpu_percent"].items() if v is not None)
    print(f"CPU per process during the race (100% = one core): {cpu}")
    shares = hil.get("planner_cpu_share", {})
    if shares:
        print("Planners' CPU time / wall time while solving (100% = never waiting for a core; the emulator and "
              "onboard processes run at real-time priority): " + ", ".join(f"{k} {v:.0%}" for k, v in shares.items()))
    judging = hil.get("referee")
    if judging:
        age, lag = judging["state_age_ms"], judging["lag_ms"]
        print(f"Referee: ticks judged p50 {lag['p50']} / p99 {lag['p99']} / max {lag['max']} ms after their time, on "
              f"estimates p50 {age['p50']} / p99 {age['p99']} / max {age['max']} ms older (they arrive at 100 Hz)")
        if judging.get("stale_ticks"):
            print(f"WARNING: the referee did not judge {judging['stale_ticks']} ticks: a drone's estimates were "
                  "further apart than referee_max_state_age_s (configs/hil.yaml)")
    for name, m in sorted(hil["metrics"].items()):
        if name.startswith("onboard-"):
            print(f"{name}: loop {m.get('loop_rate_hz')} Hz, period jitter p99 {m['period_jitter_ms'].get('p99')} ms, "
                  f"mocap capture-to-command p99 {m['mocap_to_command_ms'].get('p99')} ms (with the mocap's own "
                  f"latency), arrival-to-command p99 {m['mocap_arrival_to_command_ms'].get('p99')} ms, reference "
                  f"latency p50 {m['reference_latency_ms'].get('p50')} ms")
    if hil["crashes"]:
        print(f"CRASHES: {hil['crashes']}")
    print(f"Stages (s): {hil['timings_s']}; total wall time {time.monotonic() - wall0:.1f} s")
    print(f"Wrote {out / 'result.json'} and the process logs in {out / 'logs'}"
          + (f"; the recording {out / 'race.mcap'} (open it in Foxglove, or: groundstation replay)"
             if args.record else ""))
    return 0
