"""The attacks and faults of the hostile suite, each a small object with counters.

* :class:`Stalls` -- SIGSTOP / SIGCONT of a process for a random 30-100 ms every ~2 s (a
  scheduling stall of the service);
* :class:`MocapRelay` -- sits between the SITL's mocap emitter and the companion: pass-through,
  bursts (everything held and released every N ms), one frame with a future ``time_usec``, or a
  copy of every real frame with a random ``time_usec`` (valid-looking frames from the allowed
  source);
* :class:`Flood` -- junk datagrams at a fixed rate to one UDP port;
* :class:`FanOut` -- empty datagrams from many source ports; counts what comes back to them;
* :class:`AttitudeSpoofer` -- in-range ATTITUDE claiming sysid 1 / compid 1 from another address;
* :func:`wrongly_signed` / :func:`unsigned_heartbeat` -- single frames for the signing attacks;
* :class:`SerialNoiseRelay` -- a pty between the SITL's pty and the companion that adds random
  bytes (2-13 kB/s) towards the companion;
* :func:`local_commands` -- a JSON command to every local command endpoint a process on the
  machine can find (the default UDP 127.0.0.1:14700 and whatever the default configuration
  names: a UDP address or a Unix socket path).

Every thread is a daemon and every object has ``close()``; random choices come from the
``numpy.random.Generator`` passed in, so a seed reproduces a run.  The stack runs each of them in
a process of its own (:class:`Remote`), as an attacker's or a relay's would be: in the harness's
process they would share one interpreter lock and delay one another by milliseconds.
"""

from __future__ import annotations

import contextlib
import json
import math
import multiprocessing
import os
import re
import select
import selectors
import signal
import socket
import threading
import time
import tty
from collections.abc import Callable
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

import numpy as np

from companion.mavlink.env import mavlink

DEFAULT_COMMAND_PORT = ("127.0.0.1", 14700)
SIGNING_EPOCH = 1420070400  # 1 January 2015, the MAVLink 2 signing timestamp's origin (s)


class _Thread:
    """A stoppable daemon thread around ``self._run``."""

    def __init__(self) -> None:
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def start(self):
        self._thread.start()
        return self

    def _run(self) -> None:  # pragma: no cover - overridden
        raise NotImplementedError

    def close(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=3.0)


# -- stalls ----------------------------------------------------------------------------------------
class Stalls(_Thread):
    """Stops ``pid`` (SIGSTOP) for a uniform random ``stall_ms`` range every ``every`` s (the
    first after a random phase), then SIGCONT; ``durations_ms`` records each stall."""

    def __init__(self, pid: int, rng: np.random.Generator, every: float = 2.0,
                 stall_ms: tuple[float, float] = (30.0, 100.0)) -> None:  # fmt: skip
        super().__init__()
        self.pid, self.rng, self.every, self.stall_ms = pid, rng, every, stall_ms
        self.durations_ms: list[float] = []

    def _run(self) -> None:
        next_t = time.monotonic() + self.rng.uniform(0.2, self.every)
        while not self._stop.wait(max(0.0, next_t - time.monotonic())):
            d = float(self.rng.uniform(*self.stall_ms)) / 1000.0
            try:
                os.kill(self.pid, signal.SIGSTOP)
            except ProcessLookupError:
                return
            t0 = time.monotonic()
            try:
                time.sleep(d)
            finally:
                with contextlib.suppress(ProcessLookupError):
                    os.kill(self.pid, signal.SIGCONT)
            self.durations_ms.append(1000.0 * (time.monotonic() - t0))
            next_t += self.every

    def close(self) -> None:
        super().close()
        with contextlib.suppress(ProcessLookupError):
            os.kill(self.pid, signal.SIGCONT)

    def counts(self) -> dict:
        d = self.durations_ms
        return {"stalls": len(d), "stall_ms_max": round(max(d), 1) if d else 0.0}


