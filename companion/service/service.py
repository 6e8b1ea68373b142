"""``companion run``: the 50 Hz flight service around :class:`~companion.core.flight.FlightCore`.

The thin I/O shell (docs/design.md, Architecture): the autopilot behind its interface
(:mod:`companion.autopilot.interface`: MAVLink or PX4's uXRCE-DDS bridge), the inputs read into
the core between cycles (:mod:`companion.service.inputs`: the link, the mocap receiver
:mod:`companion.service.mocap_receiver`, the local command socket
:mod:`companion.service.command_socket`), the run logs (:mod:`companion.service.run_logs`), the
run-state file (:mod:`companion.service.run_state`), the learned model
(:mod:`companion.service.learned_model`), shadow mode (:mod:`companion.service.shadow_mode`) and
hooks for telemetry and the systemd watchdog (:mod:`companion.service.hooks`).  The offboard
sequence is pure (:mod:`companion.core.sequence`): the service feeds it and performs the actions
it returns.  All of it runs in one thread; the core is called between I/O, never raced.

**Loop.**  ``clock.wait_until(next cycle, poll)`` blocks on the sockets (attitude samples go to
the core as they arrive), then one control cycle: commands, the sequence, ``core.step(t)``, one
SET_ACTUATOR_CONTROL_TARGET, the state-log record.  Realtime: the cycle times are deadlines on
``time.monotonic`` (``t_k+1 = t_k + dt``, no drift; an overrun of more than a period re-anchors
the schedule); the UDP link and the mocap socket carry kernel receive stamps and are read once
per cycle, at its deadline, so the loop wakes 50 times a second instead of for every datagram
(~200/s), each sample keeping its arrival time (:mod:`companion.io.rx_stamps`).  A serial link is
read at the deadline too, its ATTITUDE timed by the autopilot's ``time_boot_ms``
(:class:`~companion.io.rx_stamps.BootClockArrivals`); a UDP socket without the stamps (not Linux)
still wakes the loop per datagram.  Lockstep (docs/mavlink.md): the
clock is the newest ATTITUDE's ``time_boot_ms``; a cycle runs on the ATTITUDE that reaches the
next cycle time, after draining the mocap socket, and its setpoint is what advances the SITL by
one period.

**Geometry.**  At the first HEARTBEAT the service reads the autopilot's rotor layout
(``CA_ROTOR_COUNT``, ``CA_ROTORn_PX/PY/KM``: :class:`~companion.core.vehicle_check.GeometryCheck`
over the backend's :class:`~companion.autopilot.interface.ParamRequest`); until it is judged the
sequence requests no OFFBOARD and no arming, and a mismatch refuses to fly for the run.

**Sequence** (:mod:`companion.core.sequence`, pure): HEARTBEAT -> idle stream -> OFFBOARD ->
arm -> take-off -> hover -> land -> disarm, or a hold on the ground after an unclean end of the
previous run; the service calls it once per cycle and performs the actions it returns.

**Shadow mode** (``[control] mode = "shadow"``, :mod:`companion.service.shadow_mode`): no
sequence, no OFFBOARD request, no arming, no setpoint stream; the autopilot's own motor outputs
and the attitude samples feed an identifier, whose estimates become the controller's A_hat and
are saved.

**Commands** (local socket and Zenoh alike) are range-checked
(:func:`companion.core.commands.check_limits`); ``disarm`` in the air needs ``"force": true``;
``takeoff`` is refused while the autopilot flies the vehicle.

**Failsafes.**  Mocap stale: the core's blind descent.  Attitude stale: the core returns
``stream=False`` and nothing is sent.  Autopilot heartbeat lost: the stream stops too; in both
cases PX4's offboard-loss failsafe takes over.  When the link returns the intervals are requested
again and the service streams idle setpoints on the ground; it never takes off again by itself
(a ``takeoff`` command can).  If the autopilot leaves OFFBOARD or disarms while the core is
flying, its failsafe is in charge and the core stops.  SIGINT / SIGTERM: land (if airborne) and
disarm, at most ``sequence.shutdown_timeout`` s, then exit 0; a second signal stops at once.
"""

from __future__ import annotations

import contextlib
import errno
import gc
import json
import logging
import math
import os
import signal
import threading
import time
from dataclasses import asdict, dataclass
from typing import Any

