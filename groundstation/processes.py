"""Child processes of a HIL race (emulator, onboard per drone, planner nodes) and the loopback ports they use.

Every process started through :class:`ProcessGroup` is stopped by its PID and waited for: ``stop_all`` sends
SIGINT, then SIGTERM, then SIGKILL, each after a timeout; the group is a context manager, so an error or a
Ctrl-C in the groundstation still ends them. Children run in their own session (a Ctrl-C at the terminal
reaches only the groundstation, which lands the drones first) and get SIGTERM from the kernel if the
groundstation itself dies (``PR_SET_PDEATHSIG``), so none is ever left behind.
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

_PR_SET_PDEATHSIG = 1
try:  # resolved here, in the parent: the child between fork and exec must not load libraries
    _PRCTL = ctypes.CDLL(None, use_errno=True).prctl
except (OSError, AttributeError):
    _PRCTL = None


def _child_setup() -> None:  # runs in the child between fork and exec
    if _PRCTL is not None:
        _PRCTL(_PR_SET_PDEATHSIG, int(signal.SIGTERM))


def die_with_parent(parent_pid: int) -> None:
    """In a worker process (a pool's initializer): SIGTERM from the kernel when the process that started it dies,
    and exit now if it is already gone (re-parented before this ran). A tournament or a training run killed
    with SIGKILL used to leave its pool's workers running. Linux only; elsewhere a no-op."""
    if _PRCTL is None:
        return
    _PRCTL(_PR_SET_PDEATHSIG, int(signal.SIGTERM))
    if os.getppid() != parent_pid:
        os._exit(1)


def _thread_ids() -> list[int]:
    """The kernel thread ids of this process's threads now (Linux schedules each on its own)."""
    return [int(tid) for tid in os.listdir("/proc/self/task")]


@contextlib.contextmanager
def niceness(value: int):
    """Every thread of this process at niceness ``value`` inside the block, then back to the main thread's value
    before it. On Linux niceness belongs to each thread (a thread inherits its creator's when it starts), so every
    thread listed in ``/proc/self/task`` is set, and threads started inside the block inherit it; child processes
    started inside it would too. Yields '' or, if the system refused (no privilege to lower it), a warning: the
    block then runs at the old niceness."""
    before = os.getpriority(os.PRIO_PROCESS, 0)

    def set_all(v: int) -> None:
        for tid in _thread_ids():
            with contextlib.suppress(ProcessLookupError):   # a thread that ended meanwhile
                os.setpriority(os.PRIO_PROCESS, tid, v)

    warning = ""
    try:
        if value != before:
            set_all(value)
    except (OSError, ValueError) as exc:
        warning = f"niceness {value} refused ({exc}); running at {before}"
        with contextlib.suppress(OSError):
            set_all(before)
    try:
        yield warning
    finally:
        if value != before and not warning:
            with contextlib.suppress(OSError):
                set_all(before)


@contextlib.contextmanager
def realtime_threads(priority: int):
    """Every thread of this process at SCHED_FIFO ``priority`` inside the block (0: leave the scheduling alone),
    then each back to the scheduling it had (a thread started inside the block, which inherits the priority, to
    normal scheduling). Yields '' or, if the system refused (no real-time privilege), a warning: the block then runs
    as before."""
    if priority <= 0:
        yield ""
        return

    before: dict[int, tuple[int, os.sched_param]] = {}
    for tid in _thread_ids():
        with contextlib.suppress(ProcessLookupError):   # a thread that ended meanwhile
            before[tid] = (os.sched_getscheduler(tid), os.sched_getparam(tid))

    def restore() -> None:
        for tid in _thread_ids():
            with contextlib.suppress(ProcessLookupError, OSError):
                os.sched_setscheduler(tid, *before.get(tid, (os.SCHED_OTHER, os.sched_param(0))))

    warning = ""
    try:
        for tid in _thread_ids():
            with contextlib.suppress(ProcessLookupError):
                os.sched_setscheduler(tid, os.SCHED_FIFO, os.sched_param(priority))
    except (OSError, AttributeError) as exc:
        warning = f"real-time priority {priority} refused ({exc}); running with normal scheduling"
        restore()
    try:
        yield warning
    finally:
        if not warning:
            restore()


def free_ports(n: int, kind: int = socket.SOCK_STREAM) -> list[int]:
    """``n`` distinct ports that are free on 127.0.0.1 now (TCP or UDP, all held open while choosing)."""
    socks = []
    try:
        for _ in range(n):
            s = socket.socket(socket.AF_INET, kind)
            s.bind(("127.0.0.1", 0))
            socks.append(s)
        return [s.getsockname()[1] for s in socks]
    finally:
        for s in socks:
            s.close()


@dataclass
class Child:
    name: str
    proc: subprocess.Popen
    log_path: Path | None

    @property
    def pid(self) -> int:
        return self.proc.pid

    def alive(self) -> bool:
        return self.proc.poll() is None

    def cpu_seconds(self) -> float | None:
        """User + system CPU time so far (Linux /proc), s."""
        try:
            fields = Path(f"/proc/{self.pid}/stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            return None
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")

    def log_tail(self, chars: int = 2000) -> str:
        if self.log_path is None or not self.log_path.exists():
            return ""
        return self.log_path.read_text(errors="replace")[-chars:]


class ProcessGroup:
    """Starts children and guarantees they are gone when it closes."""

    def __init__(self, log_dir: Path | None = None, stop_timeout_s: float = 5.0):
        self.log_dir = Path(log_dir) if log_dir is not None else None
        self.stop_timeout_s = stop_timeout_s
        self.children: list[Child] = []
        if self.log_dir is not None:
            self.log_dir.mkdir(parents=True, exist_ok=True)

    def start(self, name: str, argv: list[str], env: dict | None = None) -> Child:
        log_path = self.log_dir / f"{name}.log" if self.log_dir is not None else None
        out = open(log_path, "w") if log_path is not None else subprocess.DEVNULL
        full_env = dict(os.environ, PYTHONUNBUFFERED="1", **(env or {}))
        try:
            proc = subprocess.Popen(argv, stdout=out, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                    env=full_env, start_new_session=True, preexec_fn=_child_setup)
        finally:
            if out is not subprocess.DEVNULL:
                out.close()
        child = Child(name, proc, log_path)
        self.children.append(child)
        return child

    def python(self, name: str, module: str, args: list[str], env: dict | None = None) -> Child:
        """Start ``python -m module args`` with this interpreter."""
        return self.start(name, [sys.executable, "-m", module, *args], env)

    def check_alive(self) -> None:
        """Raise if a child has exited (with its log's tail)."""
        for child in self.children:
            if not child.alive():
                raise RuntimeError(f"process {child.name} (pid {child.pid}) exited with code "
                                   f"{child.proc.returncode}:\n{child.log_tail()}")

    def stop(self, child: Child) -> int | None:
        """SIGINT, SIGTERM, SIGKILL in turn until the child is gone; its exit code. A stopped child (SIGSTOP,
        a debugger) gets SIGCONT after each signal, or it would sit on SIGINT and SIGTERM until the SIGKILL."""
        for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGKILL):
            if child.proc.poll() is not None:
                break
            with contextlib.suppress(ProcessLookupError):
                child.proc.send_signal(sig)
                child.proc.send_signal(signal.SIGCONT)
            with contextlib.suppress(subprocess.TimeoutExpired):
                child.proc.wait(timeout=self.stop_timeout_s)
        return child.proc.wait()

    def stop_all(self) -> dict[str, int | None]:
        """Stop every child (latest started first) and wait for each."""
        codes = {}
        # Signal all at once first so that shutdowns overlap, then make sure of each.
        for child in self.children:
            if child.alive():
                with contextlib.suppress(ProcessLookupError):
                    child.proc.send_signal(signal.SIGINT)
                    child.proc.send_signal(signal.SIGCONT)
        deadline = time.monotonic() + self.stop_timeout_s
        for child in reversed(self.children):
            with contextlib.suppress(subprocess.TimeoutExpired):
                child.proc.wait(timeout=max(0.0, deadline - time.monotonic()))
            codes[child.name] = self.stop(child)
        return codes

    def __enter__(self) -> ProcessGroup:
        return self

    def __exit__(self, *exc) -> None:
        self.stop_all()
