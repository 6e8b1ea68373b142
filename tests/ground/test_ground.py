"""The ground station: fleet view, recordings, reports, the mocap relay, the ``ground`` CLI.

Pure pieces are tested without sockets; the rest on 127.0.0.1 with explicit free ports, every
process stopped in a ``finally`` or fixture.
"""

from __future__ import annotations

import json
import math
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from companion.core.frames import AxisMap, ctrl_to_ned
from companion.ground.mocap_relay import (
    MocapRelay,
    motioncapture_frames,
    parse_options,
)
from companion.ground.recording import (
    Recorder,
    cycle_records,
    file_kind,
    load_flights,
    read_recording,
)
from companion.ground.report import build_report
from companion.ground.view import FleetView, render
from companion.logs.log_files import LogDirectory, RotatingStateLog
from companion.logs.state_log import cycle_record
from companion.mavlink.env import mavlink
from companion.service.config import TelemetryConfig
from companion.telemetry.messages import encode
from companion.telemetry.publisher import ZenohTelemetry
from companion.telemetry.snapshot import CycleSnapshot
from lab.harness import free_tcp_port
from tests.e2e_helpers import wait_for
from tests.telemetry.test_telemetry import hovering_core, run_loop

REPO = Path(__file__).resolve().parents[2]


def wait_peer(session, timeout: float, count: int = 1) -> bool:
    """True once ``session`` has ``count`` peers, False after ``timeout`` s."""
    deadline = time.monotonic() + timeout
    while len(list(session.info.peers_zid())) < count:
        if time.monotonic() > deadline:
            return False
        time.sleep(0.05)
    return True


def ground_cli(*args: str, **kw) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "companion.ground", *args],
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        **kw,
    )


@pytest.fixture
def procs():
    started: list[subprocess.Popen] = []
    yield started
    for p in started:
        if p.poll() is None:
            p.kill()
        p.wait(timeout=5)


# -- mocap axes -----------------------------------------------------------------------------------
def quat_to_matrix(q) -> np.ndarray:
    w, x, y, z = q
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


@pytest.mark.parametrize("spec", ["yup", "zup", "-z,x,-y", "y,x,-z"])
def test_axis_map_rotates_position_and_attitude_consistently(spec):
    axes = AxisMap.parse(spec)
    m = axes.matrix
    assert np.linalg.det(m) == pytest.approx(1.0)
    rng = np.random.default_rng(3)
    for _ in range(20):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        p = rng.normal(size=3)
        np.testing.assert_allclose(axes.vector(p), m @ p)
        q_ned = axes.quaternion(tuple(q))
        np.testing.assert_allclose(quat_to_matrix(q_ned), m @ quat_to_matrix(q) @ m.T, atol=1e-12)


def test_axis_presets_match_the_conventions():
    # z-up with x north, y west is the controller's world frame: frames.ctrl_to_ned.
    assert AxisMap.parse("zup").vector((1.0, 2.0, 3.0)) == ctrl_to_ned((1.0, 2.0, 3.0))
    # OptiTrack's y-up: up is -down, mocap z is east.
    assert AxisMap.parse("yup").vector((1.0, 2.0, 3.0)) == (1.0, 3.0, -2.0)
    # A body yawed +90 deg about mocap y (up) turns left: -90 deg yaw in NED.
    s = math.sqrt(0.5)
    w, x, y, z = AxisMap.parse("yup").quaternion((s, 0.0, s, 0.0))
    assert 2 * math.atan2(z, w) == pytest.approx(-math.pi / 2)
    for bad in ("x,y,-z", "x,x,-z", "x,y", "up"):  # x,y,-z is a reflection
        with pytest.raises(ValueError):
            AxisMap.parse(bad)


