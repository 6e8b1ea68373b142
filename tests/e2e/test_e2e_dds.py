"""End to end over DDS: ``sitl serve --interface px4-dds`` and ``companion run`` with
``[autopilot] backend = "px4-dds"`` as separate processes, Cyclone DDS pinned to 127.0.0.1
without multicast (companion/autopilot/dds/cyclone_config.py), each test on a domain of its own.

The test process itself joins the domain where it plays a third participant: an observer of
PX4's ``vehicle_status`` or a second writer of ``actuator_motors``.
"""

from __future__ import annotations

import bisect
import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from companion.autopilot.dds import topics
from companion.autopilot.dds.transport import DdsTransport
from companion.autopilot.interface import DDS_RELEASES
from lab.experiment import analyse_state_log, fly_experiment
from lab.harness import Proc
from sitl.truth_log import read_truth_log
from tests.e2e_helpers import start_flight, wait_for

pytestmark = pytest.mark.slow

NAV_AUTO_LAND = 18  # VehicleStatus.NAVIGATION_STATE_AUTO_LAND
ARMING_STATE_ARMED = 2


@pytest.fixture
def dds_flight(tmp_path, domain_id):
    flights = []

    def make(**kwargs):
        sub = tmp_path / f"f{len(flights)}"
        sub.mkdir()
        f = start_flight(sub, dds_domain=domain_id, **kwargs)
        flights.append(f)
        return f

    try:
        yield make
    finally:
        for f in flights:
            f.stop()


def observer(domain_id: int, **kw) -> DdsTransport:
    """A participant of the test reading what the SITL (as PX4) publishes."""
    return DdsTransport("1.16", domain_id=domain_id, inputs=(topics.VEHICLE_STATUS,),
                        outputs=(), reader_qos=topics.READER, **kw)  # fmt: skip


def statuses(tr: DdsTransport, duration: float) -> list:
    out, end = [], time.monotonic() + duration
    while time.monotonic() < end:
        tr.wait(0.1)
        out.extend(r.data for r in tr.poll()["vehicle_status"])
    return out


@pytest.mark.parametrize("px4_version", DDS_RELEASES)
def test_take_off_hover_land_over_dds(dds_flight, px4_version):
    f = dds_flight(px4_version=px4_version, sequence={"land_after": 10.0, "exit_when_landed": True})
    assert f.companion.wait(timeout=90.0) == 0, f.companion.output()[-3000:]
    log = f.state_log()
    assert log.header["clock"] == "lockstep"
    assert log.header["config"]["autopilot"]["backend"] == "px4-dds"
    modes = [r["mode"] for r in log.records]
    assert {"takeoff", "hold", "land", "landed"} <= set(modes)
    hold = [r for r in log.records if r["mode"] == "hold"]
    assert max(abs(r["e"][0]) for r in hold[-50:]) < 0.5  # flew, near z_d
    assert log.records[-1]["mode"] == "landed"
    out = f.companion.output()
    for said in ("requesting OFFBOARD", "OFFBOARD: arming", "flying", "landed and disarmed"):
        assert said in out, said  # each step acknowledged by the SITL over DDS
    summary = next(e for e in log.events if e["event"] == "summary")["detail"]
    link = json.loads(summary)["link"]
    assert link["keepalives"] > 0 and link["sent"] > link["keepalives"]
    assert link["heartbeat_losses"] == 0 and link["undecodable"] == 0
    (geometry,) = [e["detail"] for e in log.events if e["event"] == "geometry"]
    assert "geometry not available over DDS" in geometry and "flying without the check" in geometry


