"""``sitl serve --interface px4-dds``: the SITL's autopilot as PX4 v1.15+'s uXRCE-DDS bridge.

The I/O shell around :class:`sitl.px4.dds_face.DdsFace`: one DDS participant
(:class:`companion.autopilot.dds.transport.DdsTransport`, Cyclone DDS on 127.0.0.1) with PX4's
topic names for the release and namespace and PX4's QoS (writers best effort, transient local;
readers best effort, volatile), the mocap emitter of ``sitl serve`` (MAVLink ATT_POS_MOCAP /
VISION_POSITION_ESTIMATE to the companion's mocap port) and the clock:

* ``realtime`` -- the physics follows the wall clock; attitude, angular velocity and actuator
  outputs are published every 1 / ``state_rate`` s of simulated time, ``vehicle_status`` (and
  ``battery_status``) every 1 / ``status_rate`` s and at once on a change of arming, nav_state
  or failsafe;
* ``lockstep`` -- each ``actuator_motors`` sample advances the simulation by one control period
  on the grid of whole periods (:func:`sitl.server.next_step_end`), then the mocap datagrams
  and the state topics stamped at the new time are sent (:meth:`DdsFace.state
  <sitl.px4.dds_face.DdsFace.state>`: the attitude right after the rates; ``vehicle_status``
  when due or changed); the simulation runs faster than real time, as fast as the peer
  answers; between steps the loop sleeps on the readers' WaitSet (``--lockstep-spin``, the
  MAVLink face's busy-poll for the reply, is not used here: Cyclone's receive thread, not the
  loop, takes the sample off the socket, and a spinning loop measured slower;
  docs/px4-dds.md, "Lockstep speed").  After ``lockstep_timeout`` s of wall time without motors
  it free-runs on the wall clock (discovery, failsafes); while it waits, ``vehicle_status`` (of
  the unchanged time) still goes out ``status_rate`` times per wall second, so a peer that
  joins then finds the vehicle.

SIGINT / SIGTERM end :meth:`DdsServer.run` cleanly (exit status 0).
"""

from __future__ import annotations

import json
import math
import os
import signal
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Literal

from companion.autopilot.dds import topics
from companion.autopilot.dds.transport import DdsTransport
from sitl.plant.vehicle import load_vehicle
from sitl.px4.autopilot import MOCAP, Autopilot, AutopilotConfig, Outgoing
from sitl.px4.dds_face import DdsFace, Sample
from sitl.server import (
    Address,
    MocapEmitter,
    _write_atomic,
    freeze_startup_objects,
    next_step_end,
)
from sitl.truth_log import TruthLog

SUBSCRIBED = (
    topics.OFFBOARD_CONTROL_MODE,
    topics.ACTUATOR_MOTORS,
    topics.VEHICLE_COMMAND,
    topics.VEHICLE_VISUAL_ODOMETRY,
)
PUBLISHED = (
    topics.VEHICLE_ANGULAR_VELOCITY,
    topics.VEHICLE_ODOMETRY,
    topics.VEHICLE_ATTITUDE,
    topics.ACTUATOR_OUTPUTS,
    topics.VEHICLE_STATUS,
    topics.VEHICLE_COMMAND_ACK,
    topics.BATTERY_STATUS,
)
#: PX4's readers keep the last 2 x the uORB queue; deep enough that no motor sample of a
#: lockstep run is lost between two polls
READER_QOS = topics.QosProfile(topics.Reliability.BEST_EFFORT, topics.Durability.VOLATILE, 32)


@dataclass(frozen=True)
class DdsServerConfig:
    """Everything ``sitl serve --interface px4-dds`` takes on its command line."""

    px4_version: str = "1.16"
    domain_id: int = 0
    namespace: str | None = None
    clock: Literal["realtime", "lockstep"] = "realtime"
    vehicle: str = "paper"
    control_period: float = 0.02
    lockstep_timeout: float = 0.5
    state_rate: float = 100.0  # Hz: attitude, angular velocity, actuator outputs (free run)
    status_rate: float = 2.0  # Hz: vehicle_status (and on every change)
    angular_velocity: bool = True  # False: vehicle_odometry carries the rates (PX4's default)
    mocap_target: Address | None = ("127.0.0.1", 14600)
    duration: float | None = None  # wall-clock seconds, then exit
    exit_after_landed: bool = False
    quiet: bool = False
    ready_file: str | None = None
    truth_log: str | None = None
    autopilot: AutopilotConfig = field(default_factory=AutopilotConfig)


