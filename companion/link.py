"""The MAVLink link to the autopilot (PX4 v1.13 or ``sitl serve``), over UDP or serial.

The exchange is docs/mavlink.md's: MAVLink 2, the companion is (1, 191), the autopilot (1, 1).
:class:`AutopilotLink` wraps a pymavlink ``mavutil.mavlink_connection`` but reads and parses the
bytes itself, so that a receive never blocks, every message of a datagram is seen, and bad input
is counted instead of raised.  Valid unsigned ATTITUDE frames become samples straight from their
wire values (:func:`companion.mavlink_fast.hot_frame`; unless signing is on), everything else
is decoded by pymavlink, which rejects and counts:

* BAD_DATA (random bytes, CRC errors) -> ``counters.bad_data``; a frame of an id pymavlink
  cannot decode (``UNKNOWN_<id>``, which random bytes produce now and then) -> ``unknown_id``;
* on UDP a datagram that ends inside a frame -> ``counters.truncated`` (the parser is reset at
  every datagram boundary, so a truncated frame cannot swallow the next datagram);
* a valid frame from another system / component -> ``counters.other_system`` /
  ``counters.other_component``, otherwise ignored.

It tracks the autopilot's HEARTBEAT (armed, mode), COMMAND_ACKs and link health: no HEARTBEAT
for ``link.heartbeat_timeout`` (on the service clock, or no byte at all for that long on the wall
clock) is a loss; the next HEARTBEAT is a reconnect, after which the message intervals are
requested again.  A serial port that fails is closed and reopened every
``link.reconnect_interval``.  Both directions are written to a ``.tlog`` (8-byte big-endian
microseconds since the epoch + the raw frame, as pymavlink and MAVProxy write it).

ATTITUDE becomes an :class:`~companion.measurements.AttitudeSample` through
:mod:`companion.frames`, stamped by the injected clock.  With the realtime clock the service
reads the link once per cycle, at the deadline (:attr:`AutopilotLink.reads_late`), and a
message's arrival time is not the time of the read: on UDP the socket carries kernel receive
stamps (:mod:`companion.rx_stamps`), which time the sample's ``t``, the heartbeat and receive
times and :attr:`AutopilotLink.last_attitude_ns`; on a serial port, which has none, ATTITUDE's
arrival comes from its ``time_boot_ms`` through :class:`~companion.rx_stamps.BootClockArrivals`
(the heartbeat keeps the time of the read: its timeouts are seconds).
"""

from __future__ import annotations

import contextlib
import errno
import logging
import math
import os
import select
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol

from companion import rx_stamps
from companion.clock import Clock
from companion.frames import ned_attitude_to_ctrl
from companion.mavlink_env import mavlink, mavutil  # sets MAVLINK20 before pymavlink
from companion.mavlink_fast import fast_message, hot_frame, pack_frame
from companion.measurements import AttitudeSample
from companion.service_config import LinkConfig

log = logging.getLogger("companion.link")

OFFBOARD_MAIN_MODE = 6
ARM_FORCE = 21196.0
ACK_TIMEOUT = 0.5  # s of wall time before an unacknowledged command is sent again
MAX_READS_PER_POLL = 512  # bound the work of one poll under a flood
#: Streams requested after every (re)connect: message id -> rate (Hz); ATTITUDE's rate is
#: ``link.attitude_rate_hz``.
EXTRA_STREAMS = {
    mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 2.0,
    mavlink.MAVLINK_MSG_ID_SYS_STATUS: 1.0,
}


@dataclass
class LinkCounters:
    """What the link saw; every rejected input is counted here."""

    received: int = 0
    sent: int = 0
    bad_data: int = 0
    truncated: int = 0
    unknown_id: int = 0
    other_system: int = 0
    other_component: int = 0
    bad_attitude: int = 0
    io_errors: int = 0
    heartbeat_losses: int = 0
    reconnects: int = 0

    def rejected(self) -> dict[str, int]:
        return {
            "bad_data": self.bad_data,
            "truncated": self.truncated,
            "unknown_id": self.unknown_id,
            "other_system": self.other_system,
            "other_component": self.other_component,
            "bad_attitude": self.bad_attitude,
        }