def test_mocap_reaches_px4_as_visual_odometry_at_the_forwarding_rate(dds_flight, tmp_path):
    """``[autopilot] forward_mocap`` (on by default): the SITL, as PX4, receives the positions
    the companion accepted as ``vehicle_visual_odometry`` at 50 Hz of its own time (mocap at
    100 Hz), NED (the truth log turns them back to north-west-up), ``timestamp_sample`` on its
    clock just before their arrival, no orientation, the same positions as the truth within
    mocap noise and latency."""
    truth_path = tmp_path / "truth.jsonl"
    f = dds_flight(px4_version="1.15", sitl_flags=("--truth-log", str(truth_path)),
                   sequence={"land_after": 6.0, "exit_when_landed": True})  # fmt: skip
    assert f.companion.wait(timeout=90.0) == 0, f.companion.output()[-3000:]
    f.sitl.stop()  # flushes and closes the truth log
    truth = read_truth_log(truth_path)
    vo = [e for e in truth.events if e["event"] == "visual_odometry"]
    airborne = [e for e in vo if e["p"][2] > 0.3]
    assert len(airborne) > 100, len(vo)
    span = airborne[-1]["t_sample"] - airborne[0]["t_sample"]
    assert (len(airborne) - 1) / span == pytest.approx(50.0, rel=0.05)
    records = truth.records
    times = [r["t"] for r in records]
    for e in airborne:
        assert e["pose_frame"] == 1 and e["no_orientation"] and e["reset_counter"] == 0
        assert 0.0 <= e["t"] - e["t_sample"] <= 0.1, e  # on PX4's clock, before its arrival
        i = min(bisect.bisect_left(times, e["t_sample"]), len(times) - 1)
        assert e["p"] == pytest.approx(records[i]["p"], abs=0.02), (e, records[i])
    summary = next(e for e in f.state_log().events if e["event"] == "summary")["detail"]
    link = json.loads(summary)["link"]
    assert link["positions_sent"] >= len(vo) and link["positions_skipped"] > 0


# -- the paper's experiment ----------------------------------------------------------------------
def test_experiment_over_dds_agrees_with_the_mavlink_run(tmp_path, domain_id):
    """``companion experiment --autopilot px4-dds --json FILE`` (shortened: 30 s, adaptation on
    at 12 s) against the same flight over MAVLink: every error of the before and after windows
    within the 20 % test_e2e.py allows against the in-process flight, the same t_on."""
    out = tmp_path / "dds"
    summary = tmp_path / "dds.json"
    args = ["-m", "companion", "experiment", "--autopilot", "px4-dds", "--dds-domain-id",
            str(domain_id), "--duration", "30", "--t-on", "12", "--seeds", "1", "--no-figures",
            "--out", str(out), "--json", str(summary)]  # fmt: skip
    tmp_path.joinpath("run").mkdir()
    proc = Proc(args, tmp_path / "run" / "experiment.out")
    try:
        assert proc.wait(timeout=150.0) == 0, proc.output()[-3000:]
        text = proc.output()
    finally:
        proc.stop()
    assert "over PX4 1.16 DDS" in text and "V_prime before/after" in text  # the table
    dds = json.loads(summary.read_text())["flights"]
    assert [f["seed"] for f in dds] == [1] and dds[0]["crashed"] is False
    ours = dds[0]
    ref_run = fly_experiment(tmp_path / "mavlink", duration=30.0, t_on=12.0, seed=1,
                             timeout=150.0)  # fmt: skip
    assert ref_run.companion_exit == 0, (tmp_path / "mavlink" / "companion.out").read_text()
    _, ref = analyse_state_log(ref_run.state_log)
    assert ours["t_on"] == pytest.approx(ref["t_on"], abs=0.05)
    for window in ("before", "after"):
        for k in ("z_abs_mean_m", "phi_rms_rad", "theta_rms_rad", "psi_rms_rad", "v_mean"):
            assert ours[window][k] == pytest.approx(ref[window][k], rel=0.2), (window, k)


# -- an independent participant ------------------------------------------------------------------
def rate_hz(samples: list[dict]) -> float:
    """Samples per second of PX4's time (their ``px4_t``), first to last."""
    span_s = (samples[-1]["px4_t"] - samples[0]["px4_t"]) * 1e-6
    return (len(samples) - 1) / span_s


