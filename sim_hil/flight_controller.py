"""Emulated flight controller of one drone: MAVLink 2 over UDP (pymavlink), IMU, rotor feedback, watchdog.

It binds ``127.0.0.1:fc_port`` and talks to the companion computer (``onboard``) at ``companion_port``:

* streams ``HIGHRES_IMU`` (body FRD, m/s^2 and rad/s, white noise plus a bias random walk) and
  ``ACTUATOR_OUTPUT_STATUS`` (``actuator[0:4]``: the rotor speeds in rad/s) at the IMU rate, ``HEARTBEAT``
  (armed flag, ``MAV_STATE_EMERGENCY`` after a crash) and ``EXTENDED_SYS_STATE`` (landed state);
* accepts ``COMMAND_LONG`` ``MAV_CMD_COMPONENT_ARM_DISARM`` (param2 = 21196 forces a disarm: a kill),
  ``SET_ACTUATOR_CONTROL_TARGET`` (``controls[0:4]`` in [0, 1]: rotor speed setpoints as a fraction of
  omega_max) and ``SET_ATTITUDE_TARGET`` with the attitude ignored (body rates FRD rad/s, thrust in [0, 1] of
  the maximum collective thrust), which it flies with its own rate loop;
* cuts the motors (and disarms) when armed and no command came for ``command_timeout_s``.

Frames: the emulator's truth is ENU/FLU; the conversion to FRD here is the emulator's own (``_flu_frd``).
"""

from __future__ import annotations

import math
import os
import socket
import struct
import time
from collections.abc import Callable

import numpy as np

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import common as mavlink

from onboard.protocol import MAX_RATE_RADPS, SimEventKind
from onboard.settings import VehicleModel
from sim_hil.hil_config import FlightControllerSettings, ImuSettings
from sim_hil.quadrotor import Quadrotor, cross

FORCE_DISARM_MAGIC = 21196
_FLU_FRD = np.array([1.0, -1.0, -1.0])
ATTITUDE_IGNORE = 128        # SET_ATTITUDE_TARGET type_mask bit: ignore the attitude quaternion


