"""The autopilot as the service sees it: one interface, a backend per protocol.

The service talks to an :class:`Autopilot` only.  What crosses it is plain data:

* in: :class:`~companion.core.measurements.AttitudeSample` (attitude and body rates, stamped
  with their arrival on the service clock) from :meth:`Autopilot.poll`; the
  :class:`AutopilotStatus` (link alive, armed, PX4 ``nav_state``); :class:`AutopilotEvent`
  (connected, lost, ack, mode, statustext, param, params_unavailable); :class:`CommandAck` per
  command;
* out: one :class:`MotorCommand` per control cycle; :class:`ArmRequest`, :class:`ModeRequest`
  and :class:`ParamRequest` (answered by "param" events, or one "params_unavailable"); each
  mocap :class:`~companion.core.measurements.PositionSample` the flight core accepted
  (:meth:`Autopilot.send_position`: PX4's own estimator over DDS, ``vehicle_visual_odometry``;
  nothing over MAVLink);
* in shadow mode (:mod:`companion.core.shadow`): :class:`MotorOutputs`, the motor outputs the
  autopilot applies itself, after :meth:`Autopilot.watch_outputs` (MAVLink: ACTUATOR_OUTPUT_STATUS
  or SERVO_OUTPUT_RAW; DDS: ``actuator_outputs``).

:func:`companion.autopilot.factory.make_autopilot` picks the backend from the ``[autopilot]`` table
(:class:`AutopilotConfig`):

* ``backend = "mavlink"`` (:mod:`companion.autopilot.mavlink_link`): PX4 v1.13 (or ``sitl
  serve``), per-motor commands as SET_ACTUATOR_CONTROL_TARGET;
* ``backend = "px4-dds"`` (:mod:`companion.autopilot.dds.backend`): PX4 v1.15 to v1.17 over
  uXRCE-DDS, per-motor commands as ActuatorMotors.

PX4 removed SET_ACTUATOR_CONTROL_TARGET with its actuator_controls interface (PX4-Autopilot
pull request 20837, "Remove actuator_controls interface"), so the MAVLink backend is refused
for PX4 v1.15 and later (docs/px4-dds.md).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from enum import Enum
from typing import Any, Literal, Protocol

from companion.core.errors import ConfigError
from companion.core.measurements import AttitudeSample, BatterySample, PositionSample

#: PX4's ``vehicle_status.nav_state`` of offboard control (NAVIGATION_STATE_OFFBOARD)
NAV_STATE_OFFBOARD = 14
#: ``nav_state`` before the autopilot has said anything
NAV_STATE_UNKNOWN = -1
#: PX4 main modes (``px4_custom_mode.h``) -> ``nav_state``, for the MAVLink backend's HEARTBEAT
_MAIN_MODE_NAV_STATE = {1: 0, 2: 1, 3: 2, 5: 10, 6: NAV_STATE_OFFBOARD, 7: 15}
#: PX4 AUTO sub modes (main mode 4) -> ``nav_state``
_AUTO_SUB_MODE_NAV_STATE = {2: 17, 3: 4, 4: 3, 5: 5, 6: 18, 8: 19, 9: 20, 10: 22}
MAVLINK_MAX_PX4 = "1.13"  # the newest PX4 release the MAVLink backend drives
#: the PX4 releases the DDS backend drives, one folder of message definitions each
#: (``companion/autopilot/dds/msg/v<release>``, :func:`~companion.autopilot.dds.messages.
#: supported_releases`)
DDS_RELEASES = ("1.15", "1.16", "1.17")
#: ``px4_version = "auto"`` over DDS (1.16 and 1.17 name and lay out every topic used alike)
DDS_DEFAULT = "1.16"
#: every value of ``[autopilot] px4_version``
PX4_VERSIONS = ("auto", MAVLINK_MAX_PX4, *DDS_RELEASES)


def dds_release(version: str | None, key: str) -> str:
    """``version`` (None: :data:`DDS_DEFAULT`) if the DDS backend drives that PX4 release; a
    ConfigError naming ``key`` otherwise."""
    release = DDS_DEFAULT if version is None else version
    if release not in DDS_RELEASES:
        raise ConfigError(key, f"px4-dds speaks PX4 {', '.join(DDS_RELEASES)}, not {release}")
    return release


def nav_state_of_custom_mode(custom_mode: int) -> int:
    """PX4's HEARTBEAT ``custom_mode`` (main mode in bits 16-23, sub mode in 24-31) as the
    ``vehicle_status.nav_state`` it stands for; :data:`NAV_STATE_UNKNOWN` for any other."""
    main, sub = (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF
    if main == 4:
        return _AUTO_SUB_MODE_NAV_STATE.get(sub, NAV_STATE_UNKNOWN)
    return _MAIN_MODE_NAV_STATE.get(main, NAV_STATE_UNKNOWN)


@dataclass
class AutopilotStatus:
    """The autopilot as its last status message described it.

    ``connected``: the link is alive; ``armed``; ``nav_state``: PX4's navigation state
    (:data:`NAV_STATE_OFFBOARD` = 14), :data:`NAV_STATE_UNKNOWN` until known;
    ``last_heartbeat_t``: the service time (s) at which the newest status message (HEARTBEAT,
    vehicle_status) arrived; ``battery`` the newest battery state (BATTERY_STATUS,
    battery_status; the worst warning of the batteries reported), None until one came.
    """

    connected: bool = False
    armed: bool = False
    nav_state: int = NAV_STATE_UNKNOWN
    last_heartbeat_t: float = -math.inf
    battery: BatterySample | None = None

    @property
    def offboard(self) -> bool:
        return self.nav_state == NAV_STATE_OFFBOARD

    def describe(self) -> str:
        arm = "armed" if self.armed else "disarmed"
        return f"{arm}, nav_state {self.nav_state}"


@dataclass(frozen=True, slots=True)
class AutopilotEvent:
    """Something the service may act on or log: ``kind`` is "connected", "lost", "ack"
    (``value`` the command), "refused" (the autopilot refused arming, disarming or OFFBOARD:
    ``detail`` says which and why in words, :func:`refusal`; ``value`` the command), "mode"
    (armed or mode changed), "statustext" (the autopilot's text), "warning" (a state
    of the link the operator must see), "param" (a parameter's value: ``detail`` its name,
    ``value`` the number, integers decoded) or "params_unavailable" (the backend cannot read
    parameters); ``detail`` a line of text."""

    kind: str
    detail: str
    value: float = math.nan


@dataclass(frozen=True, slots=True)
class MotorCommand:
    """One cycle's per-motor commands: ``controls[i]`` in 0..1 for motor i+1, computed at
    service time ``t`` (s).  ``stopped``: the motors are to stand still (the core is not
    flying); a backend that can say so (ActuatorMotors: NaN) does."""

    t: float
    controls: tuple[float, ...]
    stopped: bool = False


@dataclass(frozen=True, slots=True)
class MotorOutputs:
    """The motor outputs the autopilot applies, as it reports them: ``pwm[i]`` (us) of motor
    i+1, arrived at service time ``t`` (s)."""

    t: float
    pwm: tuple[float, ...]


@dataclass(frozen=True, slots=True)
class ArmRequest:
    """Arm (``arm=True``) or disarm; ``force`` skips the autopilot's checks (a disarm in the
    air)."""

    arm: bool
    force: bool = False


@dataclass(frozen=True, slots=True)
class ParamRequest:
    """Read the autopilot's parameters ``names`` (PX4 names, e.g. ``CA_ROTOR_COUNT``); each
    answer comes back as a "param" :class:`AutopilotEvent`, none for an unknown name."""

    names: tuple[str, ...]


class AutopilotMode(Enum):
    OFFBOARD = "offboard"


@dataclass(frozen=True, slots=True)
class ModeRequest:
    """Switch the autopilot to ``mode`` (PX4 OFFBOARD: nav_state 14)."""

    mode: AutopilotMode = AutopilotMode.OFFBOARD


@dataclass(frozen=True, slots=True)
class CommandAck:
    """The autopilot's answer to a command: PX4 / MAVLink ``command`` id, ``result``
    (0 = accepted: MAV_RESULT and VEHICLE_CMD_RESULT share their values), service time ``t``."""

    command: int
    result: int
    t: float

    @property
    def accepted(self) -> bool:
        return self.result == 0


#: MAV_RESULT / VEHICLE_CMD_RESULT (the same values) in words
RESULT_NAMES = {0: "ACCEPTED", 1: "TEMPORARILY_REJECTED", 2: "DENIED", 3: "UNSUPPORTED",
                4: "FAILED", 5: "IN_PROGRESS", 6: "CANCELLED"}  # fmt: skip
RESULT_IN_PROGRESS = 5
#: the commands whose refusal the service shows: what each asks for, in words
REQUEST_NAMES = {400: "arming or disarming", 176: "the OFFBOARD mode request"}


def refusal(command: int, result: int, params: Sequence[float] | None = None) -> str | None:
    """The refusal of an arm / disarm or mode ``command`` (``params``: its param1, param2 as
    sent) by the autopilot's ``result`` in words, e.g. "arming refused by the autopilot:
    TEMPORARILY_REJECTED (result 1)"; None if accepted, in progress, or another command."""
    if command not in REQUEST_NAMES or result in (0, RESULT_IN_PROGRESS):
        return None
    what = REQUEST_NAMES[command]
    if command == 400 and params is not None:
        what = "arming" if params[0] > 0.5 else "disarming"
    name = RESULT_NAMES.get(result, "unknown result")
    return f"{what} refused by the autopilot: {name} (result {result})"


