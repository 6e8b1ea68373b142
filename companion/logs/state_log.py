"""The per-cycle controller state log: JSON Lines, one object per line.

Line 1 is a header ``{"schema": "adaptive-flight/state-log", "version": 1, ...}`` with the
rotor count, control rate and A_hat_0; every other line is either a cycle record (key ``"t"``
and the fields of :class:`~companion.core.flight.CycleOutput`, plus ``a_hat`` row-major) or an event
(key ``"event"``).  JSON Lines because a non-Python tool reads it line by line, and because a
log cut off mid-write (power loss, SIGKILL) loses at most its last line: :func:`read_state_log`
skips a truncated or corrupt line and counts it instead of failing.
Writing goes through :class:`companion.logs.log_files.RotatingStateLog` (size-bounded parts);
the service calls it on a writer thread of its own (:mod:`companion.service.log_writer`).
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import orjson

SCHEMA = "adaptive-flight/state-log"
VERSION = 1
#: Upper bound (exclusive) of a time in s: times are written as unsigned 64-bit nanoseconds
#: (MCAP), and 2**63 ns (about 292 years) leaves every product of such a time in range.
T_LIMIT_S = 2**63 / 1e9


def json_bytes(obj: Any) -> bytes:
    """Compact UTF-8 JSON of ``obj``; non-finite floats become null (JSON has no NaN).

    The one JSON encoder of everything written every cycle (state log, telemetry): orjson
    takes ~1 us for a cycle record where ``json.dumps`` took ~22 us (hot; 5-10x more on the
    cold caches of a 50 Hz loop).  Floats keep their shortest round-trip form (``1e-05`` may be
    written ``0.00001``: the same number); numpy scalars and arrays are accepted."""
    return orjson.dumps(obj, option=orjson.OPT_SERIALIZE_NUMPY)


def is_plain_json(obj: Any) -> bool:
    """Whether :func:`json_bytes` can write ``obj`` back: no lone surrogate in a string, no
    integer beyond 64 bits, no nesting deeper than orjson's limit (254)."""
    try:
        orjson.dumps(obj)
    except (TypeError, ValueError, RecursionError):
        return False
    return True


def load_json(text: str | bytes) -> Any:
    """``text`` as JSON that :func:`json_bytes` can write back; ValueError for anything else
    (not JSON, too many digits, nesting too deep for the parser or the encoder, a lone
    surrogate, an integer beyond 64 bits)."""
    try:
        obj = json.loads(text)
    except RecursionError:
        raise ValueError("JSON nested too deep") from None
    except UnicodeDecodeError as exc:
        raise ValueError(f"not UTF-8: {exc}") from None
    if not is_plain_json(obj):
        raise ValueError("JSON that cannot be written back (lone surrogate, integer beyond "
                         "64 bits or nesting too deep)")  # fmt: skip
    return obj


def is_time(t: Any) -> bool:
    """Whether ``t`` is a time in s that fits unsigned 64-bit nanoseconds: a finite number,
    0 <= t < :data:`T_LIMIT_S` (not a bool)."""
    if isinstance(t, bool) or not isinstance(t, int | float):
        return False
    if isinstance(t, float) and not math.isfinite(t):
        return False
    return 0 <= t < T_LIMIT_S  # exact for an int of any size


#: The shape of the fields a cycle record or a telemetry message may carry: fixed-width vectors
#: (elements numbers or null; the vector itself may be null), number lists, matrices (row by
#: row, or a list of rows), numbers or null, booleans, strings.  A field absent is fine; one of
#: another shape makes the record unusable.
VECTOR_WIDTHS = {"beta": 4, "beta_d": 4, "e": 4, "e_dot": 4, "s": 4, "d_hat": 4,
                 "position": 3, "velocity": 3, "position_d": 3}  # fmt: skip
NUMBER_LISTS = ("u", "c")
MATRICES = ("a_hat", "a_hat_0")
NUMBERS = ("v_prime", "rel_dev")
FLAGS = ("stream", "adapting", "saturated", "adaptation_enabled")
TEXTS = ("mode", "kind", "detail", "event")


def _is_number(x: Any) -> bool:
    return x is None or (isinstance(x, int | float) and not isinstance(x, bool))


def _is_numbers(xs: Any, width: int | None) -> bool:
    if xs is None:
        return True
    if not isinstance(xs, list) or (width is not None and len(xs) != width):
        return False
    return all(_is_number(x) for x in xs)


def _is_matrix(xs: Any) -> bool:
    if isinstance(xs, list) and xs and all(isinstance(row, list) for row in xs):
        return all(_is_numbers(row, None) for row in xs)
    return _is_numbers(xs, None)


