"""Quaternions and frame conversions.

Inside the stack: world ENU (z up), body FLU, unit quaternions ``(w, x, y, z)`` rotating body vectors into the
world (``v_world = R(q) v_body``). At the MAVLink edge: world NED, body FRD. At the Foxglove edge: quaternions
``(x, y, z, w)``. Each conversion here is its own inverse or comes with one (tests/test_frames.py round-trips
them and checks them against rotation matrices built independently).
"""

from __future__ import annotations

import math

import numpy as np

SQRT_HALF = math.sqrt(0.5)
#: ENU -> NED for vectors: x_ned = y_enu, y_ned = x_enu, z_ned = -z_enu (a rotation; it is its own inverse).
ENU_TO_NED = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
#: FLU -> FRD for body vectors: y and z flip (a rotation by pi about x; its own inverse).
FLU_TO_FRD = np.diag([1.0, -1.0, -1.0])
_Q_ENU_TO_NED = np.array([0.0, SQRT_HALF, SQRT_HALF, 0.0])   # pi about (1, 1, 0)/sqrt(2)
_Q_FLU_TO_FRD = np.array([0.0, 1.0, 0.0, 0.0])               # pi about x


def cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Cross product of two 3-vectors (``numpy.cross`` costs ~20x more on vectors this small)."""
    return np.array([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]])


def quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product ``a * b`` of (w, x, y, z) quaternions."""
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return np.array([aw * bw - ax * bx - ay * by - az * bz,
                     aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx,
                     aw * bz + ax * by - ay * bx + az * bw])


def quat_conj(q: np.ndarray) -> np.ndarray:
    return np.array([q[0], -q[1], -q[2], -q[3]])


def quat_normalize(q: np.ndarray) -> np.ndarray:
    """Unit quaternion with ``w >= 0`` (one of the two that represent the rotation)."""
    q = np.asarray(q, dtype=float)
    q = q / np.linalg.norm(q)
    return -q if q[0] < 0 else q


def quat_to_rot(q: np.ndarray) -> np.ndarray:
    """Rotation matrix of a unit (w, x, y, z) quaternion."""
    w, x, y, z = q
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def rot_to_quat(r: np.ndarray) -> np.ndarray:
    """Unit quaternion (w >= 0) of a rotation matrix (Shepperd's method)."""
    tr = r[0, 0] + r[1, 1] + r[2, 2]
    if tr > 0:
        s = 2.0 * math.sqrt(tr + 1.0)
        q = [0.25 * s, (r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s]
    elif r[0, 0] > r[1, 1] and r[0, 0] > r[2, 2]:
        s = 2.0 * math.sqrt(1.0 + r[0, 0] - r[1, 1] - r[2, 2])
        q = [(r[2, 1] - r[1, 2]) / s, 0.25 * s, (r[0, 1] + r[1, 0]) / s, (r[0, 2] + r[2, 0]) / s]
    elif r[1, 1] > r[2, 2]:
        s = 2.0 * math.sqrt(1.0 + r[1, 1] - r[0, 0] - r[2, 2])
        q = [(r[0, 2] - r[2, 0]) / s, (r[0, 1] + r[1, 0]) / s, 0.25 * s, (r[1, 2] + r[2, 1]) / s]
    else:
        s = 2.0 * math.sqrt(1.0 + r[2, 2] - r[0, 0] - r[1, 1])
        q = [(r[1, 0] - r[0, 1]) / s, (r[0, 2] + r[2, 0]) / s, (r[1, 2] + r[2, 1]) / s, 0.25 * s]
    return quat_normalize(np.array(q))


def quat_exp(rotvec: np.ndarray) -> np.ndarray:
    """Quaternion of the rotation vector ``rotvec`` (axis times angle, rad)."""
    angle = math.sqrt(float(rotvec @ rotvec))
    if angle < 1e-9:
        return np.array([1.0, 0.5 * rotvec[0], 0.5 * rotvec[1], 0.5 * rotvec[2]]) / math.sqrt(1 + 0.25 * angle**2)
    s = math.sin(0.5 * angle) / angle
    return np.array([math.cos(0.5 * angle), s * rotvec[0], s * rotvec[1], s * rotvec[2]])


def quat_log(q: np.ndarray) -> np.ndarray:
    """Rotation vector (rad) of a unit quaternion, the shorter way round."""
    q = quat_normalize(q)
    v = q[1:]
    n = float(np.linalg.norm(v))
    if n < 1e-12:
        return 2.0 * v
    return 2.0 * math.atan2(n, q[0]) * v / n


def yaw_of(q: np.ndarray) -> float:
    """Heading (rad, about world z) of the body x axis."""
    w, x, y, z = q
    return math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def quat_from_yaw(yaw: float) -> np.ndarray:
    return np.array([math.cos(0.5 * yaw), 0.0, 0.0, math.sin(0.5 * yaw)])


# ------------------------------------------------------------------------------------------------ frames
def enu_to_ned(v: np.ndarray) -> np.ndarray:
    """World vector ENU -> NED (also NED -> ENU: the map is its own inverse)."""
    return np.array([v[1], v[0], -v[2]], dtype=float)


ned_to_enu = enu_to_ned


def flu_to_frd(v: np.ndarray) -> np.ndarray:
    """Body vector FLU -> FRD (also FRD -> FLU)."""
    return np.array([v[0], -v[1], -v[2]], dtype=float)


frd_to_flu = flu_to_frd


def quat_enu_flu_to_ned_frd(q: np.ndarray) -> np.ndarray:
    """Attitude FLU-body-in-ENU -> FRD-body-in-NED: ``q_NE * q * q_FB`` (both (w, x, y, z))."""
    return quat_normalize(quat_mul(quat_mul(_Q_ENU_TO_NED, q), _Q_FLU_TO_FRD))


def quat_ned_frd_to_enu_flu(q: np.ndarray) -> np.ndarray:
    """Inverse of :func:`quat_enu_flu_to_ned_frd` (the two fixed rotations are their own inverses)."""
    return quat_normalize(quat_mul(quat_mul(_Q_ENU_TO_NED, q), _Q_FLU_TO_FRD))


def wxyz_to_xyzw(q: np.ndarray) -> np.ndarray:
    """Quaternion order of the stack -> Foxglove/ROS order."""
    return np.array([q[1], q[2], q[3], q[0]], dtype=float)


def xyzw_to_wxyz(q: np.ndarray) -> np.ndarray:
    return np.array([q[3], q[0], q[1], q[2]], dtype=float)
