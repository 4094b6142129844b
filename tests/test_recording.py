"""Recording and replay of a race (issue 7): the MCAP file holds what the race saw, re-judges to the same verdict,
reads back after being cut short, opens with Foxglove's own schemas, and replays onto Zenoh in time."""

from __future__ import annotations

import hashlib
import json
import signal
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from foxglove_schemas_protobuf.Quaternion_pb2 import Quaternion
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory
from scipy.spatial.transform import Rotation
from scipy.stats import theilslopes

from groundstation.outputs import result_dict
from groundstation.race import RaceSetup, run_race
from groundstation.recording import encode, schemas
from groundstation.recording.config import load_recording_config
from groundstation.recording.reader import race_data, read_mcap
from groundstation.recording.recorder import mcap_recorder
from groundstation.recording.replay import PublishOptions, rejudge, rewrite, selection
from planners.plan import Plan, PlanStatus
from planners.track import load_track
from sim_hil.execution import ExecutionMode

ROOT = Path(__file__).resolve().parents[1]
GROUNDSTATION = [sys.executable, "-m", "groundstation.cli"]


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    """A real head-to-head race (one lap, with overtakes) recorded to race.mcap, and what the race returned."""
    folder = tmp_path_factory.mktemp("recorded")
    setup = RaceSetup(("mpc_cvel", "mpc_sopt"), "lemniscate", "high", ExecutionMode("sync"), seed=0, laps=1)
    path = folder / "race.mcap"
    outcome = run_race(setup, recorder=mcap_recorder(path))
    return path, outcome


def _cli(*args, timeout=120):
    return subprocess.run([*GROUNDSTATION, *args], capture_output=True, text=True, cwd=ROOT, timeout=timeout)


# ----------------------------------------------------------------------------- round trip
def test_decoded_states_equal_what_the_race_saw(recorded):
    path, outcome = recorded
    rec = read_mcap(path)
    assert rec.complete and rec.error is None and rec.chunks > 1
    race = race_data(rec)
    log = outcome.log
    assert np.array_equal(race.p, log.p) and np.array_equal(race.v, log.v) and np.array_equal(race.a, log.a)
    assert np.array_equal(race.progress, log.progress)
    assert np.array_equal(race.attacker, log.attacker)
    assert np.max(np.abs(race.t - log.t)) <= 1e-9  # integer nanoseconds on the wire
    assert race.players == ["mpc_cvel", "mpc_sopt"] and race.attacker0 == outcome.attacker0
    # Every planning step is there, with the timing the race measured.
    for i, player_log in enumerate(outcome.players):
        assert len(race.plans[i].t) == len(player_log.solve_times_s)
        assert np.allclose(race.plans[i].solve_ms, np.asarray(player_log.solve_times_s) * 1e3, rtol=0, atol=1e-9)
        assert np.allclose(race.plans[i].cpu_ms, np.asarray(player_log.cpu_times_s) * 1e3, rtol=0, atol=1e-9)
    assert race.result == json.loads(json.dumps(result_dict(outcome)))


def test_rejudged_recording_gives_the_same_verdict(recorded):
    path, outcome = recorded
    race = race_data(read_mcap(path))
    report = rejudge(race)
    assert report.agrees, report.differences
    res = outcome.result
    assert (report.result.winner, report.result.reason, report.result.laps) == (res.winner, res.reason, res.laps)
    assert report.result.overtakes == res.overtakes > 0
    assert [(e.kind, e.player, e.detail) for e in race.events] == [(e.kind, e.player, e.detail) for e in res.events]


def test_metadata_names_config_seed_planners_and_revision(recorded):
    path, outcome = recorded
    meta = read_mcap(path).metadata
    race = meta["race"]
    assert json.loads(race["players"]) == ["mpc_cvel", "mpc_sopt"] and race["seed"] == "0"
    assert json.loads(race["setup"])["mode"]["kind"] == "sync"
    assert json.loads(race["rules"])["laps"] == 1
    assert json.loads(race["planner_config"])["model"]["horizon"] == 20
    assert json.loads(race["track_spec"])["name"] == outcome.track.spec.name
    prov = meta["provenance"]
    head = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, cwd=ROOT).stdout.strip()
    assert prov["git_revision"] == (head or "unknown")
    assert json.loads(prov["checkpoints"]) == {"mpc_cvel": None, "mpc_sopt": None}
    assert json.loads(meta["result"]["result"])["winner"] == outcome.result.winner


