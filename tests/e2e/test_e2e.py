"""End to end: ``sitl serve`` and ``companion run`` as separate processes over loopback MAVLink.

Every test starts its own pair on free ports and stops both in ``finally``.  Lockstep makes the
flights take a few seconds of wall time.
"""

from __future__ import annotations

import math
import os
import re
import signal
import socket
import time

import pytest

from companion.mavlink.env import mavlink, mavutil
from lab.experiment import analyse_state_log, fly_experiment
from tests.e2e_helpers import encoder, free_udp_port, pack, start_flight, wait_for

pytestmark = pytest.mark.slow

HOLD = ("hold",)


@pytest.fixture
def flight_factory(tmp_path):
    flights = []

    def make(**kwargs):
        sub = tmp_path / f"f{len(flights)}"
        sub.mkdir()
        f = start_flight(sub, **kwargs)
        flights.append(f)
        return f

    try:
        yield make
    finally:
        for f in flights:
            f.stop()


# -- the paper's experiment ----------------------------------------------------------------------
def test_paper_experiment_over_mavlink_agrees_with_in_process(tmp_path, paper_flight):
    """Full 75 s schedule in lockstep; tolerances: after-window attitude RMS < 1 deg, mean |z~|
    < 2 cm, V' before/after > 10x, and the before-window errors (the biases of the nominal
    model) within 20 % of the in-process `sitl paper` flight (same seed, same schedule)."""
    result = fly_experiment(tmp_path, duration=75.0, t_on=23.0, seed=1, timeout=150.0)
    assert result.companion_exit == 0, (tmp_path / "companion.out").read_text()[-3000:]
    assert result.sitl_exit == 0, (tmp_path / "sitl.out").read_text()[-3000:]  # ended itself
    _, ours = analyse_state_log(result.state_log)
    ref = paper_flight.summary
    assert ours["t_on"] == pytest.approx(23.0, abs=0.05)
    after = ours["after"]
    for k in ("phi_rms_rad", "theta_rms_rad", "psi_rms_rad"):
        assert math.degrees(after[k]) < 1.0, k
    assert after["z_abs_mean_m"] < 0.02
    assert ours["before"]["v_mean"] / after["v_mean"] > 10.0
    for k in ("z_abs_mean_m", "phi_rms_rad", "theta_rms_rad", "psi_rms_rad"):
        assert ours["before"][k] == pytest.approx(ref["before"][k], rel=0.2), k
    # the tlog of the flight is readable by pymavlink and holds both directions
    log = mavutil.mavlink_connection(str(result.tlog))
    kinds = set()
    for _ in range(5000):
        m = log.recv_match()
        if m is None:
            break
        kinds.add((m.get_srcComponent(), m.get_type()))
    assert (1, "ATTITUDE") in kinds and (191, "SET_ACTUATOR_CONTROL_TARGET") in kinds


# -- other paths ---------------------------------------------------------------------------------
def test_short_realtime_flight(flight_factory):
    f = flight_factory(lockstep=False, sequence={"land_after": 9.0, "exit_when_landed": True})
    assert f.companion.wait(timeout=40.0) == 0, f.companion.output()[-3000:]
    log = f.state_log()
    modes = {r["mode"] for r in log.records}
    assert {"takeoff", "hold", "land", "landed"} <= modes
    hold = [r for r in log.records if r["mode"] == "hold"]
    assert max(abs(r["e"][0]) for r in hold[-50:]) < 0.5  # flew, nominal model, near z_d
    assert log.header["clock"] == "realtime"


def test_serial_path_through_a_pty(flight_factory):
    """Realtime over a pty: the serial link is read at the deadline like UDP."""
    f = flight_factory(
        serial=True, lockstep=False, sequence={"land_after": 9.0, "exit_when_landed": True}
    )
    assert f.companion.wait(timeout=40.0) == 0, f.companion.output()[-3000:]
    log = f.state_log()
    assert log.header["config"]["link"]["url"].startswith("/dev/")
    assert {"hold", "landed"} <= {r["mode"] for r in log.records}
    # read once per cycle (not a wake-up per message), ATTITUDE timed by the autopilot's clock
    summary = f.companion.output().rsplit("companion stopped", 1)[1]
    waits = int(re.search(r"'waits': (\d+)", summary).group(1))
    cycles = int(re.search(r"'cycles': (\d+)", summary).group(1))
    assert cycles > 100 and waits < 1.5 * cycles, summary
    ages = [r["latency_us"] for r in log.records if r["mode"] == "hold" and r["sent"]]
    assert ages and min(ages) >= 0.0 and max(ages) < 30_000.0  # within a period (+ the cycle)


