"""The run-state file and the restart hold: after anything but a clean exit on the ground the
next start waits on the ground for a takeoff command, whatever sequence.auto_* say."""

from __future__ import annotations

import json
import os
import socket
import time

import pytest

from companion.core.flight import Mode
from companion.service.command_socket import send_command
from companion.service.run_state import RunState, RunStateFile, hold_reason, read_run_state
from companion.service.service import Service
from tests.e2e_helpers import FakeAutopilot, free_udp_ports, wait_for
from tests.service.test_service import Running, service_config


def written(path) -> dict:
    return json.loads(path.read_text())


def test_a_first_start_does_not_hold_and_records_running(tmp_path):
    path = tmp_path / "run-state.json"
    rs = RunStateFile(path, "run-1")
    assert rs.previous is None and rs.hold is None
    data = written(path)
    assert data["state"] == "running" and data["run_id"] == "run-1"
    assert data["pid"] == os.getpid() and abs(data["time"] - time.time()) < 60


def test_a_clean_exit_lets_the_next_start_fly(tmp_path):
    path = tmp_path / "run-state.json"
    RunStateFile(path, "run-1").finish(clean=True)
    assert written(path)["state"] == "clean-exit"
    rs = RunStateFile(path, "run-2")
    assert rs.previous.state == "clean-exit" and rs.hold is None


@pytest.mark.parametrize(("state", "words"), [("running", "without a clean exit"),
                                               ("airborne", "while airborne")])  # fmt: skip
def test_an_unclean_end_holds_the_next_start(tmp_path, state, words):
    path = tmp_path / "run-state.json"
    rs = RunStateFile(path, "run-1")
    rs.write_soon(state)
    rs.finish(clean=False)  # as if it died here: the state stays
    assert written(path)["state"] == state
    nxt = RunStateFile(path, "run-2")
    assert nxt.hold is not None and "run-1" in nxt.hold and words in nxt.hold
    assert written(path)["state"] == "running" and written(path)["run_id"] == "run-2"


@pytest.mark.parametrize("clean", [True, False])
def test_a_flight_ended_by_a_crash_failsafe_holds_the_next_start(tmp_path, clean):
    path = tmp_path / "run-state.json"
    rs = RunStateFile(path, "run-1")
    rs.end(clean, None, "down in hold: at the ground (...) for 1.00 s")  # exit status 1
    data = written(path)
    assert data["state"] == "crashed" and data["detail"].startswith("down in hold")
    nxt = RunStateFile(path, "run-2")
    assert nxt.hold is not None and "run-1" in nxt.hold
    assert "ended after its motors were stopped (down in hold: at the ground" in nxt.hold


def test_a_held_start_that_stops_without_a_takeoff_command_keeps_the_hold(tmp_path):
    """A crash, a restart held on the ground, then a clean stop (a reboot): the start after
    that still holds, with the crash named."""
    path = tmp_path / "run-state.json"
    RunStateFile(path, "run-1").end(True, None, "tumbled: tilted 95 deg ...")
    held = RunStateFile(path, "run-2")
    assert held.hold is not None
    held.end(True, None, held=True)  # stopped cleanly, never told to take off
    nxt = RunStateFile(path, "run-3")
    assert nxt.previous.state == "crashed" and "tumbled: tilted 95 deg" in nxt.hold
    assert nxt.previous.detail == "held since run run-1: tumbled: tilted 95 deg ..."
    nxt.end(True, None, held=False)  # a takeoff command lifted it, then a clean exit
    assert RunStateFile(path, "run-4").hold is None


def test_a_held_start_after_an_unreadable_run_state_keeps_holding_after_a_stop(tmp_path):
    path = tmp_path / "run-state.json"
    path.write_text("{not json")
    held = RunStateFile(path, "run-1")
    assert held.hold is not None
    held.end(True, None, held=True)  # stopped cleanly while held
    assert RunStateFile(path, "run-2").hold is not None


def test_background_writes_keep_the_newest_state_and_leave_no_temporary_file(tmp_path):
    path = tmp_path / "run-state.json"
    rs = RunStateFile(path, "run-1")
    for state in ("airborne", "running", "airborne"):
        rs.write_soon(state)
    assert wait_for(lambda: written(path)["state"] == "airborne", 5.0)
    rs.finish(clean=False)
    assert [p.name for p in tmp_path.iterdir()] == ["run-state.json"]


