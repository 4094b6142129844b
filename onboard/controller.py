"""Tracking control: a geometric position and attitude controller with feed-forward from the reference's
acceleration and jerk, an INDI inner loop on the angular acceleration, and the rotor allocation.

Outer loop (world ENU): ``a_cmd = a_ref + Kp e_p + Kv e_v + Ki int(e_p)``; the thrust vector
``f = m (a_cmd - g) + drag`` gives the desired body z axis and, projected on the current body z, the collective
thrust. With the reference yaw it fixes the desired attitude ``R_des``. Attitude: body rates
``w_des = K_att * 2 vec(q^-1 q_des) + w_ff`` with the flatness feed-forward ``w_ff`` from the jerk
(``h = (j - (z.j) z) / |f/m|``, ``w_ff = (-h.y_des, h.x_des, 0)``, Mellinger & Kumar 2011).

INDI (Smeur et al. 2016; Sun et al. 2022): the gyro and the measured rotor speeds pass through the same
second-order low-pass; ``alpha_f`` is the filtered gyro's derivative and ``tau_f`` the torque of the filtered
rotor speeds. The torque command is the increment ``tau = tau_f + J (K_rate (w_des - w_f) - alpha_f)``, which
absorbs model error and disturbances without an integrator.

Allocation: rotor thrusts from [thrust, torque] by the inverse allocation matrix; yaw torque is limited to a
share of the thrust range, roll/pitch torque has priority over collective thrust when rotors saturate. Rotor
speed commands are ``sqrt(f / c_T)``, clipped to [omega_min, omega_max].
"""

from __future__ import annotations

import math

import numpy as np

from onboard.rotations import cross, quat_conj, quat_mul, quat_to_rot, rot_to_quat
from onboard.settings import ControllerSettings, VehicleModel

GRAVITY = 9.81


class Butterworth2:
    """Second-order Butterworth low-pass for vectors (bilinear transform, transposed direct form II)."""

    def __init__(self, cutoff_hz: float, sample_hz: float, n: int):
        k = math.tan(math.pi * min(cutoff_hz, 0.45 * sample_hz) / sample_hz)
        norm = 1.0 / (1.0 + math.sqrt(2.0) * k + k * k)
        self.b0 = k * k * norm
        self.b1 = 2.0 * self.b0
        self.b2 = self.b0
        self.a1 = 2.0 * (k * k - 1.0) * norm
        self.a2 = (1.0 - math.sqrt(2.0) * k + k * k) * norm
        self.z1 = np.zeros(n)
        self.z2 = np.zeros(n)
        self.y = np.zeros(n)
        self.started = False

    def reset(self, value: np.ndarray) -> None:
        """Start at steady state ``value``."""
        self.y = np.asarray(value, dtype=float).copy()
        self.z1 = self.y * (1.0 - self.b0)
        self.z2 = self.y * (self.b2 - self.a2)
        self.started = True

    def __call__(self, x: np.ndarray) -> np.ndarray:
        if not self.started:
            self.reset(x)
            return self.y
        y = self.b0 * x + self.z1
        self.z1 = self.b1 * x - self.a1 * y + self.z2
        self.z2 = self.b2 * x - self.a2 * y
        self.y = y
        return y


def _matrix_to_quat(x: list[float], y: list[float], z: list[float]) -> tuple[float, float, float, float]:
    """(w, x, y, z) of the rotation with columns x, y, z (Shepperd's method, scalar)."""
    tr = x[0] + y[1] + z[2]
    if tr > 0:
        k = 2.0 * math.sqrt(tr + 1.0)
        return 0.25 * k, (y[2] - z[1]) / k, (z[0] - x[2]) / k, (x[1] - y[0]) / k
    if x[0] > y[1] and x[0] > z[2]:
        k = 2.0 * math.sqrt(1.0 + x[0] - y[1] - z[2])
        out = (y[2] - z[1]) / k, 0.25 * k, (y[0] + x[1]) / k, (z[0] + x[2]) / k
    elif y[1] > z[2]:
        k = 2.0 * math.sqrt(1.0 + y[1] - x[0] - z[2])
        out = (z[0] - x[2]) / k, (y[0] + x[1]) / k, 0.25 * k, (z[1] + y[2]) / k
    else:
        k = 2.0 * math.sqrt(1.0 + z[2] - x[0] - y[1])
        out = (x[1] - y[0]) / k, (z[0] + x[2]) / k, (z[1] + y[2]) / k, 0.25 * k
    return out if out[0] >= 0 else tuple(-c for c in out)


