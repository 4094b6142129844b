"""How faithfully ``replay --publish`` reproduces recorded timing: a subscriber in another process stamps every
sample on arrival; message k is off by ``(arrival_k - arrival_0) - (log_k - log_0) / rate``, and its timing
error is that offset less the median offset (a constant delivery latency is no timing error; how much later
than the rest the first message came is reported apart).

Without a file it records a one-lap race first. Every message of the window is published (all topics).

    python -m tools.bench_replay                                   # record a race, rates 1 and 2, 0-4 s
    python -m tools.bench_replay runs/r1/race.mcap --rates 1 2 4 --start 2 --end 8 --out runs/bench_replay.json
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import struct
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import numpy as np  # noqa: E402

from groundstation.outputs import percentiles_ms, write_json_atomic  # noqa: E402


def listener(endpoint: str, count: int, out: Path) -> int:
    """Subscriber process: arrival perf_counter_ns and recorded log time of ``count`` samples, as JSON."""
    from onboard.protocol import open_session

    got: list = []
    done = threading.Event()

    def on_sample(sample) -> None:
        got.append([time.perf_counter_ns(), struct.unpack("<q", sample.attachment.to_bytes())[0]])
        if len(got) >= count:
            done.set()

    with open_session(listen=[endpoint]) as session:
        sub = session.declare_subscriber("**", on_sample)
        print("ready", flush=True)
        done.wait(120.0)
        sub.undeclare()
    out.write_text(json.dumps(got))
    return 0


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def measure(path: Path, rate: float, start: float, end: float, tmp: Path) -> dict:
    from groundstation.recording.reader import read_mcap
    from groundstation.recording.replay import PublishOptions, publish, selection

    rec = read_mcap(path)
    options = PublishOptions(rate, start, end)
    expected = selection(rec, options)
    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    out = tmp / f"arrivals_{rate}.json"
    proc = subprocess.Popen([sys.executable, "-m", "tools.bench_replay", "--listener", endpoint, str(len(expected)),
                             str(out)], stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "ready"
        publish(rec, options, [endpoint], wait_for_subscriber_s=10.0)
        proc.wait(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    got = np.array(json.loads(out.read_text()), dtype=np.int64)
    in_order = len(got) == len(expected) and [int(x) for x in got[:, 1]] == [m.log_time_ns for m in expected]
    arrival, log = got[:, 0], got[:, 1]
    offset_s = ((arrival - arrival[0]) - (log - log[0]) / rate) * 1e-9
    error_s = np.abs(offset_s - np.median(offset_s))  # a constant delivery latency is not a timing error
    span = (arrival[-1] - arrival[0]) / ((log[-1] - log[0]) / rate)
    return {"rate": rate, "messages": len(got), "in_order": in_order, "error_ms": percentiles_ms(error_s),
            "first_late_ms": round(float(-np.median(offset_s)) * 1e3, 3), "span_ratio": float(span)}


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv and argv[0] == "--listener":
        return listener(argv[1], int(argv[2]), Path(argv[3]))
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("file", nargs="?", help="a race.mcap (default: record a one-lap race first)")
    parser.add_argument("--rates", nargs="+", type=float, default=[1.0, 2.0])
    parser.add_argument("--start", type=float, default=0.0)
    parser.add_argument("--end", type=float, default=4.0)
    parser.add_argument("--out", help="write the table as JSON here")
    args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="bench_replay_") as tmp:
        path = Path(args.file) if args.file else Path(tmp) / "race.mcap"
        if not args.file:
            from groundstation.race import RaceSetup, run_race
            from groundstation.recording.recorder import mcap_recorder
            from sim_hil.execution import ExecutionMode

            print("recording a one-lap race ...", file=sys.stderr)
            run_race(RaceSetup(("mpc_cvel", "mpc_sopt"), "lemniscate", "high", ExecutionMode("sync"), 0, laps=1),
                     recorder=mcap_recorder(path))
        rows = [measure(path, rate, args.start, args.end, Path(tmp)) for rate in args.rates]
    base = rows[0]["error_ms"]["p50"]
    what = path.name if args.file else "a one-lap race"
    print(f"\nreplay --publish of {what}, {args.start}-{args.end} s, all topics; timing error per message")
    head = (f"{'rate':>5s} {'messages':>8s} {'in order':>8s} {'p50 ms':>7s} {'p90 ms':>7s} {'p99 ms':>7s} "
            f"{'max ms':>7s} {'p50 / rate-1 p50':>16s} {'span ratio':>10s} {'first late ms':>13s}")
    print(head)
    print("-" * len(head))
    for r in rows:
        e = r["error_ms"]
        print(f"{r['rate']:5g} {r['messages']:8d} {r['in_order']!s:>8s} {e['p50']:7.3f} {e['p90']:7.3f} "
              f"{e['p99']:7.3f} {e['max']:7.3f} {e['p50'] / base if base else float('nan'):16.2f} "
              f"{r['span_ratio']:10.4f} {r['first_late_ms']:13.3f}")
    if args.out:
        write_json_atomic(args.out, {"file": args.file, "start": args.start, "end": args.end, "rows": rows})
        print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