@pytest.mark.parametrize(
    "content", [b"\x00\xff garbage", b"{}", b'{"state": "flying"}', b"[1]", b"x" * 10_000]
)
def test_an_unreadable_run_state_holds(tmp_path, content):
    path = tmp_path / "run-state.json"
    path.write_bytes(content)
    with pytest.raises(ValueError, match="run-state.json"):
        read_run_state(path)
    rs = RunStateFile(path, "run-2")
    assert rs.hold is not None and "unreadable" in rs.hold


def test_a_run_state_that_cannot_be_written_holds(tmp_path, monkeypatch):
    """A crash of this run could not be told apart from a clean end: hold now instead."""
    import errno

    def full(*args, **kwargs):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr("companion.service.run_state.atomic_write", full)
    rs = RunStateFile(tmp_path / "run-state.json", "run-1")
    assert rs.errors == 1 and rs.hold is not None
    assert "cannot be kept" in rs.hold and "No space left" in rs.hold


def test_hold_reason_names_the_previous_run():
    prev = RunState("airborne", "20260101-120000-42", 42, 0.0, "2026-01-01T12:00:00+00:00")
    reason = hold_reason(prev)
    assert "20260101-120000-42 (pid 42) ended while airborne" in reason
    assert "2026-01-01T12:00:00+00:00" in reason
    assert hold_reason(None) is None
    assert hold_reason(RunState("clean-exit", "r", 1, 0.0)) is None


# -- the service --------------------------------------------------------------------------------
def test_a_held_service_stays_on_the_ground_until_a_takeoff_command(tmp_path):
    """auto_arm / auto_takeoff on, the previous run died airborne: no OFFBOARD, no arming, no
    take-off; the takeoff command clears the hold and flies; a clean stop records it."""
    path = tmp_path / "run-state.json"
    path.write_text(json.dumps({"state": "airborne", "run_id": "dead", "pid": 1, "time": 0.0}))
    ports = free_udp_ports(2)
    sock = tmp_path / "commands.sock"
    with FakeAutopilot(ports[0], mocap_port=ports[1]) as ap:
        run = Running(service_config(tmp_path, ports))  # auto_arm = auto_takeoff = true
        svc = run.service
        try:
            assert wait_for(lambda: svc.stats.cycles > 150, 20.0)  # 3 s: auto_* would have flown
            assert svc.core.mode is Mode.IDLE and not ap.offboard and not ap.armed
            status = send_command({"cmd": "status"}, sock)
            assert "dead" in status["hold"] and "holding on the ground" in status["phase"]
            assert json.loads(path.read_text())["state"] == "running"
            reply = send_command({"cmd": "takeoff"}, sock)
            assert reply["ok"], reply
            assert wait_for(lambda: svc.core.mode is Mode.HOLD, 15.0)
            assert (
                ap.offboard and ap.armed and send_command({"cmd": "status"}, sock)["hold"] is None
            )
            assert wait_for(lambda: written(path)["state"] == "airborne", 5.0)
        finally:
            assert run.stop() == 0  # lands, disarms, exits
    assert written(path)["state"] == "clean-exit"


def test_a_service_without_a_hold_flies_by_itself(tmp_path):
    ports = free_udp_ports(2)
    with FakeAutopilot(ports[0], mocap_port=ports[1]):
        run = Running(service_config(tmp_path, ports))
        try:
            assert wait_for(lambda: run.service.core.mode is Mode.HOLD, 15.0)
            assert run.service.seq.hold is None
        finally:
            assert run.stop() == 0


def test_exiting_in_the_air_holds_the_next_start(tmp_path):
    """A loop that ends (cleanly) while the core still flies leaves the state un-clean."""
    ports = free_udp_ports(2)
    cfg = service_config(tmp_path, ports)
    svc = Service(cfg)
    svc.core.mode = Mode.HOLD  # as when the shutdown timeout stops a flight in the air
    svc.close(clean=True)
    assert written(tmp_path / "run-state.json")["state"] == "running"
    nxt = Service(cfg)
    try:
        assert nxt.seq.hold is not None and not nxt.seq.want_flight
        assert not nxt.seq.takeoff_pending
    finally:
        nxt.close(clean=True)
    # stopped while held (no takeoff command): the hold stays for the start after it
    data = written(tmp_path / "run-state.json")
    assert data["state"] == "running" and data["detail"].startswith("held since run ")


