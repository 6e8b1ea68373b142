"""One companion per board: the single-instance lock and exclusive UDP ports.

Two ``companion run`` on one machine must not both fly: on shared ports the newer one would
take the other's input (Linux delivers a datagram to one of the sockets bound to a port with
``SO_REUSEADDR``) and stream idle setpoints into OFFBOARD.  So

* every UDP socket of the service is bound without ``SO_REUSEADDR`` / ``SO_REUSEPORT``
  (:func:`bind_udp`): a port another process holds is :class:`PortInUse`, naming the
  configuration key and the address;
* the service holds an exclusive ``flock`` on ``companion.lock`` in its state directory
  (:func:`lock_path`; :class:`InstanceLock`) from its start to its exit, so that a second
  service with other ports exits too, naming the pid of the one that holds the lock.  The kernel
  drops the lock when the holder's process ends, however it ends (kill -9 included).

Both are :class:`StartError`: ``companion run`` prints the message as one line and exits 1.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import os
import socket
from collections.abc import Mapping
from pathlib import Path

from companion.io.files import state_path

LOCK_NAME = "companion.lock"

Address = tuple[str, int]


class StartError(RuntimeError):
    """The service cannot start because another process holds what it needs."""


class PortInUse(StartError):
    """A UDP port of the configuration is bound by another process."""

    def __init__(self, key: str, address: Address) -> None:
        self.key = key
        self.address = address
        super().__init__(
            f"{key}: UDP port {address[0]}:{address[1]} is already in use "
            "(another companion may be running on this machine)"
        )


def bind_udp(sock: socket.socket, address: Address, key: str) -> None:
    """Bind ``sock`` to ``address`` exclusively (no address reuse option is set);
    :class:`PortInUse` naming ``key`` if another socket holds the port."""
    try:
        sock.bind(address)
    except OSError as exc:
        if exc.errno == errno.EADDRINUSE:
            raise PortInUse(key, address) from None
        raise


def port_in_use(
    address: tuple, kind: int = socket.SOCK_DGRAM, family: int = socket.AF_INET
) -> bool:
    """True if a socket of ``kind`` (UDP by default) and ``family`` could not be bound to
    ``address`` now (someone holds it)."""
    with socket.socket(family, kind) as probe:
        try:
            probe.bind(address)
        except OSError as exc:
            return exc.errno == errno.EADDRINUSE
    return False


def lock_path(log_directory: str, env: Mapping[str, str] | None = None) -> Path:
    """Where the instance lock lives: ``$STATE_DIRECTORY/companion.lock`` under systemd
    (``StateDirectory=``), else beside the logs (``logging.directory``)."""
    env = os.environ if env is None else env
    state = env.get("STATE_DIRECTORY", "").split(":")[0]
    if state:
        return Path(state) / LOCK_NAME
    return state_path(log_directory, env) / LOCK_NAME


class InstanceLock:
    """An exclusive, non-blocking ``flock`` on a file holding the holder's pid."""

    def __init__(self, path: Path, fd: int) -> None:
        self.path = path
        self._fd: int | None = fd

    @classmethod
    def acquire(cls, path: Path) -> InstanceLock:
        """Take the lock on ``path`` (created if missing) or raise :class:`StartError`
        naming the pid written by the process that holds it."""
        path.parent.mkdir(parents=True, exist_ok=True)
        fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(fd, 32, 0).decode(errors="replace").strip() or "unknown"
            os.close(fd)
            raise StartError(
                f"another companion is running on this machine (pid {holder}): it holds {path}"
            ) from None
        except BaseException:
            os.close(fd)
            raise
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        return cls(path, fd)

    @property
    def held(self) -> bool:
        return self._fd is not None

    def release(self) -> None:
        """Drop the lock (idempotent); the file stays, the next holder overwrites the pid."""
        if self._fd is not None:
            with contextlib.suppress(OSError):
                os.close(self._fd)
            self._fd = None

    def __del__(self) -> None:
        self.release()