class Counters(Protocol):
    """A backend's counters (a dataclass): :meth:`rejected` names the refused input."""

    def rejected(self) -> dict[str, int]: ...


class Autopilot(Protocol):
    """What the service uses of an autopilot backend.

    :meth:`poll` never blocks.  With :attr:`reads_late` the service reads once per cycle (each
    sample keeps its arrival time), else whenever :meth:`fileno` is readable, or, where that is
    None (input without a file descriptor, or no link open), after :meth:`wait`.
    :meth:`housekeeping` runs between cycles (liveness, retries, keep-alives).
    """

    status: AutopilotStatus
    counters: Any  # a dataclass with rejected() (Counters)
    #: perf_counter_ns() at the newest attitude coming in: read (lockstep) or arrival (realtime)
    last_attitude_ns: int

    @property
    def reads_late(self) -> bool: ...

    @property
    def endpoint(self) -> str: ...

    def open(self) -> bool: ...

    def close(self) -> None: ...

    def fileno(self) -> int | None: ...

    def wait(self, timeout: float) -> bool: ...

    def poll(self) -> list[AttitudeSample]: ...

    def housekeeping(self) -> None: ...

    def drain_events(self) -> list[AutopilotEvent]: ...

    def send_motors(self, cmd: MotorCommand) -> None: ...

    def send_position(self, sample: PositionSample, reset_counter: int) -> None: ...

    def request(self, req: ArmRequest | ModeRequest | ParamRequest) -> None: ...

    def last_ack(self, command: int) -> CommandAck | None: ...

    def watch_outputs(self, message: str, rate_hz: float) -> None:
        """Shadow mode, before :meth:`open`: collect the autopilot's motor outputs (MAVLink:
        from ``message``, ``actuator_output_status`` / ``servo_output_raw``, requested at
        ``rate_hz``; DDS: ``actuator_outputs``, at the bridge's rate)."""
        ...

    def take_outputs(self) -> list[MotorOutputs]:
        """The motor outputs received since the last call (empty unless watched)."""
        ...


