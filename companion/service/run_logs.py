"""The service's run logs: where they go, the state log's header, cycle records and events.

One run writes ``<run_id>.tlog`` (the link's, :mod:`companion.autopilot.mavlink_link`) and
``<run_id>.state.jsonl`` (or ``.mcap``: ``logging.format``) under ``logging.directory``
(relative: under ``$STATE_DIRECTORY``), both rotating under the log budget
(:mod:`companion.logs.log_files`), with ``latest.tlog`` and ``latest.state.<format>`` symlinks
to the newest.  :class:`RunRecorder` is the one way out of the loop for the core's events (the
service log, the state log, telemetry) and the per-cycle
records (:func:`companion.logs.state_log.cycle_record`).
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from companion.core.flight import CycleOutput, FlightCore
from companion.io.files import state_path
from companion.logs.log_files import LogDirectory, RotatingStateLog
from companion.logs.mcap_log import McapStateLog
from companion.logs.state_log import cycle_record
from companion.service.hooks import TelemetryPublisher
from companion.service.log_writer import QueuedStateLog

#: event kinds the service log does not repeat at info level (they have their own lines)
_QUIET_KINDS = ("link", "failsafe", "statustext", "autopilot")


@dataclass
class LogPaths:
    run_id: str
    directory: Path
    tlog: Path | None
    state_log: Path | None


def make_run_id() -> str:
    return time.strftime("%Y%m%d-%H%M%S") + f"-{os.getpid()}"


def link_latest(path: Path, name: str) -> None:
    """Point the symlink ``name`` beside ``path`` at it (atomically; errors ignored)."""
    link = path.parent / name
    tmp = path.parent / f".{name}.{os.getpid()}"
    with contextlib.suppress(OSError):
        if tmp.is_symlink() or tmp.exists():
            tmp.unlink()
        tmp.symlink_to(path.name)
        os.replace(tmp, link)


def log_paths(cfg: Any, run_id: str | None = None) -> LogPaths:
    """The run's log files for a ServiceConfig ``cfg`` (None where its ``logging`` says off)."""
    run_id = run_id or make_run_id()
    d = state_path(cfg.logging.directory)  # relative: under $STATE_DIRECTORY (systemd)
    return LogPaths(
        run_id,
        d,
        d / f"{run_id}.tlog" if cfg.logging.tlog else None,
        d / f"{run_id}.state.{cfg.logging.format}" if cfg.logging.state_log else None,
    )


def open_state_log(
    paths: LogPaths, logs: LogDirectory, cfg: Any, core: FlightCore, lockstep: bool
) -> QueuedStateLog | None:
    """The run's state log (None when off), its header naming the run, the vehicle's A_hat_0,
    the clock and the whole configuration ``cfg``; in ``[logging] format``, written on a thread
    of its own (:mod:`companion.service.log_writer`): the loop never waits for the disk."""
    p = paths.state_log
    if p is None:
        return None
    header = {
        "source": "companion run",
        "run_id": paths.run_id,
        "n_rotors": core.n,
        "rate_hz": cfg.control.rate_hz,
        "a_hat_0": core.a0.tolist(),
        "clock": "lockstep" if lockstep else "realtime",
        "config": json.loads(json.dumps(asdict(cfg), default=str)),
    }
    suffix = p.suffix
    latest = f"latest.state{suffix}"
    sink: RotatingStateLog | McapStateLog
    if suffix == ".mcap":
        sink = McapStateLog(
            logs, header, cfg.telemetry.vehicle_id, stem=p.name.removesuffix(suffix),
            on_open=lambda path: link_latest(path, latest),
        )  # fmt: skip
    else:
        sink = RotatingStateLog(
            logs, header, stem=p.name.removesuffix(suffix),
            on_open=lambda path: link_latest(path, latest),
        )  # fmt: skip
    return QueuedStateLog(sink)


def bias_estimate(controller: Any) -> list[float] | None:
    """The torque-bias estimate d_hat [z, phi, theta, psi] (m/s^2, rad/s^2) of a law that has it
    on (``[control.robustness] torque_bias``); None otherwise (baselines included)."""
    robust = getattr(controller, "robust", None)
    if robust is None or not robust.torque_bias:
        return None
    return list(controller.bias)


class RunRecorder:
    """The core's events and the cycle records to the service log ``log``, the state log
    (if any) and telemetry."""

    def __init__(
        self,
        state_log: QueuedStateLog | None,
        telemetry: TelemetryPublisher,
        log: logging.Logger,
    ) -> None:
        self.state_log = state_log
        self.telemetry = telemetry
        self.log = log

    def flush_events(self, core: FlightCore) -> None:
        """The events queued in ``core.events`` (taken from it)."""
        events, core.events = core.events, []
        for ev in events:
            self.telemetry.publish_event(ev)
            if ev.kind not in _QUIET_KINDS:
                self.log.info("t=%.2f %s: %s", ev.t, ev.kind, ev.detail)
            elif ev.kind == "failsafe":
                self.log.warning("t=%.2f failsafe: %s", ev.t, ev.detail)
            if self.state_log is not None:
                self.state_log.event(ev.t, ev.kind, ev.detail)

    def cycle(
        self,
        out: CycleOutput,
        core: FlightCore,
        sent: bool,
        latency_us: float | None,
        late_us: float,
    ) -> None:
        """One control cycle's record (after the events it raised); ``latency_us``: ATTITUDE
        arrival to actuator send, ``late_us``: the cycle's start after its deadline."""
        self.flush_events(core)
        if self.state_log is None:
            return
        extra = {
            "sent": sent,
            "wall": time.monotonic(),
            "latency_us": latency_us,
            "late_us": round(late_us, 1),
        }
        bias = bias_estimate(core.controller)
        if bias is not None:
            extra["d_hat"] = bias
        self.state_log.record(cycle_record(out, core.controller.a_hat_flat, extra))

    def event(self, t: float, kind: str, detail: str) -> None:
        """A line of the state log only (counters, the summary)."""
        if self.state_log is not None:
            self.state_log.event(t, kind, detail)

    def close(self) -> None:
        if self.state_log is not None:
            self.state_log.close()
