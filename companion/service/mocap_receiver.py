"""Motion-capture input: ATT_POS_MOCAP / VISION_POSITION_ESTIMATE datagrams on their own socket.

The ground computer (or ``sitl serve``'s emitter) sends one MAVLink 2 frame per UDP datagram to
``mocap.listen``.  :meth:`MocapReceiver.poll` drains the socket without blocking and returns the
accepted positions, converted NED -> the controller's (north, west, up) by
:mod:`companion.core.frames`, each at the time its sender stamped it, mapped onto the service clock,
minus ``mocap.latency``.

**What the receiver trusts, and why.**

* The source address, and nothing else about the sender: a datagram from an address not in
  ``mocap.allowed_sources`` is dropped.  MAVLink's sysid/compid are not checked (anyone can
  write them) and the stream is not signed, so every allowed source is taken to be the one
  mocap sender, with one clock.
* The frame's integrity (CRC, length, message type) and plausibility: finite values within
  ``mocap.max_position``.  A valid-looking frame is still only a claim.
* The sender's clock as a *clock*, not each stamp in it.  ``time_usec`` (``usec``) gives the
  sample's place in the stream: a burst of datagrams, or several read in one drain of the
  socket, keeps the sender's spacing instead of the microseconds between their arrivals.  The
  sender clock is mapped onto the service clock by the smallest delay seen between a stamp
  and its arrival (:class:`~companion.io.rx_stamps.SenderClock`, the mechanism
  :class:`~companion.io.rx_stamps.BootClockArrivals` applies to the autopilot's ATTITUDE), so the
  mapping follows drift, ignores arrival jitter, and is never ahead of the arrival itself
  (with ``kernel_stamps``: the kernel's receive stamp, :mod:`companion.io.rx_stamps`; without:
  the time of the read).  A stamp that does not fit that clock -- in the future
  (``clock_ahead``), far in the past (``clock_behind``), or not after the newest one learnt
  (``out_of_order``) -- is refused and cannot move the clock, so one bad frame costs one
  frame.  The clock learns only from frames that also continue the stream's position (within
  :func:`companion.core.estimator.within_reach` of the previous one): a forged stamp that happens
  to fit is passed on for the filter to judge, but moves nothing.  A sender that really
  restarted its clock is followed once a few frames agree on the new one in time and position
  and the old one has gone silent (``clock_resyncs``, logged at most once a second).
* Not the position: the flight core's filter (:class:`companion.core.estimator.PositionFilter`)
  gates every sample against what the vehicle can physically have done since the last one.

A forger on an allowed address can still send frames: random or replayed stamps are refused
here, implausible positions there, each counted; a flood that drowns the real stream makes it
stale, and the flight core's mocap-stale failsafe (blind descent) applies.  One who knows both
the sender's clock and where the vehicle is cannot be told from the real sender (docs/mocap.md).

Every rejected datagram is counted per reason (:class:`MocapCounters`): a source address not in
``mocap.allowed_sources``, oversized (> ``mocap.max_datagram``), undecodable (no valid frame, a
CRC error, or bytes left over), a message type that is not a position, NaN/inf, absurd values
(|coordinate| > ``mocap.max_position``), and the three clock reasons above.  Of positions that
land on the same service time (the clock's cap at the arrival) only the newest is returned
(``superseded`` counts the others).
"""

from __future__ import annotations

import errno
import logging
import math
import socket
from dataclasses import dataclass, fields
from typing import Any

from companion.core.config_loader import check_positive, host_port
from companion.core.errors import ConfigError
from companion.core.estimator import within_reach
from companion.core.frames import ned_to_ctrl
from companion.core.measurements import PositionSample
from companion.io import rx_stamps
from companion.io.instance import bind_udp
from companion.io.rx_stamps import SenderClock
from companion.mavlink.codec import LAYOUTS, ScanCounters, hot_frame, next_frame
from companion.mavlink.env import mavlink  # sets MAVLINK20 before pymavlink


@dataclass(frozen=True)
class MocapConfig:
    """Motion-capture input: ATT_POS_MOCAP or VISION_POSITION_ESTIMATE datagrams over UDP."""

    listen: str = "127.0.0.1:14600"
    allowed_sources: tuple[str, ...] = ("127.0.0.1",)
    latency: float = 0.010  # s, subtracted from the arrival time
    max_datagram: int = 280  # bytes; MAVLink 2 frames are at most 280
    max_position: float = 100.0  # m; a larger |coordinate| is absurd and rejected

    def validate(self, prefix: str = "mocap") -> None:
        host_port(f"{prefix}.listen", self.listen)
        if not self.allowed_sources:
            raise ConfigError(f"{prefix}.allowed_sources", "must list at least one source address")
        if not all(isinstance(h, str) and h.strip() for h in self.allowed_sources):
            raise ConfigError(f"{prefix}.allowed_sources", "an empty address (it would match no "
                              f"sender): {list(self.allowed_sources)!r}")  # fmt: skip
        if not (0.0 <= self.latency < 1.0):
            raise ConfigError(f"{prefix}.latency", f"must be in [0, 1) s, got {self.latency}")
        check_positive(f"{prefix}.max_position", self.max_position)
        if not (20 <= self.max_datagram <= 65507):
            raise ConfigError(
                f"{prefix}.max_datagram", f"must be in 20..65507, got {self.max_datagram}"
            )


