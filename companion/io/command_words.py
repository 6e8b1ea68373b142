"""Runtime commands written as command-line words, for ``companion command`` and ``ground
command`` alike.

:func:`command_from_words` turns ``adapt on``, ``setpoint 0 0 0.8``, ``takeoff [z]``, ``land``,
``disarm``, ``status``, ``reset-adaptation`` or ``trajectory ...`` (:func:`trajectory_command`)
into the JSON object of :mod:`companion.core.commands`, or takes one raw JSON object, and checks
it with the vehicle's own parser before anything is sent.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from companion.core.commands import MAX_COMMAND_BYTES, parse_command
from companion.core.errors import ConfigError
from companion.core.trajectory import TRAJECTORY_TYPES, trajectory_from_mapping
from companion.io.files import read_trajectory_table


def command_from_words(words: Sequence[str], force: bool = False) -> dict:
    """The command object of ``words`` (see the module docstring); ``force`` adds
    ``"force": true`` to a ``disarm``.  Raises ValueError (a :class:`CommandError` or
    :class:`ConfigError` among them) naming what was wrong."""
    if not words:
        raise ValueError("no command given")
    if len(words) == 1 and words[0].lstrip().startswith("{"):
        if force:
            raise ValueError("--force goes with the word form of disarm only")
        try:
            obj = json.loads(words[0])
        except json.JSONDecodeError as exc:
            raise ValueError(f"not a JSON object: {exc.msg}") from None
    else:
        obj = _word_command(words, force)
    parse_command(obj)  # the vehicle's own checks: refuse locally what it would refuse
    return obj


def _word_command(words: Sequence[str], force: bool) -> dict:
    name, rest = words[0].replace("-", "_"), list(words[1:])
    obj: dict[str, Any] = {"cmd": name}
    if force:
        if name != "disarm":
            raise ValueError("--force goes with disarm only")
        obj["force"] = True
    if name == "adapt":
        if rest not in (["on"], ["off"]):
            raise ValueError("usage: adapt on|off")
        obj["on"] = rest[0] == "on"
    elif name == "setpoint":
        if len(rest) != 3:
            raise ValueError("usage: setpoint X Y Z")
        obj.update(zip("xyz", (float(w) for w in rest), strict=True))
    elif name == "takeoff" and len(rest) == 1:
        obj["z"] = float(rest[0])
    elif name == "trajectory":
        obj.update(trajectory_command(rest))
    elif rest:
        raise ValueError(f"'{words[0]}' takes no arguments")
    return obj


def trajectory_command(words: Sequence[str]) -> dict:
    """The ``trajectory`` command's fields from command-line words: ``stop``; a ``.toml`` or
    ``.json`` file (read here, sent as its table); or a type and ``key=value`` pairs
    (``figure8 duration=20 a=1.0``; values are JSON: numbers, strings, arrays).  The
    trajectory is checked before it is sent; raises :class:`ConfigError` (a ValueError)."""
    if not words:
        raise ConfigError("trajectory", "usage: trajectory stop | FILE.toml|FILE.json | "
                          "TYPE [key=value ...] (TYPE: figure8, circle, waypoints)")  # fmt: skip
    if list(words) == ["stop"]:
        return {"stop": True}
    first = words[0]
    if first.endswith((".toml", ".json")):
        if len(words) != 1:
            raise ConfigError("trajectory", "a trajectory file comes alone")
        try:
            text = Path(first).read_bytes()
        except OSError as exc:
            raise ConfigError("trajectory", f"cannot read {first}: {exc.strerror}") from None
        table = read_trajectory_table(text, Path(first).suffix)
    elif first not in TRAJECTORY_TYPES and ("." in first or "/" in first):
        raise ConfigError("trajectory", f"{first}: a trajectory file must end in .toml or .json")
    else:
        table: dict[str, Any] = {"type": first}
        for w in words[1:]:
            key, sep, value = w.partition("=")
            if not sep or not key:
                raise ConfigError("trajectory", f"expected key=value, got {w!r}")
            try:
                table[key] = json.loads(value)
            except json.JSONDecodeError:
                table[key] = value
    trajectory_from_mapping(table)
    size = len(json.dumps({"cmd": "trajectory", **table}))
    if size > MAX_COMMAND_BYTES:
        raise ConfigError(
            "trajectory", f"is {size} bytes as a command, more than {MAX_COMMAND_BYTES}: fewer "
            "points, or fewer digits"
        )  # fmt: skip
    return table
