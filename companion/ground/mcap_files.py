"""The ground's MCAP files: ``ground record FILE.mcap`` and ``ground convert``.

A ground recording as MCAP holds every received telemetry message on ``/<vid>/<topic>``
(the payload as received, log time = receipt, publish time = the vehicle's ``t``) plus the
Foxglove channels derived from it (:mod:`companion.logs.mcap_log`); a payload that is not a
telemetry message goes to ``/ground/unreadable`` as ``{"key", "bad"}`` and is counted, so
everything received is kept.  Its header metadata is the JSON recording's header
(``adaptive-flight/zenoh-recording``) plus the key-expression ``prefix``.

The converters (:mod:`companion.ground.convert` chooses) write a state log or a ``.tlog`` as
MCAP and an MCAP state log or recording as JSON Lines; :func:`load_mcap_flights` gives the
cycle records per vehicle, as :func:`companion.ground.recording.load_flights` does for the
JSON formats.
"""

from __future__ import annotations

import os
import time
from pathlib import Path
from typing import IO, Any

from companion.logs.mcap_log import (
    A0_EVERY,
    NS,
    McapFile,
    event_message,
    ns_of,
    read_mcap,
    record_messages,
    runs_from_messages,
    split_channel_topic,
    state_log_from_mcap,
    vehicle_messages,
    write_vehicle_message,
)
from companion.logs.state_log import SCHEMA as STATE_LOG_SCHEMA
from companion.logs.state_log import StateLog, json_bytes
from companion.telemetry.messages import TOPICS, SchemaError, decode, split_key

RECORDING_SCHEMA = "adaptive-flight/zenoh-recording"
RECORDING_VERSION = 1
RECORDING_DROP = ("v", "vehicle", "wall")  # what a recording's cycle records leave out
UNREADABLE_TOPIC = "/ground/unreadable"
BAD_PREVIEW = 200


def _ns(t: float) -> int:
    """``t`` s as nanoseconds; 0 for a time that does not fit unsigned 64-bit ns."""
    return ns_of(t)


class McapRecorder:
    """``ground record FILE.mcap``: the :class:`companion.ground.recording.Recorder`
    interface (``write(key, payload, rx)``, ``maybe_flush``, ``close``, ``samples``, ``bad``)
    over an MCAP file.

    Every ``flush_s`` (when :meth:`maybe_flush` or :meth:`write` is called) the open chunk is
    closed and written out, so a recorder killed hard loses at most the samples of the last
    ``flush_s`` (plus the one being written): the file is read up to its last complete chunk
    (:func:`~companion.logs.mcap_log.read_mcap`).  An existing ``path`` is refused
    (FileExistsError) unless ``force``."""

    def __init__(
        self, path: str | Path, subscribed: str, flush_s: float = 0.2, force: bool = False
    ) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._fh: IO[bytes] = self.path.open("wb" if force else "xb")
        header = {"schema": RECORDING_SCHEMA, "version": RECORDING_VERSION,
                  "started": time.time(), "subscribed": subscribed,
                  "prefix": subscribed.split("/", 1)[0]}  # fmt: skip
        self.file = McapFile(self._fh, header, compression="zstd")
        self.flush_s = flush_s
        self.samples = 0
        self.bad = 0
        self._fh.flush()
        self._last_flush = time.monotonic()

    def write(self, key: str, payload: bytes, rx: float) -> None:
        parts = split_key(key)
        try:
            if parts is None:
                raise SchemaError(f"key {key!r} is not <prefix>/<vehicle>/<topic>")
            msg = decode(payload)
        except SchemaError:
            self.bad += 1
            bad = {"key": key, "rx": rx, "bad": repr(bytes(payload[:BAD_PREVIEW]))}
            self.file.write(UNREADABLE_TOPIC, "adaptive_flight.Unreadable", bad, _ns(rx))
        else:
            write_vehicle_message(self.file, parts[1], parts[2], msg, _ns(rx), bytes(payload))
        self.samples += 1
        self.maybe_flush()

    def maybe_flush(self) -> None:
        """Close the open chunk and write it out if ``flush_s`` has passed since the last time."""
        if time.monotonic() - self._last_flush >= self.flush_s:
            self.file.flush()
            self._fh.flush()
            self._last_flush = time.monotonic()

    def close(self) -> None:
        if not self._fh.closed:
            self.file.finish()
            self._fh.flush()
            os.fsync(self._fh.fileno())
            self._fh.close()


# -- reading -----------------------------------------------------------------------------------
def mcap_kind(path: str | Path) -> str:
    """``recording`` or ``state-log`` from an MCAP file's header metadata; ValueError else."""
    schema = read_mcap(path).header.get("schema")
    if schema == RECORDING_SCHEMA:
        return "recording"
    if schema == STATE_LOG_SCHEMA:
        return "state-log"
    raise ValueError(f"{path}: an MCAP file, but neither a ground recording nor a state log")


def load_mcap_flights(path: str | Path) -> tuple[dict[str, list[dict]], int, str]:
    """Cycle records per vehicle from an MCAP recording or state log, the same records the
    JSON Lines file of the same flight gives; with the count of messages that did not decode
    and why the file ends early (``""`` if it is whole)."""
    contents = read_mcap(path)
    schema = contents.header.get("schema")
    if schema == STATE_LOG_SCHEMA:
        log, contents = state_log_from_mcap(path)
        vids = sorted(vehicle_messages(contents)) or [Path(path).stem]
        return {vids[0]: log.records}, contents.bad_messages, contents.truncated
    if schema != RECORDING_SCHEMA:
        raise ValueError(f"{path}: an MCAP file, but neither a ground recording nor a state log")
    records = records_per_run(vehicle_messages(contents))
    return records, contents.bad_messages, contents.truncated


