"""``ground mocap-relay``: the paper's ground computer, motion capture -> ATT_POS_MOCAP over UDP.

Rigid-body poses come from the ``motioncapture`` package (libmotioncapture: OptiTrack, Vicon,
Qualisys, VRPN, ... and a ``mock`` backend) and leave as MAVLink 2 ATT_POS_MOCAP from
(sysid 255, compid 197), one datagram per mocap frame (optionally capped by ``max_rate``).

Frames.  A mocap system streams its own world frame.  :class:`AxisMap` says which (signed) mocap
axis is north, east and down; the same map applies to the rigid body's local axes, so a body
defined in the mocap software while the vehicle sat level facing the mocap's "north" axis
becomes FRD.  Presets: ``zup`` (mocap x north, y west, z up -- the controller's own world frame)
-> ``x,-y,-z``; ``yup`` (OptiTrack Motive's default: x north, y up, z east) -> ``x,z,-y``; or
any proper signed permutation such as ``-z,x,-y``.  A reflection (determinant -1) is refused: it
cannot carry an attitude.

Freshness.  A body is relayed only when the frame contains it with finite values.  A missing
body, a non-finite (occluded) pose, or -- with ``max_repeats`` > 0 -- a pose repeated bit for
bit for more than ``max_repeats`` frames (a frozen stream) is not sent and is counted, so the
companion's own mocap timeout sees the gap and fails safe instead of flying on a stale pose.
The stats line shows frame and send rates, and every reason for not sending.
"""

from __future__ import annotations

import math
import socket
import threading
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

from companion.core.frames import AxisMap, Quat, Vec3, pose_to_ned
from companion.mavlink.env import mavlink

MOCAP_SYSID = 255
MOCAP_COMPID = 197  # MAV_COMP_ID_VISUAL_INERTIAL_ODOMETRY


def finite_pose(position: Sequence[float], q: Sequence[float]) -> bool:
    vals = [*position, *q]
    return len(vals) == 7 and all(math.isfinite(float(v)) for v in vals) and any(q)


def encode_att_pos_mocap(mav: Any, time_usec: int, pos_ned: Vec3, q_ned: Quat) -> bytes:
    """One ATT_POS_MOCAP frame (covariance unknown: first element NaN, as MAVLink specifies)."""
    cov = [math.nan] + [0.0] * 20
    msg = mavlink.MAVLink_att_pos_mocap_message(time_usec, list(q_ned), *pos_ned, covariance=cov)
    return msg.pack(mav)


def new_mavlink() -> Any:
    return mavlink.MAVLink(None, srcSystem=MOCAP_SYSID, srcComponent=MOCAP_COMPID)


# -- sources --------------------------------------------------------------------------------------
Frame = tuple[float, Mapping[str, tuple[Sequence[float], Quat]]]


def motioncapture_frames(backend: str, options: Mapping[str, str]) -> Iterator[Frame]:
    """Connect now (errors surface here) and return the frames of
    ``motioncapture.connect(backend, options)``: (monotonic time, bodies)."""
    import motioncapture

    return _frames(motioncapture.connect(backend, dict(options)))


def _frames(mc: Any) -> Iterator[Frame]:
    while True:
        mc.waitForNextFrame()
        t = time.monotonic()
        bodies = {}
        for name, rb in mc.rigidBodies.items():
            r = rb.rotation
            bodies[name] = (tuple(float(v) for v in rb.position), (r.w, r.x, r.y, r.z))
        yield t, bodies


def parse_options(items: Sequence[str]) -> dict[str, str]:
    """``key=value`` pairs for ``motioncapture.connect`` (e.g. ``hostname=10.0.0.2``)."""
    out = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise ValueError(f"option {item!r}: expected KEY=VALUE")
        out[key.strip()] = value.strip()
    return out


def parse_target(text: str, option: str = "--to") -> tuple[str, int]:
    """``HOST:PORT`` of the companion's mocap input -> (host, port 1-65535); ValueError
    naming ``option`` and what is wrong."""
    host, sep, port = text.rpartition(":")
    if not sep or not host or not port.isdigit() or not 1 <= int(port) <= 65535:
        raise ValueError(f"{option} {text!r}: expected HOST:PORT with a port 1-65535, "
                         "e.g. 127.0.0.1:14600")  # fmt: skip
    return host, int(port)


