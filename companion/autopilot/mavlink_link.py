"""The MAVLink link to the autopilot (PX4 v1.13 or ``sitl serve``), over UDP or serial.

The exchange is docs/mavlink.md's: MAVLink 2, the companion is (1, 191), the autopilot (1, 1);
docs/mavlink.md, "Trust", says what the link trusts and why.  :class:`AutopilotLink` reads and
frames the bytes itself, so that a receive never blocks, a flood costs a bounded amount of work
per loop pass, and bad input is counted instead of raised:

* **Framing** (:func:`companion.mavlink.codec.next_frame`): a frame is taken only if it is a
  complete MAVLink 2 frame of a known message with a right CRC; anything else is skipped one
  byte at a time up to the next ``0xFD``, so a valid frame right after random bytes on a serial
  line is found at once (:class:`~companion.mavlink.codec.StreamFramer`).  Skipped runs ->
  ``counters.bad_data`` (``unknown_id``, ``bad_crc`` among them); on UDP a datagram that ends
  inside a frame -> ``truncated`` (every datagram is framed on its own).  Valid unsigned
  ATTITUDE frames become samples straight from their wire values; every other frame is decoded
  by pymavlink's ``MAVLink.decode`` (which checks signatures when signing is on:
  :mod:`companion.mavlink.signing`; refusals -> ``unsigned`` / ``bad_signature``).
* **Identity**: a frame of another system / component -> ``other_system`` /
  ``other_component``; a HEARTBEAT of the autopilot's ids whose ``autopilot`` is not PX4 ->
  ``not_autopilot``.
* **Peer lock** (UDP): the link owns its socket (pymavlink's ``mavudp`` would answer every
  sender it ever heard).  The first HEARTBEAT of the autopilot (``link.target_system`` /
  ``target_component``, MAV_AUTOPILOT_PX4) locks the link to the address it came from; until
  then nothing else of the autopilot's ids is used (-> ``unlocked``), and from then on a
  datagram from any other address is dropped unread (-> ``foreign``).  The link sends only to
  its peer (a ``udpout`` / ``udpbcast`` URL: to that address until the lock).  When the link
  is declared lost the lock is released, and the next HEARTBEAT locks it anew, from wherever
  it comes (an autopilot that rebooted onto another port).
* **Budget**: one :meth:`AutopilotLink.poll` reads at most ``link.read_budget_datagrams``
  datagrams and ``link.read_budget_bytes`` bytes; a pass that stops there is counted in
  ``over_budget``, the rest waits for the next pass, and what the kernel then drops from the
  full socket buffer is counted from ``SO_RXQ_OVFL`` (-> ``kernel_dropped``).
* **Liveness**: any valid frame of the autopilot keeps the link alive; none for
  ``link.heartbeat_timeout`` (on the service clock, or on the wall clock) is a loss, and so is
  no HEARTBEAT for :data:`HEARTBEAT_STALE_FACTOR` times as long while other frames arrive
  (the HEARTBEAT carries the armed state and the mode).  The next HEARTBEAT after a loss is a
  reconnect, after which the message intervals are requested again.  A serial port that
  fails is closed and reopened every ``link.reconnect_interval``.

The parts: :mod:`.mavlink_config` (the ``[link]`` table, counters, status, constants),
:mod:`.mavlink_port` (the UDP socket, the tlog sink), :mod:`.mavlink_receive` (read, frame,
decode, stamp, handle), :mod:`.mavlink_send` (frames and commands out); this module holds the
connection (open, reopen, close), the peer lock and the liveness checks.

It tracks the autopilot's HEARTBEAT (armed, mode) and COMMAND_ACKs.  Both directions are
written to a ``.tlog`` (8-byte big-endian microseconds since the epoch + the raw frame, as
pymavlink and MAVProxy write it).

ATTITUDE becomes an :class:`~companion.core.measurements.AttitudeSample` through
:mod:`companion.core.frames`, stamped by the injected clock.  With the realtime clock the service
reads the link once per cycle, at the deadline (:attr:`AutopilotLink.reads_late`), and a
message's arrival time is not the time of the read: on UDP the socket carries kernel receive
stamps (:mod:`companion.io.rx_stamps`), which time the sample's ``t``, the heartbeat and receive
times and :attr:`AutopilotLink.last_attitude_ns`; on a serial port, which has none, ATTITUDE's
arrival comes from its ``time_boot_ms`` through :class:`~companion.io.rx_stamps.BootClockArrivals`
(the heartbeat keeps the time of the read: its timeouts are seconds).
"""

