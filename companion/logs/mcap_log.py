"""Flight data as MCAP: typed JSON channels that Foxglove, Lichtblick and PlotJuggler open.

One MCAP file holds, per vehicle ``<vid>``, the channels ``/<vid>/<topic>`` (message encoding
``json``, schema encoding ``jsonschema``; every field's unit and frame is in its schema's
``description``):

==================  ==========================  ==============================================
topic               schema                      content
==================  ==========================  ==============================================
``state``           ``adaptive_flight.State``   beta, beta_d, e, e_dot, s, V', mode, positions
``command_u``       ``adaptive_flight.Command`` u = c^2, c, saturated
``a_hat``           ``adaptive_flight.AHat``    A_hat row-major, ||A_hat - A_hat_0|| / ||A_hat_0||
``mode`` ...        ``adaptive_flight.<Topic>`` the other telemetry topics, as published
``tf``              ``foxglove.FrameTransform`` ``world`` -> ``<vid>/base_link`` (the vehicle)
``setpoint``        ``foxglove.PoseInFrame``    the position set-point (and yaw set-point)
``log``             ``foxglove.Log``            events (mode, failsafe, STATUSTEXT, ...)
==================  ==========================  ==============================================

``world`` is the controller's world frame (x north, y west, z up, metres); ``base_link`` its
body frame (x forward, y left, z up).  The payload of ``state`` / ``command_u`` / ``a_hat`` is
the telemetry message (:mod:`companion.telemetry.messages`: ``v``, ``vehicle``, ``seq`` and the
fields), so a live view, a ground recording and a companion state log carry the same messages.
The Foxglove channels are derived from ``state`` and ``events`` (:func:`derived_messages`).

Crash safety: messages go into compressed chunks of :data:`CHUNK_BYTES`; a file cut off (power
loss, SIGKILL) before its summary is read sequentially by :func:`read_mcap` up to its last
complete chunk, and the reader says it was truncated.  A message that does not decode is
counted in ``bad_messages`` and skipped.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

from mcap.exceptions import McapError
from mcap.records import Channel, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from companion.logs.state_log import SCHEMA, VERSION, StateLog, is_time, json_bytes, load_json

PROFILE = ""  # no ROS profile: plain JSON channels
LIBRARY = "adaptive-flight"
CHUNK_BYTES = 64 * 1024  # a SIGKILL loses at most this much (~2 s of a 50 Hz state log)
HEADER_METADATA = "adaptive-flight"  # the metadata record that carries the file's header
NS = 1_000_000_000
UINT64 = 2**64
UINT32 = 2**32
A0_EVERY = 250  # cycles: A_hat_0 in the state log's a_hat message this often (5 s at 50 Hz)

# -- schemas -------------------------------------------------------------------------------
_VEC4 = "[z, phi, theta, psi]: z in m (world, up), angles in rad (roll, pitch, yaw, FLU)"


def _arr(desc: str, n: int | None = None) -> dict:
    out: dict[str, Any] = {"type": "array", "items": {"type": ["number", "null"]}}
    if n is not None:
        out["minItems"] = out["maxItems"] = n
    return {**out, "description": desc}


def _num(desc: str) -> dict:
    return {"type": ["number", "null"], "description": desc}


_ENVELOPE = {
    "v": {"type": "integer", "description": "telemetry schema version"},
    "vehicle": {"type": "string", "description": "vehicle id"},
    "seq": {"type": "integer", "description": "cycle number since the service started"},
    "t": _num("controller time, s (the service's clock)"),
}

TOPIC_SCHEMAS: dict[str, dict] = {
    "state": {
        "title": "adaptive_flight.State",
        "description": "one control cycle: tracking state of beta = [z, phi, theta, psi]",
        "type": "object",
        "properties": {
            **_ENVELOPE,
            "mode": {"type": "string", "description": "flight mode of the core"},
            "stream": {"type": "boolean", "description": "set-point stream on (attitude fresh)"},
            "beta": _arr("measured beta " + _VEC4, 4),
            "beta_d": _arr("desired beta " + _VEC4, 4),
            "e": _arr("tracking error beta - beta_d (m, rad)", 4),
            "e_dot": _arr("its rate (m/s, rad/s)", 4),
            "s": _arr("sliding variable s = e_dot + Lambda e (m/s, rad/s)", 4),
            "v_prime": _num("Lyapunov derivative V' (eq. 10), positive = growing"),
            "adapting": {"type": "boolean", "description": "A_hat being adapted this cycle"},
            "position": _arr("position, m, world (x north, y west, z up)", 3),
            "velocity": _arr("velocity, m/s, world", 3),
            "position_d": _arr("position set-point, m, world", 3),
            "d_hat": _arr(
                "torque-bias estimate [z, phi, theta, psi] (m/s^2, rad/s^2); only "
                "with [control.robustness] torque_bias",
                4,
            ),  # fmt: skip
        },
    },
    "command_u": {
        "title": "adaptive_flight.Command",
        "description": "the per-motor command of the cycle (PX4 motor order)",
        "type": "object",
        "properties": {
            **_ENVELOPE,
            "u": _arr("u = c^2 per motor, normalized thrust in [0, 1]"),
            "c": _arr("c per motor, normalized actuator command in [0, 1]"),
            "saturated": {"type": "boolean", "description": "a motor hit 0 or 1"},
        },
    },
    "a_hat": {
        "title": "adaptive_flight.AHat",
        "description": "the model estimate A_hat (eq. 6), 4 x N, row-major",
        "type": "object",
        "properties": {
            **_ENVELOPE,
            "shape": _arr("[4, N rotors]", 2),
            "a_hat": _arr("A_hat row by row (rows: z, phi, theta, psi accelerations per u)"),
            "a_hat_0": _arr("A_hat_0 row by row (at start, on change, every few s)"),
            "rel_dev": _num("||A_hat - A_hat_0||_F / ||A_hat_0||_F"),
        },
    },
    "mode": {
        "title": "adaptive_flight.Mode",
        "type": "object",
        "properties": {
            **_ENVELOPE,
            "mode": {"type": "string", "description": "flight mode"},
            "adapting": {"type": "boolean", "description": "A_hat being adapted"},
            "adaptation_enabled": {"type": "boolean", "description": "adaptation switched on"},
        },
    },
    "health": {
        "title": "adaptive_flight.Health",
        "type": "object",
        "properties": {
            **_ENVELOPE,
            "failsafe": {"type": ["string", "null"], "description": "active failsafe, if any"},
            "attitude_age": _num("age of the last attitude sample, s"),
            "mocap_age": _num("age of the last position sample, s"),
            "rejected_attitude": {"type": "integer", "description": "attitude samples refused"},
            "rejected_mocap": {"type": "integer", "description": "position samples refused"},
            "state_log_dropped": {
                "type": "integer",
                "description": "state-log records and events dropped: its writer fell behind",
            },
        },
    },
    "timing": {
        "title": "adaptive_flight.Timing",
        "type": "object",
        "properties": {
            **_ENVELOPE,
            "period_p50_ms": _num("loop period median, ms"),
            "period_p99_ms": _num("loop period p99, ms"),
            "period_max_ms": _num("loop period max, ms"),
            "compute_p50_ms": _num("core step + actuator send median, ms"),
            "compute_p99_ms": _num("core step + actuator send p99, ms"),
            "cpu_percent": _num("the process's CPU, % of one core"),
        },
    },
    "events": {
        "title": "adaptive_flight.Event",
        "type": "object",
        "properties": {
            **_ENVELOPE,
            "kind": {"type": "string", "description": "event kind (mode, failsafe, link ...)"},
            "detail": {"type": "string", "description": "what happened"},
        },
    },
}

_TIME = {
    "type": "object",
    "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer"}},
    "description": "timestamp",
}
_VEC3 = {"type": "object", "properties": {k: {"type": "number"} for k in "xyz"}}
_QUAT = {"type": "object", "properties": {k: {"type": "number"} for k in "xyzw"}}
FOXGLOVE_SCHEMAS: dict[str, dict] = {
    "foxglove.FrameTransform": {
        "title": "foxglove.FrameTransform",
        "type": "object",
        "properties": {
            "timestamp": _TIME,
            "parent_frame_id": {"type": "string"},
            "child_frame_id": {"type": "string"},
            "translation": {**_VEC3, "description": "m, in the parent frame"},
            "rotation": {**_QUAT, "description": "unit quaternion, child to parent"},
        },
    },
    "foxglove.PoseInFrame": {
        "title": "foxglove.PoseInFrame",
        "type": "object",
        "properties": {
            "timestamp": _TIME,
            "frame_id": {"type": "string"},
            "pose": {
                "type": "object",
                "properties": {"position": _VEC3, "orientation": _QUAT},
                "description": "position in m and orientation, in frame_id",
            },
        },
    },
    "foxglove.Log": {
        "title": "foxglove.Log",
        "type": "object",
        "properties": {
            "timestamp": _TIME,
            "level": {"type": "integer", "description": "1 debug, 2 info, 3 warning, 4 error"},
            "message": {"type": "string"},
            "name": {"type": "string"},
            "file": {"type": "string"},
            "line": {"type": "integer"},
        },
    },
}
DERIVED_TOPICS = {
    "tf": "foxglove.FrameTransform",
    "setpoint": "foxglove.PoseInFrame",
    "log": "foxglove.Log",
}
WORLD_FRAME = "world"


def schema_name(topic: str) -> str:
    """The schema name of a per-vehicle topic (``state`` -> ``adaptive_flight.State``)."""
    if topic in DERIVED_TOPICS:
        return DERIVED_TOPICS[topic]
    schema = TOPIC_SCHEMAS.get(topic)
    return schema["title"] if schema else f"adaptive_flight.{topic}"


def schema_for(name: str) -> dict:
    for s in (*TOPIC_SCHEMAS.values(), *FOXGLOVE_SCHEMAS.values()):
        if s["title"] == name:
            return s
    return {"title": name, "type": "object"}


def channel_topic(vid: str, topic: str) -> str:
    return f"/{vid}/{topic}"


def split_channel_topic(topic: str) -> tuple[str, str] | None:
    """``/<vid>/<topic>`` -> (vid, topic); None for any other shape."""
    parts = topic.split("/")
    if len(parts) != 3 or parts[0] or not parts[1] or not parts[2]:
        return None
    return parts[1], parts[2]


# -- Foxglove messages from telemetry messages (pure) ---------------------------------------
def ns_of(t: Any, default: int = 0) -> int:
    """``t`` seconds as integer nanoseconds, or ``default`` where ``t`` is not a time that
    fits (:func:`~companion.logs.state_log.is_time`: finite, 0 <= t < 2**63 ns)."""
    return int(t * NS) if is_time(t) else default


def stamp(t: float) -> dict:
    """Foxglove's ``{"sec", "nsec"}`` of ``t`` seconds (0 for a negative, non-finite or
    too large ``t``: see :func:`ns_of`)."""
    ns = ns_of(t)
    return {"sec": ns // NS, "nsec": ns % NS}


def quaternion(phi: float, theta: float, psi: float) -> dict:
    """Body-to-world unit quaternion of roll ``phi``, pitch ``theta``, yaw ``psi`` (rad, ZYX)."""
    cr, sr = math.cos(phi / 2), math.sin(phi / 2)
    cp, sp = math.cos(theta / 2), math.sin(theta / 2)
    cy, sy = math.cos(psi / 2), math.sin(psi / 2)
    return {
        "x": sr * cp * cy - cr * sp * sy,
        "y": cr * sp * cy + sr * cp * sy,
        "z": cr * cp * sy - sr * sp * cy,
        "w": cr * cp * cy + sr * sp * sy,
    }


def _finite(xs: Any, n: int) -> list[float] | None:
    if not isinstance(xs, list | tuple) or len(xs) < n:
        return None
    if not all(isinstance(x, int | float) and math.isfinite(x) for x in xs[:n]):
        return None
    return [float(x) for x in xs[:n]]


LOG_LEVELS = {"failsafe": 3, "rejected": 3, "statustext": 2}


def derived_messages(vid: str, topic: str, msg: Mapping[str, Any]) -> list[tuple[str, dict]]:
    """The Foxglove messages (topic, message) that a telemetry message implies: ``tf`` (the
    vehicle's pose as a transform; Foxglove's 3-D panel draws the frame) and ``setpoint`` from
    ``state``, ``log`` from ``events``; none from the others or
    from a message without finite numbers where they are needed."""
    t = msg.get("t")
    if not isinstance(t, int | float):
        return []
    ts = stamp(float(t))
    if topic == "events":
        kind = str(msg.get("kind", ""))
        text = f"{kind}: {msg.get('detail', '')}"
        level = LOG_LEVELS.get(kind, 2)
        return [("log", {"timestamp": ts, "level": level, "message": text, "name": vid,
                         "file": "", "line": 0})]  # fmt: skip
    if topic != "state":
        return []
    pos, beta, pos_d, beta_d = (
        _finite(msg.get(k), n)
        for k, n in (("position", 3), ("beta", 4), ("position_d", 3), ("beta_d", 4))
    )
    out: list[tuple[str, dict]] = []
    if pos is not None and beta is not None:
        q = quaternion(*beta[1:4])
        xyz = dict(zip("xyz", pos, strict=True))
        out.append(("tf", {"timestamp": ts, "parent_frame_id": WORLD_FRAME,
                           "child_frame_id": f"{vid}/base_link", "translation": xyz,
                           "rotation": q}))  # fmt: skip
    if pos_d is not None:
        yaw_d = beta_d[3] if beta_d is not None else 0.0
        out.append(("setpoint", _pose(ts, dict(zip("xyz", pos_d, strict=True)),
                                      quaternion(0.0, 0.0, yaw_d))))  # fmt: skip
    return out


def _pose(ts: dict, xyz: dict, q: dict) -> dict:
    return {"timestamp": ts, "frame_id": WORLD_FRAME, "pose": {"position": xyz, "orientation": q}}


# -- the cycle record as telemetry messages (pure) ------------------------------------------
COMMAND_KEYS = ("u", "c", "saturated")


def record_messages(
    vid: str, seq: int, rec: Mapping[str, Any], a0: Sequence[float] = (), with_a0: bool = False
) -> list[tuple[str, dict]]:
    """A state-log cycle record as its ``state``, ``command_u`` and ``a_hat`` messages (the
    telemetry envelope ``v``/``vehicle``/``seq``; every other key of the record is kept, in
    ``state`` unless it belongs to the other two), so :func:`records_from_messages` gives the
    record back.  With A_hat_0 row by row in ``a0``, ``a_hat`` also carries ``rel_dev`` =
    ||A_hat - A_hat_0||_F / ||A_hat_0||_F, and ``a_hat_0`` itself when ``with_a0``."""
    env = {"v": 1, "vehicle": vid, "seq": seq, "t": rec["t"]}
    state = {**env}
    cmd = {**env}
    for k, v in rec.items():
        if k in COMMAND_KEYS:
            cmd[k] = v
        elif k != "a_hat":
            state[k] = v
    out = [("state", state), ("command_u", cmd)]
    if "a_hat" in rec:
        a = list(rec["a_hat"])
        msg = {**env, "shape": [4, len(a) // 4], "a_hat": a}
        if len(a0) == len(a):
            msg["rel_dev"] = math.dist(a, a0) / max(math.hypot(*a0), 1e-12)
            if with_a0:
                msg["a_hat_0"] = list(a0)
        out.append(("a_hat", msg))
    return out


STATE_LOG_DROP = ("v", "vehicle", "seq")  # the envelope record_messages added


def event_message(vid: str, seq: int, t: float, kind: str, detail: str) -> dict:
    """The ``events`` message of an event (the telemetry's shape)."""
    return {"v": 1, "vehicle": vid, "seq": seq, "t": t, "kind": kind, "detail": detail}


def records_from_messages(
    messages: list[tuple[str, dict]], drop: tuple[str, ...] = STATE_LOG_DROP
) -> list[dict]:
    """Cycle records (the state log's shape) from ``state`` + ``command_u`` + ``a_hat``
    messages of one vehicle: the records of every run (:func:`runs_from_messages`) one run
    after the other; the keys ``drop`` are left out (default: the envelope
    :func:`record_messages` added)."""
    return [r for run in runs_from_messages(messages, drop) for r in run]


def runs_from_messages(
    messages: list[tuple[str, dict]], drop: tuple[str, ...] = STATE_LOG_DROP
) -> list[list[dict]]:
    """Cycle records per run of the vehicle, in file order.  A run ends where a topic's
    ``seq`` or ``t`` goes backwards (the vehicle restarted and counts from 1 again); within a
    run ``state`` + ``command_u`` + ``a_hat`` are joined by ``seq``, in seq order, duplicates
    dropped, so a second run never overwrites the first one's cycles."""
    states: dict[tuple[int, int], dict] = {}
    extras: dict[tuple[int, int], dict] = {}
    run_of = _RunCounter()
    for topic, msg in messages:
        seq = msg.get("seq")
        if not isinstance(seq, int) or topic not in ("state", "command_u", "a_hat"):
            continue
        key = (run_of(topic, seq, msg.get("t")), seq)
        if topic == "state" and isinstance(msg.get("t"), int | float):
            states[key] = msg
        elif topic == "command_u":
            extras.setdefault(key, {}).update({k: msg.get(k) for k in COMMAND_KEYS})
        elif topic == "a_hat":
            extras.setdefault(key, {})["a_hat"] = msg.get("a_hat")
    runs: list[list[dict]] = [[] for _ in range(run_of.runs)]
    for key in sorted(states):
        r = {k: v for k, v in states[key].items() if k not in drop}
        r.update(extras.get(key, {}))
        runs[key[0]].append(r)
    return [run for run in runs if run]


class _RunCounter:
    """The run index of a message: per topic, +1 each time ``seq`` or ``t`` goes backwards."""

    def __init__(self) -> None:
        self._last: dict[str, tuple[int, float | None, int]] = {}  # topic -> seq, t, run
        self.runs = 1

    def __call__(self, topic: str, seq: int, t: Any) -> int:
        t = float(t) if is_time(t) else None
        last = self._last.get(topic)
        run = 0
        if last is not None:
            last_seq, last_t, run = last
            if seq < last_seq or (t is not None and last_t is not None and t < last_t):
                run += 1
        self._last[topic] = (seq, t, run)
        self.runs = max(self.runs, run + 1)
        return run


# -- writing ---------------------------------------------------------------------------------
COMPRESSION = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4,
               "none": CompressionType.NONE}  # fmt: skip