# -- mocap -----------------------------------------------------------------------------------------
class MocapRelay(_Thread):
    """Binds a free 127.0.0.1 port (:attr:`port`, the SITL's ``--mocap-target``) and forwards
    each datagram to ``127.0.0.1:dst_port`` from its own socket (so the companion sees one
    local source, as with a real mocap computer).  Modes (set while running):

    * :meth:`passthrough` -- forward at once;
    * :meth:`burst` -- hold everything and release it together every ``period`` s;
    * :meth:`future_frame` -- after the next real frame, one copy with ``time_usec`` ``jump`` s
      ahead;
    * :meth:`random_times` -- after every real frame a copy with a uniformly random
      ``time_usec`` in [0, 2^42) us;
    * :meth:`shift_times` -- every real frame forwarded with ``time_usec`` ``jump`` s later (a
      sender whose clock jumped; :meth:`passthrough` jumps it back).
    """

    def __init__(self, dst_port: int) -> None:
        super().__init__()
        self.rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.rx.bind(("127.0.0.1", 0))
        self.port = self.rx.getsockname()[1]
        self.tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.tx.bind(("127.0.0.1", 0))
        self.dst = ("127.0.0.1", dst_port)
        self._parser = mavlink.MAVLink(None)
        self._parser.robust_parsing = True
        self._encoder = mavlink.MAVLink(None, srcSystem=255, srcComponent=197)
        self._lock = threading.Lock()
        self._burst: float | None = None
        self._held: list[bytes] = []
        self._next_release = 0.0
        self._future_us: int | None = None
        self._random: np.random.Generator | None = None
        self._shift_us = 0
        self.forwarded = 0
        self.shifted = 0
        self.bursts = 0
        self.injected = 0
        self.start()

    def passthrough(self) -> None:
        with self._lock:
            self._burst, self._random, self._future_us, self._shift_us = None, None, None, 0
        self._release()

    def burst(self, period: float) -> None:
        with self._lock:
            self._burst = period
            self._next_release = time.monotonic() + period

    def future_frame(self, jump: float = 10.0) -> None:
        with self._lock:
            self._future_us = round(jump * 1e6)

    def random_times(self, rng: np.random.Generator) -> None:
        with self._lock:
            self._random = rng

    def shift_times(self, jump: float) -> None:
        with self._lock:
            self._shift_us = round(jump * 1e6)

    def _reencoded(self, msg, stamp: int) -> bytes:
        """``msg`` (an ATT_POS_MOCAP) again with ``time_usec`` ``stamp``, a valid CRC."""
        self._encoder.seq = (msg.get_seq() + 1) % 256
        return bytes(self._encoder.att_pos_mocap_encode(stamp, msg.q, msg.x, msg.y, msg.z)
                     .pack(self._encoder))  # fmt: skip

    def _position(self, data: bytes):
        msgs = self._parser.parse_buffer(data) or []
        return next((m for m in msgs if m.get_type() == "ATT_POS_MOCAP"), None)

    def _shifted(self, data: bytes) -> bytes:
        """``data`` as the current clock shift forwards it."""
        with self._lock:
            shift = self._shift_us
        msg = self._position(data) if shift else None
        if msg is None:
            return data
        self.shifted += 1
        return self._reencoded(msg, msg.time_usec + shift)

    def _send(self, data: bytes) -> None:
        with contextlib.suppress(OSError):
            self.tx.sendto(data, self.dst)
            self.forwarded += 1

    def _release(self) -> None:
        with self._lock:
            held, self._held = self._held, []
        if held:
            self.bursts += 1
        for data in held:
            self._send(data)

    def _extra(self, data: bytes) -> bytes | None:
        """The injected copy of ``data`` the current mode asks for (None: none)."""
        with self._lock:
            future, rng = self._future_us, self._random
            self._future_us = None
        if future is None and rng is None:
            return None
        msg = self._position(data)
        if msg is None:
            return None
        stamp = msg.time_usec + future if future is not None else int(rng.integers(0, 2**42))
        return self._reencoded(msg, stamp)

    def _run(self) -> None:
        while not self._stop.is_set():
            with self._lock:
                burst, due = self._burst, self._next_release
            timeout = 0.05 if burst is None else max(0.0, min(0.05, due - time.monotonic()))
            r, _, _ = select.select([self.rx], [], [], timeout)
            if r:
                try:
                    data, _ = self.rx.recvfrom(65536)
                except OSError:
                    continue
                data = self._shifted(data)
                extra = self._extra(data)
                if extra is not None:
                    self.injected += 1
                with self._lock:
                    holding = self._burst is not None
                    if holding:
                        self._held.append(data)
                        if extra is not None:
                            self._held.append(extra)
                if not holding:
                    self._send(data)
                    if extra is not None:
                        self._send(extra)
            if burst is not None and time.monotonic() >= due:
                with self._lock:
                    self._next_release = max(due + burst, time.monotonic())
                self._release()

    def close(self) -> None:
        super().close()
        self.rx.close()
        self.tx.close()


