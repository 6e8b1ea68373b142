"""The MAVLink link's receive side: reading within the budget, framing, identity and the peer
lock's checks, decoding, receive stamps, and the handlers of the messages it acts on
(:class:`LinkReceiver`, a part of :class:`~companion.autopilot.mavlink_link.AutopilotLink`;
its module docstring says what is counted when)."""

from __future__ import annotations

import math
import os
import socket
import struct
import time
from typing import Any

from companion.autopilot.interface import (
    AutopilotEvent,
    CommandAck,
    MotorOutputs,
    refusal,
)
from companion.autopilot.mavlink_config import (
    AUTOPILOT_TYPES,
    MavlinkStatus,
)
from companion.autopilot.mavlink_port import (
    ANCILLARY_SIZE,
    DROPS,
    SO_RXQ_OVFL,
    TIMESPEC,
    UDP_MAX,
    readable,
)
from companion.core.frames import ned_attitude_to_ctrl
from companion.core.measurements import (
    BATTERY_CRITICAL,
    BATTERY_EMERGENCY,
    BATTERY_FAILED,
    BATTERY_LOW,
    BATTERY_OK,
    BATTERY_UNKNOWN,
    AttitudeSample,
    BatterySample,
    worst_battery,
)
from companion.io import rx_stamps
from companion.mavlink.codec import (
    HEADER_LEN,
    LAYOUTS,
    SIGNED,
    frame_header,
    hot_frame,
    next_frame,
)
from companion.mavlink.env import mavlink  # sets MAVLINK20 before pymavlink


def attitude_sample(t: float, values: tuple) -> AttitudeSample:
    """ATTITUDE's wire values ``(time_boot_ms, roll, pitch, yaw, rollspeed, pitchspeed,
    yawspeed)`` (FRD in NED) as the controller's sample at time ``t``."""
    _, roll, pitch, yaw, p, q, r = values
    return AttitudeSample(t, *ned_attitude_to_ctrl(roll, pitch, yaw, p, q, r))


#: MAV_PARAM_TYPE -> the struct format of an integer sent bytewise in PARAM_VALUE's float field
_BYTEWISE = {
    mavlink.MAV_PARAM_TYPE_UINT8: "<B", mavlink.MAV_PARAM_TYPE_INT8: "<b",
    mavlink.MAV_PARAM_TYPE_UINT16: "<H", mavlink.MAV_PARAM_TYPE_INT16: "<h",
    mavlink.MAV_PARAM_TYPE_UINT32: "<I", mavlink.MAV_PARAM_TYPE_INT32: "<i",
}  # fmt: skip


def param_value(value: float, param_type: int) -> float:
    """PARAM_VALUE's ``param_value`` as the number it stands for.  PX4 encodes bytewise
    (MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE; mavlink.io, Parameter Protocol, "Parameter
    Encoding"): an integer parameter's bytes are copied into the float field, so INT32 5
    arrives as the float whose bits are 5; the value is read back from those bytes (little
    endian, the low bytes for the narrower types).  REAL32 and any other type: the float."""
    fmt = _BYTEWISE.get(param_type)
    if fmt is None:
        return float(value)
    raw = struct.pack("<f", value)
    return float(struct.unpack_from(fmt, raw)[0])


