"""Emulator-backed HIL tests: real processes (``sim_hil run``, ``onboard run``, planner nodes), real MAVLink 2 over
UDP and Zenoh over TCP, all on 127.0.0.1 with free ports, on the wall clock. The truth they are judged by is
the emulator's (``sim/<drone>/truth`` and its events), independent of the onboard's estimate.

Every process a test starts is stopped by its PID and waited for, and each test checks none is left."""

from __future__ import annotations

import contextlib
import json
import os
import re
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from groundstation.hil_link import DroneLink
from groundstation.hil_race import REFEREE_RATE_HZ
from groundstation.hil_world import DronePlacement, Mesh, start_hil
from groundstation.processes import ProcessGroup
from onboard import protocol as P
from onboard.settings import load_onboard_config
from tests.closed_loop import TrackTrajectory
from tests.realtime import rerun_if_the_emulator_slipped

pytestmark = pytest.mark.slow
CFG = load_onboard_config()
CONTROL_PERIOD_S = 1.0 / CFG.loop.nominal_rate_hz


def _pids_mentioning(text: str) -> list[int]:
    pids = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit() or int(entry.name) == os.getpid():
            continue
        try:
            cmd = (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
            state = (entry / "stat").read_text().rsplit(")", 1)[1].split()[0]
        except OSError:
            continue
        if text in cmd and state != "Z":
            pids.append(int(entry.name))
    return pids


def _pids_left_after(text: str, timeout_s: float = 5.0) -> list[int]:
    """``_pids_mentioning(text)`` once none is left or ``timeout_s`` has passed: a planner's parent-death signal
    is a SIGTERM, after which it closes its session and writes its metrics (over 0.5 s on a loaded machine)."""
    deadline = time.monotonic() + timeout_s
    while (pids := _pids_mentioning(text)) and time.monotonic() < deadline:
        time.sleep(0.05)
    return pids


@contextlib.contextmanager
def hil(tmp_path: Path, drones=(("d0", (0.0, 0.0, 0.0)),), seed: int = 0, mocap_latency_s: float | None = None,
        clock_offsets_s: dict[str, float] | None = None, clock_rates_ppm: dict[str, float] | None = None,
        time_server: bool = True, wait_fresh: bool = True):
    group = ProcessGroup(tmp_path / "logs", stop_timeout_s=3.0)
    mesh = Mesh()
    listen, connect = mesh.next()
    session = P.open_session(listen, connect)
    names = [d for d, _ in drones]
    link = None
    try:
        start_hil(group, mesh, [DronePlacement(d, pad) for d, pad in drones], seed, metrics_dir=tmp_path,
                  mocap_latency_s=mocap_latency_s, clock_offsets_s=clock_offsets_s, clock_rates_ppm=clock_rates_ppm)
        link = DroneLink(session, names, record_truth=True, time_server=time_server)
        link.wait_alive(names, 60)
        if wait_fresh:
            link.wait_states(lambda s: s.has(P.StateFlag.ESTIMATE_FRESH), 30, "fresh estimates")
        yield link, group, session
    finally:
        if link is not None:
            link.close()
        group.stop_all()
        session.close()
        assert all(c.proc.poll() is not None for c in group.children)
        assert not _pids_mentioning(str(tmp_path)), "a process of this test is still running"


def _take_off(link: DroneLink, drone: str, height: float) -> None:
    assert link.command(drone, P.CommandKind.ARM) is P.CommandResult.ACCEPTED
    assert link.command(drone, P.CommandKind.TAKEOFF, target=(0.0, 0.0, height)) is P.CommandResult.ACCEPTED
    link.wait_states(lambda s: s.mode is P.FlightMode.HOVER, 20, "hover after takeoff", [drone])


def _truth_since(link: DroneLink, drone: str, k: int) -> tuple[np.ndarray, np.ndarray]:
    log = link.truth_log[drone][k:]
    return np.array([m.stamp_ns for m in log]), np.array([m.p for m in log])


def _hover_error(link: DroneLink, drone: str, at, settle_s: float, hold_s: float) -> tuple[int, float]:
    """After ``settle_s``, the truth's samples over ``hold_s`` and their largest distance (m) from ``at``."""
    time.sleep(settle_s)
    k = len(link.truth_log[drone])
    time.sleep(hold_s)
    _, p = _truth_since(link, drone, k)
    return len(p), float(np.linalg.norm(p - np.asarray(at, dtype=float), axis=1).max())


def _events(link: DroneLink, drone: str, kind: P.SimEventKind) -> list[P.SimEvent]:
    return [e for e in link.events[drone] if e.kind is kind]


def _land_softly(link: DroneLink, drone: str) -> None:
    link.wait_states(lambda s: s.mode is P.FlightMode.OFF, 20, "landed", [drone])
    # the emulator's event travels on its own Zenoh link: on a loaded machine it may come after the state
    link.wait_for(lambda: _events(link, drone, P.SimEventKind.TOUCHDOWN) or _events(link, drone, P.SimEventKind.CRASH),
                  5, f"{drone}'s touchdown event")
    touch = _events(link, drone, P.SimEventKind.TOUCHDOWN)
    assert touch and touch[-1].value < 1.0, (link.events[drone], link.state[drone])
    assert not _events(link, drone, P.SimEventKind.CRASH)


def test_the_groundstation_refuses_drones_on_another_clock():
    """Real Zenoh on loopback: a drone that says it is synchronised but whose state stamps are 5 s off this
    machine's clock (a mocap on another computer's clock) fails the clock check, naming it; one on this clock
    passes; one that does not say it is synchronised fails as such."""
    mesh = Mesh()
    gs_listen, gs_connect = mesh.next()
    d_listen, d_connect = mesh.next()
    gs = P.open_session(gs_listen, gs_connect)
    drone = P.open_session(d_listen, d_connect)
    link = DroneLink(gs, ["d0", "d1"])
    try:
        pubs = {d: P.fast_publisher(drone, P.state_key(d)) for d in ("d0", "d1")}
        z = np.zeros(3)
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline and any(g is None for g in link.clock_gap_ns.values()):
            for d, skew in (("d0", 0), ("d1", 5_000_000_000)):
                state = P.StateEstimate(time.monotonic_ns() + skew, z, z, z, np.array([1.0, 0, 0, 0]), z, 0.01,
                                        P.FlightMode.HOVER, P.StateFlag.ESTIMATE_FRESH | P.StateFlag.CLOCK_SYNCED)
                pubs[d].put(state.encode())
            time.sleep(0.01)
        with pytest.raises(RuntimeError, match=r"clock mismatch: .*d1 -(4\.99|5\.00)\d s") as err:
            link.check_clocks(0.1)
        assert "d0" not in str(err.value).split("differ")[0]
        link.clock_gap_ns["d1"] = link.clock_gap_ns["d0"]
        link.check_clocks(0.1)
        unsynced = P.StateEstimate(time.monotonic_ns(), z, z, z, np.array([1.0, 0, 0, 0]), z, 0.01,
                                   P.FlightMode.HOVER, P.StateFlag.ESTIMATE_FRESH)
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline and "d1" not in link.unsynced():
            pubs["d1"].put(unsynced.encode())
            time.sleep(0.01)
        with pytest.raises(RuntimeError, match=r"clock not synchronised: d1 did not .*\(d1: none of its requests "
                                               r"arrived here \(race/d1/clock/request"):
            link.check_clocks(0.1)
    finally:
        link.close()
        drone.close()
        gs.close()


def test_a_stage_that_times_out_names_the_drones_behind_it_with_their_mode_and_flags():
    """Real Zenoh on loopback: d0 hovers and d1 has landed on a stale estimate (the onboard's safety on a machine
    that delivered its poses late); waiting for every drone to hover times out naming d1 alone, with its mode,
    its flags and the age of its state."""
    mesh = Mesh()
    gs_listen, gs_connect = mesh.next()
    d_listen, d_connect = mesh.next()
    gs = P.open_session(gs_listen, gs_connect)
    drone = P.open_session(d_listen, d_connect)
    link = DroneLink(gs, ["d0", "d1"], time_server=False)
    try:
        pubs = {d: P.fast_publisher(drone, P.state_key(d)) for d in ("d0", "d1")}
        z = np.zeros(3)
        modes = {"d0": (P.FlightMode.HOVER, P.StateFlag.ESTIMATE_FRESH | P.StateFlag.AIRBORNE),
                 "d1": (P.FlightMode.LAND, P.StateFlag.ESTIMATE_STALE | P.StateFlag.AIRBORNE)}
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline and any(link.state[d] is None for d in modes):
            for d, (mode, flags) in modes.items():
                pubs[d].put(P.StateEstimate(time.monotonic_ns(), z, z, z, np.array([1.0, 0, 0, 0]), z, 0.01, mode,
                                            flags).encode())
            time.sleep(0.01)
        with pytest.raises(TimeoutError, match=r"^timed out after 0 s waiting for every drone to hover \(d1: mode "
                                                r"LAND, flags ESTIMATE_STALE\|AIRBORNE, its state \d\.\d\d s old\)$"):
            link.wait_states(lambda st: st.mode is P.FlightMode.HOVER, 0.2, "every drone to hover")
    finally:
        link.close()
        drone.close()
        gs.close()


@rerun_if_the_emulator_slipped
def test_a_drone_on_a_clock_of_its_own_synchronises_and_flies(tmp_path):
    """A drone computer whose clock is 3.7 s ahead of the ground's and runs 1000 ppm fast (``onboard run
    --clock-offset-s --clock-rate-ppm``; 1000 ppm, an NTP daemon slewing hard, so that the rate shows within the
    test: the best exchange's offset held over the 5 s window would put the stamps up to 5 ms off): it measures
    offset and rate against the groundstation's time server, fuses the mocap's ground-clock stamps, arms, takes
    off and hovers within 5 cm; its state stamps are the ground clock's (the least gap at receipt is the
    transport's alone, independent of the 3.7 s), and its first offset is the true one within its round trip."""
    offset, rate_ppm = 3.7, 1000.0
    with hil(tmp_path, clock_offsets_s={"d0": offset}, clock_rates_ppm={"d0": rate_ppm}) as (link, group, _):
        assert link.clock_answered["d0"] > 0
        _take_off(link, "d0", 1.0)
        # from here on with the rate fitted: 3 s of exchanges (10 Hz) span more than rate_min_span_s (2 s)
        link.wait_for(lambda: link.clock_answered["d0"] >= 30, 10.0, "3 s of clock exchanges")
        with link._lock:
            link.clock_gap_ns["d0"] = None
        n, err = _hover_error(link, "d0", (0.0, 0.0, 1.0), 1.0, 2.0)
        assert n > 150 and err < 0.05
        # receipt - stamp: the transport plus the offset estimate's error, so not the 3.7 s, nor the -1 to -5 ms
        # of an offset held at 1000 ppm (this test fails so with configs/onboard.yaml's rate_min_span_s 0)
        assert -0.001 < link.clock_gap_ns["d0"] * 1e-9 < 0.005
        link.check_clocks(0.1)
        assert link.command("d0", P.CommandKind.LAND) is P.CommandResult.ACCEPTED
        _land_softly(link, "d0")
        group.stop(next(c for c in group.children if c.name == "onboard-d0"))
        sync = json.loads((tmp_path / "onboard-d0-metrics.json").read_text())["clock_sync"]
    print(f"clock sync: offset {sync['offset_ms']:.4f} ms (true {-offset * 1e3:.1f} at the start), rate "
          f"{sync['rate_ppm']:.1f} ppm (true {-rate_ppm / (1 + rate_ppm * 1e-6):.1f}), best round trip "
          f"{sync['rtt_ms']:.4f} ms, {sync['replies']} replies, least state gap "
          f"{link.clock_gap_ns['d0'] * 1e-6:.3f} ms")
    assert sync["synced"] and sync["replies"] >= 30
    said = re.search(r"d0: clock synchronised with the ground clock: offset ([-+]\d+\.\d+) ms",
                     (tmp_path / "logs" / "onboard-d0.log").read_text())
    # its first estimate, from 3 exchanges within ~1 s of the start (the rate has moved it by ~1 ms by then)
    assert said and abs(float(said.group(1)) + offset * 1e3) < 5.0
    # ground - drone drifts at -rate / (1 + rate): the fitted rate within 5 %
    assert abs(sync["rate_ppm"] + rate_ppm / (1 + rate_ppm * 1e-6)) < 50.0
    assert sync["rtt_ms"] < 5.0


@rerun_if_the_emulator_slipped
def test_a_drone_that_cannot_synchronise_its_clock_does_not_arm(tmp_path):
    """Without the time server's replies the drone fuses no mocap pose (their ground-clock stamps mean nothing to
    it): no fresh estimate, no CLOCK_SYNCED, ARM refused; a kill still acts."""
    with hil(tmp_path, clock_offsets_s={"d0": 3.7}, time_server=False, wait_fresh=False) as (link, group, _):
        time.sleep(5.5)                # the onboard's warning comes after 5 s of unanswered requests
        state = link.state["d0"]
        assert state is not None and not state.has(P.StateFlag.CLOCK_SYNCED)
        assert not state.has(P.StateFlag.ESTIMATE_FRESH)
        assert link.command("d0", P.CommandKind.ARM) is P.CommandResult.REJECTED_NO_ESTIMATE
        assert link.command("d0", P.CommandKind.KILL) is P.CommandResult.ACCEPTED
        with pytest.raises(RuntimeError, match=r"clock not synchronised: d0 .*none of its requests arrived"):
            link.check_clocks(0.1)
        group.stop(next(c for c in group.children if c.name == "onboard-d0"))
        metrics = json.loads((tmp_path / "onboard-d0-metrics.json").read_text())
    assert metrics["clock_sync"]["unsynced_drops"]["pose"] > 100 and metrics["estimator"]["fused"] == 0
    log = (tmp_path / "logs" / "onboard-d0.log").read_text()
    assert "d0: warning: clock not synchronised after 5 s" in log and "0 replies" in log


@rerun_if_the_emulator_slipped
def test_hover_holds_within_5_cm(tmp_path):
    with hil(tmp_path) as (link, _, _):
        _take_off(link, "d0", 1.0)
        n, err = _hover_error(link, "d0", (0.0, 0.0, 1.0), 1.0, 3.0)
        assert n > 200 and err < 0.05
        assert link.command("d0", P.CommandKind.LAND) is P.CommandResult.ACCEPTED
        _land_softly(link, "d0")


@rerun_if_the_emulator_slipped
def test_lemniscate_lap_at_3_mps(tmp_path):
    traj = TrackTrajectory("lemniscate", 3.0, ramp_s=2.0)
    p0 = traj.sample(0.0)[0]
    with hil(tmp_path, (("d0", (float(p0[0]), float(p0[1]), 0.0)),)) as (link, _, session):
        _take_off(link, "d0", float(p0[2]))
        pub = P.reliable_publisher(session, P.reference_key("d0"))
        k = len(link.truth_log["d0"])
        t0 = time.monotonic_ns()
        lap_s = traj.track.length / 3.0
        # stream it like a planner: a 2 s window of the trajectory every 50 ms, on the drone's clock
        while (time.monotonic_ns() - t0) * 1e-9 < 2.0 + lap_s + 0.2:
            t_from = max(0.0, (time.monotonic_ns() - t0) * 1e-9)
            ref = traj.reference(t0, t_from, 2.0)
            pub.put(P.Reference(ref.t0_ns, ref.dt_s, ref.p, ref.v, ref.a, ref.j, stamp_ns=time.monotonic_ns()).encode())
            time.sleep(0.05)
        stamps, p = _truth_since(link, "d0", k)
        t = (stamps - t0) * 1e-9
        lap = (t >= 2.0) & (t <= 2.0 + lap_s)
        assert lap.sum() > 0.8 * lap_s * 100          # truth at ~100 Hz over the whole lap
        err = np.linalg.norm(p[lap] - traj.sample(t[lap])[0], axis=1)
        rms = float(np.sqrt(np.mean(err**2)))
        print(f"lemniscate lap at 3 m/s: RMS {rms:.3f} m, max {err.max():.3f} m")
        assert rms <= 0.15
        link.command("d0", P.CommandKind.LAND)
        _land_softly(link, "d0")


@rerun_if_the_emulator_slipped
def test_reference_loss_hovers_then_lands_slower_than_1_mps(tmp_path):
    with hil(tmp_path) as (link, _, session):
        _take_off(link, "d0", 1.0)
        pub = P.reliable_publisher(session, P.reference_key("d0"))
        now = time.monotonic_ns()
        n = 21
        s = np.linspace(0, 1, n)[:, None]
        shape = 3 * s**2 - 2 * s**3
        start, end = np.array([0.0, 0.0, 1.0]), np.array([1.0, -0.5, 1.3])
        p = start + shape * (end - start)
        v = (6 * s - 6 * s**2) / 2.0 * (end - start)
        a = np.gradient(v, 0.1, axis=0)
        pub.put(P.Reference(now, 0.1, p, v, a, np.diff(a, axis=0) / 0.1, stamp_ns=now).encode())   # then silence
        link.wait_states(lambda st: st.has(P.StateFlag.REFERENCE_LOST), 5, "the reference to run out", ["d0"])
        assert link.state["d0"].mode is P.FlightMode.HOVER
        time.sleep(0.5 * CFG.safety.hover_before_land_s)
        assert link.state["d0"].mode is P.FlightMode.HOVER
        assert np.linalg.norm(link.truth["d0"].p - end) < 0.1                # hovering at the reference's end
        link.wait_states(lambda st: st.mode is P.FlightMode.LAND, CFG.safety.hover_before_land_s + 2, "landing",
                         ["d0"])
        _land_softly(link, "d0")


@rerun_if_the_emulator_slipped
def test_mocap_dropout_never_flies_on_a_stale_estimate(tmp_path):
    with hil(tmp_path) as (link, _, _):
        _take_off(link, "d0", 1.5)
        time.sleep(0.5)
        t_fault = time.monotonic_ns()
        link.inject_fault("d0", P.FaultKind.MOCAP_OUTAGE, 0.5)
        link.wait_states(lambda st: st.has(P.StateFlag.ESTIMATE_STALE), 2, "the estimate to go stale", ["d0"])
        detected = (link.state["d0"].stamp_ns - t_fault) * 1e-9
        assert detected <= CFG.estimator.pose_timeout_s + 0.1
        assert link.state["d0"].mode is P.FlightMode.LAND
        modes = []
        deadline = time.monotonic() + 15
        while link.state["d0"].mode is not P.FlightMode.OFF and time.monotonic() < deadline:
            modes.append(link.state["d0"].mode)
            time.sleep(0.01)
        assert set(modes) == {P.FlightMode.LAND}, "it must not go back to hovering or tracking"
        _land_softly(link, "d0")
        # on the ground, without poses, it refuses to arm
        link.inject_fault("d0", P.FaultKind.MOCAP_OUTAGE, 1.0)
        time.sleep(0.3)
        assert link.command("d0", P.CommandKind.ARM) is P.CommandResult.REJECTED_NO_ESTIMATE
        assert not _events(link, "d0", P.SimEventKind.ARMED)[1:], "the flight controller must not be armed again"
    # the onboard said why it landed, with the age of its last pose (the outage's 0.1 s timeout, not a refusal)
    said = re.search(r"d0: ESTIMATE_STALE in mode (\w+): last pose (\d+\.\d) ms ago; estimator \{",
                     (tmp_path / "logs" / "onboard-d0.log").read_text())
    assert said and said.group(1) in ("HOVER", "LAND"), (tmp_path / "logs" / "onboard-d0.log").read_text()[-2000:]
    assert CFG.estimator.pose_timeout_s <= float(said.group(2)) * 1e-3 < CFG.estimator.pose_timeout_s + 0.05


@rerun_if_the_emulator_slipped
def test_kill_stops_the_motors_within_one_control_period(tmp_path):
    with hil(tmp_path) as (link, group, _):
        _take_off(link, "d0", 1.0)
        t_sent = time.monotonic_ns()
        seq = link.send("d0", P.CommandKind.KILL)
        link.wait_for(lambda: _events(link, "d0", P.SimEventKind.DISARMED), 2, "the flight controller to disarm")
        link.wait_states(lambda st: st.last_command_seq == seq and st.has(P.StateFlag.KILLED), 2, "kill ack", ["d0"])
        off = _events(link, "d0", P.SimEventKind.DISARMED)[0]
        assert off.value == 1.0                                              # a forced disarm
        link.wait_for(lambda: _events(link, "d0", P.SimEventKind.CRASH), 5, "the fall to end")   # motors off: it falls
        onboard = next(c for c in group.children if c.name == "onboard-d0")
        group.stop(onboard)
        metrics = json.loads((tmp_path / "onboard-d0-metrics.json").read_text())
        arrival = metrics["kill_arrivals_ns"][0]
        reaction = (off.stamp_ns - arrival) * 1e-9                        # kill received -> FC motors off
        print(f"kill: received -> motors off {reaction * 1e3:.3f} ms; sent -> motors off "
              f"{(off.stamp_ns - t_sent) * 1e-6:.3f} ms")
        assert 0 <= reaction <= CONTROL_PERIOD_S
        # mocap-to-command's parts: per pose, its transport is part of its whole latency, so every percentile is too
        whole, part = metrics["mocap_to_command_ms"], metrics["mocap_transport_ms"]
        assert part["n"] == whole["n"] > 100 and metrics["pose_fusion_ms"]["n"] >= whole["n"]
        assert all(0 <= part[q] <= whole[q] for q in ("p50", "p90", "p99", "max"))


@rerun_if_the_emulator_slipped
def test_flight_controller_watchdog_cuts_a_silent_companion(tmp_path):
    with hil(tmp_path) as (link, group, _):
        _take_off(link, "d0", 0.5)
        onboard = next(c for c in group.children if c.name == "onboard-d0")
        os.kill(onboard.pid, signal.SIGSTOP)              # the companion hangs
        try:
            link.wait_for(lambda: _events(link, "d0", P.SimEventKind.WATCHDOG_CUT), 3, "the watchdog")
        finally:
            os.kill(onboard.pid, signal.SIGCONT)
        cut = _events(link, "d0", P.SimEventKind.WATCHDOG_CUT)[0]
        timeout = 0.1
        assert timeout < cut.value < timeout + 0.02                      # silent for just over the timeout


def _default_sigint() -> None:   # in the child: a shell's background job may have SIGINT ignored
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def _race_cli(out: Path, *extra: str, players: tuple[str, str] = ("mpc_cvel", "mpc_sopt")) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "groundstation.cli", "race", "--world", "hil", "--players",
                             *players, "--laps", "1", "--out", str(out), "--quiet", *extra],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True,
                            preexec_fn=_default_sigint)


