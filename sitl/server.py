"""``sitl serve``: the I/O shell around :class:`sitl.px4.autopilot.Autopilot` (docs/mavlink.md).

Links (MAVLink 2, pymavlink's encoder / parser on raw sockets):

* offboard / API: UDP, binds 14580, sends to 127.0.0.1:14540 (PX4 SITL's onboard link);
* ground station: UDP, binds 18570, sends to 127.0.0.1:14550 (PX4's normal link);
* serial (optional): a pty (``--serial pty``; the slave path is printed and written to
  ``--serial-path-file``) or a device opened with pyserial, onboard link rates;
* mocap emitter: ATT_POS_MOCAP or VISION_POSITION_ESTIMATE from its own ephemeral socket to
  127.0.0.1:14600, as sysid 255 / compid 197.

A UDP link sends to its configured target until a valid MAVLink message arrives, then to the
sender of the newest one (as PX4 does).  Garbage (random bytes, bad CRC, truncated frames) is
counted and dropped; a reply never goes to an address that sent only garbage.  With signing on
(``signing_key``) only a datagram holding a validly signed message moves the target, so an
unsigned HEARTBEAT from a stranger cannot divert the autopilot's stream; signatures are
checked before any signing state changes (:func:`companion.mavlink.signing.verify_signature`).  A
bind port in use ends the start with an error naming the flag (exit 2).

Clocks (:class:`ServerConfig` ``clock``):

* ``realtime`` -- the physics follows the wall clock; the loop wakes every :data:`TICK` s (and on
  every incoming datagram), integrates up to "now" and sends what became due;
* ``lockstep`` -- each SET_ACTUATOR_CONTROL_TARGET group 0 received on the offboard or serial
  link advances the simulated time by exactly one control period, on the grid of whole periods
  since boot (:func:`next_step_end`: the first tick after a free run first completes the period
  the free run was in); right after, the server sends
  the mocap datagrams, the periodic messages and, last, the ATTITUDE stamped with the new time.
  While no actuator message has arrived for ``lockstep_timeout`` s of wall time, the simulation
  free-runs on the wall clock (discovery, failsafes).  For ``lockstep_spin`` s after sending a
  step the loop busy-polls its sockets instead of sleeping (the reply usually comes sooner).

SIGINT / SIGTERM end :meth:`SitlServer.run` cleanly (exit status 0).
"""

from __future__ import annotations

import contextlib
import gc
import json
import math
import os
import selectors
import signal
import socket
import sys
import time
import tty
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from companion.core.errors import ConfigError
from companion.io.instance import PortInUse, bind_udp
from companion.mavlink.codec import decode_hot_prefix, pack_message
from companion.mavlink.env import mavlink as ml
from sitl.plant.vehicle import load_vehicle
from sitl.px4.autopilot import (
    ALL_LINKS,
    MOCAP,
    Autopilot,
    AutopilotConfig,
    MainMode,
    Outgoing,
    is_lockstep_tick,
)
from sitl.truth_log import TruthLog

TICK = 0.002
"""s: the realtime loop's wake-up period (physics is integrated up to the wall clock then)."""
MAX_BUNDLE = 1400
"""bytes: frames sent together are bundled into writes (UDP datagrams) of at most this size
(one frame may be longer; 1400 stays under an Ethernet MTU for the ground-station link)."""

Address = tuple[str, int]


def parse_address(text: str, default_host: str = "127.0.0.1") -> Address:
    """``HOST:PORT`` or ``PORT`` to (host, port)."""
    host, sep, port = text.rpartition(":")
    if not sep:
        host, port = default_host, text
    if not port.isdigit() or not 0 <= int(port) < 65536:
        raise ValueError(f"expected HOST:PORT, got {text!r}")
    return host or default_host, int(port)


