"""Take a fraction of every core away from everything else, as a virtual machine's host does when it throttles it.

A HIL race runs its emulator and onboards at real-time priority, so ordinary load cannot slow them: only the host
of a virtual machine can (its CPU quota stops all of the guest's cores together, for tens of milliseconds in each
period). This machine did that on 2026-12-22 (the emulator's ticks late by up to 50 ms, 26 clock slips, drones
landed on stale estimates in a CI run). ``CpuThief`` reproduces it: one process per core, pinned to it, at
SCHED_FIFO above every process of the stack, busy ``fraction`` of each ``period_s`` and asleep the rest. The bursts
of all cores start on one grid of CLOCK_MONOTONIC (multiples of ``period_s``), so they coincide as a host's quota
stops do: out of phase, a normal process would just migrate to whichever core is free and lose nothing. Needs the
privilege to set real-time priorities (root or CAP_SYS_NICE); without it, it refuses (at normal priority it would
take nothing from the real-time processes and the figures would lie).

    python -m tools.cpu_thief --fraction 0.3 --seconds 60          # by itself, beside anything
    python -m tools.bench_hil race --steal 0.3                     # the HIL benchmarks under it
"""

from __future__ import annotations

import argparse
import math
import os
import select
import signal
import subprocess
import sys
import time

PRIORITY = 50            # above the stack's real-time threads (emulator 9, onboard loops 10, Zenoh 11)
_MAX_SECONDS = 3600.0    # every thief ends by itself after this, whatever happens to its parent
_READY = "ready"         # a thief's one line on stdout once it runs pinned at real-time priority
_START_TIMEOUT_S = 10.0  # a cold interpreter on a loaded machine starts in well under this


class CpuThief:
    """Context manager: while inside, ``fraction`` (0..0.9) of every core's time is taken, in bursts of
    ``fraction * period_s`` s. The processes are stopped by PID and waited for on exit."""

    def __init__(self, fraction: float, period_s: float = 0.1, seconds: float = _MAX_SECONDS):
        if not 0.0 <= fraction <= 0.9:
            raise ValueError(f"steal fraction {fraction} must be in [0, 0.9] (a whole core would hang the machine)")
        if not 0.001 <= period_s <= 1.0:
            raise ValueError(f"steal period {period_s} s must be in [0.001, 1] s")
        self.fraction, self.period_s, self.seconds = fraction, period_s, min(seconds, _MAX_SECONDS)
        self.procs: list[subprocess.Popen] = []

    def __enter__(self) -> CpuThief:
        if self.fraction == 0.0:
            return self
        for cpu in sorted(os.sched_getaffinity(0)):
            self.procs.append(subprocess.Popen(
                [sys.executable, "-m", "tools.cpu_thief", "--fraction", str(self.fraction), "--period",
                 str(self.period_s), "--seconds", str(self.seconds), "--cpu", str(cpu), "--parent", str(os.getpid())],
                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True))
        deadline = time.monotonic() + _START_TIMEOUT_S
        for p in self.procs:       # each says when it steals; until then the caller would measure an unrobbed machine
            ready, _, _ = select.select([p.stdout], [], [], max(0.0, deadline - time.monotonic()))
            line = p.stdout.readline().strip() if ready else ""
            if line != _READY:
                message = p.stderr.read().strip() if ready else ""     # it ended: its stderr is complete
                self.__exit__(None, None, None)
                raise RuntimeError(f"cpu thief: {message or f'a thief process did not start in {_START_TIMEOUT_S} s'}")
        return self

    def __exit__(self, *exc) -> None:
        for p in self.procs:
            if p.poll() is None:
                p.send_signal(signal.SIGKILL)
        for p in self.procs:
            p.wait()
            for stream in (p.stdout, p.stderr):
                if stream is not None:
                    stream.close()
        self.procs.clear()


def _steal(fraction: float, period_s: float, seconds: float, cpu: int, parent: int | None) -> int:
    from groundstation.processes import die_with_parent

    if parent is not None:
        die_with_parent(parent)
    os.sched_setaffinity(0, {cpu})
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(PRIORITY))
    except PermissionError as exc:
        print(f"real-time priority {PRIORITY} refused ({exc}): run as root or with CAP_SYS_NICE", file=sys.stderr)
        return 2
    print(_READY, flush=True)
    busy = fraction * period_s
    end = time.monotonic() + seconds
    while True:
        start = _next_grid_point(period_s)     # the same instants on every core: see the module docstring
        if start >= end:
            return 0
        pause = start - time.monotonic()
        if pause > 0:
            time.sleep(pause)
        while time.monotonic() - start < busy:
            pass


def _next_grid_point(period_s: float) -> float:
    """The first multiple of ``period_s`` s of CLOCK_MONOTONIC after now (after a late wake-up too: a burst the
    host itself stopped is not made up)."""
    return math.floor(time.monotonic() / period_s + 1.0) * period_s


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="cpu_thief", description=__doc__.split("\n\n")[0])
    parser.add_argument("--fraction", type=float, required=True, help="share of each core taken, 0..0.9")
    parser.add_argument("--period", type=float, default=0.1, help="period of the bursts, s (default 0.1)")
    parser.add_argument("--seconds", type=float, default=60.0)
    parser.add_argument("--cpu", type=int, default=None, help="one core only (default: every core, one process each)")
    parser.add_argument("--parent", type=int, default=None, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.cpu is not None:
        return _steal(args.fraction, args.period, min(args.seconds, _MAX_SECONDS), args.cpu, args.parent)
    try:
        with CpuThief(args.fraction, args.period, args.seconds) as thief:
            for p in thief.procs:
                p.wait()
    except (ValueError, RuntimeError) as exc:
        print(f"cpu_thief: error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
