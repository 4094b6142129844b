"""Authentication and access control of the Zenoh links (issue 8): the default config listens nowhere but the
loopback endpoints it is given; with tools/zenoh_secure.py's configs a session without credentials (no client
certificate, a certificate of another CA, plain TCP; or, in user/password mode, none or a wrong password) can
neither command a drone, nor inject references or poses, nor read its state, while the authorised groundstation
can; with ``--tls`` the access control also stops an authenticated node with the wrong role (planner-d1, d1,
the emulator) from commanding d0, publishing its reference or faking its state.
Real processes (emulator, onboard), real Zenoh mutual TLS and user/password authentication on loopback."""

from __future__ import annotations

import json
import time
from collections import Counter

import numpy as np
import pytest

from groundstation.hil_link import DroneLink
from groundstation.hil_world import DronePlacement, Mesh, start_hil
from groundstation.processes import ProcessGroup, free_ports
from onboard import protocol as P
from tests.realtime import rerun_if_the_emulator_slipped
from tests.test_hil import _events, _land_softly, _pids_mentioning, _take_off
from tools.zenoh_secure import access_control, write_certificates, write_secure_configs

pytestmark = pytest.mark.slow
HOVER_AT = np.array([0.0, 0.0, 1.0])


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


def _attack(sessions, drone: str, n: int = 100) -> int:
    """From each session, ``n`` each of KILL/LAND commands, references, mocap poses and fake states of ``drone``
    (at 9, 9, 9 m: the groundstation would see them); returns how many messages were sent."""
    sent = 0
    for s in sessions:
        pubs = [P.reliable_publisher(s, k) for k in (P.command_key(drone), P.reference_key(drone),
                                                     P.mocap_pose_key(drone), P.state_key(drone))]
        for i in range(n):
            now = time.monotonic_ns()
            far = np.array([9.0, 9.0, 9.0])
            msgs = (P.Command(P.CommandKind.KILL if i % 2 else P.CommandKind.LAND, now, seq=10_000 + i),
                    P.Reference(now, 0.1, np.tile([2.0, 2.0, 2.0], (3, 1)), np.zeros((3, 3)), np.zeros((3, 3)),
                                np.zeros((2, 3)), stamp_ns=now),
                    P.MocapPose(now, np.array([0.5, 0.0, 1.0]), np.array([1.0, 0, 0, 0])),
                    P.StateEstimate(now, far, np.zeros(3), np.zeros(3), np.array([1.0, 0, 0, 0]), np.zeros(3),
                                    0.01, P.FlightMode.HOVER, P.StateFlag(0)))
            for pub, msg in zip(pubs, msgs, strict=True):
                pub.put(msg.encode())
                sent += 1
            time.sleep(0.002)
    return sent