@dataclass
class AutopilotStatus:
    """The autopilot as its HEARTBEATs (and EXTENDED_SYS_STATE) describe it."""

    connected: bool = False
    heartbeats: int = 0
    armed: bool = False
    base_mode: int = 0
    custom_mode: int = 0
    system_status: int = 0
    landed_state: int = 0
    last_heartbeat_t: float = -math.inf  # service clock
    last_heartbeat_wall: float = -math.inf  # time.monotonic()
    last_rx_wall: float = -math.inf

    @property
    def main_mode(self) -> int:
        return (self.custom_mode >> 16) & 0xFF

    @property
    def offboard(self) -> bool:
        return self.main_mode == OFFBOARD_MAIN_MODE

    def describe(self) -> str:
        arm = "armed" if self.armed else "disarmed"
        sub = (self.custom_mode >> 24) & 0xFF
        return f"{arm}, main mode {self.main_mode} sub {sub}, system_status {self.system_status}"


@dataclass
class PendingCommand:
    msg: Any
    sent_wall: float
    retries_left: int


@dataclass
class LinkEvent:
    kind: str  # "connected", "lost", "ack", "statustext", "mode"
    detail: str


def attitude_sample(t: float, values: tuple) -> AttitudeSample:
    """ATTITUDE's wire values ``(time_boot_ms, roll, pitch, yaw, rollspeed, pitchspeed,
    yawspeed)`` (FRD in NED) as the controller's sample at time ``t``."""
    _, roll, pitch, yaw, p, q, r = values
    return AttitudeSample(t, *ned_attitude_to_ctrl(roll, pitch, yaw, p, q, r))


class TlogSink(Protocol):
    """Where the link writes its tlog: one raw MAVLink frame per :meth:`write` (both
    directions), stamped by the sink (:class:`companion.log_files.RotatingTlog`)."""

    def write(self, frame: bytes | bytearray) -> None: ...

    def flush(self) -> None: ...

    def close(self) -> None: ...