from companion.autopilot.factory import MavlinkSigning, make_autopilot
from companion.autopilot.interface import (
    ArmRequest,
    Autopilot,
    AutopilotEvent,
    ModeRequest,
    MotorCommand,
    ParamRequest,
)
from companion.core.commands import Command, CommandError, airborne, apply_command, check_limits
from companion.core.errors import ConfigError
from companion.core.flight import FLYING, Event, FlightCore
from companion.core.measurements import BatterySample
from companion.core.sequence import (
    Action,
    Arm,
    Exit,
    Log,
    Phase,
    Sequence,
    SequenceState,
    SetOffboard,
)
from companion.core.vehicle_check import GeometryCheck
from companion.io.clock import Clock, make_clock, precise_timers
from companion.io.cpu_usage import CpuUsage
from companion.io.files import state_path
from companion.io.instance import InstanceLock, StartError, lock_path
from companion.logs.log_files import (
    LogDirectory,
    RetentionPolicy,
    RotatingTlog,
)
from companion.mavlink.signing import load_key
from companion.service.command_socket import CommandSocket, runtime_path
from companion.service.config import ServiceConfig
from companion.service.fault_injection import FaultInjector
from companion.service.hooks import NullTelemetry, NullWatchdog, TelemetryPublisher, Watchdog
from companion.service.inputs import InputPump
from companion.service.learned_model import LearnedModel
from companion.service.mocap_receiver import MocapReceiver
from companion.service.ports import port_in_use_error
from companion.service.run_logs import RunRecorder, link_latest, log_paths, open_state_log
from companion.service.run_state import RunStateFile
from companion.service.scheduling import idle_latency_limits, set_fifo
from companion.service.shadow_mode import ShadowMode
from companion.telemetry.snapshot import CycleSnapshot

log = logging.getLogger("companion.service.service")

LOCKSTEP_EPS = 1e-6  # time_boot_ms is whole milliseconds; cycle times are sums of floats
COUNTER_LOG_PERIOD = 1.0  # s of wall time between "rejected input" log lines


# -- state ------------------------------------------------------------------------------------
@dataclass
class ServiceStats:
    waits: int = 0  # blocking waits for I/O: one per cycle when the sockets are read late
    cycles: int = 0
    sent: int = 0
    overruns: int = 0
    commands: int = 0
    realtime_priority: int = 0  # the loop's SCHED_FIFO priority; 0: normal scheduling


# -- the service ------------------------------------------------------------------------------
def battery_status(b: BatterySample | None) -> dict | None:
    """The ``status`` reply's and the ``health`` message's battery: level, remaining (0..1)
    and voltage (V), each None when unknown; None without a sample."""
    if b is None:
        return None
    remaining = b.remaining if math.isfinite(b.remaining) else None
    voltage = b.voltage if math.isfinite(b.voltage) else None
    return {"level": b.level, "remaining": remaining, "voltage": voltage}