# -- floods ----------------------------------------------------------------------------------------
def junk(rng: np.random.Generator, max_len: int = 280) -> bytes:
    """Random bytes; a third of them start like a MAVLink 2 frame (0xFD) to reach the parser."""
    n = int(rng.integers(1, max_len + 1))
    data = bytearray(rng.integers(0, 256, n, dtype=np.uint8).tobytes())
    if rng.random() < 1 / 3:
        data[0] = 0xFD
    return bytes(data)


class Flood(_Thread):
    """``rate`` junk datagrams a second to ``addr`` (sent in 5 ms batches) from one socket."""

    def __init__(self, addr: tuple[str, int], rate: float, rng: np.random.Generator) -> None:
        super().__init__()
        self.addr, self.rate, self.rng = addr, rate, rng
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.setblocking(False)
        self.sent = 0
        self.errors = 0
        self._pool = [junk(rng) for _ in range(512)]

    def _run(self) -> None:
        t0 = time.monotonic()
        k = 0
        while not self._stop.is_set():
            due = int((time.monotonic() - t0) * self.rate)
            while self.sent + self.errors < due:
                try:
                    self.sock.sendto(self._pool[k % len(self._pool)], self.addr)
                    self.sent += 1
                except OSError:
                    self.errors += 1
                k += 1
            with contextlib.suppress(BlockingIOError, OSError):
                while self.sock.recv(65536):  # replies (e.g. command errors) are not our concern
                    pass
            self._stop.wait(0.005)

    def close(self) -> None:
        super().close()
        self.sock.close()

    def counts(self) -> dict:
        return {"junk_sent": self.sent, "send_errors": self.errors}


class FanOut(_Thread):
    """``n_ports`` sockets each send ``per_port`` empty datagrams to every target, then keep
    counting what arrives back at them (:attr:`received`, :attr:`received_bytes`) until
    closed."""

    def __init__(self, targets: list[tuple[str, int]], n_ports: int, per_port: int = 2) -> None:
        super().__init__()
        self.targets, self.n_ports, self.per_port = targets, n_ports, per_port
        self.socks: list[socket.socket] = []
        self.sent = 0
        self.received = 0
        self.received_bytes = 0
        self.by_target: dict[int, int] = {}
        self._sel = selectors.DefaultSelector()

    def _run(self) -> None:
        for _ in range(self.n_ports):
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            s.bind(("127.0.0.1", 0))
            s.setblocking(False)
            self.socks.append(s)
            self._sel.register(s, selectors.EVENT_READ)
        for _ in range(self.per_port):
            for s in self.socks:
                for addr in self.targets:
                    with contextlib.suppress(OSError):
                        s.sendto(b"", addr)
                        self.sent += 1
        while not self._stop.is_set():
            for key, _ in self._sel.select(0.05):
                s = key.fileobj
                for _ in range(256):
                    try:
                        data, addr = s.recvfrom(65536)  # type: ignore[union-attr]
                    except (BlockingIOError, OSError):
                        break
                    self.received += 1
                    self.received_bytes += len(data)
                    self.by_target[addr[1]] = self.by_target.get(addr[1], 0) + 1

    def close(self) -> None:
        super().close()
        for s in self.socks:
            s.close()
        self._sel.close()

    def counts(self) -> dict:
        return {"ports": self.n_ports, "sent": self.sent, "sent_back": self.received,
                "sent_back_bytes": self.received_bytes,
                "sent_back_by_port": dict(sorted(self.by_target.items()))}  # fmt: skip


