"""Coverage-guided fuzzing with atheris (libFuzzer for Python) of every input the drone and the groundstation
decode (issue 8): the wire protocol's decoders, the onboard's MAVLink handler, the emulated flight controller's.

Each target runs the properties of :mod:`tools.fuzz_targets` on every input; a violated property or an
exception is a finding (libFuzzer writes the input to ``crash-<sha1>`` in the working folder and exits
non-zero). The seed corpus is one valid message of each kind.

    python -m tools.fuzz_atheris protocol -runs=200000          # libFuzzer flags after the target
    python -m tools.fuzz_atheris onboard_mavlink -max_total_time=600
    python -m tools.fuzz_atheris flight_controller -runs=100000

Targets: ``protocol`` (bytes -> every decoder of onboard/protocol.py), ``onboard_mavlink`` (a datagram ->
FlightControllerLink.handle_datagram), ``flight_controller`` (a datagram -> the emulated flight controller's
handle_datagram, then one control tick). Inputs for the MAVLink targets are a raw datagram, or (first byte
odd) a valid-CRC frame built from the fuzzer's floats, so that the value checks behind the CRC are reached.
"""

from __future__ import annotations

import os
import socket
import struct
import sys
import tempfile
from pathlib import Path

import atheris
import numpy as np

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import common as mavlink

# coverage feedback from our own code only (instrumenting numpy too makes start-up take seconds, not the runs)
with atheris.instrument_imports(include=["onboard", "sim_hil"]):
    from onboard import mavlink_link
    from onboard import protocol as P
    from sim_hil import flight_controller

from tools import fuzz_targets as T

TARGETS = ("protocol", "onboard_mavlink", "flight_controller")


def _seed_messages() -> list[bytes]:
    z, q = np.zeros(3), np.array([1.0, 0.0, 0.0, 0.0])
    return [
        P.MocapPose(1, np.array([0.1, 0.2, 1.0]), q, 1).encode(),
        P.StateEstimate(1, z, z, z, q, z, 0.01, P.FlightMode.HOVER, P.StateFlag(0), 0, P.CommandResult.ACCEPTED,
                        1).encode(),
        P.Reference(1, 0.1, np.zeros((3, 3)), np.zeros((3, 3)), np.zeros((3, 3)), np.zeros((2, 3))).encode(),
        P.Command(P.CommandKind.LAND, 1, z, 0.0, 0.0, 1).encode(),
        P.Roles(1, 0, P.RaceState.RUNNING, 0, (0.0, 1.0), (0, 0), 1).encode(),
    ]


def _floats(fdp, n: int) -> list[float]:
    """``n`` float32 values, any bit pattern (NaN, infinities, denormals, huge) from the fuzzer's bytes."""
    raw = fdp.ConsumeBytes(4 * n).ljust(4 * n, b"\0")
    return list(struct.unpack(f"<{n}f", raw))


def _protocol():
    def one(data: bytes) -> None:
        T.decode_all_ways(data)
    return one, _seed_messages()


def _free_udp_ports(n: int) -> list[int]:
    from groundstation.processes import free_ports

    return free_ports(n, socket.SOCK_DGRAM)


def _onboard_mavlink():
    fc_port, port = _free_udp_ports(2)
    link = mavlink_link.FlightControllerLink(port, fc_port)
    fc = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)

    def one(data: bytes) -> None:
        if data and data[0] & 1:
            fdp = atheris.FuzzedDataProvider(data[1:])
            if fdp.ConsumeBool():
                datagram = fc.highres_imu_encode(fdp.ConsumeIntInRange(0, 2**40), *_floats(fdp, 9), 0, 0, 0, 0,
                                                 0b111111).pack(fc)
            else:
                datagram = fc.actuator_output_status_encode(1000, 4, _floats(fdp, 4) + [0.0] * 28).pack(fc)
        else:
            datagram = data
        T.check_onboard_sample(link, link.handle_datagram(datagram, 1_000_000_000))
    seeds = [fc.heartbeat_encode(2, 3, 0, 0, 4).pack(fc),
             fc.highres_imu_encode(1000, 0, 0, -9.8, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0b111111).pack(fc)]
    return one, seeds


def _flight_controller():
    from sim_hil.hil_config import load_emulator_config, load_vehicle
    from sim_hil.quadrotor import Quadrotor

    cfg = load_emulator_config()
    vehicle = load_vehicle(cfg.vehicle)
    fc_port, comp_port = _free_udp_ports(2)
    quad = Quadrotor(vehicle, np.array([0.0, 0.0, 1.0]), 0.0)
    quad.on_ground = False
    fc = flight_controller.FlightControllerEmulator("d0", quad, vehicle, cfg.flight_controller, cfg.imu, fc_port,
                                                    comp_port, np.random.default_rng(0), lambda *a: None)
    comp = mavlink.MAVLink(None, srcSystem=1, srcComponent=mavlink.MAV_COMP_ID_ONBOARD_COMPUTER)
    clock = [1_000_000_000]

    def one(data: bytes) -> None:
        if data and data[0] & 1:
            fdp = atheris.FuzzedDataProvider(data[1:])
            kind = fdp.ConsumeIntInRange(0, 2)
            if kind == 0:
                datagram = comp.set_actuator_control_target_encode(0, 0, 1, 1, _floats(fdp, 8)).pack(comp)
            elif kind == 1:
                datagram = comp.set_attitude_target_encode(0, 1, 1, fdp.ConsumeIntInRange(0, 255),
                                                           [1.0, 0.0, 0.0, 0.0], *_floats(fdp, 4)).pack(comp)
            else:
                datagram = comp.command_long_encode(1, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0,
                                                    *_floats(fdp, 2), 0, 0, 0, 0, 0).pack(comp)
        else:
            datagram = data
        clock[0] += 2_000_000
        fc.handle_datagram(datagram, clock[0])
        fc.last_command_ns = clock[0]          # keep the watchdog from cutting: every input reaches the motors
        fc.tick(2_000_000, clock[0])
        T.check_flight_controller(fc, quad)
        quad.p[:] = (0.0, 0.0, 1.0)            # keep the body in a sane state for the next input
        quad.v[:] = 0.0
    seeds = [comp.set_actuator_control_target_encode(0, 0, 1, 1, [0.5] * 8).pack(comp),
             comp.command_long_encode(1, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0).pack(comp)]
    return one, seeds


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] not in TARGETS:
        print(f"usage: python -m tools.fuzz_atheris {{{'|'.join(TARGETS)}}} [libFuzzer flags]", file=sys.stderr)
        return 2
    target, flags = argv[0], argv[1:]
    one, seeds = {"protocol": _protocol, "onboard_mavlink": _onboard_mavlink,
                  "flight_controller": _flight_controller}[target]()
    corpus = Path(tempfile.mkdtemp(prefix=f"fuzz-{target}-"))
    for k, s in enumerate(seeds):
        (corpus / f"seed{k}").write_bytes(s)
        (corpus / f"seed{k}-odd").write_bytes(b"\x01" + s)
    atheris.Setup([sys.argv[0], *flags, str(corpus)], one)
    atheris.Fuzz()          # exits the process: 0 when the runs are done, non-zero on a finding
    return 0


if __name__ == "__main__":
    sys.exit(main())