@dataclass(frozen=True)
class AutopilotConfig:
    """The ``[autopilot]`` table: which backend, for which PX4 release.

    ``backend``: ``"mavlink"`` (the ``[link]`` table applies) or ``"px4-dds"``;
    ``px4_version``: the PX4 release, ``"auto"``: 1.13 for MAVLink, 1.16 for DDS; for DDS,
    ``namespace`` (PX4's ``uxrce_dds_client -n``, "" for none), ``domain_id`` (PX4's
    ``UXRCE_DDS_DOM_ID``) and ``link_timeout`` (s without any sample of PX4: link lost);
    ``forward_mocap``: hand each accepted mocap position to PX4's estimator
    (``vehicle_visual_odometry``, at most ``forward_mocap_rate`` Hz of sample time, position
    variance ``mocap_position_std`` squared, 0: not given), which the MAVLink backend does not do.
    """

    backend: Literal["mavlink", "px4-dds"] = "mavlink"
    px4_version: Literal["auto", "1.13", "1.15", "1.16", "1.17"] = "auto"
    namespace: str = ""
    domain_id: int = 0
    link_timeout: float = 1.5
    forward_mocap: bool = True
    forward_mocap_rate: float = 50.0
    mocap_position_std: float = 0.0

    @property
    def release(self) -> str:
        """The PX4 release, with the backend's default filled in."""
        if self.px4_version != "auto":
            return self.px4_version
        return MAVLINK_MAX_PX4 if self.backend == "mavlink" else DDS_DEFAULT

    def validate(self, prefix: str = "autopilot") -> None:
        if self.backend == "mavlink" and self.release != MAVLINK_MAX_PX4:
            raise ConfigError(
                f"{prefix}.backend",
                f'"mavlink" cannot drive PX4 {self.release}: PX4 removed '
                'SET_ACTUATOR_CONTROL_TARGET after v1.13; use backend = "px4-dds"',
            )
        if self.backend == "px4-dds":
            if self.release == MAVLINK_MAX_PX4:
                raise ConfigError(
                    f"{prefix}.px4_version",
                    f'"px4-dds" needs PX4 {", ".join(DDS_RELEASES)} (uXRCE-DDS), '
                    f"got {self.release}",
                )
            from companion.autopilot.dds.cyclone_config import check_domain_id
            from companion.autopilot.dds.topics import check_namespace

            try:
                check_domain_id(self.domain_id)
            except ConfigError as exc:
                raise ConfigError(f"{prefix}.domain_id", exc.reason) from None
            except ValueError as exc:
                raise ConfigError(f"{prefix}.domain_id", str(exc)) from None
            check_namespace(self.namespace)
        if not (0.2 <= self.link_timeout <= 60.0):
            raise ConfigError(
                f"{prefix}.link_timeout", f"must be in [0.2, 60] s, got {self.link_timeout}"
            )
        if not (1.0 <= self.forward_mocap_rate <= 500.0):
            raise ConfigError(
                f"{prefix}.forward_mocap_rate",
                f"must be in [1, 500] Hz, got {self.forward_mocap_rate}",
            )
        if not (0.0 <= self.mocap_position_std <= 1.0):
            raise ConfigError(
                f"{prefix}.mocap_position_std",
                f"must be in [0, 1] m (0: not given), got {self.mocap_position_std}",
            )
