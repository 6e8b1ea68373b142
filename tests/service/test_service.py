"""The service shell: clocks, the local command interface, the sequence and link failsafes
(against the physics-free FakeAutopilot, in a thread), the CLI's configuration errors."""

from __future__ import annotations

import functools
import json
import os
import threading
import time
from dataclasses import replace

import pytest

from companion.cli import main
from companion.io.clock import LockstepClock, RealtimeClock, make_clock
from companion.logs.log_files import RotatingStateLog
from companion.logs.state_log import read_state_log
from companion.mavlink.env import mavlink
from companion.service import run_logs as run_logs_module
from companion.service.command_socket import send_command
from companion.service.config import service_config_from_mapping
from companion.service.log_writer import QueuedStateLog
from companion.service.service import Service
from tests.e2e_helpers import FakeAutopilot, free_udp_ports, wait_for


# -- clocks -------------------------------------------------------------------------------------
def test_realtime_wait_until_is_precise_and_polls():
    clock = RealtimeClock()
    polls = []
    deadline = clock.now() + 0.03
    assert clock.wait_until(deadline, polls.append)
    late = clock.now() - deadline
    assert 0.0 <= late < 0.005  # generous: shared CI cores; the benchmark measures jitter
    assert polls and max(polls) <= 0.03


def test_realtime_wait_returns_false_after_max_block():
    clock = RealtimeClock()
    assert not clock.wait_until(clock.now() + 1.0, lambda t: time.sleep(t), max_block=0.02)


def test_lockstep_clock_advances_only_by_observation():
    clock = LockstepClock()
    assert clock.now() == 0.0 and clock.stamp(1.5) == 1.5 and clock.stamp(None) == 0.0
    # before the first ATTITUDE not even "now" is reached: no cycle on a state never sent
    assert not clock.wait_until(-1e-6, lambda t: time.sleep(min(t, 0.01)), max_block=0.02)
    clock.observe(0.04)
    clock.observe(0.02)  # older: ignored
    assert clock.now() == 0.04
    assert not clock.wait_until(0.06, lambda t: time.sleep(min(t, 0.01)), max_block=0.03)
    assert clock.wait_until(0.06, lambda t: clock.observe(0.06))
    with pytest.raises(ValueError):
        make_clock("sundial")


# -- the service against the fake autopilot ------------------------------------------------------
def service_config(tmp_path, ports, **sequence):
    """Lockstep against the fake autopilot; it takes off by itself unless ``sequence`` says
    otherwise; commands at ``tmp_path/commands.sock``, the run state in ``tmp_path``.  The fake
    has no physics (it never lifts off), so the lift-off check and the ground-contact failsafe
    are off."""
    link, mocap = ports[:2]
    sequence = {"auto_arm": True, "auto_takeoff": True,
                "run_state": str(tmp_path / "run-state.json"), **sequence}  # fmt: skip
    return service_config_from_mapping(
        {
            "link": {
                "url": f"udpin:127.0.0.1:{link}",
                "clock": "lockstep",
                "heartbeat_timeout": 1.2,
            },  # fmt: skip
            "mocap": {"listen": f"127.0.0.1:{mocap}"},
            "commands": {"enabled": True, "socket": str(tmp_path / "commands.sock")},
            "sequence": sequence,
            "logging": {"directory": str(tmp_path)},
            "spinup": {"enabled": False},
            "failsafe": {"ground_contact": False},
        }
    )


class Running:
    """A Service in a thread, always stopped."""

    def __init__(self, cfg, **kwargs) -> None:
        self.service = Service(cfg, **kwargs)
        self.thread = threading.Thread(target=self.service.run, daemon=True)
        self.thread.start()

    def stop(self) -> int | None:
        self.service.request_stop()
        self.thread.join(timeout=10.0)
        if self.thread.is_alive():
            self.service.request_stop()
            self.thread.join(timeout=5.0)
        return self.service.exit_code


