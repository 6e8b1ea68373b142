"""``companion check-link``: what it reports, and that it commands nothing."""

from __future__ import annotations

import socket
import threading
import time

import pytest

from companion.cli import main
from companion.mavlink.env import mavlink
from companion.service.link_check import Seen, check_link, findings
from lab.harness import free_udp_ports
from tests.autopilot.dds.fake_px4 import FakePx4
from tests.e2e_helpers import FakeAutopilot


def _seen(**kw) -> Seen:
    base = dict(endpoint="udpin:127.0.0.1:14540", mocap_listen="127.0.0.1:14600", seconds=2.0,
                rate_hz=50.0)  # fmt: skip
    return Seen(**{**base, **kw})


def _times(rate: float, n: int) -> list[float]:
    return [i / rate for i in range(n)]


def test_a_healthy_link_and_mocap_are_ok():
    seen = _seen(attitude_t=_times(100.0, 200), mocap_t=_times(100.0, 200))
    seen.status.connected, seen.status.nav_state = True, 4
    status, lines = findings(seen)
    assert status == 0 and lines[-1].startswith("OK")
    assert "connected, disarmed, nav_state 4" in lines[0]
    assert "attitude: 200 samples, 100.0 Hz" in lines


def test_each_problem_is_a_fail_line():
    status, lines = findings(_seen(attitude_t=_times(10.0, 20),
                                   mocap_rejected={"wrong_source": 7, "absurd": 0},
                                   warnings=["rt/fmu/out/x is published"]))  # fmt: skip
    assert status == 2
    fails = [x for x in lines if x.startswith("FAIL: ")]
    assert fails[0] == "FAIL: no autopilot status at udpin:127.0.0.1:14540 within 2 s"
    assert "attitude at 10.0 Hz: the 50 Hz control loop reads one per cycle" in fails[1]
    assert "no mocap position accepted on 127.0.0.1:14600" in fails[2]
    assert "mocap refused: wrong_source 7" in lines  # the zero counts are left out
    assert "warning: rt/fmu/out/x is published" in lines
    status, lines = findings(_seen())
    assert "FAIL: no attitude sample" in lines


def test_only_other_systems_status_is_a_fail_line_naming_the_key():
    seen = _seen(target_system=1, link_rejected={"other_system": 12},
                 warnings=["vehicle_status of system 42 dropped: ..."])  # fmt: skip
    status, lines = findings(seen)
    assert status == 2
    fail = ("FAIL: no status of system 1 (link.target_system) at udpin:127.0.0.1:14540 within "
            "2 s, 12 of other systems dropped (the warning names them)")  # fmt: skip
    assert lines.count(fail) == 1
    assert "autopilot refused: other_system 12" in lines


def test_the_vehicle_outside_the_fence_is_a_fail_line_naming_the_keys():
    seen = _seen(attitude_t=_times(100.0, 200), mocap_t=_times(100.0, 200),
                 mocap_last=(0.012, -4.25, 0.004), fence="y = -4.25 m, outside ...")  # fmt: skip
    seen.status.connected = True
    status, lines = findings(seen)
    assert status == 2
    assert "vehicle at x +0.012 m, y -4.250 m, z +0.004 m (the last mocap position; world " \
        "north, west, up)" in lines  # fmt: skip
    assert lines[-1] == ("FAIL: the vehicle is outside the fence (y = -4.25 m, outside ...): a "
                         "take-off is refused; set [mission] arena_x, arena_y to the flight "
                         "area in the mocap's frame")  # fmt: skip


@pytest.mark.parametrize(("z", "armed", "verdict"), [
    (0.004, False, None), (-0.012, False, None),  # at rest on the ground: no word
    (0.022, False, "warning"),  # a landing then ends by the ground-contact rule only
    (0.07, False, "FAIL"), (-0.05, False, "FAIL"),  # the lateral law acts on the ground
    (0.07, True, None),  # armed: it may be flying
])  # fmt: skip
def test_a_disarmed_vehicles_mocap_height_is_held_to_the_ground_the_core_assumes(z, armed, verdict):
    seen = _seen(attitude_t=_times(100.0, 200), mocap_t=_times(100.0, 200),
                 mocap_last=(0.0, 0.0, z))  # fmt: skip
    seen.status.connected, seen.status.armed = True, armed
    status, lines = findings(seen)
    said = [line for line in lines if "with the vehicle disarmed" in line]
    if verdict is None:
        assert status == 0 and not said
        return
    (line,) = said
    assert line.startswith(f"{verdict}: mocap z reads {z:+.3f} m with the vehicle disarmed: at "
                           "rest on the ground it must read 0 (a landing ends below "
                           "mission.touchdown_altitude 0.015 m")  # fmt: skip
    assert status == (2 if verdict == "FAIL" else 0)


