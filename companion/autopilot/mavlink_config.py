"""The MAVLink link's configuration and state: :class:`LinkConfig` (the ``[link]`` table), its
counters, the autopilot's status as HEARTBEATs describe it, and the link's constants
(:mod:`companion.autopilot.mavlink_link`)."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Literal

from companion.autopilot.interface import (
    AutopilotEvent,
    AutopilotStatus,
    nav_state_of_custom_mode,
)
from companion.core.config_loader import check_positive, check_upper_limits
from companion.core.errors import ConfigError
from companion.mavlink.codec import (
    ScanCounters,
)
from companion.mavlink.env import mavlink  # sets MAVLINK20 before pymavlink

OFFBOARD_MAIN_MODE = 6
ARM_FORCE = 21196.0
ACK_TIMEOUT = 0.5  # s of wall time before an unacknowledged command is sent again
#: no HEARTBEAT for this many ``link.heartbeat_timeout`` while other frames arrive: lost
HEARTBEAT_STALE_FACTOR = 4.0
#: the ``autopilot`` field of a HEARTBEAT that can be the autopilot's (and lock the link)
AUTOPILOT_TYPES = frozenset({mavlink.MAV_AUTOPILOT_PX4})
#: Streams requested after every (re)connect: message id -> rate (Hz); ATTITUDE's rate is
#: ``link.attitude_rate_hz``.
EXTRA_STREAMS = {
    mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 2.0,
    mavlink.MAVLINK_MSG_ID_SYS_STATUS: 1.0,
    mavlink.MAVLINK_MSG_ID_BATTERY_STATUS: 1.0,
}


#: the largest value of each [link] timing (unit, for the message): a lost autopilot noticed
#: within seconds, ATTITUDE no faster than PX4 sends it
LINK_LIMITS = {
    "heartbeat_timeout": (10.0, "s"),
    "attitude_rate_hz": (1000.0, "Hz"),
    "reconnect_interval": (60.0, "s"),
}
#: pymavlink's UDP connection schemes; ``udp`` and ``udpin`` listen, the others send first
UDP_SCHEMES = ("udp", "udpin", "udpout", "udpbcast")
TCP_SCHEMES = ("tcp", "tcpin")
LISTENING_SCHEMES = ("udp", "udpin", "tcpin")
URL_FORMS = (
    "udpin:HOST:PORT, udpout:HOST:PORT, tcp:HOST:PORT or a serial device such as /dev/serial0"
)


@dataclass(frozen=True)
class LinkUrl:
    """``link.url`` taken apart: a UDP or TCP ``scheme`` with ``host`` and ``port``, or
    ``scheme`` "serial" with the device path in ``host`` (``port`` 0)."""

    scheme: str
    host: str
    port: int

    @property
    def listening(self) -> bool:
        """Bound to ``host:port`` here (else it sends to it, or is a serial device)."""
        return self.scheme in LISTENING_SCHEMES


def parse_link_url(url: str, key: str = "link.url") -> LinkUrl:
    """The parts of a link URL; ConfigError naming ``key`` unless it is a UDP or TCP scheme
    with a host and a port in 0..65535 (0, any free port, only where it listens), or a serial
    device path (absolute, or ``COMn``)."""
    if not isinstance(url, str) or not url.strip():
        raise ConfigError(key, f"must be {URL_FORMS}, got {url!r}")
    scheme, sep, rest = url.partition(":")
    if scheme in UDP_SCHEMES or scheme in TCP_SCHEMES:
        host, sep, port = rest.rpartition(":")
        if not sep or not host or not port.isdigit():
            raise ConfigError(key, f"expected {scheme}:HOST:PORT, got {url!r}")
        parsed = LinkUrl(scheme, host, int(port))
        low = 0 if parsed.listening else 1
        if not (low <= parsed.port <= 65535):
            raise ConfigError(key, f"port {parsed.port} is outside {low}..65535 in {url!r}")
        return parsed
    device = url.split(",", 1)[0]  # pymavlink's DEVICE,BAUD
    if device.startswith("/") or (device.upper().startswith("COM") and device[3:].isdigit()):
        if any(c.isspace() for c in device):
            raise ConfigError(key, f"a serial device path has no spaces, got {url!r}")
        return LinkUrl("serial", device, 0)
    raise ConfigError(key, f"must be {URL_FORMS}, got {url!r}")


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
    read_budget_datagrams: int = 256  # UDP datagrams read per loop pass at most (a flood waits)
    read_budget_bytes: int = 32768  # bytes read per loop pass at most (UDP and serial)
    #: streams the service does not use: switched off (interval -1) after every (re)connect, to
    #: spare the link's bandwidth and both ends' CPU (lockstep speed)
    unused_streams: tuple[str, ...] = ("ATTITUDE_QUATERNION", "HIGHRES_IMU", "LOCAL_POSITION_NED")

    def validate(self, prefix: str = "link") -> None:
        parse_link_url(self.url, f"{prefix}.url")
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
            check_positive(f"{prefix}.{name}", getattr(self, name))
        check_upper_limits(prefix, self, LINK_LIMITS)
        if not (1 <= self.read_budget_datagrams <= 65536):
            raise ConfigError(
                f"{prefix}.read_budget_datagrams",
                f"must be in 1..65536, got {self.read_budget_datagrams}",
            )
        if not (1024 <= self.read_budget_bytes <= 16 * 1024 * 1024):
            raise ConfigError(
                f"{prefix}.read_budget_bytes",
                f"must be in 1024..16777216, got {self.read_budget_bytes}",
            )
        if self.heartbeat_timeout <= 1.0:
            raise ConfigError(
                f"{prefix}.heartbeat_timeout",
                f"must be > 1 s (the autopilot's HEARTBEAT period), got {self.heartbeat_timeout}",
            )
        for i, name in enumerate(self.unused_streams):
            if not hasattr(mavlink, f"MAVLINK_MSG_ID_{name}"):
                raise ConfigError(
                    f"{prefix}.unused_streams[{i}]",
                    f"must be the name of a MAVLink message of the common set, got {name!r}",
                )


@dataclass
class LinkCounters(ScanCounters):
    """What the link saw; every rejected input is counted here (the module docstring says
    when).  ``bad_data``, ``unknown_id`` and ``bad_crc`` are the framer's
    (:class:`~companion.mavlink.codec.ScanCounters`)."""

    received: int = 0
    sent: int = 0
    unsent: int = 0  # frames with nowhere to go (UDP, no peer yet) or that the socket refused
    datagrams: int = 0  # UDP datagrams read, from anyone
    truncated: int = 0
    other_system: int = 0
    other_component: int = 0
    not_autopilot: int = 0
    foreign_acks: int = 0  # COMMAND_ACKs addressed to another system or component
    unlocked: int = 0
    foreign: int = 0
    unsigned: int = 0
    bad_signature: int = 0
    bad_attitude: int = 0
    over_budget: int = 0
    kernel_dropped: int = 0
    io_errors: int = 0
    heartbeat_losses: int = 0
    reconnects: int = 0
    peer_locks: int = 0

    def rejected(self) -> dict[str, int]:
        """The counts of refused input.  ``unlocked`` is not among them: an autopilot streams
        ATTITUDE before its first HEARTBEAT reaches a starting link, every time."""
        return {
            name: getattr(self, name)
            for name in (
                "bad_data", "unknown_id", "bad_crc", "truncated", "other_system",
                "other_component", "not_autopilot", "foreign_acks", "foreign", "unsigned",
                "bad_signature",
                "bad_attitude", "over_budget", "kernel_dropped",
            )
        }  # fmt: skip


@dataclass
class MavlinkStatus(AutopilotStatus):
    """The autopilot as its HEARTBEATs (and EXTENDED_SYS_STATE) describe it; ``nav_state``
    follows ``custom_mode`` (:func:`~companion.autopilot.interface.nav_state_of_custom_mode`)."""

    heartbeats: int = 0
    base_mode: int = 0
    custom_mode: int = 0
    system_status: int = 0
    landed_state: int = 0
    peer: str = ""  # UDP: HOST:PORT the link is locked to ("" while unlocked)
    last_heartbeat_wall: float = -math.inf  # time.monotonic()
    last_frame_t: float = -math.inf  # the newest valid frame of the autopilot, service clock
    last_frame_wall: float = -math.inf  # ... time.monotonic()

    @property
    def main_mode(self) -> int:
        return (self.custom_mode >> 16) & 0xFF

    @property
    def offboard(self) -> bool:
        return self.main_mode == OFFBOARD_MAIN_MODE

    def set_mode(self, custom_mode: int) -> None:
        self.custom_mode = custom_mode
        self.nav_state = nav_state_of_custom_mode(custom_mode)

    def describe(self) -> str:
        arm = "armed" if self.armed else "disarmed"
        sub = (self.custom_mode >> 24) & 0xFF
        return f"{arm}, main mode {self.main_mode} sub {sub}, system_status {self.system_status}"


@dataclass
class PendingCommand:
    msg: Any
    sent_wall: float
    retries_left: int


LinkEvent = AutopilotEvent  # "connected", "lost", "ack", "statustext", "mode"
