"""The wire protocol between drones, mocap, emulator and groundstation: Zenoh key expressions and one schema
per message, each a compact, versioned, little-endian binary encoding (``struct``).

Every message is ``header | body``. The header (16 bytes) is ``version u8, type u8, reserved u16, seq u32,
stamp_ns i64``: ``stamp_ns`` is the time the message's content refers to, integer nanoseconds of the **ground
clock**: ``time.monotonic_ns()`` of the ground computer, which runs the groundstation and the mocap (in HIL every
process shares one machine's clock). A drone computer keeps its own clock and converts at its boundary, by the
offset it measures with :class:`ClockSync` exchanges (``onboard.clock_sync``); only ``ClockSync`` carries the
drone's own time. Bodies are float32 vectors in the stack's conventions (world ENU, body FLU, quaternions
(w, x, y, z), SI units).

Decoding is strict: a wrong size, version or type, a NaN or infinity, or a value out of its documented range
raises :class:`ProtocolError` with the reason; :class:`Decoder` turns that into ``None`` and a count per reason,
so a subscriber callback never crashes on a bad message.

Keys (``<drone>``/``<body>``: ``[a-z0-9_-]+``)::

    mocap/<body>/pose          MocapPose       mocap -> drones                 100 Hz
    race/<drone>/state         StateEstimate   drone -> everyone               100 Hz
    race/<drone>/reference     Reference       planner -> drone                on every plan
    race/<drone>/command       Command         groundstation -> drone          on demand
    race/<drone>/alive         liveliness token of the drone's onboard process
    race/<drone>/clock/request ClockSync       drone -> groundstation          10 Hz (clock synchronisation)
    race/<drone>/clock/reply   ClockSync       groundstation -> drone          one per request
    race/referee/roles         Roles           referee -> planners, recorder   100 Hz
    race/referee/events        RaceEventMsg    referee -> everyone             on events
    sim/<drone>/truth          SimTruth        emulator -> tests, recorder     100 Hz (HIL only)
    sim/<drone>/event          SimEvent        emulator -> groundstation       on events (HIL only)
    sim/<drone>/fault          SimFault        tests -> emulator               fault injection (HIL only)
"""

from __future__ import annotations

import enum
import math
import re
import struct
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from onboard.config import CONFIG_DIR

PROTOCOL_VERSION = 1
HEADER = struct.Struct("<BBHIq")
_NAME = re.compile(r"^[a-z0-9_-]{1,32}$")
NO_PLAYER = 255

# Range limits of decoded values (generous physical bounds: anything past them is corrupt, not a state).
MAX_POSITION_M = 1000.0
MAX_SPEED_MPS = 100.0
MAX_ACCEL_MPS2 = 500.0
MAX_JERK_MPS3 = 1.0e4
MAX_RATE_RADPS = 100.0
MAX_MOTOR_RADPS = 1.0e4
MAX_KNOTS = 256
MAX_DETAIL_BYTES = 1024


class ProtocolError(ValueError):
    """A message that must be rejected; ``reason`` is one of size, version, type, non_finite, range, content."""

    def __init__(self, reason: str, detail: str):
        self.reason = reason
        super().__init__(f"{reason}: {detail}")


class MsgType(enum.IntEnum):
    MOCAP_POSE = 1
    STATE = 2
    REFERENCE = 3
    COMMAND = 4
    ROLES = 5
    RACE_EVENT = 6
    SIM_TRUTH = 7
    SIM_EVENT = 8
    SIM_FAULT = 9
    CLOCK_SYNC = 10


# ------------------------------------------------------------------------------------------------ keys
def check_name(name: str) -> str:
    if not _NAME.match(name):
        raise ValueError(f"invalid drone/body name {name!r}: use 1-32 characters of a-z, 0-9, '_' or '-'")
    return name


def mocap_pose_key(body: str) -> str:
    return f"mocap/{check_name(body)}/pose"


def state_key(drone: str) -> str:
    return f"race/{check_name(drone)}/state"


