"""Frame conventions at the edges: ENU <-> NED, FLU <-> FRD, (w, x, y, z) <-> (x, y, z, w), each round-tripped and
checked against rotation matrices built independently; the emulator's own quaternion code agrees with the
onboard's; and the MAVLink IMU path (emulated FC in FRD -> UDP -> onboard in FLU) delivers the true specific
force and rates in the stack's frame."""

from __future__ import annotations

import time

import numpy as np
import pytest

from groundstation.processes import free_ports
from onboard import rotations as R
from onboard.mavlink_link import FlightControllerLink
from sim_hil.flight_controller import FlightControllerEmulator
from sim_hil.hil_config import load_emulator_config, load_vehicle
from sim_hil.quadrotor import Quadrotor, matrix_to_quaternion, rodrigues

RNG = np.random.default_rng(3)


def _random_quats(n):
    q = RNG.normal(size=(n, 4))
    return [R.quat_normalize(x) for x in q]


def test_vector_conversions_round_trip_and_match_the_axes():
    for v in RNG.normal(size=(20, 3)):
        np.testing.assert_allclose(R.ned_to_enu(R.enu_to_ned(v)), v)
        np.testing.assert_allclose(R.frd_to_flu(R.flu_to_frd(v)), v)
    # east is NED's y, north is NED's x, up is -down
    np.testing.assert_allclose(R.enu_to_ned(np.array([1.0, 0, 0])), [0, 1, 0])
    np.testing.assert_allclose(R.enu_to_ned(np.array([0, 1.0, 0])), [1, 0, 0])
    np.testing.assert_allclose(R.enu_to_ned(np.array([0, 0, 1.0])), [0, 0, -1])
    np.testing.assert_allclose(R.flu_to_frd(np.array([0, 1.0, 0])), [0, -1, 0])   # left is -right
    np.testing.assert_allclose(R.ENU_TO_NED @ np.array([3.0, 4, 5]), R.enu_to_ned(np.array([3.0, 4, 5])))


def test_attitude_conversion_is_the_change_of_both_frames():
    for q in _random_quats(20):
        q_ned = R.quat_enu_flu_to_ned_frd(q)
        # independent: R_ned_frd = T_ne R_enu_flu T_fb, with the fixed permutation matrices
        expected = R.ENU_TO_NED @ R.quat_to_rot(q) @ R.FLU_TO_FRD
        np.testing.assert_allclose(R.quat_to_rot(q_ned), expected, atol=1e-12)
        np.testing.assert_allclose(R.quat_ned_frd_to_enu_flu(q_ned), q, atol=1e-12)
        # a body vector maps consistently through either path
        v_flu = RNG.normal(size=3)
        np.testing.assert_allclose(R.enu_to_ned(R.quat_to_rot(q) @ v_flu), R.quat_to_rot(q_ned) @ R.flu_to_frd(v_flu),
                                   atol=1e-12)
    # level, nose east in ENU (yaw 0) is heading 90 degrees in NED
    q_ned = R.quat_enu_flu_to_ned_frd(np.array([1.0, 0, 0, 0]))
    assert R.yaw_of(q_ned) == pytest.approx(np.pi / 2)


def test_quaternion_order_and_math():
    for q in _random_quats(10):
        np.testing.assert_allclose(R.xyzw_to_wxyz(R.wxyz_to_xyzw(q)), q)
        assert R.wxyz_to_xyzw(q)[3] == q[0]
        np.testing.assert_allclose(R.rot_to_quat(R.quat_to_rot(q)), q, atol=1e-12)
        # the emulator's own matrix/quaternion code agrees with the onboard's
        np.testing.assert_allclose(matrix_to_quaternion(R.quat_to_rot(q)), q, atol=1e-12)
        w = RNG.normal(size=3)
        np.testing.assert_allclose(R.quat_to_rot(R.quat_exp(w)), rodrigues(w), atol=1e-12)
        np.testing.assert_allclose(R.quat_log(R.quat_exp(0.5 * w / np.linalg.norm(w))), 0.5 * w / np.linalg.norm(w),
                                   atol=1e-12)
        a, b = RNG.normal(size=3), RNG.normal(size=3)
        np.testing.assert_allclose(R.cross(a, b), np.cross(a, b))
    q1, q2 = _random_quats(2)
    np.testing.assert_allclose(R.quat_to_rot(R.quat_mul(q1, q2)), R.quat_to_rot(q1) @ R.quat_to_rot(q2), atol=1e-12)


