"""Bad input (issue 8): hypothesis fuzzing of every decoder in onboard/protocol.py and of both MAVLink ends
(the onboard's flight-controller link and the emulated flight controller), over real UDP sockets.

The properties are independent of the decoders' code: a decoder never raises out of :class:`Decoder`; what it
accepts satisfies the documented ranges (finite, within the protocol's bounds, unit quaternions) and decodes
again to itself after re-encoding; what it rejects is counted once. On MAVLink: a frame that fails its CRC, or
carries NaN / out-of-range values with a valid CRC, never reaches the estimator, the controller or the motors.
The properties live in :mod:`tools.fuzz_targets`; :mod:`tools.fuzz_atheris` runs the same ones under atheris's
coverage-guided libFuzzer (test_atheris_finds_nothing below runs each target briefly).
"""

from __future__ import annotations

import math
import os
import socket
import struct
import time
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from onboard import protocol as P

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import common as mavlink

from groundstation.processes import free_ports
from onboard.mavlink_link import FlightControllerLink
from sim_hil.flight_controller import FlightControllerEmulator
from sim_hil.hil_config import load_emulator_config, load_vehicle
from sim_hil.quadrotor import Quadrotor
from tests.test_protocol import _messages
from tools.fuzz_targets import check_invariants as _check_invariants
from tools.fuzz_targets import decode_all_ways as _decode_all_ways
from tools.fuzz_targets import finite_array as _finite_array

FUZZ = settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
VALID = {type(m): m.encode() for m in _messages()}


@FUZZ
@given(st.binary(max_size=4096))
def test_random_bytes_never_crash_a_decoder(payload):
    _decode_all_ways(payload)


def _mutations():
    """A valid message of some type, then byte flips, truncation, extension or a float field set to NaN/inf/huge."""
    valid = st.sampled_from(sorted(VALID.items(), key=lambda kv: kv[0].__name__)).map(lambda kv: kv[1])
    flips = st.lists(st.tuples(st.integers(0, 10_000), st.integers(0, 255)), min_size=1, max_size=8)

    def flip(buf: bytes, changes) -> bytes:
        b = bytearray(buf)
        for i, v in changes:
            b[i % len(b)] = v
        return bytes(b)

    def poison(buf: bytes, k: int, value: float) -> bytes:
        b = bytearray(buf)
        body = len(b) - P.HEADER.size
        if body >= 4:
            off = P.HEADER.size + 4 * (k % (body // 4))
            b[off:off + 4] = struct.pack("<f", value)
        return bytes(b)

    specials = st.sampled_from([math.nan, math.inf, -math.inf, 3.0e38, -1.0e6, 1.0e5])
    return st.one_of(
        st.tuples(valid, flips).map(lambda t: flip(*t)),
        st.tuples(valid, st.integers(0, 4096)).map(lambda t: t[0][: t[1] % (len(t[0]) + 1)]),
        st.tuples(valid, st.binary(min_size=1, max_size=64)).map(lambda t: t[0] + t[1]),
        st.tuples(valid, st.integers(0, 1000), specials).map(lambda t: poison(*t)),
    )


@FUZZ
@given(_mutations())
def test_mutated_messages_are_rejected_or_valid(payload):
    _decode_all_ways(payload)


def test_poisoned_floats_are_rejected_with_their_reason():
    """Every float of every valid message, set to NaN in turn: rejected as non_finite (or, for a field that is a
    bound such as a count, as range/size), never accepted and never raised."""
    for cls, buf in VALID.items():
        dec = P.Decoder(cls)
        n_floats = (len(buf) - P.HEADER.size) // 4
        for k in range(n_floats):
            b = bytearray(buf)
            off = P.HEADER.size + 4 * k
            b[off:off + 4] = struct.pack("<f", math.nan)
            msg = dec(bytes(b))
            if msg is not None:     # the 4 bytes were not a float field (ints, text): still a valid message
                _check_invariants(msg)
        assert dec.rejected_total > 0, cls.__name__
        assert set(dec.rejected) <= {"non_finite", "range", "size", "content", "type", "version"}


# ------------------------------------------------------------------------------------------------ MAVLink
def _udp_pair():
    a, b = free_ports(2, socket.SOCK_DGRAM)
    return a, b


@pytest.fixture(scope="module")
def onboard_link():
    fc_port, comp_port = _udp_pair()
    link = FlightControllerLink(comp_port, fc_port)
    sender = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    yield link, sender, comp_port
    link.close()
    sender.close()


def _deliver(sender, port: int, datagrams: list[bytes], receive) -> list:
    """Send the datagrams over loopback UDP and read until two polls in a row bring nothing."""
    for d in datagrams:
        sender.sendto(d, ("127.0.0.1", port))
    out, empty = [], 0
    deadline = time.monotonic() + 1.0
    while empty < 2 and time.monotonic() < deadline:
        time.sleep(0.001)
        got = receive(time.monotonic_ns())
        out.extend(got)
        empty = 0 if got else empty + 1
    return out


FC = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
_imu = st.floats(allow_nan=True, allow_infinity=True, width=32)


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow,
                                                                    HealthCheck.function_scoped_fixture])