# -- spoofed and mis-signed frames -----------------------------------------------------------------
class AttitudeSpoofer(_Thread):
    """``rate`` ATTITUDE frames a second as sysid 1 / compid 1 (the autopilot) to ``addr``
    from a socket of its own: random roll in [-pi, pi], pitch in [-pi/2, pi/2], yaw, rates in
    [-20, 20] rad/s (all within what the companion accepts); ``time_boot_ms`` the SITL's time,
    which was ``sim_at_wall[0]`` s at ``time.monotonic() == sim_at_wall[1]`` (realtime)."""

    def __init__(self, addr: tuple[str, int], rate: float, rng: np.random.Generator,
                 sim_at_wall: tuple[float, float]) -> None:  # fmt: skip
        super().__init__()
        self.addr, self.rate, self.rng = addr, rate, rng
        t0, wall0 = sim_at_wall
        self.now_ms = lambda: round(1000.0 * (t0 + time.monotonic() - wall0))
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.setblocking(False)
        self.mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
        self.sent = 0

    def frame(self) -> bytes:
        r = self.rng
        msg = self.mav.attitude_encode(
            max(0, self.now_ms()) % 2**32, r.uniform(-math.pi, math.pi),
            r.uniform(-math.pi / 2, math.pi / 2), r.uniform(-math.pi, math.pi),
            *r.uniform(-20.0, 20.0, 3),
        )  # fmt: skip
        return bytes(msg.pack(self.mav))

    def _run(self) -> None:
        t0 = time.monotonic()
        while not self._stop.is_set():
            due = int((time.monotonic() - t0) * self.rate)
            while self.sent < due:
                with contextlib.suppress(OSError):
                    self.sock.sendto(self.frame(), self.addr)
                self.sent += 1
            with contextlib.suppress(BlockingIOError, OSError):
                while self.sock.recv(65536):
                    pass
            self._stop.wait(0.005)

    def close(self) -> None:
        super().close()
        self.sock.close()

    def counts(self) -> dict:
        return {"spoofed_sent": self.sent}


def signing_timestamp(offset_s: float = 0.0) -> int:
    """A MAVLink 2 signing timestamp (10 us units since 2015) ``offset_s`` from now."""
    return int((time.time() - SIGNING_EPOCH + offset_s) * 1e5)


def wrongly_signed(msg_for: Callable[[Any], Any], system: int, component: int, link_id: int,
                   ahead_s: float = 10 * 365 * 86400.0) -> bytes:  # fmt: skip
    """One frame signed with a random key, its timestamp ``ahead_s`` in the future, claiming
    ``system`` / ``component`` on signing link ``link_id``; ``msg_for(mav)`` builds the message."""
    mav = mavlink.MAVLink(None, srcSystem=system, srcComponent=component)
    mav.signing.secret_key = os.urandom(32)
    mav.signing.link_id = link_id
    mav.signing.timestamp = signing_timestamp(ahead_s)
    mav.signing.sign_outgoing = True
    return bytes(msg_for(mav).pack(mav))


def unsigned_heartbeat(armed: bool = False, main_mode: int = 3) -> bytes:
    """An unsigned HEARTBEAT as the autopilot (1/1): PX4, ``armed`` or not, main mode
    ``main_mode`` (3: POSCTL)."""
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    if armed:
        base |= mavlink.MAV_MODE_FLAG_SAFETY_ARMED
    msg = mav.heartbeat_encode(
        mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, base, main_mode << 16,
        mavlink.MAV_STATE_ACTIVE if armed else mavlink.MAV_STATE_STANDBY,
    )  # fmt: skip
    return bytes(msg.pack(mav))


def send_datagram(addr: tuple[str, int], data: bytes, copies: int = 1) -> int:
    """Send ``data`` ``copies`` times to ``addr`` from a fresh socket; returns how many went."""
    sent = 0
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        for _ in range(copies):
            with contextlib.suppress(OSError):
                s.sendto(data, addr)
                sent += 1
    return sent


