"""What a race recording holds: its topics, their schemas, and the quaternion convention at the Foxglove edge.

Every topic has a self-describing schema stored in the file, so Foxglove (or ``mcap`` tools) open a recording
without our code:

* Foxglove's own protobuf schemas (``foxglove-schemas-protobuf``) for what the 3-D panel draws:
  ``/scene/track``, ``/scene/drones``, ``/scene/plans`` (``foxglove.SceneUpdate``) and ``/tf``
  (``foxglove.FrameTransforms``: frames ``world`` -> ``drone<i>``).
* Our protobuf messages (package ``racing_stack``, built here from a declarative table and stored in the file
  as a ``FileDescriptorSet`` like any generated schema) for the numbers to plot and to re-judge:
  ``/race/referee/sample`` (``RefereeSample``: every drone's state at every referee sample, with the roles and
  scores after judging it), ``/race/referee/events`` (``RaceEvent``) and ``/race/drone<i>/plan`` (``Plan``:
  the planned horizon, the predicted opponent, timing and status of each planning step).
* JSON for ``/race/result``: ``result.json``'s dictionary, written when the race ends.

Race topics are named after the Zenoh key space (design.md §8): topic ``/race/referee/events`` is key
``race/referee/events``. Timestamps are the race clock in integer nanoseconds. Frames: world ENU, z up.
Quaternions are ``(w, x, y, z)`` in the stack; Foxglove's are ``(x, y, z, w)``: convert only with
:func:`to_foxglove_quaternion` / :func:`from_foxglove_quaternion`.
"""

from __future__ import annotations

import json
from dataclasses import dataclass

import numpy as np
from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms
from foxglove_schemas_protobuf.Quaternion_pb2 import Quaternion
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from foxglove_schemas_protobuf.Vector3_pb2 import Vector3
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from google.protobuf.timestamp_pb2 import Timestamp
from mcap_protobuf.schema import build_file_descriptor_set

PACKAGE = "racing_stack"
WORLD_FRAME = "world"

# name -> fields (name, type, repeated); field numbers follow the order. Types: scalar names or message names.
_MESSAGES: dict[str, tuple[tuple[str, str, bool], ...]] = {
    "DroneState": (  # one drone at a referee sample; SI, world ENU
        ("player", "uint32", False),
        ("position", "foxglove.Vector3", False),       # m
        ("velocity", "foxglove.Vector3", False),       # m/s
        ("acceleration", "foxglove.Vector3", False),   # m/s^2
        ("speed", "double", False),                    # m/s
        ("progress", "double", False),                 # theta, arc length unwrapped across laps, m
        ("attacker", "bool", False),
        ("laps", "uint32", False),                     # laps completed
    ),
    "RefereeSample": (  # what the referee judged at one sample, and where that left the race
        ("timestamp", "google.protobuf.Timestamp", False),
        ("drones", "racing_stack.DroneState", True),
        ("attacker", "int32", False),                  # -1 in a time trial
        ("defender", "int32", False),
        ("time_as_defender", "double", True),          # s, per player (the R8 score)
        ("overtakes", "uint32", False),
        ("finished", "bool", False),
    ),
    "Plan": (  # a planning step (planners.plan.Plan) and how it went
        ("timestamp", "google.protobuf.Timestamp", False),   # race time of the observation
        ("player", "uint32", False),
        ("planner", "string", False),
        ("status", "string", False),                   # PlanStatus value
        ("message", "string", False),
        ("iterations", "uint32", False),
        ("solve_time_ms", "double", False),            # wall time of the call
        ("cpu_time_ms", "double", False),              # thread CPU time of the call
        ("cost", "double", False),
        ("t0", "google.protobuf.Timestamp", False),    # time of the first knot
        ("dt_s", "double", False),                     # knot spacing
        ("activation", "google.protobuf.Timestamp", False),  # when the world applies it
        ("horizon", "uint32", False),                  # K
        ("states", "double", True),                    # (K + 1) x 11 row-major: p, v, a, theta, v_theta
        ("inputs", "double", True),                    # K x 4 row-major: jerk, dv_theta
        ("opponent", "double", True),                  # predicted opponent, (K + 1) x 11, or empty
    ),
    "RaceEvent": (  # groundstation.referee.RaceEvent
        ("timestamp", "google.protobuf.Timestamp", False),
        ("kind", "string", False),                     # start, gate, lap, overtake, role_switch, violation, finish
        ("player", "int32", False),                    # -1: none
        ("detail", "string", False),
    ),
}
_SCALARS = {
    "double": descriptor_pb2.FieldDescriptorProto.TYPE_DOUBLE,
    "uint32": descriptor_pb2.FieldDescriptorProto.TYPE_UINT32,
    "int32": descriptor_pb2.FieldDescriptorProto.TYPE_INT32,
    "bool": descriptor_pb2.FieldDescriptorProto.TYPE_BOOL,
    "string": descriptor_pb2.FieldDescriptorProto.TYPE_STRING,
}
_DEPENDENCIES = {"google.protobuf.Timestamp": Timestamp, "foxglove.Vector3": Vector3}


