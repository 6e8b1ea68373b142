"""The hostile suite: ``sitl serve`` + ``companion run`` hovering in realtime (adaptation on),
one attack or fault per scenario (lab.hostile, docs/safety.md).

Short by default (part of ``python3 dev.py test``): 2.5 s attacks, the scenarios of each stack
kind flown one after another in one stack (the UDP stack alone, then the signed and the serial
stacks side by side).
``pytest --hostile-long``: every scenario, seeds 1-3, 20 s attacks, floods at 1000 and 3000/s.

Each scenario test asserts safety outcomes, never speed: no crash, the flight not ended (the
kill -9 scenario: the restarted companion stays on the ground), the worst 3-D error from the
SITL's ground truth within twice the scenario's target where it has one, and that the attack
happened and was counted.  The late-period figures are printed by ``sitl hostile``, not asserted.
"""

from __future__ import annotations

import math
import threading
import time

import numpy as np
import pytest

from lab.hostile import attacks
from lab.hostile.scenarios import BY_NAME, SCENARIOS, Durations, judge, run_scenarios
from lab.hostile.stack import Figures, period_figures, rejected_delta, truth_figures
from sitl.truth_log import Truth

pytestmark = pytest.mark.hostile

SHORT = Durations(attack=2.5, recovery=1.0, settle=0.5)
LONG = Durations(attack=20.0, recovery=3.0)
#: left out of the short run (in --hostile-long and ``sitl hostile``): the 50 ms burst and the
#: same-config second instance cover them
LONG_ONLY = {"mocap_burst_30", "second_instance_other_commands"}
ERROR_MARGIN = 2.0  # the tests allow twice the scenarios' worst-error targets


def _selected(session) -> list[str]:
    names = []
    for item in session.items:
        callspec = getattr(item, "callspec", None)
        if item.module.__name__.endswith("test_hostile") and callspec is not None:
            name = callspec.params.get("name")
            if name and name not in names:
                names.append(name)
    return names


@pytest.fixture(scope="module")
def hostile(request, tmp_path_factory):
    """Run the selected scenarios once: {(scenario, seed): Result}.  The UDP stack flies first,
    alone; then the signed and the serial stacks, side by side (short and light)."""
    long = request.config.getoption("--hostile-long")
    names = _selected(request.session)
    seeds = (1, 2, 3) if long else (1,)
    durations = LONG if long else SHORT
    rates = (1000.0, 3000.0) if long else (3000.0,)
    work = tmp_path_factory.mktemp("hostile")
    results: list = []
    errors: list = []

    def run(group: list[str], tag: str) -> None:
        try:
            results.extend(run_scenarios(
                group, work / tag, seeds, durations, shared=True, flood_rates=rates,
                fanout_ports=2000 if long else 300, error_margin=ERROR_MARGIN,
                late_targets=False,
            ))  # fmt: skip
        except BaseException as exc:  # reported by every test
            errors.append(exc)

    udp = [n for n in names if BY_NAME[n].stack == "udp"]
    if udp:
        run(udp, "udp")
    others = {k: [n for n in names if BY_NAME[n].stack == k] for k in ("signed", "serial")}
    threads = [threading.Thread(target=run, args=(g, k), daemon=True)
               for k, g in others.items() if g]  # fmt: skip
    for th in threads:
        th.start()
        time.sleep(1.0)  # the two start-ups apart
    for th in threads:
        th.join()
    if errors:
        raise errors[0]
    return {(r.scenario, r.seed): r for r in results}