def field_problem(obj: Mapping[str, Any]) -> str | None:
    """What is wrong with the known fields of ``obj`` (see :data:`VECTOR_WIDTHS` ...), or
    None; ``t``, when present, must be :func:`is_time`."""
    if "t" in obj and not is_time(obj["t"]):
        return f"t {str(obj['t'])[:40]!r} is not a time in [0, {T_LIMIT_S:.4g}) s"
    for key, width in VECTOR_WIDTHS.items():
        if key in obj and not _is_numbers(obj[key], width):
            return f"{key} is not {width} numbers"
    for key in NUMBER_LISTS:
        if key in obj and not _is_numbers(obj[key], None):
            return f"{key} is not a list of numbers"
    for key in MATRICES:
        if key in obj and not _is_matrix(obj[key]):
            return f"{key} is neither numbers nor rows of numbers"
    for key in NUMBERS:
        if key in obj and not _is_number(obj[key]):
            return f"{key} is not a number"
    for key in FLAGS:
        if key in obj and not isinstance(obj[key], bool):
            return f"{key} is not true or false"
    for key in TEXTS:
        if key in obj and not isinstance(obj[key], str):
            return f"{key} is not a string"
    return None


def cycle_record(out: Any, a_hat: Sequence[float] | None = None, extra: dict | None = None) -> dict:
    """A JSON-ready dict from a :class:`~companion.core.flight.CycleOutput`; ``a_hat`` row by row
    (the controller's ``a_hat_flat``)."""
    rec = {
        "t": out.t,
        "mode": str(out.mode),
        "stream": out.stream,
        "beta": list(out.beta),
        "beta_d": list(out.beta_d),
        "e": list(out.e),
        "e_dot": list(out.e_dot),
        "s": list(out.s),
        "u": list(out.u),
        "c": list(out.c),
        "v_prime": out.v_prime,
        "adapting": out.adapting,
        "saturated": out.saturated,
        "position": list(out.position),
        "velocity": list(out.velocity),
        "position_d": list(out.position_d),
    }
    if a_hat is not None:
        rec["a_hat"] = list(a_hat)
    if extra:
        rec.update(extra)
    return rec


@dataclass
class StateLog:
    """A parsed state log: header, cycle records, events and how many lines were unreadable."""

    header: dict
    records: list[dict] = field(default_factory=list)
    events: list[dict] = field(default_factory=list)
    bad_lines: int = 0
    truncated: str = ""  # why the file ends early ("" if its last line is whole)


def json_objects(lines: Iterable[str]) -> Iterator[tuple[int, dict | None]]:
    """(line index, object) for each non-blank JSON Lines line; None where the line is not a
    JSON object that :func:`json_bytes` can write back (truncated by an interrupted write,
    corrupt, nested too deep, numbers beyond 64 bits: see :func:`load_json`)."""
    for i, line in enumerate(lines):
        line = line.strip()
        if not line:
            continue
        try:
            obj = load_json(line)
        except ValueError:
            yield i, None
            continue
        yield i, obj if isinstance(obj, dict) else None


TAIL_BYTES = 1 << 20


def cut_off(path: str | Path) -> str:
    """``"last line cut off"`` if the file ends in a line that is not complete JSON (an
    interrupted write), else ``""``.  Reads at most the last :data:`TAIL_BYTES` bytes."""
    with Path(path).open("rb") as fh:
        size = fh.seek(0, 2)
        fh.seek(max(size - TAIL_BYTES, 0))
        tail = fh.read()
    last = tail.rsplit(b"\n", 1)[-1].strip()
    if not last:
        return ""
    try:
        load_json(last)
    except ValueError:
        return "last line cut off"
    return ""


def parse_state_lines(lines: Iterable[str]) -> StateLog:
    """The header (line 1), cycle records and events of a state log's lines.  A line that is
    neither, or whose fields have the wrong shape (:func:`field_problem`; a record needs a
    ``t``), is counted in ``bad_lines`` and dropped."""
    log = StateLog(header={})
    for i, obj in json_objects(lines):
        if obj is not None and i == 0 and obj.get("schema") == SCHEMA:
            log.header = obj
        elif obj is None or field_problem(obj) is not None:
            log.bad_lines += 1
        elif "event" in obj:
            log.events.append(obj)
        elif "t" in obj:
            log.records.append(obj)
        else:
            log.bad_lines += 1
    return log


def read_state_log(path: str | Path, require_header: bool = True) -> StateLog:
    """Read a state log; truncated or corrupt lines are skipped and counted in ``bad_lines``.
    ValueError if line 1 is not the header, unless ``require_header`` is False (the caller
    recognised the file by its records: the header, lost, is counted as a bad line)."""
    with Path(path).open(encoding="utf-8", errors="replace") as fh:
        log = parse_state_lines(fh)
    log.truncated = cut_off(path)
    if require_header and log.header.get("schema") != SCHEMA:
        raise ValueError(f"{path}: not a state log (missing '{SCHEMA}' header)")
    return log