# -- failsafes -----------------------------------------------------------------------------------
def test_mocap_silenced_mid_flight_descends_and_lands(flight_factory):
    f = flight_factory(mocap_relay=True, sequence={"exit_when_landed": True})
    f.wait_status(lambda s: s["mode"] == "hold", 30.0)
    f.relays["mocap"].paused = True
    assert f.companion.wait(timeout=40.0) == 0, f.companion.output()[-3000:]
    log = f.state_log()
    details = [e["detail"] for e in log.events]
    assert any("mocap stale" in d for d in details)
    assert any("blind descent complete" in d for d in details)
    assert log.records[-1]["mode"] == "landed"


def heartbeats(port: int, duration: float) -> list:
    conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}")
    out, end = [], time.monotonic() + duration
    try:
        while time.monotonic() < end:
            m = conn.recv_match(type="HEARTBEAT", blocking=True, timeout=0.2)
            if m is not None and m.get_srcSystem() == 1:
                out.append(m)
    finally:
        conn.close()
    return out


def test_companion_killed_mid_flight_sitl_fails_safe(flight_factory):
    gcs = free_udp_port()
    f = flight_factory(gcs_port=gcs)
    f.wait_status(lambda s: s["mode"] == "hold", 30.0)
    os.kill(f.companion.pid, signal.SIGKILL)
    f.companion.wait(timeout=5.0)
    hbs = heartbeats(gcs, 4.0)
    auto_land = (4 << 16) | (6 << 24)
    assert any(
        h.custom_mode == auto_land and h.system_status == mavlink.MAV_STATE_CRITICAL for h in hbs
    ), [(h.custom_mode, h.system_status) for h in hbs]


def test_a_pilot_leaving_offboard_in_the_air_cannot_switch_back_onto_stopped_motors(
    flight_factory,
):
    """A ground station switches the hovering vehicle to POSCTL and, 1.5 s later, back to
    OFFBOARD. The companion stops flying at the first and withholds its stream from then on, so
    the autopilot refuses OFFBOARD (no setpoints) and keeps flying POSCTL, instead of applying
    an idle (motors stopped) stream in the air."""
    gcs = free_udp_port()
    f = flight_factory(gcs_port=gcs, lockstep=False)
    f.wait_status(lambda s: s["mode"] == "hold", 40.0)
    conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{gcs}", source_system=255,
                                      source_component=190)  # fmt: skip
    try:
        assert conn.recv_match(type="HEARTBEAT", blocking=True, timeout=5.0) is not None
        seen: list = []

        def watch(seconds: float) -> None:
            end = time.monotonic() + seconds
            while time.monotonic() < end:
                m = conn.recv_match(blocking=True, timeout=0.2)
                if m is not None and m.get_srcSystem() == 1:
                    seen.append(m)

        def set_mode(main: int) -> None:
            conn.mav.command_long_send(1, 1, mavlink.MAV_CMD_DO_SET_MODE, 0, 1, main, 0, 0, 0,
                                       0, 0)  # fmt: skip

        set_mode(3)  # POSCTL
        watch(1.5)
        set_mode(6)  # OFFBOARD again
        watch(4.0)
    finally:
        conn.close()
    acks = [m.result for m in seen if m.get_type() == "COMMAND_ACK"]
    texts = [m.text for m in seen if m.get_type() == "STATUSTEXT"]
    heights = [-m.z for m in seen if m.get_type() == "LOCAL_POSITION_NED"]
    assert acks[:1] == [mavlink.MAV_RESULT_ACCEPTED] and acks[-1] != mavlink.MAV_RESULT_ACCEPTED
    assert not any("Crash" in t for t in texts), texts
    assert heights and min(heights) > 0.4, min(heights or [0.0])
    assert f.status()["phase"].endswith("setpoint stream withheld")