def test_the_file_is_chunked_and_indexed_for_seeking_readers(recorded):
    path, _ = recorded
    with open(path, "rb") as fh:
        summary = make_reader(fh).get_summary()
    assert summary is not None and len(summary.chunk_indexes) > 1
    assert all(ci.compression == "zstd" and ci.message_index_offsets for ci in summary.chunk_indexes)
    counts = summary.statistics.channel_message_counts
    by_topic = {summary.channels[c].topic: n for c, n in counts.items()}
    assert by_topic == dict(read_mcap(path).counts())


# ----------------------------------------------------------------------------- Foxglove schemas
def _decoded_with_file_schemas(path: Path, topic: str) -> list:
    """Messages of ``topic`` decoded by mcap-protobuf-support from the schema stored in the file."""
    with open(path, "rb") as fh:
        reader = make_reader(fh, decoder_factories=[DecoderFactory()])
        return [msg for _, _, _, msg in reader.iter_decoded_messages(topics=[topic])]


def test_scene_opens_with_foxglove_schemas_and_draws_the_track(recorded):
    path, _ = recorded
    rec = read_mcap(path)
    names = {c.topic: rec.schemas[c.schema_id].name for c in rec.channels.values()}
    assert names["/scene/track"] == names["/scene/drones"] == names["/scene/plans"] == "foxglove.SceneUpdate"
    assert names["/tf"] == "foxglove.FrameTransforms"
    track = load_track("lemniscate")
    scene = SceneUpdate.FromString(_decoded_with_file_schemas(path, "/scene/track")[0].SerializeToString())
    entities = {e.id: e for e in scene.entities}
    gates = entities["gates"].lines
    assert len(gates) == len(track.gates)
    for line, gate in zip(gates, track.gates, strict=True):
        corners = np.array([[p.x, p.y, p.z] for p in line.points])
        assert np.allclose(corners.mean(axis=0), gate.center)
        # The frame spans the gate's width and height along its axes.
        assert np.isclose(np.ptp(corners @ gate.width_axis), gate.width)
        assert np.isclose(np.ptp(corners @ gate.height_axis), gate.height)
    centre = np.array([[p.x, p.y, p.z] for p in entities["track"].lines[0].points])
    assert np.allclose([track.distance(q, track.project(q)) for q in centre[::10]], 0.0, atol=1e-6)


def test_drone_scene_and_transforms_follow_the_recorded_states(recorded):
    path, outcome = recorded
    log = outcome.log
    drones = _decoded_with_file_schemas(path, "/scene/drones")
    tfs = _decoded_with_file_schemas(path, "/tf")
    assert len(drones) == len(tfs) >= 0.2 * len(log.t)
    for scene, tf in zip(drones[::20], tfs[::20], strict=True):
        t = schemas.stamp_ns(scene.entities[0].timestamp) * 1e-9
        k = int(np.argmin(np.abs(log.t - t)))
        for i, entity in enumerate(scene.entities):
            body = entity.cylinders[0].pose.position
            assert np.allclose([body.x, body.y, body.z], log.p[k, i])
            tr = tf.transforms[i]
            assert tr.child_frame_id == f"drone{i}" and tr.parent_frame_id == "world"
            assert np.allclose([tr.translation.x, tr.translation.y, tr.translation.z], log.p[k, i])
            # The attitude's body z axis is the thrust direction a + g e_z (scipy reads x, y, z, w).
            z_b = Rotation.from_quat([tr.rotation.x, tr.rotation.y, tr.rotation.z, tr.rotation.w]).apply([0, 0, 1])
            thrust = log.a[k, i] + np.array([0.0, 0.0, encode.STANDARD_GRAVITY_MPS2])
            assert np.allclose(z_b, thrust / np.linalg.norm(thrust), atol=1e-9)


def test_plan_scene_and_plan_messages_hold_the_planned_horizons(recorded):
    path, _ = recorded
    plans = _decoded_with_file_schemas(path, "/race/drone1/plan")
    scenes = _decoded_with_file_schemas(path, "/scene/plans")
    assert plans and all(p.planner == "mpc_sopt" and p.horizon == 20 for p in plans)
    first = plans[0]
    states = np.array(first.states).reshape(first.horizon + 1, 11)
    assert len(first.inputs) == 4 * first.horizon and len(first.opponent) == len(first.states)
    mine = next(s for s in scenes if s.entities[0].id == "plan1")
    points = np.array([[p.x, p.y, p.z] for p in mine.entities[0].lines[0].points])
    assert np.array_equal(points, states[:, 0:3])


