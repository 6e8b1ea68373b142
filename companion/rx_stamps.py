"""Kernel receive timestamps for UDP sockets read late (``SO_TIMESTAMPNS``, Linux).

In realtime the service wakes once per control cycle and drains its sockets at the deadline
instead of waking for every datagram (:mod:`companion.service`).  A datagram read there may have
waited up to a period, so its arrival time is the kernel's receive stamp, not the time of the
read: :func:`recv_stamped` returns the datagram with its age (ns since it arrived), which the
link and the mocap receiver subtract from the service clock's "now".

Where the option is missing (not Linux), :func:`enable` returns False and the service keeps
waking for every datagram, stamping at receipt as before.

A serial port has no receive stamps.  Read late, its messages get their arrival times from the
autopilot's own clock instead (:class:`BootClockArrivals`): ATTITUDE carries ``time_boot_ms``,
and the autopilot's clock maps onto the service's through the smallest delay seen between a
message's boot time and its read.
"""

from __future__ import annotations

import math
import select
import socket
import struct
import sys
import time
from dataclasses import dataclass

SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35)  # Linux; SCM_TIMESTAMPNS is the same
_TIMESPEC = struct.Struct("@qq")  # struct timespec on 64-bit Linux
_ANCILLARY = socket.CMSG_SPACE(_TIMESPEC.size) if hasattr(socket, "CMSG_SPACE") else 0


def enable(sock: socket.socket) -> bool:
    """Ask for receive timestamps on ``sock``; False where the system has none."""
    if not sys.platform.startswith("linux") or not _ANCILLARY:
        return False
    try:
        sock.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)
    except OSError:
        return False
    return True


def waiting(sock: socket.socket) -> select.poll:
    """A ``poll`` object on ``sock``: ``waiting(sock).poll(0)`` is empty when no datagram is
    waiting.  The drain loops ask it before each read instead of reading until EAGAIN, whose
    exception costs more than the extra system call on a cycle's cold caches."""
    poller = select.poll()
    poller.register(sock.fileno(), select.POLLIN)
    return poller


def recv_stamped(sock: socket.socket, bufsize: int) -> tuple[bytes, object, int]:
    """One datagram from a non-blocking ``sock`` (:func:`enable` d): (data, sender, age in ns).

    The age is the wall time since the kernel received it (0 if it carried no stamp); raises
    what ``recvfrom`` raises (BlockingIOError when nothing is waiting)."""
    data, ancillary, _flags, addr = sock.recvmsg(bufsize, _ANCILLARY)
    for level, kind, payload in ancillary:
        if level == socket.SOL_SOCKET and kind == SO_TIMESTAMPNS and len(payload) >= 16:
            sec, nsec = _TIMESPEC.unpack_from(payload)
            return data, addr, max(0, time.time_ns() - (sec * 1_000_000_000 + nsec))
    return data, addr, 0


@dataclass
class BootClockArrivals:
    """Arrival times of messages read late from a link without receive stamps (serial), from
    the autopilot's boot time: ``arrival = boot_s + offset``, capped at the time of the read.

    ``offset`` estimates (service time - autopilot boot time) at arrival as the smallest
    ``read_t - boot_s`` seen: each read adds the message's transport delay plus how long it
    waited for the read.  Of a 100 Hz stream read at 50 Hz deadlines every other message waits
    less than one stream period, so an arrival is placed at most that late (10 ms; less as the
    two clocks' phases drift past each other), never after the read, and the intervals between
    arrivals are the autopilot's own, exactly -- what integrating the gyro's yaw rate needs,
    where stamping at the read would give two samples of one read the same time.  The minimum
    is taken over windows of ``window_s`` and the smaller of the current and the previous
    window is used, so a drift between the clocks (ppm) is followed.  An autopilot clock that
    goes back (a reboot) starts the estimate over; the first sample's arrival is its read time.
    """

    window_s: float = 5.0
    reboot_s: float = 1.0  # boot time this far backwards: the autopilot restarted
    _best: float = math.inf  # min(read_t - boot_s) in this window
    _previous: float = math.inf  # ... in the previous window
    _window_end: float = -math.inf
    _last_boot: float = -math.inf

    def arrival(self, boot_s: float, read_t: float) -> float:
        """The service time at which a message stamped ``boot_s`` (autopilot) and read at
        ``read_t`` (service clock) arrived."""
        if boot_s < self._last_boot - self.reboot_s:
            self.reset()
        self._last_boot = boot_s
        offset = read_t - boot_s
        if read_t >= self._window_end:
            self._previous, self._best = self._best, offset
            self._window_end = read_t + self.window_s
        elif offset < self._best:
            self._best = offset
        return min(boot_s + min(self._best, self._previous), read_t)

    def reset(self) -> None:
        self._best = self._previous = math.inf
        self._window_end = self._last_boot = -math.inf
