"""``ground convert IN OUT``: between the project's flight formats, by the output's suffix.

=====================================  ===========================================
input                                  output
=====================================  ===========================================
companion state log (``.jsonl``)       ``.mcap`` (the MCAP state log's channels)
ground recording (``.jsonl``)          ``.mcap`` (what ``ground record X.mcap`` writes)
MAVLink telemetry log (``.tlog``)      ``.mcap`` (``/mavlink/<TYPE>``, STATUSTEXT as Log)
MCAP state log or recording            ``.jsonl`` (the JSON Lines format it came from)
=====================================  ===========================================

A conversion keeps the cycle records: ``ground report`` gives the same table for both files.
"""

from __future__ import annotations

import os
import secrets
from collections.abc import Callable
from pathlib import Path
from typing import NamedTuple

from companion.ground.mcap_files import McapRecorder, mcap_to_jsonl, state_log_to_mcap, tlog_to_mcap
from companion.ground.recording import file_kind, read_recording
from companion.logs.state_log import SCHEMA, VERSION, StateLog, read_state_log
from companion.telemetry.messages import encode


class Conversion(NamedTuple):
    """What :func:`convert` did: what was converted, how many records/messages it wrote, how
    many input lines (MCAP: messages) it skipped, why the input ends early (``""`` if whole),
    and whether the input's header line was unreadable (the file recognised by its records)."""

    what: str
    written: int
    bad_lines: int = 0
    truncated: str = ""
    header_lost: bool = False


def _vehicle_id(log: StateLog, path: Path) -> str:
    telemetry = (log.header.get("config") or {}).get("telemetry") or {}
    return str(telemetry.get("vehicle_id") or log.header.get("vehicle_id") or path.stem)


def recording_to_mcap(path: Path, out: Path) -> Conversion:
    rec = read_recording(path, require_header=False)
    rec_out = McapRecorder(out, str(rec.header.get("subscribed", "adaptive/**")), force=True)
    try:
        for sample in rec.samples:
            rec_out.write(sample["key"], encode(sample["msg"]), float(sample["rx"]))
    finally:
        rec_out.close()
    return Conversion("recording -> mcap", rec_out.file.messages, rec.bad_lines, rec.truncated,
                      not rec.header)  # fmt: skip


def _state_log_to_mcap(path: Path, out: Path) -> Conversion:
    log = read_state_log(path, require_header=False)
    lost = not log.header
    if lost:  # the records are a state log's: the output says so
        log.header = {"schema": SCHEMA, "version": VERSION}
    n = state_log_to_mcap(log, out, _vehicle_id(log, path))
    return Conversion("state log -> mcap", n, log.bad_lines, log.truncated, lost)


def convert(src: str | Path, dst: str | Path, force: bool = False) -> Conversion:
    """Convert ``src`` to the format of ``dst``'s suffix (``.mcap`` or ``.jsonl``).

    ValueError for a pair it cannot do, and for an existing ``dst`` unless ``force``.  The
    output is written to a temporary file next to ``dst`` and renamed to ``dst`` only once
    complete: a conversion that fails leaves no ``dst`` (and an existing one untouched)."""
    src, dst = Path(src), Path(dst)
    if src.resolve() == dst.resolve():
        raise ValueError("input and output are the same file")
    to_mcap = dst.suffix == ".mcap"
    if not to_mcap and dst.suffix != ".jsonl":
        raise ValueError(f"{dst}: the output must end in .mcap or .jsonl")
    if dst.is_dir():
        raise ValueError(f"{dst} is a directory")
    if dst.exists() and not force:
        raise ValueError(f"{dst} exists; --force overwrites it")
    return _via_temporary(dst, _converter(src, to_mcap))


def _converter(src: Path, to_mcap: bool) -> Callable[[Path], Conversion]:
    """The conversion of ``src`` as a function of the output path; ValueError for a pair it
    cannot do."""
    if src.suffix == ".tlog":
        if not to_mcap:
            raise ValueError("a .tlog converts to .mcap only")
        return lambda out: Conversion("tlog -> mcap", tlog_to_mcap(src, out))
    kind = file_kind(src)
    is_mcap = kind.startswith("mcap-")
    if is_mcap and to_mcap or not is_mcap and not to_mcap:
        raise ValueError(f"{src} is already {'MCAP' if is_mcap else 'JSON Lines'}")
    if is_mcap:
        what = f"{kind.removeprefix('mcap-')} mcap -> jsonl"
        return lambda out: Conversion(what, *mcap_to_jsonl(src, out))
    if kind == "recording":
        return lambda out: recording_to_mcap(src, out)
    return lambda out: _state_log_to_mcap(src, out)


def _via_temporary(dst: Path, write: Callable[[Path], Conversion]) -> Conversion:
    """``write`` to a hidden file in ``dst``'s directory, renamed to ``dst`` on success and
    deleted on any failure."""
    dst.parent.mkdir(parents=True, exist_ok=True)
    tmp = dst.with_name(f".{dst.name}.{os.getpid()}.{secrets.token_hex(4)}.part")
    try:
        done = write(tmp)
        os.replace(tmp, dst)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return done
