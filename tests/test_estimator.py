"""The EKF: its process Jacobian against finite differences (and the matrix-form second implementation),
tracking the emulator's truth from noisy IMU and mocap, fusing late poses at their capture time as if they had
come on time, staleness after the pose timeout, and divergence on a pose that jumps."""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from onboard.estimator import Estimator, process_jacobian, process_jacobian_reference, propagate
from onboard.protocol import CommandKind, MocapPose
from onboard.settings import load_onboard_config
from tests.closed_loop import ClosedLoop

CFG = load_onboard_config()


def test_process_jacobian_matches_finite_differences():
    rng = np.random.default_rng(0)
    for _ in range(5):
        x = rng.normal(size=16)
        x[6:10] /= np.linalg.norm(x[6:10])
        acc, gyro, dt = rng.normal(size=3) * 5, rng.normal(size=3), 0.002
        f = process_jacobian(x, acc, gyro, dt)
        np.testing.assert_allclose(f, process_jacobian_reference(x, acc, gyro, dt), atol=1e-12)
        fd = np.zeros((16, 16))
        h = 1e-6
        for k in range(16):
            e = np.zeros(16)
            e[k] = h
            fd[:, k] = (_raw(x + e, acc, gyro, dt) - _raw(x - e, acc, gyro, dt)) / (2 * h)
        # R(q) has several forms that agree on unit quaternions only: compare the q columns on the tangent
        # space of the unit sphere, where the filter moves
        tangent = np.eye(16)
        q = x[6:10]
        tangent[6:10, 6:10] -= np.outer(q, q)
        np.testing.assert_allclose(f @ tangent, fd @ tangent, atol=2e-6)


def test_one_predict_and_update_match_the_textbook_ekf():
    """The filter's IMU step and pose update against the EKF equations written out here: P' = F P F^T + Q
    with the attitude noise 1/4 dt^2 var [q]_L[:, 1:] [q]_L[:, 1:]^T, and the Kalman update of (p, q); a pose
    beyond the gate changes nothing."""
    rng = np.random.default_rng(3)
    s = CFG.estimator
    est = Estimator(s, 500.0, 0.01)
    t0 = 10**12
    est.add_pose(MocapPose(t0, np.array([0.1, -0.2, 1.0]), np.array([1.0, 0.0, 0.0, 0.0])), t0)
    for k in range(1, 40):        # a covariance with correlations
        est.add_imu(t0 + k * 2_000_000, np.array([0.3, -0.1, 9.9]) + rng.normal(size=3) * 0.1, rng.normal(size=3) * 0.2)
    x, p = est.ekf.x.copy(), est.ekf.P.copy()
    acc, gyro, dt = np.array([0.5, 0.2, 9.5]), np.array([0.3, -0.4, 0.2]), 0.002
    est.add_imu(t0 + 40 * 2_000_000, acc, gyro)
    f = process_jacobian(x, acc, gyro, dt)
    w, qx, qy, qz = x[6:10]
    ql = np.array([[-qx, -qy, -qz], [w, -qz, qy], [qz, w, -qx], [-qy, qx, w]])
    q = np.zeros((16, 16))
    q[0:3, 0:3] = np.eye(3) * 0.25 * s.accel_noise_std_mps2**2 * dt**4
    q[3:6, 3:6] = np.eye(3) * s.accel_noise_std_mps2**2 * dt**2
    q[6:10, 6:10] = 0.25 * dt**2 * s.gyro_noise_std_radps**2 * ql @ ql.T
    q[10:13, 10:13] = np.eye(3) * s.accel_bias_walk_mps2_sqrts**2 * dt
    q[13:16, 13:16] = np.eye(3) * s.gyro_bias_walk_radps_sqrts**2 * dt
    p_pred = f @ p @ f.T + q
    np.testing.assert_allclose(est.ekf.x, propagate(x, acc, gyro, dt), atol=1e-14)
    np.testing.assert_allclose(est.ekf.P, p_pred, rtol=1e-10, atol=1e-18)

    x, p = est.ekf.x.copy(), est.ekf.P.copy()
    h = np.zeros((7, 16))
    h[0:3, 0:3] = np.eye(3)
    h[3:7, 6:10] = np.eye(4)
    r = np.diag([s.mocap_position_std_m**2] * 3 + [s.mocap_attitude_std**2] * 4)
    z = x[[0, 1, 2, 6, 7, 8, 9]] + np.array([0.003, -0.002, 0.001, 0.0, 0.002, -0.001, 0.001])
    z[3:7] /= np.linalg.norm(z[3:7])
    t1 = t0 + 40 * 2_000_000
    assert est.add_pose(MocapPose(t1, z[0:3], z[3:7]), t1)
    k = p @ h.T @ np.linalg.inv(h @ p @ h.T + r)
    x_upd = x + k @ (z - h @ x)
    x_upd[6:10] /= np.linalg.norm(x_upd[6:10])
    ikh = np.eye(16) - k @ h
    np.testing.assert_allclose(est.ekf.x, x_upd, atol=1e-12)
    np.testing.assert_allclose(est.ekf.P, ikh @ p @ ikh.T + k @ r @ k.T, rtol=1e-9, atol=1e-18)

    x, p = est.ekf.x.copy(), est.ekf.P.copy()
    assert not est.add_pose(MocapPose(t1, z[0:3] + np.array([0.5, 0.0, 0.0]), z[3:7]), t1)    # far beyond the gate
    np.testing.assert_array_equal(est.ekf.x, x)
    np.testing.assert_array_equal(est.ekf.P, p)
    assert est.counts["gated"] == 1


