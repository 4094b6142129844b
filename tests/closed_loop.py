"""In-process closed loop on a simulated clock: the emulator's quadrotor and sensor models with the onboard's
estimator, supervisor and controller, without processes or sockets. It checks the control and estimation
design deterministically (tests/test_onboard_control.py); the real-process HIL tests check the same code
over MAVLink and Zenoh on the wall clock.
"""

from __future__ import annotations

import numpy as np

from onboard.controller import Controller
from onboard.estimator import Estimator
from onboard.protocol import Command, CommandKind, MocapPose, Reference
from onboard.settings import OnboardConfig, load_onboard_config, load_vehicle_model
from onboard.supervisor import EstimateView, Motors, Supervisor
from planners.track import load_track
from sim_hil.hil_config import EmulatorConfig, load_emulator_config, load_vehicle
from sim_hil.quadrotor import Quadrotor


class TrackTrajectory:
    """A track's centre line flown from arc length ``s0``: the speed ramps smoothly (a quintic smoothstep) from
    rest to ``speed`` over ``ramp_s`` seconds and then stays. :meth:`sample` gives p, v, a, j at time ``t``
    (s since the start) by the chain rule on the spline's derivatives."""

    def __init__(self, track_name: str, speed: float, ramp_s: float, s0: float = 0.0):
        self.track = load_track(track_name)
        self.speed, self.ramp, self.s0 = speed, ramp_s, s0

    def progress(self, t: np.ndarray):
        t = np.asarray(t, dtype=float)
        u = np.clip(t / self.ramp, 0.0, 1.0)
        V, T = self.speed, self.ramp
        s = np.where(t < T, V * T * (2.5 * u**4 - 3 * u**5 + u**6), V * T / 2 + V * (t - T))
        ds = V * (10 * u**3 - 15 * u**4 + 6 * u**5)
        dds = np.where(t < T, V / T * (30 * u**2 - 60 * u**3 + 30 * u**4), 0.0)
        ddds = np.where(t < T, V / T**2 * (60 * u - 180 * u**2 + 120 * u**3), 0.0)
        return self.s0 + s, ds, dds, ddds

    def sample(self, t):
        s, ds, dds, ddds = self.progress(t)
        d = self.track.derivatives(s, order=3)
        c1, c2, c3 = d[1], d[2], d[3]
        ds, dds, ddds = (np.asarray(x)[..., None] for x in (ds, dds, ddds))
        return d[0], c1 * ds, c2 * ds**2 + c1 * dds, c3 * ds**3 + 3 * c2 * ds * dds + c1 * ddds

    def reference(self, t0_ns: int, t_from: float, duration: float, dt: float = 0.05) -> Reference:
        """The window [t_from, t_from + duration] as a timed reference whose time 0 is ``t0_ns``."""
        n = round(duration / dt) + 1
        t = t_from + dt * np.arange(n)
        p, v, a, _ = self.sample(t)
        j = np.diff(a, axis=0) / dt
        return Reference(t0_ns + round(t_from * 1e9), dt, p, v, a, j)


