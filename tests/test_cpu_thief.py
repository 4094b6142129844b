"""tools/cpu_thief.py: it takes the share of every core it says, and leaves no process behind."""

from __future__ import annotations

import os
import resource
import time

import pytest

from tools.cpu_thief import PRIORITY, CpuThief


def _cpu_share(seconds: float) -> float:
    """CPU time this (normally scheduled) process gets over ``seconds`` of wall time, busy all along."""
    wall0, cpu0 = time.monotonic(), time.process_time()
    while time.monotonic() - wall0 < seconds:
        pass
    return (time.process_time() - cpu0) / (time.monotonic() - wall0)


@pytest.mark.skipif(os.geteuid() != 0 and resource.getrlimit(resource.RLIMIT_RTPRIO)[0] < PRIORITY,
                    reason="no real-time privilege here")
def test_the_thief_takes_its_share_of_every_core_and_its_processes_end_with_it():
    alone = _cpu_share(0.5)
    with CpuThief(0.5, period_s=0.05) as thief:
        pids = [p.pid for p in thief.procs]
        assert len(pids) == len(os.sched_getaffinity(0))
        robbed = _cpu_share(1.0)
    print(f"CPU share of a busy process: alone {alone:.2f}, beside a thief of half of every core {robbed:.2f}")
    # a ratio: what the machine's host takes meanwhile scales both; bursts out of phase across the cores let the
    # busy process migrate to the free core (0.7-0.85 before they were phase-locked)
    assert 0.3 < robbed / alone < 0.7      # 0.49-0.51 alone, 0.43-0.61 beside two busy processes
    for pid in pids:                        # stopped by PID and waited for: no such process any more
        with pytest.raises(ProcessLookupError):
            os.kill(pid, 0)


@pytest.mark.parametrize(("fraction", "period"), [(0.95, 0.1), (-0.1, 0.1), (0.5, 0.0), (0.5, 2.0)])
def test_a_thief_that_would_hang_the_machine_is_refused(fraction, period):
    with pytest.raises(ValueError):
        CpuThief(fraction, period)