class World:
    """One drone hovering at 1 m, commanded by the authorised groundstation; ``fakes``: the states of d0 the
    groundstation received that came from someone else (the 9, 9, 9 m ones)."""

    def __init__(self, tmp_path, secure):
        self.tmp_path, self.secure = tmp_path, secure
        self.group = ProcessGroup(tmp_path / "logs", stop_timeout_s=3.0)
        self.mesh = Mesh(secure_dir=secure)
        listen, connect = self.mesh.next()
        self.session = P.open_session(listen, connect, self.mesh.config("groundstation"))
        self.link, self.others, self.fakes, self.closed = None, [], [], False
        decoder = P.Decoder(P.StateEstimate)
        self.session.declare_subscriber(P.state_key("d0"), lambda s: self._on_state(decoder, s))

    def _on_state(self, decoder, sample):
        msg = decoder(sample.payload.to_bytes())
        if msg is not None and msg.p[0] > 5.0:
            self.fakes.append(msg)

    def start(self):
        start_hil(self.group, self.mesh, [DronePlacement("d0", (0.0, 0.0, 0.0))], 0, metrics_dir=self.tmp_path)
        self.link = DroneLink(self.session, ["d0"], record_truth=True)
        self.link.wait_alive(["d0"], 60)
        self.link.wait_states(lambda s: s.has(P.StateFlag.ESTIMATE_FRESH), 30, "fresh estimates")
        _take_off(self.link, "d0", 1.0)                  # the authorised groundstation commands the drone

    def open(self, config, endpoints=None, heard=None):
        """A session connecting to every node (the endpoints, or others of the caller's choosing), counting in
        ``heard`` the states of d0 it receives from d0."""
        s = P.open_session([], list(endpoints or self.mesh.endpoints), config)
        self.others.append(s)
        if heard is not None:                            # d0's real states, not the session's own fakes
            decoder = P.Decoder(P.StateEstimate)

            def on_state(sample):
                msg = decoder(sample.payload.to_bytes())
                if msg is not None and msg.p[0] < 5.0:
                    heard.append(msg)
            s.declare_subscriber(P.state_key("d0"), on_state)
        return s

    def attack(self, sessions, what: str, heard: list) -> dict:
        time.sleep(1.0)
        k0, seq0 = len(self.link.truth_log["d0"]), self.link.state["d0"].last_command_seq
        sent = _attack(sessions, "d0")
        time.sleep(0.5)
        st = self.link.state["d0"]
        p = np.array([m.p for m in self.link.truth_log["d0"][k0:]])
        err = float(np.linalg.norm(p - HOVER_AT, axis=1).max())
        print(f"{what}: sent {sent} commands, references, poses and fake states; the drone acknowledged "
              f"command seq {st.last_command_seq} (before: {seq0}), stayed in {st.mode.name}, hover error max "
              f"{err * 100:.1f} cm; fake states at the groundstation {len(self.fakes)}; d0 states heard {len(heard)}")
        assert st.mode is P.FlightMode.HOVER and not st.has(P.StateFlag.KILLED)
        assert st.last_command_seq == seq0, "a foreign command reached the drone"
        assert err < 0.05
        assert not self.fakes, "a fake state of d0 reached the groundstation"
        authorised = self.link.send("d0", P.CommandKind.HOVER)   # the groundstation still can
        self.link.wait_states(lambda s: s.last_command_seq == authorised, 2, "the authorised HOVER")
        return {"sent": sent, "heard": len(heard)}

    def finish(self) -> dict:
        """Land, stop every process by PID; the onboard's metrics (read after its exit)."""
        try:
            for s in self.others:
                s.close()
            self.others = []
            assert self.link.command("d0", P.CommandKind.LAND) is P.CommandResult.ACCEPTED
            _land_softly(self.link, "d0")
            self.group.stop(next(c for c in self.group.children if c.name == "onboard-d0"))
        finally:
            self.close()
        metrics = json.loads((self.tmp_path / "onboard-d0-metrics.json").read_text())
        assert metrics["references"] == {"accepted": 0, "refused": 0}      # not one foreign reference arrived
        assert not metrics["rejected_messages"]["command"]
        assert not [e for e in _events(self.link, "d0", P.SimEventKind.DISARMED) if e.value == 1.0], "a KILL"
        assert not _pids_mentioning(str(self.tmp_path))
        return metrics

    def close(self):
        if self.closed:
            return
        self.closed = True
        for s in self.others:
            s.close()
        if self.link is not None:
            self.link.close()
        self.group.stop_all()
        self.session.close()


@rerun_if_the_emulator_slipped
def test_strangers_cannot_command_inject_or_listen(tmp_path):
    """User/password mode: no credentials, and a password of another dictionary."""
    secure = tmp_path / "zenoh"
    write_secure_configs(secure, ["d0"])
    wrong = write_secure_configs(tmp_path / "other", ["d0"])["groundstation"]   # the right user, a wrong password
    world = World(tmp_path, secure)
    try:
        world.start()
        heard = []
        strangers = [world.open(config, heard=heard) for config in (None, wrong)]
        world.attack(strangers, "usrpwd strangers", heard)
        assert not heard, "a stranger read the drone's state"
        world.finish()
    finally:
        world.close()