class McapFile:
    """An MCAP file of JSON channels, registered on first use.

    :meth:`write` takes a topic, its schema name and a JSON-ready dict (or encoded bytes);
    times are nanoseconds.  ``header`` goes into a metadata record named
    :data:`HEADER_METADATA` (``{"header": <JSON>}``)."""

    def __init__(
        self,
        fh: IO[bytes],
        header: Mapping[str, Any] | None = None,
        compression: str = "zstd",
        chunk_size: int = CHUNK_BYTES,
    ) -> None:
        self.fh = fh
        self.writer = Writer(fh, chunk_size=chunk_size, compression=COMPRESSION[compression])
        self.writer.start(PROFILE, LIBRARY)
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self.messages = 0
        if header is not None:
            self.writer.add_metadata(HEADER_METADATA, {"header": json.dumps(dict(header))})

    def channel(self, topic: str, schema: str) -> int:
        cid = self._channels.get(topic)
        if cid is None:
            sid = self._schemas.get(schema)
            if sid is None:
                data = json.dumps(schema_for(schema)).encode()
                sid = self._schemas[schema] = self.writer.register_schema(
                    schema, "jsonschema", data
                )
            cid = self._channels[topic] = self.writer.register_channel(topic, "json", sid)
        return cid

    def write(
        self,
        topic: str,
        schema: str,
        msg: Mapping[str, Any] | bytes,
        log_ns: int,
        publish_ns: int | None = None,
        sequence: int = 0,
    ) -> None:
        """One message; ValueError (nothing written) for a time outside unsigned 64-bit
        nanoseconds, and orjson's TypeError for a message it cannot encode: every field is
        checked before the writer sees the record, so the file never holds half of one."""
        pub = log_ns if publish_ns is None else publish_ns
        for name, ns in (("log time", log_ns), ("publish time", pub)):
            if isinstance(ns, bool) or not isinstance(ns, int) or not 0 <= ns < UINT64:
                raise ValueError(f"{topic}: {name} {ns!r} is not uint64 nanoseconds")
        data = msg if isinstance(msg, bytes) else json_bytes(msg)
        cid = self.channel(topic, schema)
        self.writer.add_message(cid, log_ns, data, pub, sequence % UINT32)
        self.messages += 1

    def flush(self) -> None:
        """Close the open chunk (if it holds a message) and write it out: everything written so
        far is then readable after a crash (at the cost of smaller chunks, compressed less)."""
        self.writer.flush()

    def finish(self) -> None:
        self.writer.finish()


