"""``companion bench``'s table from measured figures (no measuring here)."""

from __future__ import annotations

import pytest

from lab.bench import bench_rows, cpu_over_io_floor


def _realtime(cpu: float) -> dict:
    return {"cpu_percent": cpu, "jitter_us": {"p50": 50.0, "p99": 300.0}, "rss_mb": 60.0,
            "service_cpus": [1]}  # fmt: skip


def test_the_service_cpu_is_also_given_over_its_io_floor_of_the_same_run():
    r = {"service_realtime": _realtime(5.4),
         "service_io_floor": {"cpu_percent": 1.5, "datagrams_per_cycle": 4.7}}  # fmt: skip
    assert cpu_over_io_floor(r) == pytest.approx(3.6)
    (line,) = [x for x in bench_rows(r) if x.startswith("companion run CPU / its I/O alone")]
    assert "3.6x" in line


@pytest.mark.parametrize(
    "r",
    [
        {"service_realtime": _realtime(5.4)},
        {"service_io_floor": {"cpu_percent": 1.5, "datagrams_per_cycle": 4.7}},
        {
            "service_realtime": _realtime(5.4),
            "service_io_floor": {"cpu_percent": 0.0, "datagrams_per_cycle": 4.7},
        },  # fmt: skip
        {
            "service_realtime": {"skipped": "no second CPU"},
            "service_io_floor": {"cpu_percent": 1.5, "datagrams_per_cycle": 4.7},
        },  # fmt: skip
    ],
)
def test_no_ratio_without_both_figures(r):
    assert cpu_over_io_floor(r) is None
    assert not any(x.startswith("companion run CPU / its I/O alone") for x in bench_rows(r))
