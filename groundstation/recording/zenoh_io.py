"""Zenoh for recording and replay: topic <-> key mapping, and the tap that records raw Zenoh traffic.

Sessions come from ``onboard.protocol.open_session`` (the stack's one peer configuration: peer mode, no
multicast scouting, no gossip, explicit endpoints). The mapping between recorded topics and Zenoh keys is the
identity up to the leading ``/``: topic ``/mocap/drone0/pose`` is key ``mocap/drone0/pose``, so a replayed
file puts each message back on the key it came from (or under a prefix).

HIL and live races: :class:`ZenohTap` subscribes to key expressions (the raw mocap, estimates and motor
commands of the wire protocol's key space, ``onboard/protocol.py``) and hands every sample's bytes, as they
are, to :meth:`RaceRecorder.write_raw <groundstation.recording.recorder.RaceRecorder.write_raw>`, stamped
with the race clock. Its callback runs on Zenoh's own threads and only copies bytes into the file's chunk
buffer: it does not wait for, or slow, the race loop.
"""

from __future__ import annotations

import struct
import time
from collections.abc import Callable, Sequence

import zenoh

#: Replayed samples carry their recorded log time (int64 ns, little-endian) as attachment.
ATTACHMENT = struct.Struct("<q")
#: What a HIL or live race records from the wire protocol's key space (the key table of onboard/protocol.py):
#: raw mocap, state estimates, references, commands, the referee's roles and events, and (HIL) the
#: emulator's ground truth with rotor speeds, and its events. A race whose recorder also gets the referee's
#: samples (``groundstation.hil_race``) leaves out ``race/referee/events``: the recorder writes those, decoded,
#: on the same topic ``/race/referee/events``, which raw bytes would corrupt.
HIL_KEYS = ("mocap/*/pose", "race/*/state", "race/*/reference", "race/*/command", "race/referee/roles",
            "race/referee/events", "sim/*/truth", "sim/*/event")


def topic_key(topic: str, prefix: str = "") -> str:
    """Recorded topic -> Zenoh key (``/race/referee/events`` -> ``race/referee/events``)."""
    return prefix + topic.lstrip("/")


def key_topic(key: str) -> str:
    """Zenoh key -> recorded topic."""
    return "/" + key


class ZenohTap:
    """Records every sample on ``key_exprs`` through ``write_raw(topic, t_ns, data, message_encoding)``, stamped
    ``clock_ns()``: the race clock of the file's other messages (integer ns, 0 at the race's origin), e.g.
    ``lambda: time.monotonic_ns() - origin_ns``. A sample before the origin (negative time) is not recorded but
    counted in :attr:`before_origin`. Close the tap (or use ``with``) before closing the recorder.

    A HIL or live race records itself like the fast world, plus the tap::

        recorder = RaceRecorder([McapSink(out / "race.mcap", config.mcap)], config)
        recorder.start(RaceStart(...))                       # metadata: setup, track, rules, configs, seed
        origin = time.monotonic_ns()                         # race time 0
        tap = ZenohTap(session, HIL_KEYS, recorder.write_raw, lambda: time.monotonic_ns() - origin)
        ...  recorder.sample(t, p, v, a, referee, events)    # from the one thread that judges, t in race s
        tap.close(); recorder.finish(outcome)
    """

    def __init__(self, session: zenoh.Session, key_exprs: Sequence[str],
                 write_raw: Callable[[str, int, bytes, str], None], clock_ns: Callable[[], int] = time.monotonic_ns):
        self._write = write_raw
        self._clock = clock_ns
        self.count = 0
        self.before_origin = 0
        self._subscribers = [session.declare_subscriber(k, self._on_sample) for k in key_exprs]

    def _on_sample(self, sample: zenoh.Sample) -> None:
        t_ns = self._clock()
        if t_ns < 0:
            self.before_origin += 1
            return
        self._write(key_topic(str(sample.key_expr)), t_ns, sample.payload.to_bytes(), str(sample.encoding))
        self.count += 1

    def close(self) -> None:
        for sub in self._subscribers:
            sub.undeclare()
        self._subscribers = []

    def __enter__(self) -> ZenohTap:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
