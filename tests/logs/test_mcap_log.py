"""The state log as MCAP: the same records as JSON Lines, typed channels, crash-safe chunks."""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from mcap.reader import make_reader

from companion.logs.log_files import LogDirectory, RetentionPolicy, RotatingStateLog
from companion.logs.mcap_log import (
    McapFile,
    McapStateLog,
    derived_messages,
    quaternion,
    read_mcap,
    state_log_from_mcap,
)
from companion.logs.state_log import read_state_log
from tests.e2e_helpers import wait_for

A0 = [float(k) for k in range(16)]
A0_ROWS = [A0[4 * r : 4 * r + 4] for r in range(4)]


def record(i: float) -> dict:
    t = 0.02 * i
    return {
        "t": t,
        "mode": "hold",
        "stream": True,
        "beta": [1.0 + 0.001 * i, 0.01, -0.02, 0.3],
        "beta_d": [1.0, 0.0, 0.0, 0.25],
        "e": [0.001 * i, 0.01, -0.02, 0.05],
        "e_dot": [0.0, 0.0, 0.0, 0.0],
        "s": [0.1, -0.1, 0.2, math.sin(t)],
        "u": [0.3, 0.31, 0.29, 0.3],
        "c": [0.55, 0.556, 0.539, 0.55],
        "v_prime": -0.1 * i,
        "adapting": i % 2 == 0,
        "saturated": False,
        "position": [0.1, -0.2, 1.0],
        "velocity": [0.0, 0.01, 0.0],
        "position_d": [0.0, 0.0, 1.0],
        "a_hat": [a + 1e-4 * i for a in A0],
        "sent": True,
        "wall": 12.5 + t,
        "latency_us": None,
        "late_us": 1.5,
    }


def write_both(tmp_path: Path, n: int, policy: RetentionPolicy | None = None):
    logs = LogDirectory(tmp_path, policy or RetentionPolicy())
    header = {"source": "test", "n_rotors": 4, "a_hat_0": A0_ROWS}
    m = McapStateLog(logs, header, "vehicle1")
    j = RotatingStateLog(logs, header)
    for i in range(n):
        m.record(record(i))
        j.record(record(i))
        if i == 10:
            m.event(0.2, "mode", "takeoff -> hold")
            j.event(0.2, "mode", "takeoff -> hold")
    m.close()
    j.close()
    return m, j


def test_round_trip_gives_the_json_lines_records_back(tmp_path):
    n = 600
    m, j = write_both(tmp_path, n)
    got, contents = state_log_from_mcap(m.path)
    want = read_state_log(j.writer.path)
    assert got.records == want.records and len(got.records) == n
    assert got.events == want.events
    assert got.header["n_rotors"] == 4 and got.header["part"] == 1
    assert contents.truncated == "" and contents.bad_messages == 0


def test_the_file_is_a_complete_mcap_with_typed_channels(tmp_path):
    n = 400
    m, _ = write_both(tmp_path, n)
    with m.path.open("rb") as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()
        counts = summary.statistics.channel_message_counts
        by_topic = {c.topic: counts[cid] for cid, c in summary.channels.items()}
        schemas = {c.topic: summary.schemas[c.schema_id] for c in summary.channels.values()}
        times = [msg.log_time for _, ch, msg in reader.iter_messages(topics=["/vehicle1/state"])]
    for topic in ("state", "command_u", "a_hat", "tf", "setpoint"):
        assert by_topic[f"/vehicle1/{topic}"] == n
    assert by_topic["/vehicle1/events"] == by_topic["/vehicle1/log"] == 1
    assert schemas["/vehicle1/tf"].name == "foxglove.FrameTransform"
    assert schemas["/vehicle1/log"].name == "foxglove.Log"
    state_schema = json.loads(schemas["/vehicle1/state"].data)
    assert schemas["/vehicle1/state"].encoding == "jsonschema"
    assert "rad" in state_schema["properties"]["beta"]["description"]  # units in the schema
    assert "world" in state_schema["properties"]["position"]["description"]  # and frames
    assert times == sorted(times) and len(set(times)) == n
    a_hats = [x.msg for x in read_mcap(m.path).by_topic("/vehicle1/a_hat")]
    assert a_hats[0]["a_hat_0"] == A0 and "a_hat_0" not in a_hats[1]  # at start, then every 5 s
    assert a_hats[10]["rel_dev"] == pytest.approx(
        math.dist(record(10)["a_hat"], A0) / math.hypot(*A0)
    )