class Recorder:
    def __init__(self) -> None:
        self.calls: list[str] = []
        self.cycles = 0
        self.computed = 0
        self.unwoken = 0  # cycles queued since the last wake_if_queued
        self.events: list = []
        self.link_status: list[dict] = []

    def ready(self) -> None:
        self.calls.append("ready")

    def status(self, text: str) -> None:
        self.calls.append(f"status:{text}")

    def watchdog(self) -> None:
        self.cycles += 1

    def stopping(self) -> None:
        self.calls.append("stopping")

    def publish_cycle(self, snap, wake=True) -> None:
        assert snap.compute_s is None or 0.0 < snap.compute_s < 1.0
        assert not wake  # the service wakes the publisher when its loop goes idle
        self.computed += 1
        self.unwoken += 1

    def wake_if_queued(self) -> None:
        self.unwoken = 0

    def set_link_status(self, **fields) -> None:
        self.link_status.append(fields)

    def publish_event(self, event) -> None:
        self.events.append(event)

    def poll_commands(self):
        return []


def armed_detail(hooks: Recorder) -> str:
    """The link detail the service last reported (``""`` before any)."""
    details = [f["detail"] for f in hooks.link_status if "detail" in f]
    return details[-1] if details else "disarmed"


def test_sequence_offboard_arm_takeoff_and_hooks(tmp_path):
    ports = free_udp_ports(2)
    hooks = Recorder()
    with FakeAutopilot(ports[0], mocap_port=ports[1]) as ap:
        run = Running(service_config(tmp_path, ports), watchdog=hooks, telemetry=hooks)
        try:
            assert wait_for(lambda: run.service.core.mode.value in ("takeoff", "hold"), 10.0)
            assert wait_for(lambda: hooks.cycles > 50, 10.0)
            assert ap.offboard and ap.armed
            t_first = ap.actuators[0][0]
            reply = send_command({"cmd": "status"}, tmp_path / "commands.sock")
            assert reply["ok"] and reply["armed"] and reply["offboard"]
            assert wait_for(lambda: "disarmed" not in armed_detail(hooks), 5.0)
        finally:
            assert run.stop() == 0
    assert hooks.calls[0] == "ready" and hooks.calls[-1] == "stopping"
    assert hooks.cycles > 50 and any(e.kind == "mode" for e in hooks.events)
    assert hooks.computed >= hooks.cycles  # every cycle published, with its compute time
    assert hooks.unwoken == 0  # every queued cycle was followed by a wake before the loop idled
    assert hooks.link_status and hooks.link_status[0]["connected"] is True
    # the link detail follows the arming, not the state the link came up in (disarmed)
    details = [f["detail"] for f in hooks.link_status if "detail" in f]
    assert (
        details[0].startswith("autopilot heartbeat from 127.0.0.1:") and ": disarmed" in details[0]
    )
    assert any(d.startswith(details[0].rpartition(": ")[0] + ": armed, ") for d in details)
    log = read_state_log(tmp_path / "latest.state.jsonl")
    # the fake stamps a setpoint with its own time on arrival, which may be one free-running
    # period after the ATTITUDE the cycle ran on
    assert log.header["clock"] == "lockstep" and log.records[0]["t"] >= t_first - ap.period
    assert any(e["event"] == "shutdown" for e in log.events)
    assert all(r["c"] == [0.0] * 4 for r in log.records if r["mode"] == "idle")
    (summary,) = [json.loads(e["detail"]) for e in log.events if e["event"] == "summary"]
    # written by the state log's thread, every cycle's record is in the file, none dropped
    assert len(log.records) == summary["cycles"] == summary["state_log"]["records"]
    assert summary["state_log"]["dropped_records"] == 0 and log.bad_lines == 0
    assert 0.0 < summary["cpu_percent"] < 100.0 * os.cpu_count()  # the loop's CPU, over the run
    cpus = sorted(os.sched_getaffinity(0))  # and its context: where it ran, how those CPUs idle
    assert summary["cpus"] == cpus and list(summary["idle_latency"]) == [str(c) for c in cpus]
    assert all(v == "?" or v == "n/a" or v.isdigit() for v in summary["idle_latency"].values())


class DropRecorder(Recorder):
    def __init__(self) -> None:
        super().__init__()
        self.log_dropped: list[int] = []

    def publish_cycle(self, snap, wake=True) -> None:
        super().publish_cycle(snap, wake)
        self.log_dropped.append(snap.state_log_dropped)


