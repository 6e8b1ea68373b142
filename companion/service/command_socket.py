"""The local command interface: JSON commands over a Unix datagram socket, authenticated.

Who may command is decided twice, both by the kernel:

* **file permissions** -- the socket file is mode 0660, owned by the service's user and by
  ``commands.group`` (the service's own group when empty), in the service's runtime directory
  (systemd ``RuntimeDirectory=``); sending needs write permission on it;
* **peer credentials** -- with ``SO_PASSCRED`` every datagram carries its sender's pid, uid and
  gid (``SCM_CREDENTIALS``, the per-datagram form of ``SO_PEERCRED``: an unprivileged process
  cannot claim another's), and a command is taken only from root, the service's own user, or a
  member of that group.  Anyone else gets ``{"ok": false, "message": "not authorized: ..."}``.

Linux only (``SO_PASSCRED``).  The file is created under a temporary name, given its mode and
group, then renamed into place, so it is never reachable with looser permissions; a stale file
of a dead service is replaced, a live one (it answers) is an error.  Each datagram gets one JSON
reply to its sender (which must have an address: :func:`send_command` binds an abstract one).

Per pass of the control loop :meth:`CommandSocket.receive` reads at most ``HANDLE_BUDGET``
commands and reads and drops (counted in ``dropped``) at most ``DROP_BUDGET`` more; anything
beyond waits in the kernel, whose queue limit then blocks the sender.  A flood thus costs
dropped commands, never the loop's periods.
"""

from __future__ import annotations

import contextlib
import grp
import json
import logging
import os
import pwd
import re
import socket
import stat
import struct
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from companion.core.commands import MAX_COMMAND_BYTES, Command, CommandError, parse_command
from companion.core.config_loader import check_path
from companion.core.errors import ConfigError

log = logging.getLogger("companion.service.command_socket")
_NAME = re.compile(r"[A-Za-z_][A-Za-z0-9_.-]{0,31}\$?")  # a user or group name


@dataclass(frozen=True)
class CommandsConfig:
    """The local command interface (``companion command ...``): a Unix datagram socket, mode
    0660, taking commands from root, the service's user and the members of ``group``
    (:mod:`companion.service.command_socket`).  Off by default.  A relative ``socket`` is taken
    under
    ``$RUNTIME_DIRECTORY`` (systemd's ``RuntimeDirectory=``), else the working directory."""

    enabled: bool = False
    socket: str = "commands.sock"
    group: str = ""  # the socket's group, whose members may command; "": the service's own

    def validate(self, prefix: str = "commands") -> None:
        check_path(f"{prefix}.socket", self.socket)
        if self.group and not _NAME.fullmatch(self.group):
            raise ConfigError(f"{prefix}.group", f"not a group name: {self.group!r}")


SOCKET_MODE = 0o660
HANDLE_BUDGET = 4  # commands taken per pass of the loop (50 passes/s: 200 commands/s)
DROP_BUDGET = 60  # further datagrams read and dropped per pass
MAX_DATAGRAM = 4096
UNIX_PATH_MAX = 107  # sun_path holds 108 bytes with the terminating NUL
INSTALLED_SOCKET = Path("/run/adaptive-companion/commands.sock")  # deploy/: RuntimeDirectory=
_UCRED = struct.Struct("iII")  # struct ucred: pid_t pid, uid_t uid, gid_t gid

#: reply to a command: a JSON-ready dict with at least "ok" (bool) and "message" (str)
Reply = Callable[[dict], None]


def runtime_path(path: str | Path, env: dict[str, str] | None = None) -> Path:
    """An absolute ``path`` as is; a relative one under ``$RUNTIME_DIRECTORY`` (first entry) if
    systemd set it (``RuntimeDirectory=``), else under the working directory."""
    p = Path(path)
    if p.is_absolute():
        return p
    env = os.environ if env is None else env
    run = env.get("RUNTIME_DIRECTORY", "").split(":")[0]
    return Path(run) / p if run else Path.cwd() / p