def write_vehicle_message(
    f: McapFile, vid: str, topic: str, msg: Mapping[str, Any], log_ns: int, payload: bytes = b""
) -> None:
    """A telemetry message on ``/<vid>/<topic>`` and the Foxglove messages it implies.

    ``payload`` is the message as received (written as is when given)."""
    seq = msg.get("seq")
    seq = seq if isinstance(seq, int) else 0
    pub = ns_of(msg.get("t"), log_ns)  # publish time = the vehicle's t, if it fits
    f.write(channel_topic(vid, topic), schema_name(topic), payload or msg, log_ns, pub, seq)
    for dtopic, dmsg in derived_messages(vid, topic, msg):
        f.write(channel_topic(vid, dtopic), DERIVED_TOPICS[dtopic], dmsg, log_ns, pub, seq)


# -- reading ---------------------------------------------------------------------------------
@dataclass
class McapMessage:
    topic: str
    schema: str
    log_ns: int
    publish_ns: int
    msg: dict


@dataclass
class McapContents:
    """What :func:`read_mcap` found: the header metadata, the decoded messages in file order,
    and what was wrong (messages that did not decode, a file cut off)."""

    header: dict
    messages: list[McapMessage] = field(default_factory=list)
    channels: dict[str, str] = field(default_factory=dict)  # topic -> schema name
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    bad_messages: int = 0
    truncated: str = ""  # why reading stopped before the end ("" if the file is complete)

    def by_topic(self, topic: str) -> list[McapMessage]:
        return [m for m in self.messages if m.topic == topic]


