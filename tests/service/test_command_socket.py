"""The local command socket: file permissions, peer credentials, replies, bounded reads, and
the service loop under a flood of commands."""

from __future__ import annotations

import json
import os
import shutil
import socket
import stat
import tempfile
import threading
import time
from dataclasses import replace
from pathlib import Path

import pytest

from companion.core.errors import ConfigError
from companion.service.command_socket import (
    DROP_BUDGET,
    HANDLE_BUDGET,
    Authorizer,
    CommandClientError,
    CommandsConfig,
    CommandSocket,
    Peer,
    default_socket,
    runtime_path,
    send_command,
    unix_address,
)
from companion.service.config import service_config_from_mapping
from tests.e2e_helpers import FakeAutopilot, free_udp_ports, wait_for
from tests.service.test_service import Running, service_config

NOBODY = 65534


@pytest.fixture
def served(tmp_path):
    """A CommandSocket and a client socket bound to an abstract address (for the replies)."""
    cs = CommandSocket(tmp_path / "commands.sock")
    client = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    client.bind("")
    client.settimeout(1.0)
    try:
        yield cs, client
    finally:
        cs.close()
        client.close()


def send_raw(client: socket.socket, cs: CommandSocket, payload: bytes) -> None:
    with unix_address(cs.path) as addr:
        client.sendto(payload, addr)


def receive_until(cs: CommandSocket, predicate, timeout: float = 1.0) -> list:
    got: list = []

    def step() -> bool:
        cs.receive()
        got.extend(cs.take())
        return predicate(got)

    assert wait_for(step, timeout)
    return got


@pytest.mark.parametrize(
    ("payload", "words"),
    [
        (b"{not json", "not JSON"),
        (b'{"cmd": "fly-to-the-moon"}', "'cmd' must be one of"),
        (b'{"cmd": "setpoint", "x": 0, "y": 0, "z": NaN}', "'z' must be a finite number"),
        (b"\xff\xfe", "not UTF-8"),
        (b"[1, 2]", "JSON object"),
        (b"x" * 5000, "too long (more than 4096 bytes"),  # truncated: its size is unknown
        (b"x" * 2000, "too long (2000 bytes"),
    ],
)
def test_bad_commands_get_a_clear_error_reply(served, payload, words):
    cs, client = served
    send_raw(client, cs, payload)
    receive_until(cs, lambda got: cs.rejected == 1)
    reply = json.loads(client.recv(4096))
    assert reply["ok"] is False and words in reply["message"]


def test_a_parser_failure_is_a_refusal_never_a_crash(served, monkeypatch):
    """Whatever goes wrong while parsing one command, the socket answers and keeps serving."""
    import companion.service.command_socket as module

    def broken(data):
        raise ZeroDivisionError("float division by zero")

    cs, client = served
    monkeypatch.setattr(module, "parse_command", broken)
    send_raw(client, cs, b'{"cmd": "status"}')
    receive_until(cs, lambda got: cs.rejected == 1)
    reply = json.loads(client.recv(4096))
    assert reply["ok"] is False and "could not be parsed" in reply["message"]
    assert "ZeroDivisionError" in reply["message"]
    monkeypatch.undo()
    send_raw(client, cs, b'{"cmd": "status"}')
    (cmd, _), *_ = receive_until(cs, bool)
    assert cmd.name == "status"


def test_a_trajectory_that_once_divided_by_zero_is_refused_by_name(served):
    cs, client = served
    send_raw(
        client,
        cs,
        json.dumps(
            {
                "cmd": "trajectory",
                "type": "waypoints",
                "points": [[0.5, 0, 0]],
                "durations": [1e-100],
            }
        ).encode(),
    )
    receive_until(cs, lambda got: cs.rejected == 1)
    reply = json.loads(client.recv(4096))
    assert reply["ok"] is False and "trajectory.durations[0]" in reply["message"]


def test_valid_command_is_returned_with_a_reply_callback(served):
    cs, client = served
    send_raw(client, cs, b'{"cmd": "adapt", "on": true}')
    (cmd, reply), *_ = receive_until(cs, bool)
    assert cmd.name == "adapt" and cmd.args == {"on": True}
    reply({"ok": True, "message": "fine"})
    assert json.loads(client.recv(4096)) == {"ok": True, "message": "fine"}


