"""The uXRCE-DDS face of the SITL's autopilot: PX4 v1.15 to v1.17 as its DDS bridge shows it.

:class:`DdsFace` turns samples of the topics PX4 subscribes to into calls on a
:class:`~sitl.px4.commander.Commander`, and the Commander's state into samples of the topics PX4
publishes.  Plain data: samples are the IDL types of :mod:`companion.autopilot.dds.messages`
(the same definitions the companion's backend uses), no DDS entities, no clocks.

PX4 subscribes to (:meth:`DdsFace.handle`):

* ``offboard_control_mode`` -- the offboard proof of life (PX4 wants it above 2 Hz); only
  ``direct_actuator`` is supported here: a sample without it is counted
  (``Counters.unsupported_offboard``) and is no proof of life;
* ``actuator_motors`` -- ``control[i]`` drives motor i (0..1; NaN stops the motor), applied only
  in OFFBOARD, armed, not failed safe;
* ``vehicle_command`` -- VEHICLE_CMD_COMPONENT_ARM_DISARM (param1 1 arm / 0 disarm, param2 21196
  forces), VEHICLE_CMD_DO_SET_MODE (param1 custom-mode flag, param2 main, param3 sub mode; 6 is
  OFFBOARD), VEHICLE_CMD_NAV_LAND, VEHICLE_CMD_INJECT_FAILURE (motors, with
  ``failure_injection``: :meth:`~sitl.px4.commander.Commander.inject_failure`); each answered
  with a ``vehicle_command_ack`` (others UNSUPPORTED); a command for another system is ignored;
* ``vehicle_visual_odometry`` -- external vision for PX4's estimator (the companion's mocap):
  counted (``Counters.visual_odometry``) and kept as :attr:`DdsFace.visual_odometry`
  (:class:`VisualOdometry`); the simulated autopilot does not fuse it.

PX4 publishes (:meth:`DdsFace.state`, :meth:`DdsFace.status`): ``vehicle_angular_velocity``
(FRD; left out with ``angular_velocity=False``, as PX4's default ``dds_topics.yaml`` does),
``vehicle_attitude`` (FRD body to NED), ``vehicle_odometry`` (NED position and velocity of the
true state, q, FRD body rates), ``actuator_outputs`` (the PWM of the commands
applied, :func:`sitl.px4.commander.pwm_us`) and ``vehicle_status`` (arming_state, nav_state --
14 is OFFBOARD --, failsafe, system and component id).  Timestamps are simulated microseconds
since boot, ``timestamp_sample`` the sensor sample's.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from companion.autopilot.dds import messages
from companion.core.frames import ctrl_quat_to_ned, ctrl_to_ned, flu_to_frd
from sitl.plant.dynamics import quat_from_euler
from sitl.px4.commander import CMD_INJECT_FAILURE, FORCE_MAGIC, Commander, Result, pwm_us

CMD_NAV_LAND = 21
CMD_DO_SET_MODE = 176
CMD_COMPONENT_ARM_DISARM = 400
CUSTOM_MODE_ENABLED = 1  # MAV_MODE_FLAG_CUSTOM_MODE_ENABLED in DO_SET_MODE param1
ARMING_STATE_DISARMED, ARMING_STATE_ARMED = 1, 2  # VehicleStatus.ARMING_STATE_*

_TYPES = {
    "offboard_control_mode": "OffboardControlMode",
    "actuator_motors": "ActuatorMotors",
    "vehicle_command": "VehicleCommand",
    "vehicle_visual_odometry": "VehicleOdometry",
    "vehicle_angular_velocity": "VehicleAngularVelocity",
    "vehicle_attitude": "VehicleAttitude",
    "vehicle_odometry": "VehicleOdometry",
    "actuator_outputs": "ActuatorOutputs",
    "vehicle_status": "VehicleStatus",
    "vehicle_command_ack": "VehicleCommandAck",
    "battery_status": "BatteryStatus",
}

Sample = tuple[str, Any]
"""(uORB topic name, sample of its IDL type)."""


@dataclass
class Counters:
    """What the face took and refused."""

    keepalives: int = 0
    unsupported_offboard: int = 0
    motors: int = 0
    motors_applied: int = 0
    commands: int = 0
    commands_unsupported: int = 0
    other_target: int = 0
    visual_odometry: int = 0


@dataclass(frozen=True, slots=True)
class VisualOdometry:
    """The newest ``vehicle_visual_odometry`` sample: received at simulated time ``t`` (s),
    its ``timestamp_sample`` (us), ``pose_frame``, ``position`` as sent (m, in that frame),
    ``reset_counter``, ``quality`` and whether ``q`` is NaN (``no_orientation``)."""

    t: float
    timestamp_sample: int
    pose_frame: int
    position: tuple[float, float, float]
    reset_counter: int
    quality: int
    no_orientation: bool


class DdsFace:
    """PX4 ``px4_version``'s bridge topics over ``commander``; see the module docstring."""

    def __init__(
        self, commander: Commander, px4_version: str, angular_velocity: bool = True
    ) -> None:
        self.core = commander
        self.angular_velocity = angular_velocity
        self.release = messages.px4_release(px4_version)
        self.types = {t: messages.idl_type(self.release, m) for t, m in _TYPES.items()}
        self.counters = Counters()
        self.visual_odometry: VisualOdometry | None = None
        self._n_outputs = len(self.types["actuator_outputs"]().output)

    def new(self, topic: str, **fields: Any) -> Any:
        """A sample of ``topic``'s type (zeros where ``fields`` gives nothing)."""
        return self.types[topic](**fields)

    def _us(self, t: float | None = None) -> int:
        return round((self.core.t if t is None else t) * 1e6)

    # ---------------------------------------------------------------------------------------
    # subscribed

    def handle(self, topic: str, data: Any) -> list[Sample]:
        """React to one received sample; returns the samples to publish in answer."""
        if topic == "offboard_control_mode":
            if data.direct_actuator:
                self.counters.keepalives += 1
                self.core.offboard_signal()
            else:
                self.counters.unsupported_offboard += 1
            return []
        if topic == "actuator_motors":
            self.counters.motors += 1
            self.core.set_motors([float(x) for x in data.control])
            if self.core.setpoints_applied:
                self.counters.motors_applied += 1
            return []
        if topic == "vehicle_command":
            return self._command(data)
        if topic == "vehicle_visual_odometry":
            self.counters.visual_odometry += 1
            self.visual_odometry = VisualOdometry(
                self.core.t,
                int(data.timestamp_sample),
                int(data.pose_frame),
                (float(data.position[0]), float(data.position[1]), float(data.position[2])),
                int(data.reset_counter),
                int(data.quality),
                math.isnan(data.q[0]),
            )
            return []
        raise KeyError(f"{topic} is not a topic PX4 subscribes to here")

    def _command(self, cmd: Any) -> list[Sample]:
        c = self.core.config
        if cmd.target_system not in (0, c.system_id) or cmd.target_component not in (
            0,
            c.component_id,
        ):
            self.counters.other_target += 1
            return []
        self.counters.commands += 1
        p = [float(x) if math.isfinite(x) else 0.0 for x in (cmd.param1, cmd.param2, cmd.param3)]
        if cmd.command == CMD_COMPONENT_ARM_DISARM:
            force = round(p[1]) == FORCE_MAGIC
            if p[0] == 1.0:
                result = self.core.arm(force)
            elif p[0] == 0.0:
                result = self.core.disarm(force)
            else:
                result = Result.DENIED
        elif cmd.command == CMD_DO_SET_MODE:
            if round(p[0]) & CUSTOM_MODE_ENABLED:
                result = self.core.request_mode(round(p[1]), round(p[2]))
            else:
                result = Result.DENIED
        elif cmd.command == CMD_NAV_LAND:
            result = self.core.land()
        elif cmd.command == CMD_INJECT_FAILURE:
            result = self.core.inject_failure(cmd.param1, cmd.param2, cmd.param3)
        else:
            self.counters.commands_unsupported += 1
            result = Result.UNSUPPORTED
        ack = self.new(
            "vehicle_command_ack",
            timestamp=self._us(),
            command=int(cmd.command),
            result=int(result),
            target_system=int(cmd.source_system),
            target_component=int(cmd.source_component),
            from_external=False,
        )
        return [("vehicle_command_ack", ack)]

    # ---------------------------------------------------------------------------------------
    # published

    def state(self) -> list[Sample]:
        """The fast topics at the current time, in the order a reader wants them: the body rates
        first, so that a reader pairs them with the attitude that follows; then the attitude,
        the sample a lockstep peer waits for; then what no step waits for (odometry, actuator
        outputs).  Without ``angular_velocity`` the odometry carries the rates and goes first.
        """
        a = self.core.attitude
        now, sample_us = self._us(), self._us(a.t)
        q = ctrl_quat_to_ned(quat_from_euler(a.phi, a.theta, a.psi))
        rates = flu_to_frd((a.p, a.q, a.r))
        us = [pwm_us(x) for x in self.core.applied][: self._n_outputs]
        plant = self.core.plant
        odometry = self.new(
            "vehicle_odometry",
            timestamp=now,
            timestamp_sample=sample_us,
            pose_frame=1,  # NED
            position=list(ctrl_to_ned(plant.frame_position())),
            q=list(q),
            velocity_frame=1,  # NED
            velocity=list(ctrl_to_ned(plant.velocity)),
            angular_velocity=list(rates),
        )
        attitude = self.new(
            "vehicle_attitude",
            timestamp=now,
            timestamp_sample=sample_us,
            q=list(q),
            delta_q_reset=[0.0] * 4,
        )
        outputs = self.new(
            "actuator_outputs",
            timestamp=now,
            noutputs=len(us),
            output=us + [0.0] * (self._n_outputs - len(us)),
        )
        if not self.angular_velocity:
            return [
                ("vehicle_odometry", odometry),
                ("vehicle_attitude", attitude),
                ("actuator_outputs", outputs),
            ]
        av = self.new(
            "vehicle_angular_velocity", timestamp=now, timestamp_sample=sample_us, xyz=list(rates)
        )
        return [
            ("vehicle_angular_velocity", av),
            ("vehicle_attitude", attitude),
            ("vehicle_odometry", odometry),
            ("actuator_outputs", outputs),
        ]

    def status(self) -> Sample:
        """``vehicle_status`` now."""
        c = self.core
        st = self.new(
            "vehicle_status",
            timestamp=self._us(),
            arming_state=ARMING_STATE_ARMED if c.armed else ARMING_STATE_DISARMED,
            nav_state=c.nav_state,
            nav_state_user_intention=c.nav_state,
            failsafe=c.failsafe,
            system_id=c.config.system_id,
            component_id=c.config.component_id,
        )
        return ("vehicle_status", st)

    def battery(self) -> Sample:
        """``battery_status`` now (:meth:`~sitl.px4.commander.Commander.battery`)."""
        remaining, warning, volts = self.core.battery()
        b = self.new("battery_status", timestamp=self._us(), connected=True, voltage_v=volts,
                     remaining=remaining, cell_count=4, warning=warning)  # fmt: skip
        return ("battery_status", b)

    def status_key(self) -> tuple[bool, int, bool]:
        """What a change of makes PX4 publish ``vehicle_status`` at once."""
        c = self.core
        return (c.armed, c.nav_state, c.failsafe)


__all__ = ["Counters", "DdsFace", "Sample", "VisualOdometry"]