def is_mcap(path: str | Path) -> bool:
    """Whether ``path`` starts with the MCAP magic."""
    with Path(path).open("rb") as fh:
        return fh.read(8) == b"\x89MCAP0\r\n"


def _records(fh: IO[bytes], contents: McapContents) -> Iterator[Any]:
    """The file's records in order; stops (and notes why) at a truncated or corrupt record."""
    reader = StreamReader(fh, validate_crcs=True)
    it = iter(reader.records)
    while True:
        try:
            rec = next(it)
        except StopIteration:
            return
        except (McapError, ValueError, EOFError, OSError, RuntimeError) as exc:
            contents.truncated = f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__
            return
        except Exception as exc:  # a decompressor's error on a cut chunk (lz4 / zstd types)
            contents.truncated = f"{type(exc).__name__}: {exc}"
            return
        yield rec


def read_mcap(path: str | Path) -> McapContents:
    """Every message of an MCAP file, in file order, read sequentially (no summary needed):
    a file cut off by a crash is read up to its last complete chunk (``truncated`` says so),
    and a message that is not a JSON object is counted in ``bad_messages``.  Raises ValueError
    for a file that is not MCAP."""
    if not is_mcap(path):
        raise ValueError(f"{path}: not an MCAP file (no MCAP magic)")
    contents = McapContents(header={})
    schemas: dict[int, str] = {}
    channels: dict[int, tuple[str, str]] = {}
    with Path(path).open("rb") as fh:
        for rec in _records(fh, contents):
            if isinstance(rec, Schema):
                schemas[rec.id] = rec.name
            elif isinstance(rec, Channel):
                channels[rec.id] = (rec.topic, schemas.get(rec.schema_id, ""))
                contents.channels[rec.topic] = channels[rec.id][1]
            elif isinstance(rec, Metadata):
                contents.metadata[rec.name] = dict(rec.metadata)
            elif isinstance(rec, Message):
                _add_message(contents, channels, rec)
    meta = contents.metadata.get(HEADER_METADATA, {})
    try:
        header = json.loads(meta.get("header", "{}"))
    except ValueError:
        header = {}
    contents.header = header if isinstance(header, dict) else {}
    return contents


