"""State estimation: an extended Kalman filter (filterpy) propagated with the IMU and updated with mocap poses.

State (16): position p (3, m, ENU), velocity v (3, m/s, ENU), attitude q (4, (w, x, y, z), FLU -> ENU),
accelerometer bias b_a (3, m/s^2, FLU), gyro bias b_g (3, rad/s, FLU). Propagation over an IMU interval
``dt`` with the specific force ``f`` and rate ``w`` (both body FLU):

    p += v dt + 1/2 a dt^2,  v += a dt,  a = R(q) (f - b_a) + g,  q <- q * exp((w - b_g) dt)

with the analytic Jacobian (checked against finite differences in tests). A pose measures p and q directly.

Mocap latency: a pose carries its capture time. The filter keeps its states of the last ``history_s`` seconds;
a pose older than the newest IMU sample is fused at its capture time (the state there is restored, updated,
and the later IMU samples re-applied), so latency does not bias the estimate. Dropouts: without a pose for
``pose_timeout_s`` the estimate is *stale* (:meth:`fresh` is false): the controller then must not fly on its
position. Divergence: ``divergence_rejections`` gated-out poses in a row, a position standard deviation above
``max_position_std_m`` or a non-finite state.
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np
from filterpy.kalman import ExtendedKalmanFilter

from onboard.protocol import MocapPose
from onboard.rotations import cross, quat_exp, quat_to_rot
from onboard.settings import EstimatorSettings

GRAVITY = np.array([0.0, 0.0, -9.81])
NX = 16
_H = np.zeros((7, NX))
_H[0:3, 0:3] = np.eye(3)
_H[3:7, 6:10] = np.eye(4)
_MEASURED = np.array([0, 1, 2, 6, 7, 8, 9])      # the entries of x a pose measures (H's columns)


def left_matrix(q: np.ndarray) -> np.ndarray:
    """``[q]_L`` with ``q * p = [q]_L p``."""
    w, x, y, z = q
    return np.array([[w, -x, -y, -z], [x, w, -z, y], [y, z, w, -x], [z, -y, x, w]])


def right_matrix(p: np.ndarray) -> np.ndarray:
    """``[p]_R`` with ``q * p = [p]_R q``."""
    w, x, y, z = p
    return np.array([[w, -x, -y, -z], [x, w, z, -y], [y, -z, w, x], [z, y, -x, w]])


def rotate_jacobian(q: np.ndarray, u: np.ndarray) -> np.ndarray:
    """d(R(q) u)/dq (3, 4) for the homogeneous form R(q) u = (w^2 - |v|^2) u + 2 (v.u) v + 2 w (v x u)."""
    w, qv = q[0], q[1:]
    d_w = 2.0 * (w * u + cross(qv, u))
    ux = np.array([[0.0, -u[2], u[1]], [u[2], 0.0, -u[0]], [-u[1], u[0], 0.0]])
    d_v = 2.0 * (float(qv @ u) * np.eye(3) + np.outer(qv, u) - np.outer(u, qv) - w * ux)
    return np.column_stack([d_w, d_v])


def _step(x: np.ndarray, acc: np.ndarray, gyro: np.ndarray, dt: float, jacobian: bool):
    """The process model and (optionally) its Jacobian, in scalar arithmetic: at this size it is ~10x faster
    than numpy's per-call overhead allows (the numpy form is :func:`rotate_jacobian` and friends, kept for
    the tests' cross-check)."""
    px, py, pz, vx, vy, vz, w, qx, qy, qz, bax, bay, baz, bgx, bgy, bgz = x.tolist()
    ux, uy, uz = float(acc[0]) - bax, float(acc[1]) - bay, float(acc[2]) - baz
    r00, r01, r02 = 1 - 2 * (qy * qy + qz * qz), 2 * (qx * qy - w * qz), 2 * (qx * qz + w * qy)
    r10, r11, r12 = 2 * (qx * qy + w * qz), 1 - 2 * (qx * qx + qz * qz), 2 * (qy * qz - w * qx)
    r20, r21, r22 = 2 * (qx * qz - w * qy), 2 * (qy * qz + w * qx), 1 - 2 * (qx * qx + qy * qy)
    ax = r00 * ux + r01 * uy + r02 * uz
    ay = r10 * ux + r11 * uy + r12 * uz
    az = r20 * ux + r21 * uy + r22 * uz - 9.81
    hdt2 = 0.5 * dt * dt
    ox, oy, oz = (float(gyro[0]) - bgx) * dt, (float(gyro[1]) - bgy) * dt, (float(gyro[2]) - bgz) * dt
    angle = math.sqrt(ox * ox + oy * oy + oz * oz)
    if angle < 1e-9:
        da, sc = 1.0, 0.5
    else:
        da, sc = math.cos(0.5 * angle), math.sin(0.5 * angle) / angle
    db, dc, dd = sc * ox, sc * oy, sc * oz
    nw = w * da - qx * db - qy * dc - qz * dd
    nx = w * db + qx * da + qy * dd - qz * dc
    ny = w * dc - qx * dd + qy * da + qz * db
    nz = w * dd + qx * dc - qy * db + qz * da
    norm = 1.0 / math.sqrt(nw * nw + nx * nx + ny * ny + nz * nz)
    out = np.array([px + vx * dt + ax * hdt2, py + vy * dt + ay * hdt2, pz + vz * dt + az * hdt2,
                    vx + ax * dt, vy + ay * dt, vz + az * dt, nw * norm, nx * norm, ny * norm, nz * norm,
                    bax, bay, baz, bgx, bgy, bgz])
    if not jacobian:
        return out, None
    # d(R u)/dq, homogeneous form: d/dw = 2 (w u + v x u); d/dv = 2 ((v.u) I + v u^T - u v^T - w [u]x)
    cx, cy, cz = qy * uz - qz * uy, qz * ux - qx * uz, qx * uy - qy * ux
    vu = qx * ux + qy * uy + qz * uz
    dq = (2 * (w * ux + cx), 2 * vu, 2 * (qx * uy - ux * qy + w * uz), 2 * (qx * uz - ux * qz - w * uy),
          2 * (w * uy + cy), 2 * (qy * ux - uy * qx - w * uz), 2 * vu, 2 * (qy * uz - uy * qz + w * ux),
          2 * (w * uz + cz), 2 * (qz * ux - uz * qx + w * uy), 2 * (qz * uy - uz * qy - w * ux), 2 * vu)
    r = (r00, r01, r02, r10, r11, r12, r20, r21, r22)
    h = -0.5 * dt
    # every entry of F that is not the identity's, in _F_INDEX's order, written in one scatter: ~3x faster
    # than a dozen block assignments at this size
    values = [dt, dt, dt, *[hdt2 * d for d in dq], *[dt * d for d in dq], *[-hdt2 * e for e in r],
              *[-dt * e for e in r], da, -db, -dc, -dd, db, da, dd, -dc, dc, -dd, da, db, dd, dc, -db, da,
              -qx * h, -qy * h, -qz * h, w * h, -qz * h, qy * h, qz * h, w * h, -qx * h, -qy * h, qx * h, w * h]
    f = _EYE16.copy()
    f.flat[_F_INDEX] = values
    return out, f


