"""The wire protocol: every schema round-trips, strict decoding rejects and counts bad messages (never raises
out of a Decoder), keys are well-formed, and a Reference made from a planner's Plan samples exactly as
``Plan.sample`` (an independent implementation of the same exact integration)."""

from __future__ import annotations

import struct

import numpy as np
import pytest

from onboard import protocol as P
from planners.plan import Plan, PlanStatus

RNG = np.random.default_rng(0)


def _unit(q):
    q = np.asarray(q, float)
    return q / np.linalg.norm(q)


def _messages():
    q = _unit([0.9, 0.1, -0.2, 0.3])
    yield P.MocapPose(123_456_789, np.array([1.0, -2.0, 1.5]), q, 7)
    yield P.StateEstimate(5, np.array([1.0, 2.0, 3.0]), np.array([0.1, 0.2, 0.3]), np.array([1.0, 0.0, -1.0]), q,
                          np.array([0.5, -0.5, 0.1]), 0.01, P.FlightMode.TRACKING,
                          P.StateFlag.ESTIMATE_FRESH | P.StateFlag.AIRBORNE, 42, P.CommandResult.ACCEPTED, 9)
    n = 21
    yield P.Reference(10**12, 0.1, RNG.normal(size=(n, 3)), RNG.normal(size=(n, 3)), RNG.normal(size=(n, 3)),
                      RNG.normal(size=(n - 1, 3)), 0.5, P.ReferenceFlag.HOLD_AT_END, 10**12 + 5, 3)
    yield P.Command(P.CommandKind.GOTO, 77, np.array([1.0, 2.0, 1.5]), 0.25, 3.0, 11)
    yield P.Roles(99, 1, P.RaceState.RUNNING, 50, (12.5, 13.25), (1, 0), 4)
    yield P.RaceEventMsg(100, 3.25, "overtake", 0, "player 0 overtook player 1 (lead 0.80 m)", 5)
    yield P.RaceEventMsg(101, 9.0, "finish", None, "race time limit", 6)
    yield P.SimTruth(1, np.ones(3), np.zeros(3), q, np.array([0.1, 0.2, 0.3]), np.full(4, 1500.0),
                     P.TruthFlag.ARMED, 2)
    yield P.SimEvent(3, P.SimEventKind.CRASH, 2.5, "touchdown at 2.50 m/s", 8)
    yield P.SimFault(4, P.FaultKind.MOCAP_OUTAGE, 0.5, 1)
    yield P.ClockSync(-5_000_000_123, seq=12)                                       # a request (drone clock)
    yield P.ClockSync(-5_000_000_123, 10**12, 10**12 + 40_000, True, 12)            # its reply


def _same(a, b):
    assert type(a) is type(b)
    for name in a.__dataclass_fields__:
        x, y = getattr(a, name), getattr(b, name)
        if isinstance(x, np.ndarray):
            np.testing.assert_allclose(y, x, rtol=1e-6, atol=1e-6)  # float32 on the wire
        elif isinstance(x, float):
            assert y == pytest.approx(x, rel=1e-6, abs=1e-6)
        elif isinstance(x, tuple):
            np.testing.assert_allclose(np.asarray(y, float), np.asarray(x, float), rtol=1e-6)
        else:
            assert y == x, name


@pytest.mark.parametrize("msg", list(_messages()), ids=lambda m: type(m).__name__)
def test_every_message_round_trips_and_is_compact(msg):
    buf = msg.encode()
    assert isinstance(buf, bytes)
    _same(msg, type(msg).decode(buf))
    assert buf[0] == P.PROTOCOL_VERSION
    assert len(buf) <= 16 + 20 + 21 * 36 + 20 * 12  # a 21-knot reference is the largest here
    if isinstance(msg, P.Reference):
        assert len(buf) == 16 + 20 + 21 * 36 + 20 * 12


@pytest.mark.parametrize("msg", list(_messages()), ids=lambda m: type(m).__name__)
def test_strict_decoding_rejects_and_counts(msg):
    cls = type(msg)
    buf = msg.encode()
    dec = P.Decoder(cls)
    assert dec(buf) is not None
    assert dec(buf[:-1]) is None                                   # truncated
    assert dec(buf + b"\0") is None                                # trailing byte
    assert dec(bytes([P.PROTOCOL_VERSION + 1]) + buf[1:]) is None  # version
    other = P.MsgType.COMMAND if cls is not P.Command else P.MsgType.STATE
    assert dec(buf[:1] + bytes([other]) + buf[2:]) is None         # type
    assert dec(b"") is None and dec(b"\x01\x02") is None
    assert dec.accepted == 1
    assert dec.rejected["size"] >= 3 and dec.rejected["version"] == 1 and dec.rejected["type"] == 1
    for _ in range(50):                                            # random garbage never raises
        junk = RNG.integers(0, 256, size=int(RNG.integers(0, 300)), dtype=np.uint8).tobytes()
        dec(junk)
    assert dec.accepted + dec.rejected_total == 57


def _patch_float(buf: bytes, offset: int, value: float) -> bytes:
    return buf[:offset] + struct.pack("<f", value) + buf[offset + 4:]


