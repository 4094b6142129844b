"""The emulated flight controller's watchdog judges only after reading its link: an emulator that stays behind
(its ticks take longer than the IMU period, as on a loaded machine) still reads the commands a companion keeps
sending, and does not cut the motors of a drone that is being commanded. A real emulator and a real MAVLink
link over UDP on loopback; the slow ticks are the emulator's own integration made slower than real time."""

from __future__ import annotations

import os
import resource
import socket
import threading
import time

import numpy as np
import pytest

from groundstation.processes import free_ports
from onboard import protocol as P
from onboard.mavlink_link import FlightControllerLink
from sim_hil.emulator import DroneSpec, Emulator
from sim_hil.hil_config import load_emulator_config, load_vehicle


def test_a_commanded_drone_keeps_its_motors_while_the_emulator_catches_up():
    cfg = load_emulator_config()
    fc_port, comp_port = free_ports(2, kind=socket.SOCK_DGRAM)
    session = P.open_session()
    emu = Emulator(cfg, load_vehicle(cfg.vehicle), [DroneSpec("d0", (0.0, 0.0, 0.0), 0.0, fc_port, comp_port)],
                   session)
    companion = FlightControllerLink(comp_port, fc_port)
    period_s = 1.0 / cfg.imu.rate_hz
    integrate = emu._integrate

    def slow_integrate(*args):        # every tick takes 1.5 IMU periods: the emulator never catches up
        integrate(*args)
        time.sleep(1.5 * period_s)

    fc = emu.drones[0].fc
    stop = threading.Event()

    def command():                     # arm, then a rotor command every IMU period, as the onboard sends them
        companion.arm()
        while not stop.is_set():
            companion.send_rotors(np.full(4, 0.3), time.monotonic_ns())
            time.sleep(period_s)

    loop = threading.Thread(target=emu.run)
    sender = threading.Thread(target=command)
    try:
        loop.start()
        sender.start()
        deadline = time.monotonic() + 5
        while not fc.armed and time.monotonic() < deadline:
            time.sleep(0.01)
        assert fc.armed
        emu.lateness_ns.clear()
        emu._integrate = slow_integrate
        time.sleep(1.0)                # ten watchdog timeouts, always behind
    finally:
        stop.set()
        sender.join()
        emu.request_stop()
        loop.join(5)
        emu.close()
        companion.close()
        session.close()
    kinds = [e["kind"] for e in emu.events]
    assert "watchdog_cut" not in kinds and fc.armed, emu.events
    assert fc.commands_received > 100                         # read while behind (about 500 were sent)
    assert np.mean(emu.lateness_ns) * 1e-9 > period_s      # it was behind: ticks late on average


@pytest.mark.parametrize("realtime", [True, False])
def test_a_real_time_emulator_catches_up_above_its_priority_and_returns_to_it(realtime):
    """A loop at SCHED_FIFO ``scheduling_priority`` that stalled (one tick took 30 IMU periods, as when the machine
    stopped it) runs the ticks it owes at ``catch_up_priority`` (what the kernel says the thread runs at, read
    during the catch-up) and is back at its own priority after; a loop that does not run real-time (refused, or
    configured off) is never raised."""
    cfg = load_emulator_config()
    assert cfg.catch_up_priority > cfg.scheduling_priority > 0
    if realtime and os.geteuid() != 0 and resource.getrlimit(resource.RLIMIT_RTPRIO)[0] < cfg.catch_up_priority:
        pytest.skip("no real-time privilege here")
    fc_port, comp_port = free_ports(2, kind=socket.SOCK_DGRAM)
    session = P.open_session()
    emu = Emulator(cfg, load_vehicle(cfg.vehicle), [DroneSpec("d0", (0.0, 0.0, 0.0), 0.0, fc_port, comp_port)],
                   session)
    period_s = 1.0 / cfg.imu.rate_hz
    integrate = emu._integrate
    seen: list[tuple[int, int]] = []      # (policy, priority) of the loop's thread at each tick
    stalled = threading.Event()

    def watched_integrate(*args):
        seen.append((os.sched_getscheduler(0), os.sched_getparam(0).sched_priority))
        if len(seen) == 50 and not stalled.is_set():
            stalled.set()
            time.sleep(30 * period_s)
        integrate(*args)

    emu._integrate = watched_integrate
    after: list[tuple[int, int]] = []

    def run():
        if realtime:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(cfg.scheduling_priority))
        emu.run()
        after.append((os.sched_getscheduler(0), os.sched_getparam(0).sched_priority))

    loop = threading.Thread(target=run)
    try:
        loop.start()
        deadline = time.monotonic() + 5
        while len(seen) < 120 and time.monotonic() < deadline:
            time.sleep(0.01)
    finally:
        emu.request_stop()
        loop.join(5)
        emu.close()
        session.close()
    own = (os.SCHED_FIFO, cfg.scheduling_priority) if realtime else (os.SCHED_OTHER, 0)
    boosted = (os.SCHED_FIFO, cfg.catch_up_priority)
    assert stalled.is_set() and len(seen) >= 120
    # on time, its own priority; the ticks owed after the stall, above it (an unrelated hiccup of this machine may
    # boost a tick elsewhere too); and its own again once caught up and when the loop ends
    assert seen.count(own) > 60
    assert boosted in seen[50:60] if realtime else boosted not in seen
    assert after == [own]
    assert emu.boosts >= 1 if realtime else emu.boosts == 0
