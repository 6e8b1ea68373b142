"""The px4_msgs types as data: ``msg/v<release>/<Type>.msg`` text, and DDS types made from it.

Each supported PX4 release has a folder of .msg files beside this module, written in the ROS/PX4
message syntax (``type name``, ``type[N] name``, ``type NAME = value``, ``#`` comments). Their
fields, types, array sizes, order and constants are those of PX4's own definitions for that
release; the wire format depends on nothing else.

:func:`idl_type` turns a definition into a Cyclone DDS :class:`~cyclonedds.idl.IdlStruct`
dataclass named as ROS 2 names it over DDS, ``px4_msgs::msg::dds_::<Type>_``, serialized as
classic CDR (XCDR1). Constants become class attributes (and the ``CONSTANTS`` mapping), never
fields. Types are generated once per (release, message) and cached.

A message of primitive fields and fixed arrays of them (every one shipped) also gets a
:class:`FlatCodec`: its ``serialize`` / ``deserialize`` pack and unpack little-endian XCDR1 with
one precompiled :class:`struct.Struct` (the layout the tests hold against the .msg text, byte for
byte the same as Cyclone's generic serializer), instead of walking the fields one by one; any
other encoding (a big-endian or XCDR2 sample, an explicit buffer) goes to Cyclone's.
"""

from __future__ import annotations

import dataclasses
import math
import re
import struct
import sys
from dataclasses import dataclass
from functools import cache
from pathlib import Path
from types import MappingProxyType
from typing import Any

from cyclonedds.idl import IdlStruct
from cyclonedds.idl import types as idl
from cyclonedds.idl._main import IdlMeta
from cyclonedds.idl._support import Endianness

from companion.core.errors import ConfigError

MSG_DIR = Path(__file__).with_name("msg")
TYPE_NAMESPACE = "px4_msgs::msg::dds_"

# ROS 2 primitive -> (IDL type, size in bytes, Python kind); byte and char are octets in ROS 2.
_INT_RANGES = {
    "int8": (-(2**7), 2**7 - 1),
    "uint8": (0, 2**8 - 1),
    "byte": (0, 2**8 - 1),
    "char": (0, 2**8 - 1),
    "int16": (-(2**15), 2**15 - 1),
    "uint16": (0, 2**16 - 1),
    "int32": (-(2**31), 2**31 - 1),
    "uint32": (0, 2**32 - 1),
    "int64": (-(2**63), 2**63 - 1),
    "uint64": (0, 2**64 - 1),
}
_IDL_PRIMITIVES: dict[str, Any] = {
    "bool": bool,
    "int8": idl.int8,
    "uint8": idl.uint8,
    "byte": idl.uint8,
    "char": idl.uint8,
    "int16": idl.int16,
    "uint16": idl.uint16,
    "int32": idl.int32,
    "uint32": idl.uint32,
    "int64": idl.int64,
    "uint64": idl.uint64,
    "float32": idl.float32,
    "float64": idl.float64,
}
PRIMITIVE_SIZES = {
    "bool": 1,
    "int8": 1,
    "uint8": 1,
    "byte": 1,
    "char": 1,
    "int16": 2,
    "uint16": 2,
    "int32": 4,
    "uint32": 4,
    "int64": 8,
    "uint64": 8,
    "float32": 4,
    "float64": 8,
}

_STRUCT_CODES = {
    "bool": "?",
    "int8": "b",
    "uint8": "B",
    "byte": "B",
    "char": "B",
    "int16": "h",
    "uint16": "H",
    "int32": "i",
    "uint32": "I",
    "int64": "q",
    "uint64": "Q",
    "float32": "f",
    "float64": "d",
}
CDR_LE = b"\x00\x01"  # the encapsulation id of classic CDR, little endian
_CDR_LE_HEADER = CDR_LE + b"\x00\x00"
_LITTLE_HOST = sys.byteorder == "little"

_NAME = r"[A-Za-z][A-Za-z0-9_]*"
_FIELD_RE = re.compile(rf"^(?P<type>{_NAME})(?:\[(?P<len>\d+)\])?\s+(?P<name>{_NAME})$")
_CONST_RE = re.compile(rf"^(?P<type>{_NAME})\s+(?P<name>{_NAME})\s*=\s*(?P<value>\S+)$")