@given(st.lists(st.one_of(st.binary(max_size=300),
                          st.tuples(st.lists(_imu, min_size=6, max_size=6), st.lists(_imu, min_size=4, max_size=4))
                          .map(lambda t: [FC.highres_imu_encode(1000, *t[0], 0, 0, 0, 0, 0, 0, 0, 0b111111).pack(FC),
                                          FC.actuator_output_status_encode(1000, 4, t[1] + [0.0] * 28).pack(FC)])),
                min_size=1, max_size=6))
def test_onboard_mavlink_link_never_passes_bad_values(onboard_link, items):
    """Random datagrams and valid-CRC frames with arbitrary floats: the link never raises, every IMU sample it
    passes on is finite and physically bounded, the rotor speeds it keeps are finite and within range, and every
    refused datagram is counted."""
    link, sender, port = onboard_link
    datagrams = []
    for item in items:
        datagrams.extend(item if isinstance(item, list) else [item])
    errors0, rejected0 = link.parse_errors, link.rejected_values
    samples = _deliver(sender, port, datagrams, link.receive)
    for s in samples:
        assert _finite_array(s.acc) and _finite_array(s.gyro)
        assert np.abs(s.acc).max() <= link.max_accel_mps2 and np.abs(s.gyro).max() <= link.max_rate_radps
    assert _finite_array(link.rotors) and (link.rotors >= 0).all() and (link.rotors <= P.MAX_MOTOR_RADPS).all()
    assert (link.parse_errors - errors0) + (link.rejected_values - rejected0) + len(samples) >= 1


@pytest.fixture(scope="module")
def emulated_fc():
    cfg = load_emulator_config()
    vehicle = load_vehicle(cfg.vehicle)
    fc_port, comp_port = _udp_pair()
    quad = Quadrotor(vehicle, np.array([0.0, 0.0, 1.0]), 0.0)
    quad.on_ground = False
    fc = FlightControllerEmulator("d0", quad, vehicle, cfg.flight_controller, cfg.imu, fc_port, comp_port,
                                  np.random.default_rng(0), lambda *a: None)
    sender = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    yield fc, quad, sender, fc_port
    fc.close()
    sender.close()


COMPANION = mavlink.MAVLink(None, srcSystem=1, srcComponent=mavlink.MAV_COMP_ID_ONBOARD_COMPUTER)
_any = st.floats(allow_nan=True, allow_infinity=True, width=32)


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow,
                                                                    HealthCheck.function_scoped_fixture])
@given(st.lists(st.one_of(
    st.binary(max_size=300),
    st.lists(_any, min_size=8, max_size=8).map(
        lambda c: COMPANION.set_actuator_control_target_encode(0, 0, 1, 1, c).pack(COMPANION)),
    st.tuples(st.lists(_any, min_size=3, max_size=3), _any, st.integers(0, 255)).map(
        lambda t: COMPANION.set_attitude_target_encode(0, 1, 1, t[2], [1.0, 0.0, 0.0, 0.0], *t[0], t[1])
        .pack(COMPANION)),
    st.tuples(_any, _any).map(lambda t: COMPANION.command_long_encode(
        1, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, t[0], t[1], 0, 0, 0, 0, 0).pack(COMPANION))),
    min_size=1, max_size=6))
def test_emulated_flight_controller_never_flies_bad_commands(emulated_fc, items):
    """Whatever reaches the flight controller, its rotor setpoints stay finite and within [0, omega_max] and the
    physics stays finite; nothing raises."""
    fc, quad, sender, port = emulated_fc
    for d in items:
        sender.sendto(d, ("127.0.0.1", port))
    time.sleep(0.002)
    fc.receive(time.monotonic_ns())
    fc.last_command_ns = time.monotonic_ns()
    fc.tick(2_000_000, time.monotonic_ns())
    quad.step(0.001)
    omega_max = fc.vehicle.omega_max_radps
    assert _finite_array(quad.rotor_cmd) and (quad.rotor_cmd >= 0).all() and (quad.rotor_cmd <= omega_max + 1e-6).all()
    assert _finite_array(quad.p) and _finite_array(quad.omega)
    # keep the body in a sane state for the next example
    quad.p[:] = [0.0, 0.0, 1.0]
    quad.v[:] = 0.0
    quad.omega[:] = 0.0
    quad.on_ground = False


@pytest.mark.parametrize("target", ["protocol", "onboard_mavlink", "flight_controller"])
def test_atheris_finds_nothing(target, tmp_path):
    """Coverage-guided libFuzzer (atheris) over the same properties: 10 000 inputs per target, no finding (a
    finding exits non-zero and leaves the input in a crash-* file, printed here)."""
    import subprocess
    import sys

    proc = subprocess.run([sys.executable, "-m", "tools.fuzz_atheris", target, "-runs=10000", "-seed=8"],
                          cwd=tmp_path, capture_output=True, text=True, timeout=300,
                          env={**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parent.parent)})
    crashes = sorted(tmp_path.glob("crash-*"))
    assert proc.returncode == 0 and not crashes, (proc.stderr[-3000:], [c.read_bytes() for c in crashes])
    assert "Done 10000 runs" in proc.stderr