def _build_messages() -> dict[str, type]:
    proto = descriptor_pb2.FileDescriptorProto(name=f"{PACKAGE}/race.proto", package=PACKAGE, syntax="proto3")
    proto.dependency.extend(sorted({cls.DESCRIPTOR.file.name for cls in _DEPENDENCIES.values()}))
    for name, fields in _MESSAGES.items():
        msg = proto.message_type.add(name=name)
        for number, (field, kind, repeated) in enumerate(fields, start=1):
            f = msg.field.add(name=field, number=number)
            f.label = (descriptor_pb2.FieldDescriptorProto.LABEL_REPEATED if repeated
                       else descriptor_pb2.FieldDescriptorProto.LABEL_OPTIONAL)
            if kind in _SCALARS:
                f.type = _SCALARS[kind]
            else:
                f.type = descriptor_pb2.FieldDescriptorProto.TYPE_MESSAGE
                f.type_name = "." + kind
    pool = descriptor_pool.Default()
    for cls in _DEPENDENCIES.values():  # make sure the dependencies are in the pool (importing them does it)
        pool.FindFileByName(cls.DESCRIPTOR.file.name)
    pool.Add(proto)
    return {name: message_factory.GetMessageClass(pool.FindMessageTypeByName(f"{PACKAGE}.{name}"))
            for name in _MESSAGES}


_CLASSES = _build_messages()
DroneState = _CLASSES["DroneState"]
RefereeSample = _CLASSES["RefereeSample"]
PlanMessage = _CLASSES["Plan"]
RaceEventMessage = _CLASSES["RaceEvent"]


@dataclass(frozen=True)
class SchemaDef:
    """A schema as MCAP and the Foxglove WebSocket protocol carry it."""

    name: str
    encoding: str              # schema encoding: "protobuf" or "jsonschema"
    data: bytes
    message_encoding: str      # "protobuf" or "json"


def protobuf_schema(message_class: type) -> SchemaDef:
    """The self-contained schema of a protobuf message class (a ``FileDescriptorSet`` with its dependencies)."""
    fds = build_file_descriptor_set(message_class)
    return SchemaDef(message_class.DESCRIPTOR.full_name, "protobuf", fds.SerializeToString(), "protobuf")


RESULT_SCHEMA = SchemaDef(
    f"{PACKAGE}.RaceResult", "jsonschema",
    json.dumps({"type": "object", "title": "result.json of the race (groundstation.outputs.result_dict)",
                "properties": {"winner": {"type": ["integer", "null"]}, "reason": {"type": "string"},
                               "duration": {"type": "number"}}}).encode(),
    "json")


@dataclass(frozen=True)
class Topic:
    name: str
    schema: SchemaDef


SCENE_TRACK = "/scene/track"
SCENE_DRONES = "/scene/drones"
SCENE_PLANS = "/scene/plans"
TF = "/tf"
SAMPLE = "/race/referee/sample"
EVENTS = "/race/referee/events"
RESULT = "/race/result"


def plan_topic(player: int) -> str:
    return f"/race/drone{player}/plan"


def drone_frame(player: int) -> str:
    return f"drone{player}"


def race_topics(n_players: int) -> list[Topic]:
    """Every topic a race of ``n_players`` drones writes, in a fixed order (channel ids follow it)."""
    scene, tf = protobuf_schema(SceneUpdate), protobuf_schema(FrameTransforms)
    plan = protobuf_schema(PlanMessage)
    topics = [Topic(SCENE_TRACK, scene), Topic(SCENE_DRONES, scene), Topic(SCENE_PLANS, scene), Topic(TF, tf),
              Topic(SAMPLE, protobuf_schema(RefereeSample)), Topic(EVENTS, protobuf_schema(RaceEventMessage))]
    topics += [Topic(plan_topic(i), plan) for i in range(n_players)]
    topics.append(Topic(RESULT, RESULT_SCHEMA))
    return topics


# ----------------------------------------------------------------------------- time and the Foxglove edge
def to_ns(t_s: float) -> int:
    """Race seconds -> integer nanoseconds (nearest)."""
    return round(t_s * 1e9)


def stamp(msg_field: Timestamp, t_ns: int) -> None:
    """Set a ``google.protobuf.Timestamp`` field from integer nanoseconds (t >= 0)."""
    msg_field.seconds, msg_field.nanos = divmod(t_ns, 1_000_000_000)


def stamp_ns(ts: Timestamp) -> int:
    return ts.seconds * 1_000_000_000 + ts.nanos


def foxglove_xyzw(q_wxyz) -> tuple[float, float, float, float]:
    """Stack quaternion ``(w, x, y, z)`` -> Foxglove's component order ``(x, y, z, w)``."""
    w, x, y, z = (float(c) for c in q_wxyz)
    return x, y, z, w


def to_foxglove_quaternion(q_wxyz) -> Quaternion:
    """Stack quaternion ``(w, x, y, z)`` -> ``foxglove.Quaternion``."""
    x, y, z, w = foxglove_xyzw(q_wxyz)
    return Quaternion(x=x, y=y, z=z, w=w)


def from_foxglove_quaternion(q: Quaternion) -> np.ndarray:
    """``foxglove.Quaternion`` -> stack quaternion ``(w, x, y, z)``."""
    return np.array([q.w, q.x, q.y, q.z])
