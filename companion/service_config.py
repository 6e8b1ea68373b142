"""The companion service's whole configuration: one TOML file, every parameter, validated.

Top-level tables: ``[estimate]``, ``[control]`` (with ``[control.gains]``,
``[control.robustness]``, ``[control.lateral]``), ``[mission]``, ``[failsafe]`` -- the flight
core's, see :mod:`companion.config` -- and the service's own ``[link]``, ``[mocap]``,
``[sequence]``, ``[commands]``, ``[telemetry]``, ``[logging]``, ``[model]``, ``[signing]``.
Every key has a default; the defaults fly the SITL (``sitl serve`` with no flags).
:func:`load_service_config` refuses an unknown key, a wrong type or an out-of-range value with
an error naming the key.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from companion.adaptive import AdaptiveGains
from companion.config import (
    PAPER_ESTIMATE,
    ControlConfig,
    FailsafeConfig,
    FlightConfig,
    MissionConfig,
)
from companion.config_loader import from_mapping, load_toml
from companion.dynamic_matrix import RotorEstimate
from companion.errors import ConfigError

__all__ = ["AdaptiveGains", "ServiceConfig", "load_service_config", "service_config_from_mapping"]


def _host_port(key: str, value: str) -> tuple[str, int]:
    host, sep, port = value.rpartition(":")
    if not sep or not host or not port.isdigit() or not (0 < int(port) < 65536):
        raise ConfigError(key, f"must be HOST:PORT with a port in 1..65535, got {value!r}")
    return host, int(port)


def _positive(key: str, value: float) -> None:
    if not (math.isfinite(value) and value > 0):
        raise ConfigError(key, f"must be > 0, got {value}")


@dataclass(frozen=True)
class LinkConfig:
    """The MAVLink link to the autopilot.

    ``url`` is a pymavlink connection string: ``udpin:0.0.0.0:14540`` (listen where PX4's
    offboard link sends; replies go to the sender), ``udpout:HOST:PORT``, or a serial device
    such as ``/dev/serial0`` (then ``baud`` applies; 921600 on TELEM2).
    """

    url: str = "udpin:127.0.0.1:14540"
    baud: int = 921600
    system_id: int = 1
    component_id: int = 191  # MAV_COMP_ID_ONBOARD_COMPUTER
    target_system: int = 1
    target_component: int = 1
    clock: Literal["realtime", "lockstep"] = "realtime"
    heartbeat_timeout: float = 1.5
    attitude_rate_hz: float = 100.0
    reconnect_interval: float = 1.0

    def validate(self, prefix: str = "link") -> None:
        if not self.url:
            raise ConfigError(f"{prefix}.url", "must not be empty")
        if self.baud not in (
            57600,
            115200,
            230400,
            460800,
            500000,
            921600,
            1000000,
            1500000,
            2000000,
            3000000,
        ):
            raise ConfigError(f"{prefix}.baud", f"unsupported baud rate {self.baud}")
        for name in ("system_id", "component_id", "target_system", "target_component"):
            v = getattr(self, name)
            if not (0 <= v <= 255):
                raise ConfigError(f"{prefix}.{name}", f"must be in 0..255, got {v}")
        for name in ("heartbeat_timeout", "attitude_rate_hz", "reconnect_interval"):
            _positive(f"{prefix}.{name}", getattr(self, name))


@dataclass(frozen=True)
class MocapConfig:
    """Motion-capture input: ATT_POS_MOCAP or VISION_POSITION_ESTIMATE datagrams over UDP."""

    listen: str = "127.0.0.1:14600"
    allowed_sources: tuple[str, ...] = ("127.0.0.1",)
    latency: float = 0.010  # s, subtracted from the arrival time
    max_datagram: int = 280  # bytes; MAVLink 2 frames are at most 280

    def validate(self, prefix: str = "mocap") -> None:
        _host_port(f"{prefix}.listen", self.listen)
        if not self.allowed_sources:
            raise ConfigError(f"{prefix}.allowed_sources", "must list at least one source address")
        if not (0.0 <= self.latency < 1.0):
            raise ConfigError(f"{prefix}.latency", f"must be in [0, 1) s, got {self.latency}")
        if not (20 <= self.max_datagram <= 65507):
            raise ConfigError(
                f"{prefix}.max_datagram", f"must be in 20..65507, got {self.max_datagram}"
            )


@dataclass(frozen=True)
class SequenceConfig:
    """What the service does on its own after the link is up."""

    auto_offboard: bool = True  # switch to OFFBOARD after streaming idle setpoints
    auto_arm: bool = True  # False: wait for the pilot to arm
    auto_takeoff: bool = True
    adapt_after: float = -1.0  # s after take-off to enable adaptation; < 0: only on command
    land_after: float = -1.0  # s after take-off to land; < 0: hover until told
    exit_when_landed: bool = False  # end the process after landing (experiments, tests)

    def validate(self, prefix: str = "sequence") -> None:
        for name in ("adapt_after", "land_after"):
            if not math.isfinite(getattr(self, name)):
                raise ConfigError(f"{prefix}.{name}", "must be finite")


@dataclass(frozen=True)
class CommandsConfig:
    """The local command interface: JSON datagrams on loopback (``companion command ...``)."""

    enabled: bool = True
    listen: str = "127.0.0.1:14700"

    def validate(self, prefix: str = "commands") -> None:
        host, _ = _host_port(f"{prefix}.listen", self.listen)
        if host not in ("127.0.0.1", "localhost", "::1"):
            raise ConfigError(
                f"{prefix}.listen", "the local command interface must bind to loopback"
            )


@dataclass(frozen=True)
class TelemetryConfig:
    """Zenoh telemetry (see the telemetry module for the key expressions and schema)."""

    enabled: bool = True
    vehicle_id: str = "vehicle1"
    prefix: str = "adaptive"
    mode: Literal["peer", "client"] = "peer"
    listen: tuple[str, ...] = ("tcp/127.0.0.1:7447",)
    connect: tuple[str, ...] = ()
    decimation: int = 1
    commands_enabled: bool = False

    def validate(self, prefix: str = "telemetry") -> None:
        for name in ("vehicle_id", "prefix"):
            v = getattr(self, name)
            if not v or any(ch in v for ch in "/*$#? "):
                raise ConfigError(
                    f"{prefix}.{name}",
                    f"must be a non-empty key chunk without / * $ # ? or spaces, got {v!r}",
                )
        if self.decimation < 1:
            raise ConfigError(f"{prefix}.decimation", f"must be >= 1, got {self.decimation}")


@dataclass(frozen=True)
class LoggingConfig:
    directory: str = "logs"
    tlog: bool = True
    state_log: bool = True
    level: Literal["debug", "info", "warning", "error"] = "info"

    def validate(self, prefix: str = "logging") -> None:
        if not self.directory:
            raise ConfigError(f"{prefix}.directory", "must not be empty")


@dataclass(frozen=True)
class ServiceConfig:
    estimate: RotorEstimate = PAPER_ESTIMATE
    control: ControlConfig = field(default_factory=ControlConfig)
    mission: MissionConfig = field(default_factory=MissionConfig)
    failsafe: FailsafeConfig = field(default_factory=FailsafeConfig)
    link: LinkConfig = field(default_factory=LinkConfig)
    mocap: MocapConfig = field(default_factory=MocapConfig)
    sequence: SequenceConfig = field(default_factory=SequenceConfig)
    commands: CommandsConfig = field(default_factory=CommandsConfig)
    telemetry: TelemetryConfig = field(default_factory=TelemetryConfig)
    logging: LoggingConfig = field(default_factory=LoggingConfig)

    def flight(self) -> FlightConfig:
        return FlightConfig(self.estimate, self.control, self.mission, self.failsafe)

    def validate(self) -> ServiceConfig:
        self.flight().validate()
        for name in ("link", "mocap", "sequence", "commands", "telemetry", "logging"):
            getattr(self, name).validate(name)
        return self


def service_config_from_mapping(data: dict[str, Any]) -> ServiceConfig:
    return from_mapping(ServiceConfig, data).validate()


def load_service_config(path: str | Path | None) -> ServiceConfig:
    """The validated configuration from a TOML file (None: all defaults)."""
    if path is None:
        return ServiceConfig().validate()
    return service_config_from_mapping(load_toml(path))