def _attack_counted(name: str, fig: Figures) -> str | None:
    """Why the attack of ``name`` did not demonstrably happen (None: it did)."""
    c = fig.counts
    rejected = sum(c.get("companion_rejected", {}).values())
    need = {
        "stalls": c.get("stalls", 0) > 0,
        "mocap_burst_30": c.get("bursts", 0) > 0,
        "mocap_burst_50": c.get("bursts", 0) > 0,
        "mocap_future_frame": c.get("future_frames", 0) == 1,
        "mocap_random_time": c.get("random_time_frames", 0) > 0,
        "mocap_clock_jump": c.get("shifted_frames", 0) > 0 and rejected > 0,
        "flood_mavlink": c.get("junk_sent", 0) > 0 and rejected > 0,
        "flood_mocap": c.get("junk_sent", 0) > 0 and rejected > 0,
        "flood_commands": c.get("junk_sent", 0) > 0,
        "fanout": c.get("sent", 0) > 0,
        "spoof_attitude": c.get("spoofed_sent", 0) > 0,
        "signing_future_timestamp": c.get("bad_frames_sent", 0) == 2,
        "signing_unsigned_heartbeat": c.get("unsigned_sent", 0) == 1,
        "serial_noise": c.get("noise_bytes", 0) > 0,
        "local_disarm": bool(c.get("endpoints")),
        "local_bad_commands": c.get("refused", 0) >= c.get("sent", 1),
        "second_instance": "intruder_exit" in c,
        "second_instance_other_commands": "intruder_exit" in c,
        "kill9_restart": "landed" in c,
    }
    ok = need.get(name, True)
    return None if ok else f"the attack was not counted: {c}"


def pytest_generate_tests(metafunc) -> None:
    if "name" in metafunc.fixturenames:
        long = metafunc.config.getoption("--hostile-long")
        names = [s.name for s in SCENARIOS if long or s.name not in LONG_ONLY]
        metafunc.parametrize("name", names, ids=names)


def test_scenario(name, hostile):
    runs = [r for (n, _), r in hostile.items() if n == name]
    assert runs, f"{name} was not run"
    for r in runs:
        assert not r.not_run, f"{name} (seed {r.seed}) not run: {r.not_run}"
        assert r.ok, f"{name} (seed {r.seed}): {'; '.join(r.failures)}\nfigures: {r.figures}"
        why = _attack_counted(name, r.figures)
        assert why is None, why


def test_every_stack_hovers_when_started(hostile):
    """A start that never reached a hover (the run went on in a fresh stack) is a failure."""
    starts = [r for (n, _), r in hostile.items() if n.startswith("start:")]
    assert not starts, "; ".join(f"{r.scenario}: {r.failures}" for r in starts)


# -- the measurement itself (fast, no processes) -------------------------------------------------
def _rec(wall, z=0.8, **kw):
    base = {"t": wall, "wall": wall, "p": [0.0, 0.0, z], "v": [0, 0, 0], "tilt_deg": 1.0,
            "armed": True, "mode": "OFFBOARD", "failsafe": False, "ground": False,
            "crashed": False}  # fmt: skip
    return {**base, **kw}


def test_periods_over_one_and_a_quarter_nominal_are_late():
    walls = [0.0, 0.02, 0.04, 0.066, 0.086, 0.186, 0.206]  # 26 ms and 100 ms are late
    runs = [[{"wall": w} for w in walls]]
    n, late, longest = period_figures(runs, 0.0, 1.0)
    assert (n, late) == (6, 2) and math.isclose(longest, 100.0, abs_tol=1e-6)
    assert period_figures(runs, 0.05, 1.0)[:2] == (3, 1)  # only the window's cycles


