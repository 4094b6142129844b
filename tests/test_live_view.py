"""``race --view``: a WebSocket client speaking the Foxglove protocol connects to a live race on 127.0.0.1,
subscribes, and receives the scene, decodable from the schemas the server advertises."""

from __future__ import annotations

import base64
import json
import re
import struct
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
from mcap.records import Schema
from mcap_protobuf.decoder import DecoderFactory
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

from planners.track import load_track

ROOT = Path(__file__).resolve().parents[1]
MESSAGE_DATA = 0x01  # Foxglove WebSocket protocol: server binary opcode of a message


def _decoder(channel: dict):
    """A decoder built from the advertised schema alone (as Foxglove builds its own)."""
    data = base64.b64decode(channel["schema"])
    return DecoderFactory().decoder_for("protobuf", Schema(id=1, name=channel["schemaName"], encoding="protobuf",
                                                           data=data))


def test_a_websocket_client_receives_the_live_scene(tmp_path):
    out = tmp_path / "live"
    proc = subprocess.Popen(
        [sys.executable, "-m", "groundstation.cli", "race", "--world", "fast", "--players", "mpc_cvel", "--laps", "1",
         "--no-record", "--view", "--view-port", "0", "--view-rate", "0", "--view-wait", "60", "--out", str(out),
         "--quiet"],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    received: dict[str, list] = {"/scene/track": [], "/scene/drones": [], "/race/referee/sample": []}
    try:
        line = proc.stderr.readline()
        match = re.search(r"ws://127\.0\.0\.1:(\d+)", line)
        assert match, line
        with connect(f"ws://127.0.0.1:{match.group(1)}", subprotocols=["foxglove.sdk.v1"], open_timeout=20) as ws:
            info = json.loads(ws.recv(timeout=20))
            assert info["op"] == "serverInfo"
            channels = {}
            while set(received) - set(channels):
                msg = json.loads(ws.recv(timeout=20))
                if msg["op"] == "advertise":
                    channels.update({c["topic"]: c for c in msg["channels"]})
            subs = {k: channels[topic] for k, topic in enumerate(received, start=1)}
            ws.send(json.dumps({"op": "subscribe",
                                "subscriptions": [{"id": k, "channelId": c["id"]} for k, c in subs.items()]}))
            decoders = {k: _decoder(c) for k, c in subs.items()}
            deadline = time.monotonic() + 60
            try:
                while time.monotonic() < deadline and not all(len(v) >= 5 for k, v in received.items()
                                                              if k != "/scene/track"):
                    frame = ws.recv(timeout=20)
                    if isinstance(frame, bytes) and frame[0] == MESSAGE_DATA:
                        sub_id, log_ns = struct.unpack_from("<IQ", frame, 1)
                        received[subs[sub_id]["topic"]].append((log_ns, decoders[sub_id](frame[13:])))
            except ConnectionClosed:
                pass  # the race finished
        assert proc.wait(timeout=120) == 0, proc.stderr.read()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert not (out / "race.mcap").exists()
    track = load_track("lemniscate")
    _, scene = received["/scene/track"][0]
    gates = next(e for e in scene.entities if e.id == "gates")
    assert len(gates.lines) == len(track.gates)
    for line, gate in zip(gates.lines, track.gates, strict=True):
        assert np.allclose(np.mean([[p.x, p.y, p.z] for p in line.points], axis=0), gate.center)
    assert len(received["/scene/drones"]) >= 5 and len(received["/race/referee/sample"]) >= 5
    for log_ns, scene in received["/scene/drones"]:
        body = scene.entities[0].cylinders[0].pose.position
        p = np.array([body.x, body.y, body.z])
        assert track.distance(p, track.project(p)) <= track.track_limit
        assert log_ns == scene.entities[0].timestamp.seconds * 10**9 + scene.entities[0].timestamp.nanos
    times = [log for log, _ in received["/race/referee/sample"]]
    assert times == sorted(times)


def test_the_live_view_skips_raw_wire_topics_it_cannot_serve():
    """A HIL race's recorder also writes the raw wire traffic (schema-less bytes, ``ZenohTap``) to its sinks: the
    live view leaves those out (a viewer could not decode them) and serves the rest."""
    from groundstation.recording.config import load_recording_config
    from groundstation.recording.live import LiveView
    from groundstation.recording.schemas import SchemaDef, Topic

    view = LiveView(load_recording_config().live, port=0)
    try:
        raw = Topic("/mocap/d0/pose", SchemaDef("", "", b"", "zenoh/bytes"))
        view.write(raw, 0, b"\x01\x02")
        view.write(raw, 1, b"\x03")
        view.write(Topic("/notes", SchemaDef("", "", b"", "json")), 2, b"{}")
        assert view._channels["/mocap/d0/pose"] is None and view._channels["/notes"] is not None
    finally:
        view.close()
