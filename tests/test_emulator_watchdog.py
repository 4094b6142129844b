"""The emulated flight controller's watchdog judges only after reading its link: an emulator that stays behind
(its ticks take longer than the IMU period, as on a loaded machine) still reads the commands a companion keeps
sending, and does not cut the motors of a drone that is being commanded. A real emulator and a real MAVLink
link over UDP on loopback; the slow ticks are the emulator's own integration made slower than real time."""

from __future__ import annotations

import socket
import threading
import time

import numpy as np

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
