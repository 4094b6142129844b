"""The companion side of the MAVLink 2 link to the flight controller (UDP, pymavlink's generated codec).

Incoming (FC -> onboard): ``HIGHRES_IMU`` (body FRD), ``ACTUATOR_OUTPUT_STATUS`` (rotor speeds rad/s in
``actuator[0:4]``), ``EXTENDED_SYS_STATE`` (landed state), ``HEARTBEAT`` (armed, emergency), ``STATUSTEXT``
(``CRASH ...``), ``COMMAND_ACK``. Outgoing: ``SET_ACTUATOR_CONTROL_TARGET`` (rotor speed setpoints as fractions
of omega_max), ``COMMAND_LONG`` arm/disarm (a kill is a forced disarm, param2 = 21196), ``HEARTBEAT``.

Frames are converted here and only here: FRD -> FLU with :func:`onboard.rotations.frd_to_flu`. IMU times are
the FC's clock (``time_usec``); they are mapped to this computer's monotonic clock by the smallest observed
``arrival - fc_time`` offset (a one-way clock sync that converges to the transport latency).
"""

from __future__ import annotations

import os
import socket
import struct
from collections import deque
from dataclasses import dataclass

import numpy as np

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import common as mavlink

from onboard.rotations import frd_to_flu

FORCE_DISARM_MAGIC = 21196
ATTITUDE_IGNORE = 128        # SET_ATTITUDE_TARGET type_mask: body rates and thrust only


@dataclass
class ImuSample:
    t_ns: int               # sample time on this computer's clock
    acc: np.ndarray         # specific force, m/s^2, body FLU
    gyro: np.ndarray        # rad/s, body FLU
    arrival_ns: int