# ----------------------------------------------------------------------------- encodings at the edge
def test_quaternions_go_to_foxglove_order_and_back():
    rng = np.random.default_rng(0)
    for _ in range(20):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        fox = schemas.to_foxglove_quaternion(q)
        assert (fox.x, fox.y, fox.z, fox.w) == tuple(q[[1, 2, 3, 0]])
        assert np.array_equal(schemas.from_foxglove_quaternion(fox), q)
        # Same rotation to an independent implementation that reads (x, y, z, w).
        wxyz = Rotation.from_quat([fox.x, fox.y, fox.z, fox.w]).as_quat(scalar_first=True)
        assert np.allclose(wxyz, q) or np.allclose(wxyz, -q)
    quarter_turn_z = schemas.from_foxglove_quaternion(Quaternion(x=0.0, y=0.0, z=np.sqrt(0.5), w=np.sqrt(0.5)))
    assert np.allclose(quarter_turn_z, [np.sqrt(0.5), 0, 0, np.sqrt(0.5)])


def test_flat_attitude_and_matrix_conversion_against_scipy():
    rng = np.random.default_rng(1)
    for _ in range(50):
        r = Rotation.random(random_state=rng)
        q = encode.quaternion_from_matrix(r.as_matrix())
        assert np.allclose(Rotation.from_quat(q, scalar_first=True).as_matrix(), r.as_matrix(), atol=1e-12)
        a, v = rng.normal(size=3) * 3, rng.normal(size=3)
        rot = Rotation.from_quat(encode.flat_attitude(a, v), scalar_first=True)
        thrust = a + np.array([0.0, 0.0, encode.STANDARD_GRAVITY_MPS2])
        assert np.allclose(rot.apply([0, 0, 1]), thrust / np.linalg.norm(thrust))
        x_b = rot.apply([1, 0, 0])
        assert x_b @ np.array([v[0], v[1], 0.0]) > 0  # nose along the horizontal velocity


def test_wire_helpers_match_the_protobuf_library():
    rng = np.random.default_rng(2)
    plan = Plan(0.25, 0.1, rng.normal(size=(21, 11)), rng.normal(size=(20, 4)), PlanStatus.MAX_ITER,
                rng.normal(size=(21, 11)), 7, 0.004, 1.5, "note")
    msg = schemas.PlanMessage.FromString(encode.plan_message(1_250_000_000, 1, "mpg", plan, 0.004, 0.003, 0.3))
    assert np.array_equal(np.array(msg.states).reshape(21, 11), plan.states)
    assert np.array_equal(np.array(msg.inputs).reshape(20, 4), plan.inputs)
    assert np.array_equal(np.array(msg.opponent).reshape(21, 11), plan.opponent)
    assert (msg.status, msg.iterations, msg.planner, msg.message) == ("max_iter", 7, "mpg", "note")
    assert schemas.stamp_ns(msg.t0) == 250_000_000 and schemas.stamp_ns(msg.activation) == 300_000_000
    scene = encode.plan_scene(0, 0, plan, load_recording_config().scene)
    points = np.array([[p.x, p.y, p.z] for p in scene.entities[0].lines[0].points])
    assert np.array_equal(points, plan.states[:, 0:3])


# ----------------------------------------------------------------------------- cut short
def test_a_file_cut_anywhere_reads_up_to_its_last_whole_chunk(recorded, tmp_path):
    path, _ = recorded
    whole = read_mcap(path)
    data = path.read_bytes()
    for fraction in (0.23, 0.5, 0.81, 0.999):
        cut = tmp_path / f"cut{fraction}.mcap"
        cut.write_bytes(data[: int(len(data) * fraction)])
        part = read_mcap(cut)
        assert not part.complete and 0 < part.chunks <= whole.chunks
        n = len(part.messages)
        assert 0 < n <= len(whole.messages)
        assert (n < len(whole.messages)) == (part.chunks < whole.chunks)  # only the summary lost at 99.9 %
        assert [(m.topic, m.log_time_ns, m.data) for m in part.messages] == \
            [(m.topic, m.log_time_ns, m.data) for m in whole.messages[:n]]
        assert rejudge(race_data(part)).agrees


