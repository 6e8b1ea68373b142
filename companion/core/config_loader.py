"""Dataclass configuration from TOML tables, with errors that name the key.

:func:`from_mapping` builds any (nested, frozen) dataclass from a mapping, checking every value's
type against the dataclass annotations and refusing unknown keys, so a typo in a config file is
an error that names the key instead of a silently ignored setting.  Range checks live with each
dataclass, in its ``validate(prefix)`` method.
"""

from __future__ import annotations

import dataclasses
import math
import types
import typing
from collections.abc import Mapping
from enum import Enum
from typing import Any, TypeVar

from companion.core.errors import ConfigError

T = TypeVar("T")

MAX_INT = 2**63  # integers beyond +-2^63 are out of every range


def _type_name(tp: Any) -> str:
    return getattr(tp, "__name__", str(tp))


def _short(value: Any, limit: int = 60) -> str:
    """``repr(value)``, cut to ``limit`` characters (a 4,000-digit integer is not shown)."""
    text = repr(value)
    return text if len(text) <= limit else f"{text[:limit]}... ({len(text)} characters)"


def _convert(tp: Any, value: Any, key: str) -> Any:
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        options = typing.get_args(tp)
        if value is None and type(None) in options:
            return None
        errors = []
        for option in options:
            if option is type(None):
                continue
            try:
                return _convert(option, value, key)
            except ConfigError as exc:
                errors.append(exc.reason)
        raise ConfigError(key, "; ".join(errors))
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, Mapping):
            raise ConfigError(key, f"must be a table, got {type(value).__name__}")
        return from_mapping(tp, value, key)
    if origin is tuple:
        args = typing.get_args(tp)
        if not isinstance(value, list | tuple):
            raise ConfigError(key, f"must be an array, got {type(value).__name__}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_convert(args[0], v, f"{key}[{i}]") for i, v in enumerate(value))
        if len(value) != len(args):
            raise ConfigError(key, f"must have {len(args)} elements, got {len(value)}")
        return tuple(
            _convert(a, v, f"{key}[{i}]") for i, (a, v) in enumerate(zip(args, value, strict=True))
        )
    if isinstance(tp, type) and issubclass(tp, Enum):
        allowed = [m.value for m in tp]
        if value not in allowed:
            raise ConfigError(key, f"must be one of {allowed}, got {value!r}")
        return tp(value)
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(key, f"must be true or false, got {value!r}")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(key, f"must be a number, got {value!r}")
        if (isinstance(value, int) and abs(value) > MAX_INT) or not math.isfinite(value):
            raise ConfigError(key, f"must be finite, got {_short(value)}")
        return float(value)
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(key, f"must be an integer, got {_short(value)}")
        if abs(value) > MAX_INT:
            raise ConfigError(key, f"integer out of range: {_short(value)}")
        return value
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(key, f"must be a string, got {_short(value)}")
        return value
    if typing.get_origin(tp) is typing.Literal:
        allowed = typing.get_args(tp)
        if value not in allowed:
            raise ConfigError(key, f"must be one of {list(allowed)}, got {value!r}")
        return value
    raise ConfigError(key, f"unsupported type {_type_name(tp)}")


def from_mapping(cls: type[T], data: Mapping[str, Any], prefix: str = "") -> T:
    """Build dataclass ``cls`` from ``data``; missing keys take the dataclass defaults."""
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}  # type: ignore[arg-type]
    kwargs: dict[str, Any] = {}
    for key, value in data.items():
        full = f"{prefix}.{key}" if prefix else key
        if key not in fields:
            raise ConfigError(full, f"unknown key; allowed keys here: {sorted(fields)}")
        kwargs[key] = _convert(hints[key], value, full)
    missing = [
        name
        for name, f in fields.items()
        if name not in kwargs
        and f.default is dataclasses.MISSING
        and f.default_factory is dataclasses.MISSING
    ]
    if missing:
        where = f"{prefix}.{missing[0]}" if prefix else missing[0]
        raise ConfigError(where, "is required")
    return cls(**kwargs)


def check_path(key: str, value: str) -> None:
    """A file path (not empty, no NUL, not a directory name), else a ConfigError naming ``key``."""
    if not value or "\0" in value or value.endswith("/"):
        raise ConfigError(key, f"must be a file path, got {value!r}")


def host_port(key: str, value: str) -> tuple[str, int]:
    """``HOST:PORT`` as (host, port), else a ConfigError naming ``key``."""
    host, sep, port = value.rpartition(":")
    if not sep or not host or not port.isdigit() or not (0 < int(port) < 65536):
        raise ConfigError(key, f"must be HOST:PORT with a port in 1..65535, got {value!r}")
    return host, int(port)


def check_upper_limits(prefix: str, obj: Any, limits: Mapping[str, tuple[float, str]]) -> None:
    """Each field of ``obj`` named in ``limits`` (name -> (largest value, unit)) at most that
    value, else a ConfigError naming ``{prefix}.{name}`` with the limit.  The fields are taken
    as already checked finite."""
    for name, (hi, unit) in limits.items():
        v = getattr(obj, name)
        if v > hi:
            raise ConfigError(f"{prefix}.{name}", f"must be at most {hi:g} {unit}, got {v:g}")


def check_positive(key: str, value: float) -> None:
    """A finite number > 0, else a ConfigError naming ``key``."""
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ConfigError(key, f"must be a number, got {type(value).__name__}")
    if not math.isfinite(value):
        raise ConfigError(key, f"must be finite, got {value}")
    if value <= 0.0:
        raise ConfigError(key, f"must be > 0, got {value}")
