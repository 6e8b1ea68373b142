"""PX4 v1.15 to v1.17 over uXRCE-DDS: the :class:`~companion.autopilot.interface.Autopilot`
on :class:`~companion.autopilot.dds.transport.DdsTransport`.

Topics (names per release and namespace: :mod:`companion.autopilot.dds.topics`):

* read: ``vehicle_attitude`` (q, FRD -> NED) with body rates from
  ``vehicle_angular_velocity`` (when the firmware bridges it) or else from
  ``vehicle_odometry.angular_velocity`` (bridged by PX4's default ``dds_topics.yaml``; once
  ``vehicle_angular_velocity`` has come, the odometry is read no more: its reader is deleted);
  ``vehicle_status`` (arming_state, nav_state: the link's heartbeat); ``vehicle_command_ack``;
  ``battery_status`` (each battery ``id``'s ``warning``, the worst one the status's battery);
  in shadow mode (:meth:`DdsAutopilot.watch_outputs`) ``actuator_outputs`` (the first
  ``noutputs`` values of ``output``: PWM us on PWM outputs), which PX4's default
  ``dds_topics.yaml`` does not bridge (docs/px4-dds.md).
* written: ``actuator_motors`` once per :meth:`DdsAutopilot.send_motors` (``control[i]`` in
  0..1, NaN = motor stopped: every motor while the command says ``stopped``, and the motors
  beyond the vehicle's); ``offboard_control_mode`` with ``direct_actuator`` alone, from
  :meth:`~DdsAutopilot.send_motors` at most every :data:`KEEPALIVE_PERIOD` (PX4 wants it above
  2 Hz; written by the :meth:`~DdsAutopilot.housekeeping` after the motors), so that the
  keep-alive stops whenever the motor stream stops and PX4's offboard-loss failsafe
  (``COM_OF_LOSS_T``) takes over; ``vehicle_command`` for arm / disarm
  (VEHICLE_CMD_COMPONENT_ARM_DISARM) and OFFBOARD (VEHICLE_CMD_DO_SET_MODE, custom main
  mode 6; PX4 then reports nav_state 14); ``vehicle_visual_odometry`` (with
  ``autopilot.forward_mocap``) from :meth:`DdsAutopilot.send_position`: each mocap position
  the flight core accepted, at most ``autopilot.forward_mocap_rate`` per second of sample time,
  for PX4's EKF2 (:func:`visual_odometry`).

An attitude sample is handed to the core only with body rates that arrived within
:data:`RATES_MAX_AGE` of it (else counted in ``no_rates``); a non-finite or non-unit
quaternion is counted in ``bad_attitude``; one whose ``timestamp`` (PX4's, shifted into the
agent's time like every topic's) is more than :data:`ATTITUDE_MAX_LAG_US` behind the newest
``timestamp`` of any topic read in ``stale``, else one not after the newest accepted attitude in
``out_of_order`` (both dropped).  Before that, every sample of every topic is judged against
PX4's clock (:class:`~companion.autopilot.dds.px4_time.Px4Time`): one more than
:data:`CLOCK_AHEAD_US` past it is counted in ``clock_ahead``, one :data:`CLOCK_BEHIND_TIMEOUTS`
link timeouts behind it in ``stale``, and dropped, so no stamp can become the reference the
others are judged by; PX4's clock restarting (a reboot, a time-sync step) is followed, counted
in ``clock_restarts`` and said once, and a link loss forgets the clock, since PX4 may reboot
meanwhile.  In lockstep an attitude moves the service clock by at most
:data:`LOCKSTEP_MAX_JUMP` plus the wall time since the last one that moved it (else
``clock_ahead``).  Only ``link.target_system``'s vehicle_status is read (another's:
``other_system``), and only acks addressed to the backend's own ids (others: ``foreign_acks``).
The link is alive from the first vehicle_status; no sample of PX4 for
``autopilot.link_timeout`` s, or no vehicle_status for :data:`STATUS_STALE_FACTOR` times that,
is a loss.  Every timestamp written is 0: PX4 replaces
it by its time of reception (docs/px4-dds.md, "Timestamps"). The one other time written, a
visual odometry's ``timestamp_sample``, is the mocap sample's time on PX4's clock as the
bridge shows it: the newest accepted attitude pairs a service time with a PX4 time (its
``timestamp`` against its arrival; in lockstep the two clocks are one), and the sample is
placed by its distance from that pair. Until then (and after a link loss) no position is sent.
"""

from __future__ import annotations

