"""The run-state file: how a restart after a crash knows to stay on the ground.

One small JSON object in the state directory (``sequence.run_state``, relative paths under
``$STATE_DIRECTORY``, which systemd keeps across restarts and reboots)::

    {"state": "running" | "airborne" | "crashed" | "clean-exit", "run_id": "...", "pid": 1234,
     "time": 1735732800.0, "iso": "2025-01-01T12:00:00+00:00", "detail": "..."}

The service writes ``running`` at start, ``airborne`` while the vehicle is (or may be) in the
air and ``running`` again on the ground, and ``clean-exit`` only when its loop ended normally
with the vehicle on the ground and its last flight not ended by a crash failsafe or a failed
lift-off check (those write ``crashed``: a restart must not spin up a broken vehicle).  A
crash of the process, ``kill -9``, the watchdog's abort or an exit in the air leave ``running``
or ``airborne`` behind; the next start reads that, and holds on the ground
(no automatic OFFBOARD, arming or take-off, whatever ``sequence.auto_*`` say) until a
``takeoff`` command; a held run that ends before that command writes the previous state again,
so a stop and a start do not lift a hold.  A missing file is a first start; an unreadable one
holds too.  A start
refused before the loop runs (a busy port, an address this machine refuses, an interrupt)
puts back what the previous run left (:meth:`RunStateFile.refused`).

Every write is atomic (a temporary file, fsync, rename, fsync of the directory:
:func:`~companion.service.model_store.atomic_write`).  The writes in flight go through a background
thread so that the loop never waits for the disk; the first and the last are synchronous.
"""

from __future__ import annotations

import json
import logging
import os
import threading
import time
from dataclasses import asdict, dataclass
from datetime import UTC, datetime
from pathlib import Path

from companion.service.model_store import atomic_write
from companion.service.scheduling import normal_priority

log = logging.getLogger("companion.service.run_state")

STATES = ("running", "airborne", "crashed", "clean-exit")
MAX_BYTES = 4096


@dataclass(frozen=True)
class RunState:
    state: str
    run_id: str
    pid: int
    time: float  # s since the epoch
    iso: str = ""
    detail: str = ""

    @classmethod
    def now(cls, state: str, run_id: str, detail: str = "") -> RunState:
        t = time.time()
        iso = datetime.fromtimestamp(t, UTC).isoformat(timespec="seconds")
        return cls(state, run_id, os.getpid(), t, iso, detail)


def parse_run_state(text: str) -> RunState:
    """A run state from its JSON text; ValueError naming what is wrong."""
    data = json.loads(text)
    if not isinstance(data, dict) or data.get("state") not in STATES:
        raise ValueError(f"'state' must be one of {list(STATES)}")
    try:
        return RunState(
            str(data["state"]), str(data["run_id"]), int(data["pid"]), float(data["time"]),
            str(data.get("iso", "")), str(data.get("detail", "")),
        )  # fmt: skip
    except (KeyError, TypeError, ValueError) as exc:
        raise ValueError(f"missing or bad field: {exc}") from None


def read_run_state(path: Path) -> RunState | None:
    """The state the previous run left (None: no file, a first start); ValueError if the file
    cannot be read or parsed."""
    try:
        with path.open("rb") as fh:
            raw = fh.read(MAX_BYTES + 1)
    except FileNotFoundError:
        return None
    except OSError as exc:
        raise ValueError(f"cannot read {path}: {exc.strerror or exc}") from None
    if len(raw) > MAX_BYTES:
        raise ValueError(f"{path} is larger than {MAX_BYTES} bytes")
    try:
        return parse_run_state(raw.decode("utf-8"))
    except (UnicodeDecodeError, ValueError) as exc:
        raise ValueError(f"{path} is not a run state: {exc}") from None


def hold_reason(previous: RunState | None) -> str | None:
    """Why this start must wait on the ground for a take-off command, or None."""
    if previous is None or previous.state == "clean-exit":
        return None
    how = {"airborne": "while airborne", "crashed": f"after its motors were stopped "
           f"({previous.detail})"}.get(previous.state, "without a clean exit")  # fmt: skip
    return (
        f"the previous run {previous.run_id} (pid {previous.pid}) ended {how} "
        f"(last state {previous.state!r} at {previous.iso or previous.time})"
    )


