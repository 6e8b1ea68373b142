"""An in-process stand-in for PX4's uXRCE-DDS bridge, on the product's transport.

It publishes ``vehicle_attitude``, ``vehicle_angular_velocity`` (or only
``vehicle_odometry``, like PX4's default bridge, or neither), ``vehicle_status`` and
``vehicle_command_ack`` with PX4's writer QoS, and reads ``actuator_motors``,
``offboard_control_mode`` and ``vehicle_command`` with PX4's reader QoS. Commands get PX4's
answers: DO_SET_MODE to OFFBOARD only while the offboard keep-alive with ``direct_actuator``
has arrived within the last second (else TEMPORARILY_REJECTED), arming only in OFFBOARD under
the same condition. Acks are addressed to the command's source system and component and
stamped with PX4's time, as PX4's commander does (``Commander::answer_command``).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

from companion.autopilot.dds import topics
from companion.autopilot.dds.transport import DdsTransport

NAV_POSCTL = 2
NAV_OFFBOARD = 14
DISARMED, ARMED = 1, 2
ACCEPTED, TEMPORARILY_REJECTED = 0, 1


def quat_from_euler(roll: float, pitch: float, yaw: float) -> list[float]:
    """ZYX Euler -> (w, x, y, z), written here independently of the product."""
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    return [
        cr * cp * cy + sr * sp * sy,
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
    ]


@dataclass
class FakePx4:
    """Step it with :meth:`step`; what it received is kept in the lists below."""

    release: str
    domain_id: int
    namespace: str | None = None
    rates_topic: str | None = "vehicle_angular_velocity"  # or "vehicle_odometry", or none
    euler: tuple[float, float, float] = (0.1, 0.2, 0.3)  # roll, pitch, yaw (FRD in NED)
    rates: tuple[float, float, float] = (0.01, 0.02, 0.03)  # FRD, rad/s
    quaternion: list[float] | None = None  # overrides euler
    armed: bool = False
    nav_state: int = NAV_POSCTL
    silent: bool = False  # publish nothing (a dead link)
    publish_status: bool = True  # False: every topic but vehicle_status
    clock_us: int | None = None  # the timestamps' time (None: the monotonic clock ...)
    clock_offset_us: int = 0  # ... plus this (a PX4 that booted earlier, or later: a reboot)
    attitude_lag_us: int = 0  # vehicle_attitude stamped this much before the other topics
    system_id: int = 1  # vehicle_status.system_id (PX4's MAV_SYS_ID)
    ack_target: tuple[int, int] | None = None  # acks addressed here (None: the command's source)
    ack_result: int | None = None  # every command answered so (None: as PX4 would)
    motors: list[list[float]] = field(default_factory=list)
    keepalives: list = field(default_factory=list)
    commands: list = field(default_factory=list)
    visual_odometry: list = field(default_factory=list)
    _last_keepalive: float = -math.inf

    def __post_init__(self) -> None:
        self.transport = DdsTransport(
            self.release,
            domain_id=self.domain_id,
            namespace=self.namespace,
            inputs=(
                topics.ACTUATOR_MOTORS,
                topics.OFFBOARD_CONTROL_MODE,
                topics.VEHICLE_COMMAND,
                topics.VEHICLE_VISUAL_ODOMETRY,
            ),
            outputs=(
                topics.VEHICLE_ATTITUDE,
                topics.VEHICLE_ANGULAR_VELOCITY,
                topics.VEHICLE_ODOMETRY,
                topics.VEHICLE_STATUS,
                topics.VEHICLE_COMMAND_ACK,
            ),
            reader_qos=topics.QosProfile(
                topics.Reliability.BEST_EFFORT, topics.Durability.VOLATILE, 64
            ),
            writer_qos=topics.PX4_WRITER,
        )

    def step(self) -> None:
        """Answer what came in, then publish one sample of each output (unless silent)."""
        got = self.transport.poll()
        for r in got["offboard_control_mode"]:
            self.keepalives.append(r.data)
            if r.data.direct_actuator:
                self._last_keepalive = time.monotonic()
        self.motors.extend(list(r.data.control) for r in got["actuator_motors"])
        for r in got["vehicle_command"]:
            self.commands.append(r.data)
            self._command(r.data)
        self.visual_odometry.extend(r.data for r in got["vehicle_visual_odometry"])
        if not self.silent:
            self._publish()

    def _keepalive_fresh(self) -> bool:
        return time.monotonic() - self._last_keepalive < 1.0

    def _now_us(self) -> int:
        if self.clock_us is not None:
            return self.clock_us
        return int(time.monotonic() * 1e6) + self.clock_offset_us

    def reboot(self) -> None:
        """PX4 starts again: its clock from 0.1 s."""
        self.clock_us = None
        self.clock_offset_us = 100_000 - int(time.monotonic() * 1e6)

    def write_attitude(self, timestamp: int) -> None:
        """One body-rates sample and one attitude (level) stamped ``timestamp``, out of turn."""
        tr = self.transport
        tr.write(
            "vehicle_angular_velocity",
            tr.new("vehicle_angular_velocity", timestamp=timestamp, xyz=[0.0] * 3),
        )
        tr.write(
            "vehicle_attitude",
            tr.new(
                "vehicle_attitude",
                timestamp=timestamp,
                timestamp_sample=timestamp,
                q=[1.0, 0.0, 0.0, 0.0],
            ),
        )

    def write_status(self, timestamp: int, armed: bool, nav_state: int) -> None:
        """One vehicle_status of this system stamped ``timestamp``, out of turn."""
        tr = self.transport
        tr.write(
            "vehicle_status",
            tr.new(
                "vehicle_status",
                timestamp=timestamp,
                arming_state=ARMED if armed else DISARMED,
                nav_state=nav_state,
                system_id=self.system_id,
                component_id=1,
            ),
        )

    def _command(self, cmd) -> None:
        result = self._result(cmd)
        target = self.ack_target or (cmd.source_system, cmd.source_component)
        tr = self.transport
        ack = tr.new(
            "vehicle_command_ack",
            timestamp=self._now_us(),
            command=cmd.command,
            result=result,
            target_system=target[0],
            target_component=target[1],
        )
        tr.write("vehicle_command_ack", ack)

    def _result(self, cmd) -> int:
        if self.ack_result is not None:
            return self.ack_result
        result = ACCEPTED
        if cmd.command == 176:  # DO_SET_MODE
            if int(cmd.param2) == 6 and self._keepalive_fresh():
                self.nav_state = NAV_OFFBOARD
            else:
                result = TEMPORARILY_REJECTED
        elif cmd.command == 400:  # ARM_DISARM
            if cmd.param1 > 0.5 and not (
                self.nav_state == NAV_OFFBOARD and self._keepalive_fresh()
            ):
                result = TEMPORARILY_REJECTED
            else:
                self.armed = cmd.param1 > 0.5
        return result

    def _publish(self) -> None:
        tr = self.transport
        now_us = self._now_us()
        q = self.quaternion if self.quaternion is not None else quat_from_euler(*self.euler)
        if self.rates_topic == "vehicle_angular_velocity":
            tr.write(
                "vehicle_angular_velocity",
                tr.new("vehicle_angular_velocity", timestamp=now_us, xyz=list(self.rates)),
            )
        elif self.rates_topic == "vehicle_odometry":
            odometry = tr.new(
                "vehicle_odometry", timestamp=now_us, q=q, angular_velocity=list(self.rates)
            )
            tr.write("vehicle_odometry", odometry)
        t_att = now_us - self.attitude_lag_us
        tr.write(
            "vehicle_attitude",
            tr.new("vehicle_attitude", timestamp=t_att, timestamp_sample=t_att, q=q),
        )
        if not self.publish_status:
            return
        status = tr.new(
            "vehicle_status",
            timestamp=now_us,
            arming_state=ARMED if self.armed else DISARMED,
            nav_state=self.nav_state,
            system_id=self.system_id,
            component_id=1,
        )
        tr.write("vehicle_status", status)

    def close(self) -> None:
        self.transport.close()