def reference_key(drone: str) -> str:
    return f"race/{check_name(drone)}/reference"


def command_key(drone: str) -> str:
    return f"race/{check_name(drone)}/command"


def alive_key(drone: str) -> str:
    return f"race/{check_name(drone)}/alive"


def clock_request_key(drone: str) -> str:
    return f"race/{check_name(drone)}/clock/request"


def clock_reply_key(drone: str) -> str:
    return f"race/{check_name(drone)}/clock/reply"


CLOCK_REQUEST_PATTERN = "race/*/clock/request"
ROLES_KEY = "race/referee/roles"
EVENTS_KEY = "race/referee/events"
ALIVE_PATTERN = "race/*/alive"


def sim_truth_key(drone: str) -> str:
    return f"sim/{check_name(drone)}/truth"


def sim_event_key(drone: str) -> str:
    return f"sim/{check_name(drone)}/event"


def sim_fault_key(drone: str) -> str:
    return f"sim/{check_name(drone)}/fault"


def name_in_key(key: str) -> str:
    """The ``<drone>``/``<body>`` part of a key such as ``race/d0/state``."""
    return str(key).split("/")[1]


# ------------------------------------------------------------------------------------------------ helpers
def _header(msg_type: MsgType, seq: int, stamp_ns: int) -> bytes:
    return HEADER.pack(PROTOCOL_VERSION, msg_type, 0, seq & 0xFFFFFFFF, stamp_ns)


_STAMP = struct.Struct("<q")
_STAMP_OFFSET = 8            # the header's stamp_ns follows version, type, reserved and seq


def restamp(buf: bytes, stamp_ns: int) -> bytes:
    """An encoded message with its header's ``stamp_ns`` replaced. For a message whose stamp is its publication
    time (a reference): stamp it after encoding, just before the put, so that the encoding's ~0.1 ms is not
    counted as transport."""
    return buf[:_STAMP_OFFSET] + _STAMP.pack(stamp_ns) + buf[_STAMP_OFFSET + _STAMP.size:]


def _split(buf: bytes, msg_type: MsgType) -> tuple[int, int, memoryview]:
    if len(buf) < HEADER.size:
        raise ProtocolError("size", f"{len(buf)} bytes is shorter than the {HEADER.size}-byte header")
    version, kind, _, seq, stamp = HEADER.unpack_from(buf)
    if version != PROTOCOL_VERSION:
        raise ProtocolError("version", f"protocol version {version}, this node speaks {PROTOCOL_VERSION}")
    if kind != msg_type:
        raise ProtocolError("type", f"message type {kind}, expected {int(msg_type)} ({msg_type.name})")
    return seq, stamp, memoryview(buf)[HEADER.size:]


def _fixed(body: memoryview, fmt: struct.Struct, name: str) -> tuple:
    if len(body) != fmt.size:
        raise ProtocolError("size", f"{name} body is {len(body)} bytes, expected {fmt.size}")
    return fmt.unpack(body)


def _finite(values, name: str) -> None:
    for v in values:
        if not math.isfinite(v):
            raise ProtocolError("non_finite", f"{name} contains {v}")


def _bound(values, limit: float, name: str) -> None:
    for v in values:
        if abs(v) > limit:
            raise ProtocolError("range", f"{name} value {v:.4g} beyond +-{limit:g}")


def _unit_quat(q, name: str) -> np.ndarray:
    q = np.asarray(q, dtype=float)
    n = float(np.linalg.norm(q))
    if abs(n - 1.0) > 1e-3:
        raise ProtocolError("range", f"{name} quaternion norm {n:.4f}, expected 1")
    return q / n


def _vec(values) -> np.ndarray:
    return np.asarray(values, dtype=float)


def _f32(*arrays) -> list[float]:
    out: list[float] = []
    for a in arrays:
        out.extend(float(x) for x in np.ravel(a))
    return out