def _emulator_events(out: Path, kind: str) -> dict[str, list[float]]:
    events = json.loads((out / "emulator-metrics.json").read_text())["events"]
    found: dict[str, list[float]] = {}
    for e in events:
        if e["kind"] == kind:
            found.setdefault(e["drone"], []).append(e["value"])
    return found


def _finished_race(out: Path, **kwargs) -> tuple[dict, str]:
    """Run ``_race_cli`` to its end (killed after 240 s): its result.json and stdout; it must exit 0."""
    proc = _race_cli(out, **kwargs)
    try:
        stdout, stderr = proc.communicate(timeout=240)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    assert proc.returncode == 0, stderr[-3000:]
    return json.loads((out / "result.json").read_text()), stdout


@rerun_if_the_emulator_slipped
def test_two_drone_hil_race_completes_with_a_verdict(tmp_path):
    out = tmp_path / "race"
    result, stdout = _finished_race(out)
    assert result["world"] == "hil" and result["winner"] in (0, 1, None) and result["reason"]
    assert any(e["kind"] == "finish" for e in result["events"])
    hil = result["hil"]
    assert hil["crashes"] == {} and all(hil["landed"].values())
    assert set(hil["cpu_percent"]) == {"emulator", "onboard-d0", "onboard-d1", "planner-d0", "planner-d1",
                                       "groundstation"}
    assert all(p["plans"] > 0 for p in result["players"])
    # a single-threaded solve's CPU time is at most its wall time
    shares = hil["planner_cpu_share"]
    assert set(shares) == {f"P{i} {p['planner']}" for i, p in enumerate(result["players"])}
    assert all(0.0 < v <= 1.02 for v in shares.values()), shares   # (the two clocks are read in turn)
    # the referee's timing, against the judged samples it saved: ticks at its rate, on states younger than the
    # groundstation's state timeout (an older one ends the race as a lost drone)
    t = np.load(out / "trajectories.npz")["t"]
    judging = hil["referee"]
    assert judging["tick_interval_ms"]["p50"] == pytest.approx(np.median(np.diff(t)) * 1e3, abs=1e-3)
    assert judging["tick_interval_ms"]["p50"] == pytest.approx(1e3 / REFEREE_RATE_HZ, rel=0.2)
    assert 0.0 < judging["state_age_ms"]["p50"] <= judging["state_age_ms"]["max"] < 1e3
    assert "Referee: ticks judged" in stdout
    assert ("Winner" in stdout) or ("Draw" in stdout)
    assert not _emulator_events(out, "crash") and set(_emulator_events(out, "touchdown")) == {"d0", "d1"}
    assert not _pids_mentioning(str(out)), "processes of the race are still running"
    _check_recording(out / "race.mcap", result)