def test_nan_and_out_of_range_values_are_rejected():
    pose = P.MocapPose(1, np.array([1.0, 2.0, 3.0]), np.array([1.0, 0, 0, 0])).encode()
    dec = P.Decoder(P.MocapPose)
    assert dec(_patch_float(pose, 16, float("nan"))) is None
    assert dec(_patch_float(pose, 16, float("inf"))) is None
    assert dec(_patch_float(pose, 16, 5000.0)) is None             # beyond the position bound
    assert dec(_patch_float(pose, 28, 0.5)) is None                # quaternion not unit
    assert dec.rejected == {"non_finite": 2, "range": 2}
    ref = next(m for m in _messages() if isinstance(m, P.Reference)).encode()
    dref = P.Decoder(P.Reference)
    assert dref(_patch_float(ref, 16 + 20 + 4 * 40, float("nan"))) is None
    assert dref(ref[:24] + struct.pack("<I", 0) + ref[28:]) is None              # knot spacing 0
    assert dref(ref[:24] + struct.pack("<I", 2 * 10**9) + ref[28:]) is None      # spacing beyond 1 s
    assert dref(ref[:16 + 12] + struct.pack("<H", 300) + ref[16 + 14:]) is None   # too many knots
    assert dref.rejected_total == 4 and dref.accepted == 0
    cmd = P.Command(P.CommandKind.ARM, 1).encode()
    assert P.Decoder(P.Command)(cmd[:16] + b"\x63" + cmd[17:]) is None           # unknown command kind
    st = next(m for m in _messages() if isinstance(m, P.StateEstimate)).encode()
    assert P.Decoder(P.StateEstimate)(_patch_float(st, 16 + 12, 500.0)) is None  # 500 m/s


def test_keys_and_names():
    assert P.state_key("d0") == "race/d0/state"
    assert P.reference_key("d1") == "race/d1/reference"
    assert P.command_key("d0") == "race/d0/command"
    assert P.alive_key("d0") == "race/d0/alive"
    assert P.mocap_pose_key("d0") == "mocap/d0/pose"
    assert P.name_in_key("race/d7/alive") == "d7"
    for bad in ("", "D0", "a/b", "x" * 40, "a b", "*"):
        with pytest.raises(ValueError, match="invalid drone"):
            P.state_key(bad)


def test_reference_from_a_plan_samples_as_the_plan():
    k, dt = 20, 0.1
    states = np.zeros((k + 1, 11))
    inputs = RNG.normal(scale=5.0, size=(k, 4))
    states[0, 0:9] = RNG.normal(size=9)
    for i in range(k):  # exact integration of the held jerk, written out independently of Plan.sample
        p, v, a, j = states[i, 0:3], states[i, 3:6], states[i, 6:9], inputs[i, 0:3]
        states[i + 1, 0:3] = p + v * dt + a * dt**2 / 2 + j * dt**3 / 6
        states[i + 1, 3:6] = v + a * dt + j * dt**2 / 2
        states[i + 1, 6:9] = a + j * dt
    plan = Plan(3.0, dt, states, inputs, PlanStatus.OK)
    ref = P.Reference.decode(P.Reference(3_000_000_000, dt, states[:, 0:3], states[:, 3:6], states[:, 6:9],
                                         inputs[:, 0:3]).encode())
    for t in 3.0 + 0.013 + 0.0537 * np.arange(37):  # off the knots: the jerk steps there
        p, v, a, j = ref.sample(t - 3.0)
        x = plan.sample(t)
        np.testing.assert_allclose(p, x[0:3], atol=2e-5)
        np.testing.assert_allclose(v, x[3:6], atol=2e-5)
        np.testing.assert_allclose(a, x[6:9], atol=2e-5)
        np.testing.assert_allclose(j, plan.input_at(t)[0:3], atol=1e-5)
    p_end, _v_end, _, j_end = ref.sample(10.0)   # past the end: the final state, no jerk
    np.testing.assert_allclose(p_end, states[-1, 0:3], atol=1e-5)
    assert not j_end.any() and ref.t_end_ns == 5_000_000_000


def test_clock_sync_messages_are_checked():
    request = P.ClockSync(77, seq=3)
    reply = request.answer(1_000, 2_000)
    assert (reply.stamp_ns, reply.seq, reply.received_ns, reply.sent_ns, reply.reply) == (77, 3, 1_000, 2_000, True)
    dec = P.Decoder(P.ClockSync)
    assert dec(P.ClockSync(77, 2_000, 1_000, True, 3).encode()) is None          # sent before it was received
    assert dec(P.ClockSync(77, 1_000, 2_000, False, 3).encode()) is None         # a request with ground times
    assert dec(reply.encode()[:-1] + b"\x02") is None                            # neither request nor reply
    assert dec.rejected["range"] == 2 and dec.rejected["content"] == 1
    assert P.clock_request_key("d0") == "race/d0/clock/request" and P.clock_reply_key("d0") == "race/d0/clock/reply"


@pytest.mark.parametrize("msg", list(_messages()), ids=lambda m: type(m).__name__)
def test_restamp_replaces_only_the_stamp(msg):
    buf = P.restamp(msg.encode(), 987_654_321_012)
    out = type(msg).decode(buf)
    assert out.stamp_ns == 987_654_321_012 and len(buf) == len(msg.encode())
    _same(type(msg)(**{**{k: getattr(msg, k) for k in msg.__dataclass_fields__}, "stamp_ns": out.stamp_ns}), out)