def _add_message(contents: McapContents, channels: dict, rec: Message) -> None:
    ch = channels.get(rec.channel_id)
    try:
        msg = load_json(rec.data) if ch is not None else None
    except ValueError:
        msg = None
    if not isinstance(msg, dict):
        contents.bad_messages += 1
        return
    contents.messages.append(McapMessage(ch[0], ch[1], rec.log_time, rec.publish_time, msg))


def vehicle_messages(contents: McapContents) -> dict[str, list[tuple[str, dict]]]:
    """Per vehicle, its (topic, message) pairs of ``/<vid>/<topic>`` channels, in file order."""
    out: dict[str, list[tuple[str, dict]]] = {}
    for m in contents.messages:
        parts = split_channel_topic(m.topic)
        if parts is not None:
            out.setdefault(parts[0], []).append((parts[1], m.msg))
    return out


def state_log_from_mcap(path: str | Path) -> tuple[StateLog, McapContents]:
    """An MCAP state log as a :class:`StateLog` (the JSON Lines reader's result: the header,
    the cycle records, the events as ``{"event", "t", "detail"}``; ``bad_lines`` counts the
    messages that did not decode, plus one if the file was cut off)."""
    contents = read_mcap(path)
    if contents.header.get("schema") != SCHEMA:
        raise ValueError(f"{path}: not a state log (no '{SCHEMA}' header metadata)")
    msgs = [pair for pairs in vehicle_messages(contents).values() for pair in pairs]
    events = [
        {"event": m.get("kind"), "t": m.get("t"), "detail": m.get("detail")}
        for topic, m in msgs
        if topic == "events"
    ]
    records = records_from_messages(msgs)
    if contents.truncated and len(records) > 1 and records[-1].keys() != records[0].keys():
        records.pop()  # the cut went through the last cycle's messages
    log = StateLog(contents.header, records, events)
    log.bad_lines = contents.bad_messages + (1 if contents.truncated else 0)
    return log, contents