def test_socket_file_is_0660_in_place_and_removed_at_close(tmp_path):
    path = tmp_path / "commands.sock"
    cs = CommandSocket(path)
    st = os.stat(path)
    assert stat.S_ISSOCK(st.st_mode) and stat.S_IMODE(st.st_mode) == 0o660
    assert st.st_uid == os.geteuid() and st.st_gid == os.getegid()
    assert [p.name for p in tmp_path.iterdir()] == ["commands.sock"], "no temporary name left"
    cs.close()
    assert not path.exists()


def test_a_live_socket_is_not_taken_over_a_stale_one_is(tmp_path):
    path = tmp_path / "commands.sock"
    first = CommandSocket(path)
    try:
        with pytest.raises(ConfigError, match="commands.socket: .* another service is serving"):
            CommandSocket(path)
        assert path.exists(), "the live service keeps its socket"
    finally:
        first.sock.close()  # dies without cleaning up: a stale file stays
    assert path.exists()
    second = CommandSocket(path)
    try:
        assert send_stays_unanswered(path) is None  # the new one serves (no thread: no reply)
    finally:
        second.close()
    (tmp_path / "plain").write_text("x")
    with pytest.raises(ConfigError, match="not a socket"):
        CommandSocket(tmp_path / "plain")
    with pytest.raises(ConfigError, match="commands.group: no such group"):
        CommandSocket(tmp_path / "g.sock", group="no-such-group-here")


def send_stays_unanswered(path: Path) -> dict | None:
    try:
        return send_command({"cmd": "status"}, path, timeout=0.1)
    except TimeoutError:
        return None


def test_socket_group_is_the_configured_group(tmp_path):
    import grp

    group = grp.getgrgid(os.getegid() if os.geteuid() else 65534)  # root may pick any group
    cs = CommandSocket(tmp_path / "commands.sock", group=group.gr_name)
    try:
        assert os.stat(cs.path).st_gid == group.gr_gid
        assert cs.auth.allows(Peer(1, 123456, group.gr_gid))
    finally:
        cs.close()


def test_long_socket_paths_are_reached_through_the_directory(tmp_path):
    deep = tmp_path / ("d" * 60) / ("e" * 60)
    deep.mkdir(parents=True)
    cs = CommandSocket(deep / "commands.sock")
    client = threading.Thread(target=lambda: served_once(cs))
    client.start()
    try:
        assert len(str(cs.path)) > 108
        assert send_command({"cmd": "status"}, cs.path, timeout=2.0)["ok"]
    finally:
        client.join()
        cs.close()


def served_once(cs: CommandSocket) -> None:
    got = receive_until(cs, bool, 2.0)
    got[0][1]({"ok": True, "message": "here"})


def test_authorizer_takes_root_the_service_user_and_the_group_only():
    auth = Authorizer(gid=4242)
    assert auth.allows(Peer(1, 0, 0))
    assert auth.allows(Peer(1, os.geteuid(), 9999))
    assert auth.allows(Peer(1, 54321, 4242))  # primary group
    assert not auth.allows(Peer(1, 54321, 9999))  # no such user: not a member of anything
    own = Authorizer(gid=None)  # no group configured: the service's own
    assert own.allows(Peer(1, 54321, os.getegid())) and not own.allows(Peer(1, 54321, 1))


@pytest.mark.skipif(os.geteuid() != 0, reason="sending as another user needs root")
def test_another_user_is_refused_by_the_file_and_by_its_credentials():
    """As `nobody`: a 0660 socket cannot even be reached; with the file opened up (0666) the
    peer credentials still refuse the command."""
    d = Path(tempfile.mkdtemp(prefix="cmd"))
    os.chmod(d, 0o755)
    cs = CommandSocket(d / "c.sock")
    try:
        assert as_nobody(cs.path) == "PermissionError"
        os.chmod(cs.path, 0o666)
        t = threading.Thread(target=lambda: receive_until(cs, lambda _: cs.unauthorized, 3.0))
        t.start()
        reply = as_nobody(cs.path)
        t.join()
        assert "not authorized: uid 65534" in reply and cs.take() == []
    finally:
        cs.close()
        shutil.rmtree(d)


def as_nobody(path: Path) -> str:
    """Send a status command from a child running as uid/gid 65534; its reply or error."""
    r, w = os.pipe()
    pid = os.fork()
    if pid == 0:  # the child: system calls only
        try:
            os.close(r)
            os.setgroups([])
            os.setgid(NOBODY)
            os.setuid(NOBODY)
            s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
            s.bind("")
            s.settimeout(3.0)
            try:
                s.connect(str(path))
                s.send(b'{"cmd": "status"}')
                out = s.recv(4096)
            except OSError as exc:
                out = type(exc).__name__.encode()
            os.write(w, out)
        finally:
            os._exit(0)
    os.close(w)
    with os.fdopen(r, "rb") as fh:
        out = fh.read().decode()
    os.waitpid(pid, 0)
    return out