def geometric_reference(ctrl: Controller, p, v, q, ref_p, ref_v, ref_a, ref_j, yaw: float):
    """The outer and attitude loops in matrix form (no integral term): ``(thrust N, q_des, w_des body)``.
    A second implementation of :meth:`Controller.command` for the tests."""
    rot = quat_to_rot(q)
    a_cmd = ref_a + ctrl.kp * (ref_p - p) + ctrl.kv * (ref_v - v)
    f = ctrl.mass * (a_cmd + np.array([0.0, 0.0, GRAVITY]))
    if ctrl.s.drag_compensation:
        f = f + rot @ (ctrl.drag * (rot.T @ ref_v))
    z_des = f / np.linalg.norm(f)
    x_c = np.array([math.cos(yaw), math.sin(yaw), 0.0])
    y_des = cross(z_des, x_c)
    y_des /= np.linalg.norm(y_des)
    x_des = cross(y_des, z_des)
    r_des = np.column_stack([x_des, y_des, z_des])
    h = (ref_j - float(z_des @ ref_j) * z_des) * ctrl.mass / np.linalg.norm(f)
    w_ff = r_des @ np.array([-float(h @ y_des), float(h @ x_des), 0.0])
    q_err = quat_mul(quat_conj(q), rot_to_quat(r_des))
    q_err = q_err if q_err[0] >= 0 else -q_err
    w_des = np.clip(ctrl.k_att * 2.0 * q_err[1:] + rot.T @ w_ff, -ctrl.max_rate, ctrl.max_rate)
    return float(f @ rot[:, 2]), rot_to_quat(r_des), w_des