@dataclass(frozen=True)
class ServerConfig:
    """Everything ``sitl serve`` takes on its command line."""

    clock: Literal["realtime", "lockstep"] = "realtime"
    vehicle: str = "quad_x"
    control_period: float = 0.02
    offboard_bind: Address = ("127.0.0.1", 14580)
    offboard_target: Address = ("127.0.0.1", 14540)
    gcs: bool = True
    gcs_bind: Address = ("127.0.0.1", 18570)
    gcs_target: Address = ("127.0.0.1", 14550)
    mocap_target: Address | None = ("127.0.0.1", 14600)
    serial: str | None = None
    serial_path_file: str | None = None
    baud: int = 921600
    lockstep_timeout: float = 0.5
    #: s of wall time after sending a lockstep step during which the server busy-polls its
    #: sockets for the next actuator message instead of sleeping in select (0: never): the
    #: companion's reply usually comes sooner, and then its send need not wake a sleeping process
    #: nor this one be woken -- on a 2-core VM that took the paper flight from ~28x to ~38x real
    #: time.  It costs up to this much CPU per step while the peer computes.
    lockstep_spin: float = 0.001
    duration: float | None = None  # wall-clock seconds, then exit
    exit_after_landed: bool = False
    quiet: bool = False
    ready_file: str | None = None
    signing_key: bytes | None = (
        None  # MAVLink 2 signing: 32-byte secret (companion.mavlink.signing)
    )
    truth_log: str | None = None  # ground truth as JSON Lines here (sitl.truth_log)
    #: the vehicle (preset or TOML) PX4's CA_ROTOR* parameters describe; None: the flown one
    px4_geometry: str | None = None
    autopilot: AutopilotConfig = field(default_factory=AutopilotConfig)


@dataclass
class LinkStats:
    """Per-link counters."""

    rx_bytes: int = 0
    rx_messages: int = 0
    rx_bad: int = 0
    rx_errors: int = 0
    tx_messages: int = 0
    tx_dropped: int = 0


def _pack(msg: Any, mav: Any) -> bytes:
    """``msg`` as a frame with ``mav``'s sequence number and ids: the hot messages (ATTITUDE,
    mocap) by :func:`companion.mavlink.codec.pack_message`, the rest -- and everything when
    signing -- by pymavlink (the same bytes either way)."""
    if not mav.signing.sign_outgoing:
        frame = pack_message(msg, mav.seq, mav.srcSystem, mav.srcComponent)
        if frame is not None:
            return frame
    return msg.pack(mav)


class _Link:
    """One MAVLink link: its own parser / encoder (sequence numbers) and transport."""

    name = ""
    profile = "onboard"
    lockstep = False

    def __init__(self, system_id: int, component_id: int) -> None:
        self.mav = ml.MAVLink(None, system_id, component_id)
        self.mav.robust_parsing = True
        self.stats = LinkStats()
        self._out: list[bytes] = []  # packed frames waiting for flush()

    def fileno(self) -> int:
        raise NotImplementedError

    def write(self, data: bytes) -> None:
        raise NotImplementedError

    def close(self) -> None:
        raise NotImplementedError

    def read(self) -> list[Any]:
        """The valid messages in whatever is waiting (garbage counted and dropped)."""
        raise NotImplementedError

    def send(self, msg: Any) -> None:
        """Send one message now (its own write)."""
        self.queue(msg)
        self.flush()

    def queue(self, msg: Any) -> None:
        """Pack ``msg`` (with the next sequence number) for the next :meth:`flush`."""
        self._out.append(_pack(msg, self.mav))
        self.mav.seq = (self.mav.seq + 1) % 256

    def flush(self) -> None:
        """Write what was queued: as few writes as :data:`MAX_BUNDLE` bytes allow, frames in
        order (a UDP datagram may hold several MAVLink frames, as PX4 sends them)."""
        out, self._out = self._out, []
        while out:
            n, size = 0, 0
            while n < len(out) and (n == 0 or size + len(out[n]) <= MAX_BUNDLE):
                size += len(out[n])
                n += 1
            try:
                self.write(b"".join(out[:n]))
                self.stats.tx_messages += n
            except (BlockingIOError, InterruptedError, OSError):
                self.stats.tx_dropped += n
            out = out[n:]

    def _reset_parser(self) -> None:
        self.mav.buf = bytearray()
        self.mav.buf_index = 0
        self.mav.expected_length = ml.HEADER_LEN_V1 + 2
        self.mav.have_prefix_error = False

    def _parse(self, data: bytes) -> list[Any]:
        self.stats.rx_bytes += len(data)
        fast, rest = decode_hot_prefix(self.mav, data)  # valid actuator targets
        self.stats.rx_messages += len(fast)
        if rest is None:
            return fast
        data = rest  # the rest as ever: pymavlink decodes, rejects and counts
        try:
            msgs = self.mav.parse_buffer(data) or []
        except Exception:  # noqa: BLE001 -- pymavlink raises many kinds on garbage
            self.stats.rx_bad += 1
            self._reset_parser()
            return fast
        good = []
        for m in msgs:
            if m.get_type() == "BAD_DATA" or m.get_type().startswith("UNKNOWN"):
                self.stats.rx_bad += 1
            else:
                good.append(m)
        self.stats.rx_messages += len(good)
        return fast + good