class DdsServer:
    """The SITL autopilot process on DDS; see the module docstring."""

    def __init__(self, config: DdsServerConfig, out: Callable[[str], None] | None = None) -> None:
        self.config = config
        self._print = out or (lambda s: print(s, flush=True))
        ap = config.autopilot
        self.autopilot = Autopilot(load_vehicle(config.vehicle), ap)
        self.face = DdsFace(self.autopilot.core, config.px4_version, config.angular_velocity)
        self._period_steps = round(config.control_period * ap.physics_hz)
        if self._period_steps <= 0 or abs(self._period_steps - config.control_period *
                                          ap.physics_hz) > 1e-6:  # fmt: skip
            raise ValueError("control period must be a whole number of physics steps")
        for name in ("state_rate", "status_rate"):
            v = getattr(config, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be > 0, got {v}")
        self.ticks = 0
        self.write_errors = 0
        self.truth = TruthLog(config.truth_log) if config.truth_log else None
        self.mocap: MocapEmitter | None = None
        self.transport = DdsTransport(
            config.px4_version,
            domain_id=config.domain_id,
            namespace=config.namespace,
            inputs=SUBSCRIBED,
            outputs=PUBLISHED,
            reader_qos=READER_QOS,
            writer_qos=topics.PX4_WRITER,
        )
        try:
            if config.mocap_target is not None and ap.mocap_message is not None:
                self.mocap = MocapEmitter(config.mocap_target)
        except BaseException:
            self.transport.close()
            raise
        self._running = False
        self._free_running = config.clock == "realtime"
        self._next_state = 0.0
        self._next_status = 0.0
        self._status_key: tuple | None = None
        self._status_wall = -math.inf

    # ---------------------------------------------------------------------------------------
    # sending

    def _write(self, samples: list[Sample]) -> None:
        for topic, sample in samples:
            try:
                self.transport.write(topic, sample)
            except Exception as exc:  # noqa: BLE001 -- a DDS write error must not stop the loop
                self.write_errors += 1
                if not self.config.quiet:
                    print(f"sitl: DDS write of {topic} failed: {exc}", file=sys.stderr, flush=True)

    def _dispatch(self, outgoing: list[Outgoing]) -> None:
        """The MAVLink face's output without links: mocap datagrams and STATUSTEXT (printed)."""
        if self.truth is not None:
            self.truth.observe(self.autopilot, outgoing)
        for o in outgoing:
            if o.link == MOCAP:
                if self.mocap is not None:
                    self.mocap.send(o.msg)
            elif o.msg.get_type() == "STATUSTEXT" and not self.config.quiet:
                text = o.msg.text
                text = text.decode(errors="replace") if isinstance(text, bytes) else str(text)
                print(f"sitl: {text.rstrip(chr(0))}", file=sys.stderr, flush=True)

    def _publish(self, force_state: bool) -> None:
        """The state topics when due (or ``force_state``), vehicle_status when due or changed."""
        t = self.autopilot.t
        if force_state or t + 1e-9 >= self._next_state:
            self._write(self.face.state())
            period = 1.0 / self.config.state_rate
            self._next_state = (math.floor((t + 1e-9) / period) + 1) * period
        key = self.face.status_key()
        if key != self._status_key or t + 1e-9 >= self._next_status:
            self._write_status()
            self._status_key = key
            period = 1.0 / self.config.status_rate
            self._next_status = (math.floor((t + 1e-9) / period) + 1) * period

    def _write_status(self) -> None:
        self._write([self.face.status(), self.face.battery()])
        self._status_wall = time.monotonic()

    def _advance(self, t: float, force_state: bool = False) -> None:
        """Integrate to simulated time ``t`` (with a truth log, through every record time on
        the way: one record each), then publish what is due."""
        ap = self.autopilot
        steps = [t] if self.truth is None else self.truth.steps_to(ap.t, t)
        for step in steps:
            self._dispatch(ap.advance_to(step))
        self._publish(force_state)

    # ---------------------------------------------------------------------------------------
    # the loop

    def stop(self, *_: object) -> None:
        """Ask :meth:`run` to return (safe from a signal handler)."""
        self._running = False

    def run(self) -> int:
        """Serve until stopped, the duration has passed or (optionally) the flight has ended."""
        c = self.config
        self._running = True
        try:
            signal.signal(signal.SIGINT, self.stop)
            signal.signal(signal.SIGTERM, self.stop)
        except ValueError:  # not the main thread (tests running the server in a thread)
            pass
        freeze_startup_objects()
        start = time.monotonic()
        self._wall0, self._sim0 = start, 0.0
        self._last_tick_wall = start
        self._advance(0.0, force_state=True)
        self._announce()
        next_line = start + 1.0
        try:
            while self._running:
                now = time.monotonic()
                if c.duration is not None and now - start >= c.duration:
                    break
                if c.exit_after_landed and self.autopilot.flights_completed > 0:
                    break
                self._wait(now)
                self._serve_inputs()
                self._free_run(time.monotonic())
                if time.monotonic() - self._status_wall >= 1.0 / c.status_rate:
                    self._write_status()  # stopped in lockstep: still heard (discovery)
                if not c.quiet and time.monotonic() >= next_line:
                    next_line += 1.0
                    self._status_line(time.monotonic() - start)
        finally:
            self.close()
        return 0

    def _wait(self, now: float) -> None:
        if self._free_running:
            period = 1.0 / self.config.state_rate
            timeout = period - ((now - self._wall0) % period)
        else:
            timeout = max(0.0, min(0.05, self._last_tick_wall + self.config.lockstep_timeout - now))
        self.transport.wait(timeout)

    def _serve_inputs(self) -> None:
        got = self.transport.poll()
        if self._free_running:
            self._free_run(time.monotonic())
        for r in got["offboard_control_mode"]:
            self.face.handle("offboard_control_mode", r.data)
        for r in got["vehicle_command"]:
            self._write(self.face.handle("vehicle_command", r.data))
        for r in got["vehicle_visual_odometry"]:
            self.face.handle("vehicle_visual_odometry", r.data)
            if self.truth is not None:
                self.truth.visual_odometry(self.autopilot.t, self.face.visual_odometry)
        for r in got["actuator_motors"]:
            self.face.handle("actuator_motors", r.data)
            if self.config.clock == "lockstep":
                self._tick()
        self._publish(force_state=False)  # a command may have changed the status

    def _tick(self) -> None:
        ap = self.autopilot
        self._free_running = False
        self._last_tick_wall = time.monotonic()
        self.ticks += 1
        target = next_step_end(ap.steps, self._period_steps) / ap.config.physics_hz
        self._advance(target, force_state=True)

    def _free_run(self, now: float) -> None:
        """Advance on the wall clock (realtime; lockstep after the timeout)."""
        ap = self.autopilot
        if not self._free_running:
            if self.config.clock != "lockstep" or now - self._last_tick_wall < (
                self.config.lockstep_timeout
            ):
                return
            self._free_running = True
            self._wall0, self._sim0 = now, ap.t
        self._advance(self._sim0 + (now - self._wall0))

    def _announce(self) -> None:
        c = self.config
        if c.ready_file:
            info: dict[str, Any] = {
                "pid": os.getpid(),
                "interface": "px4-dds",
                "px4_version": self.transport.px4_version,
                "domain_id": c.domain_id,
                "topics": dict(self.transport.topic_names),
                "ports": {},
                "serial": None,
                "clock": c.clock,
            }
            _write_atomic(c.ready_file, json.dumps(info) + "\n")

    def _status_line(self, wall: float) -> None:
        ap, f = self.autopilot, self.face.counters
        z = ap.plant.frame_position()[2]
        clock = "free" if self._free_running else "lockstep"
        print(
            f"sitl: wall {wall:6.1f} s sim {ap.t:7.2f} s {clock} nav_state {ap.core.nav_state}"
            f" {'ARMED' if ap.armed else 'disarmed'}{' FAILSAFE' if ap.failsafe else ''}"
            f" z {z:5.2f} m motors {f.motors} keep-alives {f.keepalives}"
            f" visual odometry {f.visual_odometry}",
            file=sys.stderr,
            flush=True,
        )

    def close(self) -> None:
        """Delete the DDS participant, close the mocap socket and the truth log (idempotent)."""
        self.transport.close()
        if self.mocap is not None:
            self.mocap.close()
            self.mocap = None
        if self.truth is not None:
            self.truth.close()
            self.truth = None


def serve_dds(config: DdsServerConfig) -> int:
    """Run ``sitl serve --interface px4-dds`` with ``config`` until stopped; the exit status."""
    return DdsServer(config).run()


__all__ = ["DdsServer", "DdsServerConfig", "PUBLISHED", "SUBSCRIBED", "serve_dds"]