class RunStateFile:
    """The file of one run: :attr:`hold` from the previous run, then this run's states."""

    def __init__(self, path: Path, run_id: str) -> None:
        self.path = path
        self.run_id = run_id
        self.errors = 0
        self.last_error = ""
        self.current: str | None = None
        try:
            self.previous = read_run_state(path)
            self.hold = hold_reason(self.previous)
        except ValueError as exc:
            self.previous = None
            self.hold = f"the run state left by the previous run is unreadable ({exc})"
        self._unreadable = self.hold is not None and self.previous is None
        self._lock = threading.Lock()
        self._wake = threading.Event()
        self._pending: RunState | None = None
        self._stop = False
        self._thread: threading.Thread | None = None
        if not self.write("running"):
            self.hold = self.hold or f"the run state cannot be kept ({self.last_error})"

    def write(self, state: str, detail: str = "") -> bool:
        """Write ``state`` now, in this thread; False on error (counted, in ``last_error``)."""
        self.current = state
        return self._write(RunState.now(state, self.run_id, detail))

    def write_soon(self, state: str, detail: str = "") -> None:
        """Queue ``state`` for the background writer (the newest queued state wins)."""
        if state == self.current:
            return
        self.current = state
        with self._lock:
            self._pending = RunState.now(state, self.run_id, detail)
        if self._thread is None:
            self._thread = threading.Thread(target=self._run, name="run-state", daemon=True)
            self._thread.start()
        self._wake.set()

    def finish(self, clean: bool, detail: str = "") -> bool:
        """The last write: ``clean-exit`` if ``clean``, else the state stays what it was."""
        self._stop = True
        self._wake.set()
        if self._thread is not None:
            self._thread.join(5.0)
        with self._lock:
            pending, self._pending = self._pending, None
        if clean:
            return self.write("clean-exit", detail)
        if pending is not None:
            return self._write(pending)
        return True

    def refused(self, why: str) -> bool:
        """The start was refused before the loop ran (``why``: one line): the file says again
        what the previous run left, so that a refused start neither holds the next one nor
        lifts a hold.  ``clean-exit`` (detail ``start refused: why``) after a first start or a
        clean end; the previous run's own record after an unclean end; this run's ``running``
        kept when the previous state was unreadable (the next start holds, as this one did).
        False on a write error."""
        self.finish(clean=False)
        if self._unreadable:
            return True
        if self.previous is None or self.previous.state == "clean-exit":
            return self.write("clean-exit", f"start refused: {why}")
        self.current = self.previous.state
        return self._write(self.previous)

    def track(self, airborne: str | None) -> None:
        """Each pass of the loop: ``airborne`` (why the vehicle may be in the air, or None on
        the ground: :func:`~companion.core.commands.airborne`) as ``airborne`` / ``running``,
        written in the background when it changes."""
        if airborne is not None:
            self.write_soon("airborne", airborne)
        else:
            self.write_soon("running", "on the ground")

    def end(
        self, clean: bool, airborne: str | None, stopped: str | None = None, held: bool = False
    ) -> None:
        """At the exit: ``clean-exit`` if the loop ended normally with the vehicle on the
        ground (``airborne`` None); ``crashed`` if the last flight's motors were ``stopped``
        by a crash failsafe or the lift-off check (why); with this start's hold not lifted
        (``held``: no ``takeoff`` command came) the previous run's state again, so that a
        stop and a start (a reboot) do not lift it; an exit in the air is logged, as are
        write errors."""
        if clean and airborne is not None:
            log.warning("exiting while the vehicle may be airborne (%s): the next start holds "
                        "on the ground", airborne)  # fmt: skip
        previous = self.previous
        if held and airborne is None and self._unreadable:
            ok = self.finish(False)  # this run's "running": the next start holds, as this one
        elif held and airborne is None and previous is not None and previous.state != "clean-exit":
            self.finish(False)
            detail = previous.detail
            if not detail.startswith("held since run "):
                detail = f"held since run {previous.run_id}: {detail}"
            ok = self.write(previous.state, detail[:500])
        elif stopped is not None and airborne is None:
            self.finish(False)
            ok = self.write("crashed", stopped[:500])
            log.warning("the last flight's motors were stopped (%s): the next start holds on "
                        "the ground", stopped)  # fmt: skip
        else:
            ok = self.finish(clean and airborne is None, airborne or "")
        if not ok or self.errors:
            log.error("run state: %d write errors, last: %s", self.errors, self.last_error)

    def _run(self) -> None:
        normal_priority()  # started by the control loop: not with its real-time priority
        while not self._stop:
            self._wake.wait()
            self._wake.clear()
            with self._lock:
                pending, self._pending = self._pending, None
            if pending is not None:
                self._write(pending)

    def _write(self, state: RunState) -> bool:
        try:
            atomic_write(self.path, (json.dumps(asdict(state)) + "\n").encode(), mode=0o640)
        except OSError as exc:
            self.errors += 1
            self.last_error = f"{self.path}: {exc.strerror or exc}"
            return False
        return True