# the flat positions of F's non-identity entries, in the order _step lists them
_F_INDEX = np.array([3, 16 + 4, 32 + 5, *(16 * i + j for rows, cols in (
    (range(0, 3), range(6, 10)), (range(3, 6), range(6, 10)), (range(0, 3), range(10, 13)),
    (range(3, 6), range(10, 13)), (range(6, 10), range(6, 10)), (range(6, 10), range(13, 16)))
    for i in rows for j in cols)])
_EYE16 = np.eye(16)
_EYE4 = np.eye(4)
_DIAG = np.arange(NX) * (NX + 1)      # flat positions of a 16 x 16 matrix's diagonal


def propagate(x: np.ndarray, acc: np.ndarray, gyro: np.ndarray, dt: float) -> np.ndarray:
    """The process model (see the module docstring); returns the new state."""
    return _step(x, acc, gyro, dt, False)[0]


def process_jacobian(x: np.ndarray, acc: np.ndarray, gyro: np.ndarray, dt: float) -> np.ndarray:
    """d propagate / d x (16, 16)."""
    return _step(x, acc, gyro, dt, True)[1]


def process_jacobian_reference(x: np.ndarray, acc: np.ndarray, gyro: np.ndarray, dt: float) -> np.ndarray:
    """The same Jacobian assembled from the numpy building blocks (a second implementation for the tests)."""
    q, ba, bg = x[6:10], x[10:13], x[13:16]
    f = np.eye(NX)
    r = quat_to_rot(q)
    dq = rotate_jacobian(q, acc - ba)
    f[0:3, 3:6] = np.eye(3) * dt
    f[0:3, 6:10] = 0.5 * dt * dt * dq
    f[3:6, 6:10] = dt * dq
    f[0:3, 10:13] = -0.5 * dt * dt * r
    f[3:6, 10:13] = -dt * r
    f[6:10, 6:10] = right_matrix(quat_exp((gyro - bg) * dt))
    f[6:10, 13:16] = -0.5 * dt * left_matrix(q)[:, 1:4]
    return f