def _tls_stranger_configs(tmp_path, secure) -> dict:
    """Sessions a stranger could open against the TLS mesh: TLS trusting our CA but without a client
    certificate; a certificate named ``groundstation`` from another CA; plain TCP."""
    rogue = tmp_path / "rogue"
    rogue.mkdir()
    cert, key = write_certificates(rogue, ["groundstation"], {})["groundstation"]
    peer = {"mode": "peer", "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}}}
    out = {}
    for name, tls in (("no client certificate", {"root_ca_certificate": str(secure / "ca.pem")}),
                      ("another CA's groundstation", {
                          "root_ca_certificate": str(secure / "ca.pem"), "enable_mtls": True,
                          "connect_certificate": str(cert), "connect_private_key": str(key)})):
        path = tmp_path / f"{name.replace(' ', '-')}.json5"
        path.write_text(json.dumps({**peer, "transport": {"link": {"tls": tls}}}))
        out[name] = path
    return out


@rerun_if_the_emulator_slipped
def test_tls_strangers_cannot_command_inject_or_listen(tmp_path):
    """mTLS mode: a TLS session without a client certificate, one with a certificate of another CA, a plain
    TCP session: no link to any node; the authorised groundstation commands the drone."""
    secure = tmp_path / "zenoh"
    write_secure_configs(secure, ["d0"], tls=True)
    world = World(tmp_path, secure)
    try:
        world.start()
        assert all(e.startswith("tls/127.0.0.1:") for e in world.mesh.endpoints)
        heard = []
        strangers = [world.open(c, heard=heard) for c in _tls_stranger_configs(tmp_path, secure).values()]
        strangers.append(world.open(None, [e.replace("tls/", "tcp/") for e in world.mesh.endpoints], heard))
        assert all(not list(s.info.peers_zid()) for s in strangers), "a stranger got a link"
        world.attack(strangers, "TLS strangers", heard)
        assert not heard, "a stranger read the drone's state"
        world.finish()
    finally:
        world.close()


@rerun_if_the_emulator_slipped
def test_tls_wrong_roles_are_denied(tmp_path):
    """mTLS + access control: nodes of the race with their own valid certificates (planner-d1, drone d1, the
    emulator) are linked and may read d0's state, but d0 drops their commands, references and poses, and the
    groundstation their states of d0."""
    secure = tmp_path / "zenoh"
    configs = write_secure_configs(secure, ["d0", "d1"], tls=True)
    world = World(tmp_path, secure)
    try:
        world.start()
        heard = []
        insiders = [world.open(configs[name], heard=heard) for name in ("planner-d1", "d1", "emulator")]
        time.sleep(0.5)
        assert all(len(list(s.info.peers_zid())) == 3 for s in insiders), "an authenticated node got no links"
        # poses are the emulator's to send: it is the one insider whose d0 poses d0 accepts, so leave it out
        world.attack(insiders[:2], "wrong roles (planner-d1, d1)", heard)
        assert heard, "an authenticated node could not read the drone's state"
        seq = world.link.state["d0"].last_command_seq
        _attack_commands_only(insiders[2])
        time.sleep(0.5)
        assert world.link.state["d0"].last_command_seq == seq and not world.fakes
        world.finish()
    finally:
        world.close()


def _attack_commands_only(session, n: int = 50) -> None:
    """The emulator's identity: commands and references of d0 (it may send d0's poses)."""
    cmd = P.reliable_publisher(session, P.command_key("d0"))
    ref = P.reliable_publisher(session, P.reference_key("d0"))
    for i in range(n):
        now = time.monotonic_ns()
        cmd.put(P.Command(P.CommandKind.KILL, now, seq=20_000 + i).encode())
        ref.put(P.Reference(now, 0.1, np.tile([2.0, 2.0, 2.0], (3, 1)), np.zeros((3, 3)), np.zeros((3, 3)),
                            np.zeros((2, 3)), stamp_ns=now).encode())
        time.sleep(0.002)


def test_access_control_roles_both_link_directions(tmp_path):
    """The generated ACL in-process (no drone): d0 connects to the groundstation, so d0 checks the certificate
    of the node it connected to and the groundstation that of the node that connected to it; both directions
    admit the role's keys and drop the rest (a put or a liveliness token of another role)."""
    import zenoh

    configs = write_secure_configs(tmp_path / "zenoh", ["d0", "d1"], tls=True)
    ports = free_ports(2)
    gs_ep, d0_ep = (f"tls/127.0.0.1:{p}" for p in ports)
    gs = P.open_session([gs_ep], [], configs["groundstation"])
    d0 = P.open_session([d0_ep], [gs_ep], configs["d0"])
    planner0 = P.open_session([], [gs_ep, d0_ep], configs["planner-d0"])
    planner1 = P.open_session([], [gs_ep, d0_ep], configs["planner-d1"])
    sessions = [planner1, planner0, d0, gs]
    try:
        at_d0, at_gs, alive = [], [], set()
        for key in (P.command_key("d0"), P.reference_key("d0"), P.mocap_pose_key("d0")):
            d0.declare_subscriber(key, lambda s: at_d0.append((str(s.key_expr), s.payload.to_bytes())))
        gs.declare_subscriber("race/**", lambda s: at_gs.append((str(s.key_expr), s.payload.to_bytes())))
        gs.liveliness().declare_subscriber(
            P.ALIVE_PATTERN, lambda s: alive.add(str(s.key_expr)) if s.kind == zenoh.SampleKind.PUT else None,
            history=True)
        tokens = [d0.liveliness().declare_token(P.alive_key("d0")),
                  planner1.liveliness().declare_token(P.alive_key("d1-planner")),   # its own: allowed
                  planner1.liveliness().declare_token(P.alive_key("d1"))]           # drone d1's: denied
        time.sleep(1.0)
        n = 20
        for _ in range(n):
            gs.put(P.command_key("d0"), b"gs")
            planner0.put(P.reference_key("d0"), b"planner-d0")
            d0.put(P.state_key("d0"), b"d0")
            for key in (P.command_key("d0"), P.reference_key("d0"), P.mocap_pose_key("d0"), P.state_key("d0"),
                        P.ROLES_KEY, P.command_key("d1")):
                planner1.put(key, b"planner-d1")
        time.sleep(0.5)
        for t in tokens:
            t.undeclare()
        got_d0, got_gs = Counter(at_d0), Counter(at_gs)
        foreign = sum(v for (_, who), v in (got_d0 + got_gs).items() if who == b"planner-d1")
        print(f"at d0: {dict(got_d0)}; at the groundstation: {dict(got_gs)}; alive: {sorted(alive)}; "
              f"planner-d1 sent {6 * n} puts on other roles' keys (and d1's token), received {foreign}")
        assert got_d0 == {(P.command_key("d0"), b"gs"): n, (P.reference_key("d0"), b"planner-d0"): n}
        assert got_gs == {(P.state_key("d0"), b"d0"): n, (P.reference_key("d0"), b"planner-d0"): n,
                          (P.command_key("d0"), b"gs"): n}                   # its own puts reach it locally
        assert alive == {P.alive_key("d0"), P.alive_key("d1-planner")}
    finally:
        for s in sessions:
            s.close()


def test_access_control_config_is_valid_zenoh():
    import zenoh

    acl = access_control(["d0", "d1"])
    conf = zenoh.Config.from_json5(json.dumps({"access_control": acl}))
    assert json.loads(conf.get_json("access_control/default_permission")) == "deny"
    assert {s["id"] for s in acl["subjects"]} >= {"groundstation", "emulator", "d0", "planner-d1"}


@pytest.mark.parametrize("tls", [False, True])
def test_secure_configs_keep_the_peer_configs_transport_options(tmp_path, tls):
    """The credentials go into ``transport`` (``auth`` or ``link.tls``) beside the peer config's own transport
    options (low-latency, QoS off), read back by Zenoh's parser (which refuses a ``transport`` key given twice)."""
    import zenoh

    from onboard.protocol import ZENOH_CONFIG

    peer = zenoh.Config.from_file(str(ZENOH_CONFIG))
    for node, path in write_secure_configs(tmp_path / "zenoh", ["d0"], tls=tls).items():
        conf = zenoh.Config.from_file(str(path))
        assert conf.get_json("transport/unicast") == peer.get_json("transport/unicast"), node
        assert json.loads(conf.get_json("scouting/multicast/enabled")) is False
        key = "transport/link/tls/enable_mtls" if tls else "transport/auth/usrpwd/user"
        assert json.loads(conf.get_json(key)) == (True if tls else node)
