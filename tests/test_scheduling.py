"""Real-time scheduling of the control thread (companion.scheduling): only the calling thread
changes, a worker started from it goes back to normal, and a refusal says what to grant."""

from __future__ import annotations

import os
import threading

import pytest

from companion import scheduling
from companion.errors import ConfigError
from companion.service_config import service_config_from_mapping


def in_thread(fn):
    """``fn()`` in a new thread (the test's own thread keeps its policy); its result."""
    box = {}
    t = threading.Thread(target=lambda: box.update(r=fn()))
    t.start()
    t.join(10.0)
    return box["r"]


def policy(tid: int = 0) -> int:
    return os.sched_getscheduler(tid)


def test_priority_zero_changes_nothing():
    before = policy()
    assert scheduling.set_fifo(0) is None and policy() == before


def test_fifo_is_the_calling_threads_alone_and_a_worker_started_from_it_goes_back():
    outside = policy()

    def body():
        why = scheduling.set_fifo(10)
        mine = (policy(), os.sched_getparam(0).sched_priority)
        if why is not None:  # unprivileged: refused, with what to grant, nothing changed
            return why, mine, None, None
        inherited = in_thread(scheduling.is_realtime)  # a new thread starts with our policy
        reset = in_thread(lambda: (scheduling.normal_priority(), scheduling.is_realtime())[1])
        return why, mine, inherited, reset

    why, mine, inherited, reset = in_thread(body)
    if why is None:
        assert mine == (os.SCHED_FIFO, 10) and inherited and reset is False
    else:
        assert "RLIMIT_RTPRIO" in why and "LimitRTPRIO" in why and mine == (outside, 0)
    assert policy() == outside  # this thread was never touched


def test_a_refusal_names_the_priority_and_what_would_allow_it(monkeypatch):
    def refuse(*_):
        raise PermissionError(1, "Operation not permitted")

    monkeypatch.setattr(os, "sched_setscheduler", refuse)
    why = scheduling.set_fifo(50)
    assert why.startswith("Operation not permitted") and "priority 50" in why
    assert "CAP_SYS_NICE" in why and "RLIMIT_RTPRIO of at least 50" in why


@pytest.mark.parametrize("bad", [-1, 100])
def test_priority_out_of_range_is_a_config_error_naming_the_key(bad):
    with pytest.raises(ConfigError, match="scheduling.realtime_priority"):
        service_config_from_mapping({"scheduling": {"realtime_priority": bad}})


def test_bench_keep_awake_spins_at_idle_priority_on_the_cpu_and_stops():
    """The bench's diagnostic spinner (companion.bench_service.keep_awake): SCHED_IDLE, on the
    CPUs it was given, burning CPU while it runs, and gone afterwards."""
    import time

    from companion.bench_service import _cpu_seconds, keep_awake

    cpu = max(os.sched_getaffinity(0))
    with keep_awake({cpu}) as proc:
        deadline = time.monotonic() + 10.0
        while time.monotonic() < deadline:  # the policy is set by the child's first line
            if os.sched_getscheduler(proc.pid) == os.SCHED_IDLE:
                break
            time.sleep(0.01)
        assert os.sched_getscheduler(proc.pid) == os.SCHED_IDLE
        assert os.sched_getaffinity(proc.pid) == {cpu}
        cpu0 = _cpu_seconds(proc.pid)
        time.sleep(0.3)
        assert _cpu_seconds(proc.pid) > cpu0, "the spinner used no CPU"
    assert proc.poll() is not None
