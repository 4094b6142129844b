"""What the fuzzers check (issue 8): the properties every input must keep, shared by the hypothesis tests
(tests/test_fuzz.py) and the coverage-guided atheris runs (:mod:`tools.fuzz_atheris`).

The properties are independent of the decoders' code: a decoder never raises out of
:class:`onboard.protocol.Decoder`; what it accepts satisfies the ranges the protocol documents (finite, within
its bounds, unit quaternions) and decodes again to itself after re-encoding; what it rejects is counted once
with a reason. On MAVLink, a frame with a bad CRC, or NaN / out-of-range values under a valid CRC, never
reaches the estimator, the controller or the motors.
"""

from __future__ import annotations

import numpy as np

from onboard import protocol as P

CLASSES = [P.MocapPose, P.StateEstimate, P.Reference, P.Command, P.Roles, P.RaceEventMsg, P.SimTruth, P.SimEvent,
           P.SimFault]


def finite_array(a) -> bool:
    return bool(np.isfinite(np.asarray(a, dtype=float)).all())


def check_invariants(msg) -> None:
    """What onboard/protocol.py's docstring promises about an accepted message, checked field by field."""
    for name in msg.__dataclass_fields__:
        value = getattr(msg, name)
        if isinstance(value, np.ndarray | float):
            assert finite_array(value), name
    for name, limit in (("p", P.MAX_POSITION_M), ("target", P.MAX_POSITION_M), ("v", P.MAX_SPEED_MPS)):
        if hasattr(msg, name):
            assert np.abs(getattr(msg, name)).max() <= limit * (1 + 1e-6), name
    if hasattr(msg, "q"):
        assert abs(float(np.linalg.norm(msg.q)) - 1.0) < 1e-6
    if isinstance(msg, P.Reference):
        assert 2 <= msg.knots <= P.MAX_KNOTS and 0 < msg.dt_s <= 1.0 and msg.j.shape == (msg.knots - 1, 3)
        assert np.abs(msg.a).max() <= P.MAX_ACCEL_MPS2 * (1 + 1e-6) and np.abs(msg.j).max() <= P.MAX_JERK_MPS3 * 1.001
        for t in (0.0, 0.37 * msg.duration_s, msg.duration_s + 1.0):
            assert all(finite_array(x) for x in msg.sample(t))
    if isinstance(msg, P.Roles):
        assert msg.attacker == P.NO_PLAYER or msg.attacker < len(msg.progress)


def decode_all_ways(payload: bytes) -> int:
    """Offer ``payload`` to every decoder; assert the properties; how many accepted it."""
    accepted = 0
    for cls in CLASSES:
        dec = P.Decoder(cls)
        msg = dec(payload)
        assert dec.accepted + dec.rejected_total == 1
        if msg is None:
            assert dec.last_error
            continue
        accepted += 1
        assert isinstance(msg, cls)
        check_invariants(msg)
        again = P.Decoder(cls)(msg.encode())              # accepted -> re-encodes to an accepted message
        assert again is not None and again.encode() == msg.encode()
    return accepted


def check_onboard_sample(link, sample) -> None:
    """An IMU sample the onboard's MAVLink link passed on, and the rotor speeds it keeps."""
    if sample is not None:
        assert finite_array(sample.acc) and finite_array(sample.gyro)
        assert np.abs(sample.acc).max() <= link.max_accel_mps2 and np.abs(sample.gyro).max() <= link.max_rate_radps
    assert finite_array(link.rotors) and (link.rotors >= 0).all() and (link.rotors <= P.MAX_MOTOR_RADPS).all()


def check_flight_controller(fc, quad) -> None:
    """The emulated flight controller after a command: rotor setpoints finite, within [0, omega_max]."""
    omega_max = fc.vehicle.omega_max_radps
    assert finite_array(quad.rotor_cmd) and (quad.rotor_cmd >= 0).all() and (quad.rotor_cmd <= omega_max + 1e-6).all()
    if fc.rate_setpoint is not None:
        rates, thrust = fc.rate_setpoint
        assert finite_array(rates) and 0.0 <= thrust <= 1.0