def records_per_run(messages: dict[str, list[tuple[str, dict]]]) -> dict[str, list[dict]]:
    """A recording's cycle records per vehicle and run: a vehicle that restarted while it
    was recorded (:func:`~companion.logs.mcap_log.runs_from_messages`) gives ``<vid>`` for
    its first run, ``<vid>#2`` for the second and so on."""
    out: dict[str, list[dict]] = {}
    for vid, pairs in messages.items():
        runs = runs_from_messages(pairs, RECORDING_DROP) or [[]]
        for i, run in enumerate(runs, start=1):
            out[vid if i == 1 else f"{vid}#{i}"] = run
    return out


# -- conversion ----------------------------------------------------------------------------------
def state_log_to_mcap(log: StateLog, out: Path, vid: str) -> int:
    """A parsed state log as one MCAP file (records and events in time order); the count of
    messages written."""
    items: list[tuple[float, int, Any]] = [(r["t"], 1, r) for r in log.records]
    items += [(float(e.get("t") or 0.0), 0, e) for e in log.events]
    items.sort(key=lambda it: (it[0], it[1]))
    header = {k: v for k, v in log.header.items() if k != "part"}
    a0_flat = _flat_matrix(header.get("a_hat_0"))
    with out.open("wb") as fh:
        f = McapFile(fh, header)
        seq = 0
        for t, is_record, obj in items:
            if is_record:
                seq += 1
                pairs = record_messages(vid, seq, obj, a0_flat, seq % A0_EVERY == 1)
            else:
                msg = event_message(vid, seq, t, str(obj["event"]), str(obj.get("detail", "")))
                pairs = [("events", msg)]
            for topic, msg in pairs:
                write_vehicle_message(f, vid, topic, msg, _ns(t))
        f.finish()
        return f.messages


def _flat_matrix(rows: Any) -> list[float]:
    """A matrix given as rows of numbers, row by row; [] for anything else."""
    if not isinstance(rows, list) or not all(isinstance(row, list) for row in rows):
        return []
    flat = [x for row in rows for x in row]
    ok = all(isinstance(x, int | float) and not isinstance(x, bool) for x in flat)
    return [float(x) for x in flat] if ok else []


MAV_SEVERITY_TO_LOG = {0: 5, 1: 5, 2: 5, 3: 4, 4: 3, 5: 2, 6: 2, 7: 1}  # -> foxglove.Log level


def tlog_to_mcap(path: Path, out: Path) -> int:
    """Every MAVLink message of a tlog on ``/mavlink/<TYPE>`` (JSON of its fields, log time =
    the tlog's stamp); STATUSTEXT also on ``/mavlink/log`` as ``foxglove.Log``.  Frames that
    do not parse are skipped by pymavlink (its bad-data messages are not written).
    ValueError if not one MAVLink frame parses (a file that is no tlog)."""
    from pymavlink import mavutil

    conn = mavutil.mavlink_connection(str(path), dialect="common")
    bad = 0
    with out.open("wb") as fh:
        f = McapFile(fh, {"schema": "adaptive-flight/tlog", "version": 1, "source": path.name})
        try:
            while (msg := conn.recv_match(blocking=False)) is not None:
                kind = msg.get_type()
                if kind == "BAD_DATA":
                    bad += 1
                    continue
                ns = _ns(float(getattr(msg, "_timestamp", 0.0)))
                fields = msg.to_dict()
                f.write(f"/mavlink/{kind}", f"mavlink.{kind}", fields, ns)
                if kind == "STATUSTEXT":
                    level = MAV_SEVERITY_TO_LOG.get(int(fields.get("severity", 6)), 2)
                    log = {"timestamp": {"sec": ns // NS, "nsec": ns % NS}, "level": level,
                           "message": str(fields.get("text", "")), "name": "autopilot",
                           "file": "", "line": 0}  # fmt: skip
                    f.write("/mavlink/log", "foxglove.Log", log, ns)
        finally:
            conn.close()
        if not f.messages:
            unparsed = f" ({bad} unparsable)" if bad else ""
            raise ValueError(f"{path}: no MAVLink frames{unparsed}; not a MAVLink telemetry log")
        f.finish()
        return f.messages


def mcap_to_jsonl(path: Path, out: Path) -> tuple[int, int, str]:
    """An MCAP state log or recording back to its JSON Lines format: (lines written, messages
    of the input that did not decode, why the input ends early or ``""``)."""
    kind = mcap_kind(path)
    lines: list[dict] = []
    if kind == "state-log":
        log, contents = state_log_from_mcap(path)
        lines = [log.header, *log.records, *log.events]
    else:
        contents = read_mcap(path)
        prefix = str(contents.header.get("prefix", "adaptive"))
        lines.append({k: v for k, v in contents.header.items() if k != "prefix"})
        for m in contents.messages:
            parts = split_channel_topic(m.topic)
            if parts is None or parts[1] not in TOPICS:  # the derived Foxglove channels
                continue
            key = f"{prefix}/{parts[0]}/{parts[1]}"
            lines.append({"rx": m.log_ns / NS, "key": key, "msg": m.msg})
    with out.open("wb") as fh:
        for obj in lines:
            fh.write(json_bytes(obj) + b"\n")
    return len(lines), contents.bad_messages, contents.truncated
