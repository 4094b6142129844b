"""Reading a race recording back, complete or cut short by a crash.

:func:`read_mcap` reads an MCAP file from its start, record by record, and stops cleanly at the first record
it cannot read whole: a file whose writer was killed keeps every chunk written before the kill. Messages are
decoded from the schemas stored in the file (protobuf through ``mcap-protobuf-support``, JSON), not from this
code's classes, so old recordings stay readable. :func:`race_data` turns a race's messages back into what the
race saw: the referee samples as arrays, the events, the plans' timing, the track and rules it was run with.
"""

from __future__ import annotations

import json
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from mcap.records import Channel, Chunk, DataEnd, Footer, Message, Metadata, Schema
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap_protobuf.decoder import DecoderFactory

from groundstation.recording import schemas
from groundstation.recording.recorder import META_PROVENANCE, META_RACE, META_RESULT
from groundstation.referee import RaceEvent
from planners.config import from_mapping
from planners.rules import Rules
from planners.track import Track, TrackSpec


@dataclass
class RecordedMessage:
    topic: str
    log_time_ns: int
    data: bytes
    channel_id: int


@dataclass
class Recording:
    """An MCAP file's content: messages in file order, channels, schemas, metadata; ``complete`` is False for a
    file without its footer (``error`` says where reading stopped)."""

    path: Path
    messages: list[RecordedMessage]
    channels: dict[int, Channel]
    schemas: dict[int, Schema]
    metadata: dict[str, dict[str, str]]
    chunks: int
    complete: bool
    error: str | None = None
    _decoders: dict = field(default_factory=dict, repr=False)

    def counts(self) -> Counter:
        return Counter(m.topic for m in self.messages)

    def channel_for(self, topic: str) -> Channel | None:
        return next((c for c in self.channels.values() if c.topic == topic), None)

    def decode(self, message: RecordedMessage):
        """The message as a protobuf object (from the file's schema), a JSON value, or its bytes."""
        decoder = self._decoders.get(message.channel_id)
        if decoder is None:
            channel = self.channels[message.channel_id]
            schema = self.schemas.get(channel.schema_id)
            if channel.message_encoding == "protobuf":
                decoder = DecoderFactory().decoder_for("protobuf", schema)
            elif channel.message_encoding == "json":
                decoder = json.loads
            else:
                decoder = bytes
            self._decoders[message.channel_id] = decoder
        return decoder(message.data)

    def decoded(self, topic: str) -> list:
        return [self.decode(m) for m in self.messages if m.topic == topic]

    @property
    def duration_ns(self) -> int:
        if not self.messages:
            return 0
        times = [m.log_time_ns for m in self.messages]
        return max(times) - min(times)


def read_mcap(path: Path | str, topics: set[str] | None = None, start_ns: int | None = None,
              end_ns: int | None = None) -> Recording:
    """Every readable message of ``path`` (only ``topics``, in ``[start_ns, end_ns]``, if given), in file order."""
    path = Path(path)
    messages: list[RecordedMessage] = []
    channels: dict[int, Channel] = {}
    found_schemas: dict[int, Schema] = {}
    metadata: dict[str, dict[str, str]] = {}
    chunks, complete, error = 0, False, None
    wanted: dict[int, bool] = {}
    with open(path, "rb") as fh:
        reader = StreamReader(fh, emit_chunks=True, validate_crcs=True)
        try:
            for record in reader.records:
                if isinstance(record, Chunk):
                    inner = breakup_chunk(record, validate_crc=True)  # whole, or raises: nothing half-read
                    chunks += 1
                else:
                    inner = [record]
                for rec in inner:
                    if isinstance(rec, Message):
                        keep = wanted.get(rec.channel_id)
                        if keep is None:
                            channel = channels.get(rec.channel_id)
                            keep = wanted[rec.channel_id] = channel is not None and (
                                topics is None or channel.topic in topics)
                        if keep and (start_ns is None or rec.log_time >= start_ns) and (
                                end_ns is None or rec.log_time <= end_ns):
                            messages.append(RecordedMessage(channels[rec.channel_id].topic, rec.log_time, rec.data,
                                                            rec.channel_id))
                    elif isinstance(rec, Channel):
                        channels[rec.id] = rec
                    elif isinstance(rec, Schema):
                        found_schemas[rec.id] = rec
                    elif isinstance(rec, Metadata):
                        metadata[rec.name] = dict(rec.metadata)
                    elif isinstance(rec, DataEnd | Footer):
                        complete = complete or isinstance(rec, Footer)
        except Exception as exc:  # a record cut short (EOF inside it, a bad CRC, undecompressable data)
            error = f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__
    return Recording(path, messages, channels, found_schemas, metadata, chunks, complete, error)


