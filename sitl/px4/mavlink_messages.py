"""The SITL autopilot's MAVLink messages: the :class:`~sitl.px4.commander.Commander`'s state
encoded as PX4 v1.13 encodes it (:class:`MessageBuilder`), and the identifiers, versions and
parameters those messages carry.

Frames: the plant is in the controller's frames (world north-west-up, body FLU); every message
is converted with :mod:`companion.core.frames`.  Pure: no sockets, no clocks; time is the
Commander's simulated time since boot.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from companion.core.frames import (
    ctrl_euler_to_ned,
    ctrl_quat_to_ned,
    ctrl_to_ned,
    flu_to_frd,
    ned_to_ctrl,
)
from companion.mavlink.env import mavlink as ml  # first: MAVLink 2 before pymavlink loads
from sitl.plant.dynamics import quat_from_euler, rotate
from sitl.plant.vehicle import VehicleParams
from sitl.px4.commander import AutopilotConfig, Commander, pwm_us

PX4_VERSION = (1, 13, 3)
FIRMWARE_VERSION_TYPE_OFFICIAL = 255
PX4_SW_VERSION = (
    PX4_VERSION[0] << 24
    | PX4_VERSION[1] << 16
    | PX4_VERSION[2] << 8
    | FIRMWARE_VERSION_TYPE_OFFICIAL
)
"""flight_sw_version of AUTOPILOT_VERSION: 0x010D03FF for v1.13.3 (official release)."""

MAV_PROTOCOL_CAPABILITY_SET_ACTUATOR_TARGET = 1024
"""Bit 10, renamed RESERVED3 in current MAVLink (the message is deprecated), set by PX4 v1.13."""

CAPABILITIES = (
    ml.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
    | ml.MAV_PROTOCOL_CAPABILITY_MISSION_INT
    | ml.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
    | ml.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
    | ml.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET
    | ml.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
    | MAV_PROTOCOL_CAPABILITY_SET_ACTUATOR_TARGET
    | ml.MAV_PROTOCOL_CAPABILITY_FLIGHT_TERMINATION
    | ml.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    | ml.MAV_PROTOCOL_CAPABILITY_MISSION_FENCE
    | ml.MAV_PROTOCOL_CAPABILITY_MISSION_RALLY
)
"""AUTOPILOT_VERSION.capabilities as PX4 v1.13 reports them (without FTP, not simulated)."""

# Message ids the autopilot can stream or send on request.
HEARTBEAT = ml.MAVLINK_MSG_ID_HEARTBEAT
SYS_STATUS = ml.MAVLINK_MSG_ID_SYS_STATUS
ATTITUDE = ml.MAVLINK_MSG_ID_ATTITUDE
ATTITUDE_QUATERNION = ml.MAVLINK_MSG_ID_ATTITUDE_QUATERNION
LOCAL_POSITION_NED = ml.MAVLINK_MSG_ID_LOCAL_POSITION_NED
HIGHRES_IMU = ml.MAVLINK_MSG_ID_HIGHRES_IMU
HOME_POSITION = ml.MAVLINK_MSG_ID_HOME_POSITION
EXTENDED_SYS_STATE = ml.MAVLINK_MSG_ID_EXTENDED_SYS_STATE
AUTOPILOT_VERSION = ml.MAVLINK_MSG_ID_AUTOPILOT_VERSION
SERVO_OUTPUT_RAW = ml.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW
ACTUATOR_OUTPUT_STATUS = ml.MAVLINK_MSG_ID_ACTUATOR_OUTPUT_STATUS
BATTERY_STATUS = ml.MAVLINK_MSG_ID_BATTERY_STATUS

#: PX4's battery_status.warning -> MAVLink charge_state, as PX4's BATTERY_STATUS stream maps it
CHARGE_STATES = (
    ml.MAV_BATTERY_CHARGE_STATE_OK,
    ml.MAV_BATTERY_CHARGE_STATE_LOW,
    ml.MAV_BATTERY_CHARGE_STATE_CRITICAL,
    ml.MAV_BATTERY_CHARGE_STATE_EMERGENCY,
    ml.MAV_BATTERY_CHARGE_STATE_FAILED,
)


def encode_custom_mode(main: int, sub: int = 0) -> int:
    """PX4's HEARTBEAT custom_mode: main mode in byte 2, sub mode in byte 3."""
    return (int(main) & 0xFF) << 16 | (int(sub) & 0xFF) << 24