def _raw(x, acc, gyro, dt):
    """The process model without the quaternion renormalisation (what the Jacobian linearises)."""
    out = propagate(x, acc, gyro, dt)
    from onboard.rotations import quat_exp, quat_mul

    out[6:10] = quat_mul(x[6:10], quat_exp((gyro - x[13:16]) * dt))
    return out


def _flying_loop(seed=1, latency=None, onboard=None):
    loop = ClosedLoop(np.zeros(3), seed=seed, mocap_latency_s=latency, onboard=onboard)
    loop.run(0.2)
    loop.command(CommandKind.ARM)
    loop.run(0.1)
    loop.command(CommandKind.TAKEOFF, (0, 0, 1.0))
    return loop


def test_estimate_tracks_the_truth_in_flight():
    loop = _flying_loop()
    errs = []
    for _ in range(60):
        loop.run(0.05)
        errs.append((np.linalg.norm(loop.est.p - loop.quad.p), np.linalg.norm(loop.est.v - loop.quad.v)))
    errs = np.array(errs)
    assert errs[:, 0].max() < 0.01       # position within 1 cm through takeoff and hover
    assert errs[:, 1].max() < 0.1
    assert loop.est.counts["gated"] == 0 and not loop.est.diverged


def test_late_poses_are_fused_at_their_capture_time():
    """The same poses delivered 8 ms late give (nearly) the estimate of on-time delivery; fusing them on
    arrival as if they were current would lag by 8 ms of motion."""
    rng = np.random.default_rng(5)
    dt, n = 0.002, 1500
    truth_p = np.zeros(3)
    truth_v = np.array([2.0, 0.0, 0.0])
    est = {}
    for name, delay in (("on_time", 0), ("late", 4), ("naive", 4)):
        e = Estimator(CFG.estimator, 500.0, 0.01)
        pending = []
        p, v = truth_p.copy(), truth_v.copy()
        for k in range(n):
            t_ns = k * 2_000_000
            acc_world = np.array([0.0, 3.0 * np.cos(2 * k * dt), 0.0])
            v = v + acc_world * dt
            p = p + v * dt
            if k % 5 == 0:
                noisy = p + rng.normal(scale=0.0005, size=3)
                pending.append((k + delay, MocapPose(t_ns, noisy, np.array([1.0, 0, 0, 0]))))
            if k > 0:
                e.add_imu(t_ns, acc_world + np.array([0, 0, 9.81]), np.zeros(3))
            elif not e.initialized:
                e.add_pose(MocapPose(0, p, np.array([1.0, 0, 0, 0])))
                e.ekf.x[3:6] = v
            while pending and pending[0][0] <= k:
                pose = pending.pop(0)[1]
                if name == "naive":   # pretend the pose is current: stamp it with the arrival time
                    pose = MocapPose(t_ns, pose.p, pose.q)
                e.add_pose(pose)
        est[name] = (e.p.copy(), p.copy(), e.counts)
    err = {k: np.linalg.norm(v[0] - v[1]) for k, v in est.items()}
    assert est["late"][2]["fused_late"] > 200
    assert err["late"] < 0.004
    assert err["late"] < 0.5 * err["naive"]


