"""``ground record``'s file format, its reader, and the report input from either kind of file.

A recording is JSON Lines.  Line 1 is a header
``{"schema": "adaptive-flight/zenoh-recording", "version": 1, "started": <unix s>, "subscribed":
<key expr>}``; every other line is one received sample
``{"rx": <unix s at receipt>, "key": "<prefix>/<vehicle>/<topic>", "msg": {...}}`` -- or, for a
payload that is not a telemetry message, ``{"rx", "key", "bad": "<first bytes, escaped>"}`` (so
everything received is kept).  The writer flushes at least every ``flush_s``: a recorder killed
hard loses what it received since (still in its buffer) and a half-written last line, which the
reader skips and counts.

:func:`load_flights` reads a recording or the companion's own state log (told apart by the
header) and returns per-vehicle cycle records in the state log's shape, which
:class:`companion.ground.paper_report.FlightSeries` turns into the same table and figures either
way.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO

from companion.ground.mcap_files import (
    RECORDING_SCHEMA,
    RECORDING_VERSION,
    load_mcap_flights,
    mcap_kind,
    records_per_run,
)
from companion.logs.mcap_log import is_mcap
from companion.logs.state_log import SCHEMA as STATE_LOG_SCHEMA
from companion.logs.state_log import (
    cut_off,
    is_time,
    json_objects,
    read_state_log,
)
from companion.telemetry.messages import SchemaError, check_message, decode, encode, split_key

SCHEMA = RECORDING_SCHEMA
VERSION = RECORDING_VERSION
BAD_PREVIEW = 200


class Recorder:
    """Appends received samples to a recording; flushes every ``flush_s`` and on close.  An
    existing ``path`` is refused (FileExistsError) unless ``force``."""

    def __init__(
        self, path: str | Path, subscribed: str, flush_s: float = 0.2, force: bool = False
    ) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._fh: IO[str] = self.path.open("w" if force else "x", encoding="utf-8")
        self.flush_s = flush_s
        self.samples = 0
        self.bad = 0
        header = {"schema": SCHEMA, "version": VERSION, "started": time.time()}
        self._fh.write(json.dumps({**header, "subscribed": subscribed}) + "\n")
        self._fh.flush()
        self._last_flush = time.monotonic()

    def write(self, key: str, payload: bytes, rx: float) -> None:
        """One sample as one line: ``msg`` if it decodes (:func:`decode` checks that it can
        be written back), else counted in ``bad`` and kept as ``bad``."""
        try:
            line = encode({"rx": rx, "key": key, "msg": decode(payload)})
        except SchemaError:
            self.bad += 1
            line = encode({"rx": rx, "key": key, "bad": repr(bytes(payload[:BAD_PREVIEW]))})
        self._fh.write(line.decode() + "\n")
        self.samples += 1
        self.maybe_flush()

    def maybe_flush(self) -> None:
        if time.monotonic() - self._last_flush >= self.flush_s:
            self._fh.flush()
            self._last_flush = time.monotonic()

    def close(self) -> None:
        if not self._fh.closed:
            self._fh.flush()
            os.fsync(self._fh.fileno())
            self._fh.close()


@dataclass
class Recording:
    header: dict
    samples: list[dict] = field(default_factory=list)
    bad_lines: int = 0  # truncated / corrupt lines, and samples of the wrong shape
    bad_payloads: int = 0  # samples that were not telemetry messages
    truncated: str = ""  # why the file ends early ("" if its last line is whole)


def sample_problem(obj: dict) -> str | None:
    """What is wrong with a recording's sample line (``rx`` a time, ``key`` a string, ``msg``
    a telemetry message: :func:`check_message`), or None."""
    if not is_time(obj.get("rx")):
        return "rx is not a time"
    if not isinstance(obj.get("key"), str):
        return "key is not a string"
    try:
        check_message(obj.get("msg"))
    except SchemaError as exc:
        return str(exc)
    return None


def parse_recording_lines(lines: Iterable[str]) -> Recording:
    """The header (line 1) and samples of a recording's lines; a line that is neither (cut
    off, corrupt, of the wrong shape: :func:`sample_problem`) is counted in ``bad_lines``."""
    rec = Recording(header={})
    for i, obj in json_objects(lines):
        if obj is not None and i == 0 and obj.get("schema") == SCHEMA:
            rec.header = obj
        elif obj is not None and "bad" in obj and "rx" in obj:
            rec.bad_payloads += 1
        elif obj is not None and sample_problem(obj) is None:
            rec.samples.append(obj)
        else:
            rec.bad_lines += 1
    return rec


def read_recording(path: str | Path, require_header: bool = True) -> Recording:
    """Read a recording; cut-off or corrupt lines are skipped and counted in ``bad_lines``.
    ValueError if line 1 is not the header, unless ``require_header`` is False (the caller
    recognised the file by its samples: the header, lost, is counted as a bad line)."""
    with Path(path).open(encoding="utf-8", errors="replace") as fh:
        rec = parse_recording_lines(fh)
    rec.truncated = cut_off(path)
    if require_header and rec.header.get("schema") != SCHEMA:
        raise ValueError(f"{path}: not a recording (missing '{SCHEMA}' header)")
    return rec


def cycle_records(rec: Recording) -> dict[str, list[dict]]:
    """Per vehicle, the state log's cycle records rebuilt from ``state`` + ``command_u`` +
    ``a_hat`` (joined by ``seq``), in seq order, duplicates dropped; a vehicle that restarted
    while recorded gives one entry per run (``<vid>``, ``<vid>#2``, ...:
    :func:`~companion.ground.mcap_files.records_per_run`)."""
    by_vehicle: dict[str, list[tuple[str, dict]]] = {}
    for sample in rec.samples:
        parts = split_key(sample["key"])
        if parts is not None:
            by_vehicle.setdefault(parts[1], []).append((parts[2], sample["msg"]))
    return records_per_run(by_vehicle)


KIND_PROBE_LINES = 50  # lines read to recognise a file whose header is damaged


def file_kind(path: str | Path) -> str:
    """``recording`` or ``state-log`` from the header line -- or, if line 1 is damaged, from
    the shape of the first lines after it (samples ``rx``/``key``/``msg``; records ``t`` or
    events ``event``) -- ``mcap-recording`` or ``mcap-state-log`` from an MCAP file's header
    metadata.  ValueError for an empty file and for anything else."""
    if is_mcap(path):
        return "mcap-" + mcap_kind(path)
    objects = _first_objects(path)
    if not objects:
        raise ValueError(f"{path}: empty file")
    schema = objects[0][1].get("schema") if objects[0][0] == 0 and objects[0][1] else None
    if schema == SCHEMA:
        return "recording"
    if schema == STATE_LOG_SCHEMA:
        return "state-log"
    for _, obj in objects:
        if obj and "rx" in obj and "key" in obj:
            return "recording"
        if obj and ("t" in obj or "event" in obj):
            return "state-log"
    raise ValueError(f"{path}: neither a ground recording nor a companion state log")


def _first_objects(path: str | Path) -> list[tuple[int, dict | None]]:
    with Path(path).open(encoding="utf-8", errors="replace") as fh:
        lines = [line for _, line in zip(range(KIND_PROBE_LINES), fh, strict=False)]
    return list(json_objects(lines))


@dataclass
class Flights:
    """Cycle records per vehicle from one file, and what reading it left out."""

    records: dict[str, list[dict]]
    bad_lines: int = 0  # lines (MCAP: messages) skipped: cut off, corrupt, of the wrong shape
    truncated: str = ""  # why the file ends early ("" if it is whole)
    header_lost: bool = False  # the file was recognised by its records, its header unreadable


def read_flights(path: str | Path) -> Flights:
    """Cycle records per vehicle from a recording or a state log, JSON Lines or MCAP (the
    vehicle id of a state log from its header, else the file's name), with the count of what
    was skipped.  A file whose header line is damaged is read by its records' shape."""
    kind = file_kind(path)
    if kind.startswith("mcap-"):
        return Flights(*load_mcap_flights(path))
    if kind == "recording":
        rec = read_recording(path, require_header=False)
        lost = not rec.header
        return Flights(cycle_records(rec), rec.bad_lines, rec.truncated, lost)
    log = read_state_log(path, require_header=False)
    telemetry = (log.header.get("config") or {}).get("telemetry") or {}
    vid = str(telemetry.get("vehicle_id") or log.header.get("vehicle_id") or Path(path).stem)
    return Flights({vid: log.records}, log.bad_lines, log.truncated, not log.header)


def load_flights(path: str | Path) -> dict[str, list[dict]]:
    """:func:`read_flights`' cycle records per vehicle."""
    return read_flights(path).records
