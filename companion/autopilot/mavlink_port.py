"""The MAVLink link's ports: its own UDP socket (:class:`UdpPort`, no answering every sender)
and the tlog sink it writes both directions to (:mod:`companion.autopilot.mavlink_link`)."""

from __future__ import annotations

import select
import socket
import struct
import sys
from typing import Any, Protocol

from companion.autopilot.mavlink_config import UDP_SCHEMES, LinkUrl, parse_link_url
from companion.core.errors import ConfigError
from companion.io.instance import bind_udp

UDP_MAX = 65535
SO_RXQ_OVFL = getattr(socket, "SO_RXQ_OVFL", 40)  # Linux: the socket's drop count per datagram
TIMESPEC = struct.Struct("@qq")
DROPS = struct.Struct("@I")
ANCILLARY_SIZE = (
    socket.CMSG_SPACE(TIMESPEC.size) + socket.CMSG_SPACE(DROPS.size)
    if hasattr(socket, "CMSG_SPACE")
    else 0
)

Address = tuple[str, int]


def resolve_link_host(url: LinkUrl, key: str = "link.url") -> Address:
    """(IPv4 address, port) of a UDP or TCP link URL's host; ConfigError naming ``key`` if
    it does not resolve."""
    try:
        return socket.gethostbyname(url.host), url.port
    except (OSError, UnicodeError) as exc:
        raise ConfigError(key, f"cannot resolve {url.host!r}: {exc}") from None


def bind_link(sock: socket.socket, address: Address, key: str = "link.url") -> None:
    """Bind the link's socket: :class:`~companion.io.instance.PortInUse` if another process
    holds the port, ConfigError naming ``key`` for an address this machine does not have."""
    try:
        bind_udp(sock, address, key)  # PortInUse is not an OSError: it passes through
    except OSError as exc:
        raise ConfigError(key, f"cannot listen on {address[0]}: {exc.strerror or exc}") from None


def check_link_address(url: str, key: str = "link.url") -> None:
    """What the link needs of this machine, without taking its port (a running companion may
    hold it): the host resolves and, where the link listens, is an address here.  A serial
    device is not checked (a USB adapter may appear later; the link retries it)."""
    parsed = parse_link_url(url, key)
    if parsed.scheme == "serial":
        return
    address = resolve_link_host(parsed, key)
    if parsed.listening:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
            bind_link(probe, (address[0], 0), key)


class UdpPort:
    """The link's UDP socket, in place of pymavlink's ``mavudp``: bound without address reuse
    (:func:`companion.io.instance.bind_udp`), non-blocking, and sending only to :attr:`target`
    (set by the link to its locked peer; before that a ``udpout`` / ``udpbcast`` URL's
    address, or nobody for ``udpin``).  ``mav`` is the link's pymavlink ``MAVLink`` object
    (encoder, parser, signing state), as a ``mavfile``'s."""

    def __init__(self, url: str, mav: Any) -> None:
        parsed = parse_link_url(url)
        if parsed.scheme not in UDP_SCHEMES:
            raise ConfigError("link.url", f"expected a UDP scheme, got {url!r}")
        address = resolve_link_host(parsed)
        self.mav = mav
        self.listening = parsed.listening
        self.target: Address | None = None if self.listening else address
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            if parsed.scheme == "udpbcast":
                self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_BROADCAST, 1)
            bind_link(self.sock, address if self.listening else ("0.0.0.0", 0))
            self.sock.setblocking(False)
            if sys.platform.startswith("linux"):
                self.sock.setsockopt(socket.SOL_SOCKET, SO_RXQ_OVFL, 1)
        except BaseException:
            self.sock.close()
            raise

    def fileno(self) -> int:
        return self.sock.fileno()

    def write(self, buf: bytes) -> bool:
        """Send one datagram to :attr:`target`; False if there is none or the socket refused
        (a full buffer, no route): UDP may lose datagrams, the link goes on."""
        if self.target is None:
            return False
        try:
            self.sock.sendto(buf, self.target)
        except OSError:
            return False
        return True

    def close(self) -> None:
        self.sock.close()


class TlogSink(Protocol):
    """Where the link writes its tlog: one raw MAVLink frame per :meth:`write` (both
    directions), stamped by the sink (:class:`companion.logs.log_files.RotatingTlog`)."""

    def write(self, frame: bytes | bytearray) -> None: ...

    def flush(self) -> None: ...

    def close(self) -> None: ...


def readable(fd: int) -> bool:
    return bool(select.select([fd], [], [], 0.0)[0])