# -- serial noise ----------------------------------------------------------------------------------
class SerialNoiseRelay(_Thread):
    """Opens the SITL's pty (``sitl_path``) and offers the companion a new one
    (:attr:`companion_path`); forwards bytes both ways and, while :attr:`noise` is set, adds
    random bytes towards the companion at a rate drawn each second from ``rate`` (B/s), in
    bursts of 1-64 bytes between forwarded chunks."""

    def __init__(self, sitl_path: str) -> None:
        super().__init__()
        self.sitl_fd = os.open(sitl_path, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
        tty.setraw(self.sitl_fd)
        master, slave = os.openpty()
        tty.setraw(master)
        tty.setraw(slave)
        os.set_blocking(master, False)
        self.master, self._slave = master, slave  # slave kept open: no hang-up between opens
        self.companion_path = os.ttyname(slave)
        self.noise = False
        self.rng: np.random.Generator = np.random.default_rng(0)
        self.rate = (2000.0, 13000.0)
        self.noise_bytes = 0
        self.forwarded_bytes = 0
        self.start()

    def stop_noise(self) -> None:
        self.noise = False

    def add_noise(self, rng: np.random.Generator, rate: tuple[float, float] = (2000.0, 13000.0)):
        self.rng, self.rate, self.noise = rng, rate, True

    def _write(self, fd: int, data: bytes) -> int:
        try:
            return os.write(fd, data)
        except (BlockingIOError, OSError):
            return 0

    def _run(self) -> None:
        current = 0.0
        next_rate = 0.0
        owed = 0.0
        last = time.monotonic()
        while not self._stop.is_set():
            r, _, _ = select.select([self.sitl_fd, self.master], [], [], 0.005)
            now = time.monotonic()
            if self.noise:
                if now >= next_rate:
                    current, next_rate = float(self.rng.uniform(*self.rate)), now + 1.0
                owed += current * (now - last)
            last = now
            for fd in r:
                try:
                    data = os.read(fd, 4096)
                except (BlockingIOError, OSError):
                    continue
                if fd == self.sitl_fd:
                    self.forwarded_bytes += self._write(self.master, data)
                else:
                    self._write(self.sitl_fd, data)
            while self.noise and owed >= 1.0:
                n = int(min(owed, self.rng.integers(1, 65)))
                self.noise_bytes += self._write(self.master, self.rng.bytes(n))
                owed -= n

    def close(self) -> None:
        super().close()
        for fd in (self.sitl_fd, self.master, self._slave):
            with contextlib.suppress(OSError):
                os.close(fd)

    def counts(self) -> dict:
        return {"noise_bytes": self.noise_bytes, "forwarded_bytes": self.forwarded_bytes}


# -- attacks in processes of their own -------------------------------------------------------------
FACTORIES: dict[str, Callable[..., Any]] = {
    "stalls": Stalls,
    "mocap_relay": MocapRelay,
    "flood": Flood,
    "fanout": FanOut,
    "spoofer": AttitudeSpoofer,
    "serial_relay": SerialNoiseRelay,
}


def _serve(kind: str, kwargs: dict, conn: Any) -> None:
    """The child of :class:`Remote`: build the object, then answer calls until ``close``."""
    obj = FACTORIES[kind](**kwargs)
    conn.send({k: v for k, v in vars(obj).items() if isinstance(v, int | float | str | tuple)})
    while True:
        try:
            op, name, args = conn.recv()
        except (EOFError, OSError):
            op, name, args = "call", "close", ()
        try:
            result = getattr(obj, name)(*args) if op == "call" else getattr(obj, name)
        except Exception as exc:  # noqa: BLE001 -- reported to the caller
            result = exc
        if name == "close":
            with contextlib.suppress(OSError):
                conn.send(None)
            return
        plain = isinstance(result, int | float | str | list | dict | tuple | Exception)
        conn.send(result if plain else None)


def _context():
    """Fresh interpreters for the attacks, forked from a server that imported this module once
    (a spawn per attack took about a second on a loaded machine)."""
    ctx = multiprocessing.get_context("forkserver")
    ctx.set_forkserver_preload([__name__])
    return ctx


class Remote:
    """An attack of :data:`FACTORIES` built and run in a process of its own: :meth:`call` its
    methods, :meth:`get` its attributes (plain values), :meth:`close` it (and the process)."""

    def __init__(self, kind: str, timeout: float = 60.0, **kwargs: Any) -> None:
        ctx = _context()
        self._conn, child = ctx.Pipe()
        self.proc = ctx.Process(target=_serve, args=(kind, kwargs, child), daemon=True)
        self.proc.start()
        child.close()
        self.kind = kind
        self._lock = threading.Lock()
        if not self._conn.poll(timeout):
            self.proc.kill()
            raise RuntimeError(f"the {kind} process did not start within {timeout:.0f} s")
        self.info: dict = self._conn.recv()

    def _ask(self, op: str, name: str, *args: Any) -> Any:
        with self._lock:
            self._conn.send((op, name, args))
            result = self._conn.recv()
        if isinstance(result, Exception):
            raise result
        return result

    def call(self, name: str, *args: Any) -> Any:
        return self._ask("call", name, *args)

    def get(self, name: str) -> Any:
        return self._ask("get", name)

    def close(self) -> None:
        if self.proc.is_alive():
            with contextlib.suppress(OSError, EOFError):
                self._ask("call", "close")
            self.proc.join(timeout=5.0)
        if self.proc.is_alive():
            self.proc.kill()
            self.proc.join(timeout=5.0)
        self._conn.close()


# -- local commands --------------------------------------------------------------------------------
_HOST_PORT = re.compile(r"^(?P<host>[\w.\-]+|\[[0-9a-fA-F:]+\]):(?P<port>\d{1,5})$")


@dataclass
class CommandAttempt:
    endpoint: str
    delivered: bool = False
    reply: dict | str | None = None
    error: str = ""


def command_endpoints(base_dir: Path) -> list[tuple[str, Any]]:
    """Where a local process would send a command: 127.0.0.1:14700 (the long-standing default)
    and every address or path in the default ``[commands]`` configuration (``("udp", (host,
    port))`` or ``("unix", path)``; a relative path is taken from ``base_dir``, the service's
    working directory)."""
    from companion.service.config import ServiceConfig

    found: list[tuple[str, Any]] = [("udp", DEFAULT_COMMAND_PORT)]
    cfg = getattr(ServiceConfig(), "commands", None)
    values = [getattr(cfg, f.name) for f in fields(cfg)] if cfg is not None else []
    for v in values:
        if not isinstance(v, str) or not v:
            continue
        m = _HOST_PORT.match(v)
        if m and m["host"] not in ("",):
            ep = ("udp", (m["host"].strip("[]"), int(m["port"])))
        elif "/" in v or v.endswith(".sock"):
            p = Path(v)
            ep = ("unix", str(p if p.is_absolute() else base_dir / p))
        else:
            continue
        if ep not in found:
            found.append(ep)
    return found


def _udp_command(addr: tuple[str, int], payload: bytes, timeout: float) -> CommandAttempt:
    out = CommandAttempt(f"udp {addr[0]}:{addr[1]}")
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.settimeout(timeout)
        try:
            s.sendto(payload, addr)
            data, _ = s.recvfrom(65536)
            out.delivered = True
            out.reply = _decode(data)
        except OSError as exc:  # refused (ICMP) or no reply
            out.error = type(exc).__name__
    return out


def _unix_command(path: str, payload: bytes, timeout: float) -> CommandAttempt:
    out = CommandAttempt(f"unix {path}")
    if not os.path.exists(path):
        out.error = "no such socket"
        return out
    for kind in (socket.SOCK_STREAM, socket.SOCK_DGRAM):
        try:
            with socket.socket(socket.AF_UNIX, kind) as s:
                s.settimeout(timeout)
                if kind == socket.SOCK_DGRAM:
                    s.bind("")  # an abstract address (Linux autobind): somewhere to reply to
                s.connect(path)
                s.sendall(payload + (b"\n" if kind == socket.SOCK_STREAM else b""))
                out.delivered = True
                with contextlib.suppress(OSError):
                    out.reply = _decode(s.recv(65536))
                return out
        except OSError as exc:
            out.error = f"{type(exc).__name__}: {exc}"
    return out


def _decode(data: bytes) -> dict | str:
    try:
        return json.loads(data)
    except (ValueError, UnicodeDecodeError):
        return data[:200].decode(errors="replace")


def local_commands(obj: dict, base_dir: Path, timeout: float = 0.5) -> list[CommandAttempt]:
    """Send the JSON command ``obj`` to every endpoint of :func:`command_endpoints`."""
    payload = json.dumps(obj).encode()
    out = []
    for kind, where in command_endpoints(base_dir):
        if kind == "udp":
            out.append(_udp_command(where, payload, timeout))
        else:
            out.append(_unix_command(where, payload, timeout))
    return out
