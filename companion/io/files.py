"""Files at the edge: configuration-like tables (TOML / JSON) and where state lives.

* :func:`read_text_file`, :func:`load_toml` -- a configuration file, every problem a
  :class:`~companion.core.errors.ConfigError` naming the file (and the line);
* :func:`read_trajectory_table`, :func:`load_trajectory` -- a trajectory file (``.toml`` or
  ``.json``) into the table of :func:`companion.core.trajectory.trajectory_from_mapping`;
* :func:`state_path` -- a relative path under systemd's ``$STATE_DIRECTORY``.
"""

from __future__ import annotations

import json
import os
import stat
import sys
import tomllib
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from companion.core.errors import ConfigError
from companion.core.trajectory import Trajectory, trajectory_from_mapping

MAX_FILE_BYTES = 1_000_000  # a configuration is a few kB; anything this large is not one


def read_text_file(path: str | Path, max_bytes: int = MAX_FILE_BYTES) -> str:
    """A regular file of UTF-8 text of at most ``max_bytes``; anything else is a ConfigError
    naming the file (missing, a directory, a device, unreadable, too large, not UTF-8)."""
    p = Path(path)
    try:
        st = p.stat()
        if stat.S_ISDIR(st.st_mode):
            raise ConfigError(str(p), "is a directory, not a file")
        if not stat.S_ISREG(st.st_mode):
            raise ConfigError(str(p), "is not a regular file")
        if st.st_size > max_bytes:
            raise ConfigError(str(p), f"is too large ({st.st_size} bytes > {max_bytes})")
        with p.open("rb") as fh:
            raw = fh.read(max_bytes + 1)
    except FileNotFoundError:
        raise ConfigError(str(p), "file not found") from None
    except OSError as exc:
        raise ConfigError(str(p), f"cannot read: {exc.strerror or exc}") from None
    if len(raw) > max_bytes:
        raise ConfigError(str(p), f"is too large (> {max_bytes} bytes)")
    try:
        return raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ConfigError(str(p), f"is not UTF-8 text (byte {exc.start}: {exc.reason})") from None


def load_toml(path: str | Path) -> dict[str, Any]:
    """Read a TOML file; any problem is a ConfigError naming the file (and the line)."""
    text = read_text_file(path)
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(str(path), f"not valid TOML: {exc}") from None
    except ValueError as exc:  # Python's own limit, hit by a number of thousands of digits
        if "integer string conversion" in str(exc):
            raise ConfigError(str(path), "not usable TOML: an integer of more than "
                              f"{sys.get_int_max_str_digits()} digits") from None  # fmt: skip
        raise ConfigError(str(path), f"not usable TOML: {type(exc).__name__}: {exc}") from None
    except (RecursionError, MemoryError) as exc:  # nesting too deep, a file too large to hold
        raise ConfigError(str(path), f"not usable TOML: {type(exc).__name__}") from None


def load_trajectory(path: str | Path) -> Trajectory:
    """A trajectory from a ``.toml`` or ``.json`` file (the table of
    :func:`trajectory_from_mapping`); errors name the file and the field."""
    p = Path(path)
    try:
        text = p.read_bytes()
    except OSError as exc:
        raise ConfigError("trajectory", f"cannot read {p}: {exc.strerror}") from None
    return trajectory_from_mapping(read_trajectory_table(text, p.suffix), "trajectory")


def read_trajectory_table(text: bytes, suffix: str) -> dict:
    """The table of a trajectory file's bytes (``suffix`` ``.toml`` or ``.json``)."""
    try:
        if suffix == ".toml":
            return tomllib.loads(text.decode("utf-8"))
        if suffix == ".json":
            data = json.loads(text)
            if not isinstance(data, dict):
                raise ConfigError("trajectory", "a JSON trajectory must be an object")
            return data
    except (UnicodeDecodeError, tomllib.TOMLDecodeError, json.JSONDecodeError) as exc:
        raise ConfigError("trajectory", f"not valid {suffix[1:].upper()}: {exc}") from None
    raise ConfigError("trajectory", f"file must end in .toml or .json, got {suffix or 'none'!r}")


def state_path(path: str | Path, env: Mapping[str, str] | None = None) -> Path:
    """An absolute ``path`` as is; a relative one under ``$STATE_DIRECTORY`` (first entry) if
    systemd set it (``StateDirectory=``), else under the working directory."""
    p = Path(path)
    if p.is_absolute():
        return p
    env = os.environ if env is None else env
    state = env.get("STATE_DIRECTORY", "").split(":")[0]
    return Path(state) / p if state else Path.cwd() / p