def test_heartbeat_lost_stream_stops_then_resumes(flight_factory):
    f = flight_factory(link_relay=True)
    before = f.wait_status(lambda s: s["mode"] == "hold", 30.0)
    f.relays["link"].paused = True
    lost = f.wait_status(lambda s: not s["connected"], 10.0)
    time.sleep(0.5)
    assert f.status()["cycles"] == lost["cycles"] or f.status()["cycles"] - lost["cycles"] < 5
    f.relays["link"].paused = False
    back = f.wait_status(lambda s: s["connected"] and s["cycles"] > lost["cycles"] + 50, 10.0)
    assert back["mode"] == "idle"  # on the ground, no automatic take-off after a link loss
    assert back["cycles"] > before["cycles"]
    f.companion.signal(signal.SIGTERM)
    assert f.companion.wait(timeout=20.0) == 0
    log = f.state_log()
    kinds = [e["event"] for e in log.events]
    assert "failsafe" in kinds and kinds.count("link") == 2
    lost_t = next(e["t"] for e in log.events if "link lost" in e["detail"])
    assert any(r["sent"] for r in log.records if r["t"] > lost_t)  # the stream resumed


def test_sigterm_in_flight_lands_disarms_and_exits_0(flight_factory):
    f = flight_factory()
    f.wait_status(lambda s: s["mode"] == "hold", 30.0)
    f.companion.signal(signal.SIGTERM)
    assert f.companion.wait(timeout=30.0) == 0
    log = f.state_log()
    assert log.records[-1]["mode"] == "landed"
    assert any(e["detail"] == "Disarmed by external command" for e in log.events) or any(
        "disarm" in e["detail"].lower() for e in log.events
    )


# -- bad input -----------------------------------------------------------------------------------
def test_bad_input_never_crashes_or_stalls_and_is_counted(flight_factory):
    f = flight_factory()
    first = f.wait_status(lambda s: s["mode"] == "hold", 30.0)
    link_port, mocap_port = f.ports["offboard_target"], f.ports["mocap"]
    mav, other, mocap_mav = encoder(1, 1), encoder(42, 1), encoder(255, 197)
    hb = pack(mav, mav.heartbeat_encode(2, 12, 0, 0, 3))
    good_mocap = pack(mocap_mav, mocap_mav.att_pos_mocap_encode(1, (1, 0, 0, 0), 0, 0, -0.8))
    nan_mocap = pack(mocap_mav, mocap_mav.att_pos_mocap_encode(10**12, (1, 0, 0, 0),
                                                               math.nan, 0, 0))  # fmt: skip
    far_mocap = pack(mocap_mav, mocap_mav.att_pos_mocap_encode(10**12, (1, 0, 0, 0), 1e4, 0, 0))
    wrong_type = pack(mocap_mav, mocap_mav.heartbeat_encode(6, 8, 0, 0, 0))
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    stranger = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    stranger.bind(("127.0.0.2", 0))
    try:
        for i in range(200):
            s.sendto(os.urandom(1 + i % 120), ("127.0.0.1", link_port))
            s.sendto(hb[: 1 + i % (len(hb) - 1)], ("127.0.0.1", link_port))  # truncated
            s.sendto(pack(other, other.heartbeat_encode(2, 12, 0, 0, 3)), ("127.0.0.1", link_port))
            s.sendto(os.urandom(50), ("127.0.0.1", mocap_port))
            s.sendto(good_mocap + bytes(400), ("127.0.0.1", mocap_port))  # oversized
            s.sendto(good_mocap, ("127.0.0.1", mocap_port))  # time_usec 1: far behind the clock
            s.sendto(nan_mocap, ("127.0.0.1", mocap_port))
            s.sendto(far_mocap, ("127.0.0.1", mocap_port))
            s.sendto(wrong_type, ("127.0.0.1", mocap_port))
            stranger.sendto(good_mocap, ("127.0.0.1", mocap_port))  # not an allowed source
            time.sleep(0.002)
    finally:
        s.close()
        stranger.close()
    later = f.wait_status(lambda st: st["cycles"] > first["cycles"] + 200, 15.0)
    assert later["mode"] == "hold"  # still flying, still tracking
    rej = later["rejected"]
    for key in ("link.foreign", "mocap.undecodable", "mocap.oversized",  # link: not its peer
                "mocap.clock_behind", "mocap.non_finite", "mocap.absurd", "mocap.wrong_type",
                "mocap.wrong_source"):  # fmt: skip
        assert rej.get(key, 0) > 0, (key, rej)
    assert f.command({"cmd": "land"})["ok"]
    f.wait_status(lambda st: st["mode"] == "landed", 30.0)
    f.companion.signal(signal.SIGTERM)
    assert f.companion.wait(timeout=20.0) == 0
    log = f.state_log()
    assert any(e["event"] == "rejected" and "mocap.absurd" in e["detail"] for e in log.events)
    assert wait_for(lambda: "rejected input" in f.companion.output(), 1.0)
