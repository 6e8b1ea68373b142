"""The SITL's ground truth log (sitl serve --truth-log): records, events, a cut-off last line."""

from __future__ import annotations

import json

import pytest

from companion.mavlink.env import mavlink as ml
from sitl.plant.vehicle import load_vehicle
from sitl.px4.autopilot import Autopilot, AutopilotConfig, scaled_sensors
from sitl.truth_log import SCHEMA, TruthLog, read_truth_log, tilt_deg


def test_records_every_period_and_statustext_events(tmp_path):
    ap = Autopilot(load_vehicle("paper"), AutopilotConfig(sensors=scaled_sensors(0.0)))
    ap.add_link("offboard", "onboard")
    path = tmp_path / "truth.jsonl"
    log = TruthLog(path, period=0.01)
    ap.plant.set_state(position=(1.0, -2.0, 3.0))
    t = 0.0
    for _ in range(50):  # 0.5 s in steps of 10 ms
        t = round(t + 0.01, 6)
        log.observe(ap, ap.advance_to(t))
    msg = ml.MAVLink_command_long_message(1, 1, ml.MAV_CMD_COMPONENT_ARM_DISARM, 0,
                                          1, 21196, 0, 0, 0, 0, 0)  # fmt: skip
    msg.pack(ml.MAVLink(None, 1, 191))
    log.observe(ap, ap.handle(msg, "offboard"))  # forced arming in the air
    log.observe(ap, ap.advance_to(t + 0.01))
    log.close()
    first = json.loads(path.read_text().splitlines()[0])
    assert first == {"schema": SCHEMA, "version": 1, "period": 0.01}
    truth = read_truth_log(path)
    assert len(truth.records) == 51 and truth.bad_lines == 0
    ts = [r["t"] for r in truth.records]
    assert all(b - a == pytest.approx(0.01, abs=1e-6) for a, b in zip(ts, ts[1:], strict=False))
    r = truth.records[0]
    assert set(r) == {"t", "wall", "p", "v", "tilt_deg", "armed", "mode", "failsafe", "ground",
                      "crashed"}  # fmt: skip
    assert r["mode"] == "AUTO.LOITER" and not r["armed"] and not r["crashed"]
    assert truth.records[-1]["armed"]
    assert any(e["text"] == "Armed by external command" for e in truth.events)
    assert all(isinstance(e["wall"], float) for e in truth.events)


def test_a_line_cut_off_by_a_kill_is_skipped_and_counted(tmp_path):
    path = tmp_path / "truth.jsonl"
    path.write_text(
        '{"schema":"adaptive-flight/truth-log","version":1,"period":0.01}\n'
        '{"t":0.0,"wall":1.0,"p":[0,0,0],"v":[0,0,0],"tilt_deg":0,"armed":false,'
        '"mode":"OFFBOARD","failsafe":false,"ground":true,"crashed":false}\n'
        '{"t":0.01,"wall":1.01,"p":[0,0'
    )
    truth = read_truth_log(path)
    assert len(truth.records) == 1 and truth.bad_lines == 1


def test_tilt_of_a_quaternion():
    assert tilt_deg((1.0, 0.0, 0.0, 0.0)) == 0.0
    c, s = 0.9238795325112867, 0.3826834323650898  # 45 deg about x
    assert tilt_deg((c, s, 0.0, 0.0)) == pytest.approx(45.0)
    assert tilt_deg((0.0, 1.0, 0.0, 0.0)) == pytest.approx(180.0)


def test_steps_to_a_later_time_pass_every_record_time(tmp_path):
    log = TruthLog(tmp_path / "truth.jsonl", period=0.01)
    try:
        assert log.steps_to(0.0, 0.005) == [0.005]
        assert log.steps_to(0.0, 0.01) == [0.01]
        steps = log.steps_to(0.123, 0.16)
        assert steps == pytest.approx([0.13, 0.14, 0.15, 0.16])
        assert len(log.steps_to(12.5, 16.04)) == 354  # 12.51 .. 16.03, then 16.04
    finally:
        log.close()