def test_rulings_not_made_from_states_are_replayed_from_the_recording(recorded):
    """A ruling the referee cannot make from states (a player left without a valid plan) is taken from the
    recorded events, at its recorded time, and decides the re-judged race as it decided the race."""
    from dataclasses import replace

    from groundstation.recording.replay import judge_states
    from groundstation.referee import RaceEvent, Referee

    if not hasattr(Referee, "no_valid_plan"):
        pytest.skip("this referee has no no-valid-plan ruling")
    path, _ = recorded
    race = race_data(read_mcap(path))
    k = len(race.t) // 3
    t_np = float(race.t[k])
    doctored = replace(race, events=[e for e in race.events if e.t <= t_np]
                       + [RaceEvent(t_np, "violation", 1, "NP: no valid plan for 0.50 s (3 failed planning steps)")],
                       result=None)
    result = judge_states(doctored)
    assert (result.winner, result.rule, result.duration) == (0, "NP", pytest.approx(t_np))
    assert judge_states(race).to_dict() == rejudge(race).result.to_dict()  # nothing external: the plain judge


def test_a_finish_from_outside_is_replayed_from_the_recording(recorded):
    """A race ended from outside the rules (here: the HIL referee falling behind, as on a starved machine) is
    re-judged as the samples up to it judge, then ended at the recorded time: the same verdict as the plain judge
    over the samples before the finish (an independent run), with the recorded finish as its last event; found
    in the events topic or, where that missed it, in the recorded verdict's events."""
    from dataclasses import replace

    from groundstation.recording.replay import judge_states
    from groundstation.referee import RaceEvent, judge

    path, _ = recorded
    race = race_data(read_mcap(path))
    k = len(race.t) // 2
    t_stop = float(race.t[k]) + 0.004                    # between two 100 Hz samples
    stop = RaceEvent(t_stop, "finish", None, "the referee fell 1.09 s behind the race (this computer starved the "
                     "groundstation)")
    assert stop.external_finish
    assert not RaceEvent(1.0, "finish", None, "race ended by a violation").external_finish
    assert not RaceEvent(1.0, "finish", 0, "player 0 completed 1 laps").external_finish
    before = [e for e in race.events if e.t <= t_stop]
    plain = judge(race.track, race.rules, race.t[:k + 1], race.p[:k + 1], race.v[:k + 1], race.attacker0,
                  race.start_progress)
    in_topic = replace(race, events=[*before, stop], result=None)
    in_verdict = replace(race, events=before, result={"events": [e.to_dict() for e in [*before, stop]]})
    for doctored in (in_topic, in_verdict):
        result = judge_states(doctored)
        assert result.events[-1] == stop and result.events[:-1] == plain.events
        assert (result.winner, result.reason, result.time_as_defender) == \
            (plain.winner, plain.reason, plain.time_as_defender)
        assert result.duration == pytest.approx(float(race.t[k]))


def test_replay_judge_fails_on_a_doctored_recording(recorded, tmp_path):
    """Copy the recording with player 1 lifted 3 m off the track: the referee must now see R5."""
    path, _ = recorded

    def lift(topic: str, data: bytes) -> bytes:
        if topic != schemas.SAMPLE:
            return data
        sample = schemas.RefereeSample.FromString(data)
        sample.drones[1].position.z += 3.0
        return sample.SerializeToString()

    doctored = tmp_path / "doctored.mcap"
    rewrite(read_mcap(path), doctored, load_recording_config().mcap, lift)
    proc = _cli("replay", str(doctored), "--judge")
    assert proc.returncode == 1, proc.stdout + proc.stderr
    assert "DISAGREES" in proc.stdout and "R5" in proc.stdout
    good = _cli("replay", str(path), "--judge")
    assert good.returncode == 0 and "agrees" in good.stdout


def test_repair_makes_a_cut_file_complete_and_indexed(recorded, tmp_path):
    path, _ = recorded
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    part = read_mcap(cut)
    proc = _cli("replay", str(cut), "--repair", str(tmp_path / "fixed.mcap"))
    assert proc.returncode == 0, proc.stderr
    with open(tmp_path / "fixed.mcap", "rb") as fh:
        summary = make_reader(fh).get_summary()
    assert summary is not None and summary.statistics.message_count == len(part.messages)
    fixed = read_mcap(tmp_path / "fixed.mcap")
    assert fixed.complete and [(m.topic, m.log_time_ns, m.data) for m in fixed.messages] == \
        [(m.topic, m.log_time_ns, m.data) for m in part.messages]