def test_a_stuck_state_log_write_does_not_stall_the_loop_and_drops_are_reported(
    tmp_path, monkeypatch
):
    """The state log's file write blocks (a stalled disk): the loop keeps cycling and
    streaming; the records the small queue cannot hold are counted (health, summary) and
    reported in the log as a ``dropped`` event once the disk is back."""
    gate, stuck = threading.Event(), threading.Event()
    real = RotatingStateLog.record

    def stalled(self, rec):
        if not gate.is_set():
            stuck.set()
            gate.wait(30.0)
        real(self, rec)

    monkeypatch.setattr(RotatingStateLog, "record", stalled)
    monkeypatch.setattr(run_logs_module, "QueuedStateLog",
                        functools.partial(QueuedStateLog, capacity=10))  # fmt: skip
    ports = free_udp_ports(2)
    hooks = DropRecorder()
    with FakeAutopilot(ports[0], mocap_port=ports[1]) as ap:
        run = Running(service_config(tmp_path, ports), telemetry=hooks)
        svc = run.service
        try:
            assert stuck.wait(10.0)
            c0, sent0 = svc.stats.cycles, len(ap.actuators)
            assert wait_for(lambda: svc.stats.cycles > c0 + 40, 10.0)  # the loop goes on
            assert len(ap.actuators) > sent0 + 30 and not gate.is_set()
            assert svc.state_log.stats.dropped_records > 0
            gate.set()
            n = svc.state_log.stats.written
            assert wait_for(lambda: svc.state_log.stats.written > n + 20, 10.0)
        finally:
            gate.set()
            assert run.stop() == 0
    stats = svc.state_log.stats
    log = read_state_log(tmp_path / "latest.state.jsonl")
    assert log.bad_lines == 0 and stats.dropped_events == 0
    assert len(log.records) + stats.dropped_records == svc.stats.cycles
    reported = [json.loads(e["detail"]) for e in log.events if e["event"] == "dropped"]
    assert reported and sum(d["records"] for d in reported) == stats.dropped_records
    assert max(hooks.log_dropped) > 0 and hooks.log_dropped == sorted(hooks.log_dropped)
    assert any(e["event"] == "summary" for e in log.events)


def test_link_loss_stops_the_stream_and_reconnect_does_not_take_off(tmp_path):
    ports = free_udp_ports(2)
    with FakeAutopilot(ports[0], mocap_port=ports[1]) as ap:
        run = Running(service_config(tmp_path, ports))
        svc = run.service
        try:
            assert wait_for(lambda: svc.core.mode.value == "hold", 10.0)
            ap.paused = True
            assert wait_for(lambda: not svc.link.status.connected, 3.0)
            n = len(ap.actuators)
            time.sleep(0.3)
            assert len(ap.actuators) == n  # the stream stopped
            assert svc.core.mode.value == "idle"
            ap.paused = False
            assert wait_for(lambda: svc.link.status.connected, 3.0)
            assert wait_for(lambda: len(ap.actuators) > n + 20, 3.0)  # streams again
            assert svc.core.mode.value == "idle" and svc.link.counters.reconnects == 1
            assert all(c == (0.0,) * 8 for _, c in ap.actuators[-10:])
            reply = send_command({"cmd": "takeoff"}, tmp_path / "commands.sock")
            assert reply["ok"]
            assert wait_for(lambda: svc.core.mode.value in ("takeoff", "hold"), 5.0)
        finally:
            run.stop()
    kinds = [e["event"] for e in read_state_log(tmp_path / "latest.state.jsonl").events]
    assert "failsafe" in kinds and kinds.count("link") == 2