class FlightControllerLink:
    """``max_accel_mps2`` / ``max_rate_radps``: the IMU's measurement range; a sample beyond it, or a non-finite
    one, or rotor speeds that are not finite or outside [0, ``max_rotor_radps``], are dropped and counted in
    ``rejected_values`` (a corrupt frame with a valid CRC must not reach the estimator or the controller)."""

    def __init__(self, local_port: int, fc_port: int, host: str = "127.0.0.1", offset_window: int = 500,
                 max_accel_mps2: float = 160.0, max_rate_radps: float = 35.0, max_rotor_radps: float = 1.0e4):
        self.mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=mavlink.MAV_COMP_ID_ONBOARD_COMPUTER)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.sock.bind((host, local_port))
        self.sock.setblocking(False)
        self.remote = (host, fc_port)
        self.rotors = np.zeros(4)
        self.on_ground = True
        self.armed = False
        self.crashed = False
        self.last_ack: tuple[int, int] | None = None
        self.imu_count = 0
        self.parse_errors = 0
        self.rejected_values = 0
        self.max_accel_mps2, self.max_rate_radps, self.max_rotor_radps = max_accel_mps2, max_rate_radps, max_rotor_radps
        self.heard_ns: int | None = None
        self._offsets: deque = deque(maxlen=offset_window)
        self._offset: int | None = None

    def fileno(self) -> int:
        return self.sock.fileno()

    def close(self) -> None:
        self.sock.close()

    def receive(self, now_ns: int) -> list[ImuSample]:
        """Read every waiting datagram; returns the IMU samples, updates rotors/landed/armed state."""
        out: list[ImuSample] = []
        while True:
            try:
                data = self.sock.recv(4096)
            except (BlockingIOError, InterruptedError):
                return out
            except ConnectionRefusedError:
                continue
            sample = self.handle_datagram(data, now_ns)
            if sample is not None:
                out.append(sample)

    def handle_datagram(self, data: bytes, now_ns: int) -> ImuSample | None:
        """One datagram from the flight controller (one MAVLink frame: both ends send one per datagram): its IMU
        sample, if it is one; other messages update the link's state; a bad frame or value is counted."""
        try:
            # decode the frame whole, CRC checked by pymavlink, without the byte-by-byte stream parser
            msg = self.mav.decode(bytearray(data))
        except (mavlink.MAVError, struct.error, IndexError, ValueError):
            self.parse_errors += 1
            return None
        self.heard_ns = now_ns
        kind = msg.get_type()
        if kind == "HIGHRES_IMU":
            return self._imu(msg, now_ns)
        if kind == "ACTUATOR_OUTPUT_STATUS":
            rotors = np.asarray(msg.actuator[:4], dtype=float)
            if np.isfinite(rotors).all() and (rotors >= 0).all() and (rotors <= self.max_rotor_radps).all():
                self.rotors = rotors
            else:
                self.rejected_values += 1
        elif kind == "EXTENDED_SYS_STATE":
            self.on_ground = msg.landed_state == mavlink.MAV_LANDED_STATE_ON_GROUND
        elif kind == "HEARTBEAT":
            self.armed = bool(msg.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
            self.crashed = self.crashed or msg.system_status == mavlink.MAV_STATE_EMERGENCY
        elif kind == "STATUSTEXT":
            text = msg.text if isinstance(msg.text, str) else bytes(msg.text).decode(errors="replace")
            if text.startswith("CRASH"):
                self.crashed = True
        elif kind == "COMMAND_ACK":
            self.last_ack = (msg.command, msg.result)
        return None

    def _imu(self, msg, now_ns: int) -> ImuSample | None:
        acc = np.array([msg.xacc, msg.yacc, msg.zacc], dtype=float)
        gyro = np.array([msg.xgyro, msg.ygyro, msg.zgyro], dtype=float)
        if not (np.isfinite(acc).all() and np.isfinite(gyro).all() and np.abs(acc).max() <= self.max_accel_mps2
                and np.abs(gyro).max() <= self.max_rate_radps):
            self.rejected_values += 1
            return None
        self.imu_count += 1
        fc_ns = int(msg.time_usec) * 1000
        offset = now_ns - fc_ns
        self._offsets.append(offset)
        if self._offset is None or offset < self._offset or self.imu_count % 100 == 0:
            self._offset = min(self._offsets)
        return ImuSample(fc_ns + self._offset, frd_to_flu(acc), frd_to_flu(gyro), now_ns)

    # ------------------------------------------------------------------------------------------ out
    def send_rotors(self, fractions: np.ndarray, now_ns: int) -> None:
        controls = [float(x) for x in np.clip(fractions, 0.0, 1.0)] + [0.0] * 4
        self._send(self.mav.set_actuator_control_target_encode(now_ns // 1000, 0, 1, 1, controls))

    def send_rates(self, rates_flu: np.ndarray, thrust_fraction: float, now_ns: int) -> None:
        """Collective thrust (fraction of the maximum) and body rates (rad/s, FLU): the flight controller's own
        rate loop flies them (used when its IMU no longer reaches us)."""
        r = np.asarray(rates_flu, dtype=float) * np.array([1.0, -1.0, -1.0])          # FLU -> FRD
        self._send(self.mav.set_attitude_target_encode(now_ns // 1_000_000 & 0xFFFFFFFF, 1, 1, ATTITUDE_IGNORE,
                                                       [1.0, 0.0, 0.0, 0.0], float(r[0]), float(r[1]), float(r[2]),
                                                       float(min(max(thrust_fraction, 0.0), 1.0))))

    def arm(self) -> None:
        self._send(self.mav.command_long_encode(1, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0))

    def disarm(self, force: bool = False) -> None:
        self._send(self.mav.command_long_encode(1, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0,
                                                FORCE_DISARM_MAGIC if force else 0, 0, 0, 0, 0, 0))

    def heartbeat(self) -> None:
        self._send(self.mav.heartbeat_encode(mavlink.MAV_TYPE_ONBOARD_CONTROLLER, mavlink.MAV_AUTOPILOT_INVALID,
                                             0, 0, mavlink.MAV_STATE_ACTIVE))

    def _send(self, msg) -> None:
        try:
            self.sock.sendto(msg.pack(self.mav), self.remote)
        except (ConnectionRefusedError, BlockingIOError):
            pass