def test_a_burst_of_signals_never_hangs_a_process_in_its_shutdown():
    """SIGINT and SIGTERM in a burst (a Ctrl-C to the process group while its parent sends SIGTERM, or dies): the
    emulator and planner processes stop and exit. Their handlers once set a threading.Event, whose lock a second
    handler, run nested inside the first, waited for forever: 2 of 10 emulators hung on this burst, and a planner
    outlived its killed groundstation by an hour."""
    from groundstation.processes import free_ports

    procs = []
    try:
        for k in range(8):
            (fc, companion), (zenoh, planner_zenoh) = free_ports(2, socket.SOCK_DGRAM), free_ports(2)
            if k % 2:
                procs.append(subprocess.Popen([sys.executable, "-m", "sim_hil", "run", "--drone",
                                               f"d0:0,0,0:{fc}:{companion}", "--zenoh-listen",
                                               f"tcp/127.0.0.1:{zenoh}"], stderr=subprocess.PIPE, text=True))
            procs.append(subprocess.Popen([sys.executable, "-m", "groundstation.planner_node", "--planner",
                                           "mpc_cvel", "--drones", "d0", "--index", "0", "--track", "lemniscate",
                                           "--speed", "high", "--progress", "0", "--zenoh-listen",
                                           f"tcp/127.0.0.1:{planner_zenoh}"], stderr=subprocess.PIPE, text=True))
        time.sleep(15.0)                      # up: the planners have warmed up, the emulators are ticking
        assert all(p.poll() is None for p in procs), [p.stderr.read()[-500:] for p in procs if p.poll() is not None]
        for p in procs:                       # back to back to each: the handlers run nested
            for _ in range(150):
                os.kill(p.pid, signal.SIGINT)
                os.kill(p.pid, signal.SIGTERM)
        hung = []
        for p in procs:
            try:
                p.wait(timeout=15)
            except subprocess.TimeoutExpired:
                hung.append(p.args[2])
        assert not hung, f"hung in their shutdown: {hung}"
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait()