def test_relay_sends_only_fresh_bodies():
    relay = MocapRelay("cf1", ("127.0.0.1", 9), AxisMap.parse("zup"), max_repeats=3)
    try:
        good = {"cf1": ((0.1, 0.2, 0.3), (1.0, 0.0, 0.0, 0.0))}
        assert relay.datagram(1.0, {"other": good["cf1"]}) is None
        assert relay.datagram(1.01, {"cf1": ((math.nan, 0, 0), (1, 0, 0, 0))}) is None
        assert relay.datagram(1.02, {"cf1": ((0, 0, 0), (0, 0, 0, 0))}) is None
        sent = [relay.datagram(1.03 + 0.01 * i, good) for i in range(6)]
        assert [d is not None for d in sent] == [True] * 4 + [False] * 2  # frozen after 3
        st = relay.stats
        assert (st.missing, st.invalid, st.frozen, st.frames) == (1, 2, 2, 9)
        msg = mavlink.MAVLink(None).parse_char(sent[0])
        assert msg.get_type() == "ATT_POS_MOCAP"
        assert (msg.get_srcSystem(), msg.get_srcComponent()) == (255, 197)
        assert (msg.x, msg.y, msg.z) == pytest.approx((0.1, -0.2, -0.3))
        assert "missing 1 invalid 2 frozen 2" in st.line(time.monotonic())
    finally:
        relay.close()


def receive_mocap(sock: socket.socket, duration: float) -> list:
    parser = mavlink.MAVLink(None)
    got = []
    deadline = time.monotonic() + duration
    sock.settimeout(0.05)
    while time.monotonic() < deadline:
        try:
            data = sock.recv(1024)
        except TimeoutError:
            continue
        got += [m for m in parser.parse_buffer(data) or [] if m.get_type() == "ATT_POS_MOCAP"]
    return got


@pytest.fixture
def udp_receiver():
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    yield sock
    sock.close()


def test_mock_mocap_to_relay_to_udp_gives_the_ned_pose(udp_receiver):
    """motioncapture's mock backend (y-up, like OptiTrack) -> relay -> ATT_POS_MOCAP."""
    s = math.sqrt(0.5)
    bodies = f"cf1(0.5,0.8,-0.25,{s},0,{s},0);other(9,9,9,1,0,0,0)"
    frames = motioncapture_frames("mock", parse_options([f"rigid_bodies={bodies}"]))
    relay = MocapRelay("cf1", udp_receiver.getsockname(), AxisMap.parse("yup"))
    stop = threading.Event()
    lines: list[str] = []
    th = threading.Thread(target=relay.run, args=(frames, stop, lines.append, 0.2))
    th.start()
    try:
        got = receive_mocap(udp_receiver, 0.6)
    finally:
        stop.set()
        th.join(timeout=3)
        relay.close()
    assert len(got) >= 20  # the mock runs at 100 Hz
    m = got[-1]
    assert (m.get_srcSystem(), m.get_srcComponent()) == (255, 197)
    assert (m.x, m.y, m.z) == pytest.approx((0.5, -0.25, -0.8))  # N = x, E = z, D = -y
    yaw = 2 * math.atan2(m.q[3], m.q[0])
    assert yaw == pytest.approx(-math.pi / 2, abs=1e-6)
    usec = [g.time_usec for g in got]
    assert usec == sorted(set(usec))
    assert lines and "sent" in lines[-1]


def test_relay_cli_does_not_relay_a_body_the_mocap_does_not_see(udp_receiver, procs):
    port = udp_receiver.getsockname()[1]
    args = ["mocap-relay", "--backend", "mock", "--option", "rigid_bodies=cf2(1,1,1,1,0,0,0)"]
    p = ground_cli(*args, "--body", "cf1", "--to", f"127.0.0.1:{port}", "--duration", "1.0")
    procs.append(p)
    got = receive_mocap(udp_receiver, 1.2)
    out, err = p.communicate(timeout=10)
    assert got == []
    assert p.returncode == 3, err
    assert "sent    0.0/s" in out and "missing" in out


# -- the fleet view -------------------------------------------------------------------------------
def msg(**kw) -> bytes:
    return encode({"v": 1, **kw})