# ------------------------------------------------------------------------------------------------ messages
@dataclass(frozen=True)
class MocapPose:
    """A mocap body pose. ``stamp_ns``: capture time. ``p`` (3,) m ENU; ``q`` (4,) body FLU -> world ENU."""

    stamp_ns: int
    p: np.ndarray
    q: np.ndarray
    seq: int = 0

    _BODY = struct.Struct("<3f4f")

    def encode(self) -> bytes:
        return _header(MsgType.MOCAP_POSE, self.seq, self.stamp_ns) + self._BODY.pack(*_f32(self.p, self.q))

    @classmethod
    def decode(cls, buf: bytes) -> MocapPose:
        seq, stamp, body = _split(buf, MsgType.MOCAP_POSE)
        v = _fixed(body, cls._BODY, "mocap pose")
        _finite(v, "mocap pose")
        _bound(v[0:3], MAX_POSITION_M, "position")
        return cls(stamp, _vec(v[0:3]), _unit_quat(v[3:7], "attitude"), seq)


class FlightMode(enum.IntEnum):
    """The onboard state machine (design.md §8)."""

    OFF = 0
    ARMED = 1
    TAKEOFF = 2
    HOVER = 3
    TRACKING = 4
    LAND = 5


class StateFlag(enum.IntFlag):
    ESTIMATE_FRESH = 1      # a mocap pose was fused within the staleness timeout
    ESTIMATE_STALE = 2      # airborne without mocap past the timeout: flying on inertial data only
    DIVERGED = 4            # the estimator diverged (innovation gate or covariance bound)
    GEOFENCE = 8            # the geofence was breached
    REFERENCE_LOST = 16     # the reference ran out / timed out
    KILLED = 32             # kill command received: motors off
    AIRBORNE = 64
    CRASHED = 128           # the flight controller reported a crash
    FC_LINK_LOST = 256      # airborne and nothing heard from the flight controller for fc_link_timeout_s
    CLOCK_SYNCED = 512      # the drone knows its clock's offset to the ground clock: its stamps are the ground's


class CommandResult(enum.IntEnum):
    NONE = 0
    ACCEPTED = 1
    REJECTED_NO_ESTIMATE = 2
    REJECTED_MODE = 3
    REJECTED_INVALID = 4


@dataclass(frozen=True)
class StateEstimate:
    """A drone's estimate at ``stamp_ns`` (the ground clock once ``CLOCK_SYNCED`` is set, the drone's before):
    p m, v m/s, a m/s^2 (world ENU, low-passed), q (w, x, y, z) FLU -> ENU, ``omega`` rad/s body FLU;
    ``pos_std_m`` the position standard deviation (root of the covariance trace); mode, flags, and the last
    command's sequence number and result."""

    stamp_ns: int
    p: np.ndarray
    v: np.ndarray
    a: np.ndarray
    q: np.ndarray
    omega: np.ndarray
    pos_std_m: float
    mode: FlightMode
    flags: StateFlag
    last_command_seq: int = 0
    last_command_result: CommandResult = CommandResult.NONE
    seq: int = 0

    _BODY = struct.Struct("<3f3f3f4f3ffBBHI")

    def encode(self) -> bytes:
        return _header(MsgType.STATE, self.seq, self.stamp_ns) + self._BODY.pack(
            *_f32(self.p, self.v, self.a, self.q, self.omega, [self.pos_std_m]), int(self.mode),
            int(self.last_command_result), int(self.flags), self.last_command_seq & 0xFFFFFFFF)

    @classmethod
    def decode(cls, buf: bytes) -> StateEstimate:
        seq, stamp, body = _split(buf, MsgType.STATE)
        v = _fixed(body, cls._BODY, "state")
        _finite(v[0:17], "state")
        _bound(v[0:3], MAX_POSITION_M, "position")
        _bound(v[3:6], MAX_SPEED_MPS, "velocity")
        _bound(v[6:9], MAX_ACCEL_MPS2, "acceleration")
        _bound(v[13:16], MAX_RATE_RADPS, "body rate")
        if not 0 <= v[16] <= MAX_POSITION_M:
            raise ProtocolError("range", f"pos_std_m {v[16]}")
        try:
            mode, result = FlightMode(v[17]), CommandResult(v[18])
        except ValueError as exc:
            raise ProtocolError("range", str(exc)) from None
        if v[19] & ~int(sum(StateFlag)):
            raise ProtocolError("range", f"unknown state flags {v[19]:#x}")
        return cls(stamp, _vec(v[0:3]), _vec(v[3:6]), _vec(v[6:9]), _unit_quat(v[9:13], "attitude"),
                   _vec(v[13:16]), float(v[16]), mode, StateFlag(v[19]), v[20], result, seq)

    def has(self, flag: StateFlag) -> bool:
        return bool(self.flags & flag)


