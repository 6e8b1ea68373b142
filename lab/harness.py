"""Lab helpers for running the project's processes as a user does, on loopback.

* :class:`Proc` -- a child process (``sitl serve`` / ``companion run``) with its output captured
  to a file, always stopped by :meth:`Proc.stop`.
* :class:`UdpRelay` -- a thread forwarding datagrams both ways between two peers, which a caller
  can pause (cut the link) and resume, or make deliver one way in bursts.
* :func:`free_udp_ports`, :func:`free_tcp_port` -- loopback ports nobody uses right now.
* :func:`wait_for` -- poll a predicate with a bound.
* :func:`toml_text` -- a TOML document of flat tables (a generated service configuration).

Used by the lab commands (experiment, benchmarks, the hostile suite :mod:`lab.hostile`) and the
tests; nothing of the vehicle's runtime imports this module.
"""

from __future__ import annotations

import contextlib
import os
import select
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


class UdpRelay:
    """Forwards datagrams between ``a`` (learned from the first datagram received on
    ``port_a``) and ``b`` (a fixed address), both ways; :attr:`paused` drops everything.

    With :attr:`burst` > 0 (s) the datagrams from ``a`` to ``b`` are held and released together
    every ``burst`` seconds (back to back, in order), as a relay that batches its output does;
    :attr:`bursts` counts the releases that carried more than one datagram."""

    def __init__(self, b_port: int) -> None:
        self.sock_a = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock_a.bind(("127.0.0.1", 0))
        self.port_a = self.sock_a.getsockname()[1]
        self.sock_b = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock_b.bind(("127.0.0.1", 0))
        self.b = ("127.0.0.1", b_port)
        self.a: tuple[str, int] | None = None
        self.paused = False
        self.burst = 0.0
        self.bursts = 0
        self.forwarded = 0
        self._held: list[bytes] = []
        self._release_at = 0.0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            timeout = 0.05
            if self._held:
                timeout = max(0.0, min(timeout, self._release_at - time.monotonic()))
            r, _, _ = select.select([self.sock_a, self.sock_b], [], [], timeout)
            for s in r:
                try:
                    data, addr = s.recvfrom(65536)
                except OSError:
                    continue
                if s is self.sock_a:
                    self.a = addr
                if self.paused:
                    continue
                if s is self.sock_a and self.burst > 0.0:
                    if not self._held:
                        now = time.monotonic()
                        self._release_at = now + self.burst - now % self.burst
                    self._held.append(data)
                    continue
                with contextlib.suppress(OSError):
                    if s is self.sock_a:
                        self.sock_b.sendto(data, self.b)
                    elif self.a is not None:
                        self.sock_a.sendto(data, self.a)
                    self.forwarded += 1
            if self._held and time.monotonic() >= self._release_at:
                held, self._held = self._held, []
                self.bursts += len(held) > 1
                for data in held:
                    with contextlib.suppress(OSError):
                        self.sock_b.sendto(data, self.b)
                        self.forwarded += 1

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)
        self.sock_a.close()
        self.sock_b.close()


def free_ports(n: int, kind: int = socket.SOCK_DGRAM) -> list[int]:
    """``n`` distinct ports (UDP, or TCP with ``kind=socket.SOCK_STREAM``) free on 127.0.0.1
    right now."""
    socks = [socket.socket(socket.AF_INET, kind) for _ in range(n)]
    try:
        for s in socks:
            s.bind(("127.0.0.1", 0))
        return [s.getsockname()[1] for s in socks]
    finally:
        for s in socks:
            s.close()


def free_udp_ports(n: int) -> list[int]:
    """``n`` distinct UDP ports free on 127.0.0.1 right now."""
    return free_ports(n, socket.SOCK_DGRAM)


def free_udp_port() -> int:
    return free_ports(1, socket.SOCK_DGRAM)[0]


def free_tcp_port() -> int:
    return free_ports(1, socket.SOCK_STREAM)[0]


class Proc:
    """A child process (``python args...``), output to ``log_path``, run in ``cwd`` (default:
    ``log_path``'s directory); :meth:`stop` always ends it.

    ``cpus``: pinned to those CPUs from before ``exec`` (as ``taskset`` does), so every thread
    it starts inherits them."""

    def __init__(
        self, args: list[str], log_path: Path, env: dict | None = None,
        cpus: set[int] | None = None, cwd: Path | None = None,
    ) -> None:  # fmt: skip
        self.args = args
        self.log_path = log_path
        self._fh = log_path.open("wb")
        full_env = {**os.environ, "PYTHONUNBUFFERED": "1", "PYTHONPATH": str(REPO), **(env or {})}
        pin = None if cpus is None else (lambda: os.sched_setaffinity(0, cpus))
        self.popen = subprocess.Popen(
            [sys.executable, *args], cwd=cwd or log_path.parent, stdout=self._fh,
            stderr=subprocess.STDOUT, env=full_env, preexec_fn=pin,
        )  # fmt: skip

    @property
    def pid(self) -> int:
        return self.popen.pid

    def output(self) -> str:
        self._fh.flush()
        return self.log_path.read_text(errors="replace")

    def wait(self, timeout: float) -> int:
        return self.popen.wait(timeout=timeout)

    def signal(self, sig: int) -> None:
        if self.popen.poll() is None:
            self.popen.send_signal(sig)

    def running(self) -> bool:
        return self.popen.poll() is None

    def stop(self, timeout: float = 5.0, sig: int | None = None) -> int | None:
        """``sig`` (default SIGTERM), up to ``timeout`` s for the exit, then SIGKILL; the exit
        status (idempotent)."""
        if self.popen.poll() is None:
            self.popen.send_signal(signal.SIGTERM if sig is None else sig)
            try:
                self.popen.wait(timeout=timeout)
            except subprocess.TimeoutExpired:
                self.popen.kill()
                self.popen.wait(timeout=5.0)
        if not self._fh.closed:
            self._fh.close()
        return self.popen.returncode


def udp_port_bound(port: int, proc_net: str = "/proc/net/udp") -> bool | None:
    """Whether a process has bound UDP ``port`` on 127.0.0.1 or any address, read from the
    kernel's socket table (no test bind that could race the process's own); None where that
    table is not readable (not Linux)."""
    try:
        lines = Path(proc_net).read_text().splitlines()[1:]
    except OSError:
        return None
    wanted = {f"0100007F:{port:04X}", f"00000000:{port:04X}"}
    return any(line.split()[1] in wanted for line in lines if len(line.split()) > 1)


def wait_for(predicate, timeout: float, interval: float = 0.02) -> bool:
    """Poll ``predicate`` until it is true or ``timeout`` wall seconds passed."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(interval)
    return bool(predicate())


def toml_text(tables: dict[str, dict]) -> str:
    """A TOML document of flat tables (strings, numbers, booleans)."""

    def value(v) -> str:
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, str):
            return f'"{v}"'
        return repr(v)

    lines = []
    for name, table in tables.items():
        lines.append(f"[{name}]")
        lines += [f"{k} = {value(v)}" for k, v in table.items()]
        lines.append("")
    return "\n".join(lines)