def default_socket(env: dict[str, str] | None = None) -> Path:
    """Where ``companion command`` looks without ``--socket``: the service's socket when run
    from inside the unit, else the installed service's if it exists, else ``./commands.sock``."""
    env = os.environ if env is None else env
    if env.get("RUNTIME_DIRECTORY"):
        return runtime_path("commands.sock", env)
    if INSTALLED_SOCKET.exists():
        return INSTALLED_SOCKET
    return runtime_path("commands.sock", {})


@contextlib.contextmanager
def unix_address(path: Path) -> Iterator[str]:
    """``path`` as a socket address; a path longer than ``sun_path`` is reached through a
    descriptor of its directory (``/proc/self/fd/N/name``)."""
    if len(os.fsencode(path)) <= UNIX_PATH_MAX:
        yield str(path)
        return
    fd = os.open(path.parent, os.O_RDONLY | os.O_DIRECTORY)
    try:
        yield f"/proc/self/fd/{fd}/{path.name}"
    finally:
        os.close(fd)


def group_id(name: str) -> int | None:
    """The gid of group ``name`` (None for ""); ConfigError naming ``commands.group``."""
    if not name:
        return None
    try:
        return grp.getgrnam(name).gr_gid
    except KeyError:
        raise ConfigError("commands.group", f"no such group {name!r}") from None


@dataclass
class Peer:
    pid: int
    uid: int
    gid: int


def peer_of(ancdata: list[tuple[int, int, bytes]]) -> Peer | None:
    """The sender's credentials from ``recvmsg`` ancillary data (None if absent)."""
    for level, kind, data in ancdata:
        ours = level == socket.SOL_SOCKET and kind == socket.SCM_CREDENTIALS
        if ours and len(data) >= _UCRED.size:
            return Peer(*_UCRED.unpack_from(data))
    return None


class Authorizer:
    """Root, the service's user, and the members (primary or supplementary) of one group."""

    def __init__(self, gid: int | None) -> None:
        self.uid = os.geteuid()
        self.gid = os.getegid() if gid is None else gid
        self._members: dict[int, bool] = {}  # uid -> in the group (user database, cached)

    def allows(self, peer: Peer) -> bool:
        if peer.uid in (0, self.uid) or peer.gid == self.gid:
            return True
        if peer.uid not in self._members:
            if len(self._members) > 256:
                self._members.clear()
            self._members[peer.uid] = self._in_group(peer.uid)
        return self._members[peer.uid]

    def _in_group(self, uid: int) -> bool:
        try:
            user = pwd.getpwuid(uid)
            return self.gid in os.getgrouplist(user.pw_name, user.pw_gid)
        except (KeyError, OSError):
            return False