# -- the service's state log as MCAP ---------------------------------------------------------
class McapStateLog:
    """The per-cycle state log as MCAP over rotating files, with
    :class:`~companion.logs.log_files.RotatingStateLog`'s interface (``record``, ``event``,
    ``close``).  Never raises into the control loop: an error is counted (``errors``,
    ``last_error``) and the file given up until the next record opens a new part.

    ``logs`` is a :class:`~companion.logs.log_files.LogDirectory`; every part starts with the
    header metadata (plus ``"part"``) and is a complete MCAP file once closed."""

    suffix = ".mcap"

    def __init__(
        self,
        logs: Any,
        header: dict,
        vehicle_id: str,
        stem: str = "state",
        flush_every: int = 50,
        on_open: Callable[[Path], None] | None = None,
        compression: str = "lz4",
    ) -> None:
        self.logs, self.stem, self.vid = logs, stem, vehicle_id
        self.header = {"schema": SCHEMA, "version": VERSION, **header}
        self.flush_every, self.on_open, self.compression = flush_every, on_open, compression
        self.path: Path | None = None
        self.files = 0
        self.errors = 0
        self.last_error = ""
        self._file: McapFile | None = None
        self._fh: IO[bytes] | None = None
        self._pending = 0
        self._seq = 0
        a0 = header.get("a_hat_0")
        self._a0 = [float(x) for row in a0 for x in row] if isinstance(a0, list) else []

    def _open(self) -> McapFile:
        self._close_file()
        self.files += 1
        self.path, self._fh = self.logs.open_part(self.stem, self.suffix, self.files)
        self._file = McapFile(self._fh, {**self.header, "part": self.files}, self.compression)
        self.logs.prune()
        if self.on_open is not None:
            self.on_open(self.path)
        return self._file

    def _write(self, messages: list[tuple[str, dict]], t: float) -> None:
        try:
            f = self._file
            if f is None or (
                f.messages and self._fh.tell() > self.logs.policy.max_file_bytes  # type: ignore[union-attr]
            ):
                f = self._open()
            log_ns = ns_of(t)
            for topic, msg in messages:
                write_vehicle_message(f, self.vid, topic, msg, log_ns)
            self._pending += 1
            if self._pending >= self.flush_every:
                self._pending = 0
                self._fh.flush()  # type: ignore[union-attr]
        except (OSError, McapError, ValueError, TypeError) as exc:
            self.errors += 1
            self.last_error = f"{type(exc).__name__}: {exc}"
            self._close_file(finish=False)

    def record(self, rec: dict) -> None:
        self._seq += 1
        with_a0 = self._seq % A0_EVERY == 1  # and at the start
        self._write(record_messages(self.vid, self._seq, rec, self._a0, with_a0), rec["t"])

    def event(self, t: float, kind: str, detail: str) -> None:
        self._write([("events", event_message(self.vid, self._seq, t, kind, detail))], t)

    def _close_file(self, finish: bool = True) -> None:
        if self._file is not None and finish:
            try:
                self._file.finish()
            except (OSError, McapError) as exc:
                self.errors += 1
                self.last_error = f"{type(exc).__name__}: {exc}"
        self._file = None
        if not self.logs.close_part(self.path, self._fh):
            self.errors += 1
        self._fh = None

    def close(self) -> None:
        self._close_file()