class MsgDefinitionError(ValueError):
    """A .msg definition cannot be read; the message names the file and the line."""


@dataclass(frozen=True, slots=True)
class FieldSpec:
    """One field: ``type`` is a primitive name or a message name; ``length`` for fixed arrays."""

    name: str
    type: str
    length: int | None = None

    @property
    def is_primitive(self) -> bool:
        return self.type in _IDL_PRIMITIVES


@dataclass(frozen=True, slots=True)
class ConstantSpec:
    """One constant (``type NAME = value``); not part of the serialized data."""

    name: str
    type: str
    value: int | float | bool


@dataclass(frozen=True, slots=True)
class MessageSpec:
    """A parsed .msg definition: fields in wire order, constants in file order."""

    name: str
    fields: tuple[FieldSpec, ...]
    constants: tuple[ConstantSpec, ...]

    @property
    def message_version(self) -> int:
        """``MESSAGE_VERSION`` (PX4 v1.16+), 0 where the definition has none."""
        for constant in self.constants:
            if constant.name == "MESSAGE_VERSION":
                return int(constant.value)
        return 0

    def constant(self, name: str) -> int | float | bool:
        """The value of constant ``name``; KeyError naming the message if it has none."""
        for constant in self.constants:
            if constant.name == name:
                return constant.value
        raise KeyError(f"{self.name} has no constant {name}")


@dataclass(frozen=True, slots=True)
class FlatCodec:
    """XCDR1 little endian of a message whose fields are all primitives or fixed arrays of
    them: ``packer`` lays out every value with its alignment padding (offsets from the end of
    the 4-byte encapsulation header, each value aligned to its size); ``layout`` says where each
    field's values are, (name, index of its first value, array length or None)."""

    packer: struct.Struct
    layout: tuple[tuple[str, int, int | None], ...]

    def pack(self, sample: Any) -> bytes:
        """The serialized ``sample``, header included; struct.error for a value that does not
        fit its type or an array of another length (``serialize`` then asks Cyclone's, whose
        error names the field)."""
        values: list[Any] = []
        for name, _, length in self.layout:
            if length is None:
                values.append(getattr(sample, name))
            else:
                values.extend(getattr(sample, name))
        return _CDR_LE_HEADER + self.packer.pack(*values)

    def unpack(self, data: Any) -> dict[str, Any]:
        """The field values of serialized ``data`` (header included); struct.error if short."""
        values = self.packer.unpack_from(data, 4)
        return {
            name: values[i] if length is None else list(values[i : i + length])
            for name, i, length in self.layout
        }


def flat_codec(spec: MessageSpec) -> FlatCodec | None:
    """The :class:`FlatCodec` of ``spec``, None if a field is a nested message."""
    fmt, layout, offset, index = ["<"], [], 0, 0
    for f in spec.fields:
        if not f.is_primitive:
            return None
        size, count = PRIMITIVE_SIZES[f.type], f.length or 1
        pad = -offset % size
        if pad:
            fmt.append(f"{pad}x")
        fmt.append(f"{count}{_STRUCT_CODES[f.type]}")
        layout.append((f.name, index, f.length))
        offset += pad + size * count
        index += count
    return FlatCodec(struct.Struct("".join(fmt)), tuple(layout))


def _fast_methods(codec: FlatCodec) -> dict[str, Any]:
    """``serialize`` and ``deserialize`` through ``codec`` for the XCDR1 little-endian case
    (what the transport's writers and readers use), Cyclone's for any other."""

    def serialize(self, buffer=None, endianness=None, use_version_2=None) -> bytes:  # noqa: ANN001
        if (
            buffer is None
            and not use_version_2
            and (endianness is Endianness.Little or (endianness is None and _LITTLE_HOST))
        ):
            try:
                return codec.pack(self)
            except struct.error:
                pass  # Cyclone's serializer names the field that does not fit
        return IdlStruct.serialize(self, buffer, endianness, use_version_2)

    def deserialize(cls, data, has_header=True, use_version_2=None):  # noqa: ANN001
        if has_header and use_version_2 is None and data[:2] == CDR_LE:
            return cls(**codec.unpack(data))
        return IdlStruct.deserialize.__func__(cls, data, has_header, use_version_2)

    return {"serialize": serialize, "deserialize": classmethod(deserialize)}