class UdpLink(_Link):
    """A UDP link bound to ``bind``, sending to ``target`` (then to the newest valid sender)."""

    def __init__(self, name: str, bind: Address, target: Address, profile: str,
                 system_id: int, component_id: int, lockstep: bool) -> None:  # fmt: skip
        super().__init__(system_id, component_id)
        self.name, self.profile, self.lockstep = name, profile, lockstep
        self.target = target
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setblocking(False)
        try:
            bind_udp(self.sock, bind, f"--{name}-bind")
        except PortInUse as exc:
            self.sock.close()
            raise ConfigError(exc.key, f"UDP port {bind[0]}:{bind[1]} is already in use "
                              "(another sitl serve may be running)") from None  # fmt: skip
        except BaseException:
            self.sock.close()
            raise

    def fileno(self) -> int:
        return self.sock.fileno()

    @property
    def port(self) -> int:
        return int(self.sock.getsockname()[1])

    def write(self, data: bytes) -> None:
        self.sock.sendto(data, self.target)

    def read(self) -> list[Any]:
        out: list[Any] = []
        for _ in range(64):
            try:
                data, addr = self.sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:
                self.stats.rx_errors += 1
                break
            self._reset_parser()  # a datagram holds whole frames: no leftovers across datagrams
            signing = self.mav.signing
            good = signing.goodsig_count
            msgs = self._parse(data)
            if self.mav.buf_len() > 0:
                self.stats.rx_bad += 1  # a truncated frame at the end
                self._reset_parser()
            if msgs and (signing.secret_key is None or signing.goodsig_count > good):
                self.target = (addr[0], addr[1])
            out.extend(msgs)
        return out

    def close(self) -> None:
        self.sock.close()


class SerialLink(_Link):
    """A serial link: a new pty (``device == "pty"``) or a device opened with pyserial."""

    def __init__(self, device: str, baud: int, system_id: int, component_id: int) -> None:
        super().__init__(system_id, component_id)
        self.name, self.profile, self.lockstep = "serial", "onboard", True
        self._serial: Any = None
        self._slave_fd: int | None = None
        if device == "pty":
            master, slave = os.openpty()
            tty.setraw(slave)
            tty.setraw(master)
            os.set_blocking(master, False)
            self._fd = master
            self._slave_fd = slave  # kept open: reads never see a hang-up between clients
            self.path = os.ttyname(slave)
        else:
            import serial  # pyserial

            self._serial = serial.Serial(device, baud, timeout=0, write_timeout=0)
            self._fd = self._serial.fileno()
            self.path = device

    def fileno(self) -> int:
        return self._fd

    def write(self, data: bytes) -> None:
        if self._serial is not None:
            try:
                self._serial.write(data)
            except Exception as exc:  # noqa: BLE001 -- SerialTimeoutException on a full buffer
                raise OSError(str(exc)) from exc
        else:
            os.write(self._fd, data)

    def read(self) -> list[Any]:
        try:
            data = self._serial.read(4096) if self._serial is not None else os.read(self._fd, 4096)
        except (BlockingIOError, InterruptedError):
            return []
        except Exception:  # noqa: BLE001 -- EIO when the other end hangs up, serial errors
            self.stats.rx_errors += 1
            return []
        return self._parse(data) if data else []

    def close(self) -> None:
        if self._serial is not None:
            self._serial.close()
        else:
            os.close(self._fd)
            if self._slave_fd is not None:
                os.close(self._slave_fd)