class Service:
    """One companion: link, mocap, commands, sequence and the flight core; :meth:`run` it."""

    def __init__(
        self,
        cfg: ServiceConfig,
        clock: Clock | None = None,
        telemetry: TelemetryPublisher | None = None,
        watchdog: Watchdog | None = None,
        run_id: str | None = None,
    ) -> None:
        self.cfg = cfg  # validated by the loader (config_check.checked_config)
        self.clock = clock or make_clock(cfg.link.clock)
        self.telemetry = telemetry or NullTelemetry()
        self.watchdog = watchdog or NullWatchdog()
        self.core = FlightCore(cfg)
        self.dt = self.core.dt
        self.paths = log_paths(cfg, run_id)
        try:
            self.logs = LogDirectory(self.paths.directory, RetentionPolicy.from_config(cfg.logging))
        except OSError as exc:  # config_check.check_directory passed, the kernel refuses
            raise ConfigError("logging.directory", f"cannot create {self.paths.directory}: "
                              f"{exc.strerror or exc}") from None  # fmt: skip
        #: one service per state directory: held until close() (companion.io.instance)
        self.instance = InstanceLock.acquire(lock_path(cfg.logging.directory))
        self.link = self._make_link()
        self.faults = FaultInjector.from_config(cfg.debug)
        self.model = LearnedModel(cfg.model, cfg.estimate, self.core.controller, self._event)
        self.shadow = ShadowMode.start(cfg, self.link, self.core.controller, self._event)
        self.mocap = MocapReceiver(cfg.mocap, kernel_stamps=not self.clock.lockstep)
        self.commands = self._open_commands()
        self.inputs = InputPump(
            self.link, self.mocap, self.commands, self.core, self.clock, self.shadow
        )
        self.run_state = RunStateFile(state_path(cfg.sequence.run_state), self.paths.run_id)
        try:
            self._init_flight(cfg)
        except BaseException as exc:
            self._refused(exc)
            raise

    def _init_flight(self, cfg: ServiceConfig) -> None:
        """The rest of the start, once the run state says ``running``."""
        self.sequence = self._start_sequence(self.run_state.hold)
        self.geometry = GeometryCheck(cfg.estimate, cfg.sequence.require_autopilot_geometry)
        self.sequence.wait_for_geometry()
        self.stats = ServiceStats()
        self.cpu = CpuUsage()  # restarted when the loop starts
        #: the CPUs the service may run on (CPUAffinity=): with their idle-latency limits, the
        #: context of cpu_percent in the summary (deploy/README.md, "The CPU budget")
        self._cpus = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else []
        self.exit_code: int | None = None
        self.state_log = open_state_log(self.paths, self.logs, cfg, self.core, self.clock.lockstep)
        self.recorder = RunRecorder(self.state_log, self.telemetry, log)
        self._next_t: float | None = None
        self._started = False
        self._link_source: str | None = None  # who the link-up event named (None: link down)
        self._link_detail = ""  # the health's link detail as last sent
        self._next_counter_log = 0.0
        self._last_rejected: dict[str, int] = {}
        #: command -> (the autopilot's refusal in words, how many times in a row)
        self._refusals: dict[int, tuple[str, int]] = {}
        self._stop_event = threading.Event()

    @property
    def seq(self) -> SequenceState:
        """Where the offboard sequence is (:mod:`companion.core.sequence`)."""
        return self.sequence.state

    # -- setup / teardown ------------------------------------------------------------------
    def _make_link(self) -> Autopilot:
        """The autopilot backend ``[autopilot]`` selects; MAVLink: signed if configured, its
        tlog rotating under the log budget."""
        cfg = self.cfg
        if cfg.autopilot.backend != "mavlink":
            return make_autopilot(cfg.autopilot, cfg.link, self.clock)
        tlog = signing = None
        if self.paths.tlog is not None:
            tlog = RotatingTlog(
                self.logs, self.paths.run_id, on_open=lambda p: link_latest(p, "latest.tlog")
            )
        if cfg.signing.enabled:
            log.info("MAVLink 2 signing on (link id %d)", cfg.signing.link_id)
            signing = MavlinkSigning(
                load_key(cfg.signing), cfg.signing.link_id, cfg.signing.allow_unsigned_in
            )
        return make_autopilot(cfg.autopilot, cfg.link, self.clock, tlog=tlog, signing=signing)

    def _open_commands(self) -> CommandSocket | None:
        c = self.cfg.commands
        return CommandSocket(runtime_path(c.socket), c.group) if c.enabled else None

    def _start_sequence(self, hold: str | None) -> Sequence:
        """The sequence as configured, or held on the ground after an unclean end of the
        previous run (no automatic OFFBOARD, arming or take-off until a ``takeoff`` command)."""
        if hold is not None:
            log.warning("restart hold: %s; on the ground until a takeoff command", hold)
            self._event(0.0, "restart", f"hold on the ground until a takeoff command: {hold}")
        return Sequence(self.cfg.sequence, hold)

    def _perform(self, actions: list[Action]) -> None:
        """Carry out the sequence's actions, in order."""
        for action in actions:
            if isinstance(action, Phase):
                log.info("%s", action.text)
                self.watchdog.status(action.text)
            elif isinstance(action, SetOffboard):
                self.link.request(ModeRequest())
            elif isinstance(action, Arm):
                self.link.request(ArmRequest(action.arm, force=action.force))
            elif isinstance(action, Log):
                getattr(log, action.level)("%s", action.text)
            elif isinstance(action, Exit):
                self.exit_code = action.code

    def close(self, clean: bool = False) -> None:
        """Release everything; ``clean``: the loop ended normally (the run state then says
        ``clean-exit`` unless the vehicle may still be in the air)."""
        core = self.core
        held = self.sequence.state.hold is not None and self.run_state.hold is not None
        self.run_state.end(clean, airborne(core, self.clock.now()), core.motors_stopped_by, held)
        self._log_counters(force=True)
        if self.shadow is not None:
            self.shadow.finish(self.model)
        else:
            self.model.finish()
        self.link.close()
        self.mocap.close()
        if self.commands is not None:
            self.commands.close()
        self._flush_events()
        self.recorder.event(self.clock.now(), "summary", json.dumps(self.summary()))
        self.recorder.close()
        self.instance.release()

    def _refused(self, exc: BaseException) -> None:
        """The start failed before the loop ran: the run state put back as the previous run
        left it (:meth:`RunStateFile.refused`), then what is open released."""
        why = " ".join(str(exc).split()) or type(exc).__name__
        self.run_state.refused(why)
        for name in ("link", "mocap", "commands", "recorder"):
            part = getattr(self, name, None)
            if part is not None:
                with contextlib.suppress(Exception):
                    part.close()
        self.instance.release()

    def install_signal_handlers(self) -> None:
        """SIGINT / SIGTERM request a landing and a clean exit (main thread only)."""
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda *_: self.request_stop())
        if self.faults.install():  # debug.allow_fault_injection only: SIGUSR1 hangs the loop
            log.warning("fault injection armed: SIGUSR1 hangs the control loop (tests only)")

    def request_stop(self) -> None:
        """Land and disarm, then exit 0 (thread- and signal-safe); twice: stop at once."""
        self.sequence.request_stop()
        self._stop_event.set()

    # -- main loop ---------------------------------------------------------------------------
    def run(self) -> int:
        log.info(
            "companion run %s: autopilot %s (%s clock), mocap %s, commands %s",
            self.paths.run_id,
            self.link.endpoint,
            "lockstep" if self.clock.lockstep else "realtime",
            _addr(self.mocap.address),
            self.commands.path if self.commands else "off",
        )
        for what, p in (("tlog", self.paths.tlog), ("state log", self.paths.state_log)):
            if p is not None:
                log.info("%s: %s", what, p)
        log.info("CPUs %s, idle-latency limits %s", self._cpus, idle_latency_limits(self._cpus))
        if not self.clock.lockstep and not precise_timers():
            log.debug("timer slack unchanged (not Linux): waits may overshoot by ~0.1 ms")
        # Start-up objects (pymavlink's ~400 message classes, numpy, Zenoh: ~45k) out of the
        # collector's reach: a full collection over them took 8-16 ms, a missed cycle.
        gc.collect()
        gc.freeze()
        try:
            self._start_realtime()
            self.cpu.restart()  # the loop's CPU from here on, in the summary
            self.link.open()
        except BaseException as exc:
            self._refused(exc)
            raise
        clean = False
        try:
            while self.exit_code is None:
                self.iterate()
            clean = True
        finally:
            self.watchdog.stopping()
            self.close(clean)
        log.info("companion stopped (exit %d): %s", self.exit_code, self.summary())
        return self.exit_code

    def _start_realtime(self) -> None:
        """``scheduling.realtime_priority``: this thread (the loop's) on SCHED_FIFO; refused,
        the loop runs at normal priority and says so (:mod:`companion.service.scheduling`)."""
        priority = self.cfg.scheduling.realtime_priority
        if priority <= 0:
            return
        why = set_fifo(priority)
        if why is None:
            self.stats.realtime_priority = priority
            self._event(self.clock.now(), "scheduling", f"control loop on SCHED_FIFO {priority}")
        else:
            log.warning("scheduling.realtime_priority = %d refused: %s", priority, why)
            self._event(self.clock.now(), "scheduling", f"normal priority: {why}")

    def iterate(self) -> None:
        """One pass: wait for the next cycle (polling I/O), maybe a cycle, housekeeping."""
        if self._next_t is None:
            self._poll(0.05)
            reached = False
        else:
            eps = LOCKSTEP_EPS if self.clock.lockstep else 0.0
            reached = self.clock.wait_until(self._next_t - eps, self._poll, 0.05)
        self.inputs.read_late()
        if reached:  # the cycle first: housekeeping would add to the sensor-to-actuator latency
            self._cycle()
        self._housekeeping()
        self.telemetry.wake_if_queued()  # the loop goes idle next

    def _poll(self, timeout: float) -> None:
        self.stats.waits += 1
        self.inputs.poll(timeout)

    # -- housekeeping (between cycles) -------------------------------------------------------
    def _housekeeping(self) -> None:
        self.inputs.forward_positions()
        self.link.housekeeping()
        t = self.clock.now()
        for ev in self.link.drain_events():
            self._on_link_event(t, ev)
        self._refresh_link_detail()
        self._check_geometry(t)
        self._handle_commands(t)
        self.run_state.track(airborne(self.core, t))
        if self._stop_event.is_set():
            self._stopping(t)
        if self.shadow is not None and self.shadow.due(t):
            self.shadow.identify(t, self.model)
        self._log_counters()
        self._flush_events()
        if self.seq.flown and self.exit_code is None:
            self._maybe_exit_landed()

    def _refresh_link_detail(self) -> None:
        """Keep the health's link ``detail`` current while the link is up: who the link-up
        event named (``autopilot heartbeat from HOST:PORT``) and the autopilot's state now
        (armed or not, mode), sent when it changes -- never the state the link came up in."""
        if self._link_source is None:
            return
        detail = f"{self._link_source}: {self.link.status.describe()}"
        if detail != self._link_detail:
            self._link_detail = detail
            self.telemetry.set_link_status(detail=detail)

    def _on_link_event(self, t: float, ev: AutopilotEvent) -> None:
        """Act on one autopilot event (the health's link status: :meth:`_refresh_link_detail`)."""
        if ev.kind in ("connected", "lost"):
            up = ev.kind == "connected"
            self._link_source = (ev.detail.rpartition(": ")[0] or ev.detail) if up else None
            self._link_detail = ev.detail
            self.telemetry.set_link_status(connected=up, detail=ev.detail)
        if ev.kind == "connected":
            log.info("autopilot link up: %s", ev.detail)
            self._event(t, "link", f"connected: {ev.detail}")
            reconnect = self._started
            if not self._started:
                self._started = True
                self._next_t = self._first_cycle_time()
                self.watchdog.ready()
            if self.shadow is None:
                self._perform(self.sequence.link_up(reconnect))
        elif ev.kind == "lost":
            self._event(
                t, "failsafe", f"autopilot link lost ({ev.detail}): setpoint stream stopped, "
                "the autopilot's offboard-loss failsafe is in charge",
            )  # fmt: skip
            if self.shadow is None:
                self._perform(self.sequence.link_lost(t, self.core))
        elif ev.kind == "statustext":
            log.warning("autopilot: %s", ev.detail)
            self._event(t, "statustext", ev.detail)
        elif ev.kind == "warning":
            log.warning("autopilot link: %s", ev.detail)
            self._event(t, "warning", ev.detail)
        elif ev.kind == "mode":
            log.info("%s", ev.detail)
            self._event(t, "autopilot", ev.detail)
        elif ev.kind == "refused":
            self._on_refusal(t, int(ev.value), ev.detail)
        elif ev.kind == "ack":
            ack = self.link.last_ack(int(ev.value)) if math.isfinite(ev.value) else None
            if ack is not None and ack.accepted:
                self._refusals.pop(ack.command, None)
            log.debug("%s: %s", ev.kind, ev.detail)
        elif ev.kind == "param":
            self.geometry.on_value(ev.detail, ev.value)
        elif ev.kind == "params_unavailable":
            self.geometry.not_available(ev.detail)
        else:
            log.debug("%s: %s", ev.kind, ev.detail)

    def _on_refusal(self, t: float, command: int, why: str) -> None:
        """The autopilot refused arming, disarming or OFFBOARD: a warning (and a state-log
        event) when the refusal is new or its reason changed, counted while it repeats (the
        sequence retries); shown in ``status`` until the autopilot accepts that command."""
        last, n = self._refusals.get(command, ("", 0))
        self._refusals[command] = (why, n + 1 if why == last else 1)
        if why != last:
            log.warning("%s", why)
            self._event(t, "autopilot", why)

    def autopilot_refusals(self) -> list[str]:
        """The standing refusals of the autopilot, in words, with how often each came."""
        return [why if n == 1 else f"{why}, {n} times"
                for why, n in self._refusals.values()]  # fmt: skip

    def _check_geometry(self, t: float) -> None:
        """After the first HEARTBEAT: (re)request the autopilot's layout parameters, and hand
        the verdict, once there, to the sequence (:class:`GeometryCheck`)."""
        if not self._started or not self.sequence.state.geometry_wait:
            return
        names = self.geometry.requests(t) if self.link.status.connected else []
        if names:
            self.link.request(ParamRequest(tuple(names)))
        verdict = self.geometry.verdict
        if verdict is not None:
            self._perform(self.sequence.geometry_checked(t, self.core, verdict))

    def _first_cycle_time(self) -> float:
        """Now, in lockstep; in realtime the next time on the grid ``dt`` from the HEARTBEAT's
        arrival (kernel stamp), which was read up to a wait (50 ms) late: the cycles keep the
        phase they had when the loop woke for every datagram (just after the autopilot's
        messages arrive, since PX4 and the SITL send HEARTBEAT with an ATTITUDE)."""
        now = self.clock.now()
        if self.clock.lockstep or not self.link.reads_late:
            return now
        t0 = min(self.link.status.last_heartbeat_t, now)
        return t0 + math.ceil((now - t0) / self.dt - 1e-9) * self.dt

    def _event(self, t: float, kind: str, detail: str) -> None:
        self.core.events.append(Event(t, kind, detail))

    def _log_counters(self, force: bool = False) -> None:
        wall = time.monotonic()
        if not force and wall < self._next_counter_log:
            return
        self._next_counter_log = wall + COUNTER_LOG_PERIOD
        counts = self.inputs.rejected_counts()
        changed = {k: v for k, v in counts.items() if v != self._last_rejected.get(k, 0)}
        if changed:
            self._last_rejected = counts
            nonzero = {k: v for k, v in counts.items() if v}
            log.warning("rejected input so far: %s", nonzero)
            self.recorder.event(self.clock.now(), "rejected", json.dumps(nonzero))

    def summary(self) -> dict:
        return {
            "waits": self.stats.waits,
            "cycles": self.stats.cycles,
            "sent": self.stats.sent,
            "overruns": self.stats.overruns,
            "commands": self.stats.commands,
            "realtime_priority": self.stats.realtime_priority,
            "cpu_percent": self.cpu.since_start(),
            "cpus": self._cpus,
            "idle_latency": idle_latency_limits(self._cpus),
            "mode": self.core.mode.value,
            "link": asdict(self.link.counters),
            "mocap_accepted": self.mocap.counters.accepted,
            "rejected": {k: v for k, v in self.inputs.rejected_counts().items() if v},
            "state_log": self.state_log.summary() if self.state_log is not None else None,
        }

    # -- commands --------------------------------------------------------------------------
    def _handle_commands(self, t: float) -> None:
        pending = []
        if self.commands is not None:
            pending = self.commands.take()
            self.inputs.commands_taken()  # a new pass: watch the socket again
        pending += self.telemetry.poll_commands()
        for cmd, reply in pending:
            self.stats.commands += 1
            try:
                ok, message, extra = self.apply(t, cmd)
            except Exception as exc:  # a command must never take the loop down
                log.exception("command %s failed", cmd)
                ok, message, extra = False, f"internal error: {exc}", {}
            log.info("command %s %s -> %s: %s", cmd.name, cmd.args, ok, message)
            reply({"ok": ok, "message": message, **extra})

    def apply(self, t: float, cmd: Command) -> tuple[bool, str, dict]:
        """Apply one runtime command; the service's own part around apply_command."""
        if cmd.name == "status":
            return True, f"mode {self.core.mode.value}", self.status()
        if self.shadow is not None:
            return False, f"{cmd.name} refused: shadow mode, the companion does not fly", {}
        try:
            check_limits(cmd, self.cfg.mission)  # local and Zenoh commands alike
        except CommandError as exc:
            return False, str(exc), {}
        if cmd.name == "takeoff":
            ok, message, actions = self.sequence.takeoff(
                t, cmd.args.get("z"), self.link.status, self.core
            )
            self._perform(actions)
            return ok, message, {}
        if cmd.name == "disarm":
            refusal, actions = self.sequence.disarm(t, cmd, self.core)
            self._perform(actions)
            if refusal is not None:
                return False, refusal, {}
        ok, message = apply_command(self.core, t, cmd)
        return ok, message, {}

    def status(self) -> dict:
        ap = self.link.status
        return {
            "t": self.clock.now(),
            "mode": self.core.mode.value,
            "phase": self.seq.phase,
            "hold": self.seq.hold,
            "refusal": self.seq.refusal,
            "autopilot_refusals": self.autopilot_refusals(),
            "airborne": airborne(self.core, self.clock.now()),
            "connected": ap.connected,
            "armed": ap.armed,
            "offboard": ap.offboard,
            "battery": battery_status(ap.battery),
            "adaptation": self.core.adaptation_enabled,
            "control_mode": self.cfg.control.mode,
            "cycles": self.stats.cycles,
            "rejected": {k: v for k, v in self.inputs.rejected_counts().items() if v},
        }

    # -- the sequence ------------------------------------------------------------------------
    def _sequence(self, t: float) -> None:
        battery = self.link.status.battery
        if battery is not None and battery is not self.core.battery:  # a new sample (~1 Hz)
            self.telemetry.set_link_status(battery=battery.describe,
                                           battery_status=battery_status(battery))  # fmt: skip
            self.core.on_battery(battery)
        self._perform(self.sequence.step(t, time.monotonic(), self.link.status, self.core))

    def _maybe_exit_landed(self) -> None:
        self._perform(self.sequence.exit_when_landed(time.monotonic(), self.link.status))

    def _stopping(self, t: float) -> None:
        if self.shadow is not None:  # nothing to land: the autopilot flies
            self.exit_code = 0
            return
        self._perform(self.sequence.stopping(t, time.monotonic(), self.link.status, self.core))

    # -- one control cycle -------------------------------------------------------------------
    def _cycle(self) -> None:
        self.faults.check()  # a no-op unless debug.allow_fault_injection and SIGUSR1
        t = self.clock.now()
        late_us = (t - self._next_t) * 1e6  # realtime: how late the cycle started
        if self.clock.lockstep:
            self.inputs.drain_mocap()  # the datagrams sent before this ATTITUDE are queued already
            self._next_t = t + self.dt
        else:
            self._next_t += self.dt
            if t - self._next_t > self.dt:
                self.stats.overruns += 1
                self._next_t = t + self.dt
        if self.shadow is None:
            self._sequence(t)
        start_ns = time.perf_counter_ns()
        out = self.core.step(t)
        send = out.stream and self.link.status.connected and self.seq.withhold is None
        if self.shadow is not None:
            send = False  # shadow mode: never a motor command
            self.shadow.add_altitude(t, self.core.positions)
        latency_us = None
        if send:
            self.link.send_motors(MotorCommand(t, out.c, stopped=out.mode not in FLYING))
            self.stats.sent += 1
            latency_us = (time.perf_counter_ns() - self.link.last_attitude_ns) / 1000.0
        compute_s = (time.perf_counter_ns() - start_ns) * 1e-9  # core step + actuator send
        self.stats.cycles += 1
        self.model.on_cycle(t, self.core.mode in FLYING, self.core.adaptation_enabled)
        self.recorder.cycle(out, self.core, send, latency_us, late_us)
        snap = CycleSnapshot.of(out, self.core, compute_s, self._state_log_dropped())
        self.telemetry.publish_cycle(snap, wake=False)
        if send or self.shadow is not None:
            self.watchdog.watchdog()

    def _state_log_dropped(self) -> int:
        """Records and events the state log's full queue dropped so far (telemetry health)."""
        if self.state_log is None:
            return 0
        return self.state_log.stats.dropped_records + self.state_log.stats.dropped_events

    def _flush_events(self) -> None:
        """The core's and the service's events to the log, the state log and telemetry."""
        self.recorder.flush_events(self.core)


def _addr(address: tuple) -> str:
    return f"{address[0]}:{address[1]}"


def run_service(cfg: ServiceConfig, **kwargs: Any) -> int:
    """Build and run a :class:`Service` with signal handlers (``companion run``).

    Another companion holding the instance lock or a port of the configuration ends the start
    with one line naming it, and exit status 1 (:mod:`companion.io.instance`)."""
    try:
        service = Service(cfg, **kwargs)
        service.install_signal_handlers()
        return service.run()
    except StartError as exc:
        log.error("cannot start: %s", exc)
    except OSError as exc:
        if exc.errno != errno.EADDRINUSE:
            raise
        log.error("cannot start: %s", port_in_use_error(cfg))
    return 1