import functools
import logging
import math
import re
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from companion.autopilot.dds import topics
from companion.autopilot.dds.px4_time import FITS, Px4Time
from companion.autopilot.dds.transport import DdsTransport, Received
from companion.autopilot.interface import (
    NAV_STATE_OFFBOARD,
    ArmRequest,
    AutopilotConfig,
    AutopilotEvent,
    AutopilotStatus,
    CommandAck,
    ModeRequest,
    MotorCommand,
    MotorOutputs,
    ParamRequest,
    refusal,
)
from companion.core.frames import ctrl_to_ned, ned_attitude_to_ctrl, ned_quat_to_euler
from companion.core.measurements import (
    BATTERY_CRITICAL,
    BATTERY_EMERGENCY,
    BATTERY_FAILED,
    BATTERY_LOW,
    BATTERY_OK,
    AttitudeSample,
    BatterySample,
    PositionSample,
    worst_battery,
)
from companion.io.clock import Clock

log = logging.getLogger("companion.autopilot.dds.backend")

INPUTS = (
    topics.VEHICLE_ATTITUDE,
    topics.VEHICLE_ANGULAR_VELOCITY,
    topics.VEHICLE_ODOMETRY,
    topics.VEHICLE_STATUS,
    topics.VEHICLE_COMMAND_ACK,
    topics.BATTERY_STATUS,
)
OUTPUTS = (topics.ACTUATOR_MOTORS, topics.OFFBOARD_CONTROL_MODE, topics.VEHICLE_COMMAND)
#: lockstep: the inputs whose arrival wakes the loop (the rates come just before an attitude)
WAKE_ON = ("vehicle_attitude", "vehicle_status", "vehicle_command_ack")
KEEPALIVE_PERIOD = 0.1  # s between OffboardControlMode samples (10 Hz; PX4 wants > 2 Hz)
RATES_MAX_AGE = 0.05  # s between an attitude's arrival and that of the rates paired with it
WRITER_CHECK_PERIOD = 1.0  # s between two looks at discovery (other writers, topic names)
STATUS_STALE_FACTOR = 4.0  # no vehicle_status for this many link_timeout: lost
#: battery_status.warning -> the level: WARNING_* as they are, STATE_UNHEALTHY (6) failed,
#: STATE_CHARGING (7) ok; any other value a warning (low), not a landing
_DDS_BATTERY_STATES = {0: BATTERY_OK, 1: BATTERY_LOW, 2: BATTERY_CRITICAL, 3: BATTERY_EMERGENCY,
                       4: BATTERY_FAILED, 6: BATTERY_FAILED, 7: BATTERY_OK}  # fmt: skip


def battery_level(warning: int) -> int:
    """The ``BATTERY_*`` level of a battery_status ``warning`` (:data:`_DDS_BATTERY_STATES`)."""
    return _DDS_BATTERY_STATES.get(warning, BATTERY_LOW)


ATTITUDE_MAX_LAG_US = 100_000  # us: an attitude this far behind PX4's newest time is stale
#: a sample more than ATTITUDE_MAX_LAG_US past PX4's newest time (advanced by the time since
#: it arrived) is not of PX4's clock: one accepted X us ahead would make PX4's real attitudes
#: stale for X - ATTITUDE_MAX_LAG_US (companion.autopilot.dds.px4_time)
CLOCK_AHEAD_US = ATTITUDE_MAX_LAG_US
#: ... nor one this many link_timeouts behind it (an older clock: a replay, a zero stamp)
CLOCK_BEHIND_TIMEOUTS = 2.0
#: lockstep: the service clock moves from one attitude by at most this (s) plus the wall time
#: since the attitude that last moved it (the SITL free-runs on the wall clock while unstepped)
LOCKSTEP_MAX_JUMP = 0.5
QUAT_NORM_TOLERANCE = 0.01  # | |q| - 1 | above this: not an attitude
ARMING_STATE_ARMED = 2  # VehicleStatus.ARMING_STATE_ARMED
CMD_DO_SET_MODE = 176  # VehicleCommand.VEHICLE_CMD_DO_SET_MODE
CMD_ARM_DISARM = 400  # VehicleCommand.VEHICLE_CMD_COMPONENT_ARM_DISARM
CUSTOM_MODE_ENABLED = 1.0  # MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, DO_SET_MODE param1
OFFBOARD_MAIN_MODE = 6.0  # PX4_CUSTOM_MAIN_MODE_OFFBOARD, DO_SET_MODE param2
ARM_FORCE = 21196.0  # COMPONENT_ARM_DISARM param2: skip the checks
POSE_FRAME_NED = 1  # VehicleOdometry.POSE_FRAME_NED
VELOCITY_FRAME_UNKNOWN = 0  # VehicleOdometry.VELOCITY_FRAME_UNKNOWN: no velocity given
MOCAP_QUALITY = 100  # VehicleOdometry.quality of a mocap position (EKF2_EV_QMIN 0..100 pass)
RATE_EPS = 1e-6  # s: sample times on the forwarding grid within this are on it
_NAN = float("nan")


@functools.lru_cache(maxsize=64)
def _other_names(ours: str) -> re.Pattern[str] | None:
    """The names of PX4's topic ``ours`` (``rt/[<ns>/]fmu/out/<name>[_v<N>]``) under any
    namespace and any version suffix; None for a topic PX4 does not publish."""
    m = re.fullmatch(r"rt/(?:.+/)?fmu/out/(.+?)(?:_v\d+)?", ours)
    if m is None:
        return None
    return re.compile(rf"rt/(?:.+/)?fmu/out/{re.escape(m[1])}(?:_v\d+)?")


