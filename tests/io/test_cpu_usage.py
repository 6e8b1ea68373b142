"""The service's own CPU figure: process CPU time over wall time, % of one core."""

from __future__ import annotations

import os
import subprocess
import sys
import time

import pytest

from companion.io.cpu_usage import CpuUsage


def test_since_start_and_since_last_from_the_two_clocks():
    clock = {"cpu": 10.0, "wall": 100.0}
    usage = CpuUsage(cpu=lambda: clock["cpu"], wall=lambda: clock["wall"])
    assert usage.since_start() is None and usage.since_last() is None  # no wall time yet
    clock.update(cpu=10.3, wall=110.0)
    assert usage.since_last() == pytest.approx(3.0)
    clock.update(cpu=10.8, wall=120.0)
    assert usage.since_last() == pytest.approx(5.0)  # since the previous call only
    assert usage.since_start() == pytest.approx(4.0)  # 0.8 s over 20 s
    usage.restart()
    clock.update(cpu=11.8, wall=121.0)
    assert usage.since_start() == pytest.approx(100.0) and usage.since_last() == pytest.approx(100)


def test_counts_this_process_busy_and_not_asleep():
    """Busy, the figure is this thread's share of a core (less than 100 % on a loaded host);
    asleep, next to nothing: judged against each other, not against the host's load."""
    usage = CpuUsage()
    start = time.process_time()
    while time.process_time() - start < 0.1:  # one thread busy for 0.1 s of CPU time
        pass
    busy = usage.since_last()
    time.sleep(0.2)
    idle = usage.since_last()
    assert 0.0 < busy <= 100.0 * 1.05 and idle < busy / 4


def test_the_package_limits_the_blas_to_one_thread_unless_told_otherwise():
    """A threaded BLAS's workers spin after each large call, on the loop's cores."""
    code = "import companion, numpy, os; print(os.environ['OPENBLAS_NUM_THREADS'])"
    env = {k: v for k, v in os.environ.items() if not k.endswith("_NUM_THREADS")}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                         timeout=60, check=True)  # fmt: skip
    assert out.stdout.strip() == "1"
    out = subprocess.run([sys.executable, "-c", code], env={**env, "OPENBLAS_NUM_THREADS": "2"},
                         capture_output=True, text=True, timeout=60, check=True)  # fmt: skip
    assert out.stdout.strip() == "2"