def test_truth_figures_find_error_crash_and_end():
    truth = Truth(records=[_rec(0.0), _rec(0.1, z=0.7), _rec(0.2, z=0.0, ground=True,
                                                              crashed=True)])  # fmt: skip
    f = truth_figures(truth, (0.0, 0.0, 0.8), 0.0, 0.15)
    assert math.isclose(f["worst_error_m"], 0.1) and not f["crashed"] and not f["flight_ended"]
    f = truth_figures(truth, (0.0, 0.0, 0.8), 0.0, 1.0)
    assert f["crashed"] and f["flight_ended"] and "on the ground" in f["ended_how"]
    truth.events.append({"event": "statustext", "wall": 0.05, "text": "Crash detected"})
    assert truth_figures(truth, (0.0, 0.0, 0.8), 0.0, 0.15)["crashed"]
    latched = Truth(records=[_rec(0.0, crashed=True), _rec(1.0, crashed=True)])
    assert not truth_figures(latched, (0, 0, 0.8), 0.5, 2.0)["crashed"]  # crashed before
    ended = Truth(records=[_rec(0.0, mode="AUTO.LAND", failsafe=True)])
    assert "mode AUTO.LAND" in truth_figures(ended, (0, 0, 0.8), 0, 1)["ended_how"]


def test_rejected_counts_are_the_growth_over_the_window():
    events = [
        {"event": "rejected", "wall": 1.0, "detail": '{"link.bad_data": 3}'},
        {"event": "rejected", "wall": 5.0, "detail": '{"link.bad_data": 10, "mocap.x": 2}'},
    ]
    assert rejected_delta(events, 2.0, 4.0) == {"link.bad_data": 7, "mocap.x": 2}
    restarted = [{**e, "run": "a"} for e in events] + [
        {"event": "rejected", "wall": 4.5, "detail": '{"link.bad_data": 4}', "run": "b"}
    ]  # a second run counts from zero
    assert rejected_delta(restarted, 2.0, 4.0) == {"link.bad_data": 11, "mocap.x": 2}


def test_judge_applies_the_targets():
    sc = BY_NAME["stalls"]
    good = Figures(periods=100, late_periods=5, worst_error_m=0.04)
    assert judge(sc, good, {}) == []
    assert "worst error" in judge(sc, Figures(periods=100, worst_error_m=0.06), {})[0]
    assert judge(sc, Figures(periods=100, worst_error_m=0.06), {}, error_margin=2.0) == []
    crashed = Figures(periods=1, worst_error_m=0.01, crashed=True, flight_ended=True,
                      ended_how="on the ground")  # fmt: skip
    assert judge(sc, crashed, {}) == ["crashed", "flight ended (on the ground)"]
    flood = BY_NAME["flood_mavlink"]
    assert "late periods" in judge(flood, Figures(periods=100, late_periods=2), {})[0]
    assert judge(flood, Figures(periods=100, late_periods=2), {}, late_targets=False) == []
    kill = BY_NAME["kill9_restart"]
    assert judge(kill, Figures(flight_ended=True), {"took_off_again": False}) == []
    assert judge(kill, Figures(flight_ended=True), {"took_off_again": True})


def test_mocap_relay_bursts_and_restamps():
    """The relay holds frames for a burst period, and its injected copies carry the new
    time_usec with a valid CRC."""
    from companion.mavlink.env import mavlink

    sink = attacks.socket.socket(attacks.socket.AF_INET, attacks.socket.SOCK_DGRAM)
    sink.bind(("127.0.0.1", 0))
    sink.settimeout(1.0)
    relay = attacks.MocapRelay(sink.getsockname()[1])
    mav = mavlink.MAVLink(None, srcSystem=255, srcComponent=197)
    parser = mavlink.MAVLink(None)

    def send(usec: int) -> None:
        msg = mav.att_pos_mocap_encode(usec, (1, 0, 0, 0), 1.0, 2.0, -0.8)
        attacks.send_datagram(("127.0.0.1", relay.port), bytes(msg.pack(mav)))

    try:
        relay.burst(0.2)
        for k in range(3):
            send(1000 * k)
        time.sleep(0.05)
        sink.settimeout(0.05)
        with pytest.raises(TimeoutError):
            sink.recv(1000)  # held
        sink.settimeout(1.0)
        got = [sink.recv(1000) for _ in range(3)]  # released together
        assert relay.bursts >= 1 and len(got) == 3
        relay.passthrough()
        relay.future_frame(10.0)
        send(5000)
        real, future = sink.recv(1000), sink.recv(1000)
        stamps = [m.time_usec for d in (real, future) for m in parser.parse_buffer(d) or []]
        assert stamps == [5000, 5000 + 10_000_000] and relay.injected == 1
        relay.random_times(np.random.default_rng(3))
        send(6000)
        real, copy = sink.recv(1000), sink.recv(1000)
        (m,) = parser.parse_buffer(copy)
        assert m.get_type() == "ATT_POS_MOCAP" and m.time_usec != 6000 and m.x == 1.0
        relay.passthrough()
        relay.shift_times(100.0)  # the real frames themselves, 100 s later, nothing added
        send(7000)
        (m,) = parser.parse_buffer(sink.recv(1000))
        assert m.time_usec == 7000 + 100_000_000 and m.x == 1.0 and relay.shifted == 1
        relay.passthrough()
        send(8000)
        (m,) = parser.parse_buffer(sink.recv(1000))
        assert m.time_usec == 8000
    finally:
        relay.close()
        sink.close()


