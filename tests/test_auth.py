"""Authentication of the Zenoh links (issue 8): the default config listens nowhere but the loopback endpoints it
is given; with tools/zenoh_secure.py's credentials, a session without them (or with a wrong password) can neither
command a drone, nor inject references or poses, nor read its state, while the authorised groundstation can.
Real processes (emulator, onboard), real Zenoh user/password authentication on loopback."""

from __future__ import annotations

import json
import time

import numpy as np
import pytest

from groundstation.hil_link import DroneLink
from groundstation.hil_world import DronePlacement, Mesh, start_hil
from groundstation.processes import ProcessGroup
from onboard import protocol as P
from tests.test_hil import _events, _land_softly, _pids_mentioning, _take_off
from tools.zenoh_secure import write_secure_configs

pytestmark = pytest.mark.slow


def test_default_config_listens_only_where_told():
    import zenoh

    conf = zenoh.Config.from_file(str(P.ZENOH_CONFIG))
    assert json.loads(conf.get_json("mode")) == "peer"
    assert json.loads(conf.get_json("listen/endpoints")) == []
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is False
    assert json.loads(conf.get_json("scouting/gossip/enabled")) is False
    mesh = Mesh()
    for _ in range(5):
        listen, connect = mesh.next()
        assert all(e.startswith("tcp/127.0.0.1:") for e in listen + connect)


def test_strangers_cannot_command_inject_or_listen(tmp_path):
    secure = tmp_path / "zenoh"
    configs = write_secure_configs(secure, ["d0"])
    wrong = tmp_path / "wrong.json5"
    wrong.write_text(configs["groundstation"].read_text().replace('"password": "', '"password": "x'))
    group = ProcessGroup(tmp_path / "logs", stop_timeout_s=3.0)
    mesh = Mesh(secure_dir=secure)
    listen, connect = mesh.next()
    session = P.open_session(listen, connect, mesh.config("groundstation"))
    strangers, link = [], None
    try:
        start_hil(group, mesh, [DronePlacement("d0", (0.0, 0.0, 0.0))], 0, metrics_dir=tmp_path)
        link = DroneLink(session, ["d0"], record_truth=True)
        link.wait_alive(["d0"], 60)
        link.wait_states(lambda s: s.has(P.StateFlag.ESTIMATE_FRESH), 30, "fresh estimates")
        _take_off(link, "d0", 1.0)                       # the authorised groundstation commands the drone
        heard = []
        for config in (None, wrong):                     # no credentials; a wrong password
            s = P.open_session([], list(mesh.endpoints), config)
            strangers.append(s)
            s.declare_subscriber(P.state_key("d0"), lambda sample: heard.append(sample))
        time.sleep(1.0)
        k0 = len(link.truth_log["d0"])
        sent = 0
        n = 100
        for s in strangers:
            cmd = P.reliable_publisher(s, P.command_key("d0"))
            ref = P.reliable_publisher(s, P.reference_key("d0"))
            pose = P.reliable_publisher(s, P.mocap_pose_key("d0"))
            for i in range(n):
                now = time.monotonic_ns()
                cmd.put(P.Command(P.CommandKind.KILL if i % 2 else P.CommandKind.LAND, now, seq=10_000 + i).encode())
                p = np.tile([2.0, 2.0, 2.0], (3, 1))
                ref.put(P.Reference(now, 0.1, p, np.zeros((3, 3)), np.zeros((3, 3)), np.zeros((2, 3)),
                                    stamp_ns=now).encode())
                pose.put(P.MocapPose(now, np.array([0.5, 0.0, 1.0]), np.array([1.0, 0, 0, 0])).encode())
                sent += 3
                time.sleep(0.002)
        time.sleep(0.5)
        st = link.state["d0"]
        p = np.array([m.p for m in link.truth_log["d0"][k0:]])
        print(f"strangers sent {sent} commands, references and poses; heard {len(heard)} states; the drone "
              f"stayed in {st.mode.name}, hover error max {np.abs(p - [0, 0, 1.0]).max() * 100:.1f} cm")
        assert st.mode is P.FlightMode.HOVER and not st.has(P.StateFlag.KILLED)
        assert np.linalg.norm(p - np.array([0.0, 0.0, 1.0]), axis=1).max() < 0.05
        assert not heard, "a stranger read the drone's state"
        authorised = link.send("d0", P.CommandKind.LAND)  # the groundstation still can
        link.wait_states(lambda s: s.last_command_seq == authorised, 2, "the authorised LAND")
        _land_softly(link, "d0")
        onboard = next(c for c in group.children if c.name == "onboard-d0")
        group.stop(onboard)
    finally:
        for s in strangers:
            s.close()
        if link is not None:
            link.close()
        group.stop_all()
        session.close()
    metrics = json.loads((tmp_path / "onboard-d0-metrics.json").read_text())
    assert metrics["references"] == {"accepted": 0, "refused": 0}          # not one stranger's reference arrived
    assert not metrics["rejected_messages"]["command"]
    assert not [e for e in _events(link, "d0", P.SimEventKind.DISARMED) if e.value == 1.0], "a stranger's KILL"
    assert not _pids_mentioning(str(tmp_path))