#: why the DDS backend cannot read the autopilot's rotor geometry
PARAMS_UNAVAILABLE = (
    "geometry not available over DDS (PX4's uXRCE-DDS bridge carries no parameters)"
)


@dataclass
class DdsCounters:
    """What the DDS backend saw and wrote; :meth:`rejected` is the refused input."""

    received: int = 0  # samples taken, every topic
    sent: int = 0  # samples written
    keepalives: int = 0  # offboard_control_mode samples written
    undecodable: int = 0  # samples the transport could not decode (dropped)
    bad_attitude: int = 0  # non-finite or non-unit quaternion, non-finite rates
    out_of_order: int = 0  # attitude whose timestamp is not after the newest accepted one
    stale: int = 0  # attitude more than ATTITUDE_MAX_LAG_US behind PX4's newest timestamp, or
    #               # a sample of any topic far behind it (px4_time: another, older clock)
    clock_ahead: int = 0  # a sample of any topic far past PX4's newest timestamp (px4_time);
    #                     # lockstep: an attitude that would jump the clock (LOCKSTEP_MAX_JUMP)
    clock_restarts: int = 0  # PX4's clock restarted or stepped, and was followed
    no_rates: int = 0  # attitude without body rates that arrived with it
    foreign_acks: int = 0  # acks not addressed to this backend, or of no command it sent
    other_system: int = 0  # vehicle_status of another system id than link.target_system
    write_errors: int = 0
    heartbeat_losses: int = 0
    reconnects: int = 0
    other_motor_writers: int = 0  # other DDS writers of actuator_motors, at the last look
    positions_sent: int = 0  # vehicle_visual_odometry samples written
    positions_skipped: int = 0  # accepted mocap positions not sent: above the rate
    positions_unmapped: int = 0  # ... not sent: PX4's clock not known yet (no attitude)

    def rejected(self) -> dict[str, int]:
        return {
            "undecodable": self.undecodable,
            "bad_attitude": self.bad_attitude,
            "out_of_order": self.out_of_order,
            "stale": self.stale,
            "clock_ahead": self.clock_ahead,
            "no_rates": self.no_rates,
            "other_system": self.other_system,
            "write_errors": self.write_errors,
        }


