"""``companion bench``'s backend rows: MAVLink and PX4 DDS flown in the same run."""

from __future__ import annotations

import math

import pytest

from lab.bench import backend_rows
from lab.bench_service import bench_backends

pytestmark = pytest.mark.slow


def test_both_backends_are_measured_in_one_run(domain_id):
    b = bench_backends(lockstep_s=12.0, hover_s=4.0, runs=1, domain_id=domain_id)
    for key in ("mavlink", "px4-dds"):
        ls, rt = b[key]["lockstep"], b[key]["realtime"]
        assert ls["flight_sim_s"] > 5.0 and ls["realtime_factor"] > 0.0
        assert ls["latency_us"]["n"] > 100 and math.isfinite(ls["latency_us"]["p99"])
        assert rt["cpu_percent"] > 0.0 and rt["jitter_us"]["n"] > 20
    assert b["cpu_ratio"] == pytest.approx(
        b["px4-dds"]["realtime"]["cpu_percent"] / b["mavlink"]["realtime"]["cpu_percent"]
    )
    assert b["realtime_factor_ratio"] == pytest.approx(
        b["px4-dds"]["lockstep"]["realtime_factor"] / b["mavlink"]["lockstep"]["realtime_factor"]
    )
    rows = backend_rows(b)
    assert any("lockstep paper flight, PX4 1.16 DDS" in r for r in rows)
    assert any("attitude in -> motors out, lockstep, PX4 1.16 DDS" in r for r in rows)
    assert any("companion run CPU, PX4 1.16 DDS / MAVLink" in r for r in rows)
    assert any("lockstep real-time factor, PX4 1.16 DDS / MAVLink" in r for r in rows)


def test_the_lockstep_rows_alone_interleave_both_backends(domain_id, capsys):
    from lab.bench_service import bench_lockstep_backends, main

    b = bench_lockstep_backends(lockstep_s=8.0, runs=1, domain_id=domain_id)
    assert set(b) == {"mavlink", "px4-dds"}
    for runs_of in b.values():
        (r,) = runs_of
        assert r["realtime_factor"] > 0.0 and r["latency_us"]["n"] > 50
        assert r["load_average"] >= 0.0
    assert main(["--runs", "1", "--seconds", "6"]) == 0
    out = capsys.readouterr().out
    assert "px4-dds  median of 1:" in out and "mavlink  median of 1:" in out
    assert "px4-dds / mavlink real-time factor" in out