def test_replay_info_and_plot_from_the_command_line(recorded, tmp_path):
    path, outcome = recorded
    proc = _cli("replay", "--info", str(path))
    assert proc.returncode == 0, proc.stderr
    assert "complete" in proc.stdout and "mpc_cvel" in proc.stdout and "mpc_sopt" in proc.stdout
    counts = read_mcap(path).counts()
    for topic in ("/race/referee/sample", "/scene/track", "/race/drone0/plan"):
        assert any(line.split()[0] == topic and line.split()[-1] == str(counts[topic])
                   for line in proc.stdout.splitlines())
    assert f"player {outcome.result.winner} wins" in proc.stdout
    proc = _cli("replay", str(path), "--plot", "--out", str(tmp_path / "plots"))
    assert proc.returncode == 0, proc.stderr
    for name in ("trajectories.png", "timing.png"):
        assert (tmp_path / "plots" / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_replay_rejects_what_is_not_a_recording(tmp_path):
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"not an mcap file at all")
    assert _cli("replay", str(junk), "--judge").returncode == 2
    assert _cli("replay", str(tmp_path / "missing.mcap")).returncode == 2


# ----------------------------------------------------------------------------- --publish
def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _listen(port: int, expect: int, tmp_path: Path):
    """Start tests/zenoh_listener.py; return the process once it is subscribed."""
    out = tmp_path / f"received{port}.json"
    proc = subprocess.Popen([sys.executable, str(ROOT / "tests" / "zenoh_listener.py"), f"tcp/127.0.0.1:{port}",
                             "**", str(expect), str(out)], stdout=subprocess.PIPE, text=True, cwd=ROOT)
    try:
        assert proc.stdout.readline().strip() == "ready"
    except BaseException:
        proc.kill()
        proc.wait()
        raise
    return proc, out


@pytest.mark.parametrize("rate", [1.0, 2.0])
def test_publish_reproduces_recorded_order_and_timing(recorded, tmp_path, rate):
    path, _ = recorded
    start, end = 2.0, 2.0 + rate  # one second of wall time
    expected = selection(read_mcap(path), PublishOptions(rate, start, end))
    port = _free_port()
    listener, out = _listen(port, len(expected), tmp_path)
    try:
        proc = _cli("replay", str(path), "--publish", "--connect", f"tcp/127.0.0.1:{port}", "--rate", str(rate),
                    "--start", str(start), "--end", str(end), "--wait", "10")
        assert proc.returncode == 0, proc.stderr
        assert listener.wait(timeout=30) == 0
    finally:
        if listener.poll() is None:
            listener.kill()
            listener.wait()
    got = json.loads(out.read_text())
    assert [k for k, *_ in got] == [m.topic.lstrip("/") for m in expected]
    assert [log for _, _, log, _ in got] == [m.log_time_ns for m in expected]
    recv = np.array([r for _, r, _, _ in got], dtype=np.int64)
    log = np.array([m.log_time_ns for m in expected], dtype=np.int64)
    # Arrival times against recorded times: slope 1 / rate (the scaling; Theil-Sen, which a stall does not tilt) ...
    slope = theilslopes((recv - recv[0]) * 1e-9, (log - log[0]) * 1e-9)[0]
    assert abs(slope * rate - 1.0) < 0.02, slope
    # ... and each message on its schedule within a few ms, a constant delivery latency aside. A loaded two-core
    # machine stalls a process now and then (the schedule is absolute, so replay catches up after a stall):
    # most messages, not all. tools/bench_replay.py measures the distribution.
    offset_ms = ((recv - recv[0]) - (log - log[0]) / rate) * 1e-6
    error_ms = np.abs(offset_ms - np.median(offset_ms))
    assert np.median(error_ms) < 2.0 and np.mean(error_ms < 5.0) >= 0.75, np.percentile(error_ms, [50, 75, 90])


def test_publish_selects_topics(recorded, tmp_path):
    path, _ = recorded
    options = PublishOptions(4.0, 1.0, 1.5, ("/race/referee/events", "/race/referee/sample"))
    expected = selection(read_mcap(path), options)
    assert {m.topic for m in expected} <= {"/race/referee/events", "/race/referee/sample"} and len(expected) > 40
    port = _free_port()
    listener, out = _listen(port, len(expected), tmp_path)
    try:
        proc = _cli("replay", str(path), "--publish", "--connect", f"tcp/127.0.0.1:{port}", "--rate", "4",
                    "--start", "1", "--end", "1.5", "--topics", *options.topics, "--wait", "10")
        assert proc.returncode == 0, proc.stderr
        assert listener.wait(timeout=30) == 0
    finally:
        if listener.poll() is None:
            listener.kill()
            listener.wait()
    got = json.loads(out.read_text())
    assert [(k, t) for k, _, t, _ in got] == [(m.topic.lstrip("/"), m.log_time_ns) for m in expected]
    assert [digest for *_, digest in got] == [hashlib.sha1(m.data).hexdigest() for m in expected]