from __future__ import annotations

import contextlib
import logging
import os
import select
import sys
import time
from collections.abc import Callable
from typing import Any

from companion.autopilot.interface import (
    CommandAck,
    MotorOutputs,
)
from companion.autopilot.mavlink_config import (
    ACK_TIMEOUT,
    ARM_FORCE,
    AUTOPILOT_TYPES,
    EXTRA_STREAMS,
    HEARTBEAT_STALE_FACTOR,
    OFFBOARD_MAIN_MODE,
    LinkConfig,
    LinkCounters,
    LinkEvent,
    MavlinkStatus,
    PendingCommand,
)
from companion.autopilot.mavlink_port import UDP_SCHEMES, Address, TlogSink, UdpPort
from companion.autopilot.mavlink_receive import HANDLED_MESSAGES, LinkReceiver, attitude_sample
from companion.autopilot.mavlink_send import _ACTUATOR_TARGET, LinkSender
from companion.core.errors import ConfigError
from companion.core.measurements import BatterySample
from companion.io import rx_stamps
from companion.io.clock import Clock
from companion.io.instance import PortInUse
from companion.mavlink.codec import (
    StreamFramer,
)
from companion.mavlink.env import mavlink, mavutil  # sets MAVLINK20 before pymavlink
from companion.mavlink.signing import apply_signing

__all__ = [
    "ACK_TIMEOUT", "ARM_FORCE", "AUTOPILOT_TYPES", "EXTRA_STREAMS", "HANDLED_MESSAGES",
    "HEARTBEAT_STALE_FACTOR", "OFFBOARD_MAIN_MODE", "UDP_SCHEMES", "_ACTUATOR_TARGET", "Address",
    "AutopilotLink", "LinkConfig", "LinkCounters", "LinkEvent", "MavlinkStatus", "PendingCommand",
    "SignedAutopilotLink", "TlogSink", "UdpPort", "attitude_sample",
]  # fmt: skip

log = logging.getLogger("companion.autopilot.mavlink_link")


