"""Kernel receive timestamps for UDP sockets read late (``SO_TIMESTAMPNS``, Linux).

In realtime the service wakes once per control cycle and drains its sockets at the deadline
instead of waking for every datagram (:mod:`companion.service`).  A datagram read there may have
waited up to a period, so its arrival time is the kernel's receive stamp, not the time of the
read: :func:`recv_stamped` returns the datagram with its age (ns since it arrived), which the
link and the mocap receiver subtract from the service clock's "now".

Where the option is missing (not Linux), :func:`enable` returns False and the service keeps
waking for every datagram, stamping at receipt as before.
"""

from __future__ import annotations

import socket
import struct
import sys
import time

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