class MocapEmitter:
    """Sends mocap datagrams as the ground computer does: sysid 255, compid 197."""

    def __init__(self, target: Address) -> None:
        self.target = target
        self.mav = ml.MAVLink(None, 255, 197)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setblocking(False)
        host = "127.0.0.1" if target[0].startswith("127.") or target[0] == "localhost" else ""
        self.sock.bind((host, 0))
        self.sent = 0
        self.dropped = 0

    def send(self, msg: Any) -> None:
        buf = _pack(msg, self.mav)
        self.mav.seq = (self.mav.seq + 1) % 256
        try:
            self.sock.sendto(buf, self.target)
            self.sent += 1
        except OSError:
            self.dropped += 1

    def close(self) -> None:
        self.sock.close()


class SitlServer:
    """The SITL autopilot process: links, mocap, the clock loop.  See the module docstring."""

    def __init__(self, config: ServerConfig, out: Callable[[str], None] | None = None) -> None:
        self.config = config
        self._print = out or (lambda s: print(s, flush=True))
        ap = config.autopilot
        configured = load_vehicle(config.px4_geometry) if config.px4_geometry else None
        self.autopilot = Autopilot(load_vehicle(config.vehicle), ap, configured)
        self.links: list[_Link] = []
        self.mocap: MocapEmitter | None = None
        self.serial_path: str | None = None
        self._running = False
        self._selector = selectors.DefaultSelector()
        self._period_steps = round(config.control_period * ap.physics_hz)
        if self._period_steps <= 0 or abs(self._period_steps - config.control_period *
                                          ap.physics_hz) > 1e-6:  # fmt: skip
            raise ValueError("control period must be a whole number of physics steps")
        self.ticks = 0
        self.signing: dict = {}  # link name -> companion.mavlink.signing.SigningCounters
        self.truth = TruthLog(config.truth_log) if config.truth_log else None
        self._open()

    # ---------------------------------------------------------------------------------------
    # setup / teardown

    def _open(self) -> None:
        c, ap = self.config, self.config.autopilot
        try:
            self._add(UdpLink("offboard", c.offboard_bind, c.offboard_target, "onboard",
                              ap.system_id, ap.component_id, True))  # fmt: skip
            if c.gcs:
                self._add(UdpLink("gcs", c.gcs_bind, c.gcs_target, "normal", ap.system_id,
                                  ap.component_id, False))  # fmt: skip
            if c.serial:
                link = SerialLink(c.serial, c.baud, ap.system_id, ap.component_id)
                self._add(link)
                self.serial_path = link.path
            if c.mocap_target is not None and ap.mocap_message is not None:
                self.mocap = MocapEmitter(c.mocap_target)
        except BaseException:
            self.close()
            raise

    def _add(self, link: _Link) -> None:
        if self.config.signing_key is not None:
            from companion.mavlink.signing import autopilot_policy

            # unsigned / wrongly signed actuator targets and commands are rejected and counted
            self.signing[link.name] = autopilot_policy(link.mav, self.config.signing_key)
        self.links.append(link)
        self.autopilot.add_link(link.name, link.profile)
        self._selector.register(link.fileno(), selectors.EVENT_READ, link)

    def close(self) -> None:
        """Close every socket and device (idempotent)."""
        for link in self.links:
            with contextlib.suppress(KeyError, ValueError, OSError):
                self._selector.unregister(link.fileno())
            link.close()
        self.links = []
        if self.mocap is not None:
            self.mocap.close()
            self.mocap = None
        if self.truth is not None:
            self.truth.close()
        self._selector.close()

    def _announce(self) -> None:
        c = self.config
        if self.serial_path is not None:
            self._print(self.serial_path)
            if c.serial_path_file:
                _write_atomic(c.serial_path_file, self.serial_path + "\n")
        if c.ready_file:
            info = {
                "pid": os.getpid(),
                "ports": {link.name: link.port for link in self.links if isinstance(link, UdpLink)},
                "serial": self.serial_path,
                "clock": c.clock,
            }
            _write_atomic(c.ready_file, json.dumps(info) + "\n")

    # ---------------------------------------------------------------------------------------
    # sending

    def dispatch(self, outgoing: list[Outgoing], origin: str | None = None) -> None:
        """Send each message to its link, every link, or the mocap emitter.

        Mocap datagrams go out one frame each, at once; a link's messages are bundled into as
        few datagrams as :data:`MAX_BUNDLE` allows, in order, after them (so in lockstep one
        datagram per step carries the periodic messages and the ATTITUDEs, the final ATTITUDE
        last: one wake-up of the companion instead of one per message)."""
        if self.truth is not None:
            self.truth.observe(self.autopilot, outgoing)
        for o in outgoing:
            if o.link == MOCAP:
                if self.mocap is not None:
                    self.mocap.send(o.msg)
            elif o.link is ALL_LINKS:
                for link in self.links:
                    link.queue(o.msg)
            else:
                for link in self.links:
                    if link.name == o.link:
                        link.queue(o.msg)
        for link in self.links:
            link.flush()

    # ---------------------------------------------------------------------------------------
    # the loop

    def stop(self, *_: object) -> None:
        """Ask :meth:`run` to return (safe from a signal handler)."""
        self._running = False

    def run(self) -> int:
        """Serve until stopped, the duration has passed or (optionally) the flight has ended."""
        c = self.config
        self._running = True
        self._install_signals()
        freeze_startup_objects()
        start = time.monotonic()
        self._wall0 = start
        self._sim0 = 0.0
        self._last_tick_wall = start
        self._spin_from = -math.inf
        self._free_running = c.clock == "realtime"
        self.dispatch(self.autopilot.advance_to(0.0))
        self._announce()
        next_status = start + 1.0
        try:
            while self._running:
                now = time.monotonic()
                if c.duration is not None and now - start >= c.duration:
                    break
                if c.exit_after_landed and self.autopilot.flights_completed > 0:
                    break
                self._wait_and_read(now)
                self._free_run(time.monotonic())
                if not c.quiet and time.monotonic() >= next_status:
                    next_status += 1.0
                    self._status(time.monotonic() - start)
        finally:
            self._signing_summary()
            self.close()
        return 0

    def _signing_summary(self) -> None:
        """One line per signed link at exit: what was rejected (tests and operators read it)."""
        for name, s in self.signing.items():
            print(f"sitl: signing on {name}: rejected {s.unsigned_rejected} unsigned, "
                  f"{s.bad_signature_rejected} badly signed {s.by_message}",
                  file=sys.stderr, flush=True)  # fmt: skip

    def _install_signals(self) -> None:
        try:
            signal.signal(signal.SIGINT, self.stop)
            signal.signal(signal.SIGTERM, self.stop)
        except ValueError:  # not the main thread (tests running the server in a thread)
            pass

    def _wait_and_read(self, now: float) -> None:
        if self._free_running:
            timeout = TICK - ((now - self._wall0) % TICK)
        else:
            timeout = max(0.0, min(0.05, self._last_tick_wall + self.config.lockstep_timeout - now))
        ready = None
        spin = self.config.lockstep_spin
        if not self._free_running and now - self._spin_from < spin:
            spin_until = self._spin_from + spin
            ready = self._selector.select(0)
            while not ready and time.monotonic() < spin_until:
                ready = self._selector.select(0)
        if not ready:
            ready = self._selector.select(timeout)
        for key, _ in ready:
            link: _Link = key.data
            for msg in link.read():
                self._on_message(msg, link)

    def _on_message(self, msg: Any, link: _Link) -> None:
        ap = self.autopilot
        tick = (
            self.config.clock == "lockstep"
            and link.lockstep
            and is_lockstep_tick(msg, ap.config.system_id)
        )
        if self._free_running:
            self._free_run(time.monotonic())
        try:
            replies = ap.handle(msg, link.name)
        except Exception as exc:  # noqa: BLE001 -- a well-formed frame with nonsense fields
            link.stats.rx_errors += 1
            if not self.config.quiet:
                print(f"sitl: dropped {msg.get_type()}: {exc!r}", file=sys.stderr, flush=True)
            return
        self.dispatch(replies)
        if tick:
            self._free_running = False
            self._last_tick_wall = time.monotonic()
            self.ticks += 1
            target = next_step_end(ap.steps, self._period_steps) / ap.config.physics_hz
            self._advance(target, sync_links=(link.name,))
            self._spin_from = time.monotonic()

    def _advance(self, t: float, sync_links: tuple[str, ...] = ()) -> None:
        """Integrate to simulated time ``t`` and send what became due (with a truth log,
        through every record time on the way: one record each; ``sync_links`` end the last)."""
        ap = self.autopilot
        steps = [t] if self.truth is None else self.truth.steps_to(ap.t, t)
        for step in steps[:-1]:
            self.dispatch(ap.advance_to(step))
        self.dispatch(ap.advance_to(steps[-1], sync_links=sync_links))

    def _free_run(self, now: float) -> None:
        """Advance on the wall clock (realtime; lockstep after the timeout)."""
        ap = self.autopilot
        if not self._free_running:
            if self.config.clock != "lockstep" or now - self._last_tick_wall < (
                self.config.lockstep_timeout
            ):
                return
            self._free_running = True
            self._wall0, self._sim0 = now, ap.t
        self._advance(self._sim0 + (now - self._wall0))

    def _status(self, wall: float) -> None:
        ap = self.autopilot
        x, y, z = ap.plant.frame_position()
        known = ap.main_mode in MainMode._value2member_map_
        mode = MainMode(ap.main_mode).name if known else str(ap.main_mode)
        rx = sum(link.stats.rx_messages for link in self.links)
        bad = sum(link.stats.rx_bad for link in self.links)
        clock = "free" if self._free_running else "lockstep"
        print(
            f"sitl: wall {wall:6.1f} s sim {ap.t:7.2f} s {clock} {mode}"
            f"{'.LAND' if ap.sub_mode == 6 and ap.main_mode == 4 else ''}"
            f" {'ARMED' if ap.armed else 'disarmed'}{' FAILSAFE' if ap.failsafe else ''}"
            f" z {z:5.2f} m rx {rx} bad {bad} setpoints {ap.counters.setpoints}",
            file=sys.stderr,
            flush=True,
        )