def test_a_planner_node_answers_the_start_warm(tmp_path):
    """A planner node plans the start grid before it announces itself and keeps that plan: its first race solve
    from the grid is warm (at most ``sqp.max_iterations``), where a planner that did not plan it starts cold
    (``max_iterations_cold``) on the same observation. (Cold, ``mpc_sopt`` left the grid 70-170 ms after
    ``lmpg`` in HIL races here.)"""
    import argparse

    from groundstation.planner_node import PlannerNode
    from planners.plan import Observation, PlayerState
    from planners.planner_config import load_planner_config
    from planners.registry import PlannerContext, make_planner
    from planners.rules import load_rules
    from planners.track import load_track

    track = load_track("lemniscate")
    progress = [0.0, 1.0]
    mesh = Mesh()
    listen, connect = mesh.next()
    session = P.open_session(listen, connect)
    try:
        args = argparse.Namespace(drones=["d0", "d1"], index=1, track="lemniscate", speed="high", laps=1,
                                  planner_config=None, planner="mpc_sopt", progress=progress)
        node = PlannerNode(args, session)
        players = tuple(PlayerState(track.position(s), np.zeros(3), np.zeros(3), s) for s in progress)
        obs = Observation(0.02, 1, players, 0)
        cfg = load_planner_config()
        fresh = make_planner("mpc_sopt", PlannerContext(track, load_rules("high"), cfg, timed=False))
        assert fresh.plan(obs).iterations > cfg.sqp.max_iterations
        assert node.planner.plan(obs).iterations <= cfg.sqp.max_iterations
        node.close()
    finally:
        session.close()


