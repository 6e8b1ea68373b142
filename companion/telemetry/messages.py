"""The telemetry messages: key expressions, the schema of each topic, encoding and decoding.

What is published (docs/telemetry.md has the full, versioned schema) under
``<prefix>/<vehicle-id>/<topic>``:

=============  ===============================================================================
``state``      beta, beta_d, e, e_dot, s, V', mode, position/velocity (every decimated cycle)
``command_u``  u = c^2, c, saturated (every decimated cycle)
``a_hat``      A_hat row-major, ||A_hat - A_hat_0|| / ||A_hat_0||; A_hat_0 at start, on change
               and every few seconds (every decimated cycle)
``mode``       mode, adapting, adaptation enabled (on change and at 1 Hz)
``health``     failsafe, sensor ages, rejected samples, link status, telemetry drops, state-log
               drops (status rate)
``timing``     loop period p50/p99/max, compute time, publish cost on the loop, the
               process's CPU % of one core since the previous one (status rate)
``events``     every :class:`~companion.core.flight.Event` of the core or the service
=============  ===============================================================================

Encoding: UTF-8 JSON objects, one per sample, each with ``"v"`` (schema version) and
``"vehicle"``.  JSON because every language reads it without a schema compiler, a recording is
plain JSON Lines, and encoding (orjson) costs a few us per message on the publisher thread (see
:mod:`lab.bench_telemetry`), which never runs on the control loop.
Every builder here is a pure function of plain data (a cycle's
:class:`~companion.telemetry.snapshot.CycleSnapshot` fields, an event).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

from companion.core.flight import CycleOutput, Event, Mode
from companion.logs.state_log import cycle_record, field_problem, json_bytes, load_json

SCHEMA_VERSION = 1
TOPICS = ("state", "command_u", "a_hat", "mode", "health", "timing", "events")
COMMAND_TOPIC = "command"


class SchemaError(ValueError):
    """A payload that is not a telemetry message of a known schema version."""


# -- schema ---------------------------------------------------------------------------------------
def key_expr(prefix: str, vehicle_id: str, topic: str) -> str:
    return f"{prefix}/{vehicle_id}/{topic}"


def split_key(key: str) -> tuple[str, str, str] | None:
    """``prefix/vehicle/topic`` -> its three parts (None for any other shape)."""
    parts = str(key).split("/")
    if len(parts) != 3 or not all(parts):
        return None
    return parts[0], parts[1], parts[2]


def encode(msg: dict) -> bytes:
    """Compact JSON; non-finite floats become null (JSON has no NaN)."""
    return json_bytes(msg)


def decode(payload: bytes | bytearray | memoryview | str) -> dict:
    """A telemetry message from its payload; raises :class:`SchemaError` on anything else.

    What decodes is usable by every ground tool as it is (:func:`check_message`): JSON that
    :func:`encode` writes back, the envelope of the schema version, times that fit unsigned
    64-bit nanoseconds, and the known fields in their shape."""
    try:
        obj = load_json(bytes(payload) if not isinstance(payload, str) else payload)
    except ValueError as exc:
        raise SchemaError(f"not JSON: {exc}") from None
    return check_message(obj)


def check_message(obj: Any) -> dict:
    """``obj`` if it is a telemetry message of the known schema version whose fields have
    their shape: ``seq`` a non-negative integer, ``vehicle`` a string, ``t`` a time in
    [0, 2**63 ns) and every known field of the state log's shape
    (:func:`~companion.logs.state_log.field_problem`); SchemaError naming what is wrong.
    ``obj`` must already be plain JSON (:func:`~companion.logs.state_log.load_json`)."""
    if not isinstance(obj, dict):
        raise SchemaError("not a JSON object")
    if obj.get("v") != SCHEMA_VERSION:
        raise SchemaError(f"unknown schema version {str(obj.get('v'))[:40]!r}")
    seq = obj.get("seq", 0)
    if isinstance(seq, bool) or not isinstance(seq, int) or seq < 0:
        raise SchemaError("seq is not a non-negative integer")
    if not isinstance(obj.get("vehicle", ""), str):
        raise SchemaError("vehicle is not a string")
    problem = field_problem(obj)
    if problem is not None:
        raise SchemaError(problem)
    return obj


def state_message(vid: str, seq: int, out: CycleOutput, wall: float) -> dict:
    """The ``state`` message: the state log's cycle record minus the commands (``command_u``)."""
    rec = cycle_record(out)
    for key in ("u", "c", "saturated"):
        del rec[key]
    return {"v": SCHEMA_VERSION, "vehicle": vid, "seq": seq, "wall": wall, **rec}


def command_message(vid: str, seq: int, out: CycleOutput) -> dict:
    return {
        "v": SCHEMA_VERSION,
        "vehicle": vid,
        "seq": seq,
        "t": out.t,
        "u": list(out.u),
        "c": list(out.c),
        "saturated": out.saturated,
    }


def relative_deviation(a_hat: Sequence[float], a0: Sequence[float]) -> float:
    """||A_hat - A_hat_0||_F / ||A_hat_0||_F of the flattened matrices (math.dist / hypot: no
    numpy calls on the publisher thread for 16 or 24 numbers)."""
    return math.dist(a_hat, a0) / max(math.hypot(*a0), 1e-12)


def a_hat_message(
    vid: str, seq: int, t: float, a_hat: Sequence[float], a0: Sequence[float], with_a0: bool
) -> dict:
    """``a_hat`` and ``a0``: 4 x N matrices row by row (``a_hat_flat``), plain floats."""
    flat, flat0 = list(a_hat), list(a0)
    msg = {
        "v": SCHEMA_VERSION,
        "vehicle": vid,
        "seq": seq,
        "t": t,
        "shape": [4, len(flat) // 4],
        "a_hat": flat,
        "rel_dev": relative_deviation(flat, flat0),
    }
    if with_a0:
        msg["a_hat_0"] = flat0
    return msg


def event_message(vid: str, seq: int, event: Event) -> dict:
    return {
        "v": SCHEMA_VERSION,
        "vehicle": vid,
        "seq": seq,
        "t": event.t,
        "kind": event.kind,
        "detail": event.detail,
    }


def failsafe_state(out: CycleOutput) -> str | None:
    """What failsafe (if any) the cycle is in: ``attitude_stale`` or ``mocap_stale``."""
    if not out.stream:
        return "attitude_stale"
    if out.mode is Mode.BLIND_DESCENT:
        return "mocap_stale"
    return None