def decode_custom_mode(custom_mode: int) -> tuple[int, int]:
    """(main, sub) from a HEARTBEAT / SET_MODE custom_mode."""
    return (int(custom_mode) >> 16) & 0xFF, (int(custom_mode) >> 24) & 0xFF


def mav_type_for(n_rotors: int) -> int:
    """HEARTBEAT type from the rotor count (PX4: from the airframe)."""
    return {
        4: ml.MAV_TYPE_QUADROTOR,
        6: ml.MAV_TYPE_HEXAROTOR,
        8: ml.MAV_TYPE_OCTOROTOR,
        3: ml.MAV_TYPE_TRICOPTER,
    }.get(n_rotors, ml.MAV_TYPE_GENERIC)


def geometry_params(vehicle: VehicleParams) -> dict[str, tuple[float, int]]:
    """PX4's control allocation parameters of ``vehicle``: name -> (value, MAV_PARAM_TYPE).

    ``CA_ROTORn_PX`` / ``_PY``: rotor n's hub from the true CM in body FRD (PY = -y of the
    plant's FLU), m; ``CA_ROTORn_KM``: b / k of the rotor (m), positive for a CCW rotor
    (``src/modules/control_allocator/module.yaml`` in PX4-Autopilot); ``CA_ROTOR_COUNT`` and
    ``SYS_CTRL_ALLOC`` (1: control allocation, PX4 v1.13) are INT32, the rest REAL32."""
    out = {
        "SYS_CTRL_ALLOC": (1.0, ml.MAV_PARAM_TYPE_INT32),
        "CA_ROTOR_COUNT": (float(vehicle.n_rotors), ml.MAV_PARAM_TYPE_INT32),
    }
    for i, (r, spin, k, b) in enumerate(
        zip(vehicle.positions_from_cm(), vehicle.spins, vehicle.k, vehicle.b, strict=True)
    ):
        km = b / k if spin == "ccw" else -b / k
        for name, value in (("PX", r[0]), ("PY", -r[1]), ("KM", km)):
            out[f"CA_ROTOR{i}_{name}"] = (float(value), ml.MAV_PARAM_TYPE_REAL32)
    return out


def bytewise(value: float, param_type: int) -> float:
    """PARAM_VALUE's float field for ``value`` of ``param_type`` as PX4 fills it: an INT32's
    bytes reinterpreted as a float (MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE)."""
    if param_type != ml.MAV_PARAM_TYPE_INT32:
        return value
    return struct.unpack("<f", struct.pack("<i", int(value)))[0]