def test_a_burst_is_read_within_the_budgets_and_the_excess_dropped(served):
    cs, client = served
    client.setblocking(False)
    sent = 0
    for _ in range(HANDLE_BUDGET + DROP_BUDGET):  # until the kernel's queue refuses the sender
        try:
            send_raw(client, cs, b'{"cmd": "status"}')
            sent += 1
        except BlockingIOError:
            break
    assert sent > HANDLE_BUDGET
    cs.receive()  # one pass of the loop
    assert len(cs.take()) == HANDLE_BUDGET
    assert cs.received == sent and cs.dropped == sent - HANDLE_BUDGET
    replies = 0
    while True:
        try:
            client.recv(4096)
            replies += 1
        except BlockingIOError:
            break
    assert replies == 0, "no work spent on replies to dropped datagrams"


def test_the_local_command_channel_is_off_by_default():
    """A configuration that does not ask for it serves no local command channel at all."""
    assert CommandsConfig().enabled is False
    assert service_config_from_mapping({}).commands.enabled is False


def test_runtime_paths_and_the_clients_default():
    assert runtime_path("c.sock", {"RUNTIME_DIRECTORY": "/run/x:/run/y"}) == Path("/run/x/c.sock")
    assert runtime_path("/abs/c.sock", {"RUNTIME_DIRECTORY": "/run/x"}) == Path("/abs/c.sock")
    assert runtime_path("c.sock", {}) == Path.cwd() / "c.sock"
    assert default_socket({"RUNTIME_DIRECTORY": "/run/x"}) == Path("/run/x/commands.sock")


def test_client_errors_say_what_to_check(tmp_path):
    with pytest.raises(CommandClientError, match="no command socket at .*commands.enabled"):
        send_command({"cmd": "status"}, tmp_path / "none.sock")
    cs = CommandSocket(tmp_path / "c.sock")
    cs.sock.close()  # a stale file
    with pytest.raises(CommandClientError, match="stale"):
        send_command({"cmd": "status"}, tmp_path / "c.sock")


# -- the service loop under a flood ---------------------------------------------------------------
def flood(path: Path, rate: float, stop: threading.Event, counts: list[int]) -> None:
    """``status`` datagrams at ``rate`` per second, without waiting for replies."""
    s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    s.setblocking(False)
    with unix_address(path) as addr:
        s.connect(addr)
    t_next = time.monotonic()
    while not stop.is_set():
        with_budget = time.monotonic()
        if with_budget >= t_next:
            try:
                s.send(b'{"cmd": "status"}')
                counts[0] += 1
            except (BlockingIOError, ConnectionRefusedError):
                counts[1] += 1
            t_next += 1.0 / rate
        else:
            time.sleep(t_next - with_budget)
    s.close()


def test_a_command_flood_costs_no_loop_passes(tmp_path):
    """300 commands/s at a realtime service: the loop still waits about once per cycle (a busy
    loop would poll the readable socket thousands of times per cycle) and every command is
    either answered or counted as dropped."""
    ports = free_udp_ports(2)
    cfg = service_config(tmp_path, ports)
    cfg = replace(cfg, link=replace(cfg.link, clock="realtime"))
    with FakeAutopilot(ports[0], lockstep=False, mocap_port=ports[1]):
        run = Running(cfg)
        svc = run.service
        stop, counts = threading.Event(), [0, 0]
        try:
            # flying (the fake's mocap, a thread of this process, can starve under load and
            # send the core into its blind descent before hold: that is not what is measured)
            assert wait_for(lambda: svc.core.mode.value != "idle", 15.0)
            waits0, cycles0, cmds0 = svc.stats.waits, svc.stats.cycles, svc.stats.commands
            sender = threading.Thread(target=flood, args=(svc.commands.path, 300.0, stop, counts))
            sender.start()
            assert wait_for(lambda: svc.stats.cycles - cycles0 >= 100, 20.0)
            stop.set()
            sender.join()
            waits, cycles = svc.stats.waits - waits0, svc.stats.cycles - cycles0
            handled = svc.stats.commands - cmds0
        finally:
            stop.set()
            assert run.stop() == 0
    assert counts[0] > 100, "the flood was sent"
    assert waits <= 3 * cycles + 10, f"{waits} waits in {cycles} cycles: the loop spun"
    assert handled > 0 and handled + svc.commands.dropped <= svc.commands.received
