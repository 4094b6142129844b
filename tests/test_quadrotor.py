"""The emulator's rigid-body quadrotor against closed forms: hover equilibrium, free fall, the rotor lag's
step response, torque -> angular acceleration, drag, the ground (touchdown, crash) and the allocation."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from onboard.controller import Controller
from onboard.settings import load_onboard_config, load_vehicle_model
from sim_hil.hil_config import load_vehicle
from sim_hil.quadrotor import GRAVITY, Quadrotor

VEHICLE = load_vehicle("agilicious")
NO_DRAG = replace(VEHICLE, drag_coeff=(0.0, 0.0, 0.0))
DT = 0.001


def _airborne(z=2.0, vehicle=VEHICLE):
    q = Quadrotor(vehicle, np.array([0.0, 0.0, z]))
    assert not q.on_ground
    return q


def test_hover_rotor_speed_holds_position():
    q = _airborne()
    w = q.hover_rotor_speed()
    assert 4 * VEHICLE.thrust_coeff * w**2 == pytest.approx(VEHICLE.mass_kg * GRAVITY)
    q.rotors[:] = w
    q.command(np.full(4, w))
    for _ in range(1000):
        q.step(DT)
    np.testing.assert_allclose(q.p, [0, 0, 2.0], atol=1e-9)
    np.testing.assert_allclose(q.omega, 0, atol=1e-12)
    np.testing.assert_allclose(q.imu_specific_force(1.0), [0, 0, GRAVITY], atol=1e-9)


def test_free_fall_is_parabolic():
    q = _airborne(10.0, NO_DRAG)
    n = 1000
    for _ in range(n):
        q.step(DT)
    t = n * DT
    # semi-implicit Euler: z = z0 - g dt^2 n (n + 1) / 2, which tends to z0 - g t^2 / 2
    assert q.p[2] == pytest.approx(10.0 - 0.5 * GRAVITY * t * t, abs=GRAVITY * t * DT)
    assert q.v[2] == pytest.approx(-GRAVITY * t, rel=1e-9)


def test_rotor_lag_is_first_order():
    q = _airborne()
    q.command(np.full(4, 2000.0))
    tau = VEHICLE.motor_time_constant_s
    for k in range(1, 101):
        q.step(DT)
        assert q.rotors[0] == pytest.approx(2000.0 * (1 - math.exp(-k * DT / tau)), rel=1e-9)


def test_torque_gives_angular_acceleration():
    q = _airborne()
    w = np.array([1400.0, 1600.0, 1500.0, 1500.0])
    q.rotors[:] = w
    q.command(w)
    thrust, torque = q.wrench(w)
    q.step(DT)
    np.testing.assert_allclose(q.omega / DT, torque / np.asarray(VEHICLE.inertia_kgm2), rtol=1e-9)
    f = VEHICLE.thrust_coeff * w**2
    r = np.asarray(VEHICLE.rotor_positions_m)
    np.testing.assert_allclose(torque[:2], np.sum(np.cross(r, np.c_[np.zeros(4), np.zeros(4), f]), axis=0)[:2])
    assert thrust == pytest.approx(f.sum())


def test_drag_terminal_velocity():
    q = _airborne(100.0)
    q.rotors[:] = q.hover_rotor_speed()
    q.command(q.rotors)
    q.v[:] = [3.0, 0.0, 0.0]
    for _ in range(20000):
        q.step(DT)
        q.omega[:] = 0.0     # keep level: this checks the translational drag alone
    # decays as exp(-d t / m)
    assert q.v[0] == pytest.approx(3.0 * math.exp(-VEHICLE.drag_coeff[0] * 20.0 / VEHICLE.mass_kg), rel=1e-2)


def test_ground_touchdown_and_crash():
    soft = Quadrotor(VEHICLE, np.array([0.0, 0.0, 0.001]), crash_speed=1.0)
    soft.v[2] = -0.5
    soft.on_ground = False
    reports = [soft.step(DT) for _ in range(10)]
    touch = [r for r in reports if r.touchdown_speed is not None]
    assert len(touch) == 1 and touch[0].touchdown_speed == pytest.approx(0.5, abs=0.02) and not touch[0].crashed
    assert soft.on_ground and soft.p[2] == 0.0
    hard = _airborne(1.0, NO_DRAG)
    reports = [hard.step(DT) for _ in range(1000)]
    crash = [r for r in reports if r.crashed]
    assert len(crash) == 1
    assert crash[0].touchdown_speed == pytest.approx(math.sqrt(2 * GRAVITY * 1.0), rel=0.01)
    hard.command(np.full(4, 2000.0))      # a crashed vehicle stays down
    for _ in range(100):
        hard.step(DT)
    assert hard.p[2] == 0.0 and not hard.rotors.any()
    # resting on the ground, idle thrust does not lift it and the accelerometer reads +g
    rest = Quadrotor(VEHICLE, np.zeros(3))
    rest.command(np.full(4, 300.0))
    for _ in range(200):
        rest.step(DT)
    assert rest.on_ground and rest.p[2] == 0.0
    np.testing.assert_allclose(rest.imu_specific_force(0.2), [0, 0, GRAVITY], atol=1e-12)


def test_onboard_allocation_inverts_the_emulators_wrench():
    ctrl = Controller(load_onboard_config().controller, load_vehicle_model("agilicious"), 500.0)
    quad = _airborne()
    for thrust, torque in ((9.0, [0.01, -0.02, 0.003]), (12.0, [-0.05, 0.04, -0.004]), (7.4, [0, 0, 0])):
        w = ctrl.allocate(thrust, np.array(torque))
        t2, tau2 = quad.wrench(w)
        assert t2 == pytest.approx(thrust, rel=1e-9)
        np.testing.assert_allclose(tau2, torque, atol=1e-9)
