"""``onboard run --drone NAME ...``: the drone computer's process (see :mod:`onboard.node`).

Exit codes: 0 after SIGINT/SIGTERM, 2 for bad arguments or a bad config file (file, field and reason).
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import sys


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="onboard", description="The drone computer: EKF, geometric + INDI "
                                     "control, safety; MAVLink to the flight controller, Zenoh to the stack.")
    sub = parser.add_subparsers(dest="command", required=True)
    run = sub.add_parser("run", help="fly one drone until SIGINT/SIGTERM")
    run.add_argument("--drone", required=True, help="drone name (its Zenoh keys race/<drone>/...; its mocap body)")
    run.add_argument("--config", default=None, help="onboard settings (default configs/onboard.yaml)")
    run.add_argument("--vehicle", default=None, help="vehicle model file or name (default: the config's)")
    run.add_argument("--fc-port", type=int, required=True, help="UDP port of the flight controller")
    run.add_argument("--port", type=int, required=True, help="local UDP port for the flight controller link")
    run.add_argument("--fc-host", default="127.0.0.1", help="flight controller address")
    run.add_argument("--zenoh-listen", action="append", default=[], metavar="ENDPOINT")
    run.add_argument("--zenoh-connect", action="append", default=[], metavar="ENDPOINT")
    run.add_argument("--zenoh-config", default=None, metavar="PATH",
                     help="Zenoh config file (default configs/zenoh/peer.json5; tools/zenoh_secure.py writes "
                          "authenticated ones)")
    run.add_argument("--metrics", default=None, help="write loop and latency metrics (JSON) here on exit")
    run.add_argument("--clock-offset-s", type=float, default=0.0, metavar="SECONDS",
                     help="testing: run this process on its monotonic clock plus SECONDS, as a drone computer with a "
                          "clock of its own (its offset to the ground clock is measured and corrected; default 0)")
    run.add_argument("--clock-rate-ppm", type=float, default=0.0, metavar="PPM",
                     help="testing: and that clock runs PPM parts per million faster than the monotonic clock (its "
                          "rate difference to the ground clock is measured and corrected; default 0)")
    return parser


def set_realtime(priority: int) -> str:
    """SCHED_FIFO at ``priority`` for the calling thread (0: normal scheduling); a message if refused."""
    try:
        if priority > 0:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
        elif os.sched_getscheduler(0) != os.SCHED_OTHER:
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    except (PermissionError, OSError, AttributeError) as exc:
        return f"real-time priority {priority} refused ({exc}); running with normal scheduling"
    return ""


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    from onboard import protocol as P
    from onboard.config import ConfigError
    from onboard.settings import load_onboard_config, load_vehicle_model

    def fail(message: str) -> int:
        print(f"onboard run: error: {message}", file=sys.stderr)
        return 2

    try:
        P.check_name(args.drone)
        cfg = load_onboard_config(args.config)
        vehicle = load_vehicle_model(args.vehicle or cfg.vehicle)
    except (ConfigError, FileNotFoundError, ValueError) as exc:
        return fail(str(exc))
    for name in ("fc_port", "port"):
        if not 1024 <= getattr(args, name) <= 65535:
            return fail(f"--{name.replace('_', '-')} must be in 1024..65535")
    if not abs(args.clock_offset_s) <= 1e6:
        return fail("--clock-offset-s must be a finite number of seconds within +-1e6")
    if not abs(args.clock_rate_ppm) <= 1e4:
        return fail("--clock-rate-ppm must be a finite number within +-10000")
    # Zenoh's runtime threads (started with the session) and callback threads (started with each subscriber)
    # inherit the scheduling of the thread that creates them: create them at zenoh_thread_priority, then put
    # this (the loop's) thread at scheduling_priority.
    # Import everything first: seconds of module loading at a real-time priority would starve every other
    # real-time process on the machine (another drone's loop on a HIL machine).
    import zenoh  # noqa: F401

    from onboard.mavlink_link import FlightControllerLink
    from onboard.node import OnboardNode

    loop_priority = cfg.loop.scheduling_priority
    warning = set_realtime(cfg.loop.zenoh_thread_priority or loop_priority)

    try:
        link = FlightControllerLink(args.port, args.fc_port, args.fc_host, max_accel_mps2=cfg.link.imu_max_accel_mps2,
                                    max_rate_radps=cfg.link.imu_max_rate_radps,
                                    max_rotor_radps=cfg.link.max_rotor_radps)
    except OSError as exc:
        return fail(f"cannot bind UDP port {args.port}: {exc}")
    try:
        session = P.open_session(args.zenoh_listen, args.zenoh_connect, args.zenoh_config)
    except Exception as exc:  # zenoh raises its own error type for a bad config file
        link.close()
        return fail(f"Zenoh session: {exc}")
    node = OnboardNode(args.drone, cfg, vehicle, link, session, round(args.clock_offset_s * 1e9),
                        args.clock_rate_ppm * 1e-6)
    warning = warning or set_realtime(loop_priority)
    if warning:
        print(f"onboard run: warning: {warning}", file=sys.stderr)

    def on_signal(signum, frame):
        node.request_stop()

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    print(f"onboard run: {args.drone} up (fc {args.fc_host}:{args.fc_port}, local :{args.port})", file=sys.stderr,
          flush=True)
    try:
        node.run()
    finally:
        if args.metrics:
            with open(args.metrics, "w") as fh:
                json.dump(node.metrics(), fh, indent=2)
        node.close()
        link.close()
        session.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