def test_a_restart_under_an_autopilot_still_in_offboard_in_the_air_sends_nothing(tmp_path):
    """Restarted before the autopilot noticed the offboard loss: armed in OFFBOARD at 0.8 m.
    Idle commands would stop the motors in the air: the stream is withheld (the autopilot's
    offboard-loss failsafe lands it) and resumes once the vehicle is down and disarmed."""
    ports = free_udp_ports(2)
    with FakeAutopilot(ports[0], mocap_port=ports[1], armed=True, offboard=True,
                       mocap_up=0.8) as ap:  # fmt: skip
        run = Running(service_config(tmp_path, ports))  # a first start: no hold, auto_* on
        svc = run.service
        try:
            assert wait_for(lambda: svc.link.status.connected and svc.stats.cycles > 100, 15.0)
            assert ap.actuators == [], "idle commands reached an autopilot flying in OFFBOARD"
            assert svc.core.mode is Mode.IDLE and svc.seq.withhold == "z = 0.80 m"
            reply = send_command({"cmd": "takeoff"}, tmp_path / "commands.sock")
            assert not reply["ok"] and "in the air (z = 0.80 m)" in reply["message"]
            ap.mocap_up, ap.armed, ap.offboard = 0.0, False, False  # landed by its failsafe
            assert wait_for(lambda: len(ap.actuators) > 20, 10.0)  # the idle stream is back
            assert all(c == (0.0,) * 8 for _, c in ap.actuators), "and it does not fly by itself"
            assert "the autopilot had the vehicle armed in the air" in svc.seq.hold
            assert not ap.armed and not ap.offboard
        finally:
            run.stop()


def _refused_start(tmp_path, cfg) -> int:
    """``companion run``'s start with the link port held by another socket: exit status."""
    from companion.service.service import run_service

    host, port = cfg.link.url.split(":")[1:]
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as busy:
        busy.bind((host, int(port)))
        return run_service(cfg)


@pytest.mark.parametrize("previous", [None, "clean-exit"])
def test_a_start_refused_for_a_busy_port_does_not_hold_the_next(tmp_path, previous):
    path = tmp_path / "run-state.json"
    if previous is not None:
        path.write_text(json.dumps({"state": previous, "run_id": "old", "pid": 1, "time": 0.0}))
    cfg = service_config(tmp_path, free_udp_ports(2))
    assert _refused_start(tmp_path, cfg) == 1
    data = written(path)
    assert data["state"] == "clean-exit" and data["detail"].startswith("start refused: ")
    assert "already in use" in data["detail"] or "Address" in data["detail"]
    assert hold_reason(read_run_state(path)) is None


def test_a_refused_start_keeps_the_hold_of_an_unclean_end(tmp_path):
    path = tmp_path / "run-state.json"
    dead = {"state": "airborne", "run_id": "dead", "pid": 1, "time": 0.0}
    path.write_text(json.dumps(dead))
    assert _refused_start(tmp_path, service_config(tmp_path, free_udp_ports(2))) == 1
    assert {k: written(path)[k] for k in dead} == dead
    hold = hold_reason(read_run_state(path))
    assert hold is not None and "dead" in hold and "while airborne" in hold


def test_a_refused_start_keeps_holding_after_an_unreadable_state(tmp_path):
    path = tmp_path / "run-state.json"
    path.write_text("not json")
    assert _refused_start(tmp_path, service_config(tmp_path, free_udp_ports(2))) == 1
    assert hold_reason(read_run_state(path)) is not None


def test_an_error_raised_in_the_start_puts_the_run_state_back(tmp_path, monkeypatch):
    """Whatever fails between the run state's ``running`` and the loop (a configuration error
    the link raises on opening, an interrupt) leaves the next start free to fly."""
    from companion.core.errors import ConfigError

    path = tmp_path / "run-state.json"
    cfg = service_config(tmp_path, free_udp_ports(2))
    for exc in (ConfigError("link.url", "refused"), KeyboardInterrupt()):

        def fail(*_args, exc=exc):
            raise exc

        svc = Service(cfg)
        monkeypatch.setattr(svc.link, "open", fail)
        with pytest.raises(type(exc)):
            svc.run()
        assert written(path)["state"] == "clean-exit"
        assert hold_reason(read_run_state(path)) is None
        monkeypatch.undo()
    monkeypatch.setattr("companion.service.service.open_state_log", fail)
    with pytest.raises(KeyboardInterrupt):
        Service(cfg)
    assert written(path)["state"] == "clean-exit"