def test_a_cut_off_file_reads_up_to_its_last_complete_chunk(tmp_path):
    n = 3000
    m, _ = write_both(tmp_path, n)
    data = m.path.read_bytes()
    full = state_log_from_mcap(m.path)[0].records
    for frac in (0.3, 0.55, 0.9):
        cut = tmp_path / f"cut{frac}.mcap"
        cut.write_bytes(data[: int(len(data) * frac)])
        log, contents = state_log_from_mcap(cut)
        assert contents.truncated  # said, not silently short
        assert 0 < len(log.records) < n and log.records == full[: len(log.records)]
        assert log.bad_lines == 1


def test_a_message_that_is_not_json_is_counted_and_skipped(tmp_path):
    path = tmp_path / "bad.mcap"
    with path.open("wb") as fh:
        f = McapFile(fh, {"schema": "adaptive-flight/state-log", "version": 1})
        f.write("/vehicle1/events", "adaptive_flight.Event", {"t": 1.0, "seq": 1}, 1)
        f.write("/vehicle1/events", "adaptive_flight.Event", b"{not json", 2)
        f.write("/vehicle1/events", "adaptive_flight.Event", b"[1, 2]", 3)
        f.write("/vehicle1/events", "adaptive_flight.Event", {"t": 2.0, "seq": 2}, 4)
        f.finish()
    contents = read_mcap(path)
    assert contents.bad_messages == 2
    assert [m.msg["t"] for m in contents.messages] == [1.0, 2.0]


def test_not_an_mcap_file_is_a_clear_error(tmp_path):
    p = tmp_path / "x.mcap"
    p.write_text('{"schema": "adaptive-flight/state-log"}\n')
    with pytest.raises(ValueError, match="not an MCAP file"):
        read_mcap(p)


def test_rotated_parts_are_each_complete(tmp_path):
    policy = RetentionPolicy(max_total_bytes=10_000_000, max_file_bytes=40_000, keep=100)
    m, _ = write_both(tmp_path, 2000, policy)
    parts = [m.logs.new_path("state", ".mcap", k) for k in range(1, m.files + 1)]
    assert len(list(tmp_path.glob("state*.mcap"))) == m.files >= 3
    total = 0
    for k, p in enumerate(parts, 1):
        log, contents = state_log_from_mcap(p)
        assert contents.truncated == "" and log.header["part"] == k
        total += len(log.records)
    assert total == 2000


def test_write_errors_are_counted_not_raised(tmp_path):
    logs = LogDirectory(tmp_path)
    m = McapStateLog(logs, {}, "vehicle1")
    m.record(record(0))
    m._fh.close()  # the disk goes away under the writer
    for i in range(1, 200):
        m.record(record(i))  # must not raise into the loop
    assert m.errors >= 1 and m.last_error
    m.close()


def test_pose_and_setpoint_follow_the_state():
    msg = {"t": 1.5, "seq": 3, "position": [1.0, 2.0, 3.0], "beta": [3.0, 0.0, 0.0, math.pi / 2],
           "position_d": [0.0, 0.0, 1.0], "beta_d": [1.0, 0.0, 0.0, 0.0]}  # fmt: skip
    out = dict(derived_messages("v1", "state", msg))
    tf = out["tf"]
    assert tf["parent_frame_id"] == "world" and tf["child_frame_id"] == "v1/base_link"
    assert tf["translation"] == {"x": 1.0, "y": 2.0, "z": 3.0}
    assert tf["rotation"]["z"] == pytest.approx(math.sqrt(0.5))  # yaw 90 deg about z (up)
    assert tf["timestamp"] == {"sec": 1, "nsec": 500_000_000}
    assert out["setpoint"]["pose"]["position"] == {"x": 0.0, "y": 0.0, "z": 1.0}
    assert derived_messages("v1", "state", {"t": 1.0, "position": [math.nan, 0, 0]}) == []
    q = quaternion(0.3, -0.2, 1.0)
    assert math.fsum(v * v for v in q.values()) == pytest.approx(1.0)