class FlightControllerEmulator:
    """MAVLink side of one emulated drone. Call :meth:`receive` when its socket is readable, :meth:`tick`
    once per IMU period after the physics has advanced, with the monotonic time in ns."""

    def __init__(self, name: str, quad: Quadrotor, vehicle: VehicleModel, fc: FlightControllerSettings,
                 imu: ImuSettings, fc_port: int, companion_port: int, rng: np.random.Generator,
                 on_event: Callable[[str, SimEventKind, float, str, int], None]):
        self.name = name
        self.quad = quad
        self.vehicle = vehicle
        self.fc = fc
        self.imu = imu
        self.rng = rng
        self.on_event = on_event
        self.mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.sock.bind(("127.0.0.1", fc_port))
        self.sock.setblocking(False)
        self.remote = ("127.0.0.1", companion_port)
        self.armed = False
        self.last_command_ns: int | None = None
        self.rate_setpoint: tuple[np.ndarray, float] | None = None   # (rates FLU, thrust fraction)
        self.accel_bias = rng.normal(scale=imu.accel_bias_init_std_mps2, size=3)
        self.gyro_bias = rng.normal(scale=imu.gyro_bias_init_std_radps, size=3)
        self._imu_dt = 1.0 / imu.rate_hz
        self._next_heartbeat = 0
        self._next_landed = 0
        self._landed_sent: int | None = None
        self.commands_received = 0
        self.rejected_commands = 0      # non-finite or out-of-range commands, refused
        self.downlink_lost_until_ns = 0  # fault injection: FC -> companion datagrams dropped until then
        self.uplink_lost_until_ns = 0    # companion -> FC datagrams dropped until then
        self.parse_errors = 0
        self._alloc_inv = np.linalg.inv(vehicle.allocation)
        self._max_collective = 4 * vehicle.thrust_coeff * vehicle.omega_max_radps**2

    def fileno(self) -> int:
        return self.sock.fileno()

    def close(self) -> None:
        self.sock.close()

    # ------------------------------------------------------------------------------------ MAVLink in
    def receive(self, now_ns: int) -> None:
        while True:
            try:
                data = self.sock.recv(4096)
            except (BlockingIOError, InterruptedError):
                return
            except ConnectionRefusedError:
                continue
            if now_ns < self.uplink_lost_until_ns:
                continue
            self.handle_datagram(data, now_ns)

    def handle_datagram(self, data: bytes, now_ns: int) -> None:
        """One datagram from the companion (one MAVLink frame: both ends send one per datagram)."""
        try:
            # decode the frame whole, CRC checked by pymavlink, without the byte-by-byte stream parser
            msg = self.mav.decode(bytearray(data))
        except (mavlink.MAVError, struct.error, IndexError, ValueError):
            self.parse_errors += 1
            return
        self._handle(msg, now_ns)

    def _handle(self, msg, now_ns: int) -> None:
        kind = msg.get_type()
        if kind == "COMMAND_LONG" and msg.command == mavlink.MAV_CMD_COMPONENT_ARM_DISARM:
            if not (math.isfinite(msg.param1) and math.isfinite(msg.param2)):
                self.rejected_commands += 1
                self._send(self.mav.command_ack_encode(msg.command, mavlink.MAV_RESULT_DENIED))
                return
            self._arm_disarm(msg, now_ns)
        elif kind == "SET_ACTUATOR_CONTROL_TARGET":
            self.commands_received += 1
            if not np.isfinite(np.asarray(msg.controls[:4], dtype=float)).all():
                self.rejected_commands += 1      # a corrupt setpoint is not a command (the watchdog still runs)
                return
            if not self.armed:
                return
            self.last_command_ns = now_ns
            self.rate_setpoint = None
            controls = np.clip(np.asarray(msg.controls[:4], dtype=float), 0.0, 1.0)
            was_spinning = bool(np.any(self.quad.rotor_cmd > 0))
            self.quad.command(controls * self.vehicle.omega_max_radps)
            if was_spinning and not np.any(controls > 0):
                self.on_event(self.name, SimEventKind.MOTORS_OFF, 0.0, "rotor setpoints zero", now_ns)
        elif kind == "SET_ATTITUDE_TARGET":
            self.commands_received += 1
            rates = [msg.body_roll_rate, msg.body_pitch_rate, msg.body_yaw_rate]
            if not (np.isfinite([*rates, msg.thrust]).all() and np.abs(rates).max() <= MAX_RATE_RADPS):
                self.rejected_commands += 1
                return
            if not self.armed or not msg.type_mask & ATTITUDE_IGNORE:
                return
            self.last_command_ns = now_ns
            rates = np.array([msg.body_roll_rate, msg.body_pitch_rate, msg.body_yaw_rate]) * _FLU_FRD
            self.rate_setpoint = (rates, float(np.clip(msg.thrust, 0.0, 1.0)))

    def _arm_disarm(self, msg, now_ns: int) -> None:
        arm = msg.param1 > 0.5
        result = mavlink.MAV_RESULT_ACCEPTED
        if arm:
            if self.quad.crashed:
                result = mavlink.MAV_RESULT_DENIED
            elif not self.armed:
                self.armed = True
                self.last_command_ns = now_ns
                self.quad.command(np.full(4, self.vehicle.omega_min_radps))
                self.on_event(self.name, SimEventKind.ARMED, 0.0, "armed", now_ns)
        else:
            forced = round(msg.param2) == FORCE_DISARM_MAGIC
            if not self.quad.on_ground and not forced:
                result = mavlink.MAV_RESULT_DENIED   # only a forced disarm (kill) stops the rotors in the air
            elif self.armed or forced:
                self._disarm()
                self.on_event(self.name, SimEventKind.DISARMED, 1.0 if forced else 0.0,
                              "killed" if forced else "disarmed", now_ns)
        self._send(self.mav.command_ack_encode(msg.command, result))

    def _disarm(self) -> None:
        self.armed = False
        self.rate_setpoint = None
        self.quad.command(np.zeros(4))

    # ------------------------------------------------------------------------------------ periodic
    def tick(self, sim_ns: int, now_ns: int) -> None:
        """Once per IMU period, for the sample time ``sim_ns``: watchdog, rate loop, sensor messages."""
        if self.armed and self.last_command_ns is not None:
            silent = (now_ns - self.last_command_ns) * 1e-9
            if silent > self.fc.command_timeout_s:
                self._disarm()
                self.on_event(self.name, SimEventKind.WATCHDOG_CUT, silent,
                              f"no command for {silent:.3f} s (timeout {self.fc.command_timeout_s} s): motors cut",
                              now_ns)
        if self.armed and self.rate_setpoint is not None:
            self._rate_loop(*self.rate_setpoint)
        self._send_sensors(sim_ns)
        if sim_ns >= self._next_heartbeat:
            self._next_heartbeat = sim_ns + int(1e9 / self.fc.heartbeat_rate_hz)
            base = mavlink.MAV_MODE_FLAG_SAFETY_ARMED if self.armed else 0
            status = (mavlink.MAV_STATE_EMERGENCY if self.quad.crashed else
                      mavlink.MAV_STATE_ACTIVE if self.armed else mavlink.MAV_STATE_STANDBY)
            self._send(self.mav.heartbeat_encode(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_GENERIC,
                                                 base | mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 0, status))
        landed = mavlink.MAV_LANDED_STATE_ON_GROUND if self.quad.on_ground else mavlink.MAV_LANDED_STATE_IN_AIR
        if sim_ns >= self._next_landed or landed != self._landed_sent:
            self._next_landed = sim_ns + int(1e9 / self.fc.landed_state_rate_hz)
            self._landed_sent = landed
            self._send(self.mav.extended_sys_state_encode(mavlink.MAV_VTOL_STATE_UNDEFINED, landed))

    def report_crash(self, speed: float) -> None:
        self._disarm()
        text = f"CRASH {speed:.2f} m/s"[:50].encode()
        self._send(self.mav.statustext_encode(mavlink.MAV_SEVERITY_EMERGENCY, text))

    def _rate_loop(self, rates: np.ndarray, thrust_fraction: float) -> None:
        """Collective thrust and body-rate mode: a P loop on the body rates, then the rotor allocation."""
        inertia = np.asarray(self.vehicle.inertia_kgm2)
        omega = self.quad.omega
        torque = inertia * np.asarray(self.fc.rate_gain) * (rates - omega) + cross(omega, inertia * omega)
        wrench = np.r_[thrust_fraction * self._max_collective, torque]
        f = np.clip(self._alloc_inv @ wrench, 0.0, None)
        self.quad.command(np.sqrt(f / self.vehicle.thrust_coeff))

    def _send_sensors(self, sim_ns: int) -> None:
        usec = sim_ns // 1000
        dt = self._imu_dt
        self.accel_bias += self.rng.normal(scale=self.imu.accel_bias_walk_mps2_sqrts * math.sqrt(dt), size=3)
        self.gyro_bias += self.rng.normal(scale=self.imu.gyro_bias_walk_radps_sqrts * math.sqrt(dt), size=3)
        acc = self.quad.imu_specific_force(dt) + self.accel_bias + self.rng.normal(scale=self.imu.accel_noise_std_mps2,
                                                                           size=3)
        gyro = self.quad.omega + self.gyro_bias + self.rng.normal(scale=self.imu.gyro_noise_std_radps, size=3)
        acc, gyro = acc * _FLU_FRD, gyro * _FLU_FRD
        rotors = [float(x) for x in self.quad.rotors] + [0.0] * 28
        self._send(self.mav.actuator_output_status_encode(usec, 4, rotors))
        self._send(self.mav.highres_imu_encode(usec, acc[0], acc[1], acc[2], gyro[0], gyro[1], gyro[2],
                                               0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0b111111))

    def _send(self, msg) -> None:
        if self.downlink_lost_until_ns and time.monotonic_ns() < self.downlink_lost_until_ns:
            return
        try:
            self.sock.sendto(msg.pack(self.mav), self.remote)
        except (ConnectionRefusedError, BlockingIOError):
            pass  # nobody listening yet, or the socket buffer is full: UDP drops, as on a real link
