"""The MAVLink face of the SITL's PX4 v1.13-like autopilot: decoding, encoding, streams.

The behaviour (arming, modes, offboard supervision and failsafe, land detection, parameters,
PX4's own flight control) is :class:`sitl.px4.commander.Commander`'s; :class:`Autopilot` wraps
one and speaks MAVLink for it, like PX4 v1.13 on a Pixhawk with motion capture fused by EKF2
(docs/mavlink.md).  No sockets, no clocks:

* :meth:`Autopilot.handle` takes one received pymavlink message and the name of the link it came
  on, and returns the replies (COMMAND_ACK for every COMMAND_LONG / COMMAND_INT addressed to
  us, AUTOPILOT_VERSION, PARAM_VALUE, ...);
* :meth:`Autopilot.advance_to` integrates the physics up to a simulated time and returns what
  became due in that interval, ordered as the lockstep protocol requires: mocap datagrams first,
  then the periodic messages (HEARTBEAT, SYS_STATUS, ..., SERVO_OUTPUT_RAW,
  ACTUATOR_OUTPUT_STATUS, STATUSTEXT), the ATTITUDE messages last.

Every outgoing message is an :class:`Outgoing`: a pymavlink message object and its destination
(one link, every MAVLink link, or the mocap emitter).  The caller (``sitl.server``) owns the
clocks and the sockets.  Time is simulated time in seconds since boot, an integer count of
physics steps, so it never drifts.

MAVLink as PX4 v1.13 speaks it: HEARTBEAT with MAV_AUTOPILOT_PX4, base_mode
CUSTOM_MODE_ENABLED (+ SAFETY_ARMED), custom_mode = main << 16 | sub << 24, system_status
STANDBY / ACTIVE / CRITICAL (failsafe); MAV_CMD_COMPONENT_ARM_DISARM (param2 21196 forces);
modes with MAV_CMD_DO_SET_MODE or SET_MODE; MAV_CMD_NAV_LAND; MAV_CMD_INJECT_FAILURE for
motors (:meth:`~sitl.px4.commander.Commander.inject_failure`); SET_ACTUATOR_CONTROL_TARGET group
0 is both the offboard proof of life and the setpoint (motor i gets controls[i], pass-through
mixer; a setpoint with a NaN is counted and dropped).  Per-link message rates
(MAV_CMD_SET_MESSAGE_INTERVAL) with PX4's onboard or normal link defaults.  PARAM_SET is
range-checked (:data:`sitl.px4.commander.PARAM_LIMITS`); a refused value is answered with
PARAM_VALUE of the unchanged value (the MAVLink parameter protocol's answer to a write that did
not take) and a STATUSTEXT.  The vehicle's rotor layout is there too, as PX4's control
allocation parameters (:func:`geometry_params`: ``SYS_CTRL_ALLOC`` 1, ``CA_ROTOR_COUNT``,
``CA_ROTORn_PX/PY/KM``), read-only; integer parameters are sent as PX4 sends them, bytewise
(the int32's bytes in PARAM_VALUE's float field).  The motor outputs the autopilot applies --
the companion's in OFFBOARD, its own in the other modes -- are streamed as ACTUATOR_OUTPUT_STATUS
and SERVO_OUTPUT_RAW, both in PWM us (:func:`pwm_us`) as PX4's ``actuator_outputs`` of PWM
outputs.

The messages themselves -- the Commander's state encoded as PX4 encodes it, in PX4's frames --
are built by :class:`sitl.px4.mavlink_messages.MessageBuilder`.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any

from companion.core.errors import ConfigError
from companion.mavlink.env import mavlink as ml  # first: MAVLink 2 before pymavlink loads
from sitl.plant.dynamics import Multirotor
from sitl.plant.sensors import Sensors
from sitl.plant.vehicle import VehicleParams
from sitl.px4.commander import (
    FORCE_MAGIC,
    PARAM_LIMITS,
    PWM_MAX,
    PWM_MIN,
    AutopilotConfig,
    AutoSubMode,
    Commander,
    MainMode,
    command_from_pwm,
    param_refusal,
    pwm_us,
    scaled_sensors,
)
from sitl.px4.mavlink_messages import (
    ACTUATOR_OUTPUT_STATUS,
    ATTITUDE,
    ATTITUDE_QUATERNION,
    AUTOPILOT_VERSION,
    BATTERY_STATUS,
    CAPABILITIES,
    EXTENDED_SYS_STATE,
    HEARTBEAT,
    HIGHRES_IMU,
    HOME_POSITION,
    LOCAL_POSITION_NED,
    MAV_PROTOCOL_CAPABILITY_SET_ACTUATOR_TARGET,
    PX4_SW_VERSION,
    SERVO_OUTPUT_RAW,
    SYS_STATUS,
    MessageBuilder,
    bytewise,
    decode_custom_mode,
    encode_custom_mode,
    geometry_params,
    mav_type_for,
)

ALL_LINKS: None = None
"""Outgoing.link for a message every MAVLink link gets (HEARTBEAT, STATUSTEXT, ...)."""
MOCAP = "mocap"
"""Outgoing.link for a mocap datagram (sent by the mocap emitter as sysid 255 / compid 197)."""

LINK_PROFILES: dict[str, dict[int, float]] = {
    # PX4 v1.13 MAV_x_MODE "Onboard" (TELEM2 / the offboard UDP link), Hz; the two motor-output
    # messages at this SITL's rates (MAV_CMD_SET_MESSAGE_INTERVAL changes them, up to one per
    # physics chunk).
    "onboard": {
        HEARTBEAT: 1.0,
        SYS_STATUS: 5.0,
        EXTENDED_SYS_STATE: 5.0,
        BATTERY_STATUS: 0.5,
        HOME_POSITION: 0.5,
        ATTITUDE: 100.0,
        ATTITUDE_QUATERNION: 50.0,
        HIGHRES_IMU: 50.0,
        LOCAL_POSITION_NED: 30.0,
        SERVO_OUTPUT_RAW: 10.0,
        ACTUATOR_OUTPUT_STATUS: 10.0,
    },
    # "Normal" (a ground station), Hz.
    "normal": {
        HEARTBEAT: 1.0,
        SYS_STATUS: 1.0,
        EXTENDED_SYS_STATE: 1.0,
        BATTERY_STATUS: 0.5,
        HOME_POSITION: 0.5,
        ATTITUDE: 20.0,
        ATTITUDE_QUATERNION: 10.0,
        HIGHRES_IMU: 0.0,
        LOCAL_POSITION_NED: 30.0,
        SERVO_OUTPUT_RAW: 1.0,
        ACTUATOR_OUTPUT_STATUS: 0.0,
    },
}


def is_lockstep_tick(msg: Any, system_id: int = 1) -> bool:
    """True for a SET_ACTUATOR_CONTROL_TARGET group 0 addressed to us (or broadcast)."""
    return (
        msg.get_msgId() == ml.MAVLINK_MSG_ID_SET_ACTUATOR_CONTROL_TARGET
        and msg.group_mlx == 0
        and msg.target_system in (0, system_id)
    )


@dataclass(frozen=True)
class Outgoing:
    """A message to send: ``link`` is a link name, :data:`ALL_LINKS` or :data:`MOCAP`."""

    msg: Any
    link: str | None = ALL_LINKS


@dataclass
class Counters:
    """What the autopilot accepted and rejected (for logs, tests and the status line)."""

    setpoints: int = 0
    setpoints_applied: int = 0
    setpoints_nan: int = 0
    setpoints_other_group: int = 0
    other_target: int = 0
    commands: int = 0
    commands_unsupported: int = 0
    params_refused: int = 0


@dataclass
class _Link:
    name: str
    profile: str
    interval: dict[int, float] = field(default_factory=dict)  # s; 0 = off
    next_due: dict[int, float] = field(default_factory=dict)


class Autopilot:
    """The simulated PX4 autopilot's MAVLink face over :class:`Commander`; see the module
    docstring."""

    def __init__(
        self,
        vehicle: VehicleParams,
        config: AutopilotConfig | None = None,
        configured: VehicleParams | None = None,
    ) -> None:
        """``configured``: the vehicle PX4's ``CA_ROTOR*`` parameters describe, when it is not
        the one flown (a vehicle wired otherwise than its autopilot is configured)."""
        self.core = Commander(vehicle, config)
        self.config = self.core.config
        self.vehicle = vehicle
        geometry = geometry_params(configured or vehicle)
        self.core.params.update({name: v for name, (v, _) in geometry.items()})
        #: MAV_PARAM_TYPE of each parameter that is not REAL32
        self.param_types = {name: ty for name, (_, ty) in geometry.items()}
        self.messages = MessageBuilder(self.core, vehicle, self.config, self.param_types)
        self.counters = Counters()
        self.links: dict[str, _Link] = {}
        self._collected_at = -1

    # ---------------------------------------------------------------------------------------
    # state (the Commander's)

    @property
    def plant(self) -> Multirotor:
        return self.core.plant

    @property
    def sensors(self) -> Sensors:
        return self.core.sensors

    @property
    def params(self) -> dict[str, float]:
        return self.core.params

    @property
    def armed(self) -> bool:
        return self.core.armed

    @property
    def main_mode(self) -> int:
        return self.core.main_mode

    @property
    def sub_mode(self) -> int:
        return self.core.sub_mode

    @property
    def failsafe(self) -> bool:
        return self.core.failsafe

    @property
    def flights_completed(self) -> int:
        return self.core.flights_completed

    @property
    def t(self) -> float:
        """Simulated time since boot, s."""
        return self.core.t

    @property
    def steps(self) -> int:
        """Simulated time in physics steps."""
        return self.core.steps

    @property
    def custom_mode(self) -> int:
        return self.messages.custom_mode

    @property
    def offboard(self) -> bool:
        return self.core.offboard

    @property
    def landed(self) -> bool:
        return self.plant.on_ground

    def motor_commands(self) -> tuple[float, ...]:
        """The per-motor commands c in [0, 1] applied now."""
        return self.core.motor_commands()

    def add_link(self, name: str, profile: str = "onboard") -> None:
        """Register a MAVLink link with PX4's default message rates for ``profile``."""
        if profile not in LINK_PROFILES:
            raise ConfigError("profile", f"unknown link profile {profile!r}")
        link = _Link(name, profile)
        for msg_id, hz in LINK_PROFILES[profile].items():
            self._set_interval(link, msg_id, 1.0 / hz if hz > 0 else 0.0, first=True)
        self.links[name] = link

    # ---------------------------------------------------------------------------------------
    # time

    def advance_to(self, t: float, sync_links: Iterable[str] = ()) -> list[Outgoing]:
        """Integrate up to simulated time ``t`` (rounded down to a physics step).

        Returns what became due, in lockstep order: mocap, periodic messages, ATTITUDE.  Every
        link in ``sync_links`` ends with an ATTITUDE stamped exactly at the new time.
        """
        mocap: list[Outgoing] = []
        periodic: list[Outgoing] = []
        attitude: list[Outgoing] = []
        if self._collected_at < self.steps:
            self._collect(mocap, periodic, attitude)
        for _ in self.core.run_to(t):
            self._collect(mocap, periodic, attitude)
        periodic.extend(self._statustexts())
        now_ms = self.time_boot_ms()
        for name in sync_links:
            if (
                not any(o.link == name and o.msg.time_boot_ms == now_ms for o in attitude)
                and name in self.links
            ):
                attitude.append(Outgoing(self.messages.attitude(), name))
        return mocap + periodic + attitude

    def time_boot_ms(self) -> int:
        return self.messages.time_boot_ms()

    def _collect(self, mocap: list[Outgoing], periodic: list[Outgoing],
                 attitude: list[Outgoing]) -> None:  # fmt: skip
        self._collected_at = self.steps
        pos = self.sensors.position(self.t)
        if pos is not None and self.config.mocap_message is not None:
            mocap.append(Outgoing(self.messages.mocap(pos), MOCAP))
        periodic.extend(self._statustexts())
        t = self.t
        for link in self.links.values():
            for msg_id, interval in link.interval.items():
                if interval <= 0.0 or t + 1e-9 < link.next_due[msg_id]:
                    continue
                link.next_due[msg_id] = (math.floor((t + 1e-9) / interval) + 1) * interval
                out = Outgoing(self.build(msg_id), link.name)
                (attitude if msg_id == ATTITUDE else periodic).append(out)

    def _statustexts(self) -> list[Outgoing]:
        """The Commander's events since the last call, as STATUSTEXT to every link."""
        return [
            Outgoing(
                ml.MAVLink_statustext_message(int(e.severity), e.text.encode("ascii")[:50]),
                ALL_LINKS,
            )
            for e in self.core.take_events()
        ]

    # ---------------------------------------------------------------------------------------
    # incoming messages

    def handle(self, msg: Any, link: str) -> list[Outgoing]:
        """React to one received message; returns the replies (to ``link`` unless broadcast)."""
        handler = self._HANDLERS.get(msg.get_type())
        if handler is None:
            return []
        return handler(self, msg, link)

    def _for_us(self, target_system: int, target_component: int | None = None) -> bool:
        c = self.config
        ok = target_system in (0, c.system_id) and (
            target_component is None or target_component in (0, c.component_id)
        )
        if not ok:
            self.counters.other_target += 1
        return ok

    def _on_actuator(self, msg: Any, link: str) -> list[Outgoing]:
        if not self._for_us(msg.target_system):
            return []
        if msg.group_mlx != 0:
            self.counters.setpoints_other_group += 1
            return []
        n = self.vehicle.n_rotors
        controls = [float(x) for x in msg.controls[:n]]
        if not all(math.isfinite(x) for x in controls):
            self.counters.setpoints_nan += 1
            return []
        self.counters.setpoints += 1
        self.core.offboard_signal()  # PX4 v1.13: the setpoints are the offboard proof of life
        self.core.set_motors(controls)
        if self.core.setpoints_applied:
            self.counters.setpoints_applied += 1
        return []

    def _on_set_mode(self, msg: Any, link: str) -> list[Outgoing]:
        if not self._for_us(msg.target_system):
            return []
        if not msg.base_mode & ml.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            result = ml.MAV_RESULT_DENIED
        else:
            result = self.core.request_mode(*decode_custom_mode(msg.custom_mode))
        return [self._ack(ml.MAV_CMD_DO_SET_MODE, result, msg, link)]

    def _on_command_long(self, msg: Any, link: str) -> list[Outgoing]:
        if not self._for_us(msg.target_system, msg.target_component):
            return []
        params = (msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6,
                  msg.param7)  # fmt: skip
        return self._command(msg.command, params, msg, link)

    def _on_command_int(self, msg: Any, link: str) -> list[Outgoing]:
        if not self._for_us(msg.target_system, msg.target_component):
            return []
        params = (msg.param1, msg.param2, msg.param3, msg.param4, float(msg.x), float(msg.y),
                  msg.z)  # fmt: skip
        return self._command(msg.command, params, msg, link)

    def _on_param_request_list(self, msg: Any, link: str) -> list[Outgoing]:
        if not self._for_us(msg.target_system, msg.target_component):
            return []
        return [Outgoing(self.messages.param_value(name), link) for name in self.params]

    def _on_param_request_read(self, msg: Any, link: str) -> list[Outgoing]:
        if not self._for_us(msg.target_system, msg.target_component):
            return []
        names = list(self.params)
        name = msg.param_id if msg.param_index < 0 else None
        if name is None and 0 <= msg.param_index < len(names):
            name = names[msg.param_index]
        if name not in self.params:
            return []
        return [Outgoing(self.messages.param_value(name), link)]

    def _on_param_set(self, msg: Any, link: str) -> list[Outgoing]:
        if not self._for_us(msg.target_system, msg.target_component):
            return []
        name = msg.param_id
        if name not in self.params:
            return []  # PX4: unknown parameters get no PARAM_VALUE
        if self.core.set_param(name, float(msg.param_value)) is not None:
            self.counters.params_refused += 1  # answered with the unchanged value
        return [Outgoing(self.messages.param_value(name), ALL_LINKS)]

    _HANDLERS: dict[str, Callable[[Autopilot, Any, str], list[Outgoing]]] = {
        "SET_ACTUATOR_CONTROL_TARGET": _on_actuator,
        "SET_MODE": _on_set_mode,
        "COMMAND_LONG": _on_command_long,
        "COMMAND_INT": _on_command_int,
        "PARAM_REQUEST_LIST": _on_param_request_list,
        "PARAM_REQUEST_READ": _on_param_request_read,
        "PARAM_SET": _on_param_set,
    }

    # ---------------------------------------------------------------------------------------
    # commands

    def _command(self, command: int, p: Sequence[float], msg: Any, link: str) -> list[Outgoing]:
        self.counters.commands += 1
        if command != ml.MAV_CMD_INJECT_FAILURE:  # (its motor number must be given)
            p = [x if math.isfinite(x) else 0.0 for x in p]  # MAVSDK sends NaN for "unused"
        handler = self._COMMANDS.get(command)
        if handler is None:
            self.counters.commands_unsupported += 1
            return [self._ack(command, ml.MAV_RESULT_UNSUPPORTED, msg, link)]
        result, extra = handler(self, p, link)
        return [self._ack(command, result, msg, link), *extra]

    def _ack(self, command: int, result: int, msg: Any, link: str) -> Outgoing:
        ack = ml.MAVLink_command_ack_message(
            command, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent()
        )
        return Outgoing(ack, link)

    def _cmd_arm(self, p: Sequence[float], link: str) -> tuple[int, list[Outgoing]]:
        force = round(p[1]) == FORCE_MAGIC
        if p[0] == 1.0:
            return self.core.arm(force), []
        if p[0] == 0.0:
            return self.core.disarm(force), []
        return ml.MAV_RESULT_DENIED, []

    def _cmd_set_mode(self, p: Sequence[float], link: str) -> tuple[int, list[Outgoing]]:
        if not round(p[0]) & ml.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return ml.MAV_RESULT_DENIED, []
        return self.core.request_mode(round(p[1]), round(p[2])), []

    def _cmd_land(self, p: Sequence[float], link: str) -> tuple[int, list[Outgoing]]:
        return self.core.land(), []

    def _cmd_inject_failure(self, p: Sequence[float], link: str) -> tuple[int, list[Outgoing]]:
        return self.core.inject_failure(p[0], p[1], p[2]), []

    def _cmd_set_interval(self, p: Sequence[float], link: str) -> tuple[int, list[Outgoing]]:
        msg_id, us = round(p[0]), p[1]
        state = self.links.get(link)
        if state is None or msg_id not in LINK_PROFILES["onboard"] or not math.isfinite(us):
            return ml.MAV_RESULT_DENIED, []
        if us < 0:
            interval = 0.0
        elif us == 0:
            hz = LINK_PROFILES[state.profile][msg_id]
            interval = 1.0 / hz if hz > 0 else 0.0
        else:
            interval = us * 1e-6
        self._set_interval(state, msg_id, interval)
        return ml.MAV_RESULT_ACCEPTED, []

    def _set_interval(self, link: _Link, msg_id: int, interval: float, first: bool = False) -> None:
        link.interval[msg_id] = interval
        if first or interval <= 0:
            link.next_due[msg_id] = 0.0
        else:
            link.next_due[msg_id] = (math.floor(self.t / interval + 1e-9) + 1) * interval

    def _cmd_get_interval(self, p: Sequence[float], link: str) -> tuple[int, list[Outgoing]]:
        msg_id = round(p[0])
        state = self.links.get(link)
        if state is None or msg_id not in LINK_PROFILES["onboard"]:
            return ml.MAV_RESULT_DENIED, []
        interval = state.interval[msg_id]
        us = round(interval * 1e6) if interval > 0 else -1
        return ml.MAV_RESULT_ACCEPTED, [
            Outgoing(ml.MAVLink_message_interval_message(msg_id, us), link)
        ]

    def _cmd_request_message(self, p: Sequence[float], link: str) -> tuple[int, list[Outgoing]]:
        msg_id = round(p[0])
        if msg_id not in LINK_PROFILES["onboard"] and msg_id != AUTOPILOT_VERSION:
            return ml.MAV_RESULT_DENIED, []
        return ml.MAV_RESULT_ACCEPTED, [Outgoing(self.build(msg_id), link)]

    def _cmd_capabilities(self, p: Sequence[float], link: str) -> tuple[int, list[Outgoing]]:
        return ml.MAV_RESULT_ACCEPTED, [Outgoing(self.build(AUTOPILOT_VERSION), link)]

    _COMMANDS: dict[
        int, Callable[[Autopilot, Sequence[float], str], tuple[int, list[Outgoing]]]
    ] = {
        ml.MAV_CMD_COMPONENT_ARM_DISARM: _cmd_arm,
        ml.MAV_CMD_DO_SET_MODE: _cmd_set_mode,
        ml.MAV_CMD_NAV_LAND: _cmd_land,
        ml.MAV_CMD_INJECT_FAILURE: _cmd_inject_failure,
        ml.MAV_CMD_SET_MESSAGE_INTERVAL: _cmd_set_interval,
        ml.MAV_CMD_GET_MESSAGE_INTERVAL: _cmd_get_interval,
        ml.MAV_CMD_REQUEST_MESSAGE: _cmd_request_message,
        ml.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES: _cmd_capabilities,
    }

    # ---------------------------------------------------------------------------------------
    # outgoing messages (sitl.px4.mavlink_messages)

    def build(self, msg_id: int) -> Any:
        """The message ``msg_id`` describing the current state."""
        return self.messages.build(msg_id)

    def heartbeat(self) -> Any:
        return self.messages.heartbeat()


__all__ = [
    "ACTUATOR_OUTPUT_STATUS",
    "ALL_LINKS",
    "AUTOPILOT_VERSION",
    "Autopilot",
    "AutopilotConfig",
    "AutoSubMode",
    "CAPABILITIES",
    "Counters",
    "FORCE_MAGIC",
    "LINK_PROFILES",
    "MOCAP",
    "MAV_PROTOCOL_CAPABILITY_SET_ACTUATOR_TARGET",
    "MainMode",
    "Outgoing",
    "PARAM_LIMITS",
    "PWM_MAX",
    "PWM_MIN",
    "PX4_SW_VERSION",
    "SERVO_OUTPUT_RAW",
    "bytewise",
    "command_from_pwm",
    "decode_custom_mode",
    "encode_custom_mode",
    "geometry_params",
    "is_lockstep_tick",
    "mav_type_for",
    "param_refusal",
    "pwm_us",
    "scaled_sensors",
]