WRITER = """
import sys, time
from companion.logs.log_files import LogDirectory
from companion.logs.mcap_log import McapStateLog
from tests.logs.test_mcap_log import record
m = McapStateLog(LogDirectory(sys.argv[1]), {"source": "kill test"}, "vehicle1", flush_every=1)
i = 0
while True:
    m.record(record(i))
    i += 1
    if i % 100 == 0:
        print(i, flush=True)
    time.sleep(0.0005)
"""


def test_a_process_killed_mid_flight_leaves_a_readable_log(tmp_path):
    root = Path(__file__).resolve().parents[2]
    proc = subprocess.Popen(
        [sys.executable, "-c", WRITER, str(tmp_path)],
        cwd=root,
        stdout=subprocess.PIPE,
        text=True,
        env={**os.environ, "PYTHONPATH": str(root)},
    )
    try:
        written = 0
        deadline = time.monotonic() + 60.0
        while written < 1500 and time.monotonic() < deadline:
            written = int(proc.stdout.readline() or 0) or written
        assert written >= 1500
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=10.0)
    (path,) = tmp_path.glob("state*.mcap")
    assert wait_for(lambda: path.stat().st_size > 0, 5.0)
    log, contents = state_log_from_mcap(path)
    assert contents.truncated  # no summary: the file was cut off
    assert len(log.records) > 0
    assert log.records == [record(i) for i in range(len(log.records))]


def test_the_service_writes_its_state_log_as_mcap_when_configured(tmp_path):
    from dataclasses import replace

    from tests.e2e_helpers import FakeAutopilot, free_udp_ports
    from tests.service.test_service import Running, service_config

    ports = free_udp_ports(2)
    cfg = service_config(tmp_path, ports)
    cfg = replace(cfg, logging=replace(cfg.logging, format="mcap"))
    with FakeAutopilot(ports[0], mocap_port=ports[1]):
        run = Running(cfg)
        try:
            assert wait_for(lambda: run.service.stats.cycles > 100, 20.0)
        finally:
            assert run.stop() == 0
    path = tmp_path / "latest.state.mcap"
    log, contents = state_log_from_mcap(path)
    assert contents.truncated == "" and contents.bad_messages == 0
    assert log.header["clock"] == "lockstep" and log.header["n_rotors"] == 4
    assert abs(len(log.records) - run.service.stats.cycles) <= 1
    assert {"u", "c", "a_hat", "beta", "sent"} <= set(log.records[-1])
    assert any(e["event"] == "summary" for e in log.events)
    ts = [r["t"] for r in log.records]
    assert ts == sorted(ts)
    assert "/vehicle1/tf" in contents.channels and "/vehicle1/log" in contents.channels


def test_the_torque_bias_estimate_rides_in_the_state_message_and_comes_back(tmp_path):
    logs = LogDirectory(tmp_path, RetentionPolicy())
    m = McapStateLog(logs, {"source": "test", "n_rotors": 4, "a_hat_0": A0_ROWS}, "vehicle1")
    for i in range(5):
        m.record({**record(i), "d_hat": [0.0, 0.1 * i, -0.2, 0.01]})
    m.close()
    got, _ = state_log_from_mcap(m.path)
    assert [r["d_hat"] for r in got.records] == [[0.0, 0.1 * i, -0.2, 0.01] for i in range(5)]
    with m.path.open("rb") as fh:
        summary = make_reader(fh).get_summary()
    (state,) = [summary.schemas[c.schema_id] for c in summary.channels.values()
                if c.topic == "/vehicle1/state"]  # fmt: skip
    assert "rad/s^2" in json.loads(state.data)["properties"]["d_hat"]["description"]
