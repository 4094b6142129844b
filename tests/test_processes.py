"""groundstation.processes: the niceness and real-time priority of the groundstation's own threads during a race."""

from __future__ import annotations

import os
import resource
import threading

import pytest

from groundstation.processes import niceness, realtime_threads


def _thread_niceness() -> dict[int, int]:
    return {int(tid): os.getpriority(os.PRIO_PROCESS, int(tid)) for tid in os.listdir("/proc/self/task")}


class _Threads:
    """Two idle threads: ``early`` started now, ``late`` by :meth:`start_late` (inside the block under test);
    ``seen`` maps each name to its kernel thread id once it runs."""

    def __init__(self):
        self.stop = threading.Event()
        self.seen: dict[str, int] = {}
        self.early = threading.Thread(target=self._worker, args=("early",), daemon=True)
        self.late = threading.Thread(target=self._worker, args=("late",), daemon=True)
        self.early.start()

    def _worker(self, name: str) -> None:
        self.seen[name] = threading.get_native_id()
        self.stop.wait(10.0)

    def start_late(self) -> set[int]:
        """Start ``late`` and wait until both run; their thread ids."""
        self.late.start()
        while "late" not in self.seen or "early" not in self.seen:
            self.stop.wait(0.01)
        return {self.seen["early"], self.seen["late"]}

    def close(self) -> None:
        self.stop.set()
        self.early.join()
        if self.late.ident is not None:     # started
            self.late.join()


def test_niceness_reaches_every_thread_and_is_undone():
    """Inside the block every thread of the process, one started before it and one started inside it, runs at
    the value (read back per thread from the kernel); after it, each is back at the main thread's old value.
    A raise (+3) needs no privilege; going back down does, and is then checked too."""
    before = os.getpriority(os.PRIO_PROCESS, 0)
    threads = _Threads()
    try:
        with niceness(before + 3) as warning:
            assert warning == ""
            ids = threads.start_late()
            inside = _thread_niceness()
            assert set(inside.values()) == {before + 3}, inside
            assert ids <= set(inside)
        if os.geteuid() == 0:   # lowering the niceness back needs the privilege (CI has it)
            after = _thread_niceness()
            assert set(after.values()) == {before}, after
    finally:
        threads.close()


def _thread_scheduling() -> dict[int, tuple[int, int]]:
    return {int(tid): (os.sched_getscheduler(int(tid)), os.sched_getparam(int(tid)).sched_priority)
            for tid in os.listdir("/proc/self/task")}


@pytest.mark.skipif(os.geteuid() != 0 and resource.getrlimit(resource.RLIMIT_RTPRIO)[0] < 5,
                    reason="no real-time privilege here")
def test_realtime_threads_reaches_every_thread_and_is_undone():
    """``groundstation_priority``: inside the block every thread, one started before it and one inside it, runs at
    SCHED_FIFO 5 (read back per thread from the kernel); after it each is back at its own scheduling (the one
    started inside at normal scheduling); 0 leaves the scheduling alone."""
    threads = _Threads()
    normal = (os.SCHED_OTHER, 0)
    try:
        before = _thread_scheduling()
        with realtime_threads(0) as warning:
            assert warning == "" and _thread_scheduling() == before
        with realtime_threads(5) as warning:
            assert warning == ""
            ids = threads.start_late()
            inside = _thread_scheduling()
            assert set(inside.values()) == {(os.SCHED_FIFO, 5)}, inside
            assert ids <= set(inside)
        after = _thread_scheduling()
        assert all(after[t] == before.get(t, normal) for t in after), (before, after)
        assert after[threads.seen["late"]] == normal
    finally:
        threads.close()
