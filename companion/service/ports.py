"""The UDP ports a service configuration binds, and the error for one already in use."""

from __future__ import annotations

import contextlib
import socket
from typing import Any

from companion.core.config_loader import host_port
from companion.io.instance import Address, PortInUse, StartError, port_in_use


def configured_ports(cfg: Any) -> list[tuple[str, Address]]:
    """The UDP ports a service configuration binds: ``(config key, address)`` of the link
    (``udpin``) and the mocap socket."""
    out: list[tuple[str, Address]] = []
    scheme, _, rest = cfg.link.url.partition(":")
    if scheme in ("udp", "udpin") and cfg.autopilot.backend == "mavlink":
        with contextlib.suppress(Exception):
            out.append(("link.url", host_port("link.url", rest)))
    out.append(("mocap.listen", host_port("mocap.listen", cfg.mocap.listen)))
    return out


def port_in_use_error(cfg: Any) -> StartError:
    """The :class:`StartError` for an ``EADDRINUSE`` met while binding the service's sockets:
    :class:`PortInUse` for the first configured port that is busy now."""
    for key, address in configured_ports(cfg):
        with contextlib.suppress(OSError):
            if port_in_use((socket.gethostbyname(address[0]), address[1])):
                return PortInUse(key, address)
    return StartError("a UDP port of the configuration is already in use "
                      "(another companion may be running on this machine)")  # fmt: skip