class AutopilotLink:
    """Non-blocking MAVLink 2 link to one autopilot; see the module docstring."""

    def __init__(self, cfg: LinkConfig, clock: Clock, tlog: TlogSink | None = None) -> None:
        self.cfg = cfg
        self.clock = clock
        self.counters = LinkCounters()
        self.status = AutopilotStatus()
        self.events: list[LinkEvent] = []
        self.acks: dict[int, tuple[int, float]] = {}  # command -> (MAV_RESULT, service time)
        self.autopilot_version: Any = None
        self.last_attitude_ns: int = 0  # perf_counter_ns() when the newest ATTITUDE arrived
        self._stamped = False  # UDP with kernel receive stamps
        self._waiting: Callable[[int], list] | None = None  # poll(0) on the stamped UDP socket
        self._boot_arrivals: rx_stamps.BootClockArrivals | None = None  # serial, read late
        self._serial_fd: int | None = None  # a POSIX serial port, read with os.read
        self._rx_age_ns = 0  # age of the datagram being handled (kernel stamps), else 0
        self._heartbeat_unstamped = False  # lockstep: stamp the HEARTBEAT at the next ATTITUDE
        self._pending: dict[int, PendingCommand] = {}
        self._requested: dict[int, list[float]] = {}  # command -> its params, for the ACK
        self._conn: Any = None
        self._udp = cfg.url.startswith(("udp:", "udpin:", "udpout:", "udpbcast:"))
        self._next_open_wall = 0.0
        self._next_heartbeat_wall = 0.0
        self._tlog = tlog
        self._next_flush_wall = 0.0

    # -- connection ----------------------------------------------------------------------------
    @property
    def is_open(self) -> bool:
        return self._conn is not None

    @property
    def reads_late(self) -> bool:
        """Realtime, UDP with kernel receive stamps or serial: the service reads the link once
        per cycle, and each message keeps its arrival time."""
        return self._stamped or self._boot_arrivals is not None

    def open(self) -> bool:
        """Open the port (UDP socket or serial device); False (and retried later) on failure."""
        self._next_open_wall = time.monotonic() + self.cfg.reconnect_interval
        try:
            self._conn = mavutil.mavlink_connection(
                self.cfg.url,
                baud=self.cfg.baud,
                source_system=self.cfg.system_id,
                source_component=self.cfg.component_id,
                autoreconnect=False,
            )
        except Exception as exc:  # serial.SerialException, OSError, ValueError
            self.counters.io_errors += 1
            log.warning("cannot open %s: %s (retrying)", self.cfg.url, exc)
            self._conn = None
            return False
        self._conn.mav.robust_parsing = True
        port = getattr(self._conn, "port", None)
        realtime = not self.clock.lockstep
        self._stamped = realtime and self._udp and port is not None and rx_stamps.enable(port)
        self._waiting = rx_stamps.waiting(port).poll if self._stamped else None
        serial = not self._udp and not self.cfg.url.startswith("tcp")
        self._boot_arrivals = rx_stamps.BootClockArrivals() if realtime and serial else None
        fd = getattr(self._conn, "fd", None)  # pymavlink's mavserial: pyserial's non-blocking fd
        self._serial_fd = fd if serial and os.name == "posix" and isinstance(fd, int) else None
        log.info("link open: %s", self.cfg.url)
        return True

    def fileno(self) -> int | None:
        if self._conn is None:
            return None
        fd = getattr(self._conn, "fd", None)
        if fd is None and hasattr(self._conn, "port"):
            fd = self._conn.port.fileno()
        return fd

    def close(self) -> None:
        if self._conn is not None:
            with contextlib.suppress(Exception):
                self._conn.close()
            self._conn = None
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

    # -- receive -------------------------------------------------------------------------------
    def poll(self) -> list[AttitudeSample]:
        """Read and handle everything waiting (never blocks); returns the new attitude samples."""
        out: list[AttitudeSample] = []
        if self._conn is None:
            return out
        if self._stamped:
            return self._poll_stamped(out)
        recv = self._conn.recv if self._serial_fd is None else self._read_serial
        for i in range(MAX_READS_PER_POLL):
            try:
                data = recv(4096)
            except Exception as exc:
                self._drop_port(str(exc))
                return out
            if not data:
                if i == 0 and self._serial_fd is not None and _readable(self._serial_fd):
                    # readable but empty: a hung-up tty (unplugged USB), as pyserial judges it
                    self._drop_port("serial port returned no data (device disconnected?)")
                break
            self.status.last_rx_wall = time.monotonic()
            self._parse(data, out)
        return out

    def _read_serial(self, n: int) -> bytes:
        """What is waiting on the serial port (b"" if nothing), read from its non-blocking
        descriptor in one system call; pyserial's ``read`` adds a select and a timeout object.
        A raw tty with VMIN = 0 returns b"" both when nothing is waiting and when it has hung
        up; :meth:`poll` tells the two apart only when a poll finds nothing at all."""
        try:
            return os.read(self._serial_fd, n)
        except BlockingIOError:
            return b""

    def _poll_stamped(self, out: list[AttitudeSample]) -> list[AttitudeSample]:
        """:meth:`poll` on a UDP link with kernel receive stamps: pymavlink's ``mavudp.recv``
        (the same peer bookkeeping) through ``recvmsg``, each datagram handled at its arrival
        time."""
        conn, waiting = self._conn, self._waiting
        try:
            for _ in range(MAX_READS_PER_POLL):
                if not waiting(0):
                    break
                try:
                    data, addr, age_ns = rx_stamps.recv_stamped(conn.port, 65535)
                except OSError as exc:
                    if exc.errno in (errno.EAGAIN, errno.EWOULDBLOCK, errno.ECONNREFUSED):
                        break
                    raise
                if conn.udp_server:
                    conn.clients.add(addr)
                    conn.clients_last_alive[addr] = time.time()
                elif conn.broadcast:
                    conn.last_address = addr
                if not data:
                    continue
                self._rx_age_ns = age_ns
                self.status.last_rx_wall = time.monotonic() - age_ns * 1e-9
                self._parse(data, out)
        except Exception as exc:
            self._drop_port(str(exc))
        finally:
            self._rx_age_ns = 0
        return out

    def _arrival(self) -> float:
        """The service time at which the message being handled arrived."""
        return self.clock.now() - self._rx_age_ns * 1e-9

    def _parse(self, data: bytes, out: list[AttitudeSample]) -> None:
        mav = self._conn.mav
        if mav.buf_len() == 0 and mav.signing.secret_key is None:
            data = self._parse_hot(data, out)
            if not data:
                return
        try:  # the rest as ever: pymavlink decodes, rejects and counts
            msgs = mav.parse_buffer(data) or []
        except Exception:  # a decoder bug must not take the loop down
            msgs = []
            self.counters.bad_data += 1
            self._reset_parser()
        for msg in msgs:
            self._handle(msg, out)
        if self._udp and mav.buf_len() > 0:
            self.counters.truncated += 1
            self._reset_parser()

    def _parse_hot(self, data: bytes, out: list[AttitudeSample]) -> bytes:
        """The valid hot frames at the start of ``data`` (:func:`~companion.mavlink_fast.
        hot_frame`), ATTITUDE straight from its wire values; returns the bytes pymavlink must
        still parse.  Only while pymavlink holds no partial frame and checks no signatures (it
        also applies the unsigned-frame policy)."""
        i, n = 0, len(data)
        while (hot := hot_frame(data, i)) is not None:
            layout, values, _, sysid, compid, end = hot
            if layout.msgid == _ATTITUDE_ID:
                if self._accept(sysid, compid, data if end - i == n else data[i:end]):
                    self._attitude(values, out)
            else:  # a hot type the autopilot does not send: the generic path
                self._handle(fast_message(data, i, hot), out)
            i = end
        return data[i:] if i else data

    def _reset_parser(self) -> None:
        mav = self._conn.mav
        mav.buf = bytearray()
        mav.buf_index = 0
        mav.expected_length = mavlink.HEADER_LEN_V1 + 2

    def _handle(self, msg: Any, out: list[AttitudeSample]) -> None:
        kind = msg.get_type()
        if kind == "BAD_DATA":
            self.counters.bad_data += 1
            return
        if kind.startswith("UNKNOWN_"):  # pymavlink's MAVLink_unknown: an id it cannot decode
            self.counters.unknown_id += 1
            return
        if not self._accept(msg.get_srcSystem(), msg.get_srcComponent(), msg.get_msgbuf()):
            return
        handler = _HANDLERS.get(kind)
        if handler is not None:
            handler(self, msg, out)

    def _accept(self, sysid: int, compid: int, frame: bytes) -> bool:
        """Log and count a valid frame; True if it comes from the autopilot."""
        if self._tlog is not None:
            self._tlog.write(frame)
        self.counters.received += 1
        if sysid != self.cfg.target_system:
            self.counters.other_system += 1
            return False
        if compid != self.cfg.target_component:
            self.counters.other_component += 1
            return False
        return True

    def _on_heartbeat(self, msg: Any, out: list[AttitudeSample]) -> None:
        st = self.status
        armed = bool(msg.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
        if st.heartbeats and (armed != st.armed or msg.custom_mode != st.custom_mode):
            self.events.append(LinkEvent("mode", f"autopilot now {_describe(msg)}"))
        st.heartbeats += 1
        st.armed = armed
        st.base_mode = msg.base_mode
        st.custom_mode = msg.custom_mode
        st.system_status = msg.system_status
        st.last_heartbeat_t = self._arrival()
        st.last_heartbeat_wall = time.monotonic() - self._rx_age_ns * 1e-9
        # The lockstep clock moves only with ATTITUDE: a HEARTBEAT that arrives ahead of the
        # first ATTITUDE after a gap would carry the time before the gap, and the next
        # ATTITUDE would then declare the link lost again at once.
        self._heartbeat_unstamped = self.clock.lockstep
        if not st.connected:
            st.connected = True
            if st.heartbeats > 1 or self.counters.heartbeat_losses:
                self.counters.reconnects += 1
            self.events.append(LinkEvent("connected", f"autopilot heartbeat: {st.describe()}"))
            self.request_streams()

    def _on_attitude(self, msg: Any, out: list[AttitudeSample]) -> None:
        values = (msg.time_boot_ms, msg.roll, msg.pitch, msg.yaw,
                  msg.rollspeed, msg.pitchspeed, msg.yawspeed)  # fmt: skip
        self._attitude(values, out)

    def _attitude(self, values: tuple, out: list[AttitudeSample]) -> None:
        """ATTITUDE's wire values (see :func:`attitude_sample`) -> a stamped sample in ``out``."""
        # NaN / infinity propagate through the sum (float32 fields: it cannot overflow)
        time_boot_ms, roll, pitch, yaw, p, q, r = values
        if not math.isfinite(roll + pitch + yaw + p + q + r):
            self.counters.bad_attitude += 1
            return
        t_msg = time_boot_ms * 1e-3
        self.clock.observe(t_msg)
        if self._heartbeat_unstamped:
            self._heartbeat_unstamped = False
            self.status.last_heartbeat_t = max(self.status.last_heartbeat_t, self.clock.now())
        age_ns = self._rx_age_ns
        if self._boot_arrivals is not None:  # serial, read late: from the autopilot's clock
            now = self.clock.now()
            t = self._boot_arrivals.arrival(t_msg, now)
            age_ns = round((now - t) * 1e9)
        elif age_ns:
            t = self._arrival()
        else:
            t = self.clock.stamp(t_msg)
        self.last_attitude_ns = time.perf_counter_ns() - age_ns
        out.append(attitude_sample(t, values))

    def _on_ack(self, msg: Any, out: list[AttitudeSample]) -> None:
        self.acks[msg.command] = (msg.result, self.clock.now())
        self._pending.pop(msg.command, None)
        params = self._requested.get(msg.command)
        if msg.result == mavlink.MAV_RESULT_ACCEPTED and params is not None:
            # the next HEARTBEAT confirms; until then the ACK is the newest word
            if msg.command == mavlink.MAV_CMD_COMPONENT_ARM_DISARM:
                self.status.armed = params[0] > 0.5
            elif msg.command == mavlink.MAV_CMD_DO_SET_MODE:
                self.status.custom_mode = int(params[1]) << 16
        self.events.append(LinkEvent("ack", f"command {msg.command}: result {msg.result}"))

    def _on_ext_state(self, msg: Any, out: list[AttitudeSample]) -> None:
        self.status.landed_state = msg.landed_state

    def _on_statustext(self, msg: Any, out: list[AttitudeSample]) -> None:
        text = msg.text if isinstance(msg.text, str) else bytes(msg.text).decode(errors="replace")
        self.events.append(LinkEvent("statustext", text.rstrip("\x00")))

    def _on_version(self, msg: Any, out: list[AttitudeSample]) -> None:
        self.autopilot_version = msg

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
        st, timeout = self.status, self.cfg.heartbeat_timeout
        if st.connected and (
            self.clock.now() - st.last_heartbeat_t > timeout or wall - st.last_rx_wall > timeout
        ):
            self._lose(f"no autopilot heartbeat for {timeout:.1f} s")
        if self._tlog is not None and wall >= self._next_flush_wall:
            self._tlog.flush()
            self._next_flush_wall = wall + 1.0

    def _lose(self, why: str) -> None:
        if self.status.connected:
            self.status.connected = False
            self.counters.heartbeat_losses += 1
            self._pending.clear()
            self.events.append(LinkEvent("lost", why))

    def _retry_commands(self, wall: float) -> None:
        for cmd, p in list(self._pending.items()):
            if wall - p.sent_wall < ACK_TIMEOUT:
                continue
            if p.retries_left <= 0:
                del self._pending[cmd]
                continue
            p.retries_left -= 1
            p.sent_wall = wall
            self._send(p.msg)

    # -- send ----------------------------------------------------------------------------------
    def _send(self, msg: Any) -> None:
        """Send a pymavlink message (pymavlink packs it, and signs it if signing is on)."""
        if self._conn is not None:
            self._write_frame(msg.pack, self._conn.mav)

    def _write_frame(self, pack: Callable[[Any], bytes], arg: Any) -> None:
        """``pack(arg)`` -> one frame, written with this link's sequence number, counted and
        logged; what pymavlink's ``MAVLink.send`` does, shared with the pre-packed actuator
        frames of :meth:`send_actuators`.  A failure drops the port."""
        conn = self._conn
        mav = conn.mav
        try:
            buf = pack(arg)
            conn.write(buf)
        except Exception as exc:
            self._drop_port(str(exc))
            return
        mav.seq = (mav.seq + 1) % 256
        mav.total_packets_sent += 1
        mav.total_bytes_sent += len(buf)
        if getattr(conn, "portdead", False):  # pymavlink's serial write swallows errors
            self._drop_port("serial write failed")
            return
        self.counters.sent += 1
        if self._tlog is not None:
            self._tlog.write(buf)

    def command_long(self, command: int, *params: float, retries: int = 3) -> None:
        """Send a COMMAND_LONG; resent every ACK_TIMEOUT until acknowledged (``retries`` times)."""
        if self._conn is None:
            return
        p = [float(x) for x in params] + [0.0] * (7 - len(params))
        msg = self._conn.mav.command_long_encode(
            self.cfg.target_system, self.cfg.target_component, command, 0, *p
        )
        self.acks.pop(command, None)
        self._requested[command] = p
        self._pending[command] = PendingCommand(msg, time.monotonic(), retries)
        self._send(msg)

    def request_streams(self) -> None:
        """SET_MESSAGE_INTERVAL for ATTITUDE and the extras; AUTOPILOT_VERSION once."""
        rates = {mavlink.MAVLINK_MSG_ID_ATTITUDE: self.cfg.attitude_rate_hz, **EXTRA_STREAMS}
        for name in self.cfg.unused_streams:
            msg_id = getattr(mavlink, f"MAVLINK_MSG_ID_{name}", None)
            if msg_id is None:
                log.warning("link.unused_streams: no MAVLink message %s", name)
            else:
                rates[msg_id] = 0.0
        for msg_id, hz in rates.items():
            self._send_interval(msg_id, hz)
        self.command_long(
            mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION, retries=1
        )

    def _send_interval(self, msg_id: int, hz: float) -> None:
        """One SET_MESSAGE_INTERVAL (``hz`` = 0: stream off); they share a command id, so their
        ACKs are not matched one by one."""
        if self._conn is None:
            return
        interval = 1e6 / hz if hz > 0 else -1.0
        msg = self._conn.mav.command_long_encode(
            self.cfg.target_system, self.cfg.target_component,
            mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0, msg_id, interval, 0, 0, 0, 0, 0,
        )  # fmt: skip
        self._send(msg)

    def set_offboard(self) -> None:
        self.command_long(
            mavlink.MAV_CMD_DO_SET_MODE,
            mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
            OFFBOARD_MAIN_MODE,
            retries=0,
        )

    def arm(self, on: bool = True, force: bool = False) -> None:
        self.command_long(
            mavlink.MAV_CMD_COMPONENT_ARM_DISARM,
            1.0 if on else 0.0,
            ARM_FORCE if force else 0.0,
            retries=0,
        )

    def last_ack(self, command: int) -> tuple[int, float] | None:
        return self.acks.get(command)

    def send_actuators(self, t: float, c: tuple[float, ...] | list[float]) -> None:
        """SET_ACTUATOR_CONTROL_TARGET, group 0, controls[i] = c_i (pass-through mixer).

        Packed by :func:`companion.mavlink_fast.pack_frame` (the same bytes as pymavlink's),
        or by pymavlink when signing is on."""
        conn = self._conn
        if conn is None:
            return
        controls = [float(x) for x in c[:8]] + [0.0] * (8 - min(len(c), 8))
        usec, ts, tc = max(0, int(t * 1e6)), self.cfg.target_system, self.cfg.target_component
        mav = conn.mav
        if mav.signing.sign_outgoing:
            self._send(mav.set_actuator_control_target_encode(usec, 0, ts, tc, controls))
            return
        values = (usec, *controls, 0, ts, tc)
        self._write_frame(self._pack_actuators, values)

    def _pack_actuators(self, values: tuple) -> bytes:
        mav = self._conn.mav
        return pack_frame(_ACTUATOR_TARGET, values, mav.seq, mav.srcSystem, mav.srcComponent)

    def drain_events(self) -> list[LinkEvent]:
        ev, self.events = self.events, []
        return ev


def _readable(fd: int) -> bool:
    return bool(select.select([fd], [], [], 0.0)[0])


def _describe(msg: Any) -> str:
    st = AutopilotStatus(
        armed=bool(msg.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED),
        custom_mode=msg.custom_mode,
        system_status=msg.system_status,
    )
    return st.describe()


_ACTUATOR_TARGET = mavlink.MAVLink_set_actuator_control_target_message
_ATTITUDE_ID = mavlink.MAVLINK_MSG_ID_ATTITUDE
assert mavlink.MAVLink_attitude_message.ordered_fieldnames == [
    "time_boot_ms", "roll", "pitch", "yaw", "rollspeed", "pitchspeed", "yawspeed",
], "ATTITUDE's wire order, as _attitude unpacks it"  # fmt: skip

_HANDLERS = {
    "HEARTBEAT": AutopilotLink._on_heartbeat,
    "ATTITUDE": AutopilotLink._on_attitude,
    "COMMAND_ACK": AutopilotLink._on_ack,
    "EXTENDED_SYS_STATE": AutopilotLink._on_ext_state,
    "STATUSTEXT": AutopilotLink._on_statustext,
    "AUTOPILOT_VERSION": AutopilotLink._on_version,
}