def _constant_value(type_name: str, text: str, where: str) -> int | float | bool:
    if type_name == "bool":
        if text.lower() in ("true", "1"):
            return True
        if text.lower() in ("false", "0"):
            return False
        raise MsgDefinitionError(f"{where}: bool constant must be true or false, not {text!r}")
    if type_name in ("float32", "float64"):
        try:
            value = float(text)
        except ValueError:
            raise MsgDefinitionError(f"{where}: {text!r} is not a number") from None
        if not math.isfinite(value):
            raise MsgDefinitionError(f"{where}: constant {text!r} is not finite")
        return value
    if type_name not in _INT_RANGES:
        raise MsgDefinitionError(f"{where}: constants must be primitive, not {type_name}")
    try:
        value = int(text, 0)
    except ValueError:
        raise MsgDefinitionError(f"{where}: {text!r} is not an integer") from None
    low, high = _INT_RANGES[type_name]
    if not low <= value <= high:
        raise MsgDefinitionError(f"{where}: {value} does not fit {type_name}")
    return value


def parse_msg(name: str, text: str, source: str = "<msg>") -> MessageSpec:
    """Parse .msg ``text`` of message ``name``; ``source`` names it in errors.

    Raises :class:`MsgDefinitionError` for a line that is neither a field, a constant, a
    comment nor blank, for an unsupported type (strings and unbounded arrays do not occur in
    the PX4 messages used here), and for a name defined twice.
    """
    fields: list[FieldSpec] = []
    constants: list[ConstantSpec] = []
    seen: set[str] = set()
    for number, raw in enumerate(text.splitlines(), start=1):
        line = raw.split("#", 1)[0].strip()
        if not line:
            continue
        where = f"{source}:{number}"
        if match := _CONST_RE.match(line):
            item_name = match["name"]
            constants.append(
                ConstantSpec(
                    item_name, match["type"], _constant_value(match["type"], match["value"], where)
                )
            )
        elif match := _FIELD_RE.match(line):
            item_name = match["name"]
            type_name = match["type"]
            if type_name == "string" or (
                type_name not in _IDL_PRIMITIVES and not type_name[0].isupper()
            ):
                raise MsgDefinitionError(f"{where}: unsupported field type {type_name!r}")
            length = int(match["len"]) if match["len"] is not None else None
            if length == 0:
                raise MsgDefinitionError(f"{where}: array {item_name} has length 0")
            fields.append(FieldSpec(item_name, type_name, length))
        else:
            raise MsgDefinitionError(f"{where}: cannot read {line!r}")
        if item_name in seen:
            raise MsgDefinitionError(f"{where}: {item_name} is defined twice")
        seen.add(item_name)
    if not fields:
        raise MsgDefinitionError(f"{source}: {name} has no fields")
    return MessageSpec(name, tuple(fields), tuple(constants))


def supported_releases() -> tuple[str, ...]:
    """The PX4 releases with shipped definitions, oldest first (``("1.15", "1.16", "1.17")``)."""
    names = [p.name[1:] for p in MSG_DIR.iterdir() if p.is_dir() and p.name.startswith("v")]
    return tuple(sorted(names, key=version_tuple))


def version_tuple(version: str) -> tuple[int, int]:
    """``"1.16"``, ``"v1.16"`` or ``"1.16.2"`` -> ``(1, 16)``; ConfigError for anything else."""
    match = re.fullmatch(r"v?(\d+)\.(\d+)(?:\.\d+)?", str(version).strip())
    if match is None:
        raise ConfigError(
            "autopilot.px4_version", f"{version!r} is not a PX4 version such as 1.15 or 1.16"
        )
    return int(match[1]), int(match[2])


