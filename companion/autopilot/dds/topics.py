"""Topic names and QoS of PX4's uXRCE-DDS bridge, as plain data (no DDS entities here).

Names. PX4's client names a topic ``rt/fmu/out/<name>`` (PX4 publishes) or ``rt/fmu/in/<name>``
(PX4 subscribes), ``rt/<ns>/fmu/...`` with a client namespace. From v1.16 it appends
``_v<N>`` when the message's ``MESSAGE_VERSION`` N is above 0 (``generate_topic_name`` in
PX4's ``src/modules/uxrce_dds_client/utilities.hpp``; PX4 docs, "ROS 2 Message Translation
Node": "topic version 0 means no suffix"). PX4 v1.15 messages carry no version, so no suffix.

QoS. In the same file PX4 creates its data writers (``fmu/out``) with BEST_EFFORT reliability,
TRANSIENT_LOCAL durability, KEEP_LAST history, and its data readers (``fmu/in``) with
BEST_EFFORT, VOLATILE, KEEP_LAST of twice the uORB queue length. A DDS reader matches a writer
only when the writer offers at least what the reader requests, so a RELIABLE reader never sees
PX4's best-effort writers; the companion's readers therefore ask for BEST_EFFORT, and VOLATILE so
that no sample written before the companion joined is handed over as if it were fresh.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from enum import Enum

from cyclonedds.qos import Policy, Qos

from companion.autopilot.dds import messages
from companion.core.errors import ConfigError

VERSION_SUFFIX_FROM = (1, 16)  # first PX4 release that appends _v<MESSAGE_VERSION>


class Direction(Enum):
    """Seen from PX4: ``OUT`` topics PX4 publishes, ``IN`` topics PX4 subscribes to."""

    IN = "in"
    OUT = "out"


class Reliability(Enum):
    BEST_EFFORT = "best_effort"
    RELIABLE = "reliable"


class Durability(Enum):
    VOLATILE = "volatile"
    TRANSIENT_LOCAL = "transient_local"


@dataclass(frozen=True, slots=True)
class QosProfile:
    """Reliability, durability and KEEP_LAST ``depth`` of a reader or writer."""

    reliability: Reliability
    durability: Durability
    depth: int

    def __post_init__(self) -> None:
        if self.depth < 1:
            raise ValueError(f"KEEP_LAST depth must be at least 1, not {self.depth}")


# What PX4's bridge uses (utilities.hpp, see the module docstring). PX4 asks the agent for a
# writer depth of 0; the agent's effective writer depth is not visible from PX4's side, and a
# best-effort writer's depth does not affect matching.
PX4_WRITER = QosProfile(Reliability.BEST_EFFORT, Durability.TRANSIENT_LOCAL, 1)
PX4_READER = QosProfile(Reliability.BEST_EFFORT, Durability.VOLATILE, 1)

# What the companion uses: readers that match PX4's writers and hold every sample of one loop
# pass (vehicle_attitude can come at a few hundred Hz against a 50 Hz loop); writers that match
# PX4's readers and never resend a stale command.
READER = QosProfile(Reliability.BEST_EFFORT, Durability.VOLATILE, 32)
WRITER = QosProfile(Reliability.BEST_EFFORT, Durability.VOLATILE, 1)


def cyclone_qos(profile: QosProfile) -> Qos:
    """The Cyclone DDS ``Qos`` of ``profile``, with the XCDR1 (classic CDR) data representation.

    XCDR1 is what ROS 2 and the agent exchange; without it Cyclone may pick XCDR2 for types
    that need it, which PX4's side cannot read.
    """
    reliability = (
        Policy.Reliability.BestEffort
        if profile.reliability is Reliability.BEST_EFFORT
        else Policy.Reliability.Reliable(max_blocking_time=0)
    )
    durability = (
        Policy.Durability.Volatile
        if profile.durability is Durability.VOLATILE
        else Policy.Durability.TransientLocal
    )
    return Qos(
        reliability,
        durability,
        Policy.History.KeepLast(profile.depth),
        Policy.DataRepresentation(use_cdrv0_representation=True),
    )


@dataclass(frozen=True, slots=True)
class TopicSpec:
    """A uORB topic on the bridge: its ``name``, its message type, and its direction."""

    name: str
    message: str
    direction: Direction


# What the companion reads (PX4 publishes) and writes (PX4 subscribes).
VEHICLE_ATTITUDE = TopicSpec("vehicle_attitude", "VehicleAttitude", Direction.OUT)
VEHICLE_ANGULAR_VELOCITY = TopicSpec(
    "vehicle_angular_velocity", "VehicleAngularVelocity", Direction.OUT
)
VEHICLE_STATUS = TopicSpec("vehicle_status", "VehicleStatus", Direction.OUT)
BATTERY_STATUS = TopicSpec("battery_status", "BatteryStatus", Direction.OUT)
VEHICLE_COMMAND_ACK = TopicSpec("vehicle_command_ack", "VehicleCommandAck", Direction.OUT)
ACTUATOR_OUTPUTS = TopicSpec("actuator_outputs", "ActuatorOutputs", Direction.OUT)
# PX4's default bridge configuration publishes vehicle_odometry (with body rates) but not
# vehicle_angular_velocity or actuator_outputs; see docs/px4-dds.md.
VEHICLE_ODOMETRY = TopicSpec("vehicle_odometry", "VehicleOdometry", Direction.OUT)
ACTUATOR_MOTORS = TopicSpec("actuator_motors", "ActuatorMotors", Direction.IN)
OFFBOARD_CONTROL_MODE = TopicSpec("offboard_control_mode", "OffboardControlMode", Direction.IN)
VEHICLE_COMMAND = TopicSpec("vehicle_command", "VehicleCommand", Direction.IN)
VEHICLE_VISUAL_ODOMETRY = TopicSpec("vehicle_visual_odometry", "VehicleOdometry", Direction.IN)

INPUTS = (
    VEHICLE_ATTITUDE,
    VEHICLE_ANGULAR_VELOCITY,
    VEHICLE_STATUS,
    VEHICLE_COMMAND_ACK,
    ACTUATOR_OUTPUTS,
    BATTERY_STATUS,
)
OUTPUTS = (ACTUATOR_MOTORS, OFFBOARD_CONTROL_MODE, VEHICLE_COMMAND, VEHICLE_VISUAL_ODOMETRY)

_SEGMENT = r"[A-Za-z_][A-Za-z0-9_]*"
_NAMESPACE_RE = re.compile(rf"^{_SEGMENT}(/{_SEGMENT})*$")


def check_namespace(namespace: str | None) -> str | None:
    """``namespace`` without surrounding slashes, None for none; ConfigError if malformed.

    A namespace is one or more ``/``-separated names of letters, digits and ``_`` (not
    starting with a digit), as PX4's client (``uxrce_dds_client -n``) and ROS 2 accept.
    """
    if namespace is None:
        return None
    stripped = namespace.strip("/")
    if not stripped:
        return None
    if not _NAMESPACE_RE.match(stripped):
        raise ConfigError(
            "autopilot.namespace",
            f"{namespace!r} is not a DDS namespace (letters, digits, _ and /, "
            "each part not starting with a digit)",
        )
    return stripped


def dds_topic_name(
    direction: Direction,
    name: str,
    message_version: int,
    px4_version: str,
    namespace: str | None = None,
) -> str:
    """The DDS topic name PX4 ``px4_version`` uses for uORB topic ``name``.

    ``rt/[<namespace>/]fmu/<in|out>/<name>``, with ``_v<message_version>`` appended from
    PX4 v1.16 on when ``message_version`` > 0.
    """
    if message_version < 0:
        raise ValueError(f"MESSAGE_VERSION cannot be negative ({message_version})")
    suffix = ""
    if messages.version_tuple(px4_version) >= VERSION_SUFFIX_FROM and message_version > 0:
        suffix = f"_v{message_version}"
    ns = check_namespace(namespace)
    prefix = f"rt/{ns}/fmu" if ns else "rt/fmu"
    return f"{prefix}/{direction.value}/{name}{suffix}"


def topic_name(topic: TopicSpec, px4_version: str, namespace: str | None = None) -> str:
    """The DDS topic name of ``topic`` for PX4 ``px4_version``, from the shipped definitions."""
    spec = messages.definition(px4_version, topic.message)
    return dds_topic_name(topic.direction, topic.name, spec.message_version, px4_version, namespace)