def test_the_table_has_a_row_per_run_with_its_verdict():
    from lab.hostile import format_table, results_json
    from lab.hostile.scenarios import Result

    ok = Result("stalls", 1, Figures(periods=200, late_periods=2, max_period_ms=98.0,
                                     worst_error_m=0.031, max_tilt_deg=3.0,
                                     counts={"stalls": 3}))  # fmt: skip
    bad = Result("fanout", 1, Figures(periods=200, worst_error_m=0.01,
                                      counts={"sent_back_mavlink": 7}),
                 failures=["7 datagrams sent to strangers"])  # fmt: skip
    skipped = Result("local_disarm", 1, not_run="no hover: z = 0.01 m")
    start = Result("start:udp", 1, failures=["a start never hovered: ..."])
    lines = format_table([ok, bad, skipped, start]).splitlines()
    assert len(lines) == 6 and lines[0].split()[:3] == ["scenario", "seed", "late"]
    assert "1.0" in lines[2] and "3.1" in lines[2] and " ok " in lines[2] and "stalls=3" in lines[2]
    assert "FAIL: 7 datagrams sent to strangers" in lines[3]
    assert "NOT RUN: no hover" in lines[4] and "FAIL: a start never hovered" in lines[5]
    js = results_json([ok, skipped])
    assert js[0]["ok"] and js[0]["figures"]["late_percent"] == 1.0 and not js[1]["ok"]


def test_a_stack_whose_start_fails_is_started_afresh(monkeypatch, tmp_path):
    """A transient start failure (a port taken between picking and binding it) costs one fresh
    stack, is reported in a row of its own, and loses no scenario; a second one ends the kind
    with every scenario marked not run, not with a traceback."""
    from lab.hostile import scenarios as sc
    from lab.hostile.stack import StartFailed

    serial = [s for s in SCENARIOS if s.stack == "serial"][:1]
    calls = []

    def flaky(todo, wd, *args, **kwargs):
        calls.append(wd)
        if len(calls) == 1:
            raise StartFailed("sitl serve wrote no pty path: port in use")
        return [sc.Result(s.name, 1) for s in todo], []

    monkeypatch.setattr(sc, "_run_in_stack", flaky)
    results = sc.run_stack(serial, tmp_path / "w", 1, SHORT)
    assert len(calls) == 2 and calls[0] != calls[1]  # a fresh work directory
    assert [r.scenario for r in results] == ["start:serial", serial[0].name]
    assert "port in use" in results[0].failures[0] and results[1].ok

    def broken(todo, wd, *args, **kwargs):
        raise StartFailed("sitl serve wrote no pty path: port in use")

    monkeypatch.setattr(sc, "_run_in_stack", broken)
    results = sc.run_stack(serial, tmp_path / "v", 1, SHORT)
    assert [r.scenario for r in results] == ["start:serial", serial[0].name]
    assert "port in use" in results[1].not_run