def test_fleet_view_shows_each_vehicle_and_counts_garbage():
    fleet = FleetView()
    now = 100.0
    for vid in ("uav1", "uav2"):
        fleet.update(
            f"adaptive/{vid}/state",
            msg(
                seq=1,
                t=3.0,
                mode="hold",
                e=[0.01, 0.002, -0.001, 0.0],
                v_prime=1e-3,
                beta=[0.8, 0.0, 0.0, 0.0],
            ),
            now,
        )
        fleet.update(f"adaptive/{vid}/a_hat", msg(seq=1, rel_dev=0.123), now)
        fleet.update(f"adaptive/{vid}/events", msg(t=2.5, kind="adaptation", detail="on"), now)
        timing = msg(period_p50_ms=20.0, period_p99_ms=21.5, cpu_percent=2.91)
        fleet.update(f"adaptive/{vid}/timing", timing, now)
        battery = {"level": "low", "remaining": 0.14, "voltage": 14.82} if vid == "uav1" else 7
        link = {"connected": True, "detail": "armed", "battery_status": battery}
        health = msg(failsafe=None, mocap_age=0.01, state_log_dropped=4 if vid == "uav2" else 0,
                     link=link)  # fmt: skip
        fleet.update(f"adaptive/{vid}/health", health, now)
    fleet.update("adaptive/uav1/state", b"\x00garbage", now)
    fleet.update("adaptive/uav1/unknown", msg(x=1), now)
    fleet.update("not/a/telemetry/key", msg(x=1), now)
    text = render(fleet, now + 0.5)
    assert "2 vehicle(s), 3 unreadable" in text
    assert text.index("uav1") < text.index("uav2")
    assert "mode hold" in text and "0.123" in text and "adaptation: on" in text
    assert "z~ +1.000 cm" in text and "p99 21.50 ms" in text and "cpu 2.9 %" in text
    assert text.index("log drops 0") < text.index("uav2") < text.index("log drops 4")
    # the autopilot's battery on its own (a malformed one as a dash), not inside the link's text
    assert text.index("battery low 14 % 14.82 V") < text.index("uav2") < text.index("battery -")
    assert "link {'connected': True, 'detail': 'armed'}" in text
    fleet.update("adaptive/uav2/health", msg(link={"battery": "critical (6 %, 14.10 V)"}), now)
    assert "battery critical (6 %, 14.10 V)" in render(fleet, now + 0.5)  # an older service's


def test_the_record_summary_says_which_cycles_of_each_vehicle_it_holds():
    from companion.ground.cli import record_coverage

    fleet = FleetView()
    for seq in [*range(40, 60), *range(61, 101)]:  # joined at cycle 40, cycle 60 lost
        fleet.update("adaptive/uav1/state", msg(seq=seq, t=0.02 * seq, mode="hold"), 1.0)
    for seq in range(1, 11):
        fleet.update("adaptive/uav2/state", msg(seq=seq, t=0.02 * seq, mode="hold"), 1.0)
    fleet.update("adaptive/uav3\x1b[2J/health", msg(failsafe=None), 1.0)
    assert record_coverage(fleet) == [
        "uav1: cycles 40..100, 60 recorded (98.4 %); its first 39 cycles are not in the "
        "recording (before it connected)",
        "uav2: cycles 1..10, 10 recorded (100.0 %)",
        "uav3\\x1b[2J: no state samples",
    ]


# -- recordings -----------------------------------------------------------------------------------
def test_a_cut_off_recording_is_still_readable(tmp_path):
    path = tmp_path / "rec.jsonl"
    rec = Recorder(path, "adaptive/**")
    for seq in range(1, 6):
        rec.write("adaptive/v1/state", msg(seq=seq, t=0.02 * seq, mode="hold"), time.time())
    rec.write("adaptive/v1/state", b"garbage", time.time())
    rec.close()
    text = path.read_text()
    path.write_text(text + text.splitlines()[1][:25])  # a half-written last line
    got = read_recording(path)
    assert len(got.samples) == 5 and got.bad_lines == 1 and got.bad_payloads == 1
    assert [r["seq"] for r in cycle_records(got)["v1"]] == [1, 2, 3, 4, 5]
    assert file_kind(path) == "recording"