@rerun_if_the_emulator_slipped
def test_lmpg_sends_its_drone_only_the_checked_part_of_its_plans(tmp_path):
    """``lmpg`` in its own process against ``mpc_cvel``: the race finishes with a verdict, the guard's repairs are
    counted, and on the wire every reference of lmpg's drone is either an SQP repair (the whole 2 s horizon) or
    the 0.5 s its guard checked of the policy's own plan or of its projection onto the rules; the MPC's go out
    whole."""
    from groundstation.recording.reader import read_mcap
    from planners.planner_config import load_planner_config

    cfg = load_planner_config()
    whole = cfg.model.horizon + 1
    checked = round(cfg.lmpg_guard.horizon_s / cfg.model.dt_s) + 1
    out = tmp_path / "race"
    result, _ = _finished_race(out, players=("lmpg", "mpc_cvel"))
    assert result["reason"] and any(e["kind"] == "finish" for e in result["events"])
    lmpg = result["players"][0]
    assert lmpg["planner"] == "lmpg" and 0 < lmpg["guarded"] <= lmpg["plans"]
    rec = read_mcap(out / "race.mcap")
    knots = {d: [P.Reference.decode(m.data).knots for m in rec.messages if m.topic == f"/race/{d}/reference"]
             for d in ("d0", "d1")}
    print(f"lmpg: {lmpg['statuses']}, guarded {lmpg['guarded']}; references sent: {knots['d0'].count(whole)} whole, "
          f"{knots['d0'].count(checked)} cut to the checked part")
    assert set(knots["d0"]) <= {whole, checked}, sorted(set(knots["d0"]))
    # each SQP repair went out whole and each of the policy's own or projected plans cut (a refused repair re-sends
    # the last plan; the plan computed as the race finished is not sent)
    by_sqp = lmpg["guarded"] - lmpg["projected"]
    assert knots["d0"].count(whole) >= by_sqp - 1
    assert knots["d0"].count(checked) >= lmpg["statuses"].get("ok", 0) - by_sqp - 1
    assert set(knots["d1"]) == {whole}
    assert not _pids_mentioning(str(out)), "processes of the race are still running"


