"""Rigid-body quadrotor with rotor lag, thrust and torque maps, linear drag and a ground plane.

State (world ENU, body FLU, SI): position ``p``, velocity ``v``, attitude as the rotation matrix ``R`` (body ->
world; this module keeps its own rotation code, independent of ``onboard.rotations``), body rates ``omega``,
rotor speeds ``rotors`` (rad/s). One :meth:`Quadrotor.step` of ``dt``:

* rotors: exact first-order lag toward the commanded speeds, ``w += (1 - exp(-dt/tau)) (w_cmd - w)``;
* forces: thrust ``c_T w^2`` along body z per rotor, drag torque ``c_Q w^2`` about body z with the rotor's
  sign, linear drag ``-D R^T v`` in the body frame, gravity;
* semi-implicit Euler for velocity, position and body rates; the attitude by the exact exponential of the
  rotation over the step (Rodrigues).

Ground: while resting on the plane the vehicle is held (zero velocity and rates, level, yaw kept) until its
thrust exceeds its weight; an arrival at the plane is a touchdown, and one faster than ``crash_speed`` a crash,
after which the vehicle stays down with its rotors stopped.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from onboard.settings import VehicleModel

GRAVITY = 9.81


def skew(w: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])


def cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.array([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]])


def rodrigues(rotvec: np.ndarray) -> np.ndarray:
    """Rotation matrix of the rotation vector ``rotvec`` (rad)."""
    theta = math.sqrt(float(rotvec @ rotvec))
    k = skew(rotvec)
    if theta < 1e-8:
        return np.eye(3) + k + 0.5 * k @ k
    return np.eye(3) + (math.sin(theta) / theta) * k + ((1.0 - math.cos(theta)) / theta**2) * (k @ k)


def yaw_matrix(yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def matrix_to_quaternion(r: np.ndarray) -> np.ndarray:
    """(w, x, y, z), w >= 0, by the largest-diagonal branch (the emulator's own implementation)."""
    m = r
    t = np.trace(m)
    cands = [t, m[0, 0], m[1, 1], m[2, 2]]
    i = int(np.argmax(cands))
    if i == 0:
        w = 0.5 * math.sqrt(1.0 + t)
        q = np.array([w, (m[2, 1] - m[1, 2]) / (4 * w), (m[0, 2] - m[2, 0]) / (4 * w), (m[1, 0] - m[0, 1]) / (4 * w)])
    elif i == 1:
        x = 0.5 * math.sqrt(1.0 + 2 * m[0, 0] - t)
        q = np.array([(m[2, 1] - m[1, 2]) / (4 * x), x, (m[0, 1] + m[1, 0]) / (4 * x), (m[0, 2] + m[2, 0]) / (4 * x)])
    elif i == 2:
        y = 0.5 * math.sqrt(1.0 + 2 * m[1, 1] - t)
        q = np.array([(m[0, 2] - m[2, 0]) / (4 * y), (m[0, 1] + m[1, 0]) / (4 * y), y, (m[1, 2] + m[2, 1]) / (4 * y)])
    else:
        z = 0.5 * math.sqrt(1.0 + 2 * m[2, 2] - t)
        q = np.array([(m[1, 0] - m[0, 1]) / (4 * z), (m[0, 2] + m[2, 0]) / (4 * z), (m[1, 2] + m[2, 1]) / (4 * z), z])
    q /= np.linalg.norm(q)
    return -q if q[0] < 0 else q


@dataclass
class StepReport:
    """What happened during one step: a touchdown (its vertical speed), or a crash."""

    touchdown_speed: float | None = None
    crashed: bool = False


class Quadrotor:
    """One vehicle's true state and dynamics."""

    def __init__(self, params: VehicleModel, position: np.ndarray, yaw: float = 0.0, ground_z: float = 0.0,
                 crash_speed: float = 1.0):
        self.params = params
        self.ground_z = ground_z
        self.crash_speed = crash_speed
        self.mass = params.mass_kg
        self.inertia = np.asarray(params.inertia_kgm2, dtype=float)
        self.alloc = params.allocation
        self.drag = np.asarray(params.drag_coeff, dtype=float)
        self.p = np.asarray(position, dtype=float).copy()
        self.v = np.zeros(3)
        self.R = yaw_matrix(yaw)
        self.omega = np.zeros(3)
        self.rotors = np.zeros(4)
        self.rotor_cmd = np.zeros(4)
        self.on_ground = self.p[2] <= ground_z + 1e-9
        if self.on_ground:
            self.p[2] = ground_z
        self.crashed = False
        self.specific_force = self.R.T @ np.array([0.0, 0.0, GRAVITY]) if self.on_ground else np.zeros(3)
        self._steps = 0
        self._v_mark = self.v.copy()

    # -------------------------------------------------------------------------------------------- model
    def wrench(self, rotors: np.ndarray) -> tuple[float, np.ndarray]:
        """Collective thrust (N, body z) and body torque (N m) of the given rotor speeds."""
        f = self.params.thrust_coeff * rotors * rotors
        w = self.alloc @ f
        return float(w[0]), w[1:]

    def command(self, rotor_speeds: np.ndarray) -> None:
        """Set the rotor speed setpoints (rad/s), saturated to [0, omega_max]; a crashed vehicle ignores it."""
        if self.crashed:
            return
        self.rotor_cmd = np.clip(np.asarray(rotor_speeds, dtype=float), 0.0, self.params.omega_max_radps)

    def step(self, dt: float) -> StepReport:
        report = StepReport()
        if self.crashed:
            self.rotors[:] = 0.0
            return report
        self.rotors += (1.0 - math.exp(-dt / self.params.motor_time_constant_s)) * (self.rotor_cmd - self.rotors)
        thrust, torque = self.wrench(self.rotors)
        v_body = self.R.T @ self.v
        force_body = np.array([0.0, 0.0, thrust]) - self.drag * v_body
        acc = self.R @ force_body / self.mass
        acc[2] -= GRAVITY
        if self.on_ground:
            if acc[2] <= 0.0:
                self.specific_force = self.R.T @ np.array([0.0, 0.0, GRAVITY])
                return report
            self.on_ground = False
        self.specific_force = force_body / self.mass
        jw = self.inertia * self.omega
        omega_dot = (torque - cross(self.omega, jw)) / self.inertia
        self.v += acc * dt
        self.p += self.v * dt
        self.omega += omega_dot * dt
        self.R = self.R @ rodrigues(self.omega * dt)
        self._steps += 1
        if self._steps % 1000 == 0:
            u, _, vt = np.linalg.svd(self.R)
            self.R = u @ vt
        if self.p[2] < self.ground_z:
            speed = -float(self.v[2])
            report.touchdown_speed = speed
            self._rest_on_ground()
            if speed > self.crash_speed:
                self.crashed = report.crashed = True
                self.rotor_cmd[:] = 0.0
                self.rotors[:] = 0.0
        return report

    def _rest_on_ground(self) -> None:
        yaw = math.atan2(self.R[1, 0], self.R[0, 0])
        self.R = yaw_matrix(yaw)
        self.p[2] = self.ground_z
        self.v[:] = 0.0
        self.omega[:] = 0.0
        self.on_ground = True
        self.specific_force = np.array([0.0, 0.0, GRAVITY])

    def imu_specific_force(self, period: float) -> np.ndarray:
        """Mean specific force (m/s^2, body FLU) since the previous call, ``period`` s ago: from the velocity
        change, so that contact impulses (a touchdown stops the vehicle within a step) reach the
        accelerometer as they would on a real airframe; in free flight it equals the force model's."""
        f = (self.v - self._v_mark) / period
        f[2] += GRAVITY
        self._v_mark = self.v.copy()
        return self.R.T @ f

    @property
    def quaternion(self) -> np.ndarray:
        """Attitude (w, x, y, z), body FLU -> world ENU."""
        return matrix_to_quaternion(self.R)

    def hover_rotor_speed(self) -> float:
        """Rotor speed at which the thrust equals the weight, rad/s."""
        return math.sqrt(self.mass * GRAVITY / (4.0 * self.params.thrust_coeff))