log = logging.getLogger("companion.mocap")

#: the position messages, each with the field that carries its sender time (us)
STAMP_FIELDS = {"ATT_POS_MOCAP": "time_usec", "VISION_POSITION_ESTIMATE": "usec"}
POSITION_TYPES = tuple(STAMP_FIELDS)
MAX_DATAGRAMS_PER_POLL = 512
RECV_BUFFER = 65536


@dataclass
class MocapCounters:
    accepted: int = 0
    superseded: int = 0
    wrong_source: int = 0
    oversized: int = 0
    undecodable: int = 0
    wrong_type: int = 0
    non_finite: int = 0
    absurd: int = 0
    clock_ahead: int = 0
    clock_behind: int = 0
    out_of_order: int = 0
    clock_resyncs: int = 0  # not a rejection: the sender's clock restarted and was followed

    def rejected(self) -> dict[str, int]:
        return {
            f.name: getattr(self, f.name)
            for f in fields(self)
            if f.name not in ("accepted", "superseded", "clock_resyncs")
        }


#: A position: (sender time in us, NED x, y, z); None for a message that is not one.
NedPosition = tuple[int, float, float, float]

#: message id -> where (time, x) are in the wire values of the position messages (y, z follow x)
_POSITION_FIELDS = {
    layout.msgid: (layout.index(STAMP_FIELDS[layout.name]), layout.index("x"))
    for layout in LAYOUTS.values()
    if layout.name in POSITION_TYPES
}
assert all(
    (LAYOUTS[m].index("y"), LAYOUTS[m].index("z")) == (x + 1, x + 2)
    for m, (_, x) in _POSITION_FIELDS.items()
), "x, y, z follow one another on the wire"


def _decode(data: bytes) -> list[NedPosition | None] | None:
    """The frames of one datagram, each as its position (None: not a position message), or
    None if the datagram is not entirely valid MAVLink.

    Hot frames (:func:`companion.mavlink.codec.hot_frame`) give their position straight from
    the wire values; whatever is not one (anything else, or anything invalid) goes to a fresh
    pymavlink parser."""
    out: list[NedPosition | None] = []
    i = 0
    while (hot := hot_frame(data, i)) is not None:
        layout, values, end = hot[0], hot[1], hot[5]
        where = _POSITION_FIELDS.get(layout.msgid)
        if where is None:
            out.append(None)
        else:
            t, x = where
            out.append((values[t], values[x], values[x + 1], values[x + 2]))
        i = end
    if out and i == len(data):
        return out
    if not _whole_frames(data, i):
        return None  # junk never reaches pymavlink's per-byte parser
    parser = mavlink.MAVLink(None)
    parser.robust_parsing = True
    try:
        msgs = parser.parse_buffer(data[i:]) or []
    except Exception:
        return None
    bad = any(m.get_type() == "BAD_DATA" or m.get_type().startswith("UNKNOWN_") for m in msgs)
    if not msgs or parser.buf_len() > 0 or bad:
        return None
    return out + [_ned_position(m) for m in msgs]


def _whole_frames(data: bytes, i: int) -> bool:
    """``data[i:]`` is a sequence of valid MAVLink 2 frames, back to back, to its end
    (:func:`companion.mavlink.codec.next_frame`: known message id, whole, CRC right)."""
    n = len(data)
    if i >= n:
        return False
    while i < n:
        start, end = next_frame(data, i, ScanCounters())
        if start != i or end < 0:
            return False
        i = end
    return True


def _ned_position(msg: Any) -> NedPosition | None:
    """(sender time in us, NED x, y, z) of a pymavlink position message; None for another."""
    stamp = STAMP_FIELDS.get(msg.get_type())
    if stamp is None:
        return None
    return int(getattr(msg, stamp)), float(msg.x), float(msg.y), float(msg.z)


def _resolve(key: str, host: str) -> str:
    """The IPv4 address of ``host``; ConfigError naming ``key`` if it does not resolve."""
    try:
        return socket.gethostbyname(host)
    except (OSError, UnicodeError) as exc:
        why = getattr(exc, "strerror", None) or exc
        raise ConfigError(key, f"cannot resolve {host!r}: {why}") from None


def allowed_addresses(cfg: MocapConfig, prefix: str = "mocap") -> set[str]:
    """The addresses of ``allowed_sources``; ConfigError naming the key for a name that does
    not resolve."""
    return {_resolve(f"{prefix}.allowed_sources", h) for h in cfg.allowed_sources}


