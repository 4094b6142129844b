"""``groundstation`` command line: ``groundstation race | tournament | report | train ...``.

Exit codes: 0 success, 2 bad arguments or a bad config/track file (the message names file, field and
reason), 1 an unexpected failure.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

from groundstation.recording.commands import add_race_arguments, add_replay_parser

EXIT_USAGE = 2


def _configure_threads() -> None:
    # Planner timing is thread CPU time: keep BLAS and OpenMP from spreading work to other threads.
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(var, "1")


def _parse_delays(items: list[str], players: list[str]) -> tuple[float, ...]:
    delays = [0.0] * len(players)
    for item in items:
        key, sep, value = item.partition("=")
        if not sep:
            raise ValueError(f"--delay expects P=SECONDS (P a player index or planner name), got {item!r}")
        if key.isdigit():
            idx = int(key)
            if idx >= len(players):
                raise ValueError(f"--delay {item}: there is no player {idx}")
            targets = [idx]
        else:
            targets = [i for i, name in enumerate(players) if name == key]
            if not targets:
                raise ValueError(f"--delay {item}: no player runs planner {key!r} (players: {', '.join(players)})")
        try:
            seconds = float(value)
        except ValueError:
            raise ValueError(f"--delay {item}: {value!r} is not a number of seconds") from None
        if seconds < 0:
            raise ValueError(f"--delay {item}: a delay must be >= 0 s")
        for i in targets:
            delays[i] = seconds
    return tuple(delays)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="groundstation", description="Head-to-head drone racing groundstation.")
    sub = parser.add_subparsers(dest="command", required=True)
    race = sub.add_parser("race", help="run one race (or a time trial with one player)",
                          description="Run one race between two planners (or a time trial with one).")
    race.add_argument("--players", nargs="+", required=True, metavar="PLANNER",
                      help="one or two planner names (first = player 0, the starting attacker unless --swap)")
    race.add_argument("--track", default="lemniscate", help="track name (configs/tracks) or path to a track file")
    race.add_argument("--speed", default="high", help="speed setting: low, high, or a rules file")
    race.add_argument("--mode", default=None, choices=["sync", "delay", "async"],
                      help="fast world: execution mode (default sync)")
    race.add_argument("--delay", action="append", default=[], metavar="P=SECONDS",
                      help="fast world, delay mode: player P's plans apply SECONDS late (P: index or planner name)")
    race.add_argument("--compute-scale", type=float, default=None,
                      help="fast world, async mode: multiply measured compute times (emulate slower hardware)")
    race.add_argument("--laps", type=int, default=None, help="laps to race (default: the rules', 5)")
    race.add_argument("--seed", type=int, default=0, help="seed of the start draw and noise")
    race.add_argument("--swap", action="store_true", help="exchange the players' roles and start positions")
    race.add_argument("--noise", type=float, default=None,
                      help="fast world: jerk input noise std, m/s^3 (default: config)")
    race.add_argument("--world", default="hil", choices=["fast", "hil", "live"],
                      help="hil (default): emulator + onboard processes on the wall clock over Zenoh/MAVLink; "
                           "fast: point masses on a simulated clock (--mode); live: drones and mocap already "
                           "running")
    race.add_argument("--drones", nargs="+", default=None, metavar="NAME",
                      help="hil/live: drone names per player (default d0 d1)")
    race.add_argument("--zenoh-connect", action="append", default=[], metavar="ENDPOINT",
                      help="live: Zenoh endpoint of a running drone or router (repeat)")
    race.add_argument("--hil-config", default=None, help="hil/live settings (default configs/hil.yaml)")
    race.add_argument("--zenoh-secure", default=None, metavar="DIR",
                      help="hil/live: per-node Zenoh configs with credentials (python -m tools.zenoh_secure)")
    race.add_argument("--onboard-config", default=None, help="hil: onboard settings (default configs/onboard.yaml)")
    race.add_argument("--planner-config", default=None, help="planner settings file (default configs/planner.yaml)")
    race.add_argument("--world-config", default=None, help="world settings file (default configs/world.yaml)")
    race.add_argument("--out", default=None, help="output folder (default runs/<track>-<speed>-<mode>-seed<N>)")
    race.add_argument("--quiet", action="store_true", help="no live progress line")
    add_race_arguments(race)

    train = sub.add_parser("train", help="train an LMPG policy (paper Alg. 1)",
                           description="Train LMPG by simultaneous gradient play with Alg. 1's data aggregation.")
    train.add_argument("--tracks", nargs="+", default=["lemniscate"], help="track names or files to train on")
    train.add_argument("--speed", default="high", help="speed setting (rules)")
    train.add_argument("--epochs", type=int, default=None, help="epochs (default configs/lmpg.yaml)")
    train.add_argument("--episodes", type=int, default=None, help="rollout episodes per epoch")
    train.add_argument("--lr", type=float, default=None, help="learning rate")
    train.add_argument("--seed", type=int, default=0)
    train.add_argument("--eval-every", type=int, default=None, help="epochs between evaluation races (0: none)")
    train.add_argument("--out", default="runs/train", help="output folder: checkpoint, metrics, TensorBoard")
    train.add_argument("--resume", default=None, help="checkpoint to continue from")
    train.add_argument("--config", default=None,
                       help="LMPG settings file (default configs/lmpg.yaml; configs/lmpg_gen.yaml for lmpg_gen)")
    train.add_argument("--quiet", action="store_true", help="no progress bar")
    train.add_argument("--time-limit-min", type=float, default=None,
                       help="stop after the epoch that reaches this wall time, minutes")
    tour = sub.add_parser("tournament", help="round robin of planners over tracks and sampled starts",
                          description="Every pair of players races on every track from --starts sampled starts, "
                                      "twice per start with roles swapped (paper Sec. VI). Results stream to "
                                      "OUT/races.jsonl; rerunning with the same --out resumes.")
    tour.add_argument("--players", nargs="+", required=True, metavar="PLANNER", help="two or more planners")
    tour.add_argument("--tracks", nargs="+", default=["lemniscate"], help="track names or files")
    tour.add_argument("--speed", default="high", help="speed setting: low, high, or a rules file")
    tour.add_argument("--mode", choices=["sync", "delay", "async"], default="sync", help="execution mode")
    tour.add_argument("--delays", nargs="+", default=None, metavar="A,B",
                      help="delay mode: delay pairs in seconds for (first, second) player of each pair, a sweep")
    tour.add_argument("--compute-scale", type=float, default=1.0, help="async mode: scale measured compute times")
    tour.add_argument("--starts", type=int, default=20, help="sampled starts per track (two races each)")
    tour.add_argument("--laps", type=int, default=None, help="laps per race (default: the rules')")
    tour.add_argument("--seed", type=int, default=0, help="seed of the first start (start k uses seed + k)")
    tour.add_argument("--planner-config", default=None,
                      help="planner settings file for every race (default configs/planner.yaml): an ablation")
    tour.add_argument("--workers", type=int, default=os.cpu_count() or 1, help="processes (default: all cores)")
    tour.add_argument("--backend", choices=["local", "dask"], default="local",
                      help="local process pool, or Dask distributed (a 127.0.0.1 cluster, or --address)")
    tour.add_argument("--address", default=None, help="dask: scheduler to join, tcp://HOST:PORT")
    tour.add_argument("--out", required=True, help="tournament folder")
    tour.add_argument("--traces", type=int, default=1, help="starts per pair and track that keep trajectories")
    tour.add_argument("--quiet", action="store_true", help="no progress bar")
    tour.add_argument("--record", action="store_true",
                      help="keep one MCAP recording per race in OUT/recordings (off by default, for speed)")
    report = sub.add_parser("report", help="Markdown report and plots of a tournament folder",
                            description="Write DIR/report.md and the plots (win rates by reason, delay sweep, "
                                        "solve times, trajectory overlays) of a tournament folder.")
    report.add_argument("folder", help="a tournament folder (with races.jsonl)")
    report.add_argument("--claims", default=None, help="YAML list of the paper's claims to set beside ours")
    report.add_argument("--title", default=None)
    add_replay_parser(sub)
    return parser


def _report(args) -> int:
    from groundstation.report import write_report

    try:
        path = write_report(args.folder, args.claims, args.title)
    except (FileNotFoundError, KeyError, ValueError) as exc:
        print(f"groundstation report: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    print(f"wrote {path}")
    return 0


def _tournament(args) -> int:
    from groundstation.outputs import write_json_atomic
    from groundstation.tournament import plan_tournament, run_tournament, summary_dict, summary_table
    from planners.config import ConfigError
    from planners.planner_config import load_planner_config
    from planners.registry import is_planner_name, planner_names
    from planners.rules import load_rules
    from planners.track import load_track

    def fail(message: str) -> int:
        print(f"error: {message}", file=sys.stderr)
        return EXIT_USAGE

    unknown = [p for p in args.players if not is_planner_name(p)]
    if unknown:
        return fail(f"unknown planner(s) {unknown}; known planners: {', '.join(planner_names())} "
                    "(or lmpg@CHECKPOINT)")
    try:
        delays = [(0.0, 0.0)]
        if args.delays:
            if args.mode != "delay":
                return fail("--delays needs --mode delay")
            delays = [tuple(float(x) for x in item.split(",")) for item in args.delays]
            if any(len(d) != 2 for d in delays):
                return fail("--delays expects pairs A,B (seconds)")
        tasks = plan_tournament(args.players, args.tracks, args.speed, args.mode, args.starts, args.seed, args.laps,
                                delays, args.compute_scale, args.planner_config)
        for track in set(args.tracks):
            load_track(track)
        load_rules(args.speed)
        if args.planner_config is not None:
            load_planner_config(args.planner_config)     # a bad file fails here, not in every worker
    except (ValueError, KeyError, FileNotFoundError, ConfigError) as exc:
        return fail(str(exc))
    if args.address and args.backend != "dask":
        return fail("--address needs --backend dask")
    rows = run_tournament(tasks, args.out, args.workers, progress=not args.quiet, backend=args.backend,
                          address=args.address, traces_per_track=args.traces, record=args.record)
    by = ("track",) + (("delays_s",) if args.mode == "delay" else ())
    print(summary_table(rows, by))
    print()
    print(summary_table(rows))
    write_json_atomic(os.path.join(args.out, "summary.json"),
                      {"by_track": summary_dict(rows, by), "overall": summary_dict(rows)})
    print(f"\n{len(rows)} races in {args.out}/races.jsonl; summary in {args.out}/summary.json")
    return 0


def main(argv: list[str] | None = None) -> int:
    _configure_threads()
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command == "race":
        return _race(args)
    if args.command == "report":
        return _report(args)
    if args.command == "tournament":
        return _tournament(args)
    if args.command == "train":
        from groundstation.train import main_train

        return main_train(args)
    if args.command == "replay":
        from groundstation.recording.commands import run_replay

        return run_replay(args)
    parser.error(f"unknown command {args.command}")
    return EXIT_USAGE


def _race(args) -> int:
    from groundstation.outputs import result_dict, summary_table, write_json_atomic
    from groundstation.plots import plot_trajectories
    from groundstation.race import RaceSetup, run_race
    from groundstation.recording.commands import race_recorder
    from planners.config import ConfigError
    from planners.registry import is_planner_name, planner_names
    from sim_hil.execution import ExecutionMode

    def fail(message: str) -> int:
        print(f"groundstation race: error: {message}", file=sys.stderr)
        return EXIT_USAGE

    unknown = [p for p in args.players if not is_planner_name(p)]
    if unknown:
        return fail(f"unknown planner {unknown[0]!r}; known planners: {', '.join(planner_names())} "
                    "(or lmpg@CHECKPOINT)")
    if len(args.players) > 2:
        return fail(f"a race has one or two players, got {len(args.players)}")
    fast_only = [flag for flag, value in (("--mode", args.mode), ("--delay", args.delay or None),
                                          ("--compute-scale", args.compute_scale), ("--noise", args.noise))
                 if value is not None]
    if args.world != "fast" and fast_only:
        return fail(f"{', '.join(fast_only)} apply to the fast world (a simulated clock); a {args.world} race runs "
                    "on the wall clock, asynchronous by nature: add --world fast")
    try:
        delays = _parse_delays(args.delay, args.players)
        kind = args.mode or "sync"
        if args.delay and kind != "delay":
            return fail("--delay needs --mode delay")
        mode = ExecutionMode(kind, delays, 1.0 if args.compute_scale is None else args.compute_scale)
        if args.laps is not None and args.laps < 1:
            return fail(f"--laps must be >= 1, got {args.laps}")
        setup = RaceSetup(tuple(args.players), args.track, args.speed, mode, args.seed, args.swap, args.laps,
                          args.noise, args.planner_config, args.world_config)
    except ValueError as exc:
        return fail(str(exc))
    clock = mode.kind if args.world == "fast" else args.world
    default_out = Path("runs") / f"{Path(args.track).stem}-{Path(args.speed).stem}-{clock}-seed{args.seed}"
    out = Path(args.out) if args.out else default_out
    if args.world != "fast":
        from groundstation.hil_cli import race_hil

        return race_hil(args, setup, out, fail)
    ticker = _Ticker(args.players, enabled=not args.quiet)
    try:
        recorder, _ = race_recorder(args, out)
    except (ConfigError, OSError) as exc:
        return fail(str(exc))
    try:
        outcome = run_race(setup, on_tick=ticker, recorder=recorder)
    except (ConfigError, FileNotFoundError) as exc:
        return fail(str(exc))
    finally:
        if recorder is not None:
            recorder.close()
    ticker.close()
    write_json_atomic(out / "result.json", result_dict(outcome))
    outcome.log.save(out / "trajectories.npz")
    title = f"{outcome.track.name}, {outcome.rules.speed} speed, {setup.mode.kind}, seed {setup.seed}"
    plot_trajectories(outcome.track, outcome.log.t, outcome.log.p, outcome.result, list(args.players),
                      out / "trajectories.png", title)
    print(summary_table(outcome))
    print(f"Wrote {out / 'result.json'}, {out / 'trajectories.png'} and {out / 'trajectories.npz'}"
          + (f"; the recording {out / 'race.mcap'} (open it in Foxglove, or: groundstation replay)"
             if args.record else ""))
    return 0


class _Ticker:
    """Live progress line on stderr: a rewritten line on a terminal, a line every 10 s of race time otherwise."""

    def __init__(self, names: list[str], enabled: bool = True):
        self.names = names
        self.enabled = enabled
        self.tty = sys.stderr.isatty()
        self._last_wall = 0.0
        self._last_t = -1e9
        self._printed = False

    def __call__(self, t, referee, world, events) -> None:
        if not self.enabled:
            return
        now = time.monotonic()
        if self.tty and now - self._last_wall < 0.25:
            return
        if not self.tty and t - self._last_t < 10.0:
            return
        self._last_wall, self._last_t = now, t
        parts = [f"t={t:6.1f} s"]
        for i, name in enumerate(self.names):
            role = "A" if (len(self.names) == 2 and i == referee.attacker) else ("D" if len(self.names) == 2 else "")
            speed = float((world.velocities[i] ** 2).sum() ** 0.5)
            parts.append(f"P{i} {name}[{role}] lap {referee.laps_completed(i)}/{referee.rules.laps} "
                         f"{referee.progress_past_start(i):6.1f} m {speed:4.2f} m/s")
        if len(self.names) == 2:
            parts.append(f"overtakes {referee.overtakes}")
        line = " | ".join(parts)
        if self.tty:
            sys.stderr.write("\r" + line[:160].ljust(160))
        else:
            sys.stderr.write(line + "\n")
        sys.stderr.flush()
        self._printed = True

    def close(self) -> None:
        if self.enabled and self.tty and self._printed:
            sys.stderr.write("\n")


if __name__ == "__main__":
    sys.exit(main())