class DdsAutopilot:
    """PX4 over uXRCE-DDS behind the :class:`~companion.autopilot.interface.Autopilot`
    interface; see the module docstring.

    ``cfg`` is the ``[autopilot]`` table; ``link`` the ``[link]`` table, of which the
    companion's ``system_id`` / ``component_id`` (sources of its commands; an ack is this
    backend's only when addressed to them) and the autopilot's ``target_system`` /
    ``target_component`` (PX4's ``MAV_SYS_ID`` and its component: the target of every command;
    a vehicle_status of another system id is counted in ``other_system`` and dropped) apply.
    ``wall`` is the clock of the liveness checks and (realtime) of the keep-alive period.
    ``read_only`` (``companion check-link``): the transport has readers alone, no DataWriter
    of any topic, and nothing is ever written (motors, keep-alive, commands, positions)."""

    def __init__(
        self,
        cfg: AutopilotConfig,
        link: Any,
        clock: Clock,
        wall: Callable[[], float] = time.monotonic,
        read_only: bool = False,
    ) -> None:
        cfg.validate()
        self.cfg = cfg
        self.link = link
        self.clock = clock
        self.wall = wall
        self.read_only = read_only
        self.status = AutopilotStatus()
        self.counters = DdsCounters()
        self.last_attitude_ns = 0
        self.transport: DdsTransport | None = None
        self._events: list[AutopilotEvent] = []
        self._acks: dict[int, CommandAck] = {}
        self._requested: dict[int, tuple[float, float]] = {}  # command -> (param1, param2)
        self._rates: tuple[float, tuple[float, float, float]] | None = None  # (arrived, FRD)
        self._angular_velocity_seen = False  # then odometry's rates are not used
        self._last_sample_wall = -math.inf
        self._last_status_wall = -math.inf
        self._next_keepalive_wall = -math.inf
        self._keepalive_due = False  # send_motors found it due: housekeeping writes it
        self._other_systems: set[int] = set()  # system ids of dropped statuses, said once
        self._last_attitude_us = -1  # PX4 time of the newest accepted attitude
        self._next_writer_check = -math.inf
        self._name_warnings: set[str] = set()  # other names of our topics, said once each
        behind_us = round(CLOCK_BEHIND_TIMEOUTS * cfg.link_timeout * 1e6)
        self._px4_time = Px4Time(ahead_us=CLOCK_AHEAD_US, behind_us=behind_us)  # PX4's clock
        self._clock_moved_at: float | None = None  # lockstep: arrival of the clock's attitude
        #: (service time, PX4 us) of the newest accepted attitude: PX4's clock for positions
        self._px4_clock: tuple[float, int] | None = None
        self._next_position_t = -math.inf  # sample time from which the next position is sent
        self._position_variance = cfg.mocap_position_std**2 if cfg.mocap_position_std else _NAN
        self._watch_outputs = False  # shadow mode: keep actuator_outputs
        self._outputs: list[MotorOutputs] = []
        self._batteries: dict[int, BatterySample] = {}  # battery_status id -> its newest
        self._motor_slots: int | None = None  # len(ActuatorMotors.control) of the release

    # -- connection ----------------------------------------------------------------------------
    @property
    def reads_late(self) -> bool:
        """Realtime: read once per cycle, each sample keeping its arrival time. Lockstep: no,
        the service blocks in :meth:`wait` and reads at once, since PX4's next attitude is
        what advances the clock to the next cycle."""
        return not self.clock.lockstep

    @property
    def endpoint(self) -> str:
        ns = self.cfg.namespace.strip("/") or "(none)"
        return f"px4-dds PX4 {self.cfg.release} domain {self.cfg.domain_id} namespace {ns}"

    def _output_topics(self) -> tuple[topics.TopicSpec, ...]:
        if self.read_only:
            return ()
        return OUTPUTS + ((topics.VEHICLE_VISUAL_ODOMETRY,) if self.cfg.forward_mocap else ())

    def open(self) -> bool:
        """Create the DDS participant, readers and writers (once; no writer if read-only)."""
        if self.transport is None:
            self.transport = DdsTransport(
                self.cfg.release,
                domain_id=self.cfg.domain_id,
                namespace=self.cfg.namespace or None,
                inputs=INPUTS + ((topics.ACTUATOR_OUTPUTS,) if self._watch_outputs else ()),
                outputs=self._output_topics(),
                wake_on=WAKE_ON,
            )
            log.info("DDS open: %s%s", self.endpoint, " (read-only)" if self.read_only else "")
        return True

    def close(self) -> None:
        if self.transport is not None:
            self.transport.close()
            self.transport = None
        self._angular_velocity_seen = False  # a new transport reads the odometry again

    def fileno(self) -> None:
        """None: DDS input has no file descriptor (lockstep: :meth:`wait`; realtime: read late,
        once per cycle)."""
        return None

    def wait(self, timeout: float) -> bool:
        """Block until a sample of :data:`WAKE_ON` has arrived (the body rates that come just
        before an attitude are read with it) or ``timeout`` s pass; True if one has.  A
        Cyclone WaitSet: no Python runs on Cyclone's receive thread (docs/px4-dds.md)."""
        if self.transport is None:
            time.sleep(max(0.0, timeout))
            return False
        return self.transport.wait(timeout)

    # -- receive -------------------------------------------------------------------------------
    def poll(self) -> list[AttitudeSample]:
        """Take what arrived (never blocks); returns the new attitude samples."""
        out: list[AttitudeSample] = []
        tr = self.transport
        if tr is None:
            return out
        got = tr.poll()
        self.counters.undecodable = sum(tr.dropped.values())
        n = sum(len(v) for v in got.values())
        if n == 0:
            return out
        self.counters.received += n
        newest = max(r.arrived_at for v in got.values() for r in v)
        self._last_sample_wall = max(self._last_sample_wall, newest)
        got = self._on_px4_clock(got)
        for r in got["vehicle_angular_velocity"]:
            self._set_rates(r, r.data.xyz)
        if got["vehicle_angular_velocity"] and not self._angular_velocity_seen:
            self._angular_velocity_seen = True
            tr.drop_input("vehicle_odometry")  # a sample per attitude, its rates never used
            log.debug("vehicle_angular_velocity bridged: vehicle_odometry is read no more")
        if not self._angular_velocity_seen:
            for r in got["vehicle_odometry"]:
                self._set_rates(r, r.data.angular_velocity)
        for r in got["vehicle_status"]:
            self._on_status(r)
        for r in got["vehicle_command_ack"]:
            self._on_ack(r)
        for r in got["battery_status"]:
            self._on_battery(r)
        for r in got["vehicle_attitude"]:
            self._on_attitude(r, out)
        if self._watch_outputs:
            for r in got.get("actuator_outputs", ()):
                n = min(int(r.data.noutputs), len(r.data.output))
                pwm = tuple(float(x) for x in r.data.output[:n])
                self._outputs.append(MotorOutputs(self._service_time(r), pwm))
        return out

    def _on_px4_clock(self, got: dict[str, list[Received]]) -> dict[str, list[Received]]:
        """The samples of ``got`` on PX4's clock, judged in arrival order (a vehicle_status
        of another system first leaves: its clock is not this autopilot's): one too far ahead
        is counted in ``clock_ahead``, one too far behind in ``stale``, and both dropped.  A
        restart of PX4's clock (a reboot, a time-sync step) that :class:`Px4Time` follows
        forgets the attitude's references and is said once (a "warning" event)."""
        clock = self._px4_time
        restarts = clock.restarts
        kept: dict[str, list[Received]] = {key: [] for key in got}
        arrivals = sorted(((r, key) for key, v in got.items() for r in v),
                          key=lambda pair: pair[0].arrived_at)  # fmt: skip
        for r, key in arrivals:
            if key == "vehicle_status" and not self._own_status(r):
                continue
            reason = clock.place(int(r.data.timestamp), r.arrived_at)
            if reason == FITS:
                kept[key].append(r)
            else:
                setattr(self.counters, reason, getattr(self.counters, reason) + 1)
        if clock.restarts != restarts:
            self._px4_clock_restarted()
        return kept

    def _px4_clock_restarted(self) -> None:
        self.counters.clock_restarts += 1
        self._last_attitude_us = -1
        self._rates = None
        self._px4_clock = None
        self._events.append(AutopilotEvent("warning", (
            f"PX4's clock restarted or stepped (a reboot or a time-sync step; "
            f"{self.counters.clock_restarts} so far): following the new one"
        )))  # fmt: skip

    def _service_time(self, r: Received) -> float:
        """The service time at which ``r`` arrived."""
        return self.clock.now() - (r.taken_at - r.arrived_at)

    def _set_rates(self, r: Received, xyz: Any) -> None:
        if self._rates is None or r.arrived_at >= self._rates[0]:
            self._rates = (r.arrived_at, (float(xyz[0]), float(xyz[1]), float(xyz[2])))

    def _on_attitude(self, r: Received, out: list[AttitudeSample]) -> None:
        q = r.data.q
        norm = math.sqrt(sum(float(v) * float(v) for v in q))
        if not math.isfinite(norm) or abs(norm - 1.0) > QUAT_NORM_TOLERANCE:
            self.counters.bad_attitude += 1
            return
        t_us = int(r.data.timestamp)
        if t_us < self._px4_time.newest_us - ATTITUDE_MAX_LAG_US:
            self.counters.stale += 1
            return
        if t_us <= self._last_attitude_us:
            self.counters.out_of_order += 1
            return
        rates = self._rates
        if rates is None or abs(r.arrived_at - rates[0]) > RATES_MAX_AGE:
            self.counters.no_rates += 1
            return
        p, q_rate, r_rate = rates[1]
        if not math.isfinite(p + q_rate + r_rate):
            self.counters.bad_attitude += 1
            return
        if self.clock.lockstep:
            sample_us = r.data.timestamp_sample or t_us
            t_msg = sample_us * 1e-6
            if not self._lockstep_step(t_msg, r.arrived_at):
                self.counters.clock_ahead += 1
                return
            self._last_attitude_us = t_us
            self.clock.observe(t_msg)
            t = self.clock.stamp(t_msg)
            self._px4_clock = (t, sample_us)
        else:
            self._last_attitude_us = t_us
            t = self._service_time(r)
            self._px4_clock = (t, t_us)
        self.last_attitude_ns = self._attitude_in_ns(r)
        roll, pitch, yaw = ned_quat_to_euler(q)
        out.append(AttitudeSample(t, *ned_attitude_to_ctrl(roll, pitch, yaw, p, q_rate, r_rate)))

    def _lockstep_step(self, t_msg: float, arrived_at: float) -> bool:
        """Lockstep: whether an attitude of PX4 time ``t_msg`` (s) may move the service clock,
        by at most :data:`LOCKSTEP_MAX_JUMP` plus the wall time since the attitude that last
        moved it (any step before the first)."""
        moved = self._clock_moved_at
        jump = t_msg - self.clock.now()
        if moved is not None and jump > LOCKSTEP_MAX_JUMP + max(0.0, arrived_at - moved):
            return False
        if moved is None or t_msg > self.clock.now():
            self._clock_moved_at = arrived_at
        return True

    def _attitude_in_ns(self, r: Received) -> int:
        """``perf_counter_ns()`` of ``r``'s attitude coming in, the start of the reaction time
        (:attr:`~companion.autopilot.interface.Autopilot.last_attitude_ns`), defined as on the
        MAVLink link: in lockstep the service's take of the sample (MAVLink: its read of the
        datagram; neither includes the wake-up that precedes it), in realtime its arrival
        (MAVLink: the kernel's receive stamp; here the writer's source timestamp, exact on this
        host)."""
        now = time.perf_counter_ns()
        if self.clock.lockstep:
            return now
        return now - round((r.taken_at - r.arrived_at) * 1e9)

    def _own_status(self, r: Received) -> bool:
        """Whether a vehicle_status is of the autopilot (``link.target_system``); another's is
        counted in ``other_system``, dropped, and said once per system id (a "warning" event
        naming it and the key, since PX4's ``MAV_SYS_ID`` may simply differ)."""
        sysid = int(r.data.system_id)
        if sysid == self.link.target_system:
            return True
        self.counters.other_system += 1
        if sysid not in self._other_systems:
            self._other_systems.add(sysid)
            self._events.append(AutopilotEvent("warning", (
                f"vehicle_status of system {sysid} dropped: the autopilot is system "
                f"{self.link.target_system} (link.target_system); if this vehicle's PX4 has "
                f"MAV_SYS_ID {sysid}, set link.target_system = {sysid}"
            )))  # fmt: skip
        return False

    def _on_status(self, r: Received) -> None:
        msg, st = r.data, self.status
        armed = msg.arming_state == ARMING_STATE_ARMED
        if st.connected and (armed != st.armed or msg.nav_state != st.nav_state):
            self._events.append(
                AutopilotEvent("mode", f"autopilot now {_describe(armed, msg.nav_state)}")
            )
        st.armed = armed
        st.nav_state = int(msg.nav_state)
        st.last_heartbeat_t = max(st.last_heartbeat_t, self._service_time(r))
        self._last_status_wall = max(self._last_status_wall, r.arrived_at)
        if not st.connected:
            st.connected = True
            if self.counters.heartbeat_losses:
                self.counters.reconnects += 1
            self._events.append(AutopilotEvent("connected", f"vehicle_status: {st.describe()}"))

    def _on_battery(self, r: Received) -> None:
        """battery_status of each connected battery ``id``: ``status.battery`` the worst of
        them (its level and figures).  PX4's bridge carries uORB instance 0 only unless its
        ``dds_topics.yaml`` names more (docs/px4-dds.md)."""
        msg = r.data
        if not msg.connected:
            self._batteries.pop(int(msg.id), None)
        else:
            remaining = float(msg.remaining)
            self._batteries[int(msg.id)] = BatterySample(
                self._service_time(r),
                battery_level(int(msg.warning)),
                remaining if 0.0 <= remaining <= 1.0 else math.nan,
                float(msg.voltage_v) if msg.voltage_v > 0 else math.nan,
            )
        self.status.battery = worst_battery(self._batteries)

    def _on_ack(self, r: Received) -> None:
        """An ack is the answer to this backend's command only when PX4 addressed it here: PX4
        acks every command, a ground station's too, to the command's source system and
        component (``Commander::answer_command``). Any other, or one of a command not
        outstanding, is counted in ``foreign_acks`` and changes nothing."""
        msg = r.data
        ours = (self.link.system_id, self.link.component_id)
        if (int(msg.target_system), int(msg.target_component)) != ours:
            self.counters.foreign_acks += 1
            return
        params = self._requested.pop(msg.command, None)
        if params is None:
            self.counters.foreign_acks += 1
            return
        ack = CommandAck(int(msg.command), int(msg.result), self._service_time(r))
        self._acks[ack.command] = ack
        if ack.accepted:  # the next vehicle_status confirms; until then the ack is the newest
            if ack.command == CMD_ARM_DISARM:
                self.status.armed = params[0] > 0.5
            elif ack.command == CMD_DO_SET_MODE and params[1] == OFFBOARD_MAIN_MODE:
                self.status.nav_state = NAV_STATE_OFFBOARD
        self._events.append(
            AutopilotEvent("ack", f"command {ack.command}: result {ack.result}", ack.command)
        )
        why = refusal(ack.command, ack.result, params)
        if why is not None:
            self._events.append(AutopilotEvent("refused", why, ack.command))

    # -- health --------------------------------------------------------------------------------
    def housekeeping(self) -> None:
        """The keep-alive :meth:`send_motors` found due; declare the link lost after
        ``autopilot.link_timeout`` without a sample of PX4, or :data:`STATUS_STALE_FACTOR`
        times that without a vehicle_status."""
        if self._keepalive_due and self.transport is not None:
            self._send_keepalive()
        st, timeout = self.status, self.cfg.link_timeout
        wall = self.wall()
        if self.transport is not None and wall >= self._next_writer_check:
            self._next_writer_check = wall + WRITER_CHECK_PERIOD
            self._check_motor_writers(self.transport.other_writers(topics.ACTUATOR_MOTORS))
            self._check_topic_names(self.transport.other_topics())
        if not st.connected:
            return
        if wall - self._last_sample_wall > timeout:
            self._lose(f"no sample from PX4 for {timeout:.1f} s")
        elif wall - self._last_status_wall > STATUS_STALE_FACTOR * timeout:
            self._lose(
                f"no vehicle_status for {STATUS_STALE_FACTOR * timeout:.1f} s "
                "(other topics still arrive)"
            )

    def _check_motor_writers(self, n: int) -> None:
        """A "warning" event whenever the number of other writers of actuator_motors changes.

        PX4's bridge takes every ActuatorMotors sample of every writer into uORB, and the
        outputs follow the newest: a second writer's commands interleave with this backend's
        and nothing on the vehicle refuses them. The backend cannot silence it; it says so
        (while it lasts, and when it ends) and keeps flying, since stopping its own stream
        would leave the motors to the other writer alone."""
        if n == self.counters.other_motor_writers:
            return
        self.counters.other_motor_writers = n
        if n:
            why = (f"{n} other DDS writer(s) of actuator_motors on this domain: PX4 applies "
                   "their commands too (newest wins)")  # fmt: skip
        else:
            why = "no other DDS writer of actuator_motors any more"
        self._events.append(AutopilotEvent("warning", why))

    def _check_topic_names(self, published: set[str]) -> None:
        """A "warning" event, once for each name, when someone publishes a topic this backend
        reads under another name while no writer matches the name read here: PX4's topic,
        named by another release (another ``_v<N>``) or another client namespace. Nothing of
        that topic would ever arrive, so the link would look dead, or acks would never come;
        the event names both topics and the keys that choose the name here. (Other vehicles'
        namespaces on the same domain say nothing while this vehicle's own topic arrives.)"""
        tr, names = self.transport, sorted(published)
        for key in list(tr.readers):  # the topics read (a dropped one is not)
            ours = tr.topic_names[key]
            pattern = _other_names(ours)
            if pattern is None:
                continue
            others = [n for n in names if n != ours and pattern.fullmatch(n)]
            others = [n for n in others if n not in self._name_warnings]
            if not others or tr.matched(key):
                continue
            for name in others:
                self._name_warnings.add(name)
                self._events.append(AutopilotEvent("warning", (
                    f"{name} is published, but {key} is read here as {ours} (autopilot."
                    f"px4_version {self.cfg.release}, autopilot.namespace "
                    f"{self.cfg.namespace!r}): set them to the vehicle's PX4 release and client "
                    "namespace"
                )))  # fmt: skip

    def _lose(self, why: str) -> None:
        self.status.connected = False
        self.counters.heartbeat_losses += 1
        self._requested.clear()
        self._rates = None
        self._next_keepalive_wall = -math.inf
        self._last_attitude_us = -1  # PX4 may have rebooted meanwhile
        self._px4_time.reset()
        self._px4_clock = None
        self._events.append(AutopilotEvent("lost", why))

    def drain_events(self) -> list[AutopilotEvent]:
        ev, self._events = self._events, []
        return ev

    def last_ack(self, command: int) -> CommandAck | None:
        return self._acks.get(command)

    def watch_outputs(self, message: str, rate_hz: float) -> None:
        """Shadow mode, before :meth:`open`: read and keep the ``actuator_outputs`` samples
        (``message`` and ``rate_hz`` are MAVLink's: over DDS the topic comes at the rate the
        bridge publishes it)."""
        self._watch_outputs = True

    def take_outputs(self) -> list[MotorOutputs]:
        """The motor outputs received since the last call, oldest first."""
        out, self._outputs = self._outputs, []
        return out

    # -- send ----------------------------------------------------------------------------------
    def _write(self, topic: str, sample: Any) -> bool:
        try:
            self.transport.write(topic, sample)
        except Exception as exc:  # a DDS write error must not take the loop down
            self.counters.write_errors += 1
            log.warning("DDS write of %s failed: %s", topic, exc)
            return False
        self.counters.sent += 1
        return True

    def send_motors(self, cmd: MotorCommand) -> None:
        """ActuatorMotors of ``cmd``; when the OffboardControlMode keep-alive is due, it goes
        out at the next :meth:`housekeeping` (between cycles, after the motors: nothing is
        written between an attitude and its motors, and in lockstep the motors' arrival is
        what steps PX4)."""
        tr = self.transport
        if tr is None or self.read_only:
            return
        self._write("actuator_motors", tr.new("actuator_motors", control=self._controls(cmd)))
        wall = self._keepalive_clock()
        if wall >= self._next_keepalive_wall:
            self._keepalive_due = True
            due = self._next_keepalive_wall + KEEPALIVE_PERIOD  # on the grid, unless late
            self._next_keepalive_wall = due if due > wall else wall + KEEPALIVE_PERIOD

    def _send_keepalive(self) -> None:
        self._keepalive_due = False
        mode = self.transport.new("offboard_control_mode", direct_actuator=True)
        if self._write("offboard_control_mode", mode):
            self.counters.keepalives += 1

    def _controls(self, cmd: MotorCommand) -> list[float]:
        if self._motor_slots is None:
            self._motor_slots = len(self.transport.types["actuator_motors"]().control)
        return motor_controls(cmd, self._motor_slots)

    def _keepalive_clock(self) -> float:
        """The keep-alive's time: PX4's (the service clock) in lockstep, where the simulation
        runs faster than the wall clock and checks COM_OF_LOSS_T on its own time; else wall."""
        return self.clock.now() if self.clock.lockstep else self.wall()

    def send_position(self, sample: PositionSample, reset_counter: int) -> None:
        """``vehicle_visual_odometry`` of a mocap ``sample`` the flight core accepted, with
        ``autopilot.forward_mocap``; ``reset_counter`` counts the discontinuities of the mocap
        stream so far (sent modulo 256).

        Sent when ``sample.t`` (service time, s) has reached the forwarding grid of
        1 / ``forward_mocap_rate`` s (else ``positions_skipped``), and PX4's clock is known from
        an attitude (else ``positions_unmapped``); see the module docstring for the time."""
        tr = self.transport
        if tr is None or self.read_only or not self.cfg.forward_mocap:
            return
        if sample.t + RATE_EPS < self._next_position_t:
            self.counters.positions_skipped += 1
            return
        ref = self._px4_clock
        sample_us = 0 if ref is None else ref[1] + round((sample.t - ref[0]) * 1e6)
        if sample_us <= 0:
            self.counters.positions_unmapped += 1
            return
        period = 1.0 / self.cfg.forward_mocap_rate
        due = self._next_position_t + period  # on the grid, unless a gap left it behind
        self._next_position_t = due if due > sample.t + RATE_EPS else sample.t + period
        msg = visual_odometry(tr.types["vehicle_visual_odometry"], sample, sample_us,
                              reset_counter, self._position_variance)  # fmt: skip
        if self._write("vehicle_visual_odometry", msg):
            self.counters.positions_sent += 1

    def request(self, req: ArmRequest | ModeRequest | ParamRequest) -> None:
        """VEHICLE_CMD_COMPONENT_ARM_DISARM or VEHICLE_CMD_DO_SET_MODE (OFFBOARD).  A
        :class:`ParamRequest` is answered at once with "params_unavailable": PX4's uXRCE-DDS
        client publishes and subscribes the uORB topics of its ``dds_topics.yaml`` only, and
        no parameter topic or service is among them (docs/px4-dds.md)."""
        if isinstance(req, ParamRequest):
            self._events.append(AutopilotEvent("params_unavailable", PARAMS_UNAVAILABLE))
        elif isinstance(req, ArmRequest):
            self._command(CMD_ARM_DISARM, 1.0 if req.arm else 0.0, ARM_FORCE if req.force else 0.0)
        else:
            self._command(CMD_DO_SET_MODE, CUSTOM_MODE_ENABLED, OFFBOARD_MAIN_MODE)

    def _command(self, command: int, param1: float, param2: float) -> None:
        tr = self.transport
        if tr is None or self.read_only:
            return
        sample = tr.new(
            "vehicle_command",
            param1=param1,
            param2=param2,
            command=command,
            target_system=self.link.target_system,
            target_component=self.link.target_component,
            source_system=self.link.system_id,
            source_component=self.link.component_id,
            from_external=True,
        )
        self._acks.pop(command, None)
        self._requested[command] = (param1, param2)
        self._write("vehicle_command", sample)


