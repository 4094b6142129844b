"""Fault injection and bad input on the real HIL stack (issue 8): real processes (emulator, onboard, groundstation,
planners) on loopback, real Zenoh and MAVLink. The truth they are judged by is the emulator's; every process a
test starts is stopped by PID and waited for (the ``hil`` context of tests/test_hil.py)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from groundstation.hil_link import DroneLink
from groundstation.hil_world import DronePlacement, Mesh, start_hil
from groundstation.processes import ProcessGroup
from onboard import protocol as P
from onboard.settings import load_onboard_config
from tests.realtime import rerun_if_the_emulator_slipped
from tests.test_hil import (
    _default_sigint,
    _events,
    _land_softly,
    _pids_left_after,
    _pids_mentioning,
    _take_off,
    hil,
)

pytestmark = pytest.mark.slow
CFG = load_onboard_config()


def _malformed(rng: np.random.Generator, cls, valid: bytes, n: int) -> list[bytes]:
    """``n`` payloads that ``cls``'s decoder must reject: random bytes, truncations and extensions of a valid
    message, wrong version/type, NaN and out-of-range floats (each checked to be rejected by a local decoder)."""
    out: list[bytes] = []
    check = P.Decoder(cls)
    while len(out) < n:
        kind = int(rng.integers(6))
        b = bytearray(valid)
        if kind == 0:
            b = bytearray(rng.bytes(int(rng.integers(0, 600))))
        elif kind == 1:
            b = b[: int(rng.integers(0, len(b)))]
        elif kind == 2:
            b += rng.bytes(int(rng.integers(1, 40)))
        elif kind == 3:
            b[0] = int(rng.integers(2, 256))                  # another protocol version
        elif kind == 4:
            b[1] = int(rng.choice([t for t in range(256) if t != b[1]]))
        else:
            k = int(rng.integers(0, (len(b) - P.HEADER.size) // 4))
            off = P.HEADER.size + 4 * k
            b[off:off + 4] = np.array([rng.choice([np.nan, np.inf, -np.inf, 3e38, -1e7])], "<f4").tobytes()
        if check(bytes(b)) is None:
            out.append(bytes(b))
    return out


@rerun_if_the_emulator_slipped
def test_malformed_flood_on_every_key_while_hovering(tmp_path):
    """10 000 malformed payloads on each key the drone, the emulator and the groundstation subscribe to, while
    the drone hovers: nothing crashes, the drone keeps hovering within 5 cm, every payload is rejected and
    counted by its receiver."""
    n = 10_000
    rng = np.random.default_rng(8)
    q = np.array([1.0, 0.0, 0.0, 0.0])
    z3 = np.zeros(3)
    valid = {
        P.mocap_pose_key("d0"): (P.MocapPose, P.MocapPose(1, z3, q).encode()),
        P.reference_key("d0"): (P.Reference, P.Reference(1, 0.1, np.zeros((3, 3)), np.zeros((3, 3)),
                                                         np.zeros((3, 3)), np.zeros((2, 3))).encode()),
        P.command_key("d0"): (P.Command, P.Command(P.CommandKind.LAND, 1).encode()),
        P.sim_fault_key("d0"): (P.SimFault, P.SimFault(1, P.FaultKind.MOCAP_OUTAGE, 0.1).encode()),
        P.state_key("d0"): (P.StateEstimate, P.StateEstimate(1, z3, z3, z3, q, z3, 0.0, P.FlightMode.OFF,
                                                             P.StateFlag(0)).encode()),
        P.sim_truth_key("d0"): (P.SimTruth, P.SimTruth(1, z3, z3, q, z3, np.zeros(4), P.TruthFlag(0)).encode()),
        P.sim_event_key("d0"): (P.SimEvent, P.SimEvent(1, P.SimEventKind.ARMED, 0.0, "x").encode()),
        P.clock_request_key("d0"): (P.ClockSync, P.ClockSync(1, seq=1).encode()),
        P.clock_reply_key("d0"): (P.ClockSync, P.ClockSync(1, 5, 9, True, 1).encode()),
    }
    payloads = {key: _malformed(rng, cls, buf, n) for key, (cls, buf) in valid.items()}
    with hil(tmp_path) as (link, group, session):
        _take_off(link, "d0", 1.0)
        time.sleep(1.0)
        pubs = {key: P.reliable_publisher(session, key) for key in payloads}
        k0 = len(link.truth_log["d0"])
        t0 = time.monotonic()
        for i in range(n):
            for key, pub in pubs.items():
                pub.put(payloads[key][i])
            if i % 200 == 199:
                time.sleep(0.005)              # ~50 000 messages/s in all: a flood, not a stall of the machine
        flood_s = time.monotonic() - t0
        time.sleep(1.0)
        p = np.array([m.p for m in link.truth_log["d0"][k0:]])
        err = np.linalg.norm(p - np.array([0.0, 0.0, 1.0]), axis=1)
        print(f"{n * len(pubs)} malformed messages in {flood_s:.1f} s; hover error max {err.max() * 100:.1f} cm")
        assert link.state["d0"].mode is P.FlightMode.HOVER and err.max() < 0.05, link.state["d0"]
        # the groundstation's own decoders (state, truth, event) rejected and counted every one
        for name in ("state", "truth", "event", "clock"):
            assert link._decoders[name].rejected_total == n, name
        assert link.command("d0", P.CommandKind.LAND) is P.CommandResult.ACCEPTED
        _land_softly(link, "d0")
        for child in list(group.children):
            group.stop(child)                  # metrics are written on exit
    onboard = json.loads((tmp_path / "onboard-d0-metrics.json").read_text())["rejected_messages"]
    emulator = json.loads((tmp_path / "emulator-metrics.json").read_text())
    assert {k: sum(v.values()) for k, v in onboard.items()} == {"pose": n, "reference": n, "command": n, "clock": n}
    assert sum(emulator["fault_rejected"].values()) == n
    assert not _events(link, "d0", P.SimEventKind.CRASH)


@rerun_if_the_emulator_slipped
def test_mocap_jumps_are_rejected_and_the_drone_lands_without_them(tmp_path):
    """A mocap that starts reporting the body 1 m off: the EKF gates those poses (never flies to them); with no
    acceptable pose the estimate goes stale and the drone lands on inertial data, softly."""
    with hil(tmp_path) as (link, _group, session):
        _take_off(link, "d0", 1.2)
        time.sleep(0.5)
        # the real mocap goes silent and a faulty one reports the drone 1 m to the side, at 100 Hz
        link.inject_fault("d0", P.FaultKind.MOCAP_OUTAGE, 6.0)
        pub = P.fast_publisher(session, P.mocap_pose_key("d0"))
        deadline = time.monotonic() + 1.0
        while time.monotonic() < deadline:
            truth = link.truth["d0"]
            pub.put(P.MocapPose(time.monotonic_ns(), truth.p + np.array([1.0, 0.0, 0.0]), truth.q).encode())
            time.sleep(0.01)
        assert link.state["d0"].mode is P.FlightMode.LAND
        assert link.state["d0"].has(P.StateFlag.ESTIMATE_STALE) or link.state["d0"].has(P.StateFlag.DIVERGED)
        assert abs(link.truth["d0"].p[0]) < 0.1, "it must not chase the jumped poses"
        _land_softly(link, "d0")


@rerun_if_the_emulator_slipped
def test_groundstation_killed_mid_race_drones_hover_then_land(tmp_path):
    """``groundstation race --world live`` flies a drone that the test started (as if it were real: it does
    not die with the groundstation); SIGKILL the groundstation mid-race (a time trial, so that no collision
    can end the race first). The drone's last reference runs out, it hovers at the reference's end within
    0.2 s of it expiring, then lands softly; nothing crashes; the planner dies with the groundstation."""
    group = ProcessGroup(tmp_path / "drones", stop_timeout_s=3.0)
    mesh = Mesh()
    listen, connect = mesh.next()
    session = P.open_session(listen, connect)
    drones = ("d0",)
    pads = [DronePlacement("d0", (-0.71, -0.86, 0.0))]
    link = None
    last_ref: dict[str, P.Reference] = {}
    dec = P.Decoder(P.Reference)
    subs = []
    gs = None
    try:
        start_hil(group, mesh, pads, 0, metrics_dir=tmp_path)
        link = DroneLink(session, list(drones))
        link.wait_alive(list(drones), 60)
        link.wait_states(lambda s: s.has(P.StateFlag.ESTIMATE_FRESH), 30, "fresh estimates")

        def keep(drone):
            def cb(sample):
                msg = dec(sample.payload.to_bytes())
                if msg is not None:
                    last_ref[drone] = msg
            return cb

        subs = [session.declare_subscriber(P.reference_key(d), keep(d)) for d in drones]
        args = [sys.executable, "-m", "groundstation.cli", "race", "--world", "live", "--players", "mpc_cvel",
                "--laps", "3", "--drones", *drones, "--out", str(tmp_path / "race"), "--quiet"]
        for e in mesh.endpoints:
            args += ["--zenoh-connect", e]
        gs = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                              start_new_session=True, preexec_fn=_default_sigint)
        # racing: the planner's references arrive (the transfer to the start is a TRACKING of the onboard's own)
        link.wait_for(lambda: all(d in last_ref for d in drones), 90, "the planner's references")
        time.sleep(1.0)
        os.killpg(gs.pid, signal.SIGKILL)
        gs.wait()
        killed_ns = time.monotonic_ns()
        ends = {}
        for d in drones:
            try:
                link.wait_for(lambda d=d: link.state[d].has(P.StateFlag.REFERENCE_LOST), 5,
                              f"{d} to lose its reference")
            except TimeoutError as exc:
                st = link.state[d]
                raise AssertionError(f"{exc}: mode {st.mode.name} flags {st.flags!r}; still running: "
                                     f"{_pids_mentioning(str(tmp_path / 'race'))}; last reference ends "
                                     f"{(last_ref[d].t_end_ns - time.monotonic_ns()) * 1e-9:.2f} s from now; "
                                     f"{gs.stderr.read()[-2000:]}") from None
            ends[d] = last_ref[d].t_end_ns
        # the state history: the first state that says HOVER + REFERENCE_LOST after the last reference's end
        hover_at = {}
        deadline = time.monotonic() + 5
        while len(hover_at) < len(drones) and time.monotonic() < deadline:
            for d in drones:
                st = link.state[d]
                if d not in hover_at and st.mode is P.FlightMode.HOVER and st.has(P.StateFlag.REFERENCE_LOST):
                    hover_at[d] = st.stamp_ns
            time.sleep(0.002)
        for d in drones:
            lag = (hover_at[d] - ends[d]) * 1e-9
            print(f"{d}: reference ended {(ends[d] - killed_ns) * 1e-9:+.2f} s after the kill; hovering {lag:.3f} s "
                  f"after its end")
            assert lag <= 0.2 + 1.0 / CFG.loop.state_rate_hz
            assert np.linalg.norm(link.truth[d].p - last_ref[d].p[-1]) < 0.3        # at the reference's end
        for d in drones:
            _land_softly(link, d)
    finally:
        for s in subs:
            s.undeclare()
        if gs is not None and gs.poll() is None:
            os.killpg(gs.pid, signal.SIGKILL)
            gs.wait()
        if link is not None:
            link.close()
        group.stop_all()
        session.close()
    assert not _pids_left_after(str(tmp_path)), "a process of this test is still running"
    assert not [e for evs in link.events.values() for e in evs if e.kind is P.SimEventKind.CRASH]


@rerun_if_the_emulator_slipped
def test_mavlink_downlink_loss_the_onboard_reports_and_lands(tmp_path):
    """The flight controller's messages stop reaching the companion for 4 s (IMU, rotor speeds, landed state):
    the onboard flags FC_LINK_LOST within fc_link_timeout_s and lands on the mocap estimate, flying thrust and
    body rates through the flight controller's own rate loop (INDI has no gyro now); every touchdown is slower
    than 1 m/s; its commands keep the watchdog quiet; once the link is back it disarms on the ground."""
    with hil(tmp_path) as (link, _, _):
        _take_off(link, "d0", 1.0)
        time.sleep(0.5)
        t0 = time.monotonic_ns()
        link.inject_fault("d0", P.FaultKind.MAVLINK_DOWNLINK, 4.0)
        link.wait_states(lambda s: s.has(P.StateFlag.FC_LINK_LOST), 2, "the FC link to be declared lost")
        st = link.state["d0"]
        assert st.mode is P.FlightMode.LAND
        assert (st.stamp_ns - t0) * 1e-9 <= CFG.safety.fc_link_timeout_s + 0.05
        link.wait_states(lambda s: s.mode is P.FlightMode.OFF, 20, "landed", ["d0"])
        touchdowns = [round(e.value, 2) for e in _events(link, "d0", P.SimEventKind.TOUCHDOWN)]
        print(f"downlink lost: FC_LINK_LOST after {(st.stamp_ns - t0) * 1e-9:.3f} s; touchdowns {touchdowns} m/s")
        assert not _events(link, "d0", P.SimEventKind.CRASH), link.events["d0"]
        assert touchdowns and max(touchdowns) < 1.0, link.events["d0"]
        assert not _events(link, "d0", P.SimEventKind.WATCHDOG_CUT)


@rerun_if_the_emulator_slipped
def test_mavlink_uplink_loss_the_flight_controller_cuts_the_motors(tmp_path):
    """The companion's commands stop reaching the flight controller: its watchdog cuts the motors just after
    0.1 s; the onboard hears the crash from the flight controller and reports it."""
    with hil(tmp_path) as (link, _, _):
        _take_off(link, "d0", 0.5)
        link.inject_fault("d0", P.FaultKind.MAVLINK_UPLINK, 3.0)
        link.wait_for(lambda: _events(link, "d0", P.SimEventKind.WATCHDOG_CUT), 3, "the watchdog")
        cut = _events(link, "d0", P.SimEventKind.WATCHDOG_CUT)[0]
        assert 0.1 < cut.value < 0.12
        link.wait_states(lambda s: s.has(P.StateFlag.CRASHED) and s.mode is P.FlightMode.OFF, 5,
                         "the onboard to report the crash")


@rerun_if_the_emulator_slipped
def test_onboard_cpu_starvation_counts_overruns_and_safety_still_triggers(tmp_path):
    """The onboard process is stopped for 30 ms out of every 100 ms (SIGSTOP/SIGCONT: a starved CPU) while it
    hovers, and the mocap is lost meanwhile: its loop overruns are counted, the flight controller's watchdog
    does not trip (30 ms < 0.1 s), and the stale-estimate rule still lands the drone softly."""
    with hil(tmp_path) as (link, group, _):
        _take_off(link, "d0", 1.0)
        onboard = next(c for c in group.children if c.name == "onboard-d0")
        t_end = time.monotonic() + 6.0
        faulted = False
        try:
            while time.monotonic() < t_end:
                os.kill(onboard.pid, signal.SIGSTOP)
                time.sleep(0.03)
                os.kill(onboard.pid, signal.SIGCONT)
                time.sleep(0.07)
                if not faulted and time.monotonic() > t_end - 4.5:
                    link.inject_fault("d0", P.FaultKind.MOCAP_OUTAGE, 5.0)
                    faulted = True
        finally:
            os.kill(onboard.pid, signal.SIGCONT)
        assert link.state["d0"].has(P.StateFlag.ESTIMATE_STALE)
        _land_softly(link, "d0")
        assert not _events(link, "d0", P.SimEventKind.WATCHDOG_CUT)
        group.stop(onboard)
    metrics = json.loads((tmp_path / "onboard-d0-metrics.json").read_text())
    print(f"overruns {metrics['overruns']}, period p99 {metrics['period_ms']['p99']} ms")
    assert metrics["overruns"] >= 40            # at least one per stop, 60 stops


@pytest.mark.parametrize(("fault", "players"), [("killed", 1), ("hung", 1), ("hung", 2)])
@rerun_if_the_emulator_slipped
def test_a_planner_killed_or_hung_mid_race_ends_it_with_a_reason_and_everyone_lands(tmp_path, fault, players):
    """SIGKILL (killed) or SIGSTOP (hung: alive, silent) player 0's planner process mid-race in a HIL time trial
    or a two-drone race (player 0 is the starting attacker): its drone flies its last reference to the end and
    hovers there (the onboard's safety), and the referee's rule NP (no valid plan for world.yaml's
    no_plan_timeout_s) ends the race: player 0 loses. In the two-drone race its drone may meet the defender
    while it flies that last plan blind: then R3 (the attacker's fault) ends it first, and player 0 loses all
    the same. All drones land, nothing crashes, every process is gone (a stopped one too)."""
    from tests.test_hil import _emulator_events, _race_cli

    out = tmp_path / "race"
    proc = _race_cli(out, *(["--players", "mpc_cvel"] if players == 1 else []))
    sig = signal.SIGKILL if fault == "killed" else signal.SIGSTOP
    try:
        deadline = time.monotonic() + 120
        hit = False
        while time.monotonic() < deadline and not hit and proc.poll() is None:
            log = out / "logs" / "planner-d0.log"
            if log.exists() and "racing" in log.read_text():      # the planner saw the race start
                time.sleep(0.3)
                pids = _pids_mentioning(str(out / "planner-d0-metrics.json"))
                if pids and proc.poll() is None:
                    os.kill(pids[0], sig)
                    hit = True
            time.sleep(0.1)
        _, stderr = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
        for pid in _pids_mentioning(str(out)):          # a planner the groundstation failed to stop
            os.kill(pid, signal.SIGKILL)
    assert hit and proc.returncode == 0, stderr[-3000:]
    result = json.loads((out / "result.json").read_text())
    print(f"{fault}, {players} player(s): verdict {result['reason']} (winner {result['winner']}); "
          f"violations {result['violations']}")
    first = result["violations"][0]
    if players == 1:
        assert result["reason"] == "violation" and first["rule"] == "NP" and first["player"] == 0
    else:
        assert result["winner"] == 1 and first["player"] == 0 and first["rule"] in ("NP", "R3")
        assert result["reason"] == {"NP": "opponent_no_valid_plan", "R3": "opponent_collision"}[first["rule"]]
    assert result["hil"]["crashes"] == {} and all(result["hil"]["landed"].values())
    assert len(result["hil"]["landed"]) == players
    assert not _emulator_events(out, "crash")
    assert not _pids_mentioning(str(out))


@rerun_if_the_emulator_slipped
def test_zenoh_peer_loss_and_reconnection_are_seen_through_liveliness(tmp_path):
    """A drone's onboard process disappears from the Zenoh mesh (SIGKILL: its TCP links close) and a new one
    joins on the same ports: the groundstation sees the liveliness token go and come back, and the new
    process's estimates are fresh again (on the ground: nothing to crash)."""
    from groundstation.hil_world import start_onboard

    group = ProcessGroup(tmp_path / "logs", stop_timeout_s=3.0)
    mesh = Mesh()
    listen, connect = mesh.next()
    session = P.open_session(listen, connect)
    link = None
    try:
        from groundstation.hil_world import start_emulator

        mav = start_emulator(group, mesh, [DronePlacement("d0", (0.0, 0.0, 0.0))], 0)
        first = start_onboard(group, mesh, "d0", *mav["d0"])
        link = DroneLink(session, ["d0"])
        link.wait_alive(["d0"], 60)
        link.wait_states(lambda s: s.has(P.StateFlag.ESTIMATE_FRESH), 30, "a fresh estimate")
        t0 = time.monotonic()
        os.kill(first.pid, signal.SIGKILL)
        first.proc.wait()
        link.wait_for(lambda: "d0" not in link.alive, 5, "the liveliness token to disappear")
        lost_s = time.monotonic() - t0
        restarted_ns = time.monotonic_ns()
        second = start_onboard(group, mesh, "d0", *mav["d0"])      # reconnects to every endpoint of the mesh
        t1 = time.monotonic()
        link.wait_alive(["d0"], 60)
        back_s = time.monotonic() - t1
        link.wait_states(lambda s: s.stamp_ns > restarted_ns and s.has(P.StateFlag.ESTIMATE_FRESH), 30,
                         "fresh estimates from the new process")
        print(f"liveliness lost {lost_s:.3f} s after the kill; back {back_s:.2f} s after the restart")
        assert second.alive()
        assert link.command("d0", P.CommandKind.ARM) is P.CommandResult.ACCEPTED
        assert link.command("d0", P.CommandKind.DISARM) is P.CommandResult.ACCEPTED
    finally:
        if link is not None:
            link.close()
        group.stop_all()
        session.close()
    assert not _pids_mentioning(str(tmp_path))


@rerun_if_the_emulator_slipped
def test_a_partition_from_the_drone_mid_race_ends_it_cleanly_and_the_drone_lands_itself(tmp_path):
    """``groundstation race --world live`` reaches its drone through a TCP relay that the test then freezes
    mid-race: a silent partition, both processes alive, no bytes through. The groundstation hears no state
    for hil.yaml's state_timeout_s (long before its Zenoh lease expires), ends the race with "d0 lost" and
    exits cleanly; the drone, cut off from its planner, flies its last reference out, hovers and lands on its
    own (seen by the test's own session, which is not behind the relay), without a crash."""
    import zenoh

    from groundstation.processes import free_ports
    from tests.tcp_proxy import TcpProxy

    lease_s = float(zenoh.Config.from_file(str(P.ZENOH_CONFIG)).get_json("transport/link/tx/lease")) / 1000.0
    group = ProcessGroup(tmp_path / "drones", stop_timeout_s=3.0)
    mesh = Mesh()
    listen, connect = mesh.next()
    session = P.open_session(listen, connect)
    link = proxy = gs = None
    try:
        start_hil(group, mesh, [DronePlacement("d0", (-0.71, -0.86, 0.0))], 0, metrics_dir=tmp_path)
        emulator_ep, onboard_ep = mesh.endpoints[1], mesh.endpoints[2]
        (relay_port,) = free_ports(1)
        proxy = TcpProxy(relay_port, int(onboard_ep.rsplit(":", 1)[1]))
        link = DroneLink(session, ["d0"])
        link.wait_alive(["d0"], 60)
        link.wait_states(lambda s: s.has(P.StateFlag.ESTIMATE_FRESH), 30, "fresh estimates")
        out = tmp_path / "race"
        gs = subprocess.Popen([sys.executable, "-m", "groundstation.cli", "race", "--world", "live", "--players",
                               "mpc_cvel", "--laps", "3", "--drones", "d0", "--out", str(out), "--quiet",
                               "--zenoh-connect", emulator_ep, "--zenoh-connect", P.loopback_endpoint(relay_port)],
                              stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, start_new_session=True,
                              preexec_fn=_default_sigint)
        log = out / "logs" / "planner-d0.log"
        link.wait_for(lambda: (log.exists() and "racing" in log.read_text()) or gs.poll() is not None, 120,
                      "the race to start")
        assert gs.poll() is None, gs.stderr.read()[-3000:]
        time.sleep(1.0)
        assert link.state["d0"].mode is P.FlightMode.TRACKING
        proxy.freeze()
        cut = time.monotonic()
        link.wait_for(lambda: link.state["d0"].has(P.StateFlag.REFERENCE_LOST), 5, "d0 to lose its reference")
        lost_ref_s = time.monotonic() - cut
        link.wait_for(lambda: link.state["d0"].mode is P.FlightMode.OFF, 30, "d0 to land on its own")
        landed_s = time.monotonic() - cut
        _, stderr = gs.communicate(timeout=60)
        assert gs.returncode == 0, stderr[-3000:]
    finally:
        if gs is not None and gs.poll() is None:
            os.killpg(gs.pid, signal.SIGKILL)
            gs.wait()
        if proxy is not None:
            proxy.close()
        if link is not None:
            link.close()
        group.stop_all()
        session.close()
    result = json.loads((out / "result.json").read_text())
    finish = [e for e in result["events"] if e["kind"] == "finish"]
    print(f"partition: reference lost after {lost_ref_s:.2f} s, landed {landed_s:.1f} s after the cut; "
          f"groundstation: {finish[0]['detail']!r} at race t {finish[0]['t']:.2f} s (lease {lease_s:.1f} s)")
    assert "d0 lost" in finish[0]["detail"]
    assert result["hil"]["landed"] == {"d0": False}         # it could not see the landing ...
    assert not [e for evs in link.events.values() for e in evs if e.kind is P.SimEventKind.CRASH]  # ... it was soft
    assert not _pids_left_after(str(tmp_path))              # the planners' parent-death signal


@rerun_if_the_emulator_slipped
def test_a_live_race_names_the_drone_that_never_synchronises_its_clock(tmp_path):
    """``groundstation race --world live`` against two drones on clocks of their own, one of which can never
    synchronise (its onboard config accepts no round trip: ``clock_sync.max_rtt_s`` 1 ns, as if every exchange
    were too slow): that drone fuses no pose, so the startup times out before anything arms, the race fails with
    exit code 1 naming that drone alone as never synchronised, and both drones stay on the ground."""
    import yaml

    from groundstation.hil_world import start_emulator, start_onboard
    from onboard.config import CONFIG_DIR

    cfg = yaml.safe_load((CONFIG_DIR / "onboard.yaml").read_text())
    cfg["clock_sync"]["max_rtt_s"] = 1e-9
    slow_sync = tmp_path / "onboard_slow_sync.yaml"
    slow_sync.write_text(yaml.safe_dump(cfg))
    hil_cfg = yaml.safe_load((CONFIG_DIR / "hil.yaml").read_text())
    hil_cfg["groundstation"]["startup_timeout_s"] = 8.0
    hil_path = tmp_path / "hil_short_startup.yaml"
    hil_path.write_text(yaml.safe_dump(hil_cfg))
    group = ProcessGroup(tmp_path / "drones", stop_timeout_s=3.0)
    mesh = Mesh()
    out = tmp_path / "race"
    try:
        pads = [DronePlacement("d0", (0.0, 0.0, 0.0)), DronePlacement("d1", (0.0, 2.0, 0.0))]
        mav = start_emulator(group, mesh, pads, 0, hil_path, tmp_path)
        start_onboard(group, mesh, "d0", *mav["d0"], None, tmp_path, 3.7)
        start_onboard(group, mesh, "d1", *mav["d1"], slow_sync, tmp_path, -12.3)
        args = [sys.executable, "-m", "groundstation.cli", "race", "--world", "live", "--players", "mpc_cvel",
                "mpc_sopt", "--laps", "1", "--drones", "d0", "d1", "--hil-config", str(hil_path), "--out", str(out),
                "--quiet"]
        for e in mesh.endpoints:
            args += ["--zenoh-connect", e]
        proc = subprocess.run(args, capture_output=True, text=True, timeout=120)
        group.stop_all()
        metrics = {d: json.loads((tmp_path / f"onboard-{d}-metrics.json").read_text()) for d in ("d0", "d1")}
        emulator = json.loads((tmp_path / "emulator-metrics.json").read_text())
    finally:
        group.stop_all()
    print(proc.stderr.strip().splitlines()[0])
    assert proc.returncode == 1, proc.stderr[-3000:]
    assert ": d1 never synchronised its clock" in proc.stderr, proc.stderr[-3000:]
    assert "d1: " in proc.stderr and " of its requests answered" in proc.stderr and "d0: " not in proc.stderr
    assert metrics["d0"]["clock_sync"]["synced"] and not metrics["d1"]["clock_sync"]["synced"]
    assert metrics["d1"]["clock_sync"]["slow"] > 20 and metrics["d1"]["estimator"]["fused"] == 0
    assert not [e for e in emulator["events"] if e["kind"] == "armed"], emulator["events"]
    assert not _pids_left_after(str(tmp_path)), "a process of this test is still running"


@rerun_if_the_emulator_slipped
def test_a_live_race_of_drones_on_clocks_of_their_own_completes_with_a_verdict(tmp_path):
    """``groundstation race --world live`` against two drones whose computers run on clocks 3.7 s ahead of and
    12.3 s behind the ground's (``onboard run --clock-offset-s``), started by the test as if they were real:
    each synchronises with the groundstation's time server, and the race runs to a verdict, both drones landed,
    no crash. (Without the synchronisation their poses would be rejected and nothing would arm.)"""
    from planners.track import load_track
    from sim_hil.fast_world import start_grid
    from sim_hil.world_config import load_world_config

    grid = start_grid(load_track("lemniscate"), load_world_config().start, np.random.default_rng(3), 2, False)
    pads = [DronePlacement(d, (float(s[0]), float(s[1]), 0.0)) for d, s in zip(("d0", "d1"), grid.states[:, 0:3],
                                                                              strict=True)]
    group = ProcessGroup(tmp_path / "drones", stop_timeout_s=3.0)
    mesh = Mesh()
    out = tmp_path / "race"
    try:
        start_hil(group, mesh, pads, 0, metrics_dir=tmp_path, clock_offsets_s={"d0": 3.7, "d1": -12.3})
        args = [sys.executable, "-m", "groundstation.cli", "race", "--world", "live", "--players", "mpc_cvel",
                "mpc_sopt", "--laps", "1", "--seed", "3", "--drones", "d0", "d1", "--out", str(out), "--quiet"]
        for e in mesh.endpoints:
            args += ["--zenoh-connect", e]
        proc = subprocess.run(args, capture_output=True, text=True, timeout=240)
        assert proc.returncode == 0, proc.stderr[-3000:]
    finally:
        group.stop_all()
    result = json.loads((out / "result.json").read_text())
    assert result["world"] == "live" and result["reason"] and any(e["kind"] == "finish" for e in result["events"])
    assert result["hil"]["crashes"] == {} and all(result["hil"]["landed"].values())
    for d, offset in (("d0", 3.7), ("d1", -12.3)):
        sync = json.loads((tmp_path / f"onboard-{d}-metrics.json").read_text())["clock_sync"]
        # within half the best round trip, plus what the fitted rate (true: 0) adds over the <= 10 s since the
        # best exchange (its window, then the time server's exit before the onboards')
        bound_ms = sync["rtt_ms"] / 2 + abs(sync["rate_ppm"]) * 1e-6 * 10e3 + 1e-6
        assert sync["synced"] and abs(sync["offset_ms"] + offset * 1e3) <= bound_ms, sync
    assert not _pids_left_after(str(tmp_path)), "a process of this test is still running"