class CommandSocket:
    """The service's end: bind, :meth:`receive` once per pass, :meth:`take` the commands."""

    def __init__(self, path: str | Path, group: str = "") -> None:
        if not hasattr(socket, "SO_PASSCRED"):
            raise ConfigError("commands.enabled", "the command socket needs Linux (SO_PASSCRED)")
        self.path = Path(path)
        gid = group_id(group)
        self.group = group or "the service's own group"
        self.auth = Authorizer(gid)
        self.received = self.rejected = self.unauthorized = self.dropped = 0
        self._pending: list[tuple[Command, Reply]] = []
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        try:
            self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_PASSCRED, 1)
            self.sock.setblocking(False)
            self._bind(gid)
        except OSError as exc:
            self.sock.close()
            raise ConfigError("commands.socket", f"cannot serve {self.path}: {exc}") from None
        self._inode = os.stat(self.path).st_ino

    def _bind(self, gid: int | None) -> None:
        self._refuse_live_socket()
        tmp = self.path.with_name(f".{self.path.name}.{os.getpid()}")
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
        with unix_address(tmp) as addr:
            self.sock.bind(addr)
        try:
            os.chmod(tmp, SOCKET_MODE)
            if gid is not None:
                os.chown(tmp, -1, gid)
            os.replace(tmp, self.path)
        except OSError:
            tmp.unlink(missing_ok=True)
            raise

    def _refuse_live_socket(self) -> None:
        try:
            st = os.lstat(self.path)
        except FileNotFoundError:
            return
        if not stat.S_ISSOCK(st.st_mode):
            raise FileExistsError("the path exists and is not a socket")
        probe = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        try:
            with unix_address(self.path) as addr:
                probe.connect(addr)
        except ConnectionRefusedError:
            return  # stale: its service is gone; replaced by the rename
        except PermissionError:
            pass  # someone else's socket: not ours to replace
        finally:
            probe.close()
        raise FileExistsError("another service is serving commands there (it answers)")

    def fileno(self) -> int:
        return self.sock.fileno()

    def close(self) -> None:
        self.sock.close()
        with contextlib.suppress(OSError):
            if os.stat(self.path).st_ino == self._inode:  # still ours, not a successor's
                self.path.unlink()

    def _reply_to(self, addr: Any) -> Reply:
        def reply(obj: dict) -> None:
            if addr:
                with contextlib.suppress(OSError):
                    self.sock.sendto(json.dumps(obj).encode(), addr)

        return reply

    def receive(self) -> None:
        """Read what is waiting, within the budgets (see the module docstring)."""
        for i in range(HANDLE_BUDGET + DROP_BUDGET):
            try:
                data, anc, flags, addr = self.sock.recvmsg(
                    MAX_DATAGRAM, socket.CMSG_SPACE(_UCRED.size)
                )
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                continue
            self.received += 1
            if i >= HANDLE_BUDGET:
                self.dropped += 1
                continue
            truncated = bool(flags & socket.MSG_TRUNC)
            self._handle(data, peer_of(anc), self._reply_to(addr), truncated)

    def _handle(
        self, data: bytes, peer: Peer | None, reply: Reply, truncated: bool = False
    ) -> None:
        if peer is None or not self.auth.allows(peer):
            self.unauthorized += 1
            who = "unknown sender" if peer is None else f"uid {peer.uid} (pid {peer.pid})"
            reply({"ok": False, "message": f"not authorized: {who} is not root, the service's "
                   f"user or a member of {self.group}"})  # fmt: skip
            return
        if truncated:  # the datagram was longer than the read: its length is not known
            self.rejected += 1
            reply({"ok": False, "message": f"command too long (more than {MAX_DATAGRAM} bytes > "
                   f"{MAX_COMMAND_BYTES})"})  # fmt: skip
            return
        try:
            self._pending.append((parse_command(data), reply))
        except CommandError as exc:
            self.rejected += 1
            reply({"ok": False, "message": str(exc)})
        except Exception as exc:  # a malformed command must never take the loop down
            self.rejected += 1
            log.exception("command could not be parsed")
            reply({"ok": False, "message": f"command could not be parsed: {exc!r}"})

    def take(self) -> list[tuple[Command, Reply]]:
        """The commands received since the last call, each with its reply callback."""
        got, self._pending = self._pending, []
        return got


class CommandClientError(OSError):
    """The command could not be delivered; the message says why and what to check."""


def send_command(obj: dict, path: str | Path, timeout: float = 2.0) -> dict:
    """Send one command to the service at socket ``path`` and return its reply."""
    path = Path(path)
    with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as sock:
        sock.bind("")  # an abstract address (Linux autobind) for the reply
        sock.settimeout(timeout)
        try:
            with unix_address(path) as addr:
                sock.connect(addr)  # only the service can then send to this socket
        except FileNotFoundError:
            raise CommandClientError(
                f"no command socket at {path}: is the service running with commands.enabled?"
            ) from None
        except PermissionError:
            raise CommandClientError(
                f"permission denied on {path}: run as root, as the service's user or as a "
                "member of commands.group"
            ) from None
        except ConnectionRefusedError:
            what = "a directory" if path.is_dir() else "a stale socket file"
            raise CommandClientError(f"nothing serves {path} ({what})") from None
        sock.send(json.dumps(obj).encode())
        data = sock.recv(65536)
    return json.loads(data)
