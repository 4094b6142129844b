"""Race objects -> recorded messages (the types of :mod:`groundstation.recording.schemas`).

Pure functions: what the race saw goes in (race clock in integer nanoseconds, SI units, world ENU, quaternions
``(w, x, y, z)``), a protobuf message comes out. The 3-D scene draws the track (centre line, the track-limit
edges, gates, start line), each drone (a disc tilted to the attitude its acceleration implies, a
label) with the defender's collision sphere (R3), and each planner's horizon and its opponent prediction.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence

import numpy as np
from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms
from foxglove_schemas_protobuf.LinePrimitive_pb2 import LinePrimitive
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate

from groundstation.plots import PLAYER_COLOURS
from groundstation.recording import schemas
from groundstation.recording.config import SceneSettings
from groundstation.referee import RaceEvent
from planners.plan import Plan
from planners.track import Track

#: Standard gravity, m/s^2 (design.md §3: gravity (0, 0, -9.81) in the world frame).
STANDARD_GRAVITY_MPS2 = 9.81
#: Below this horizontal speed (m/s) a drone's heading is taken as the world x axis.
_HEADING_MIN_SPEED_MPS = 1e-3

_GREY = (0.55, 0.55, 0.55, 1.0)
_LIMIT = (0.75, 0.75, 0.75, 0.6)
_GATE = (1.0, 0.55, 0.0, 1.0)
_START = (0.1, 0.7, 0.2, 1.0)


def rgba(hex_colour: str, alpha: float = 1.0) -> tuple[float, float, float, float]:
    """``"#rrggbb"`` -> (r, g, b, a) in [0, 1]."""
    h = hex_colour.lstrip("#")
    return (int(h[0:2], 16) / 255.0, int(h[2:4], 16) / 255.0, int(h[4:6], 16) / 255.0, alpha)


@functools.lru_cache(maxsize=64)
def player_colour(player: int, alpha: float = 1.0) -> tuple[float, float, float, float]:
    return rgba(PLAYER_COLOURS[player % len(PLAYER_COLOURS)], alpha)


# ----------------------------------------------------------------------------- attitudes
# Scalar math on 3-vectors: numpy's per-call overhead would dominate the recorder's cost at 100 Hz.
def _norm(x: float, y: float, z: float) -> float:
    return math.sqrt(x * x + y * y + z * z)


def quaternion_from_matrix(r) -> tuple[float, float, float, float]:
    """Rotation matrix (3, 3) -> unit quaternion ``(w, x, y, z)`` with ``w >= 0`` (Shepperd's method)."""
    (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = (tuple(map(float, row)) for row in r)
    tr = r00 + r11 + r22
    if tr > 0.0:
        s = 2.0 * math.sqrt(1.0 + tr)
        w, x, y, z = 0.25 * s, (r21 - r12) / s, (r02 - r20) / s, (r10 - r01) / s
    elif r00 > r11 and r00 > r22:
        s = 2.0 * math.sqrt(1.0 + r00 - r11 - r22)
        w, x, y, z = (r21 - r12) / s, 0.25 * s, (r01 + r10) / s, (r02 + r20) / s
    elif r11 > r22:
        s = 2.0 * math.sqrt(1.0 + r11 - r00 - r22)
        w, x, y, z = (r02 - r20) / s, (r01 + r10) / s, 0.25 * s, (r12 + r21) / s
    else:
        s = 2.0 * math.sqrt(1.0 + r22 - r00 - r11)
        w, x, y, z = (r10 - r01) / s, (r02 + r20) / s, (r12 + r21) / s, 0.25 * s
    n = math.sqrt(w * w + x * x + y * y + z * z)
    if w < 0.0:
        n = -n
    return w / n, x / n, y / n, z / n


def flat_attitude(a, v) -> tuple[float, float, float, float]:
    """Attitude ``(w, x, y, z)`` (body FLU -> world ENU) of a quadrotor flying acceleration ``a`` (m/s^2,
    gravity excluded) with heading along its horizontal velocity ``v``: body z along the thrust ``a + g e_z``
    (differential flatness). The point-mass world has no attitude of its own; this is what it implies.
    ``a`` and ``v``: 3-sequences of floats (lists are fastest)."""
    zx, zy, zz = a
    zz += STANDARD_GRAVITY_MPS2
    n = max(_norm(zx, zy, zz), 1e-9)
    zx, zy, zz = zx / n, zy / n, zz / n
    vx, vy = v[0], v[1]
    speed = math.hypot(vx, vy)
    cx, cy = (vx / speed, vy / speed) if speed > _HEADING_MIN_SPEED_MPS else (1.0, 0.0)
    yx, yy, yz = -zz * cy, zz * cx, zx * cy - zy * cx  # y_b = z_b x (cx, cy, 0)
    n = _norm(yx, yy, yz)
    yx, yy, yz = (yx / n, yy / n, yz / n) if n > 1e-9 else (0.0, 1.0, 0.0)
    xx, xy, xz = yy * zz - yz * zy, yz * zx - yx * zz, yx * zy - yy * zx  # x_b = y_b x z_b
    return quaternion_from_matrix(((xx, yx, zx), (xy, yy, zy), (xz, yz, zz)))


# ----------------------------------------------------------------------------- race topics
def sample_message(t_ns: int, p: np.ndarray, v: np.ndarray, a: np.ndarray, progress, laps, attacker: int | None,
                   defender: int | None, time_as_defender, overtakes: int, finished: bool):
    """``RefereeSample``: every drone's state (``p``, ``v``, ``a`` (n, 3); ``progress`` m and ``laps`` per drone)
    at race time ``t_ns``, and the roles (``None``: nobody, written -1) and scores after judging it."""
    msg = schemas.RefereeSample(attacker=-1 if attacker is None else attacker,
                                defender=-1 if defender is None else defender, overtakes=int(overtakes),
                                finished=bool(finished))
    msg.timestamp.seconds, msg.timestamp.nanos = divmod(t_ns, 1_000_000_000)
    add = msg.drones.add
    for i, (pi, vi, ai) in enumerate(zip(p.tolist(), v.tolist(), a.tolist(), strict=True)):
        vx, vy, vz = vi
        drone = add(player=i, speed=_norm(vx, vy, vz), progress=float(progress[i]), attacker=attacker == i,
                    laps=int(laps[i]))
        q = drone.position
        q.x, q.y, q.z = pi
        q = drone.velocity
        q.x, q.y, q.z = vx, vy, vz
        q = drone.acceleration
        q.x, q.y, q.z = ai
    msg.time_as_defender.extend(time_as_defender)
    return msg


def _varint(value: int) -> bytes:
    out = bytearray()
    while True:
        byte = value & 0x7F
        value >>= 7
        if value:
            out.append(byte | 0x80)
        else:
            out.append(byte)
            return bytes(out)


def packed_doubles(field_number: int, values: np.ndarray) -> bytes:
    """A ``repeated double`` field in protobuf wire format (packed: tag, byte length, little-endian doubles).
    Appended to a serialised message it adds the field, as the protobuf encoding allows."""
    data = np.ascontiguousarray(values, dtype="<f8").tobytes()
    return _varint((field_number << 3) | 2) + _varint(len(data)) + data if data else b""


_PLAN_FIELDS = {name: schemas.PlanMessage.DESCRIPTOR.fields_by_name[name].number
                for name in ("states", "inputs", "opponent")}


def plan_message(t_ns: int, player: int, planner: str, plan: Plan, wall_s: float, cpu_s: float,
                 activation_s: float) -> bytes:
    """``Plan``, serialised: the planner's trajectory and opponent prediction, with how the step went. The
    arrays go in as packed doubles (:func:`packed_doubles`), the rest through the message class."""
    msg = schemas.PlanMessage(player=player, planner=planner, status=plan.status.value, message=plan.message,
                              iterations=int(plan.iterations), solve_time_ms=wall_s * 1e3, cpu_time_ms=cpu_s * 1e3,
                              cost=float(plan.cost), dt_s=float(plan.dt), horizon=int(plan.horizon))
    msg.timestamp.seconds, msg.timestamp.nanos = divmod(t_ns, 1_000_000_000)
    msg.t0.seconds, msg.t0.nanos = divmod(schemas.to_ns(plan.t0), 1_000_000_000)
    msg.activation.seconds, msg.activation.nanos = divmod(schemas.to_ns(activation_s), 1_000_000_000)
    out = msg.SerializeToString() + packed_doubles(_PLAN_FIELDS["states"], plan.states)
    out += packed_doubles(_PLAN_FIELDS["inputs"], plan.inputs)
    if plan.opponent is not None:
        out += packed_doubles(_PLAN_FIELDS["opponent"], plan.opponent)
    return out


def event_message(event: RaceEvent):
    msg = schemas.RaceEventMessage(kind=event.kind, player=-1 if event.player is None else event.player,
                                   detail=event.detail)
    schemas.stamp(msg.timestamp, schemas.to_ns(event.t))
    return msg


# ----------------------------------------------------------------------------- the 3-D scene
# Built field by field (``add()`` and attribute sets), the fastest way upb offers; line points go in as their
# protobuf wire form, built in one numpy pass and parsed by the library (see :func:`_points_wire`).
_POINT_FIELD = LinePrimitive.DESCRIPTOR.fields_by_name["points"].number
_POINT_RECORD = np.dtype([("tag", "u1"), ("len", "u1"), ("tx", "u1"), ("x", "<f8"), ("ty", "u1"), ("y", "<f8"),
                          ("tz", "u1"), ("z", "<f8")])


def _points_wire(points: np.ndarray) -> bytes:
    """``LinePrimitive.points`` in protobuf wire format: per point, field ``points`` (length-delimited, 27 bytes)
    holding ``foxglove.Point3`` fields 1-3 as doubles (tags 0x09, 0x11, 0x19)."""
    pts = np.asarray(points, dtype=float)
    out = np.empty(len(pts), dtype=_POINT_RECORD)
    out["tag"], out["len"], out["tx"], out["ty"], out["tz"] = (_POINT_FIELD << 3) | 2, 27, 0x09, 0x11, 0x19
    out["x"], out["y"], out["z"] = pts[:, 0], pts[:, 1], pts[:, 2]
    return out.tobytes()


def _stamp_entity(entity, entity_id: str, t_ns: int):
    entity.id, entity.frame_id = entity_id, schemas.WORLD_FRAME
    entity.timestamp.seconds, entity.timestamp.nanos = divmod(t_ns, 1_000_000_000)
    return entity


def _pose(pose, x: float, y: float, z: float, q_wxyz=None) -> None:
    pose.position.x, pose.position.y, pose.position.z = x, y, z
    o = pose.orientation
    if q_wxyz is None:
        o.w = 1.0
    else:
        o.x, o.y, o.z, o.w = schemas.foxglove_xyzw(q_wxyz)


def _colour(field, c) -> None:
    field.r, field.g, field.b, field.a = c


def _line(entity, kind: int, points: np.ndarray, colour, thickness: float) -> None:
    line = entity.lines.add(type=kind, thickness=thickness)
    line.pose.orientation.w = 1.0
    _colour(line.color, colour)
    line.MergeFromString(_points_wire(points))


def _text(entity, x: float, y: float, z: float, text: str, size: float, colour) -> None:
    primitive = entity.texts.add(billboard=True, font_size=size, text=text)
    _pose(primitive.pose, x, y, z)
    _colour(primitive.color, colour)


def track_scene(track: Track, settings: SceneSettings, t_ns: int) -> SceneUpdate:
    """The track: centre line, track-limit edges (horizontal and vertical, at ``track_limit``), gates, start."""
    update = SceneUpdate()
    n = max(16, int(np.ceil(track.length / settings.centre_line_step_m)))
    s = np.linspace(0.0, track.length, n, endpoint=False)
    centre = track.position(s)
    tangent = track.tangent(s)
    side = np.cross(np.array([0.0, 0.0, 1.0]), tangent)
    side /= np.maximum(np.linalg.norm(side, axis=1, keepdims=True), 1e-9)
    up = np.cross(tangent, side)
    entity = _stamp_entity(update.entities.add(), "track", t_ns)
    _line(entity, LinePrimitive.LINE_LOOP, centre, _GREY, settings.line_thickness_m)
    for offset in (side, -side, up, -up):
        _line(entity, LinePrimitive.LINE_LOOP, centre + track.track_limit * offset, _LIMIT,
              0.5 * settings.line_thickness_m)
    gates = _stamp_entity(update.entities.add(), "gates", t_ns)
    for gate in track.gates:
        w, h = 0.5 * gate.width * gate.width_axis, 0.5 * gate.height * gate.height_axis
        corners = np.array([gate.center - w - h, gate.center + w - h, gate.center + w + h, gate.center - w + h])
        _line(gates, LinePrimitive.LINE_LOOP, corners, _GATE, settings.gate_bar_m)
        label = gate.center + (0.5 * gate.height + 0.15) * gate.height_axis
        _text(gates, *map(float, label), f"G{gate.index}", 0.25, _GATE)
    start = _stamp_entity(update.entities.add(), "start", t_ns)
    p0, t0 = track.position(track.start_s), track.tangent(track.start_s)
    w0 = np.cross(np.array([0.0, 0.0, 1.0]), t0)
    w0 /= max(np.linalg.norm(w0), 1e-9)
    _line(start, LinePrimitive.LINE_STRIP, np.array([p0 - track.track_limit * w0, p0 + track.track_limit * w0]),
          _START, settings.gate_bar_m)
    return update


def drones_scene(t_ns: int, p: np.ndarray, attitudes: Sequence[np.ndarray], labels: Sequence[str],
                 defender: int | None, collision_radius_m: float, settings: SceneSettings) -> SceneUpdate:
    """Each drone: a disc at its attitude and a label; a translucent sphere of radius ``r_col`` (R3) around the
    defender. (Where it is going is drawn by its planned horizon, :func:`plan_scene`.)"""
    update = SceneUpdate()
    r = settings.drone_radius_m
    for i, (x, y, z) in enumerate(np.asarray(p, dtype=float).tolist()):
        colour = player_colour(i)
        entity = _stamp_entity(update.entities.add(), f"drone{i}", t_ns)
        body = entity.cylinders.add(bottom_scale=1.0, top_scale=1.0)
        _pose(body.pose, x, y, z, attitudes[i])
        body.size.x, body.size.y, body.size.z = 2.0 * r, 2.0 * r, 0.3 * r
        _colour(body.color, colour)
        _text(entity, x, y, z + 2.5 * r, labels[i], 0.2, colour)
        if defender == i:
            zone = entity.spheres.add()
            _pose(zone.pose, x, y, z)
            zone.size.x = zone.size.y = zone.size.z = 2.0 * collision_radius_m
            _colour(zone.color, player_colour(i, 0.15))
    return update


def plan_scene(t_ns: int, player: int, plan: Plan, settings: SceneSettings) -> SceneUpdate:
    """Player ``player``'s planned horizon (solid) and its prediction of the opponent (faint)."""
    update = SceneUpdate()
    entity = _stamp_entity(update.entities.add(), f"plan{player}", t_ns)
    _line(entity, LinePrimitive.LINE_STRIP, plan.states[:, 0:3], player_colour(player, 0.9), settings.line_thickness_m)
    if plan.opponent is not None:
        entity = _stamp_entity(update.entities.add(), f"prediction{player}", t_ns)
        _line(entity, LinePrimitive.LINE_STRIP, plan.opponent[:, 0:3], player_colour(player, 0.35),
              settings.line_thickness_m)
    return update


def transforms(t_ns: int, p: np.ndarray, attitudes: Sequence[np.ndarray]) -> FrameTransforms:
    """``world`` -> ``drone<i>`` for every drone (follow a drone in Foxglove's 3-D panel by its frame)."""
    msg = FrameTransforms()
    seconds, nanos = divmod(t_ns, 1_000_000_000)
    for i, (x, y, z) in enumerate(np.asarray(p, dtype=float).tolist()):
        tf = msg.transforms.add(parent_frame_id=schemas.WORLD_FRAME, child_frame_id=schemas.drone_frame(i))
        tf.timestamp.seconds, tf.timestamp.nanos = seconds, nanos
        tf.translation.x, tf.translation.y, tf.translation.z = x, y, z
        r = tf.rotation
        r.x, r.y, r.z, r.w = schemas.foxglove_xyzw(attitudes[i])
    return msg