class MessageBuilder:
    """The messages that describe ``commander``'s state now; ``param_types``: the
    MAV_PARAM_TYPE of each parameter that is not REAL32."""

    def __init__(
        self,
        commander: Commander,
        vehicle: VehicleParams,
        config: AutopilotConfig,
        param_types: dict[str, int],
    ) -> None:
        self.commander = commander
        self.vehicle = vehicle
        self.config = config
        self.param_types = param_types
        self._noise = np.random.default_rng([config.seed, 7])

    @property
    def custom_mode(self) -> int:
        return encode_custom_mode(self.commander.main_mode, self.commander.sub_mode)

    def time_boot_ms(self) -> int:
        return round(self.commander.t * 1000.0)

    def time_usec(self) -> int:
        return round(self.commander.t * 1e6)

    def build(self, msg_id: int) -> Any:
        """The message ``msg_id`` describing the current state."""
        return self._BUILDERS[msg_id](self)

    def heartbeat(self) -> Any:
        base = ml.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        if self.commander.armed:
            base |= ml.MAV_MODE_FLAG_SAFETY_ARMED
        if self.commander.failsafe:
            status = ml.MAV_STATE_CRITICAL
        else:
            status = ml.MAV_STATE_ACTIVE if self.commander.armed else ml.MAV_STATE_STANDBY
        return ml.MAVLink_heartbeat_message(
            mav_type_for(self.vehicle.n_rotors), ml.MAV_AUTOPILOT_PX4, base, self.custom_mode,
            status, 3,
        )  # fmt: skip

    def attitude(self) -> Any:
        a = self.commander.attitude
        roll, pitch, yaw = ctrl_euler_to_ned(a.phi, a.theta, a.psi)
        p, q, r = flu_to_frd((a.p, a.q, a.r))
        return ml.MAVLink_attitude_message(self.time_boot_ms(), roll, pitch, yaw, p, q, r)

    def _attitude_quaternion_msg(self) -> Any:
        a = self.commander.attitude
        qw, qx, qy, qz = ctrl_quat_to_ned(quat_from_euler(a.phi, a.theta, a.psi))
        p, q, r = flu_to_frd((a.p, a.q, a.r))
        return ml.MAVLink_attitude_quaternion_message(self.time_boot_ms(), qw, qx, qy, qz, p, q, r)

    def _local_position_msg(self) -> Any:
        n = self._noise.standard_normal(6)
        sp, sv = self.config.position_noise, self.config.velocity_noise
        pos = self.commander.plant.frame_position()
        vel = self.commander.plant.velocity
        x, y, z = ctrl_to_ned(tuple(pos[i] + sp * n[i] for i in range(3)))  # type: ignore[arg-type]
        vx, vy, vz = ctrl_to_ned(tuple(vel[i] + sv * n[3 + i] for i in range(3)))  # type: ignore[arg-type]
        return ml.MAVLink_local_position_ned_message(self.time_boot_ms(), x, y, z, vx, vy, vz)

    def _body(self, v: Sequence[float]) -> tuple[float, float, float]:
        """A world (north, west, up) vector in body FRD."""
        w, x, y, z = self.commander.plant.quaternion
        return flu_to_frd(rotate((w, -x, -y, -z), v))

    def _highres_imu_msg(self) -> Any:
        a = self.commander.attitude
        ax, ay, az = self._body(self.commander.specific_force)
        gx, gy, gz = flu_to_frd((a.p, a.q, a.r))
        mx, my, mz = self._body(ned_to_ctrl((0.21, 0.01, 0.43)))
        alt = self.config.home[2] + self.commander.plant.frame_position()[2]
        pressure = 1013.25 * (1.0 - 2.25577e-5 * alt) ** 5.25588
        return ml.MAVLink_highres_imu_message(
            self.time_usec(), ax, ay, az, gx, gy, gz, mx, my, mz, pressure, 0.0, alt, 35.0, 0x1FFF
        )

    def _sys_status_msg(self) -> Any:
        sensors = (
            ml.MAV_SYS_STATUS_SENSOR_3D_GYRO
            | ml.MAV_SYS_STATUS_SENSOR_3D_ACCEL
            | ml.MAV_SYS_STATUS_SENSOR_3D_MAG
            | ml.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
            | ml.MAV_SYS_STATUS_SENSOR_VISION_POSITION
            | ml.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
            | ml.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
            | ml.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
            | ml.MAV_SYS_STATUS_AHRS
            | ml.MAV_SYS_STATUS_PREARM_CHECK
            | ml.MAV_SYS_STATUS_SENSOR_BATTERY
        )
        health = (
            sensors
            if not self.commander.plant.crashed
            else sensors & ~ml.MAV_SYS_STATUS_PREARM_CHECK
        )
        remaining, _, volts = self.commander.battery()
        return ml.MAVLink_sys_status_message(
            sensors,
            sensors,
            health,
            250,
            round(volts * 1000),
            500 if self.commander.armed else 50,
            math.ceil(remaining * 100),
            0,
            0,
            0,
            0,
            0,
            0,
        )

    def _battery_status_msg(self) -> Any:
        remaining, warning, volts = self.commander.battery()
        cell_mv = round(volts / 4 * 1000)
        return ml.MAVLink_battery_status_message(
            0, ml.MAV_BATTERY_FUNCTION_ALL, ml.MAV_BATTERY_TYPE_LIPO, 2500,
            [cell_mv] * 4 + [0xFFFF] * 6, 500 if self.commander.armed else 50, -1, -1,
            math.ceil(remaining * 100), 0, CHARGE_STATES[warning],
        )  # fmt: skip

    def _extended_sys_state_msg(self) -> Any:
        if self.commander.plant.on_ground:
            landed = ml.MAV_LANDED_STATE_ON_GROUND
        elif self.commander.landing:
            landed = ml.MAV_LANDED_STATE_LANDING
        else:
            landed = ml.MAV_LANDED_STATE_IN_AIR
        return ml.MAVLink_extended_sys_state_message(ml.MAV_VTOL_STATE_UNDEFINED, landed)

    def _home_position_msg(self) -> Any:
        lat, lon, alt = self.config.home
        return ml.MAVLink_home_position_message(
            round(lat * 1e7), round(lon * 1e7), round(alt * 1000), 0.0, 0.0, 0.0,
            (1.0, 0.0, 0.0, 0.0), 0.0, 0.0, 0.0, self.time_usec(),
        )  # fmt: skip

    def _autopilot_version_msg(self) -> Any:
        uid = 0x5349544C00000000 | self.config.system_id  # "SITL"
        return ml.MAVLink_autopilot_version_message(
            CAPABILITIES, PX4_SW_VERSION, PX4_SW_VERSION, 0x050200FF, 0x00110000,
            list(b"0e0c2f5a"), [0] * 8, list(b"c5d9ba0e"), 0x26AC, 0x0011, uid, [0] * 18,
        )  # fmt: skip

    def mocap(self, pos: Any) -> Any:
        x, y, z = ctrl_to_ned((pos.x, pos.y, pos.z))
        usec = round(pos.t * 1e6)
        if self.config.mocap_message == "vision_position_estimate":
            roll, pitch, yaw = ctrl_euler_to_ned(*self.commander.plant.euler())
            return ml.MAVLink_vision_position_estimate_message(usec, x, y, z, roll, pitch, yaw)
        q = ctrl_quat_to_ned(self.commander.plant.quaternion)
        return ml.MAVLink_att_pos_mocap_message(usec, list(q), x, y, z)

    def param_value(self, name: str) -> Any:
        names = list(self.commander.params)
        ty = self.param_types.get(name, ml.MAV_PARAM_TYPE_REAL32)
        return ml.MAVLink_param_value_message(
            name.encode("ascii"), bytewise(self.commander.params[name], ty), ty, len(names),
            names.index(name),
        )  # fmt: skip

    def _outputs_us(self) -> list[float]:
        """The PWM of each motor output the last chunk applied (disarmed: :data:`PWM_MIN`)."""
        return [pwm_us(c) for c in self.commander.applied]

    def _servo_output_raw_msg(self) -> Any:
        us = [round(x) for x in self._outputs_us()][:16]
        us += [0] * (16 - len(us))  # 0: an unused output
        return ml.MAVLink_servo_output_raw_message(self.time_usec() & 0xFFFFFFFF, 0, *us)

    def _actuator_output_status_msg(self) -> Any:
        us = self._outputs_us()[:32]
        return ml.MAVLink_actuator_output_status_message(
            self.time_usec(), len(us), us + [0.0] * (32 - len(us))
        )

    _BUILDERS: dict[int, Callable[[MessageBuilder], Any]] = {
        HEARTBEAT: heartbeat,
        SYS_STATUS: _sys_status_msg,
        EXTENDED_SYS_STATE: _extended_sys_state_msg,
        BATTERY_STATUS: _battery_status_msg,
        HOME_POSITION: _home_position_msg,
        ATTITUDE: attitude,
        ATTITUDE_QUATERNION: _attitude_quaternion_msg,
        HIGHRES_IMU: _highres_imu_msg,
        LOCAL_POSITION_NED: _local_position_msg,
        AUTOPILOT_VERSION: _autopilot_version_msg,
        SERVO_OUTPUT_RAW: _servo_output_raw_msg,
        ACTUATOR_OUTPUT_STATUS: _actuator_output_status_msg,
    }
