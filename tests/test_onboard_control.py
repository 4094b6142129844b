"""Controller and supervisor in a closed loop on a simulated clock (emulator models + onboard code in one
process, tests/closed_loop.py): the scalar controller against its matrix form, hover, a lemniscate lap at
3 m/s, and every safety rule (arming, reference loss, stale estimate, geofence, kill)."""

from __future__ import annotations

import numpy as np
import pytest

from onboard.controller import Controller, geometric_reference
from onboard.protocol import CommandKind, CommandResult, FlightMode, Reference, StateFlag
from onboard.rotations import quat_normalize
from onboard.settings import load_onboard_config, load_vehicle_model
from onboard.supervisor import Action, Motors
from tests.closed_loop import ClosedLoop, TrackTrajectory

CFG = load_onboard_config()


def test_scalar_controller_matches_the_matrix_form():
    ctrl = Controller(CFG.controller, load_vehicle_model(CFG.vehicle), 500.0)
    rng = np.random.default_rng(2)
    for _ in range(20):
        q = quat_normalize(np.array([1.0, *rng.normal(scale=0.1, size=3)]))
        args = (rng.normal(scale=0.1, size=3), rng.normal(scale=0.3, size=3), q, rng.normal(scale=0.1, size=3),
                rng.normal(scale=0.3, size=3), rng.normal(scale=0.5, size=3), rng.normal(scale=5, size=3),
                float(rng.uniform(-3, 3)))  # small enough that no tilt or acceleration limit clips
        ctrl.reset()
        ctrl.command(*args, 0.0)
        thrust, q_des, w_des = geometric_reference(ctrl, *args)
        assert ctrl.last["thrust"] == pytest.approx(thrust, rel=1e-12)
        np.testing.assert_allclose(ctrl.last["q_des"], q_des, atol=1e-12)
        np.testing.assert_allclose(ctrl.last["w_des"], w_des, atol=1e-12)


def _hovering(start=(0.0, 0.0, 0.0), height=1.0, seed=0, **kwargs) -> ClosedLoop:
    loop = ClosedLoop(np.array(start), seed=seed, **kwargs)
    loop.run(0.2)
    assert loop.command(CommandKind.ARM) == [Action.ARM]
    loop.run(0.1)
    loop.command(CommandKind.TAKEOFF, (0, 0, height))
    loop.run(height / CFG.safety.takeoff_speed_mps + 1.0)
    assert loop.sup.mode is FlightMode.HOVER
    return loop


def test_hover_holds_within_5_cm():
    loop = _hovering(height=1.2)
    k = len(loop.log_p)
    loop.run(3.0)
    err = np.linalg.norm(np.array(loop.log_p[k:]) - np.array([0.0, 0.0, 1.2]), axis=1)
    assert err.max() < 0.05


def test_lemniscate_lap_at_3_mps():
    traj = TrackTrajectory("lemniscate", 3.0, ramp_s=2.0)
    p0 = traj.sample(0.0)[0]
    loop = _hovering(start=(p0[0], p0[1], 0.0), height=float(p0[2]))
    t0 = loop.t_ns
    assert loop.sup.on_reference(traj.reference(t0, 0.0, 12.0), loop.t_ns)
    k = len(loop.log_t)
    lap_s = traj.track.length / 3.0
    loop.run(2.0 + lap_s)
    t = np.array(loop.log_t[k:]) - t0 * 1e-9
    err = np.linalg.norm(np.array(loop.log_p[k:]) - traj.sample(t)[0], axis=1)
    on_lap = t >= 2.0
    assert np.sqrt(np.mean(err[on_lap] ** 2)) <= 0.15
    assert err.max() < 0.3


def test_no_arming_without_a_fresh_estimate():
    loop = ClosedLoop(np.zeros(3))
    loop.mocap_off_until = 10**18
    loop.run(0.3)
    assert loop.command(CommandKind.ARM) == []
    assert loop.sup.last_command_result is CommandResult.REJECTED_NO_ESTIMATE
    assert loop.sup.mode is FlightMode.OFF
    loop.mocap_off_until = 0
    loop.run(0.2)
    assert loop.command(CommandKind.ARM) == [Action.ARM]
    assert loop.command(CommandKind.TAKEOFF, (0, 0, 50.0)) == []           # above the geofence
    assert loop.sup.last_command_result is CommandResult.REJECTED_INVALID