def test_mavlink_imu_path_delivers_flu_truth():
    """Emulated FC (truth FLU -> HIGHRES_IMU in FRD) over a real UDP pair to the onboard link (-> FLU)."""
    cfg = load_emulator_config()
    vehicle = load_vehicle(cfg.vehicle)
    from dataclasses import replace

    quiet = replace(cfg.imu, accel_noise_std_mps2=0.0, gyro_noise_std_radps=0.0, accel_bias_walk_mps2_sqrts=0.0,
                    gyro_bias_walk_radps_sqrts=0.0, accel_bias_init_std_mps2=0.0, gyro_bias_init_std_radps=0.0)
    fc_port, comp_port = free_ports(2, kind=__import__("socket").SOCK_DGRAM)
    quad = Quadrotor(vehicle, np.array([0.0, 0.0, 1.0]), 0.3)
    quad.on_ground = False
    quad.R = R.quat_to_rot(R.quat_normalize(np.array([0.9, 0.2, -0.1, 0.3])))
    quad.omega = np.array([0.4, -0.7, 1.1])
    quad.v = np.array([0.0, 0.0, 0.0])
    quad._v_mark = quad.v.copy()
    events = []
    fc = FlightControllerEmulator("d0", quad, vehicle, cfg.flight_controller, quiet, fc_port, comp_port,
                                  np.random.default_rng(0), lambda *a: events.append(a))
    link = FlightControllerLink(comp_port, fc_port)
    try:
        quad.rotors[:] = [1200.0, 1300.0, 1400.0, 1500.0]
        quad.v = np.array([0.01, -0.02, 0.004])                   # velocity change over one IMU period
        specific_world = quad.v / 0.002 + np.array([0.0, 0.0, 9.81])
        fc.tick(2_000_000, time.monotonic_ns())
        samples = []
        deadline = time.monotonic() + 2.0
        while not samples and time.monotonic() < deadline:
            samples = link.receive(time.monotonic_ns())
            time.sleep(0.001)
        assert samples, "no IMU sample arrived over UDP"
        s = samples[0]
        np.testing.assert_allclose(s.gyro, [0.4, -0.7, 1.1], atol=1e-6)         # FLU again
        np.testing.assert_allclose(s.acc, quad.R.T @ specific_world, atol=1e-5)   # FLU body frame
        np.testing.assert_allclose(link.rotors, [1200.0, 1300.0, 1400.0, 1500.0], atol=1e-3)
        assert link.on_ground is False
    finally:
        fc.close()
        link.close()


def test_thrust_and_rate_commands_over_mavlink_fly_the_commanded_rates():
    """SET_ATTITUDE_TARGET (body rates FRD, collective thrust fraction) from a plain pymavlink sender over UDP:
    the emulated FC's rate loop brings the body rates (FLU) to the command, and the rotors' thrusts sum to the
    commanded fraction of the maximum collective thrust (c omega^2 summed, computed here from the rotor speeds)."""
    import socket

    from pymavlink.dialects.v20 import common as mavlink

    cfg = load_emulator_config()
    vehicle = load_vehicle(cfg.vehicle)
    fc_port, comp_port = free_ports(2, kind=socket.SOCK_DGRAM)
    quad = Quadrotor(vehicle, np.array([0.0, 0.0, 5.0]), 0.0)
    quad.on_ground = False
    fc = FlightControllerEmulator("d0", quad, vehicle, cfg.flight_controller, cfg.imu, fc_port, comp_port,
                                  np.random.default_rng(0), lambda *a: None)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", comp_port))
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=mavlink.MAV_COMP_ID_ONBOARD_COMPUTER)
    rates_flu, thrust = np.array([0.5, -0.3, 0.8]), 0.3
    rates_frd = rates_flu * np.array([1.0, -1.0, -1.0])

    def deliver(msg) -> None:
        sock.sendto(msg.pack(mav), ("127.0.0.1", fc_port))
        deadline = time.monotonic() + 2.0
        before = fc.commands_received + fc.armed
        while fc.commands_received + fc.armed == before and time.monotonic() < deadline:
            fc.receive(time.monotonic_ns())
            time.sleep(0.0005)

    try:
        deliver(mav.command_long_encode(1, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0))
        assert fc.armed
        sim_ns = 0
        for _ in range(250):                                   # 0.5 s of simulated time, a command every 2 ms
            deliver(mav.set_attitude_target_encode(sim_ns // 1_000_000, 1, 1, 128, [1.0, 0.0, 0.0, 0.0],
                                                   *rates_frd, thrust))
            for _ in range(cfg.substeps):
                quad.step(cfg.physics_dt_s)
            sim_ns += 2_000_000
            fc.last_command_ns = time.monotonic_ns()           # the watchdog runs on the wall clock; this on sim time
            fc.tick(sim_ns, time.monotonic_ns())
        np.testing.assert_allclose(quad.omega, rates_flu, atol=0.02)
        total = vehicle.thrust_coeff * float(np.sum(quad.rotors**2))
        assert total == pytest.approx(thrust * 4 * vehicle.thrust_coeff * vehicle.omega_max_radps**2, rel=0.02)
    finally:
        fc.close()
        sock.close()