def motor_controls(cmd: MotorCommand, size: int) -> list[float]:
    """ActuatorMotors ``control`` of ``cmd``: ``size`` values, each motor's command clamped to
    0..1 (a non-finite one: 0), NaN for every motor while ``cmd.stopped`` and for the motors
    beyond ``cmd.controls``."""
    out = [_NAN] * size
    if cmd.stopped:
        return out
    for i, c in enumerate(cmd.controls[:size]):
        c = float(c)
        out[i] = min(1.0, max(0.0, c)) if math.isfinite(c) else 0.0
    return out


def visual_odometry(
    cls: type, sample: PositionSample, sample_us: int, reset_counter: int, variance: float
) -> Any:
    """The VehicleOdometry (type ``cls``) PX4's EKF2 reads as external vision from a mocap
    position ``sample`` (world north, west, up, m) taken at ``sample_us`` (PX4's clock, us).

    ``timestamp`` 0 (PX4: its time of reception), ``pose_frame`` NED, ``position`` NED (m);
    ``q`` NaN (the mocap stream carries no orientation here: EKF2 then fuses no EV yaw),
    ``velocity`` and ``angular_velocity`` NaN with ``velocity_frame`` unknown (not measured);
    ``position_variance`` ``variance`` (m^2) on each axis (NaN: EKF2 uses EKF2_EVP_NOISE),
    ``orientation_variance`` and ``velocity_variance`` NaN; ``reset_counter`` modulo 256;
    ``quality`` :data:`MOCAP_QUALITY`."""
    return cls(
        timestamp=0,
        timestamp_sample=int(sample_us),
        pose_frame=POSE_FRAME_NED,
        position=list(ctrl_to_ned((sample.x, sample.y, sample.z))),
        q=[_NAN] * 4,
        velocity_frame=VELOCITY_FRAME_UNKNOWN,
        velocity=[_NAN] * 3,
        angular_velocity=[_NAN] * 3,
        position_variance=[variance] * 3,
        orientation_variance=[_NAN] * 3,
        velocity_variance=[_NAN] * 3,
        reset_counter=reset_counter % 256,
        quality=MOCAP_QUALITY,
    )


def _describe(armed: bool, nav_state: int) -> str:
    return f"{'armed' if armed else 'disarmed'}, nav_state {nav_state}"