class ClosedLoop:
    def __init__(self, start: np.ndarray, seed: int = 0, onboard: OnboardConfig | None = None,
                 emulator: EmulatorConfig | None = None, mocap_latency_s: float | None = None):
        self.cfg = onboard or load_onboard_config()
        self.emu = emulator or load_emulator_config()
        self.rng = np.random.default_rng(seed)
        self.quad = Quadrotor(load_vehicle(self.emu.vehicle), start, 0.0, self.emu.ground_z_m,
                              self.emu.crash_speed_mps)
        rate = self.cfg.loop.nominal_rate_hz
        self.est = Estimator(self.cfg.estimator, rate, self.cfg.loop.max_dt_s)
        vehicle = load_vehicle_model(self.cfg.vehicle)
        self.omega_max = vehicle.omega_max_radps
        self.ctrl = Controller(self.cfg.controller, vehicle, rate)
        self.sup = Supervisor(self.cfg.safety, self.cfg.controller.feedforward_lead_s)
        self.t_ns = 0
        self.latency_ns = int((self.emu.mocap.latency_s if mocap_latency_s is None else mocap_latency_s) * 1e9)
        self.pending: list[MocapPose] = []
        self.mocap_off_until = -1
        self.log_t: list[float] = []
        self.log_p: list[np.ndarray] = []
        self.log_ref: list[np.ndarray] = []
        self.touchdowns: list[float] = []
        self.ba = self.rng.normal(scale=self.emu.imu.accel_bias_init_std_mps2, size=3)
        self.bg = self.rng.normal(scale=self.emu.imu.gyro_bias_init_std_radps, size=3)

    def view(self) -> EstimateView:
        if not self.est.initialized:
            return EstimateView(np.zeros(3), np.zeros(3), False, False, False)
        return EstimateView(self.est.p.copy(), self.est.v.copy(), self.est.fresh(self.t_ns),
                            self.est.fresh(self.t_ns, self.cfg.estimator.arm_freshness_s), self.est.diverged)

    def command(self, kind: CommandKind, target=(0.0, 0.0, 0.0), duration: float = 0.0):
        return self.sup.on_command(Command(kind, self.t_ns, np.asarray(target, float), 0.0, duration), self.t_ns,
                                   self.view())

    def run(self, seconds: float) -> None:
        emu = self.emu
        imu_period = round(1e9 / emu.imu.rate_hz)
        mocap_every = round(emu.imu.rate_hz / emu.mocap.rate_hz)
        sub = emu.substeps
        dt_imu = 1.0 / emu.imu.rate_hz
        for _ in range(round(seconds * emu.imu.rate_hz)):
            for _ in range(sub):
                report = self.quad.step(emu.physics_dt_s)
                if report.touchdown_speed is not None:
                    self.touchdowns.append(report.touchdown_speed)
            self.t_ns += imu_period
            tick = self.t_ns // imu_period
            if tick % mocap_every == 0 and self.t_ns >= self.mocap_off_until:
                self.pending.append(MocapPose(self.t_ns, self.quad.p + self.rng.normal(
                    scale=emu.mocap.position_noise_std_m, size=3), self.quad.quaternion))
            while self.pending and self.pending[0].stamp_ns + self.latency_ns <= self.t_ns:
                self.est.add_pose(self.pending.pop(0))
            self.ba += self.rng.normal(scale=emu.imu.accel_bias_walk_mps2_sqrts * np.sqrt(dt_imu), size=3)
            self.bg += self.rng.normal(scale=emu.imu.gyro_bias_walk_radps_sqrts * np.sqrt(dt_imu), size=3)
            acc = (self.quad.imu_specific_force(dt_imu) + self.ba
                   + self.rng.normal(scale=emu.imu.accel_noise_std_mps2, size=3))
            gyro = self.quad.omega + self.bg + self.rng.normal(scale=emu.imu.gyro_noise_std_radps, size=3)
            self.est.add_imu(self.t_ns, acc, gyro)
            self.ctrl.on_imu(gyro - self.est.gyro_bias, self.quad.rotors)
            self.sup.on_flight_controller(self.quad.on_ground, self.quad.crashed, self.t_ns)
            sp, _ = self.sup.step(self.t_ns, self.view())
            if sp.motors is Motors.OFF:
                self.quad.command(np.zeros(4))
            elif sp.motors is Motors.IDLE:
                self.quad.command(np.full(4, self.cfg.safety.idle_command * self.omega_max))
            elif self.est.initialized:
                self.quad.command(self.ctrl.command(self.est.p, self.est.v, self.est.q, sp.p, sp.v, sp.a, sp.j,
                                                    sp.yaw, dt_imu, sp.position_feedback))
            self.log_t.append(self.t_ns * 1e-9)
            self.log_p.append(self.quad.p.copy())
            self.log_ref.append(sp.p.copy())