def bind_listen(sock: socket.socket, cfg: MocapConfig, port: int | None = None,
                prefix: str = "mocap") -> None:  # fmt: skip
    """Bind ``sock`` to ``listen`` (to ``port`` on its host instead when given: 0 probes the
    address alone) without address reuse (:func:`companion.io.instance.bind_udp`:
    :class:`~companion.io.instance.PortInUse` for a port another process holds); ConfigError
    naming the key for a host that does not resolve or is not an address of this machine."""
    key = f"{prefix}.listen"
    host, listen_port = host_port(key, cfg.listen)
    address = (_resolve(key, host), listen_port if port is None else port)
    try:
        bind_udp(sock, address, key)  # PortInUse is not an OSError: it passes through
    except OSError as exc:
        raise ConfigError(key, f"cannot listen on {host}: {exc.strerror or exc}") from None


def check_addresses(cfg: MocapConfig, prefix: str = "mocap") -> None:
    """What :class:`MocapReceiver` needs of this machine, without taking its port (a running
    companion may hold it): every allowed source resolves, ``listen`` is an address here."""
    allowed_addresses(cfg, prefix)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
        bind_listen(probe, cfg, 0, prefix)


class MocapReceiver:
    """A non-blocking UDP receiver of mocap positions; see the module docstring.  A source or
    listen address this machine cannot use is a ConfigError naming the key."""

    def __init__(self, cfg: MocapConfig, kernel_stamps: bool = False) -> None:
        self.cfg = cfg
        self.counters = MocapCounters()
        self._allowed = allowed_addresses(cfg)
        self.clock = SenderClock(continuity=within_reach)
        self._next_resync_log = -math.inf
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            bind_listen(self.sock, cfg)
        except BaseException:
            self.sock.close()
            raise
        self.sock.setblocking(False)
        self.address = self.sock.getsockname()
        #: arrival times from the kernel's receive stamps (False: the time of the read)
        self.kernel_stamps = kernel_stamps and rx_stamps.enable(self.sock)
        self._waiting = rx_stamps.waiting(self.sock).poll

    def fileno(self) -> int:
        return self.sock.fileno()

    def close(self) -> None:
        self.sock.close()

    def poll(self, now: float) -> list[PositionSample]:
        """Drain the socket; ``now`` is the arrival time on the service clock (with
        ``kernel_stamps``: the time now, each datagram arrived its kernel-measured age before)."""
        batch: list[tuple[bytes, str, float]] = []
        stamped = self.kernel_stamps
        arrival = now
        waiting = self._waiting
        for _ in range(MAX_DATAGRAMS_PER_POLL):
            if not waiting(0):
                break
            try:
                if stamped:
                    data, addr, age_ns = rx_stamps.recv_stamped(self.sock, RECV_BUFFER)
                    arrival = now - age_ns * 1e-9
                else:
                    data, addr = self.sock.recvfrom(RECV_BUFFER)
            except OSError as exc:
                if exc.errno in (errno.EAGAIN, errno.EWOULDBLOCK):
                    break
                if exc.errno == errno.ECONNREFUSED:
                    continue
                raise
            batch.append((data, addr[0], arrival))
        return self.receive(batch)

    def receive(self, batch: list[tuple[bytes, str, float]]) -> list[PositionSample]:
        """The positions of datagrams read together, each (data, source address, arrival time
        on the service clock), in the order read; of positions placed at the same time only
        the newest is kept (``superseded``)."""
        out: list[PositionSample] = []
        for data, source, arrival in batch:
            sample = self.accept(data, source, arrival)
            if sample is None:
                continue
            if out and out[-1].t == sample.t:
                out[-1] = sample
                self.counters.superseded += 1
            else:
                out.append(sample)
        return out

    def accept(self, data: bytes, source: str, now: float) -> PositionSample | None:
        """Check one datagram that arrived at ``now``; a position sample, or None with the
        reason counted."""
        c = self.counters
        if source not in self._allowed:
            c.wrong_source += 1
            return None
        if len(data) > self.cfg.max_datagram:
            c.oversized += 1
            return None
        msgs = _decode(data)
        if msgs is None:
            c.undecodable += 1
            return None
        sample = None
        for position in msgs:
            if position is None:
                c.wrong_type += 1
            else:
                sample = self._position(position, now) or sample
        return sample

    def _position(self, position: NedPosition, now: float) -> PositionSample | None:
        c = self.counters
        usec, x, y, z = position
        if not math.isfinite(x + y + z):  # NaN / infinity propagate (float32: cannot overflow)
            c.non_finite += 1
            return None
        if max(abs(x), abs(y), abs(z)) > self.cfg.max_position:
            c.absurd += 1
            return None
        clock = self.clock
        resyncs = clock.resyncs
        t, reason = clock.place(usec * 1e-6, now, (x, y, z))
        if t is None:
            setattr(c, reason, getattr(c, reason) + 1)
            return None
        if clock.resyncs != resyncs:
            c.clock_resyncs += 1
            if now >= self._next_resync_log:  # at most once a second
                self._next_resync_log = now + 1.0
                log.warning("mocap sender clock restarted (%d so far): following the new one",
                            c.clock_resyncs)  # fmt: skip
        c.accepted += 1
        x, y, z = ned_to_ctrl((x, y, z))
        return PositionSample(t - self.cfg.latency, x, y, z)
