"""The service's offboard sequence: a pure state machine over plain data, times passed in.

Wait for the autopilot's HEARTBEAT -> stream idle setpoints (c = 0) -> after
:data:`OFFBOARD_WARMUP` s, DO_SET_MODE OFFBOARD, retried every :data:`RETRY` s until the
autopilot reports it (``auto_offboard``; else the pilot switches) -> arm (``auto_arm``; else wait
for the pilot) -> ``core.takeoff`` (``auto_takeoff``; else a ``takeoff`` command) -> hover.
``adapt_after`` / ``land_after`` count from take-off; after the touchdown the vehicle is disarmed,
and with ``exit_when_landed`` the service ends.  Before any OFFBOARD request, arming or take-off
the shell may hold the sequence until the autopilot's rotor layout has been compared with the
estimate (:meth:`~Sequence.wait_for_geometry`, :meth:`~Sequence.geometry_checked`,
:class:`~companion.core.vehicle_check.GeometryCheck`): a mismatch refuses to fly for the run.
After an unclean end of the previous run (``hold``) none of it happens by itself: idle on the
ground until a ``takeoff`` command.  It never requests OFFBOARD while the autopilot flies the
vehicle (armed, mocap above the airborne altitude), and withholds the setpoint stream while the
autopilot is armed with the vehicle possibly in the air and not flown by the core, in OFFBOARD or
in any other mode: the idle stream would stop the motors, and with it streaming the autopilot
would take a switch (back) to OFFBOARD and apply it.

:class:`Sequence` is driven by the shell: :meth:`~Sequence.step` once per control cycle with the
service clock ``t`` and a monotonic wall time ``wall`` (both seconds), the autopilot's state as
last reported (:class:`AutopilotView`) and the :class:`~companion.core.flight.FlightCore`, which
it commands directly (take-off, land, adaptation, motors off).  Every method returns the
:data:`Action` list the shell performs in order: link commands (:class:`SetOffboard`,
:class:`Arm`), :class:`Phase` changes, :class:`Log` lines and :class:`Exit`.  Its decisions are
events of the core (``core.events``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal, Protocol

from companion.core.commands import Command, airborne, disarm_refusal
from companion.core.config_loader import check_path, check_positive
from companion.core.errors import ConfigError
from companion.core.flight import FLYING, Event, FlightCore, Mode
from companion.core.spinup import SpinUpVerdict
from companion.core.vehicle_check import GeometryVerdict

OFFBOARD_WARMUP = 1.2  # s of idle setpoints before asking for OFFBOARD (PX4 wants ~1 s > 2 Hz)
RETRY = 0.5  # s (service clock) between mode / arm / disarm attempts
#: s (service clock) from this run's first OFFBOARD or arming request until both are given up
#: unless the autopilot confirmed them: a vehicle must not arm by itself long after it was
#: refused, once whatever refused it (a person at the vehicle) has changed; PX4 refuses arming
#: for a few seconds after boot while its estimator converges
READY_TIMEOUT = 30.0
DISARM_WAIT = 5.0  # s (wall) to wait for a disarm to be confirmed before exiting anyway


@dataclass(frozen=True)
class SequenceConfig:
    """What the service does on its own after the link is up.

    ``auto_arm`` and ``auto_takeoff`` are off by default: the vehicle flies on an operator's
    ``takeoff`` command.  Whatever they say, a start after an unclean end of the previous run
    (a crash, ``kill -9``, the watchdog, an exit in the air) waits on the ground for a
    ``takeoff`` command; ``run_state`` is the file that tells (:mod:`companion.service.run_state`;
    relative: under ``$STATE_DIRECTORY``, else the working directory).
    """

    auto_offboard: bool = True  # switch to OFFBOARD after streaming idle setpoints
    auto_arm: bool = False  # arm once in OFFBOARD; False: wait for the pilot or a takeoff command
    auto_takeoff: bool = False  # take off once armed in OFFBOARD; False: on a takeoff command
    adapt_after: float = -1.0  # s after take-off to enable adaptation; < 0: only on command
    land_after: float = -1.0  # s after take-off to land; < 0: hover until told
    exit_when_landed: bool = False  # end the process after landing (experiments, tests)
    shutdown_timeout: float = 30.0  # s: SIGINT/SIGTERM lands and disarms within this, then exits
    run_state: str = "run-state.json"
    #: refuse to fly when the autopilot's rotor layout (CA_ROTOR*) cannot be read (no answer,
    #: a mixer-based PX4 v1.13, the DDS backend); false: a warning, and the flight goes on
    #: unchecked; a layout that differs from [estimate] refuses either way
    #: (docs/vehicle-bring-up.md)
    require_autopilot_geometry: bool = False

    def validate(self, prefix: str = "sequence") -> None:
        for name in ("adapt_after", "land_after"):
            if not math.isfinite(getattr(self, name)):
                raise ConfigError(f"{prefix}.{name}", "must be finite")
        check_positive(f"{prefix}.shutdown_timeout", self.shutdown_timeout)
        check_path(f"{prefix}.run_state", self.run_state)


class AutopilotView(Protocol):
    """What the sequence reads of the autopilot (its latest HEARTBEAT, on the service clock)."""

    connected: bool
    armed: bool
    offboard: bool
    last_heartbeat_t: float  # s, service clock

    def describe(self) -> str: ...


@dataclass(frozen=True)
class SetOffboard:
    """Send DO_SET_MODE OFFBOARD."""


@dataclass(frozen=True)
class Arm:
    """Send COMPONENT_ARM_DISARM (``force``: MAVLink's force flag, a disarm in the air)."""

    arm: bool
    force: bool = False


@dataclass(frozen=True)
class Phase:
    """The sequence entered a new phase (the shell logs it and reports it as status)."""

    text: str


@dataclass(frozen=True)
class Log:
    """A line for the service's log."""

    level: Literal["info", "warning", "critical"]
    text: str


@dataclass(frozen=True)
class Exit:
    """End the service with exit status ``code``."""

    code: int = 0


Action = SetOffboard | Arm | Phase | Log | Exit


@dataclass
class SequenceState:
    """Where the sequence is (see the module docstring)."""

    want_flight: bool = True  # get OFFBOARD + armed
    takeoff_pending: bool = False
    takeoff_z: float | None = None
    commanded: bool = False  # an operator asked: switch / arm even without auto_*
    #: why this start waits on the ground for a take-off command (the previous run ended
    #: uncleanly or in the air); None: the sequence's auto_* apply
    hold: str | None = None
    stream_since: float | None = None  # s, service clock: idle stream start on this link
    next_mode_try: float = 0.0
    next_arm_try: float = 0.0
    #: s, service clock: the first OFFBOARD or arming request of the current attempt
    ready_since: float | None = None
    disarm_wanted: bool = False
    disarm_force: bool = False  # a forced disarm in the air: MAVLink's force flag, motors at 0
    takeoff_t: float | None = None
    adapt_done: bool = False
    land_done: bool = False
    flown: bool = False
    stop_requested: int = 0  # stop requests (signals) received
    stop_deadline: float | None = None  # s, wall
    landed_wall: float | None = None  # s, wall: the touchdown
    autopilot_armed: bool = False  # armed in the autopilot's last HEARTBEAT seen by step()
    #: why the setpoint stream is withheld (the autopilot flies the vehicle in OFFBOARD)
    withhold: str | None = None
    #: the failed lift-off check already acted on (the core's ``liftoff_failure``)
    liftoff_failure: SpinUpVerdict | None = None
    #: the crash already acted on (the core's ``crash``: a tumble or a ground contact)
    crash: str | None = None
    phase: str = "waiting for the autopilot"
    #: the shell reads the autopilot's rotor layout: no OFFBOARD, arming or take-off yet
    geometry_wait: bool = False
    #: why this run does not fly at all (the autopilot's layout is not the estimate's)
    refusal: str | None = None


class Sequence:
    """The offboard sequence of one service run; ``hold``: the restart hold's reason."""

    def __init__(self, cfg: SequenceConfig, hold: str | None = None) -> None:
        self.cfg = cfg
        if hold is None:
            self.state = SequenceState(takeoff_pending=cfg.auto_takeoff)
        else:
            self.state = SequenceState(want_flight=False, hold=hold)
        self._out: list[Action] = []

    # -- helpers -------------------------------------------------------------------------
    def _phase(self, text: str) -> None:
        if text != self.state.phase:
            self.state.phase = text
            self._out.append(Phase(text))

    def _done(self) -> list[Action]:
        out, self._out = self._out, []
        return out

    @staticmethod
    def _event(core: FlightCore, t: float, kind: str, detail: str) -> None:
        core.events.append(Event(t, kind, detail))

    # -- the link ------------------------------------------------------------------------
    def link_up(self, reconnect: bool) -> list[Action]:
        """The autopilot's HEARTBEAT arrived (``reconnect``: not for the first time)."""
        seq = self.state
        seq.stream_since = seq.ready_since = None
        if reconnect:
            seq.want_flight = seq.takeoff_pending = False
            self._phase("reconnected: on the ground, streaming idle (take-off on command)")
        elif seq.hold is not None:
            self._phase("link up: holding on the ground after an unclean end of the "
                        "previous run (take-off on command)")  # fmt: skip
        else:
            self._phase("link up: streaming idle setpoints")
        return self._done()

    def link_lost(self, t: float, core: FlightCore) -> list[Action]:
        """The autopilot's HEARTBEAT is lost: the core stops (the autopilot's failsafe acts)."""
        if core.mode in FLYING:
            core.stop_motors(t, "autopilot link lost")
        self.state.want_flight = self.state.takeoff_pending = False
        self._phase("autopilot link lost: waiting for it to return")
        return self._done()

    # -- the autopilot's rotor geometry ---------------------------------------------------
    def wait_for_geometry(self) -> None:
        """Hold OFFBOARD, arming and take-off until :meth:`geometry_checked`."""
        self.state.geometry_wait = True

    def geometry_checked(
        self, t: float, core: FlightCore, verdict: GeometryVerdict
    ) -> list[Action]:
        """The :class:`~companion.core.vehicle_check.GeometryCheck`'s verdict: a refusing one
        (a mismatch; no answer with ``require_autopilot_geometry``) stops the sequence for the
        run, a ``takeoff`` command then replies with it; otherwise the sequence goes on."""
        seq = self.state
        seq.geometry_wait = False
        self._event(core, t, "geometry", verdict.text)
        if verdict.refuse:
            seq.refusal = verdict.text
            seq.want_flight = seq.takeoff_pending = False
            self._out.append(Log("critical", f"not flying: {verdict.text}"))
            self._phase(f"refusing to fly: {verdict.text}")
        else:
            level = "info" if verdict.status == "match" else "warning"
            self._out.append(Log(level, verdict.text))
        return self._done()

    # -- one control cycle ---------------------------------------------------------------
    def step(self, t: float, wall: float, ap: AutopilotView, core: FlightCore) -> list[Action]:
        """The sequence's part of a control cycle at service time ``t`` (before core.step)."""
        seq, sc = self.state, self.cfg
        if not ap.connected:
            return self._done()
        if seq.stream_since is None:
            seq.stream_since = t
        flying = core.mode in FLYING
        if core.crash is not None and core.crash is not seq.crash:
            self._crashed(t, wall, core)  # before the stream check: a forced disarm streams
        self._check_idle_stream(t, ap.armed and not flying, core)
        fresh = seq.takeoff_t is not None and ap.last_heartbeat_t > seq.takeoff_t
        if flying and fresh and not (ap.offboard and ap.armed):
            self._autopilot_took_over(t, ap, core)
            return self._done()
        if core.liftoff_failure is not None and core.liftoff_failure is not seq.liftoff_failure:
            self._liftoff_failed(t, wall, core)
        if seq.autopilot_armed and not ap.armed and not flying:
            self._disarmed_on_the_ground(t, core)
        seq.autopilot_armed = ap.armed
        if seq.flown and core.mode is Mode.LANDED and seq.landed_wall is None:
            seq.landed_wall = wall
            seq.disarm_wanted = True
            seq.want_flight = False
            self._phase("landed: disarming")
        if seq.want_flight and not flying:
            self._get_ready(t, ap, core)
        if flying and seq.takeoff_t is not None:
            since = t - seq.takeoff_t
            if 0 <= sc.adapt_after <= since and not seq.adapt_done:
                seq.adapt_done = True
                core.set_adaptation(t, True)
            if 0 <= sc.land_after <= since and not seq.land_done:
                seq.land_done = True
                core.land(t)
                self._phase("landing (sequence.land_after)")
        if seq.disarm_wanted and t >= seq.next_arm_try:
            if ap.armed:
                self._out.append(Arm(False, force=seq.disarm_force))
                seq.next_arm_try = t + RETRY
            else:
                seq.disarm_wanted = seq.disarm_force = False
        return self._done()

    def _check_idle_stream(self, t: float, armed_not_flown: bool, core: FlightCore) -> None:
        """Withhold the setpoint stream while the autopilot is armed, the core does not fly and
        the vehicle is (or may be: no position yet) in the air, whatever the autopilot's mode:
        a restart during a flight, or the autopilot (its failsafe, or a pilot) flying the
        vehicle after it left OFFBOARD.  Our idle commands would stop its motors, in OFFBOARD
        at once, and in another mode as soon as it switched (back) to OFFBOARD, which a live
        stream lets it do; without a stream it refuses OFFBOARD, and in OFFBOARD its
        offboard-loss failsafe takes over.  It also holds the sequence on the ground: after
        that landing only a ``takeoff`` command flies again."""
        seq = self.state
        why = None
        if armed_not_flown and not seq.disarm_force:  # forced: the motors are to stop
            why = "no mocap position yet" if core.positions.t is None else airborne(core, t)
        if (why is None) != (seq.withhold is None):
            if why is not None:
                text = (
                    f"autopilot armed, the vehicle may be in the air ({why}) and not flown by "
                    "us: setpoint stream withheld, the autopilot is in charge (it cannot switch "
                    "to OFFBOARD without the stream)"
                )
                self._event(core, t, "failsafe", text)
                self._phase(f"the autopilot flies the vehicle ({why}): setpoint stream withheld")
                seq.want_flight = seq.takeoff_pending = False
                seq.hold = seq.hold or f"the autopilot had the vehicle armed in the air ({why})"
            else:
                self._event(core, t, "failsafe", "vehicle on the ground: setpoint stream resumed")
                self._phase("on the ground, streaming idle: holding on the ground (take-off on "
                            "command)")  # fmt: skip
        seq.withhold = why

    def _get_ready(self, t: float, ap: AutopilotView, core: FlightCore) -> None:
        seq, sc = self.state, self.cfg
        blocked = self._blocked()
        refused = core.takeoff_refusal(t)
        if blocked is not None:
            self._phase(blocked)
        elif refused is not None:  # neither OFFBOARD, arming nor a take-off: given up
            self._give_up(t, core, refused)
        elif not ap.offboard:
            up = airborne(core, t) if ap.armed else None
            if up is not None:  # OFFBOARD now would hand the motors our idle (zero) stream
                self._phase(f"the autopilot flies the vehicle ({up}): not taking over")
            elif not (sc.auto_offboard or seq.commanded):
                self._phase("streaming idle: waiting for the pilot to select OFFBOARD")
            elif t - seq.stream_since >= OFFBOARD_WARMUP and t >= seq.next_mode_try:
                if self._requests_given_up(t, core, "OFFBOARD"):
                    return
                self._phase("requesting OFFBOARD")
                self._out.append(SetOffboard())
                seq.next_mode_try = t + RETRY
        elif not ap.armed:
            if not (sc.auto_arm or seq.commanded):
                seq.ready_since = None  # OFFBOARD confirmed, and nothing else of ours asked
                self._phase("OFFBOARD: waiting for the pilot to arm")
            elif t >= seq.next_arm_try:
                if self._requests_given_up(t, core, "arming"):
                    return
                self._phase("OFFBOARD: arming")
                self._out.append(Arm(True))
                seq.next_arm_try = t + RETRY
        else:
            seq.ready_since = None  # OFFBOARD and armed: confirmed
            if seq.takeoff_pending:
                self._try_takeoff(t, core)
            else:
                self._phase("armed in OFFBOARD: on the ground, take-off on command")

    def _requests_given_up(self, t: float, core: FlightCore, what: str) -> bool:
        """Before an OFFBOARD or arming request: True (and the attempt ended, on the ground
        until a ``takeoff`` command) once :data:`READY_TIMEOUT` has passed since the attempt's
        first request without the autopilot confirming OFFBOARD and arming."""
        seq = self.state
        if seq.ready_since is None:
            seq.ready_since = t
            return False
        if t - seq.ready_since <= READY_TIMEOUT:
            return False
        why = (f"the autopilot did not confirm {what} within {READY_TIMEOUT:g} s of the first "
               "request: requests stopped, take-off on command")  # fmt: skip
        self._out.append(Log("warning", why))
        self._event(core, t, "refused", why)
        seq.want_flight = seq.takeoff_pending = seq.commanded = False
        seq.ready_since = None
        self._phase(f"{what} not confirmed: on the ground, take-off on command")
        return True

    def _liftoff_failed(self, t: float, wall: float, core: FlightCore) -> None:
        """The core's lift-off check stopped the motors: disarm, and fly again only on a
        ``takeoff`` command (after the layout is fixed); with ``exit_when_landed`` the service
        then ends with status 1."""
        seq = self.state
        seq.liftoff_failure = core.liftoff_failure
        seq.want_flight = seq.takeoff_pending = seq.commanded = False
        seq.disarm_wanted = True
        seq.next_arm_try = t
        seq.landed_wall = wall
        self._out.append(Log("critical", "lift-off check failed, motors stopped: "
                             f"{core.liftoff_failure.reason}"))  # fmt: skip
        self._phase("lift-off check failed: motors stopped, disarming (fix the layout; "
                    "take-off on command)")  # fmt: skip

    def _unhandled_stop(self, core: FlightCore) -> str | None:
        """A crash or a failed lift-off check of the core that :meth:`step` has not acted on
        yet (a take-off now would erase it before it is logged and disarmed), else None."""
        seq = self.state
        unseen_crash = core.crash is not None and core.crash is not seq.crash
        failure = core.liftoff_failure
        if unseen_crash or (failure is not None and failure is not seq.liftoff_failure):
            return core.motors_stopped_by
        return None

    def _crashed(self, t: float, wall: float, core: FlightCore) -> None:
        """The core's tumble or ground-contact failsafe stopped the motors: disarm, forced (the
        vehicle may be in the air, and the autopilot must neither fly on nor take over: its own
        modes cannot fly a pass-through mixer; on the ground PX4 may still think it flies), with
        the idle stream kept up; fly again only on a ``takeoff`` command; with
        ``exit_when_landed`` the service then ends with status 1."""
        seq = self.state
        seq.crash = core.crash
        seq.want_flight = seq.takeoff_pending = seq.commanded = False
        seq.disarm_wanted = True
        seq.disarm_force = True  # PX4 refuses a plain disarm while it may think it flies
        seq.next_arm_try = t
        seq.landed_wall = wall
        self._out.append(Log("critical", f"crashed, motors stopped: {core.crash}"))
        self._phase("crashed: motors stopped, disarming (take-off on command)")

    def _disarmed_on_the_ground(self, t: float, core: FlightCore) -> None:
        """The autopilot disarmed the vehicle on the ground, unasked (PX4's COM_DISARM_PRFLT: no
        take-off within its timeout after arming; or a pilot).  With no take-off pending the
        sequence does not arm it again by itself -- that would be an arm / disarm cycle every
        few seconds -- and waits for a ``takeoff`` command; a pending take-off (auto_takeoff
        refused so far, e.g. stale sensors) may still arm with auto_arm."""
        seq = self.state
        if seq.disarm_wanted or not seq.want_flight or seq.takeoff_pending:
            return
        seq.want_flight = seq.commanded = False
        self._event(core, t, "autopilot", "disarmed on the ground by the autopilot: take-off on "
                    "command")  # fmt: skip
        self._phase("disarmed by the autopilot on the ground: arm and take off on command")

    def _give_up(self, t: float, core: FlightCore, why: str) -> None:
        """The battery or the fence refuses the flight: no OFFBOARD, arming or take-off, and
        none later by itself (a resting battery recovers, a vehicle carried into the arena
        would take off in someone's hands): only a ``takeoff`` command flies."""
        seq = self.state
        seq.want_flight = seq.takeoff_pending = seq.commanded = False
        seq.ready_since = None
        self._out.append(Log("warning", f"not flying: {why}"))
        self._event(core, t, "refused", f"not flying: {why}; take-off on command")
        self._phase(f"not flying: {why} (take-off on command)")

    def _blocked(self) -> str | None:
        """Why the sequence may not request OFFBOARD, arm or take off now (None: it may)."""
        if self.state.refusal is not None:
            return f"refusing to fly: {self.state.refusal}"
        if self.state.geometry_wait:
            return "reading the autopilot's rotor geometry"
        return None

    def _try_takeoff(self, t: float, core: FlightCore) -> tuple[bool, str]:
        seq = self.state
        if seq.refusal is not None:
            return False, f"take-off refused: {seq.refusal}"
        up = airborne(core, t)
        if up is not None:  # a take-off from the air would take over the autopilot's flight
            self._phase(f"the autopilot flies the vehicle ({up}): not taking over")
            return False, f"take-off refused: the vehicle is in the air ({up})"
        if not core.takeoff(t, seq.takeoff_z):  # (the battery and the fence: judged before)
            return False, f"take-off refused (mode {core.mode.value}, sensors not fresh?)"
        seq.takeoff_pending = False
        seq.takeoff_t = t
        seq.adapt_done = seq.land_done = False
        seq.flown = True
        seq.landed_wall = None
        seq.liftoff_failure = seq.crash = None
        self._phase("flying")
        return True, "taking off"

    def _autopilot_took_over(self, t: float, ap: AutopilotView, core: FlightCore) -> None:
        if not ap.armed and core.autopilot_landed(
            t, f"autopilot detected the landing ({ap.describe()})"
        ):
            return  # a normal end of a landing (PX4 disarms on touchdown): the core is landed
        why = f"autopilot left offboard control ({ap.describe()}): its failsafe is in charge"
        self._out.append(Log("warning", why))
        core.stop_motors(t, why)
        self.state.want_flight = self.state.takeoff_pending = False
        self._check_idle_stream(t, ap.armed, core)  # in this cycle: not one idle command out
        if self.state.withhold is None:
            self._phase("autopilot in charge: on the ground, streaming idle")

    # -- commands ------------------------------------------------------------------------
    def takeoff(
        self, t: float, z: float | None, ap: AutopilotView, core: FlightCore
    ) -> tuple[bool, str, list[Action]]:
        """A ``takeoff`` command (range-checked by the caller): (accepted, reply, actions)."""
        seq = self.state
        if core.mode in FLYING:
            return False, f"already flying (mode {core.mode.value})", self._done()
        if not ap.connected:
            return False, "no autopilot link", self._done()
        if seq.refusal is not None:
            return False, f"take-off refused: {seq.refusal}", self._done()
        unseen = self._unhandled_stop(core)
        if unseen is not None:  # the next cycle logs it and disarms; a take-off after that
            return False, f"take-off refused: the motors were just stopped ({unseen})", \
                self._done()  # fmt: skip
        refused = core.takeoff_refusal(t)
        if refused is not None:
            return False, f"take-off refused: {refused}", self._done()
        up = airborne(core, t)
        if up is not None:
            return False, f"take-off refused: the vehicle is in the air ({up}) under the "\
                "autopilot's control; land it first", self._done()  # fmt: skip
        if seq.hold is not None:
            self._out.append(Log("warning", f"restart hold cleared by a takeoff command "
                                 f"({seq.hold})"))  # fmt: skip
            self._event(core, t, "restart", "hold cleared by a takeoff command")
            seq.hold = None
        seq.want_flight = seq.takeoff_pending = seq.commanded = True
        seq.disarm_wanted = seq.disarm_force = False
        seq.takeoff_z = z
        seq.ready_since = None  # a new attempt
        if seq.geometry_wait:
            return True, "reading the autopilot's rotor geometry; take-off follows", self._done()
        if ap.offboard and ap.armed:
            ok, message = self._try_takeoff(t, core)
            return ok, message, self._done()
        return True, "switching to OFFBOARD and arming; take-off follows", self._done()

    def disarm(self, t: float, cmd: Command, core: FlightCore) -> tuple[str | None, list[Action]]:
        """A ``disarm`` command: (its refusal or None, actions); the caller then applies it to
        the core (:func:`~companion.core.commands.apply_command`)."""
        refusal = disarm_refusal(core, t, cmd)
        if refusal is not None:
            return refusal, self._done()
        seq = self.state
        up = airborne(core, t)
        if up is not None:
            self._out.append(Log("critical", f"FORCED DISARM IN THE AIR commanded ({up})"))
        seq.disarm_force = up is not None
        seq.want_flight = seq.takeoff_pending = False
        seq.disarm_wanted = True
        seq.next_arm_try = t
        return None, self._done()

    # -- the end -------------------------------------------------------------------------
    def request_stop(self) -> None:
        """A stop request (SIGINT / SIGTERM); a second one stops at once."""
        self.state.stop_requested += 1

    def stopping(self, t: float, wall: float, ap: AutopilotView, core: FlightCore) -> list[Action]:
        """After a stop request: land (if flying) and disarm within ``shutdown_timeout`` s of
        wall time, then exit 0; past it, or on a second request, motors off and exit."""
        seq = self.state
        if seq.stop_deadline is None:
            seq.stop_deadline = wall + self.cfg.shutdown_timeout
            seq.want_flight = seq.takeoff_pending = False
            self._out.append(Log("info", "stop requested: landing and disarming (at most "
                                 f"{self.cfg.shutdown_timeout:.0f} s)"))  # fmt: skip
            self._event(core, t, "shutdown", "stop requested")
            if core.mode in (Mode.TAKEOFF, Mode.HOLD):
                core.land(t)
        flying = core.mode in FLYING
        armed = ap.connected and ap.armed
        if not flying and armed and not seq.disarm_wanted:
            seq.disarm_wanted = True
        if not flying and not armed:
            self._out.append(Exit(0))
        elif seq.stop_requested > 1 or wall > seq.stop_deadline:
            self._out.append(Log("warning", "stopping now: motors stopped, disarm sent"))
            core.stop_motors(t, "shutdown")
            self._out.append(Arm(False))
            self._out.append(Exit(0))
        return self._done()

    def exit_when_landed(self, wall: float, ap: AutopilotView) -> list[Action]:
        """With ``exit_when_landed``: exit once the landed vehicle is disarmed (or the link is
        gone), or :data:`DISARM_WAIT` s of wall time after the touchdown anyway."""
        seq = self.state
        if not self.cfg.exit_when_landed or seq.landed_wall is None:
            return self._done()
        disarmed = not ap.armed or not ap.connected
        if disarmed or wall - seq.landed_wall > DISARM_WAIT:
            if not disarmed:
                self._out.append(Log("warning", f"disarm not confirmed after {DISARM_WAIT:.0f} "
                                     "s; exiting anyway"))  # fmt: skip
            failed = seq.liftoff_failure is not None or seq.crash is not None
            self._phase("landed and disarmed: exiting (sequence.exit_when_landed)")
            self._out.append(Exit(1 if failed else 0))
        return self._done()