class LinkReceiver:
    """Receive and decode; the state it works on is :class:`AutopilotLink`'s."""

    def poll(self) -> list[AttitudeSample]:
        """Read and handle what is waiting, within the read budget (never blocks); returns
        the new attitude samples."""
        out: list[AttitudeSample] = []
        if self._conn is None:
            return out
        if self._udp:
            self._poll_udp(out)
        else:
            self._poll_stream(out)
        return out

    def _poll_stream(self, out: list[AttitudeSample]) -> None:
        """A serial (or TCP) link: up to ``link.read_budget_bytes`` bytes, framed across
        reads (:class:`~companion.mavlink.codec.StreamFramer`)."""
        recv = self._conn.recv if self._serial_fd is None else self._read_serial
        budget, size = self.cfg.read_budget_bytes, 0
        while size < budget:
            try:
                data = recv(min(4096, budget - size))
            except Exception as exc:
                self._drop_port(str(exc))
                return
            if not data:
                if size == 0 and self._serial_fd is not None and readable(self._serial_fd):
                    # readable but empty: a hung-up tty (unplugged USB), as pyserial judges it
                    self._drop_port("serial port returned no data (device disconnected?)")
                return
            size += len(data)
            buf, spans = self._framer.feed(data)
            for start, end in spans:
                self._frame(buf, start, end, out)
        self.counters.over_budget += 1

    def _read_serial(self, n: int) -> bytes:
        """What is waiting on the serial port (b"" if nothing), read from its non-blocking
        descriptor in one system call; pyserial's ``read`` adds a select and a timeout object.
        A raw tty with VMIN = 0 returns b"" both when nothing is waiting and when it has hung
        up; :meth:`poll` tells the two apart only when a poll finds nothing at all."""
        try:
            return os.read(self._serial_fd, n)
        except BlockingIOError:
            return b""

    def _poll_udp(self, out: list[AttitudeSample]) -> None:
        """A UDP link: up to ``link.read_budget_datagrams`` datagrams / ``read_budget_bytes``
        bytes (poll(2) asked before each read); a datagram from anyone but the locked peer is
        counted and dropped unread; each other is framed on its own, at its arrival time."""
        sock, waiting, cfg, c = self._conn.sock, self._waiting, self.cfg, self.counters
        n = size = 0
        try:
            while waiting(0):
                if n >= cfg.read_budget_datagrams or size >= cfg.read_budget_bytes:
                    c.over_budget += 1
                    break
                try:
                    data, ancillary, _flags, addr = sock.recvmsg(UDP_MAX, ANCILLARY_SIZE)
                except (BlockingIOError, InterruptedError):
                    break
                except ConnectionRefusedError:  # an ICMP error of an earlier send, consumed
                    continue
                n += 1
                size += len(data)
                self._rx_age_ns = self._ancillary(ancillary) if ancillary else 0
                if self._peer is not None and addr != self._peer:
                    c.foreign += 1
                    continue
                self._from = addr
                self._datagram(data, out)
        except OSError as exc:
            self._drop_port(str(exc))
        finally:
            c.datagrams += n
            self._rx_age_ns = 0

    def _ancillary(self, ancillary: list) -> int:
        """The age (ns) from a kernel receive stamp, 0 without one; counts the datagrams the
        kernel dropped from the full socket buffer (SO_RXQ_OVFL, cumulative per socket)."""
        age_ns = 0
        for level, kind, payload in ancillary:
            if level != socket.SOL_SOCKET:
                continue
            if kind == rx_stamps.SO_TIMESTAMPNS and len(payload) >= TIMESPEC.size:
                sec, nsec = TIMESPEC.unpack_from(payload)
                age_ns = max(0, time.time_ns() - (sec * 1_000_000_000 + nsec))
            elif kind == SO_RXQ_OVFL and len(payload) >= DROPS.size:
                drops = DROPS.unpack_from(payload)[0]
                if drops > self._socket_drops:
                    self.counters.kernel_dropped += drops - self._socket_drops
                    self._socket_drops = drops
        return age_ns

    def _arrival(self) -> float:
        """The service time at which the message being handled arrived."""
        return self.clock.now() - self._rx_age_ns * 1e-9

    def _datagram(self, data: bytes, out: list[AttitudeSample]) -> None:
        """Every valid frame of one UDP datagram; one ending inside a frame is truncated.

        A valid unsigned ATTITUDE where a frame starts is taken at once
        (:func:`~companion.mavlink.codec.hot_frame`: its CRC checked once), while signing is
        off; anything else is framed by :func:`~companion.mavlink.codec.next_frame`."""
        i, n, c = 0, len(data), self.counters
        fast = self._conn.mav.signing.secret_key is None
        while i < n:
            hot = hot_frame(data, i) if fast else None
            if hot is not None and hot[0] is _ATTITUDE:
                _, values, _, sysid, compid, end = hot
                if self._accept(sysid, compid, data if end - i == n else data[i:end], _ATTITUDE_ID):
                    self._attitude(values, out)
                i = end
                continue
            start, end = next_frame(data, i, c)
            if end < 0:
                if start < n:
                    c.truncated += 1
                return
            self._frame(data, start, end, out)
            i = end

    def _frame(self, data: bytes, start: int, end: int, out: list[AttitudeSample]) -> None:
        """One valid frame (:func:`~companion.mavlink.codec.next_frame`) at ``data[start:end]``:
        an unsigned ATTITUDE straight from its wire values while signing is off, anything
        else decoded by pymavlink (which checks the signature when signing is on)."""
        plen, incompat, sysid, compid, msgid = frame_header(data, start)
        frame = data if start == 0 and end == len(data) else data[start:end]
        mav = self._conn.mav
        if (
            msgid == _ATTITUDE_ID
            and not incompat
            and plen <= _ATTITUDE.size
            and mav.signing.secret_key is None
        ):
            if self._accept(sysid, compid, frame, msgid):
                self._attitude(_ATTITUDE.values(data, start + HEADER_LEN, plen), out)
            return
        try:
            msg = mav.decode(bytearray(frame))
        except Exception as exc:  # MAVError, or a decoder bug: it must not take the loop down
            c = self.counters
            if getattr(exc, "message", None) != _REFUSED_SIGNATURE:
                c.bad_data += 1
            elif incompat & SIGNED:
                c.bad_signature += 1
            else:
                c.unsigned += 1
            return
        if self._accept(sysid, compid, frame, msgid):
            handler = _HANDLERS.get(msgid)
            if handler is not None:
                handler(self, msg, out)

    def _accept(self, sysid: int, compid: int, frame: bytes, msgid: int) -> bool:
        """Log and count a valid frame; True if it is the autopilot's to use: its ids, and on
        UDP the locked peer's (before the lock only a HEARTBEAT, which may lock it)."""
        if self._tlog is not None:
            self._tlog.write(frame)
        c = self.counters
        c.received += 1
        if sysid != self.cfg.target_system:
            c.other_system += 1
            return False
        if compid != self.cfg.target_component:
            c.other_component += 1
            return False
        if self._udp and self._peer is None:
            if msgid != _HEARTBEAT_ID:
                c.unlocked += 1
                return False
            return True  # _on_heartbeat decides
        self._alive()
        return True

    def _alive(self) -> None:
        """A valid frame of the autopilot arrived: the link is alive."""
        st = self.status
        st.last_frame_t = max(st.last_frame_t, self._arrival())
        st.last_frame_wall = time.monotonic() - self._rx_age_ns * 1e-9

    def _on_heartbeat(self, msg: Any, out: list[AttitudeSample]) -> None:
        if msg.autopilot not in AUTOPILOT_TYPES:
            self.counters.not_autopilot += 1
            return
        if self._udp and self._peer is None:
            self._lock(self._from)
            self._alive()
        st = self.status
        armed = bool(msg.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
        if st.heartbeats and (armed != st.armed or msg.custom_mode != st.custom_mode):
            self.events.append(AutopilotEvent("mode", f"autopilot now {_describe(msg)}"))
        st.heartbeats += 1
        st.armed = armed
        st.base_mode = msg.base_mode
        st.set_mode(msg.custom_mode)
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
            at = f" from {st.peer}" if st.peer else ""
            self.events.append(
                AutopilotEvent("connected", f"autopilot heartbeat{at}: {st.describe()}")
            )
            self.request_streams()

    def _attitude(self, values: tuple, out: list[AttitudeSample]) -> None:
        """ATTITUDE's wire values (see :func:`attitude_sample`) -> a stamped sample in ``out``."""
        # NaN / infinity propagate through the sum (float32 fields: it cannot overflow)
        time_boot_ms, roll, pitch, yaw, p, q, r = values
        if not math.isfinite(roll + pitch + yaw + p + q + r):
            self.counters.bad_attitude += 1
            return
        t_msg = time_boot_ms * 1e-3
        self.clock.observe(t_msg)
        st = self.status
        if self.clock.lockstep:  # the frames before it carried the time before it
            st.last_frame_t = max(st.last_frame_t, self.clock.now())
        if self._heartbeat_unstamped:
            self._heartbeat_unstamped = False
            st.last_heartbeat_t = max(st.last_heartbeat_t, self.clock.now())
        age_ns = self._rx_age_ns
        if self._boot_arrivals is not None:  # serial, read late: from the autopilot's clock
            now = self.clock.now()
            t = self._boot_arrivals.arrival(t_msg, now)
            age_ns = round((now - t) * 1e9)
        elif age_ns:
            t = self._arrival()
        else:
            t = self.clock.stamp(t_msg)
        last_ms, last_t = self._last_attitude
        if time_boot_ms > last_ms and t <= last_t:
            # a burst (an autopilot catching up): arrival stamps that mix the kernel's wall
            # clock with the service's monotonic one can tie or cross by microseconds; the
            # newer sample stays the newer one
            t = last_t + 1e-6
        self._last_attitude = (time_boot_ms, t)
        self.last_attitude_ns = time.perf_counter_ns() - age_ns
        out.append(attitude_sample(t, values))

    def _on_attitude(self, msg: Any, out: list[AttitudeSample]) -> None:
        values = (msg.time_boot_ms, msg.roll, msg.pitch, msg.yaw,
                  msg.rollspeed, msg.pitchspeed, msg.yawspeed)  # fmt: skip
        self._attitude(values, out)

    def _on_ack(self, msg: Any, out: list[AttitudeSample]) -> None:
        """COMMAND_ACK: the answer to this link's command only when addressed to this link's
        system and component (as PX4 addresses each ack to the command's sender; 0: not said,
        MAVLink 1); an ack for another sender on the same link is counted (``foreign_acks``)
        and changes nothing."""
        to_sys, to_comp = getattr(msg, "target_system", 0), getattr(msg, "target_component", 0)
        if to_sys not in (0, self.cfg.system_id) or to_comp not in (0, self.cfg.component_id):
            self.counters.foreign_acks += 1
            return
        self.acks[msg.command] = CommandAck(msg.command, msg.result, self.clock.now())
        self._pending.pop(msg.command, None)
        params = self._requested.get(msg.command)
        if msg.result == mavlink.MAV_RESULT_ACCEPTED and params is not None:
            # the next HEARTBEAT confirms; until then the ACK is the newest word
            if msg.command == mavlink.MAV_CMD_COMPONENT_ARM_DISARM:
                self.status.armed = params[0] > 0.5
            elif msg.command == mavlink.MAV_CMD_DO_SET_MODE:
                self.status.set_mode(int(params[1]) << 16)
        self.events.append(
            AutopilotEvent("ack", f"command {msg.command}: result {msg.result}", msg.command)
        )
        why = None if params is None else refusal(msg.command, msg.result, params)
        if why is not None:  # of a command this link sent
            self.events.append(AutopilotEvent("refused", why, msg.command))

    def _on_actuator_outputs(self, msg: Any, out: list[AttitudeSample]) -> None:
        """ACTUATOR_OUTPUT_STATUS: kept (PWM us of the first ``active`` outputs) while watched."""
        if self._watched_outputs == msg.get_msgId():
            n = min(int(msg.active), len(msg.actuator))
            self._outputs.append(MotorOutputs(self._arrival(), tuple(msg.actuator[:n])))

    def _on_servo_outputs(self, msg: Any, out: list[AttitudeSample]) -> None:
        """SERVO_OUTPUT_RAW (port 0, outputs 1-8): kept while watched; 0 us is an unused
        output."""
        if self._watched_outputs == msg.get_msgId() and msg.port == 0:
            pwm = [float(getattr(msg, f"servo{i}_raw")) for i in range(1, 9)]
            while pwm and pwm[-1] == 0.0:
                pwm.pop()
            self._outputs.append(MotorOutputs(self._arrival(), tuple(pwm)))

    def _on_ext_state(self, msg: Any, out: list[AttitudeSample]) -> None:
        self.status.landed_state = msg.landed_state

    def _on_battery_status(self, msg: Any, out: list[AttitudeSample]) -> None:
        """BATTERY_STATUS of each battery id (PX4 sets ``charge_state`` from its
        battery_status.warning): ``status.battery`` the worst of them, its level and figures.
        A message with neither a voltage nor a remaining charge (PX4's of a disconnected
        instance) is left out."""
        cells = [v for v in msg.voltages if v != 0xFFFF]
        cells += [v for v in getattr(msg, "voltages_ext", ()) if 0 < v != 0xFFFF]  # cells 11-14
        known = 0 <= msg.battery_remaining <= 100
        if not cells and not known:  # PX4's message of a disconnected battery instance
            return
        self._batteries[msg.id] = BatterySample(
            self._arrival(),
            _CHARGE_STATES.get(getattr(msg, "charge_state", 0), BATTERY_UNKNOWN),
            msg.battery_remaining / 100.0 if known else math.nan,
            sum(cells) / 1000.0 if cells else math.nan,
        )
        self.status.battery = worst_battery(self._batteries)

    def _on_param_value(self, msg: Any, out: list[AttitudeSample]) -> None:
        name = msg.param_id if isinstance(msg.param_id, str) else bytes(msg.param_id).decode()
        name = name.rstrip("\x00")
        value = param_value(msg.param_value, msg.param_type)
        self.events.append(AutopilotEvent("param", name, value))

    def _on_statustext(self, msg: Any, out: list[AttitudeSample]) -> None:
        text = msg.text if isinstance(msg.text, str) else bytes(msg.text).decode(errors="replace")
        self.events.append(AutopilotEvent("statustext", text.rstrip("\x00")))


def _describe(msg: Any) -> str:
    st = MavlinkStatus(
        armed=bool(msg.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED),
        custom_mode=msg.custom_mode,
        system_status=msg.system_status,
    )
    return st.describe()


_ATTITUDE_ID = mavlink.MAVLINK_MSG_ID_ATTITUDE
_ATTITUDE = LAYOUTS[_ATTITUDE_ID]
_HEARTBEAT_ID = mavlink.MAVLINK_MSG_ID_HEARTBEAT
_REFUSED_SIGNATURE = "Invalid signature"  # pymavlink's MAVError when the callback refuses
assert mavlink.MAVLink_attitude_message.ordered_fieldnames == [
    "time_boot_ms", "roll", "pitch", "yaw", "rollspeed", "pitchspeed", "yawspeed",
], "ATTITUDE's wire order, as _attitude unpacks it"  # fmt: skip

_HANDLERS = {
    mavlink.MAVLINK_MSG_ID_HEARTBEAT: LinkReceiver._on_heartbeat,
    mavlink.MAVLINK_MSG_ID_ATTITUDE: LinkReceiver._on_attitude,
    mavlink.MAVLINK_MSG_ID_COMMAND_ACK: LinkReceiver._on_ack,
    mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: LinkReceiver._on_ext_state,
    mavlink.MAVLINK_MSG_ID_STATUSTEXT: LinkReceiver._on_statustext,
    mavlink.MAVLINK_MSG_ID_ACTUATOR_OUTPUT_STATUS: LinkReceiver._on_actuator_outputs,
    mavlink.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW: LinkReceiver._on_servo_outputs,
    mavlink.MAVLINK_MSG_ID_PARAM_VALUE: LinkReceiver._on_param_value,
    mavlink.MAVLINK_MSG_ID_BATTERY_STATUS: LinkReceiver._on_battery_status,
}
#: MAV_BATTERY_CHARGE_STATE -> PX4's warning level (0 undefined: unknown; charging: ok)
_CHARGE_STATES = {
    mavlink.MAV_BATTERY_CHARGE_STATE_OK: BATTERY_OK,
    mavlink.MAV_BATTERY_CHARGE_STATE_LOW: BATTERY_LOW,
    mavlink.MAV_BATTERY_CHARGE_STATE_CRITICAL: BATTERY_CRITICAL,
    mavlink.MAV_BATTERY_CHARGE_STATE_EMERGENCY: BATTERY_EMERGENCY,
    mavlink.MAV_BATTERY_CHARGE_STATE_FAILED: BATTERY_FAILED,
    mavlink.MAV_BATTERY_CHARGE_STATE_UNHEALTHY: BATTERY_FAILED,
    mavlink.MAV_BATTERY_CHARGE_STATE_CHARGING: BATTERY_OK,
}
#: The messages of the autopilot the link acts on (with signing on, never accepted unsigned).
HANDLED_MESSAGES = frozenset(_HANDLERS)