# ----------------------------------------------------------------------------- a race's recording
@dataclass
class PlanRecord:
    """Per player: planning steps' observation times (s), wall and CPU times (ms), statuses, iterations."""

    t: np.ndarray
    solve_ms: np.ndarray
    cpu_ms: np.ndarray
    status: list[str]
    iterations: np.ndarray


@dataclass
class RaceData:
    """A race as its recording holds it. Samples: ``t`` (N,) s, ``p``/``v``/``a`` (N, n, 3), ``progress``
    (N, n) m, ``attacker`` (N,) (-1 in a time trial). ``result`` is ``result.json``'s dictionary, or None if the
    recording stops before the finish."""

    players: list[str]
    setup: dict
    track: Track
    rules: Rules
    attacker0: int
    start_progress: np.ndarray
    t: np.ndarray
    p: np.ndarray
    v: np.ndarray
    a: np.ndarray
    progress: np.ndarray
    attacker: np.ndarray
    events: list[RaceEvent]
    plans: list[PlanRecord]
    result: dict | None
    provenance: dict[str, str]


class NotARaceRecording(ValueError):
    pass


def race_data(rec: Recording) -> RaceData:
    """Decode a race recording (``NotARaceRecording`` if it has no ``race`` metadata)."""
    meta = rec.metadata.get(META_RACE)
    if meta is None:
        raise NotARaceRecording(f"{rec.path}: no '{META_RACE}' metadata: not a race recording")
    players = json.loads(meta["players"])
    n = len(players)
    track = Track(from_mapping(TrackSpec, json.loads(meta["track_spec"]), file=f"{rec.path}:track_spec"),
                  meta.get("track_source", "<recorded>"))
    rules = from_mapping(Rules, json.loads(meta["rules"]), file=f"{rec.path}:rules")
    samples = [s for s in rec.decoded(schemas.SAMPLE) if len(s.drones) == n]
    count = len(samples)
    t = np.array([schemas.stamp_ns(s.timestamp) for s in samples], dtype=np.int64) * 1e-9
    arrays = {k: np.zeros((count, n, 3)) for k in ("position", "velocity", "acceleration")}
    progress = np.zeros((count, n))
    for k, s in enumerate(samples):
        for d in s.drones:
            for name, arr in arrays.items():
                vec = getattr(d, name)
                arr[k, d.player] = (vec.x, vec.y, vec.z)
            progress[k, d.player] = d.progress
    attacker = np.array([s.attacker for s in samples], dtype=np.int8)
    events = [_event(e) for e in rec.decoded(schemas.EVENTS)]
    plans = []
    for i in range(n):
        msgs = rec.decoded(schemas.plan_topic(i))
        plans.append(PlanRecord(np.array([schemas.stamp_ns(m.timestamp) * 1e-9 for m in msgs]),
                                np.array([m.solve_time_ms for m in msgs]), np.array([m.cpu_time_ms for m in msgs]),
                                [m.status for m in msgs], np.array([m.iterations for m in msgs], dtype=int)))
    results = rec.decoded(schemas.RESULT)
    result = results[-1] if results else (json.loads(rec.metadata[META_RESULT]["result"])
                                          if META_RESULT in rec.metadata else None)
    return RaceData(players, json.loads(meta["setup"]), track, rules, int(meta["attacker0"]),
                    np.array(json.loads(meta["start_progress"])), t, arrays["position"], arrays["velocity"],
                    arrays["acceleration"], progress, attacker, events, plans, result,
                    rec.metadata.get(META_PROVENANCE, {}))


def _event(msg) -> RaceEvent:
    return RaceEvent(schemas.stamp_ns(msg.timestamp) * 1e-9, msg.kind, None if msg.player < 0 else msg.player,
                     msg.detail)
