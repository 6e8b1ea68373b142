"""The autopilot backend the ``[autopilot]`` table selects (:mod:`.interface`)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from companion.autopilot.interface import Autopilot, AutopilotConfig
from companion.autopilot.mavlink_link import AutopilotLink, SignedAutopilotLink
from companion.io.clock import Clock


@dataclass(frozen=True)
class MavlinkSigning:
    """MAVLink 2 signing for the MAVLink backend (:mod:`companion.mavlink.signing`)."""

    key: bytes
    link_id: int
    allow_unsigned: bool = False


def make_autopilot(
    autopilot: AutopilotConfig,
    link: Any,
    clock: Clock,
    *,
    tlog: Any = None,
    signing: MavlinkSigning | None = None,
    read_only: bool = False,
) -> Autopilot:
    """The backend ``autopilot`` selects, not yet opened.

    ``link`` is the ``[link]`` table (:class:`~companion.autopilot.mavlink_link.LinkConfig`):
    the MAVLink backend's, and its ``system_id`` / ``component_id`` / ``target_*`` for DDS
    commands.  ``tlog`` and ``signing`` apply to MAVLink only; ``read_only`` to DDS only (no
    DataWriter: ``companion check-link``; the MAVLink backend always sends its HEARTBEAT)."""
    autopilot.validate()
    if autopilot.backend == "px4-dds":
        from companion.autopilot.dds.backend import DdsAutopilot

        return DdsAutopilot(autopilot, link, clock, read_only=read_only)
    if signing is None:
        return AutopilotLink(link, clock, tlog)
    return SignedAutopilotLink(
        link, clock, tlog, key=signing.key, link_id=signing.link_id,
        allow_unsigned=signing.allow_unsigned,
    )  # fmt: skip
