"""The command-line side of recording: ``race --record/--view`` and ``groundstation replay``.

Exit codes of ``replay``: 0 success (``--judge``: the re-judged race agrees with the recording), 1 a
``--judge`` mismatch, 2 bad arguments or a file that cannot be read as a race recording.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

EXIT_MISMATCH = 1
EXIT_USAGE = 2


def add_race_arguments(race: argparse.ArgumentParser) -> None:
    """``race``'s recording options."""
    race.add_argument("--record", action=argparse.BooleanOptionalAction, default=True,
                      help="record the race to OUT/race.mcap (default: on)")
    race.add_argument("--view", action="store_true",
                      help="serve the race live over the Foxglove WebSocket protocol (open ws://HOST:PORT in "
                           "Foxglove); paces the race to --view-rate")
    race.add_argument("--view-host", default=None, help="live view address (default configs/recording.yaml: "
                                                        "127.0.0.1)")
    race.add_argument("--view-port", type=int, default=None, help="live view port (default 8765; 0: any free)")
    race.add_argument("--view-rate", type=float, default=None,
                      help="race seconds per wall second while viewing (0: as fast as it runs; default 1)")
    race.add_argument("--view-wait", type=float, default=None,
                      help="seconds to wait at the start for a viewer to subscribe (default 0)")
    race.add_argument("--recording-config", default=None, help="recording settings (default configs/recording.yaml)")


def add_replay_parser(sub) -> None:
    replay = sub.add_parser(
        "replay", help="summarise, re-judge, plot or re-publish a recorded race (race.mcap)",
        description="Read a race recording (complete, or cut short by a crash) and summarise it (--info, the "
                    "default), re-run the referee on it (--judge: exit 1 on a mismatch), plot it (--plot) or put "
                    "its messages back on Zenoh at their recorded timing (--publish).")
    replay.add_argument("file", help="an MCAP file written by groundstation race")
    replay.add_argument("--info", action="store_true", help="summary: duration, topics, counts, players, verdict")
    replay.add_argument("--judge", action="store_true", help="re-judge the recorded states; compare with the "
                                                             "recorded verdict and events")
    replay.add_argument("--plot", action="store_true", help="write trajectories.png and timing.png")
    replay.add_argument("--out", default=None, help="--plot: folder (default: FILE's folder/replay)")
    replay.add_argument("--repair", default=None, metavar="OUT",
                        help="write the readable part of a (cut) file to OUT as a complete, indexed MCAP file")
    replay.add_argument("--publish", action="store_true", help="re-publish the recorded messages onto Zenoh")
    replay.add_argument("--rate", type=float, default=1.0, help="--publish: speed factor (2: twice as fast)")
    replay.add_argument("--start", type=float, default=0.0, help="--publish: from this many seconds into the race")
    replay.add_argument("--end", type=float, default=None, help="--publish: up to this many seconds into the race")
    replay.add_argument("--topics", nargs="+", default=None, metavar="TOPIC", help="--publish: only these topics")
    replay.add_argument("--loop", action="store_true", help="--publish: start over at the end, until interrupted")
    replay.add_argument("--connect", nargs="+", default=None, metavar="ENDPOINT",
                        help="--publish: Zenoh endpoints to connect to (default configs/recording.yaml)")
    replay.add_argument("--listen", nargs="+", default=None, metavar="ENDPOINT",
                        help="--publish: Zenoh endpoints to listen on")
    replay.add_argument("--prefix", default=None, help="--publish: key prefix (key = prefix + topic without '/')")
    replay.add_argument("--wait", type=float, default=None,
                        help="--publish: seconds to wait for a matching subscriber before the first message")
    replay.add_argument("--recording-config", default=None, help="recording settings (default "
                                                                 "configs/recording.yaml)")


def race_recorder(args, out: Path):
    """The recorder ``race`` runs with (None if neither recording nor viewing), and its live view (or None)."""
    if not args.record and not args.view:
        return None, None
    from dataclasses import replace

    from groundstation.recording.config import load_recording_config
    from groundstation.recording.mcap_sink import McapSink
    from groundstation.recording.recorder import LATCHED_TOPICS, RaceRecorder
    from groundstation.recording.schemas import race_topics
    from planners.config import ConfigError, FieldError

    config = load_recording_config(args.recording_config)
    live_settings = config.live
    for option, field, value in (("--view-host", "host", args.view_host), ("--view-port", "port", args.view_port),
                                 ("--view-rate", "realtime_factor", args.view_rate),
                                 ("--view-wait", "wait_for_client_s", args.view_wait)):
        if value is not None:
            try:
                live_settings = replace(live_settings, **{field: value})
            except FieldError as exc:
                raise ConfigError("command line", option, exc.reason) from None
    config = replace(config, live=live_settings)
    sinks, live = [], None
    if args.record:
        sinks.append(McapSink(out / "race.mcap", config.mcap))
    if args.view:
        try:
            from groundstation.recording.live import LiveView
        except ImportError as exc:
            raise OSError(f"--view needs foxglove-sdk (pip install -e '.[view]'): {exc}") from exc
        live = LiveView(config.live, latched=LATCHED_TOPICS)
        for topic in race_topics(len(args.players)):  # advertised before any viewer can connect
            live.declare(topic)
        sinks.append(live)
        print(f"live view: open Foxglove, 'Open connection', Foxglove WebSocket ws://{config.live.host}:{live.port}",
              file=sys.stderr)
    return RaceRecorder(sinks, config), live


def run_replay(args) -> int:
    from groundstation.recording.config import load_recording_config
    from groundstation.recording.reader import NotARaceRecording, race_data, read_mcap
    from groundstation.recording.replay import PublishOptions, info, plot, publish, rejudge, rewrite
    from planners.config import ConfigError

    def fail(message: str) -> int:
        print(f"groundstation replay: error: {message}", file=sys.stderr)
        return EXIT_USAGE

    path = Path(args.file)
    if not path.is_file():
        return fail(f"no such file: {path}")
    try:
        config = load_recording_config(args.recording_config)
        options = PublishOptions(args.rate, args.start, args.end, tuple(args.topics) if args.topics else None,
                                 args.loop)
    except (ConfigError, ValueError) as exc:
        return fail(str(exc))
    rec = read_mcap(path)
    if not rec.messages and rec.error:
        return fail(f"{path} is not a readable MCAP file ({rec.error})")
    status = 0
    if args.info or not (args.judge or args.plot or args.publish or args.repair):
        print(info(rec))
    try:
        race = race_data(rec) if (args.judge or args.plot) else None
    except (NotARaceRecording, ConfigError) as exc:
        return fail(str(exc))
    if args.judge:
        try:
            report = rejudge(race)
        except ValueError as exc:
            return fail(str(exc))
        print(report.describe())
        if not report.agrees:
            status = EXIT_MISMATCH
    if args.plot:
        for p in plot(race, Path(args.out) if args.out else path.parent / "replay"):
            print(f"wrote {p}")
    if args.repair:
        if Path(args.repair).resolve() == path.resolve():
            return fail("--repair writes a new file: give another path")
        print(f"wrote {rewrite(rec, Path(args.repair), config.mcap)} messages to {args.repair}")
    if args.publish:
        replay = config.replay
        try:
            sent = publish(rec, options, args.connect or replay.connect,
                           args.listen if args.listen is not None else replay.listen,
                           replay.key_prefix if args.prefix is None else args.prefix,
                           replay.wait_for_subscriber_s if args.wait is None else args.wait)
        except KeyboardInterrupt:
            print("interrupted", file=sys.stderr)
            return status
        print(f"published {sent} messages")
    return status