def px4_release(version: str) -> str:
    """The definition set for PX4 ``version`` (its major.minor), or a ConfigError.

    No fallback to an older set: messages without ``MESSAGE_VERSION`` (OffboardControlMode,
    ActuatorOutputs) may change between releases without changing their topic name.
    """
    major, minor = version_tuple(version)
    release = f"{major}.{minor}"
    supported = supported_releases()
    if release not in supported:
        raise ConfigError(
            "autopilot.px4_version",
            f"PX4 {release} has no message definitions here (supported: {', '.join(supported)})",
        )
    return release


def definitions(version: str) -> MappingProxyType[str, MessageSpec]:
    """Every shipped definition for PX4 ``version`` (see :func:`px4_release`), by type."""
    return _definitions(px4_release(version))


@cache
def _definitions(release: str) -> MappingProxyType[str, MessageSpec]:
    folder = MSG_DIR / f"v{release}"
    specs = {}
    for path in sorted(folder.glob("*.msg")):
        specs[path.stem] = parse_msg(path.stem, path.read_text(encoding="utf-8"), str(path))
    return MappingProxyType(specs)


def definition(version: str, name: str) -> MessageSpec:
    """The definition of message ``name`` for PX4 ``version``; KeyError naming both if absent."""
    specs = definitions(version)
    if name not in specs:
        raise KeyError(f"no {name}.msg for PX4 {px4_release(version)}")
    return specs[name]


def _default(spec_field: FieldSpec, release: str) -> Any:
    if spec_field.is_primitive:
        zero: Any = (
            False
            if spec_field.type == "bool"
            else 0.0
            if spec_field.type.startswith("float")
            else 0
        )
        if spec_field.length is None:
            return zero
        return dataclasses.field(default_factory=lambda: [zero] * spec_field.length)
    nested = idl_type(release, spec_field.type)
    if spec_field.length is None:
        return dataclasses.field(default_factory=nested)
    return dataclasses.field(default_factory=lambda: [nested() for _ in range(spec_field.length)])


def _annotation(spec_field: FieldSpec, release: str) -> Any:
    base = (
        _IDL_PRIMITIVES[spec_field.type]
        if spec_field.is_primitive
        else idl_type(release, spec_field.type)
    )
    return base if spec_field.length is None else idl.array[base, spec_field.length]


def idl_type(version: str, name: str) -> type[IdlStruct]:
    """The DDS type of message ``name`` for PX4 ``version``, generated once and cached.

    A dataclass whose fields default to zero (False, 0, 0.0, arrays of zeros), with the
    message's constants as class attributes and in ``CONSTANTS``; ``PX4_RELEASE`` and
    ``MESSAGE_VERSION`` tell where it came from. Nested message types resolve within the same
    release. KeyError if the release has no such message, ConfigError for an unsupported
    version.
    """
    return _idl_type(px4_release(version), name)


def clear_caches() -> None:
    """Forget every parsed definition and generated type (for a changed ``MSG_DIR``)."""
    _definitions.cache_clear()
    _idl_type.cache_clear()


@cache
def _idl_type(release: str, name: str) -> type[IdlStruct]:
    spec = definition(release, name)
    class_name = f"{name}_"
    bases = (IdlStruct,)
    namespace = IdlMeta.__prepare__(class_name, bases, typename=f"{TYPE_NAMESPACE}::{class_name}")
    for spec_field in spec.fields:
        namespace["__annotations__"][spec_field.name] = _annotation(spec_field, release)
        namespace[spec_field.name] = _default(spec_field, release)
    for constant in spec.constants:
        namespace[constant.name] = constant.value
    codec = flat_codec(spec)
    if codec is not None:
        namespace.update(_fast_methods(codec))
    namespace["CODEC"] = codec
    namespace["CONSTANTS"] = MappingProxyType({c.name: c.value for c in spec.constants})
    namespace["PX4_RELEASE"] = release
    namespace["MESSAGE_VERSION"] = spec.message_version
    namespace["__module__"] = __name__
    namespace["__qualname__"] = f"{class_name}v{release.replace('.', '_')}"
    return dataclasses.dataclass(IdlMeta(class_name, bases, namespace))