class AutopilotLink(LinkReceiver, LinkSender):
    """Non-blocking MAVLink 2 link to one autopilot; see the module docstring."""

    def __init__(self, cfg: LinkConfig, clock: Clock, tlog: TlogSink | None = None) -> None:
        self.cfg = cfg
        self.clock = clock
        self.counters = LinkCounters()
        self.status = MavlinkStatus()
        self.events: list[LinkEvent] = []
        self.acks: dict[int, CommandAck] = {}  # command -> its newest ACK
        self.last_attitude_ns: int = 0  # perf_counter_ns() when the newest ATTITUDE arrived
        self._stamped = False  # UDP with kernel receive stamps
        self._waiting: Callable[[int], list] | None = None  # poll(0) on the UDP socket
        self._boot_arrivals: rx_stamps.BootClockArrivals | None = None  # serial, read late
        self._serial_fd: int | None = None  # a POSIX serial port, read with os.read
        self._framer = StreamFramer(self.counters)  # serial / TCP: frames across reads
        self._rx_age_ns = 0  # age of the datagram being handled (kernel stamps), else 0
        self._from: Address | None = None  # UDP: the sender of the datagram being handled
        self._peer: Address | None = None  # UDP: the locked autopilot address
        self._socket_drops = 0  # SO_RXQ_OVFL of the open socket, as last seen
        self._heartbeat_unstamped = False  # lockstep: stamp the HEARTBEAT at the next ATTITUDE
        self._pending: dict[int, PendingCommand] = {}
        self._requested: dict[int, list[float]] = {}  # command -> its params, for the ACK
        self._conn: Any = None
        self._udp = cfg.url.split(":", 1)[0] in UDP_SCHEMES
        self._opened = False  # opened once: a later failure to open is retried, not fatal
        self._next_open_wall = 0.0
        self._next_heartbeat_wall = 0.0
        self._tlog = tlog
        self._next_flush_wall = 0.0
        self._watched_outputs: int | None = None  # shadow mode: the motor outputs' message id
        self._outputs_rate_hz = 0.0
        self._outputs: list[MotorOutputs] = []
        self._batteries: dict[int, BatterySample] = {}  # BATTERY_STATUS id -> its newest
        self._last_attitude = (-1, float("-inf"))  # (time_boot_ms, service time) of the newest

    # -- shadow mode -------------------------------------------------------------------------
    def watch_outputs(self, message: str, rate_hz: float) -> None:
        """Collect the autopilot's motor outputs from ``message`` (``actuator_output_status``
        or ``servo_output_raw``), requested at ``rate_hz`` after every (re)connect."""
        self._watched_outputs = getattr(mavlink, f"MAVLINK_MSG_ID_{message.upper()}")
        self._outputs_rate_hz = rate_hz
        if self.status.connected:
            self._send_interval(self._watched_outputs, rate_hz)

    def take_outputs(self) -> list[MotorOutputs]:
        """The motor outputs received since the last call, oldest first."""
        out, self._outputs = self._outputs, []
        return out

    # -- connection ----------------------------------------------------------------------------
    @property
    def endpoint(self) -> str:
        return self.cfg.url

    @property
    def is_open(self) -> bool:
        return self._conn is not None

    @property
    def reads_late(self) -> bool:
        """Realtime, UDP with kernel receive stamps or serial: the service reads the link once
        per cycle, and each message keeps its arrival time."""
        return self._stamped or self._boot_arrivals is not None

    def open(self) -> bool:
        """Open the port (UDP socket or serial device); False (and retried later) on failure.

        The first open of a UDP link raises :class:`~companion.io.instance.PortInUse` if another
        process holds the port (and :class:`~companion.core.errors.ConfigError` for a malformed
        URL): the service cannot start."""
        self._next_open_wall = time.monotonic() + self.cfg.reconnect_interval
        try:
            self._conn = self._connect()
        except (PortInUse, ConfigError):
            if not self._opened:
                raise
            self._open_failed(sys.exc_info()[1])
            return False
        except Exception as exc:  # serial.SerialException, OSError, ValueError
            self._open_failed(exc)
            return False
        self._opened = True
        self._conn.mav.robust_parsing = True
        realtime = not self.clock.lockstep
        if self._udp:
            sock = self._conn.sock
            self._stamped = realtime and rx_stamps.enable(sock)
            self._waiting = rx_stamps.waiting(sock).poll
            self._socket_drops = 0
        serial = not self._udp and not self.cfg.url.startswith("tcp")
        self._boot_arrivals = rx_stamps.BootClockArrivals() if realtime and serial else None
        fd = getattr(self._conn, "fd", None)  # pymavlink's mavserial: pyserial's non-blocking fd
        self._serial_fd = fd if serial and os.name == "posix" and isinstance(fd, int) else None
        self._framer.reset()
        log.info("link open: %s", self.cfg.url)
        return True

    def _connect(self) -> Any:
        cfg = self.cfg
        if self._udp:
            mav = mavlink.MAVLink(None, cfg.system_id, cfg.component_id)
            return UdpPort(cfg.url, mav)
        return mavutil.mavlink_connection(
            cfg.url, baud=cfg.baud, source_system=cfg.system_id,
            source_component=cfg.component_id, autoreconnect=False,
        )  # fmt: skip

    def _open_failed(self, exc: BaseException | None) -> None:
        self.counters.io_errors += 1
        log.warning("cannot open %s: %s (retrying)", self.cfg.url, exc)
        self._conn = None

    def fileno(self) -> int | None:
        if self._conn is None:
            return None
        if self._udp:
            return self._conn.fileno()
        fd = getattr(self._conn, "fd", None)
        if fd is None and hasattr(self._conn, "port"):
            fd = self._conn.port.fileno()
        return fd

    def wait(self, timeout: float) -> bool:
        """Block until the port is readable or ``timeout`` s pass (no port open: sleep)."""
        fd = self.fileno()
        if fd is None:
            time.sleep(max(0.0, timeout))
            return False
        return bool(select.select([fd], [], [], max(0.0, timeout))[0])

    def close(self) -> None:
        if self._conn is not None:
            with contextlib.suppress(Exception):
                self._conn.close()
            self._conn = None
        self._unlock()
        if self._tlog is not None:
            self._tlog.close()

    def _drop_port(self, why: str) -> None:
        self.counters.io_errors += 1
        log.warning("link I/O error: %s; reopening every %.1f s", why, self.cfg.reconnect_interval)
        with contextlib.suppress(Exception):
            self._conn.close()
        self._conn = None
        self._next_open_wall = time.monotonic() + self.cfg.reconnect_interval
        self._lose("port closed after an I/O error")

    # -- the peer lock (UDP) -------------------------------------------------------------------
    @property
    def peer(self) -> Address | None:
        """The address the UDP link is locked to (None: unlocked, or not UDP)."""
        return self._peer

    def _lock(self, address: Address) -> None:
        self._peer = address
        self._conn.target = address
        self.counters.peer_locks += 1
        self.status.peer = f"{address[0]}:{address[1]}"
        log.info("link locked to the autopilot at %s", self.status.peer)

    def _unlock(self) -> None:
        """Release the lock; the link keeps sending to the old peer until the next lock."""
        self._peer = None
        self.status.peer = ""

    # -- health --------------------------------------------------------------------------------
    def housekeeping(self) -> None:
        """Heartbeat out (1 Hz), command retries, loss detection, reopening, tlog flush."""
        wall = time.monotonic()
        if self._conn is None:
            if wall >= self._next_open_wall:
                self.open()
            return
        if wall >= self._next_heartbeat_wall:
            self._next_heartbeat_wall = wall + 1.0
            self._send(
                self._conn.mav.heartbeat_encode(
                    mavlink.MAV_TYPE_ONBOARD_CONTROLLER, mavlink.MAV_AUTOPILOT_INVALID, 0, 0,
                    mavlink.MAV_STATE_ACTIVE,
                )
            )  # fmt: skip
        self._retry_commands(wall)
        self._check_alive(wall)
        if self._tlog is not None and wall >= self._next_flush_wall:
            self._tlog.flush()
            self._next_flush_wall = wall + 1.0

    def _check_alive(self, wall: float) -> None:
        """Declare the link lost after ``link.heartbeat_timeout`` without a valid frame of the
        autopilot, or :data:`HEARTBEAT_STALE_FACTOR` times that without a HEARTBEAT."""
        st, timeout = self.status, self.cfg.heartbeat_timeout
        if not st.connected:
            return
        now = self.clock.now()
        if now - st.last_frame_t > timeout or wall - st.last_frame_wall > timeout:
            self._lose(f"no frame from the autopilot for {timeout:.1f} s")
        elif now - st.last_heartbeat_t > HEARTBEAT_STALE_FACTOR * timeout:
            self._lose(
                f"no autopilot heartbeat for {HEARTBEAT_STALE_FACTOR * timeout:.1f} s "
                "(other messages still arrive)"
            )

    def _lose(self, why: str) -> None:
        """The link is lost: commands pending are dropped, the peer lock is released (the next
        HEARTBEAT of the autopilot locks it again, from any address)."""
        self._unlock()
        if self.status.connected:
            self.status.connected = False
            self.counters.heartbeat_losses += 1
            self._pending.clear()
            self.events.append(LinkEvent("lost", why))

    def drain_events(self) -> list[LinkEvent]:
        ev, self.events = self.events, []
        return ev


class SignedAutopilotLink(AutopilotLink):
    """:class:`~companion.autopilot.mavlink_link.AutopilotLink` that turns signing on at every
    (re)open.

    A frame without a valid signature is refused (the link counts it in ``counters.unsigned``
    or ``counters.bad_signature``); with ``allow_unsigned`` a message the link does not act on
    (not in :data:`~companion.autopilot.mavlink_link.HANDLED_MESSAGES`) is accepted unsigned, for
    the tlog."""

    def __init__(
        self,
        cfg: Any,
        clock: Any,
        tlog: Any = None,
        *,
        key: bytes,
        link_id: int,
        allow_unsigned: bool = False,
    ) -> None:
        super().__init__(cfg, clock, tlog)
        self.signing_key = key
        self.signing_link_id = link_id
        self.allow_unsigned = bool(allow_unsigned)

    def open(self) -> bool:
        ok = super().open()
        if ok and self._conn is not None:
            apply_signing(self._conn.mav, self.signing_key, self.signing_link_id, self._allow)
        return ok

    def _allow(self, mav: Any, msg_id: int) -> bool:
        """The ``allow_unsigned_callback`` of the link's parser."""
        return self.allow_unsigned and msg_id not in HANDLED_MESSAGES