def test_stale_after_the_pose_timeout_and_divergence_on_a_jump():
    e = Estimator(CFG.estimator, 500.0, 0.01)
    q = np.array([1.0, 0, 0, 0])
    e.add_pose(MocapPose(0, np.zeros(3), q))
    t = 0
    for k in range(1, 200):
        t = k * 2_000_000
        e.add_imu(t, np.array([0, 0, 9.81]), np.zeros(3))
        if k % 5 == 0:
            e.add_pose(MocapPose(t, np.zeros(3), q))
    t_pose = e.last_pose_ns
    assert e.fresh(t_pose) and e.fresh(t_pose + 10_000_000, CFG.estimator.arm_freshness_s)
    timeout_ns = int(CFG.estimator.pose_timeout_s * 1e9)
    assert e.fresh(t_pose + timeout_ns - 1_000_000) and not e.fresh(t_pose + timeout_ns + 1_000_000)
    # a pose 1 m away is gated out, and enough of them in a row mean divergence
    for _ in range(CFG.estimator.divergence_rejections):
        t += 10_000_000
        e.add_imu(t, np.array([0, 0, 9.81]), np.zeros(3))
        assert not e.add_pose(MocapPose(t, np.array([1.0, 0, 0]), q))
    assert e.diverged and not e.fresh(t)
    # an estimate whose covariance grows beyond the bound diverges as well
    small = replace(CFG.estimator, max_position_std_m=0.05)
    e2 = Estimator(small, 500.0, 0.01)
    e2.add_pose(MocapPose(0, np.zeros(3), q))
    k = 0
    while not e2.diverged and k < 5000:
        k += 1
        e2.add_imu(k * 2_000_000, np.array([0, 0, 9.81]), np.zeros(3))
    assert e2.diverged and e2.position_std > 0.05 and k < 5000


def test_a_pose_stamped_after_its_arrival_is_rejected():
    """A mocap on another clock, ahead: fused, such a pose would keep the estimate "fresh" for as long as the
    clocks differ and move the filter's time past every IMU sample. Rejected and counted; the filter goes on
    with the IMU, and goes stale when only such poses come."""
    e = Estimator(CFG.estimator, 500.0, 0.01)
    q = np.array([1.0, 0, 0, 0])
    assert e.add_pose(MocapPose(0, np.zeros(3), q), arrival_ns=0)
    t = 0
    ahead = 1_000_000_000  # the other clock leads by 1 s
    for k in range(1, 200):
        t = k * 2_000_000
        e.add_imu(t, np.array([0, 0, 9.81]), np.zeros(3))
        if k % 5 == 0:
            assert not e.add_pose(MocapPose(t + ahead, np.zeros(3), q), arrival_ns=t)
    assert e.counts["future"] == 39 and e.counts["fused"] == 0
    assert e.t_ns == t                                   # the IMU still propagates the filter
    assert not e.fresh(t)                                # and no fused pose: stale
    lead = int(0.5 * CFG.estimator.max_pose_lead_s * 1e9)  # within the tolerance: fused as usual
    t += 2_000_000
    e.add_imu(t, np.array([0, 0, 9.81]), np.zeros(3))
    assert e.add_pose(MocapPose(t + lead, np.zeros(3), q), arrival_ns=t) and e.fresh(t + lead)