def test_the_health_carries_the_autopilots_battery_as_each_sample_comes(tmp_path):
    ports = free_udp_ports(2)
    hooks = Recorder()
    cells = [3800] * 4 + [0xFFFF] * 6

    def battery(remaining: int, state: int):
        return ap.mav.battery_status_encode(0, 0, 1, 2500, cells, 500, -1, -1, remaining, 0,
                                            state)  # fmt: skip

    def reported() -> list:
        return [f["battery_status"] for f in hooks.link_status if "battery_status" in f]

    with FakeAutopilot(ports[0], mocap_port=ports[1]) as ap:
        run = Running(service_config(tmp_path, ports), watchdog=hooks, telemetry=hooks)
        try:
            assert wait_for(lambda: run.service.link.status.connected, 10.0)
            ap.send(battery(62, mavlink.MAV_BATTERY_CHARGE_STATE_OK))
            assert wait_for(lambda: len(reported()) == 1, 5.0)
            ap.send(battery(61, mavlink.MAV_BATTERY_CHARGE_STATE_OK))  # the same level, drained
            assert wait_for(lambda: len(reported()) == 2, 5.0)
        finally:
            run.stop()
    first, second = reported()
    assert first == {"level": "ok", "remaining": pytest.approx(0.62), "voltage": 15.2}
    assert second["remaining"] == pytest.approx(0.61)  # not the level's first figures
    texts = [f["battery"] for f in hooks.link_status if "battery" in f]
    assert texts == ["ok (62 %, 15.20 V)", "ok (61 %, 15.20 V)"]  # the text, as before


@pytest.mark.parametrize("refused", [False, True])
def test_realtime_priority_is_the_loops_alone_and_a_refusal_still_flies(
    tmp_path, monkeypatch, refused
):
    if refused:  # as for a user without CAP_SYS_NICE or LimitRTPRIO
        monkeypatch.setattr(
            "companion.service.service.set_fifo", lambda p: f"no right to priority {p}"
        )
    ports = free_udp_ports(2)
    cfg = replace(
        service_config(tmp_path, ports),
        scheduling=service_config_from_mapping(
            {"scheduling": {"realtime_priority": 20}}
        ).scheduling,
    )
    with FakeAutopilot(ports[0], mocap_port=ports[1]):
        run = Running(cfg)
        try:
            assert wait_for(lambda: run.service.core.mode.value == "hold", 10.0)
            loop = os.sched_getscheduler(run.thread.native_id)
            applied = run.service.stats.realtime_priority
        finally:
            assert run.stop() == 0
    assert os.sched_getscheduler(0) != os.SCHED_FIFO  # the test's own thread: untouched
    (event,) = [e for e in read_state_log(tmp_path / "latest.state.jsonl").events
                if e["event"] == "scheduling"]  # fmt: skip
    if applied:  # granted (root, or LimitRTPRIO >= 20)
        assert not refused and applied == 20 and loop == os.SCHED_FIFO
        assert event["detail"] == "control loop on SCHED_FIFO 20"
    else:
        assert loop != os.SCHED_FIFO and event["detail"].startswith("normal priority: ")
        assert "priority 20" in event["detail"]


def test_commands_applied_between_cycles(tmp_path):
    ports = free_udp_ports(2)
    to = tmp_path / "commands.sock"
    with FakeAutopilot(ports[0], mocap_port=ports[1]) as _ap:
        run = Running(service_config(tmp_path, ports, auto_takeoff=False))
        svc = run.service
        try:
            assert wait_for(lambda: svc.link.status.armed, 10.0)
            assert svc.core.mode.value == "idle"
            assert send_command({"cmd": "land"}, to)["ok"] is False  # not flying
            assert send_command({"cmd": "takeoff", "z": 0.5}, to)["ok"]
            assert wait_for(lambda: svc.core.mode.value in ("takeoff", "hold"), 5.0)
            assert send_command({"cmd": "adapt", "on": True}, to)["message"] == "adaptation on"
            assert svc.core.adaptation_enabled
            reply = send_command({"cmd": "setpoint", "x": 0, "y": 0, "z": 9.0}, to)
            assert reply["ok"] is False and "mission.max_altitude = 2 m" in reply["message"]
            reply = send_command({"cmd": "disarm"}, to)  # in the air: refused, land named
            assert reply["ok"] is False and "'land'" in reply["message"] and svc.link.status.armed
            assert svc.core.mode.value in ("takeoff", "hold")
            assert send_command({"cmd": "disarm", "force": True}, to)["ok"]
            assert wait_for(lambda: not svc.link.status.armed, 3.0)
        finally:
            run.stop()