def test_the_autopilots_battery_is_shown_and_critical_is_a_fail_line():
    from companion.core.measurements import BATTERY_CRITICAL, BATTERY_OK, BatterySample

    seen = _seen(attitude_t=_times(100.0, 200), mocap_t=_times(100.0, 200))
    seen.status.connected = True
    status, lines = findings(seen)
    assert status == 0 and "battery: not reported by the autopilot" in lines
    seen.battery = BatterySample(1.0, BATTERY_OK, 0.81, 16.02)
    status, lines = findings(seen)
    assert status == 0 and "battery: ok (81 %, 16.02 V; the autopilot's judgement)" in lines
    seen.battery = BatterySample(1.0, BATTERY_CRITICAL, 0.06, 14.1)
    status, lines = findings(seen)
    assert status == 2
    assert "FAIL: the battery is critical (6 %, 14.10 V): a take-off is refused" in lines
    seen.battery_failsafe = False  # failsafe.battery = false: nothing is refused for it
    status, lines = findings(seen)
    assert status == 0 and "battery: critical (6 %, 14.10 V; the autopilot's judgement)" in lines


def _config(tmp_path, text: str) -> str:
    path = tmp_path / "companion.toml"
    path.write_text(f'[logging]\ndirectory = "{tmp_path / "logs"}"\n' + text)
    return str(path)


def test_over_mavlink_it_sees_the_autopilot_and_the_mocap_and_commands_nothing(tmp_path):
    link, mocap = free_udp_ports(2)
    cfg = _config(tmp_path, f'[link]\nurl = "udpin:127.0.0.1:{link}"\n'
                            f'[mocap]\nlisten = "127.0.0.1:{mocap}"\n')  # fmt: skip
    with FakeAutopilot(link, lockstep=False, mocap_port=mocap) as ap:
        status, lines = check_link(cfg, seconds=1.5)
    assert status == 0, lines
    assert lines[0].startswith(f"autopilot at udpin:127.0.0.1:{link}: connected, disarmed")
    assert ap.actuators == []  # no set-point
    # no mode, no arming: only the stream rates the link always asks for (SET_MESSAGE_INTERVAL)
    assert set(ap.commands) <= {mavlink.MAV_CMD_SET_MESSAGE_INTERVAL}
    assert any(
        line.startswith("vehicle at x +0.000 m, y +0.000 m, z +0.000 m") for line in lines
    ), lines


def test_a_vehicle_outside_the_fence_fails_the_check(tmp_path):
    link, mocap = free_udp_ports(2)
    cfg = _config(tmp_path, f'[link]\nurl = "udpin:127.0.0.1:{link}"\n'
                            f'[mocap]\nlisten = "127.0.0.1:{mocap}"\n')  # fmt: skip
    with FakeAutopilot(link, lockstep=False, mocap_port=mocap, mocap_up=3.25):
        status, lines = check_link(cfg, seconds=1.0)
    assert status == 2, lines
    assert lines[-1].startswith("FAIL: the vehicle is outside the fence (z = 3.25 m, above "
                                "max_altitude 2 m + 1 m)")  # fmt: skip