def test_publish_loops_until_interrupted(recorded, tmp_path):
    """``--loop`` starts over at the end: the subscriber sees the selection again and again, in order, until the
    publisher is interrupted (SIGINT, as Ctrl-C), which it survives with exit 0."""
    path, _ = recorded
    options = PublishOptions(4.0, 1.0, 1.25, ("/race/referee/sample",))
    expected = [m.log_time_ns for m in selection(read_mcap(path), options)]
    assert len(expected) > 10
    port = _free_port()
    listener, out = _listen(port, 3 * len(expected), tmp_path)
    procs = [listener]
    try:
        publisher = subprocess.Popen([*GROUNDSTATION, "replay", str(path), "--publish", "--connect",
                                      f"tcp/127.0.0.1:{port}", "--rate", "4", "--start", "1", "--end", "1.25",
                                      "--topics", *options.topics, "--loop", "--wait", "10"],
                                     cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        procs.append(publisher)
        assert listener.wait(timeout=60) == 0
        assert publisher.poll() is None  # still looping
        publisher.send_signal(signal.SIGINT)
        _, err = publisher.communicate(timeout=30)
        assert publisher.returncode == 0, err
        assert "interrupted" in err
    finally:
        for proc in procs:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    got = json.loads(out.read_text())
    assert [log for _, _, log, _ in got[: 3 * len(expected)]] == 3 * expected


@pytest.mark.parametrize("command", ["race", "replay"])
def test_a_bad_recording_config_is_refused_with_file_field_and_reason(recorded, tmp_path, command):
    bad = tmp_path / "recording.yaml"
    bad.write_text((ROOT / "configs" / "recording.yaml").read_text().replace("compression: zstd",
                                                                            "compression: gzip"))
    args = (["race", "--world", "fast", "--players", "mpc_cvel", "--laps", "1", "--out", str(tmp_path / "r"), "--quiet"]
            if command == "race" else ["replay", str(recorded[0])])
    proc = _cli(*args, "--recording-config", str(bad))
    assert proc.returncode == 2, proc.stderr
    assert f"{bad}: mcap.compression: must be one of" in proc.stderr and "'gzip'" in proc.stderr
    assert not (tmp_path / "r" / "race.mcap").exists()


def test_a_bad_view_option_is_refused_with_its_reason(tmp_path):
    proc = _cli("race", "--players", "mpc_cvel", "--laps", "1", "--view", "--view-port", "70000", "--out",
                str(tmp_path / "r"), "--quiet")
    assert proc.returncode == 2 and "--view-port: must be a TCP port, got 70000" in proc.stderr, proc.stderr


def test_tournament_keeps_one_recording_per_race_when_asked(tmp_path):
    from groundstation.tournament import plan_tournament, run_tournament

    tasks = plan_tournament(["mpc_cvel", "mpc_sopt"], ["lemniscate"], starts=1, laps=1)[:1]
    quiet = run_tournament(tasks, tmp_path / "plain", workers=1, progress=False)
    assert "recording" not in quiet[0] and not (tmp_path / "plain" / "recordings").exists()
    rows = run_tournament(tasks, tmp_path / "recorded", workers=1, progress=False, record=True)
    path = tmp_path / "recorded" / rows[0]["recording"]
    race = race_data(read_mcap(path))
    assert race.result["winner"] == rows[0]["winner"] == quiet[0]["winner"]
    assert rejudge(race).agrees


def test_model_checkpoints_are_named_with_their_hash():
    from groundstation.recording.recorder import _checkpoints

    shipped = ROOT / "planners" / "lmpg" / "models" / "lmpg_lemniscate.pt"
    found = _checkpoints(["lmpg", f"lmpg@{shipped}", "mpc_cvel"], "lemniscate")
    digest = hashlib.sha256(shipped.read_bytes()).hexdigest()
    assert found["lmpg"] == {"path": str(shipped), "sha256": digest} == found[f"lmpg@{shipped}"]
    assert found["mpc_cvel"] is None