def _measurement_jacobian(_x: np.ndarray) -> np.ndarray:
    return _H


def _measure(x: np.ndarray) -> np.ndarray:
    """A pose measures position and attitude: h(x) = (p, q)."""
    return x[_MEASURED]


class _Ekf(ExtendedKalmanFilter):
    """filterpy's EKF with the nonlinear IMU propagation as its state prediction: ``u`` is the new state,
    computed together with ``F`` by :func:`_step`."""

    def predict_x(self, u=0):
        self.x = u


class Estimator:
    """IMU + mocap EKF with delayed-pose fusion, staleness and divergence detection. Times are ns."""

    def __init__(self, settings: EstimatorSettings, nominal_rate_hz: float, max_dt_s: float):
        self.s = settings
        self.max_dt = max_dt_s
        self.nominal_dt = 1.0 / nominal_rate_hz
        self.ekf = _Ekf(dim_x=NX, dim_z=7)
        self.ekf.x = np.zeros(NX)          # filterpy starts with a column; the stack uses flat vectors
        self.ekf.R = np.diag([settings.mocap_position_std_m**2] * 3 + [settings.mocap_attitude_std**2] * 4)
        self.initialized = False
        self.t_ns: int | None = None
        self.history: deque = deque()
        self.last_imu: tuple[np.ndarray, np.ndarray] | None = None
        self.last_imu_ns: int | None = None
        self.last_pose_ns: int | None = None        # capture time of the last fused pose
        self.rejections_in_row = 0
        self.diverged = False
        self.counts = {"imu": 0, "poses": 0, "fused": 0, "fused_late": 0, "gated": 0, "too_old": 0, "no_imu": 0,
                       "future": 0}
        self._acc_world = np.zeros(3)
        self.acc_filtered = np.zeros(3)

    # ------------------------------------------------------------------------------------------- inputs
    def reset(self) -> None:
        """Forget everything: the next pose initialises the filter again."""
        self.__init__(self.s, 1.0 / self.nominal_dt, self.max_dt)

    def add_imu(self, t_ns: int, acc: np.ndarray, gyro: np.ndarray) -> None:
        """An IMU sample taken at ``t_ns``: specific force m/s^2 and rate rad/s, body FLU."""
        self.counts["imu"] += 1
        self.last_imu = (acc, gyro)
        self.last_imu_ns = t_ns
        if not self.initialized or t_ns <= self.t_ns:
            return
        dt = min((t_ns - self.t_ns) * 1e-9, self.max_dt)
        self._predict(acc, gyro, dt)
        self.t_ns = t_ns
        self.history.append((t_ns, self.ekf.x.copy(), self.ekf.P.copy(), acc, gyro))
        horizon = t_ns - int(self.s.history_s * 1e9)
        while self.history and self.history[0][0] < horizon:
            self.history.popleft()
        a_world = quat_to_rot(self.q) @ (acc - self.ekf.x[10:13]) + GRAVITY
        alpha = 1.0 - math.exp(-2.0 * math.pi * self.s.accel_filter_hz * dt)
        self.acc_filtered += alpha * (a_world - self.acc_filtered)
        self._check_health()

    def add_pose(self, pose: MocapPose, arrival_ns: int | None = None) -> bool:
        """Fuse a mocap pose at its capture time; False if it was rejected (gate, too old, or — given its
        ``arrival_ns`` on this clock — stamped more than ``max_pose_lead_s`` after it arrived)."""
        self.counts["poses"] += 1
        if arrival_ns is not None and (pose.stamp_ns - arrival_ns) * 1e-9 > self.s.max_pose_lead_s:
            self.counts["future"] += 1
            return False
        if not self.initialized:
            self._initialise(pose)
            return True
        t = pose.stamp_ns
        if t >= self.t_ns:
            if self.last_imu is not None and t > self.t_ns:
                imu = self.last_imu
                if self.last_imu_ns is not None and (t - self.last_imu_ns) * 1e-9 > self.max_dt:
                    # the IMU stopped (flight-controller link lost): no held sample, constant velocity and
                    # attitude (the specific force that cancels gravity, the gyro's bias)
                    x = self.ekf.x
                    imu = (quat_to_rot(x[6:10]).T @ -GRAVITY + x[10:13], x[13:16].copy())
                    self.counts["no_imu"] += 1
                    self._predict(*imu, min((t - self.t_ns) * 1e-9, self.max_dt), blind=True)
                else:
                    self._predict(*imu, min((t - self.t_ns) * 1e-9, self.max_dt))
                self.t_ns = t
            ok = self._update(pose)
            if ok:
                self.history.append((t, self.ekf.x.copy(), self.ekf.P.copy(), *self.last_imu)
                                    if self.last_imu is not None else (t, self.ekf.x.copy(), self.ekf.P.copy(),
                                                                       np.zeros(3), np.zeros(3)))
            return ok
        return self._fuse_late(pose)

    def _fuse_late(self, pose: MocapPose) -> bool:
        t = pose.stamp_ns
        entries = list(self.history)
        idx = None
        for k in range(len(entries) - 1, -1, -1):
            if entries[k][0] <= t:
                idx = k
                break
        if idx is None or idx == len(entries) - 1:
            self.counts["too_old"] += 1
            return False
        saved_x, saved_p = self.ekf.x.copy(), self.ekf.P.copy()
        t_e, x_e, p_e, _, _ = entries[idx]
        self.ekf.x, self.ekf.P = x_e.copy(), p_e.copy()
        nxt = entries[idx + 1]
        if t > t_e:
            self._predict(nxt[3], nxt[4], (t - t_e) * 1e-9)
        if not self._update(pose):
            self.ekf.x, self.ekf.P = saved_x, saved_p
            return False
        t_prev = t
        for k in range(idx + 1, len(entries)):
            t_k, _, _, acc, gyro = entries[k]
            self._predict(acc, gyro, (t_k - t_prev) * 1e-9)
            entries[k] = (t_k, self.ekf.x.copy(), self.ekf.P.copy(), acc, gyro)
            t_prev = t_k
        self.history = deque(entries)
        self.counts["fused_late"] += 1
        return True

    # ------------------------------------------------------------------------------------------- filter
    def _initialise(self, pose: MocapPose) -> None:
        s = self.s
        x = np.zeros(NX)
        x[0:3], x[6:10] = pose.p, pose.q
        self.ekf.x = x
        self.ekf.P = np.diag([s.mocap_position_std_m**2] * 3 + [s.initial_velocity_std_mps**2] * 3
                             + [s.mocap_attitude_std**2] * 4 + [s.initial_accel_bias_std_mps2**2] * 3
                             + [s.initial_gyro_bias_std_radps**2] * 3)
        self.t_ns = pose.stamp_ns
        self.initialized = True
        self.last_pose_ns = pose.stamp_ns
        self.history.clear()
        self.acc_filtered = np.zeros(3)

    def _predict(self, acc: np.ndarray, gyro: np.ndarray, dt: float, blind: bool = False) -> None:
        """``blind``: no IMU sample (acceleration and rate unknown): the process noise of the no-IMU model."""
        if dt <= 0:
            return
        s, x = self.s, self.ekf.x
        x_new, self.ekf.F = _step(x, acc, gyro, dt, True)
        # The configured noise stds are per sample at the nominal rate: variances scale with dt / nominal dt.
        scale = dt / self.nominal_dt
        va = (s.no_imu_accel_std_mps2 if blind else s.accel_noise_std_mps2)**2 * scale
        vg = (s.no_imu_rate_std_radps if blind else s.gyro_noise_std_radps)**2 * scale
        vp, vv = 0.25 * va * dt**4, va * dt * dt
        wa, wg = s.accel_bias_walk_mps2_sqrts**2 * dt, s.gyro_bias_walk_radps_sqrts**2 * dt
        q = np.zeros((NX, NX))
        q.flat[_DIAG] = (vp, vp, vp, vv, vv, vv, 0.0, 0.0, 0.0, 0.0, wa, wa, wa, wg, wg, wg)
        # attitude: the rate noise through dq/dw = 1/2 dt [q]_L[:, 1:]; [q]_L [q]_L^T = |q|^2 I, so
        # [q]_L[:, 1:] [q]_L[:, 1:]^T = |q|^2 I - q q^T
        qv = x[6:10]
        q[6:10, 6:10] = (0.25 * dt * dt * vg) * (float(qv @ qv) * _EYE4 - np.outer(qv, qv))
        self.ekf.Q = q
        self.ekf.predict(u=x_new)

    def _update(self, pose: MocapPose) -> bool:
        ekf = self.ekf
        qm = pose.q if float(pose.q @ ekf.x[6:10]) >= 0 else -pose.q
        prior_x, prior_p = ekf.x, ekf.P           # filterpy's update assigns new arrays: these stay the prior
        try:
            ekf.update(np.concatenate((pose.p, qm)), _measurement_jacobian, _measure)
            # the innovation gate, from the innovation and its inverse covariance filterpy just computed
            # (checking after the update and restoring the prior on a rejection costs less than computing S twice)
            nis = float(ekf.y @ ekf.SI @ ekf.y)
        except np.linalg.LinAlgError:
            nis = math.inf
        if not nis <= self.s.gate_sigma**2:
            ekf.x, ekf.P = prior_x, prior_p
            self.counts["gated"] += 1
            self.rejections_in_row += 1
            self._check_health()
            return False
        qn = ekf.x[6:10]
        ekf.x[6:10] = qn / math.sqrt(float(qn @ qn))
        self.rejections_in_row = 0
        self.counts["fused"] += 1
        self.last_pose_ns = max(self.last_pose_ns or pose.stamp_ns, pose.stamp_ns)
        self._check_health()
        return True

    def _check_health(self) -> None:
        if not np.isfinite(self.ekf.x).all() or not np.isfinite(self.ekf.P).all():
            self.diverged = True
        elif self.rejections_in_row >= self.s.divergence_rejections:
            self.diverged = True
        elif self.position_std > self.s.max_position_std_m:
            self.diverged = True

    # ------------------------------------------------------------------------------------------- outputs
    def fresh(self, now_ns: int, within_s: float | None = None) -> bool:
        """A pose was fused within ``within_s`` (default ``pose_timeout_s``) of ``now_ns``, and no divergence."""
        if not self.initialized or self.diverged or self.last_pose_ns is None:
            return False
        limit = self.s.pose_timeout_s if within_s is None else within_s
        return (now_ns - self.last_pose_ns) * 1e-9 <= limit

    @property
    def p(self) -> np.ndarray:
        return self.ekf.x[0:3]

    @property
    def v(self) -> np.ndarray:
        return self.ekf.x[3:6]

    @property
    def q(self) -> np.ndarray:
        return self.ekf.x[6:10]

    @property
    def gyro_bias(self) -> np.ndarray:
        return self.ekf.x[13:16]

    @property
    def accel_bias(self) -> np.ndarray:
        return self.ekf.x[10:13]

    @property
    def position_std(self) -> float:
        return math.sqrt(max(float(np.trace(self.ekf.P[0:3, 0:3])), 0.0))