class ReferenceFlag(enum.IntFlag):
    HOLD_AT_END = 1   # the trajectory ends in a hover the drone should keep (no landing when it runs out)


@dataclass(frozen=True)
class Reference:
    """A timed trajectory: ``n`` knots at ``t0_ns + k dt_s`` (the spacing travels as integer ns) with
    positions, velocities and accelerations (n, 3) and the jerk held between knots (n - 1, 3), world ENU SI;
    ``yaw`` rad. It is exact for the
    planner model: :meth:`sample` integrates the held jerk, so the drone samples it at any time of its clock.
    ``stamp_ns`` of the header is the publication time."""

    t0_ns: int
    dt_s: float
    p: np.ndarray
    v: np.ndarray
    a: np.ndarray
    j: np.ndarray
    yaw: float = 0.0
    flags: ReferenceFlag = ReferenceFlag(0)  # noqa: RUF009 (an immutable int flag)
    stamp_ns: int = 0
    seq: int = 0

    _HEAD = struct.Struct("<qIHHf")      # t0_ns, knot spacing in integer ns, knots, flags, yaw

    @property
    def knots(self) -> int:
        return int(self.p.shape[0])

    @property
    def duration_s(self) -> float:
        return (self.knots - 1) * self.dt_s

    @property
    def t_end_ns(self) -> int:
        return self.t0_ns + round(self.duration_s * 1e9)

    def encode(self) -> bytes:
        n = self.knots
        if not 2 <= n <= MAX_KNOTS or self.j.shape != (n - 1, 3):
            raise ValueError(f"a reference has 2..{MAX_KNOTS} knots and n-1 jerks, got {n} and {self.j.shape}")
        states = np.hstack([self.p, self.v, self.a]).astype("<f4")
        return (_header(MsgType.REFERENCE, self.seq, self.stamp_ns)
                + self._HEAD.pack(self.t0_ns, round(self.dt_s * 1e9), n, int(self.flags), self.yaw)
                + states.tobytes() + np.asarray(self.j, dtype="<f4").tobytes())

    @classmethod
    def decode(cls, buf: bytes) -> Reference:
        seq, stamp, body = _split(buf, MsgType.REFERENCE)
        if len(body) < cls._HEAD.size:
            raise ProtocolError("size", f"reference body is {len(body)} bytes, shorter than its head")
        t0, dt_ns, n, flags, yaw = cls._HEAD.unpack_from(body)
        dt = dt_ns * 1e-9
        if not 2 <= n <= MAX_KNOTS:
            raise ProtocolError("range", f"{n} knots (allowed 2..{MAX_KNOTS})")
        expected = cls._HEAD.size + 4 * (9 * n + 3 * (n - 1))
        if len(body) != expected:
            raise ProtocolError("size", f"reference body of {n} knots is {len(body)} bytes, expected {expected}")
        _finite((dt, yaw), "reference")
        if not 0 < dt <= 1.0:
            raise ProtocolError("range", f"knot spacing {dt} s (allowed (0, 1])")
        if abs(yaw) > 4 * math.pi or flags & ~int(sum(ReferenceFlag)):
            raise ProtocolError("range", f"yaw {yaw} or flags {flags:#x}")
        states = np.frombuffer(body, dtype="<f4", count=9 * n, offset=cls._HEAD.size).reshape(n, 9)
        jerk = np.frombuffer(body, dtype="<f4", count=3 * (n - 1), offset=cls._HEAD.size + 36 * n).reshape(n - 1, 3)
        if not (np.isfinite(states).all() and np.isfinite(jerk).all()):
            raise ProtocolError("non_finite", "reference contains NaN or infinity")
        for arr, limit, name in ((states[:, 0:3], MAX_POSITION_M, "position"), (states[:, 3:6], MAX_SPEED_MPS,
                                 "velocity"), (states[:, 6:9], MAX_ACCEL_MPS2, "acceleration"),
                                 (jerk, MAX_JERK_MPS3, "jerk")):
            if np.abs(arr).max() > limit:
                raise ProtocolError("range", f"reference {name} beyond +-{limit:g}")
        s = states.astype(float)
        return cls(t0, float(dt), s[:, 0:3], s[:, 3:6], s[:, 6:9], jerk.astype(float), float(yaw),
                   ReferenceFlag(flags), stamp, seq)

    def sample(self, t_rel_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(p, v, a, j) at ``t_rel_s`` seconds after ``t0`` (clamped to the trajectory; past the end the
        final state with zero jerk)."""
        n = self.knots
        if t_rel_s >= self.duration_s:
            return self.p[-1].copy(), self.v[-1].copy(), self.a[-1].copy(), np.zeros(3)
        t_rel_s = max(t_rel_s, 0.0)
        k = min(int(t_rel_s / self.dt_s), n - 2)
        tau = t_rel_s - k * self.dt_s
        j = self.j[k]
        a = self.a[k]
        v = self.v[k]
        return (self.p[k] + tau * (v + tau * (0.5 * a + tau * j / 6.0)), v + tau * (a + 0.5 * tau * j),
                a + tau * j, j.copy())


class CommandKind(enum.IntEnum):
    ARM = 1
    DISARM = 2
    TAKEOFF = 3      # climb to target[2] (m, world z) above the current point
    GOTO = 4         # fly a minimum-jerk path to target (m) in duration_s, then hover there
    LAND = 5
    KILL = 6         # motors off at once, whatever the state
    HOVER = 7        # stop tracking; hover where the reference is now


@dataclass(frozen=True)
class Command:
    """A groundstation command; ``stamp_ns`` is its send time. ``target`` m ENU, ``yaw`` rad."""

    kind: CommandKind
    stamp_ns: int
    target: np.ndarray = field(default_factory=lambda: np.zeros(3))
    yaw: float = 0.0
    duration_s: float = 0.0
    seq: int = 0

    _BODY = struct.Struct("<B3fff")

    def encode(self) -> bytes:
        return _header(MsgType.COMMAND, self.seq, self.stamp_ns) + self._BODY.pack(
            int(self.kind), *_f32(self.target), self.yaw, self.duration_s)

    @classmethod
    def decode(cls, buf: bytes) -> Command:
        seq, stamp, body = _split(buf, MsgType.COMMAND)
        v = _fixed(body, cls._BODY, "command")
        _finite(v[1:], "command")
        _bound(v[1:4], MAX_POSITION_M, "target")
        if abs(v[4]) > 4 * math.pi or not 0 <= v[5] <= 600:
            raise ProtocolError("range", f"yaw {v[4]} or duration {v[5]} s")
        try:
            kind = CommandKind(v[0])
        except ValueError:
            raise ProtocolError("range", f"unknown command kind {v[0]}") from None
        return cls(kind, stamp, _vec(v[1:4]), float(v[4]), float(v[5]), seq)


class RaceState(enum.IntEnum):
    WAITING = 0
    RUNNING = 1
    FINISHED = 2


@dataclass(frozen=True)
class Roles:
    """The referee's announcement (R1): attacker index (``NO_PLAYER`` in a time trial), race state, the race
    clock's origin ``race_t0_ns`` and each player's progress (m, unwrapped) and completed laps."""

    stamp_ns: int
    attacker: int
    state: RaceState
    race_t0_ns: int
    progress: tuple[float, ...]
    laps: tuple[int, ...]
    seq: int = 0

    _HEAD = struct.Struct("<BBBxq")

    def encode(self) -> bytes:
        n = len(self.progress)
        return (_header(MsgType.ROLES, self.seq, self.stamp_ns)
                + self._HEAD.pack(self.attacker, n, int(self.state), self.race_t0_ns)
                + struct.pack(f"<{n}f{n}B", *self.progress, *self.laps))

    @classmethod
    def decode(cls, buf: bytes) -> Roles:
        seq, stamp, body = _split(buf, MsgType.ROLES)
        if len(body) < cls._HEAD.size:
            raise ProtocolError("size", "roles body shorter than its head")
        attacker, n, state, t0 = cls._HEAD.unpack_from(body)
        if n not in (1, 2) or len(body) != cls._HEAD.size + 5 * n:
            raise ProtocolError("size", f"roles of {n} players in {len(body)} bytes")
        if attacker != NO_PLAYER and attacker >= n:
            raise ProtocolError("range", f"attacker {attacker} of {n} players")
        values = struct.unpack_from(f"<{n}f{n}B", body, cls._HEAD.size)
        _finite(values[:n], "progress")
        try:
            race_state = RaceState(state)
        except ValueError:
            raise ProtocolError("range", f"race state {state}") from None
        return cls(stamp, attacker, race_state, t0, tuple(map(float, values[:n])), tuple(values[n:]), seq)


def _text(detail: str) -> bytes:
    raw = detail.encode("utf-8")[:MAX_DETAIL_BYTES]
    return struct.pack("<H", len(raw)) + raw


def _untext(body: memoryview, offset: int, name: str) -> str:
    if len(body) < offset + 2:
        raise ProtocolError("size", f"{name} has no detail length")
    (n,) = struct.unpack_from("<H", body, offset)
    if n > MAX_DETAIL_BYTES or len(body) != offset + 2 + n:
        raise ProtocolError("size", f"{name} detail of {n} bytes in a body of {len(body)}")
    try:
        return bytes(body[offset + 2:]).decode("utf-8")
    except UnicodeDecodeError:
        raise ProtocolError("content", f"{name} detail is not UTF-8") from None


RACE_EVENT_KINDS = ("start", "gate", "lap", "overtake", "role_switch", "violation", "finish", "crash")


@dataclass(frozen=True)
class RaceEventMsg:
    """A referee event (``groundstation.referee.RaceEvent`` on the wire): race time s, kind, player, detail."""

    stamp_ns: int
    race_t_s: float
    kind: str
    player: int | None
    detail: str
    seq: int = 0

    _HEAD = struct.Struct("<dBB")

    def encode(self) -> bytes:
        return (_header(MsgType.RACE_EVENT, self.seq, self.stamp_ns)
                + self._HEAD.pack(self.race_t_s, RACE_EVENT_KINDS.index(self.kind),
                                  NO_PLAYER if self.player is None else self.player) + _text(self.detail))

    @classmethod
    def decode(cls, buf: bytes) -> RaceEventMsg:
        seq, stamp, body = _split(buf, MsgType.RACE_EVENT)
        if len(body) < cls._HEAD.size:
            raise ProtocolError("size", "race event body shorter than its head")
        t, kind, player = cls._HEAD.unpack_from(body)
        _finite((t,), "race time")
        if kind >= len(RACE_EVENT_KINDS) or (player != NO_PLAYER and player > 1):
            raise ProtocolError("range", f"event kind {kind} / player {player}")
        return cls(stamp, t, RACE_EVENT_KINDS[kind], None if player == NO_PLAYER else player,
                   _untext(body, cls._HEAD.size, "race event"), seq)


class TruthFlag(enum.IntFlag):
    ARMED = 1
    ON_GROUND = 2
    CRASHED = 4


@dataclass(frozen=True)
class SimTruth:
    """Emulator ground truth (HIL only): p, v (ENU), q (FLU -> ENU), omega (FLU), rotor speeds rad/s."""

    stamp_ns: int
    p: np.ndarray
    v: np.ndarray
    q: np.ndarray
    omega: np.ndarray
    motors: np.ndarray
    flags: TruthFlag
    seq: int = 0

    _BODY = struct.Struct("<3f3f4f3f4fB")

    def encode(self) -> bytes:
        return _header(MsgType.SIM_TRUTH, self.seq, self.stamp_ns) + self._BODY.pack(
            *_f32(self.p, self.v, self.q, self.omega, self.motors), int(self.flags))

    @classmethod
    def decode(cls, buf: bytes) -> SimTruth:
        seq, stamp, body = _split(buf, MsgType.SIM_TRUTH)
        v = _fixed(body, cls._BODY, "truth")
        _finite(v[:17], "truth")
        _bound(v[0:3], MAX_POSITION_M, "position")
        _bound(v[3:6], MAX_SPEED_MPS, "velocity")
        _bound(v[13:17], MAX_MOTOR_RADPS, "rotor speed")
        return cls(stamp, _vec(v[0:3]), _vec(v[3:6]), _unit_quat(v[6:10], "attitude"), _vec(v[10:13]),
                   _vec(v[13:17]), TruthFlag(v[17] & 7), seq)


class SimEventKind(enum.IntEnum):
    ARMED = 1
    DISARMED = 2            # disarm command (value: 1 if forced, i.e. a kill)
    WATCHDOG_CUT = 3        # no command for the watchdog timeout: motors cut (value: seconds since the last)
    TOUCHDOWN = 4           # ground contact (value: vertical speed at contact, m/s)
    CRASH = 5               # touchdown faster than the crash speed (value: that speed, m/s)
    MOTORS_OFF = 6          # motor commands went to zero while armed


@dataclass(frozen=True)
class SimEvent:
    """Something the emulated flight controller or world reports; ``stamp_ns`` is when it happened."""

    stamp_ns: int
    kind: SimEventKind
    value: float
    detail: str
    seq: int = 0

    _HEAD = struct.Struct("<Bf")

    def encode(self) -> bytes:
        return (_header(MsgType.SIM_EVENT, self.seq, self.stamp_ns) + self._HEAD.pack(int(self.kind), self.value)
                + _text(self.detail))

    @classmethod
    def decode(cls, buf: bytes) -> SimEvent:
        seq, stamp, body = _split(buf, MsgType.SIM_EVENT)
        if len(body) < cls._HEAD.size:
            raise ProtocolError("size", "sim event body shorter than its head")
        kind, value = cls._HEAD.unpack_from(body)
        _finite((value,), "sim event")
        try:
            k = SimEventKind(kind)
        except ValueError:
            raise ProtocolError("range", f"sim event kind {kind}") from None
        return cls(stamp, k, float(value), _untext(body, cls._HEAD.size, "sim event"), seq)


class FaultKind(enum.IntEnum):
    MOCAP_OUTAGE = 1        # the mocap loses this body for duration_s
    MAVLINK_DOWNLINK = 2    # the flight controller's messages to the companion are lost for duration_s
    MAVLINK_UPLINK = 3      # the companion's messages to the flight controller are lost for duration_s


@dataclass(frozen=True)
class SimFault:
    stamp_ns: int
    kind: FaultKind
    duration_s: float
    seq: int = 0

    _BODY = struct.Struct("<Bf")

    def encode(self) -> bytes:
        return _header(MsgType.SIM_FAULT, self.seq, self.stamp_ns) + self._BODY.pack(int(self.kind), self.duration_s)

    @classmethod
    def decode(cls, buf: bytes) -> SimFault:
        seq, stamp, body = _split(buf, MsgType.SIM_FAULT)
        kind, duration = _fixed(body, cls._BODY, "fault")
        _finite((duration,), "fault")
        if not 0 <= duration <= 60:
            raise ProtocolError("range", f"fault duration {duration} s")
        try:
            return cls(stamp, FaultKind(kind), float(duration), seq)
        except ValueError:
            raise ProtocolError("range", f"fault kind {kind}") from None


@dataclass(frozen=True)
class ClockSync:
    """One clock-synchronisation exchange, NTP's four times: the drone sends a request at ``stamp_ns`` (t0, **the
    drone's clock**); the groundstation replies with the same ``stamp_ns`` and ``seq``, the request's receipt
    ``received_ns`` (t1) and the reply's send time ``sent_ns`` (t2), both on the ground clock. A request has
    ``reply`` False and both ground times 0."""

    stamp_ns: int
    received_ns: int = 0
    sent_ns: int = 0
    reply: bool = False
    seq: int = 0

    _BODY = struct.Struct("<qqB")

    def encode(self) -> bytes:
        return _header(MsgType.CLOCK_SYNC, self.seq, self.stamp_ns) + self._BODY.pack(
            self.received_ns, self.sent_ns, int(self.reply))

    @classmethod
    def decode(cls, buf: bytes) -> ClockSync:
        seq, stamp, body = _split(buf, MsgType.CLOCK_SYNC)
        received, sent, reply = _fixed(body, cls._BODY, "clock sync")
        if reply not in (0, 1):
            raise ProtocolError("range", f"clock sync kind {reply}")
        if reply and sent < received:
            raise ProtocolError("range", f"clock sync reply sent ({sent}) before its request arrived ({received})")
        if not reply and (received or sent):
            raise ProtocolError("content", "a clock sync request carries no ground times")
        return cls(stamp, received, sent, bool(reply), seq)

    def answer(self, received_ns: int, sent_ns: int) -> ClockSync:
        """The reply to this request."""
        return ClockSync(self.stamp_ns, received_ns, sent_ns, True, self.seq)


class Decoder:
    """Decode one message type without ever raising: bad messages give ``None`` and are counted by reason."""

    def __init__(self, cls):
        self.cls = cls
        self.accepted = 0
        self.rejected: Counter = Counter()
        self.last_error = ""

    def __call__(self, payload: bytes):
        try:
            msg = self.cls.decode(payload)
        except ProtocolError as exc:
            self.rejected[exc.reason] += 1
            self.last_error = str(exc)
            return None
        except (struct.error, ValueError, TypeError) as exc:  # anything else malformed
            self.rejected["content"] += 1
            self.last_error = str(exc)
            return None
        self.accepted += 1
        return msg

    @property
    def rejected_total(self) -> int:
        return sum(self.rejected.values())


# ------------------------------------------------------------------------------------------------ sessions
ZENOH_CONFIG = CONFIG_DIR / "zenoh" / "peer.json5"  # the repo's configs/ or the wheel's copy (config_dir)


def loopback_endpoint(port: int, scheme: str = "tcp") -> str:
    """``tcp/127.0.0.1:PORT``; ``scheme`` ``tls`` with the secure configs of ``tools/zenoh_secure.py --tls``."""
    return f"{scheme}/127.0.0.1:{int(port)}"


def open_session(listen: list[str] | tuple[str, ...] = (), connect: list[str] | tuple[str, ...] = (),
                 config_path: str | Path | None = None):
    """A Zenoh session from the stack's peer config (``configs/zenoh/peer.json5``: peer mode, no multicast
    scouting, no gossip) with these explicit endpoints (``tcp/127.0.0.1:PORT`` in HIL)."""
    import json

    import zenoh

    conf = zenoh.Config.from_file(str(config_path or ZENOH_CONFIG))
    conf.insert_json5("listen/endpoints", json.dumps(list(listen)))
    conf.insert_json5("connect/endpoints", json.dumps(list(connect)))
    return zenoh.open(conf)


def reliable_publisher(session, key: str):
    """A publisher whose messages are not dropped under load (commands, references): congestion control
    BLOCK, express (no batching delay)."""
    import zenoh

    return session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK, express=True)


def fast_publisher(session, key: str):
    """A publisher for high-rate streams a newer sample supersedes (poses, states): drop under congestion."""
    import zenoh

    return session.declare_publisher(key, congestion_control=zenoh.CongestionControl.DROP, express=True)
