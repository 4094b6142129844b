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
from tests.polling import wait_until


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]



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
        assert wait_until(lambda: all(p.matching_status.matching for p in pubs.values()))
        for key, payload in traffic:
            pubs[key].put(payload)
            time.sleep(0.002)
        assert wait_until(lambda: tap.count == len(traffic)), tap.count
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
        assert wait_until(lambda: len(got) == len(traffic))
        sub.undeclare()
    assert got == in_time_order
    assert sorted(got) == sorted(traffic)


def test_a_wall_clock_race_records_referee_samples_and_wire_traffic_in_one_file(tmp_path):
    """The HIL/live recipe (ZenohTap's docstring): the recorder's race hooks on the wall clock and the tap on the
    same race clock write one file that re-judges and holds the wire traffic, each on one time base."""
    from dataclasses import replace

    from groundstation.race import RaceSetup, RaceStart
    from groundstation.recording.reader import race_data
    from groundstation.recording.replay import rejudge, selection
    from groundstation.referee import Referee
    from planners.planner_config import load_planner_config
    from planners.rules import load_rules
    from planners.track import load_track
    from sim_hil.execution import ExecutionMode
    from sim_hil.world_config import load_world_config

    track, rules = load_track("lemniscate"), replace(load_rules("high"), laps=1)
    s0 = np.array([track.start_s + 1.0, track.start_s])  # drone 1 starts behind: the attacker
    speed = np.array([1.5, 1.8])  # m/s, under both roles' limits
    setup = RaceSetup(("mpc_cvel", "mpc_sopt"), "lemniscate", "high", ExecutionMode("async"), laps=1)
    path = tmp_path / "race.mcap"
    config = load_recording_config()
    recorder = RaceRecorder([McapSink(path, config.mcap)], config)
    recorder.start(RaceStart(setup, track, rules, load_planner_config(), load_world_config(), 1, s0, 0.01))
    referee = Referee(track, rules, 1, 2, s0)
    port = _free_port()
    sent, times = [], []
    with open_session(listen=[loopback_endpoint(port)]) as drones, \
            open_session(connect=[loopback_endpoint(port)]) as groundstation:
        origin = time.monotonic_ns()
        tap = ZenohTap(groundstation, HIL_KEYS, recorder.write_raw, lambda: time.monotonic_ns() - origin)
        pub = drones.declare_publisher(state_key("drone0"))
        assert wait_until(lambda: pub.matching_status.matching)
        for k in range(40):
            t = (time.monotonic_ns() - origin) * 1e-9
            s = s0 + speed * t
            p, v = track.position(s), speed[:, None] * track.tangent(s)
            recorder.sample(t, p, v, np.zeros((2, 3)), referee, referee.update(t, p, v))
            times.append(t)
            q = np.array([1.0, 0.0, 0.0, 0.0])
            msg = StateEstimate(k, p[0], v[0], np.zeros(3), q, np.zeros(3), 0.01, 4, 1, seq=k).encode()
            pub.put(msg)
            sent.append(msg)
            time.sleep(0.01)
        assert wait_until(lambda: tap.count == len(sent)), tap.count
        tap.close()
    recorder.close()
    rec = read_mcap(path)
    assert rec.complete and tap.before_origin == 0
    race = race_data(rec)
    assert np.max(np.abs(race.t - np.array(times))) <= 1e-9 and race.players == ["mpc_cvel", "mpc_sopt"]
    assert rejudge(race).agrees
    wire = [m for m in rec.messages if m.topic == "/race/drone0/state"]
    assert [m.data for m in wire] == sent
    assert all(0 <= m.log_time_ns <= (times[-1] + 1.0) * 1e9 for m in wire)
    # One time base: a window of the race selects both the referee's samples and the wire traffic in it.
    window = selection(rec, PublishOptions(1.0, 0.1, 0.3))
    assert {"/race/referee/sample", "/race/drone0/state"} <= {m.topic for m in window}