# -- the relay ------------------------------------------------------------------------------------
@dataclass
class RelayStats:
    frames: int = 0
    sent: int = 0
    missing: int = 0
    invalid: int = 0
    frozen: int = 0
    rate_limited: int = 0
    send_errors: int = 0
    last_frame: float | None = None
    last_sent: float | None = None
    source_error: str = ""  # why the mocap source stopped, if it failed
    _window: list = field(default_factory=lambda: [time.monotonic(), 0, 0])

    def line(self, now: float) -> str:
        """``frames 100.0/s sent 100.0/s missing 0 ... last sent 0.010 s ago`` (rates since
        the previous line)."""
        t0, f0, s0 = self._window
        dt = max(now - t0, 1e-9)
        fr, sr = (self.frames - f0) / dt, (self.sent - s0) / dt
        self._window[:] = [now, self.frames, self.sent]
        age = "never" if self.last_sent is None else f"{now - self.last_sent:.3f} s ago"
        return (
            f"frames {fr:6.1f}/s sent {sr:6.1f}/s  missing {self.missing} invalid {self.invalid} "
            f"frozen {self.frozen} send-errors {self.send_errors}  last sent {age}"
        )


@dataclass
class MocapRelay:
    """Relays one rigid body's pose, frame by frame, to ``target`` (HOST, PORT) over UDP."""

    body: str
    target: tuple[str, int]
    axes: AxisMap
    max_rate: float = 0.0  # Hz; 0: every frame
    max_repeats: int = 0  # > 0: a pose repeated more often than this is stale
    stats: RelayStats = field(default_factory=RelayStats)

    def __post_init__(self) -> None:
        self.mav = new_mavlink()
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._last_pose: tuple | None = None
        self._repeats = 0
        self._last_usec = 0

    def close(self) -> None:
        self.sock.close()

    def datagram(
        self, t: float, bodies: Mapping[str, tuple[Sequence[float], Quat]]
    ) -> bytes | None:
        """The datagram for one frame, or None (with the reason counted) if not fresh."""
        st = self.stats
        st.frames += 1
        st.last_frame = t
        pose = bodies.get(self.body)
        if pose is None:
            st.missing += 1
            return None
        position, q = pose
        if not finite_pose(position, q):
            st.invalid += 1
            return None
        key = (tuple(position), tuple(q))
        self._repeats = self._repeats + 1 if key == self._last_pose else 0
        self._last_pose = key
        if self.max_repeats and self._repeats > self.max_repeats:
            st.frozen += 1
            return None
        if (
            self.max_rate > 0
            and st.last_sent is not None
            and t - st.last_sent < 0.95 / self.max_rate
        ):
            st.rate_limited += 1
            return None
        usec = max(int(t * 1e6), self._last_usec + 1)  # strictly increasing
        self._last_usec = usec
        pos_ned, q_ned = pose_to_ned(self.axes, position, q)
        return encode_att_pos_mocap(self.mav, usec, pos_ned, q_ned)

    def handle(self, t: float, bodies: Mapping[str, tuple[Sequence[float], Quat]]) -> bool:
        data = self.datagram(t, bodies)
        if data is None:
            return False
        try:
            self.sock.sendto(data, self.target)
        except OSError:
            self.stats.send_errors += 1
            return False
        self.stats.sent += 1
        self.stats.last_sent = t
        return True

    def run(
        self,
        frames: Iterator[Frame],
        stop: threading.Event,
        report: Callable[[str], None] | None = None,
        report_every: float = 1.0,
    ) -> RelayStats:
        """Relay until ``stop`` is set or the source ends; a stats line every ``report_every``.

        The source is read on a helper thread so that a mocap system that stops sending (a
        blocked ``waitForNextFrame``) still leaves the stats visible.  If the source (or the
        relaying of a frame) raises, the relay stops and ``stats.source_error`` says why."""
        lock = threading.Lock()

        def pump() -> None:
            try:
                for t, bodies in frames:
                    if stop.is_set():
                        break
                    with lock:
                        self.handle(t, bodies)
            except Exception as exc:  # the thread's end must reach the main loop
                self.stats.source_error = f"{type(exc).__name__}: {exc}"
            finally:
                stop.set()

        reader = threading.Thread(target=pump, name="mocap-source", daemon=True)
        reader.start()
        next_report = time.monotonic() + report_every
        while not stop.wait(0.05):
            now = time.monotonic()
            if report is not None and now >= next_report:
                with lock:
                    report(self.stats.line(now))
                next_report = now + report_every
        reader.join(timeout=1.0)
        if report is not None:
            report(self.stats.line(time.monotonic()))
        return self.stats