def test_shadow_mode_never_commands_the_vehicle_and_refuses_flight_commands(tmp_path):
    """[control] mode = "shadow": no OFFBOARD request, no arming, no setpoint, even with
    auto_arm / auto_takeoff on; the motor outputs are requested; flight commands are refused;
    the watchdog is still fed and a stop request exits 0 at once."""
    ports = free_udp_ports(2)
    hooks = Recorder()
    cfg = service_config(tmp_path, ports)
    cfg = replace(cfg, control=replace(cfg.control, mode="shadow"))
    to = tmp_path / "commands.sock"
    with FakeAutopilot(ports[0], mocap_port=ports[1], mocap_up=0.0) as ap:
        run = Running(cfg, watchdog=hooks, telemetry=hooks)
        try:
            assert wait_for(lambda: run.service.stats.cycles > 50, 10.0)
            reply = send_command({"cmd": "takeoff", "z": 0.5}, to)
            assert reply["ok"] is False and "shadow mode" in reply["message"]
            assert send_command({"cmd": "status"}, to)["control_mode"] == "shadow"
        finally:
            assert run.stop() == 0
    assert ap.actuators == [] and not ap.armed and not ap.offboard
    assert set(ap.commands) == {mavlink.MAV_CMD_SET_MESSAGE_INTERVAL}
    assert hooks.cycles > 50  # the watchdog is fed without a setpoint stream
    assert any(e.kind == "shadow" and "never OFFBOARD" in e.detail for e in hooks.events)
    log = read_state_log(tmp_path / "latest.state.jsonl")
    assert not any(r["sent"] for r in log.records)