def test_independent_reader_sees_the_companions_motors_and_keepalive(dds_flight, domain_id):
    """A plain cyclonedds participant (tests/autopilot/dds/independent_peer.py: its own types
    from the .msg text, its own Cyclone configuration, PX4's reader QoS) beside a flying
    companion: PX4's type names, best-effort volatile writers, ActuatorMotors at the 50 Hz
    control rate and OffboardControlMode (direct_actuator alone) at 10 Hz of PX4's time."""
    f = dds_flight()
    f.wait_status(lambda s: s["mode"] == "hold", 40.0)
    peer = subprocess.Popen(
        [sys.executable, "-m", "tests.autopilot.dds.independent_peer", str(domain_id), "1.16",
         "--motors", "250", "--offboard", "50", "--timeout", "60", "--clock"],
        cwd=Path(__file__).resolve().parents[2], stdout=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        out, _ = peer.communicate(timeout=90.0)
    finally:
        if peer.poll() is None:
            peer.kill()
            peer.wait(timeout=10)
    report = json.loads(out.strip().splitlines()[-1])
    pubs = report["publications"]
    motors_pub = pubs["rt/fmu/in/actuator_motors"]
    offboard_pub = pubs["rt/fmu/in/offboard_control_mode"]
    assert motors_pub["type_name"] == "px4_msgs::msg::dds_::ActuatorMotors_"
    assert offboard_pub["type_name"] == "px4_msgs::msg::dds_::OffboardControlMode_"
    for pub in (motors_pub, offboard_pub):
        assert pub["Reliability"] == "Reliability.BestEffort"
        assert pub["Durability"] == "Durability.Volatile"
    motors = [m for m in report["samples"]["actuator_motors"] if m["px4_t"] > 0]
    offboard = [m for m in report["samples"]["offboard_control_mode"] if m["px4_t"] > 0]
    assert len(motors) >= 200 and len(offboard) >= 40
    for m in motors:  # hovering: four motors near the hover command, the other eight stopped
        assert all(0.0 < c <= 1.0 for c in m["control"][:4]), m["control"]
        assert all(math.isnan(c) for c in m["control"][4:])
    for k in offboard:
        assert k["direct_actuator"] is True
        assert not any(k[x] for x in ("position", "velocity", "acceleration", "attitude",
                                      "body_rate", "thrust_and_torque"))  # fmt: skip
    assert rate_hz(motors) == pytest.approx(50.0, rel=0.2)
    assert rate_hz(offboard) == pytest.approx(10.0, rel=0.25)


# -- failsafes -----------------------------------------------------------------------------------
def test_companion_killed_mid_flight_sitl_offboard_loss_lands(dds_flight, domain_id):
    """No offboard_control_mode for COM_OF_LOSS_T: the SITL, as PX4, fails safe into AUTO_LAND
    and disarms on the ground (lockstep free-runs on the wall clock without motors)."""
    f = dds_flight()
    f.wait_status(lambda s: s["mode"] == "hold", 40.0)
    with observer(domain_id) as tr:
        assert wait_for(lambda: tr.matched("vehicle_status") > 0, 20.0)
        before = statuses(tr, 0.5)
        assert before and all(s.nav_state == 14 and not s.failsafe for s in before[-1:])
        os.kill(f.companion.pid, signal.SIGKILL)
        f.companion.wait(timeout=5.0)
        seen = []
        end = time.monotonic() + 40.0
        while time.monotonic() < end and not (seen and seen[-1].arming_state != 2):
            seen.extend(statuses(tr, 0.5))
    landing = [s for s in seen if s.nav_state == NAV_AUTO_LAND and s.failsafe]
    assert landing, [(s.nav_state, s.failsafe, s.arming_state) for s in seen[-10:]]
    assert seen[-1].arming_state != ARMING_STATE_ARMED  # landed and disarmed itself


def test_sigterm_in_flight_lands_disarms_and_exits_0(dds_flight):
    f = dds_flight()
    f.wait_status(lambda s: s["mode"] == "hold", 40.0)
    f.companion.signal(signal.SIGTERM)
    assert f.companion.wait(timeout=40.0) == 0, f.companion.output()[-3000:]
    log = f.state_log()
    assert log.records[-1]["mode"] == "landed"
    assert "landed and disarmed" in f.companion.output() or any(
        "disarm" in e["detail"].lower() for e in log.events
    )


def test_kill_9_in_flight_then_restart_holds_on_the_ground(dds_flight, domain_id):
    """As systemd's Restart=on-failure does: the new run finds the run state 'airborne', lets
    the SITL's offboard-loss failsafe land and disarm, and never arms or takes off by itself
    (auto_arm = auto_takeoff = true) until an operator's takeoff command."""
    f = dds_flight()
    f.wait_status(lambda s: s["mode"] == "hold", 40.0)
    f.companion.signal(signal.SIGKILL)
    assert f.companion.wait(10.0) == -signal.SIGKILL
    f.companion.stop()
    f.start_companion("companion2.out")
    up = f.wait_status(lambda s: s["connected"], 30.0)
    assert up["hold"] and "while airborne" in up["hold"]
    seen, disarmed = [], False
    deadline = time.monotonic() + 10.0
    while time.monotonic() < deadline or not disarmed:
        s = f.status()
        seen.append(s)
        assert s["mode"] == "idle", s
        assert not (disarmed and s["armed"]), "re-armed after the failsafe landing"
        disarmed = disarmed or not s["armed"]
        assert time.monotonic() < deadline + 30.0, "the SITL never disarmed"
        time.sleep(0.1)
    assert not seen[-1]["offboard"] and "holding on the ground" in seen[-1]["phase"]
    assert f.command({"cmd": "takeoff"})["ok"]
    flying = f.wait_status(lambda s: s["mode"] == "hold", 60.0)
    assert flying["hold"] is None and flying["armed"] and flying["offboard"]


# -- bad input -----------------------------------------------------------------------------------
def test_bad_attitude_samples_are_counted_and_dropped_in_flight(dds_flight, domain_id):
    """A third participant writes PX4's vehicle_attitude beside the SITL: NaN quaternions,
    samples stamped long ago (stale) and replays of PX4's own samples a pass later (out of
    order: a reader keeping only the newest sample may never see a replay written at once).
    Each is counted and dropped; the vehicle keeps holding.  Realtime: PX4's time is the wall
    clock's, so a replay a few ms late is out of order rather than stale (in lockstep those
    ms are tens of simulated ms)."""
    f = dds_flight(lockstep=False)
    first = f.wait_status(lambda s: s["mode"] == "hold", 40.0)
    eye = DdsTransport("1.16", domain_id=domain_id, inputs=(topics.VEHICLE_ATTITUDE,),
                       outputs=(), reader_qos=topics.READER)  # fmt: skip
    rogue = DdsTransport(
        "1.16",
        domain_id=domain_id,
        inputs=(),
        outputs=(topics.VEHICLE_ATTITUDE,),
        writer_qos=topics.PX4_WRITER,
    )
    try:
        assert wait_for(lambda: eye.matched("vehicle_attitude") > 0, 20.0)
        assert wait_for(lambda: rogue.matched("vehicle_attitude") > 0, 20.0)  # the companion
        end = time.monotonic() + 3.0
        previous, newest = None, 0
        while time.monotonic() < end:
            eye.wait(0.05)
            # the eye reads the rogue's samples too: only PX4's own (finite, newer) are replayed
            samples = [r.data for r in eye.poll()["vehicle_attitude"]]
            own = [d for d in samples if int(d.timestamp) > newest and all(map(math.isfinite, d.q))]
            if not own:
                continue
            ts = newest = int(own[-1].timestamp)
            if previous is not None:  # a replay of PX4's sample of the pass before: not after
                rogue.write("vehicle_attitude", previous)  # the newest the companion has read
            previous = own[-1]
            rogue.write("vehicle_attitude", rogue.new("vehicle_attitude", timestamp=ts + 1,
                        q=[math.nan, 0.0, 0.0, 0.0]))  # fmt: skip
            rogue.write("vehicle_attitude", rogue.new("vehicle_attitude", timestamp=1,
                        q=[1.0, 0.0, 0.0, 0.0]))  # fmt: skip
    finally:
        eye.close()
        rogue.close()
    later = f.wait_status(lambda s: s["cycles"] > first["cycles"] + 100, 20.0)
    assert later["mode"] == "hold", later
    rej = later["rejected"]
    for key in ("link.bad_attitude", "link.stale", "link.out_of_order"):
        assert rej.get(key, 0) > 0, (key, rej)
    assert f.command({"cmd": "land"})["ok"]
    f.wait_status(lambda s: s["mode"] == "landed", 40.0)


def test_second_writer_on_actuator_motors_is_reported_and_flight_goes_on(dds_flight, domain_id):
    """PX4's bridge (and the SITL) applies every writer's ActuatorMotors, newest wins: the
    companion cannot refuse a second writer; it warns (state log and output) while one exists
    and when it is gone, and keeps flying its own stream."""
    f = dds_flight()
    first = f.wait_status(lambda s: s["mode"] == "hold", 40.0)
    other = DdsTransport("1.16", domain_id=domain_id, inputs=(), outputs=(topics.ACTUATOR_MOTORS,))
    try:
        assert wait_for(lambda: other.matched("actuator_motors") > 0, 20.0)  # the SITL's reader
        for _ in range(5):  # a few 'motors stopped' samples: applied like the companion's
            other.write("actuator_motors", other.new("actuator_motors", control=[math.nan] * 12))
            time.sleep(0.02)
        assert wait_for(lambda: "other DDS writer(s) of actuator_motors" in
                        f.companion.output(), 20.0)  # fmt: skip
    finally:
        other.close()
    assert wait_for(lambda: "no other DDS writer of actuator_motors" in f.companion.output(), 20.0)
    later = f.wait_status(lambda s: s["cycles"] > first["cycles"] + 100, 20.0)
    assert later["mode"] == "hold", later
    f.companion.signal(signal.SIGTERM)
    assert f.companion.wait(timeout=40.0) == 0
    warnings = [e["detail"] for e in f.state_log().events if e["event"] == "warning"]
    assert any("1 other DDS writer(s)" in w for w in warnings), warnings