def _replay(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "groundstation.cli", "replay", *args], capture_output=True,
                          text=True, timeout=120)


def _check_recording(path: Path, result: dict) -> None:
    """The race's recording (``--record`` is the default): replay reads it, re-judging it gives the recorded
    verdict, and it holds the raw wire traffic (mocap, estimates, references) beside the judged states."""
    from groundstation.recording.reader import race_data, read_mcap

    info = _replay(str(path), "--info")
    assert info.returncode == 0, info.stderr[-2000:]
    judged = _replay(str(path), "--judge")
    assert judged.returncode == 0, judged.stdout[-2000:] + judged.stderr[-2000:]
    rec = read_mcap(path)
    assert rec.complete
    counts: dict[str, int] = {}
    for m in rec.messages:
        counts[m.topic] = counts.get(m.topic, 0) + 1
    print(f"recording: {path.stat().st_size} bytes, {len(rec.messages)} messages: {counts}")
    race = race_data(rec)
    assert race.players == ["mpc_cvel", "mpc_sopt"] and race.result["winner"] == result["winner"]
    # the judged states are those the race saw (its trajectories.npz), sample for sample
    log = np.load(path.parent / "trajectories.npz")
    assert counts["/race/referee/sample"] == len(race.t) == len(log["t"]) > 0
    assert np.allclose(race.t, log["t"], rtol=0, atol=1e-9) and np.allclose(race.p, log["p"], rtol=0, atol=1e-6)
    for d in ("d0", "d1"):
        assert counts[f"/mocap/{d}/pose"] > 0 and counts[f"/race/{d}/state"] > 0 and counts[f"/race/{d}/reference"] > 0
    poses = [P.MocapPose.decode(m.data) for m in rec.messages if m.topic == "/mocap/d0/pose"]
    assert all(p is not None for p in poses) and [p.seq for p in poses] == sorted(p.seq for p in poses)
    # the wire traffic is on the referee's race clock, from its start (t = 0) through the race and the landing
    wire = [m.log_time_ns for m in rec.messages if m.topic.startswith("/mocap/")]
    assert 0 <= min(wire) < 0.1e9 and max(wire) > race.t[-1] * 1e9


@rerun_if_the_emulator_slipped
def test_ctrl_c_lands_and_stops_every_process(tmp_path):
    out = tmp_path / "race"
    proc = _race_cli(out)
    try:
        deadline = time.monotonic() + 120
        log = out / "logs" / "planner-d1.log"
        while time.monotonic() < deadline and not log.exists():
            time.sleep(0.2)
        time.sleep(6.0)                                   # the drones are in the air by now
        os.killpg(proc.pid, signal.SIGINT)                # what a Ctrl-C at the terminal sends
        _, stderr = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    assert proc.returncode == 130, stderr[-3000:]
    assert "interrupted" in stderr
    assert not _pids_mentioning(str(out)), "processes of the race are still running"
    # the emulator's own record: both drones took off, came down softly, none crashed
    assert set(_emulator_events(out, "armed")) == {"d0", "d1"}
    touchdowns = _emulator_events(out, "touchdown")
    assert set(touchdowns) == {"d0", "d1"} and all(v[-1] < 1.0 for v in touchdowns.values())
    assert not _emulator_events(out, "crash")