def fly_and_publish(telemetry, log_path: Path, duration: float = 30.0, t_on: float = 8.0):
    """An in-process SITL flight whose cycles go to the state log and to telemetry, paced so the
    publisher thread keeps up (the loop would run 50x faster than real time otherwise)."""
    from sitl.plant.vehicle import load_vehicle
    from sitl.simulate import fly, paper_scenario

    writer = RotatingStateLog(
        LogDirectory(log_path.parent),
        {"source": "test", "vehicle_id": "vehicle1"},
        stem=log_path.name.removesuffix(".jsonl"),
    )

    def observer(out, core, plant) -> None:
        writer.record(cycle_record(out, core.controller.a_hat))
        telemetry.publish_cycle(CycleSnapshot.of(out, core))
        time.sleep(0.0015)

    try:
        fly(load_vehicle("paper"), paper_scenario(duration, t_on), seed=2, observer=observer)
    finally:
        writer.close()


def test_report_from_a_recording_equals_the_report_from_the_state_log(tmp_path, procs):
    port = free_tcp_port()
    tm = ZenohTelemetry(TelemetryConfig(listen=(f"tcp/127.0.0.1:{port}",)))
    rec_path = tmp_path / "flight.rec.jsonl"
    log_path = tmp_path / "flight.state.jsonl"
    try:
        rec = ground_cli("record", str(rec_path), "--connect", f"tcp/127.0.0.1:{port}")
        procs.append(rec)
        assert "ground record" in rec.stderr.readline()
        assert wait_peer(tm.session, 5.0)
        time.sleep(1.0)  # the recorder's subscription reaches the vehicle
        fly_and_publish(tm, log_path, duration=24.0, t_on=8.0)
        time.sleep(0.5)
        rec.send_signal(signal.SIGINT)
        _, err = rec.communicate(timeout=10)
        assert rec.returncode == 0, err
    finally:
        tm.close()
    assert tm.stats.queue_drops == 0
    assert file_kind(log_path) == "state-log"
    from_rec = build_report(rec_path, tmp_path / "rec-figs")
    from_log = build_report(log_path, tmp_path / "log-figs")
    assert from_rec.table == from_log.table
    assert from_rec.summaries == from_log.summaries
    a, b = from_rec.series["vehicle1"], from_log.series["vehicle1"]
    np.testing.assert_array_equal(a.t, b.t)
    np.testing.assert_array_equal(a.e, b.e)
    assert [p.name for p in from_rec.figures] == [
        "fig6_states.png",
        "fig7_errors.png",
        "fig8_lyapunov.png",
    ]
    assert all(p.stat().st_size > 10_000 for p in from_rec.figures)
    out = subprocess.run(
        [sys.executable, "-m", "companion.ground", "report", str(rec_path), "--out",
         str(tmp_path / "cli-figs"), "--json", str(tmp_path / "m.json")],
        cwd=REPO, capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert out.returncode == 0, out.stderr
    assert from_log.table in out.stdout
    assert json.loads((tmp_path / "m.json").read_text())["vehicle1"]["t_on"] == pytest.approx(8.0)
    assert set(load_flights(log_path)) == {"vehicle1"}


def test_record_cli_killed_hard_leaves_a_readable_file(tmp_path, procs):
    port = free_tcp_port()
    tm = ZenohTelemetry(TelemetryConfig(listen=(f"tcp/127.0.0.1:{port}",)))
    path = tmp_path / "killed.jsonl"
    try:
        rec = ground_cli(
            "record", str(path), "--connect", f"tcp/127.0.0.1:{port}", "--flush", "0.05"
        )
        procs.append(rec)
        rec.stderr.readline()
        assert wait_peer(tm.session, 5.0)
        time.sleep(1.0)
        run_loop(tm, hovering_core(), 60)
        time.sleep(0.3)
        rec.kill()  # SIGKILL: no chance to close the file
        rec.wait(timeout=5)
    finally:
        tm.close()
    got = read_recording(path)
    assert got.header["schema"] == "adaptive-flight/zenoh-recording"
    assert len(cycle_records(got).get("vehicle1", [])) >= 30


# -- separate processes: sitl serve + companion run + ground ---------------------------------------
def telemetry_table(port: int, vehicle: str) -> dict:
    return {"telemetry": {"listen": [f"tcp/127.0.0.1:{port}"], "vehicle_id": vehicle}}


@pytest.fixture
def flights(tmp_path):
    from tests.e2e_helpers import start_flight

    started = []

    def make(name: str, **kwargs):
        sub = tmp_path / name
        sub.mkdir()
        f = start_flight(sub, **kwargs)
        started.append(f)
        return f

    yield make
    for f in started:
        f.stop()


@pytest.mark.slow
def test_sitl_flight_telemetry_delivery_and_report_from_the_recording(tmp_path, flights, procs):
    """A realtime (50 Hz) SITL flight: >= 99 % of the state samples reach `ground record` in
    another process, and its recording gives the same table and figures as the state log."""
    port = free_tcp_port()
    rec_path = tmp_path / "flight.rec.jsonl"
    f = flights(
        "uav1",
        lockstep=False,
        sequence={"adapt_after": 3.0, "land_after": 7.0, "exit_when_landed": True},
        companion_tables=telemetry_table(port, "uav1"),
    )
    rec = ground_cli("record", str(rec_path), "--connect", f"tcp/127.0.0.1:{port}")
    procs.append(rec)
    rec.stderr.readline()
    assert f.companion.wait(timeout=60.0) == 0, f.companion.output()[-3000:]
    time.sleep(0.5)
    rec.send_signal(signal.SIGTERM)
    _, err = rec.communicate(timeout=10)
    assert rec.returncode == 0, err
    log = f.state_log()
    got = {r["seq"] for r in cycle_records(read_recording(rec_path))["uav1"]}
    assert f"ground record: uav1: cycles {min(got)}..{max(got)}, " in err
    # seq n is the n-th cycle, i.e. the n-th record of the state log
    flying = [n for n, r in enumerate(log.records, 1) if r["mode"] not in ("idle", "landed")]
    assert len(flying) > 300
    assert len(got.intersection(flying)) >= 0.99 * len(flying)
    assert len(got) >= 0.99 * (max(got) - min(got) + 1)
    from_rec = build_report(rec_path, tmp_path / "rec", window=3.0)
    from_log = build_report(f.log_dir / "latest.state.jsonl", tmp_path / "log", window=3.0)
    # the report leaves out a cycle whose attitude was stale (no set-point streamed), which a
    # loaded host's realtime run can have
    streamed = [n for n in flying if log.records[n - 1]["stream"]]
    assert len(streamed) >= 0.99 * len(flying)
    assert len(from_log.series["uav1"].t) == len(streamed)
    if got.issuperset(flying):  # the usual case: nothing lost, the very same report
        assert from_rec.table == from_log.table
        np.testing.assert_array_equal(from_rec.series["uav1"].e, from_log.series["uav1"].e)
    for window in ("before", "after"):  # < 1 % lost: the same numbers within 1 %
        a, b = from_rec.summaries["uav1"][window], from_log.summaries["uav1"][window]
        assert a == pytest.approx(b, rel=0.01)
    assert [p.name for p in from_rec.figures] == [p.name for p in from_log.figures]


@pytest.mark.slow
def test_two_vehicles_side_by_side_in_one_ground_watch(flights):
    ports = [free_tcp_port(), free_tcp_port()]
    for i, port in enumerate(ports, 1):
        flights(
            f"uav{i}",
            lockstep=False,
            sequence={"auto_takeoff": False},
            companion_tables=telemetry_table(port, f"uav{i}"),
        )
    args = ["watch", "--once", "--settle", "2.0", "--duration", "30", "--json"]
    for port in ports:
        args += ["--connect", f"tcp/127.0.0.1:{port}"]
    deadline = time.monotonic() + 30
    while True:  # --once returns as soon as the first vehicle shows up; wait for both
        p = subprocess.run(
            [sys.executable, "-m", "companion.ground", *args],
            cwd=REPO, capture_output=True, text=True, timeout=60,
        )  # fmt: skip
        assert p.returncode == 0, p.stderr
        summary = json.loads(p.stdout.strip().splitlines()[-1])
        if set(summary) == {"uav1", "uav2"} or time.monotonic() > deadline:
            break
    assert set(summary) == {"uav1", "uav2"}, p.stdout
    assert all(v["state_samples"] > 20 for v in summary.values()), summary
    assert "== uav1" in p.stdout and "== uav2" in p.stdout


@pytest.mark.slow
def test_mock_mocap_through_the_relay_is_used_by_the_companion(flights, procs):
    """sitl serve --no-mocap; the mock mocap (z-up) -> ground mocap-relay -> companion run."""
    port = free_tcp_port()
    f = flights(
        "uav1",
        lockstep=False,
        sitl_flags=("--no-mocap",),
        sequence={"auto_takeoff": False},
        companion_tables=telemetry_table(port, "uav1"),
    )
    relay = ground_cli(
        "mocap-relay", "--backend", "mock", "--option", "rigid_bodies=uav(0.3,-0.2,0.05,1,0,0,0)",
        "--body", "uav", "--axes", "zup", "--to", f"127.0.0.1:{f.ports['mocap']}",
    )  # fmt: skip
    procs.append(relay)

    def position_is_the_relayed_one() -> bool:
        try:
            records = f.state_log().records
        except (OSError, ValueError):
            return False
        return bool(records) and records[-1]["position"] == pytest.approx(
            [0.3, -0.2, 0.05], abs=1e-3
        )

    assert wait_for(position_is_the_relayed_one, 20.0, 0.2), f.companion.output()[-2000:]
    assert f.status()["rejected"] == {}
    relay.send_signal(signal.SIGINT)
    out, _ = relay.communicate(timeout=10)
    assert relay.returncode == 0 and "sent" in out


@pytest.mark.slow
def test_ground_command_to_companion_run_authorized_and_refused(tmp_path, flights):
    """companion run with commands over Zenoh (usrpwd + access control): `ground command` as
    the command user acts and is acknowledged; as a mere viewer it gets no reply."""
    (tmp_path / "users.txt").write_text("uav1:uav-pw\nground:ground-pw\nviewer:viewer-pw\n")
    for user in ("uav1", "ground", "viewer"):
        (tmp_path / f"{user}.pw").write_text(f"{user}-pw\n" if user != "uav1" else "uav-pw\n")
    port = free_tcp_port()
    table = telemetry_table(port, "uav1")
    table["telemetry"].update(
        commands_enabled=True,
        auth_user="uav1",
        auth_password_file=str(tmp_path / "uav1.pw"),
        auth_dictionary_file=str(tmp_path / "users.txt"),
        command_users=["ground"],
    )
    f = flights("uav1", lockstep=False, sequence={"auto_takeoff": False}, companion_tables=table)
    f.wait_status(lambda s: s.get("connected"), 20.0)

    def ground_command(user: str, *words: str) -> subprocess.CompletedProcess:
        return subprocess.run(
            [sys.executable, "-m", "companion.ground", "command", "--vehicle", "uav1",
             "--connect", f"tcp/127.0.0.1:{port}", "--user", user,
             "--password-file", str(tmp_path / f"{user}.pw"), "--timeout", "2", *words],
            cwd=REPO, capture_output=True, text=True, timeout=30,
        )  # fmt: skip

    refused = ground_command("viewer", "adapt", "on")
    assert refused.returncode == 3, refused.stdout + refused.stderr
    assert f.status()["adaptation"] is False
    ok = ground_command("ground", "adapt", "on")
    assert ok.returncode == 0, ok.stdout + ok.stderr
    reply = json.loads(ok.stdout.splitlines()[0])
    assert reply["ok"] is True and reply["cmd"] == "adapt" and reply["vehicle"] == "uav1"
    assert f.status()["adaptation"] is True
