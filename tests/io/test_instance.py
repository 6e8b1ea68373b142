"""One companion per machine: the instance lock, exclusive ports, and what a second
``companion run`` says when it cannot start."""

from __future__ import annotations

import os
import socket

import pytest

from companion.io.instance import (
    InstanceLock,
    PortInUse,
    StartError,
    bind_udp,
    lock_path,
    port_in_use,
)
from companion.service.config import service_config_from_mapping
from companion.service.ports import port_in_use_error
from tests.e2e_helpers import Proc, free_udp_ports, toml_text, wait_for


def test_the_lock_is_exclusive_names_its_holder_and_is_released(tmp_path):
    path = tmp_path / "state" / "companion.lock"
    first = InstanceLock.acquire(path)
    assert path.read_text().strip() == str(os.getpid())
    with pytest.raises(StartError, match=rf"another companion is running .*\(pid {os.getpid()}\)"):
        InstanceLock.acquire(path)  # a second open file description: refused, even in-process
    first.release()
    first.release()  # idempotent
    again = InstanceLock.acquire(path)
    assert again.held
    again.release()


def test_lock_path_is_the_state_directory_under_systemd_else_beside_the_logs(tmp_path):
    env = {"STATE_DIRECTORY": f"{tmp_path}/state:{tmp_path}/other"}
    assert lock_path("logs", env) == tmp_path / "state" / "companion.lock"
    assert lock_path("/abs/logs", env) == tmp_path / "state" / "companion.lock"
    assert lock_path(str(tmp_path / "logs"), {}) == tmp_path / "logs" / "companion.lock"


def test_a_udp_port_is_bound_exclusively():
    (port,) = free_udp_ports(1)
    a = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    b = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        bind_udp(a, ("127.0.0.1", port), "mocap.listen")
        assert port_in_use(("127.0.0.1", port))
        with pytest.raises(PortInUse, match=rf"mocap.listen: UDP port 127.0.0.1:{port} is"):
            bind_udp(b, ("127.0.0.1", port), "mocap.listen")
    finally:
        a.close()
        b.close()
    assert not port_in_use(("127.0.0.1", port))


def test_the_busy_port_of_a_configuration_is_named(tmp_path):
    link, mocap = free_udp_ports(2)
    cfg = service_config_from_mapping({
        "link": {"url": f"udpin:127.0.0.1:{link}"},
        "mocap": {"listen": f"127.0.0.1:{mocap}"},
    })  # fmt: skip
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as squatter:
        squatter.bind(("127.0.0.1", mocap))
        err = port_in_use_error(cfg)
    assert isinstance(err, PortInUse) and err.key == "mocap.listen"
    assert str(err).startswith(f"mocap.listen: UDP port 127.0.0.1:{mocap} is already in use")


# -- two `companion run` on one machine ----------------------------------------------------------
def companion_config(tmp_path, name: str, ports: tuple[int, int], logs: str) -> str:
    link, mocap = ports
    path = tmp_path / f"{name}.toml"
    path.write_text(toml_text({
        "link": {"url": f"udpin:127.0.0.1:{link}", "clock": "lockstep"},
        "mocap": {"listen": f"127.0.0.1:{mocap}"},
        "telemetry": {"enabled": False},
        "logging": {"directory": str(tmp_path / logs)},
    }))  # fmt: skip
    return str(path)


def start(tmp_path, name: str, config: str, env: dict | None = None) -> Proc:
    return Proc(["-m", "companion", "run", "--config", config], tmp_path / f"{name}.out", env)


def refused(proc: Proc) -> str:
    """The output of a companion that must exit at once, nonzero, in one line."""
    code = proc.wait(60.0)
    out = proc.output()
    assert code == 1, out
    assert "Traceback" not in out, out
    lines = [line for line in out.splitlines() if "cannot start" in line]
    assert len(lines) == 1, out
    return lines[0]


@pytest.mark.slow
def test_a_second_companion_exits_at_start_and_the_first_keeps_flying(tmp_path):
    """Same configuration: the instance lock refuses it, naming the first one's pid.  Same
    ports, other log directory (another lock): the first busy port is named.  Other ports,
    same state directory ($STATE_DIRECTORY, as under systemd): the lock again.  The first
    companion keeps its ports throughout."""
    ports = tuple(free_udp_ports(2))
    first_cfg = companion_config(tmp_path, "first", ports, "logs")
    first = start(tmp_path, "first", first_cfg)
    procs = [first]
    try:
        assert wait_for(lambda: "link open" in first.output(), 60.0), first.output()
        second = start(tmp_path, "same", first_cfg)
        procs.append(second)
        line = refused(second)
        assert f"another companion is running on this machine (pid {first.pid})" in line
        other_logs = companion_config(tmp_path, "ports", ports, "other-logs")
        third = start(tmp_path, "ports", other_logs)
        procs.append(third)
        line = refused(third)
        assert f"UDP port 127.0.0.1:{ports[0]} is already in use" in line or (
            f"UDP port 127.0.0.1:{ports[1]} is already in use" in line
        )
        assert "another companion may be running" in line
        state = {"STATE_DIRECTORY": str(tmp_path / "state")}
        a = start(tmp_path, "a", companion_config(tmp_path, "a", free_udp_ports(2), "a"), state)
        procs.append(a)
        assert wait_for(lambda: "link open" in a.output(), 60.0), a.output()
        b = start(tmp_path, "b", companion_config(tmp_path, "b", free_udp_ports(2), "b"), state)
        procs.append(b)
        assert f"(pid {a.pid})" in refused(b)
        assert first.popen.poll() is None and a.popen.poll() is None  # still running
        for port in ports:
            assert port_in_use(("127.0.0.1", port))
    finally:
        for proc in procs:
            proc.stop()
    assert first.popen.returncode == 0, first.output()