def _check_over_dds(tmp_path, domain_id, **fake_kw) -> tuple[int, list[str], FakePx4, set]:
    """check-link against a fake PX4 at 100 Hz and a mocap sender beside it; also every topic
    the check's participant published, as PX4's side discovered it while the check ran."""
    (mocap,) = free_udp_ports(1)
    cfg = _config(tmp_path, f'[autopilot]\nbackend = "px4-dds"\npx4_version = "1.17"\n'
                            f"domain_id = {domain_id}\n"
                            f'[mocap]\nlisten = "127.0.0.1:{mocap}"\n')  # fmt: skip
    fake = FakePx4("1.17", domain_id, **fake_kw)
    published: set[str] = set()
    stop = threading.Event()

    def px4() -> None:
        enc = mavlink.MAVLink(None, 255, 197)
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            t = 0
            while not stop.is_set():
                fake.step()
                published.update(fake.transport.other_topics())
                t += 10_000
                msg = enc.att_pos_mocap_encode(t, (1, 0, 0, 0), 0.0, 0.0, 0.0)  # on the ground
                s.sendto(msg.pack(enc), ("127.0.0.1", mocap))
                time.sleep(0.01)

    thread = threading.Thread(target=px4, daemon=True)
    thread.start()
    try:
        status, lines = check_link(cfg, seconds=3.0)
    finally:
        stop.set()
        thread.join(timeout=5.0)
        fake.close()
    return status, lines, fake, published


def test_over_dds_it_sees_px4s_topics_and_sends_no_keepalive(tmp_path, domain_id):
    status, lines, fake, published = _check_over_dds(tmp_path, domain_id)
    assert status == 0, lines
    assert "connected, disarmed" in lines[0] and "PX4 1.17" in lines[0]
    assert fake.motors == [] and fake.keepalives == [] and fake.commands == []


def test_over_dds_the_check_creates_no_writer_at_all(tmp_path, domain_id):
    """A flying companion would take a writer of actuator_motors for a second one: the check
    opens the backend read-only, and PX4's side discovers no topic published by it."""
    from companion.autopilot.dds import topics

    status, lines, _, published = _check_over_dds(tmp_path, domain_id)
    assert status == 0, lines
    assert topics.topic_name(topics.ACTUATOR_MOTORS, "1.17") == "rt/fmu/in/actuator_motors"
    assert published == set()  # no actuator_motors, keep-alive, command or odometry writer


def test_over_dds_another_systems_px4_is_a_fail_naming_the_key(tmp_path, domain_id):
    status, lines, _, _ = _check_over_dds(tmp_path, domain_id, system_id=7)
    assert status == 2
    fails = [x for x in lines if x.startswith("FAIL: no status of system 1 (link.target_system)")]
    assert len(fails) == 1, lines
    assert any("vehicle_status of system 7 dropped" in x and "link.target_system = 7" in x
               for x in lines)  # fmt: skip


def test_a_port_in_use_is_one_line_naming_the_key(tmp_path):
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as busy:
        busy.bind(("127.0.0.1", 0))
        port = busy.getsockname()[1]
        (link,) = free_udp_ports(1)
        cfg = _config(tmp_path, f'[link]\nurl = "udpin:127.0.0.1:{link}"\n'
                                f'[mocap]\nlisten = "127.0.0.1:{port}"\n')  # fmt: skip
        status, lines = check_link(cfg, seconds=1.0)
    assert status == 2 and len(lines) == 1
    assert lines[0].startswith("companion: cannot check:") and "mocap.listen" in lines[0]


@pytest.mark.parametrize("seconds", ["0.1", "1000"])
def test_the_time_is_bounded(seconds, capsys):
    assert main(["check-link", "--seconds", seconds]) == 2
    assert "--seconds" in capsys.readouterr().err


def test_a_bad_seconds_flag_is_named_as_the_flag_not_as_the_file(tmp_path, capsys):
    cfg = _config(tmp_path, "")
    assert main(["check-link", "--config", str(cfg), "--seconds", "-1"]) == 2
    err = capsys.readouterr().err.strip()
    assert err == "companion: bad --seconds: must be in [0.5, 600] s, got -1"


def test_ctrl_c_ends_check_link_quietly_with_status_130(tmp_path):
    import signal
    import subprocess
    import sys

    link, mocap = free_udp_ports(2)
    cfg = _config(tmp_path, f'[link]\nurl = "udpin:127.0.0.1:{link}"\n'
                            f'[mocap]\nlisten = "127.0.0.1:{mocap}"\n')  # fmt: skip
    proc = subprocess.Popen([sys.executable, "-m", "companion", "check-link", "--config",
                             str(cfg), "--seconds", "20"], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)  # fmt: skip
    try:
        time.sleep(3.0)  # past the interpreter's start-up, inside the watch
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=15)
    finally:
        proc.kill()
        proc.wait()
    assert proc.returncode == 130, err
    assert "Traceback" not in err and err.strip() == "companion check-link: interrupted"
