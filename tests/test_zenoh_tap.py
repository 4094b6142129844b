"""HIL/live recording: the tap records raw wire-protocol traffic from Zenoh keys into the race's MCAP file, byte
for byte and in order, and replay puts it back on the same keys."""

from __future__ import annotations

import socket
import time

import numpy as np

from groundstation.recording.config import load_recording_config
from groundstation.recording.mcap_sink import McapSink
from groundstation.recording.reader import read_mcap
from groundstation.recording.recorder import RaceRecorder
from groundstation.recording.replay import PublishOptions, publish
from groundstation.recording.zenoh_io import HIL_KEYS, ZenohTap
from onboard.protocol import MocapPose, StateEstimate, loopback_endpoint, mocap_pose_key, open_session, state_key


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _wait(predicate, timeout_s: float = 10.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.01)
    return predicate()


def _traffic(n: int) -> list[tuple[str, bytes]]:
    rng = np.random.default_rng(3)
    out = []
    for k in range(n):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        out.append((mocap_pose_key("drone0"), MocapPose(k * 10_000_000, rng.normal(size=3), q, k).encode()))
        if k % 2 == 0:
            out.append((state_key("drone1"), StateEstimate(k, rng.normal(size=3), rng.normal(size=3),
                                                           rng.normal(size=3), q, rng.normal(size=3), 0.01, 4, 1,
                                                           seq=k).encode()))
    return out


def test_tap_records_wire_traffic_and_replay_puts_it_back(tmp_path):
    port = _free_port()
    path = tmp_path / "hil.mcap"
    traffic = _traffic(60)
    recorder = RaceRecorder([McapSink(path, load_recording_config().mcap)])
    with open_session(listen=[loopback_endpoint(port)]) as publisher_side, \
            open_session(connect=[loopback_endpoint(port)]) as recorder_side:
        tap = ZenohTap(recorder_side, HIL_KEYS, recorder.write_raw)
        pubs = {key: publisher_side.declare_publisher(key) for key in dict.fromkeys(k for k, _ in traffic)}
        assert _wait(lambda: all(p.matching_status.matching for p in pubs.values()))
        for key, payload in traffic:
            pubs[key].put(payload)
            time.sleep(0.002)
        assert _wait(lambda: tap.count == len(traffic)), tap.count
        tap.close()
    recorder.close()
    rec = read_mcap(path)
    assert rec.complete
    # Zenoh keeps each key's order (across keys, callbacks of different subscribers may interleave).
    keys = dict.fromkeys(k for k, _ in traffic)
    for key in keys:
        mine = [m for m in rec.messages if m.topic == "/" + key]
        assert [m.data for m in mine] == [p for k, p in traffic if k == key]
        times = [m.log_time_ns for m in mine]
        assert times == sorted(times)
    decoded = [MocapPose.decode(m.data) for m in rec.messages if m.topic == "/mocap/drone0/pose"]
    assert [d.seq for d in decoded] == list(range(60))

    # Replay onto the same keys: a subscriber gets the same bytes in the recorded (log time) order.
    in_time_order = [(m.topic.lstrip("/"), m.data) for m in sorted(rec.messages, key=lambda m: m.log_time_ns)]
    got: list[tuple[str, bytes]] = []
    port = _free_port()
    with open_session(listen=[loopback_endpoint(port)]) as listener:
        sub = listener.declare_subscriber("**", lambda s: got.append((str(s.key_expr), s.payload.to_bytes())))
        sent = publish(rec, PublishOptions(rate=10.0), connect=[loopback_endpoint(port)], wait_for_subscriber_s=10)
        assert sent == len(traffic)
        assert _wait(lambda: len(got) == len(traffic))
        sub.undeclare()
    assert got == in_time_order
    assert sorted(got) == sorted(traffic)