def test_reference_loss_hovers_at_its_end_then_lands_softly():
    loop = _hovering()
    end = np.array([1.0, 0.5, 1.2])
    n = 21
    t = np.linspace(0.0, 2.0, n)[:, None]
    s = 3 * (t / 2.0) ** 2 - 2 * (t / 2.0) ** 3          # smooth 0 -> 1
    ds = (6 * t / 4.0 - 6 * t**2 / 8.0)
    p = np.array([0.0, 0.0, 1.0]) + s * (end - np.array([0.0, 0.0, 1.0]))
    v = ds * (end - np.array([0.0, 0.0, 1.0]))
    a = np.gradient(v, 0.1, axis=0)
    ref = Reference(loop.t_ns, 0.1, p, v, a, np.diff(a, axis=0) / 0.1)     # a planner's: no HOLD_AT_END
    assert loop.sup.on_reference(ref, loop.t_ns)
    loop.run(2.5)
    assert loop.sup.mode is FlightMode.HOVER and loop.sup.flags & StateFlag.REFERENCE_LOST
    assert np.linalg.norm(loop.quad.p - end) < 0.1
    loop.run(CFG.safety.hover_before_land_s + 0.2)
    assert loop.sup.mode is FlightMode.LAND
    loop.run(5.0)
    assert loop.sup.mode is FlightMode.OFF and len(loop.touchdowns) == 1
    assert loop.touchdowns[0] < 1.0 and not loop.quad.crashed


def test_mocap_dropout_lands_on_inertial_data_only():
    loop = _hovering(height=1.5)
    loop.mocap_off_until = loop.t_ns + 500_000_000                       # 0.5 s outage
    feedback = []
    for _ in range(100):
        loop.run(0.01)
        feedback.append((loop.sup.mode, loop.sup.sample(loop.t_ns).position_feedback))
    # within the pose timeout (+ one mocap period) the drone stops flying on its position
    stale_at = next(i for i, (m, fb) in enumerate(feedback) if not fb)
    assert stale_at * 0.01 <= CFG.estimator.pose_timeout_s + 0.02
    assert all(m is FlightMode.LAND for m, _ in feedback[stale_at:])
    assert loop.sup.flags & StateFlag.ESTIMATE_STALE
    loop.run(6.0)
    assert loop.sup.mode is FlightMode.OFF
    assert len(loop.touchdowns) == 1 and loop.touchdowns[0] < 1.0 and not loop.quad.crashed
    assert np.linalg.norm(loop.quad.p[:2]) < 0.3                         # no fly-away during the outage


def test_geofence_breach_hovers_inside_then_lands():
    loop = _hovering(height=1.0)
    far = np.array([CFG.safety.geofence_max_m[0] + 2.0, 0.0, 1.0])
    n = 41
    t = np.linspace(0, 4.0, n)[:, None]
    p = np.array([0.0, 0.0, 1.0]) + (far - np.array([0.0, 0.0, 1.0])) * (t / 4.0)
    v = np.repeat(((far - np.array([0.0, 0.0, 1.0])) / 4.0)[None], n, axis=0)
    loop.sup.on_reference(Reference(loop.t_ns, 0.1, p, v, np.zeros((n, 3)), np.zeros((n - 1, 3))), loop.t_ns)
    loop.run(4.5)
    assert loop.sup.flags & StateFlag.GEOFENCE and loop.sup.mode is FlightMode.HOVER
    assert loop.quad.p[0] < CFG.safety.geofence_max_m[0] + 0.3
    assert not loop.sup.on_reference(Reference(loop.t_ns, 0.1, p, v, np.zeros((n, 3)), np.zeros((n - 1, 3))),
                                     loop.t_ns)
    loop.run(CFG.safety.hover_before_land_s + 4.0)
    assert loop.sup.mode is FlightMode.OFF and loop.touchdowns and loop.touchdowns[-1] < 1.0


def test_a_reference_on_another_clock_is_refused():
    """Planners start a reference at the drone's own state stamp; one that starts well in the future (or in the
    past) comes from a sender on another clock and is refused and counted, the drone keeps hovering."""
    loop = _hovering(height=1.0)
    n = 11
    p = np.tile([0.5, 0.0, 1.0], (n, 1))
    z = np.zeros((n, 3))
    refused = loop.sup.references_refused
    lead = round(2 * CFG.safety.reference_max_lead_s * 1e9)
    assert not loop.sup.on_reference(Reference(loop.t_ns + lead, 0.1, p, z, z, z[1:]), loop.t_ns)
    age = round(2 * CFG.safety.reference_max_age_s * 1e9)
    assert not loop.sup.on_reference(Reference(loop.t_ns - age, 0.1, p, z, z, z[1:]), loop.t_ns)
    assert loop.sup.references_refused == refused + 2 and loop.sup.mode is FlightMode.HOVER
    assert loop.sup.on_reference(Reference(loop.t_ns + lead // 4, 0.1, p, z, z, z[1:]), loop.t_ns)  # within


def test_kill_stops_the_motors_at_once():
    loop = _hovering()
    assert loop.command(CommandKind.KILL) == [Action.KILL]
    assert loop.sup.mode is FlightMode.OFF and loop.sup.flags & StateFlag.KILLED
    assert loop.sup.sample(loop.t_ns).motors is Motors.OFF
    assert not loop.sup.on_reference(Reference(loop.t_ns, 0.1, np.zeros((2, 3)), np.zeros((2, 3)), np.zeros((2, 3)),
                                               np.zeros((1, 3))), loop.t_ns)
