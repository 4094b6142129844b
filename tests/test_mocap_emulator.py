"""The emulator's mocap: frames on their own clock (``phase_s`` after the IMU samples), each the body's pose at the
frame's instant, published ``latency_s`` after it; an outage loses the frames captured in it.

Checked against motion known in closed form: a body coasting horizontally at constant velocity while yawing
at a constant rate (rotors off, no drag, high above the ground: the semi-implicit Euler integration is exact
for that horizontal motion and the rotation is exact for a constant rate about a principal axis)."""

from __future__ import annotations

import socket
from dataclasses import replace

import numpy as np
import pytest

from groundstation.processes import free_ports
from onboard import protocol as P
from onboard import rotations as R
from sim_hil.emulator import DroneSpec, Emulator
from sim_hil.hil_config import load_emulator_config, load_vehicle

V_X, YAW_RATE = 5.0, 2.0     # m/s, rad/s


@pytest.fixture
def emulator(request):
    phase_s, latency_s = request.param
    cfg = load_emulator_config()
    cfg = replace(cfg, mocap=replace(cfg.mocap, phase_s=phase_s, latency_s=latency_s, position_noise_std_m=0.0,
                                     attitude_noise_std_rad=0.0, dropout_probability=0.0))
    fc_port, comp_port = free_ports(2, kind=socket.SOCK_DGRAM)
    session = P.open_session()
    emu = Emulator(cfg, load_vehicle(cfg.vehicle), [DroneSpec("d0", (0.0, 0.0, 50.0), 0.0, fc_port, comp_port)],
                   session)
    quad = emu.drones[0].quad
    quad.on_ground = False
    quad.drag = np.zeros(3)
    quad.v = np.array([V_X, 0.0, 0.0])
    quad.omega = np.array([0.0, 0.0, YAW_RATE])
    quad.rotor_cmd[:] = 0.0
    quad.rotors[:] = 0.0
    yield emu
    emu.close()
    session.close()


def _frames(emu: Emulator, t_start: int, periods: int) -> list[tuple[int, int, P.MocapPose]]:
    """Integrate ``periods`` IMU periods from ``t_start`` as the loop does; the queued frames (due, stamp, pose)."""
    emu._next_frame_ns = t_start + emu._period_ns + round(emu.cfg.mocap.phase_s * 1e9)
    decode = P.Decoder(P.MocapPose)
    for k in range(periods):
        emu._integrate(emu.cfg.physics_dt_s, emu.cfg.substeps, 0, t_start + k * emu._period_ns)
    return sorted((due, stamp, decode(payload)) for due, _, _, stamp, payload in emu._pending)


@pytest.mark.parametrize("emulator", [(0.0, 0.0), (0.0003, 0.0), (0.0071, 0.003)], indirect=True,
                         ids=["on-imu-samples", "0.3ms-after", "7.1ms-after-3ms-latency"])
def test_frames_run_on_their_own_clock_with_the_pose_of_their_instant(emulator):
    emu, t_start = emulator, 1_000_000_000
    frames = _frames(emu, t_start, 50)                               # 0.1 s
    m = emu.cfg.mocap
    first = t_start + emu._period_ns + round(m.phase_s * 1e9)
    assert [s for _, s, _ in frames] == [first + k * round(1e9 / m.rate_hz) for k in range(len(frames))]
    assert len(frames) == 10
    for due, stamp, pose in frames:
        assert due == stamp + round(m.latency_s * 1e9)
        t = (stamp - t_start) * 1e-9
        assert pose.stamp_ns == stamp
        assert pose.p[0] == pytest.approx(V_X * t, abs=1e-6)     # float32 on the wire
        assert pose.p[1] == pytest.approx(0.0, abs=1e-6)
        assert R.yaw_of(pose.q) == pytest.approx(YAW_RATE * t, abs=1e-6)


@pytest.mark.parametrize("emulator", [(0.0005, 0.0)], indirect=True)
def test_a_frame_rate_that_is_no_multiple_of_the_imu_is_not_quantised(emulator):
    emu, t_start = emulator, 0
    emu.cfg = replace(emu.cfg, mocap=replace(emu.cfg.mocap, rate_hz=120.0))
    emu._frame_period_ns = round(1e9 / 120.0)
    stamps = [s for _, s, _ in _frames(emu, t_start, 250)]          # 0.5 s
    assert len(stamps) == 60
    assert set(np.diff(stamps)) == {8_333_333}                       # not 8 or 10 ms as IMU ticks would give


@pytest.mark.parametrize("emulator", [(0.0, 0.003)], indirect=True)
def test_an_outage_loses_the_frames_captured_in_it_not_the_ones_in_flight(emulator):
    emu = emulator
    assert len(_frames(emu, 0, 25)) == 5                             # stamps 2, 12, ..., 42 ms
    emu.drones[0].outage_ns = (12_000_000, 32_000_000)               # from 12 ms, for 20 ms
    published: list[bytes] = []
    emu.drones[0].pose_pub = type("Recorder", (), {"put": staticmethod(published.append)})()
    emu._publish_due(41_000_000)                                    # 44 ms (42 + 3) is not due yet
    emu._publish_due(50_000_000)
    decode = P.Decoder(P.MocapPose)
    assert [decode(p).stamp_ns for p in published] == [2_000_000, 32_000_000, 42_000_000]
    assert not emu._pending