# -- the CLI -------------------------------------------------------------------------------------
def test_run_config_error_exits_2_naming_the_key(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text("[link]\nbaud = 12\n")
    assert main(["run", "--config", str(bad)]) == 2
    assert "link.baud" in capsys.readouterr().err
    assert main(["run", "--mocap-listen", "nowhere"]) == 2
    assert "mocap.listen" in capsys.readouterr().err
    (tmp_path / "typo.toml").write_text("[sequence]\nland_afterr = 3\n")
    assert main(["run", "--config", str(tmp_path / "typo.toml")]) == 2
    assert "sequence.land_afterr" in capsys.readouterr().err


def test_command_cli_without_a_service_fails_cleanly(tmp_path, capsys):
    path = str(tmp_path / "none.sock")
    assert main(["command", "status", "--socket", path, "--timeout", "0.2"]) == 1
    assert f"no command socket at {path}" in capsys.readouterr().err
    assert main(["command", "adapt", "maybe", "--socket", path]) == 2
    assert main(["command", "land", "--force", "--socket", path]) == 2
    assert "--force goes with disarm only" in capsys.readouterr().err


def test_realtime_cycles_keep_the_phase_of_the_heartbeats_arrival(tmp_path):
    """Realtime reads the link late (kernel stamps): the first cycle time lies on the dt grid
    from the HEARTBEAT's arrival, not wherever the late read happened to be."""
    cfg = service_config(tmp_path, free_udp_ports(2))
    cfg = replace(cfg, link=replace(cfg.link, clock="realtime"))
    service = Service(cfg)
    try:
        assert service.link.open() and service.link.reads_late
        now = service.clock.now()
        hb = now - 0.047
        service.link.status.last_heartbeat_t = hb
        t = service._first_cycle_time()
        k = (t - hb) / service.dt
        assert t >= now and abs(k - round(k)) < 1e-6 and t - now < service.dt
    finally:
        service.close()


class GroundCommands(Recorder):
    """Telemetry whose poll_commands hands the service what a Zenoh ground station sent, parsed
    as the queryable parses it; the replies are kept."""

    def __init__(self) -> None:
        super().__init__()
        self.queued: list = []
        self.replies: list[dict] = []

    def send(self, payload: bytes) -> None:
        from companion.core.commands import parse_command

        self.queued.append(parse_command(payload))

    def poll_commands(self):
        got, self.queued = self.queued, []
        return [(cmd, self.replies.append) for cmd in got]


def test_ground_station_commands_get_the_same_limits_and_force_rule(tmp_path):
    ports = free_udp_ports(2)
    ground = GroundCommands()
    with FakeAutopilot(ports[0], mocap_port=ports[1]) as ap:
        run = Running(service_config(tmp_path, ports, auto_takeoff=False), telemetry=ground)
        svc = run.service
        try:
            assert wait_for(lambda: ap.armed, 10.0)
            ground.send(b'{"cmd": "takeoff", "z": 3.5}')
            assert wait_for(lambda: len(ground.replies) == 1, 5.0)
            assert (
                not ground.replies[0]["ok"]
                and "mission.max_altitude" in ground.replies[0]["message"]
            )
            assert svc.core.mode.value == "idle"
            ground.send(b'{"cmd": "takeoff", "z": 1.0}')
            assert wait_for(lambda: svc.core.mode.value in ("takeoff", "hold"), 5.0)
            ground.send(b'{"cmd": "setpoint", "x": 9, "y": 0, "z": 1}')
            ground.send(b'{"cmd": "disarm"}')
            assert wait_for(lambda: len(ground.replies) == 4, 5.0)
            setpoint, disarm = ground.replies[2:]
            assert not setpoint["ok"] and "mission.arena_x" in setpoint["message"]
            assert not disarm["ok"] and "'land'" in disarm["message"] and ap.armed
            ground.send(b'{"cmd": "land"}')
            assert wait_for(lambda: len(ground.replies) == 5 and ground.replies[4]["ok"], 5.0)
        finally:
            assert run.stop() == 0


def test_the_command_cli_reaches_a_running_service(tmp_path, capsys):
    ports = free_udp_ports(2)
    sock = str(tmp_path / "commands.sock")
    with FakeAutopilot(ports[0], mocap_port=ports[1]):
        run = Running(service_config(tmp_path, ports, auto_takeoff=False))
        try:
            assert wait_for(lambda: run.service.link.status.armed, 10.0)
            assert main(["command", "status", "--socket", sock]) == 0
            assert capsys.readouterr().out.startswith("mode idle")
            assert main(["command", "takeoff", "9", "--socket", sock]) == 1
            assert "'z' = 9 m is above mission.max_altitude" in capsys.readouterr().out
            assert main(["command", "takeoff", "--socket", sock]) == 0
            assert wait_for(lambda: run.service.core.mode.value == "hold", 10.0)
            assert main(["command", "disarm", "--socket", sock]) == 1
            assert main(["command", "disarm", "--force", "--socket", sock, "--json"]) == 0
            assert '"ok": true' in capsys.readouterr().out.splitlines()[-1]
        finally:
            run.stop()


@pytest.mark.parametrize("require", [False, True])
def test_an_autopilot_that_never_answers_the_geometry_flies_unchecked_or_not_at_all(
    tmp_path, require
):
    """The fake autopilot has no parameters: after the bounded retries a warning and the
    flight, or with ``require_autopilot_geometry`` no OFFBOARD, no arming, and the reason."""
    ports = free_udp_ports(2)
    cfg = service_config(tmp_path, ports, require_autopilot_geometry=require)
    with FakeAutopilot(ports[0], mocap_port=ports[1]) as ap:
        run = Running(cfg)
        try:
            seq = run.service.sequence.state
            assert wait_for(lambda: not seq.geometry_wait, 10.0)
            if not require:
                assert wait_for(lambda: ap.offboard and ap.armed, 10.0)
            else:
                assert wait_for(lambda: seq.phase.startswith("refusing to fly"), 5.0)
                reply = send_command({"cmd": "takeoff"}, tmp_path / "commands.sock")
                assert not reply["ok"] and "no answer for CA_ROTOR_COUNT" in reply["message"]
                assert "require_autopilot_geometry" in reply["message"]
                assert not ap.offboard and not ap.armed
                assert mavlink.MAV_CMD_COMPONENT_ARM_DISARM not in ap.commands
        finally:
            assert run.stop() == 0
    (geometry,) = [e["detail"] for e in read_state_log(tmp_path / "latest.state.jsonl").events
                   if e["event"] == "geometry"]  # fmt: skip
    assert "autopilot geometry not checked: no answer for CA_ROTOR_COUNT" in geometry