class Controller:
    """Geometric + INDI controller for one vehicle model; feed it every IMU sample with :meth:`on_imu`."""

    def __init__(self, settings: ControllerSettings, vehicle: VehicleModel, nominal_rate_hz: float):
        self.s = settings
        self.vehicle = vehicle
        self.mass = vehicle.mass_kg
        self.inertia = np.asarray(vehicle.inertia_kgm2, dtype=float)
        self.alloc = vehicle.allocation
        self.alloc_inv = np.linalg.inv(self.alloc)
        self.f_min = vehicle.thrust_min_n
        self.f_max = vehicle.thrust_max_n
        self._ainv = [tuple(float(x) for x in row) for row in self.alloc_inv]
        yaw_col = np.abs(self.alloc_inv[:, 3]).max()
        self._tz_max = settings.yaw_torque_share * (self.f_max - self.f_min) / max(float(yaw_col), 1e-12)
        self.kp, self.kv, self.ki = (np.asarray(x, float) for x in (settings.kp, settings.kv, settings.ki))
        self.k_att, self.k_rate = np.asarray(settings.k_att, float), np.asarray(settings.k_rate, float)
        self.max_rate = np.asarray(settings.max_rate_radps, float)
        self.drag = np.asarray(vehicle.drag_coeff, float)
        self.tan_tilt = math.tan(math.radians(settings.max_tilt_deg))
        self.dt = 1.0 / nominal_rate_hz
        self.gyro_lpf = Butterworth2(settings.gyro_filter_hz, nominal_rate_hz, 3)
        self.rotor_lpf = Butterworth2(settings.gyro_filter_hz, nominal_rate_hz, 4)
        self.omega_f = np.zeros(3)
        self.alpha_f = np.zeros(3)
        self.torque_f = np.zeros(3)
        self.integral = [0.0, 0.0, 0.0]
        self.last = {}

    def reset(self) -> None:
        self.integral = [0.0, 0.0, 0.0]

    def on_imu(self, gyro: np.ndarray, rotors: np.ndarray) -> None:
        """A new (bias-corrected) gyro sample, rad/s FLU, and the rotor speeds measured with it, rad/s."""
        prev = self.omega_f.copy() if self.gyro_lpf.started else None
        self.omega_f = self.gyro_lpf(np.asarray(gyro, dtype=float)).copy()
        self.alpha_f = np.zeros(3) if prev is None else (self.omega_f - prev) / self.dt
        rf = self.rotor_lpf(np.asarray(rotors, dtype=float))
        thrusts = self.vehicle.thrust_coeff * rf * rf
        self.torque_f = (self.alloc @ thrusts)[1:]

    # ------------------------------------------------------------------------------------------- loops
    def command(self, p: np.ndarray, v: np.ndarray, q: np.ndarray, ref_p: np.ndarray, ref_v: np.ndarray,
                ref_a: np.ndarray, ref_j: np.ndarray, yaw: float, dt: float,
                position_feedback: bool = True) -> np.ndarray:
        """Rotor speed commands (4,) rad/s to track the reference from the estimate (p, v, q).

        ``position_feedback=False`` (a stale estimate) drops the position and integral terms and keeps the
        velocity term: the vehicle follows ``ref_v`` on inertial velocity alone.

        Written in scalar arithmetic on 3-vectors (numpy's per-call overhead dominates at this size); the
        test suite checks it against :func:`geometric_reference`, the same law in matrix form.
        """
        s, m = self.s, self.mass
        w, qx, qy, qz = q.tolist()
        r = ((1 - 2 * (qy * qy + qz * qz), 2 * (qx * qy - w * qz), 2 * (qx * qz + w * qy)),
             (2 * (qx * qy + w * qz), 1 - 2 * (qx * qx + qz * qz), 2 * (qy * qz - w * qx)),
             (2 * (qx * qz - w * qy), 2 * (qy * qz + w * qx), 1 - 2 * (qx * qx + qy * qy)))
        pl, vl, rp, rv, ra, rj = p.tolist(), v.tolist(), ref_p.tolist(), ref_v.tolist(), ref_a.tolist(), ref_j.tolist()
        a_cmd = [0.0, 0.0, 0.0]
        for i in range(3):
            ev = rv[i] - vl[i]
            acc = ra[i] + self.kv[i] * ev
            if position_feedback:
                ep = rp[i] - pl[i]
                if dt > 0 and self.ki[i] > 0:
                    lim = s.integral_limit_mps2 / self.ki[i]
                    self.integral[i] = min(max(self.integral[i] + ep * dt, -lim), lim)
                acc += self.kp[i] * ep + self.ki[i] * self.integral[i]
            a_cmd[i] = acc
        norm = math.sqrt(a_cmd[0] ** 2 + a_cmd[1] ** 2 + a_cmd[2] ** 2)
        if norm > s.max_accel_mps2:
            a_cmd = [a * s.max_accel_mps2 / norm for a in a_cmd]
        f = [m * a_cmd[0], m * a_cmd[1], m * (a_cmd[2] + GRAVITY)]
        if s.drag_compensation:
            vb = [r[0][j] * rv[0] + r[1][j] * rv[1] + r[2][j] * rv[2] for j in range(3)]   # R^T v_ref
            db = [self.drag[j] * vb[j] for j in range(3)]
            for i in range(3):
                f[i] += r[i][0] * db[0] + r[i][1] * db[1] + r[i][2] * db[2]
        f[2] = max(f[2], 0.2 * m * GRAVITY)
        horizontal = math.hypot(f[0], f[1])
        if horizontal > self.tan_tilt * f[2]:
            k = self.tan_tilt * f[2] / horizontal
            f[0] *= k
            f[1] *= k
        fn = math.sqrt(f[0] ** 2 + f[1] ** 2 + f[2] ** 2)
        zd = [f[0] / fn, f[1] / fn, f[2] / fn]
        xc = (math.cos(yaw), math.sin(yaw), 0.0)
        yd = [zd[1] * xc[2] - zd[2] * xc[1], zd[2] * xc[0] - zd[0] * xc[2], zd[0] * xc[1] - zd[1] * xc[0]]
        yn = math.sqrt(yd[0] ** 2 + yd[1] ** 2 + yd[2] ** 2)
        yd = [c / yn for c in yd]
        xd = [yd[1] * zd[2] - yd[2] * zd[1], yd[2] * zd[0] - yd[0] * zd[2], yd[0] * zd[1] - yd[1] * zd[0]]
        qd = _matrix_to_quat(xd, yd, zd)
        thrust = f[0] * r[0][2] + f[1] * r[1][2] + f[2] * r[2][2]
        # flatness feed-forward of the body rates from the jerk, expressed in the desired frame, then in body
        zj = zd[0] * rj[0] + zd[1] * rj[1] + zd[2] * rj[2]
        h = [(rj[i] - zj * zd[i]) * m / fn for i in range(3)]
        wx_ff = -(h[0] * yd[0] + h[1] * yd[1] + h[2] * yd[2])
        wy_ff = h[0] * xd[0] + h[1] * xd[1] + h[2] * xd[2]
        ww = [xd[i] * wx_ff + yd[i] * wy_ff for i in range(3)]                       # world frame
        wb = [r[0][j] * ww[0] + r[1][j] * ww[1] + r[2][j] * ww[2] for j in range(3)]  # body frame
        # attitude error q^-1 * q_des
        dw, dx, dy, dz = qd
        ew = w * dw + qx * dx + qy * dy + qz * dz
        ex = w * dx - qx * dw - qy * dz + qz * dy
        ey = w * dy + qx * dz - qy * dw - qz * dx
        ez = w * dz - qx * dy + qy * dx - qz * dw
        sign = 1.0 if ew >= 0 else -1.0
        err = (sign * ex, sign * ey, sign * ez)
        omega_f, alpha_f, torque_f = self.omega_f.tolist(), self.alpha_f.tolist(), self.torque_f.tolist()
        torque = np.empty(3)
        w_des = [0.0, 0.0, 0.0]
        for i in range(3):
            lim = self.max_rate[i]
            w_des[i] = min(max(self.k_att[i] * 2.0 * err[i] + wb[i], -lim), lim)
            alpha_des = self.k_rate[i] * (w_des[i] - omega_f[i])           # INDI increment
            torque[i] = torque_f[i] + self.inertia[i] * (alpha_des - alpha_f[i])
        self.last = {"thrust": thrust, "torque": torque, "w_des": w_des, "a_cmd": a_cmd, "q_des": qd}
        return self.allocate(thrust, torque)

    def allocate(self, thrust: float, torque) -> np.ndarray:
        """Rotor speeds for [thrust N, torque N m]: yaw torque limited, attitude before thrust on saturation."""
        ainv = self._ainv
        tx, ty, tz = float(torque[0]), float(torque[1]), float(torque[2])
        tz = min(max(tz, -self._tz_max), self._tz_max)
        d = [row[1] * tx + row[2] * ty + row[3] * tz for row in ainv]
        lo, hi = min(d), max(d)
        span = self.f_max - self.f_min
        if hi - lo > span:
            k = span / (hi - lo)
            d = [x * k for x in d]
            lo, hi = lo * k, hi * k
        out = np.empty(4)
        c = self.vehicle.thrust_coeff
        for i, row in enumerate(ainv):
            base = min(max(row[0] * thrust, self.f_min - lo), self.f_max - hi)
            f = min(max(base + d[i], self.f_min), self.f_max)
            out[i] = math.sqrt(f / c)
        return out

    def hover_rotor_speed(self) -> float:
        return math.sqrt(self.mass * GRAVITY / (4.0 * self.vehicle.thrust_coeff))