def freeze_startup_objects() -> None:
    """Collect once, then move every object alive (start-up: modules, pymavlink's message
    classes, numpy, the vehicle) out of the garbage collector's reach, as ``companion run``
    does: a full collection then walks only what the loop allocates, instead of stalling a
    lockstep step for milliseconds."""
    gc.collect()
    gc.freeze()


def next_step_end(steps: int, period_steps: int) -> int:
    """Where a lockstep tick at ``steps`` (physics steps since boot) ends: one control period
    on, at a multiple of the period.

    The steps of lockstep thus lie on the grid k * period of simulated time, as the message
    streams (due at multiples of their intervals) and the sensors do: at 100 Hz a 20 ms step
    holds exactly two ATTITUDE, the second stamped at its end.  A tick that arrives off the grid
    -- the first after a free run on the wall clock -- first completes the free run's period,
    then advances one more (so its final ATTITUDE still reaches the companion's next cycle)."""
    return (-(-steps // period_steps) + 1) * period_steps


def _write_atomic(path: str, text: str) -> None:
    p = Path(path)
    tmp = p.with_name(p.name + ".tmp")
    tmp.write_text(text)
    tmp.replace(p)


def serve(config: ServerConfig) -> int:
    """Run ``sitl serve`` with ``config`` until stopped; returns the exit status.  A link that
    cannot be opened (an address this machine does not have, a port in use, a missing serial
    device) is a ConfigError saying which flags name them."""
    try:
        server = SitlServer(config)
    except OSError as exc:
        raise ConfigError(
            "serve",
            f"cannot open its links ({exc.strerror or exc}): check --offboard-bind, "
            "--gcs-bind, --mocap-target and --serial",
        ) from None
    return server.run()


__all__ = [
    "LinkStats",
    "MocapEmitter",
    "SerialLink",
    "ServerConfig",
    "SitlServer",
    "TICK",
    "UdpLink",
    "next_step_end",
    "parse_address",
    "serve",
]
