"""``companion bench``: every performance figure of the project, measured side by side in one run.

Printed as one table (median and p99 where a figure has a distribution, the target beside it)
and, with ``--json``, written for machines.  Nothing here is asserted in a test: these machines
are shared and noisy.  The figures:

* the adaptive law's step (eq. 6 with every robustness part on; N = 4 and N = 6) and the whole
  flight-core cycle, in-process, warm and right after a control period asleep;
* the in-process simulation's real-time factor (one quad, 1 kHz RK4);
* the service over MAVLink against ``sitl serve``: sensor-to-actuator latency and real-time
  factor of the lockstep paper flight (:mod:`lab.bench_service`), 50 Hz period jitter,
  CPU and RSS of ``companion run`` in a realtime hover, on a core of its own as deployed (with
  and without a ground station subscribed to its telemetry, on SCHED_FIFO, and with the core
  polling when idle instead of halting: root only) and unpinned, three runs of each
  interleaved (the median-CPU run shown, every run's figures beside it), and the CPU of its
  I/O alone for reference;
* how late a 50 Hz timer wake comes on each CPU, all measured at once (which CPU to give the
  service);
* the realtime hover under 3,000 junk datagrams/s on the MAVLink port, against the same hover
  without them in the same run: periods over 1.25 x nominal (:mod:`lab.bench_link`);
* ``sitl serve`` alone in lockstep with a minimal client (:mod:`lab.bench_server`);
* telemetry: publish cost on the loop and delivery latency (:mod:`lab.bench_telemetry`);
* campaign throughput: batch vehicle-flights (:mod:`lab.batch`).
"""

from __future__ import annotations

import json
import os
import platform
import sys
import time
from collections.abc import Callable
from dataclasses import asdict
from pathlib import Path

import numpy as np

from lab.bench_link import link_flood_rows
from lab.bench_table import header, row


def _percentiles(samples_ns: list[int]) -> dict[str, float]:
    us = np.asarray(samples_ns, dtype=float) / 1000.0
    return {
        "p50_us": float(np.percentile(us, 50)),
        "p99_us": float(np.percentile(us, 99)),
        "n": int(us.size),
    }


def time_calls(fn: Callable[[int], object], n: int, warmup: int = 200) -> dict[str, float]:
    for i in range(warmup):
        fn(i)
    out = []
    clock = time.perf_counter_ns
    for i in range(n):
        t0 = clock()
        fn(i)
        out.append(clock() - t0)
    return _percentiles(out)


def bench_adaptive_step(n_rotors: int, n: int = 20000) -> dict[str, float]:
    from companion.core.adaptive import AdaptiveController
    from companion.core.dynamic_matrix import nominal_matrix
    from sitl.plant.vehicle import load_vehicle

    vehicle = load_vehicle({4: "paper", 6: "hexa", 8: "octa"}[n_rotors])
    ctl = AdaptiveController(nominal_matrix(vehicle.estimate))
    ctl.set_adapting(True)
    rng = np.random.default_rng(0)
    errs = [tuple(float(x) for x in rng.normal(0, 0.01, 4)) for _ in range(256)]
    return time_calls(lambda i: ctl.update(errs[i & 255], errs[(i + 7) & 255]), n)


def _hover_cycle() -> Callable[[int], None]:
    """One cycle of a hovering, adapting :class:`~companion.core.flight.FlightCore` (both sensor
    samples in, one step) per call: held at its set-point, 0.3 m up, a small attitude error,
    no motor at a limit."""
    from companion.core.flight import FlightCore
    from companion.core.measurements import AttitudeSample, PositionSample

    core = FlightCore()
    core.on_attitude(AttitudeSample(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0))
    core.on_position(PositionSample(0.0, 0.0, 0.0, 0.3))
    core.takeoff(0.0, altitude=0.3)
    core.set_adaptation(0.0, True)
    state = {"t": 0.0}

    def cycle(i: int) -> None:
        t = state["t"] = state["t"] + 0.02
        core.on_attitude(AttitudeSample(t, 0.01, -0.01, 0.0, 0.0, 0.0, 0.0))
        core.on_position(PositionSample(t, 0.0, 0.0, 0.3))
        core.step(t)

    return cycle


def bench_flight_core(n: int = 20000) -> dict[str, float]:
    return time_calls(_hover_cycle(), n)


IDLE_MODES = {  # key: (seconds before the cycle, spent asleep or spinning)
    "asleep_20ms": (0.02, "sleep"),
    "asleep_0.2ms": (0.0002, "sleep"),
    "busy_20ms": (0.02, "spin"),
}


def bench_flight_core_after_idle(
    n: int = 250, block: int = 25, settle: int = 5
) -> dict[str, dict[str, float]]:
    """The flight-core cycle timed right after the thread spent a control period (20 ms)
    asleep, as the service's cycle starts, against the same after 0.2 ms asleep and after
    20 ms spinning, on the service's core (:func:`core_split`).  The three alternate in blocks
    of ``block`` cycles (the first ``settle`` of each block, in transition from the previous
    mode, are not counted), ``n`` counted cycles each.

    What the idle core's lost caches cost: on a board whose idle cores keep their caches the
    three are close.  On a VM whose host gives an idle vCPU's physical core to other work, the
    first is several times the others (docs/benchmarks.md, "On a virtual machine and on a
    companion board"): there the service's CPU is set by what a cycle touches, not by how many
    instructions it runs.
    """
    from lab.bench_service import core_split

    split = core_split()
    mine = os.sched_getaffinity(0)
    cycle = _hover_cycle()
    for i in range(200):
        cycle(i)
    clock = time.perf_counter_ns
    samples: dict[str, list[int]] = {key: [] for key in IDLE_MODES}
    try:
        if split is not None:
            os.sched_setaffinity(0, split[0])
        for _ in range(max(1, n // block)):
            for key, (idle_s, how) in IDLE_MODES.items():
                for i in range(block + settle):
                    if how == "sleep":
                        time.sleep(idle_s)
                    else:
                        end = clock() + int(idle_s * 1e9)
                        while clock() < end:
                            pass
                    t0 = clock()
                    cycle(i)
                    if i >= settle:
                        samples[key].append(clock() - t0)
    finally:
        os.sched_setaffinity(0, mine)
    return {key: _percentiles(v) for key, v in samples.items()}


def bench_simulation(duration: float = 20.0) -> dict[str, float]:
    from sitl.plant.vehicle import load_vehicle
    from sitl.simulate import fly, paper_scenario

    vehicle = load_vehicle("paper")
    fly(vehicle, paper_scenario(1.0, t_on=0.5), seed=1)  # one-time imports (numpy.random) out
    walls = []
    for _ in range(3):  # median of three: this machine is shared
        t0 = time.perf_counter()
        fly(vehicle, paper_scenario(duration, t_on=5.0), seed=1, physics_hz=1000.0)
        walls.append(time.perf_counter() - t0)
    wall = sorted(walls)[1]
    return {"sim_s": duration, "wall_s": wall, "realtime_factor": duration / wall, "walls_s": walls}


def _campaign_chunk(args: tuple[list[int], float]) -> int:
    from lab.batch import fly_batch
    from sitl.plant.vehicle import load_vehicle, random_vehicle
    from sitl.simulate import paper_scenario

    seeds, duration = args
    base = load_vehicle("quad")
    vehicles = [random_vehicle(s, 4, base) for s in seeds]
    fly_batch(vehicles, paper_scenario(duration, t_on=0.5), controller="adaptive", seeds=seeds)
    return len(seeds)


def bench_campaign_throughput(
    n_flights: int = 1000, duration: float = 75.0, workers: int = 2
) -> dict[str, float]:
    """Vehicle-flights of ``duration`` s through the vectorized batch (lab.batch), 500 Hz RK4,
    adaptive law, noise on, split over ``workers`` processes; wall time including set-up."""
    from multiprocessing import get_context

    chunks = [(list(range(1 + w, n_flights + 1, workers)), duration) for w in range(workers)]
    t0 = time.perf_counter()
    with get_context("fork").Pool(workers) as pool:
        done = sum(pool.map(_campaign_chunk, chunks))
    wall = time.perf_counter() - t0
    return {
        "flights": done,
        "flight_s": duration,
        "workers": workers,
        "wall_s": wall,
        "wall_per_1000_s": wall * 1000.0 / done,
    }


def run_bench(json_path: str | None = None, quick: bool = False) -> dict:
    """Measure everything (``quick``: fewer samples, shorter flights), print one table."""
    from lab.bench_link import bench_link_flood
    from lab.bench_server import lockstep_rtf
    from lab.bench_service import (
        bench_backends,
        bench_cpu_wakes,
        bench_io_floor,
        bench_lockstep_paper,
        bench_realtime_pinned_and_unpinned,
    )
    from lab.bench_telemetry import bench_telemetry

    n = 3000 if quick else 20000
    steps = [
        ("adaptive_step_quad", lambda: bench_adaptive_step(4, n)),
        ("adaptive_step_hexa", lambda: bench_adaptive_step(6, n)),
        ("flight_core_cycle", lambda: bench_flight_core(n)),
        ("flight_core_after_idle", lambda: bench_flight_core_after_idle(100 if quick else 250)),
        ("simulation_quad_1khz", lambda: bench_simulation(5.0 if quick else 20.0)),
        ("service_lockstep", lambda: bench_lockstep_paper(30.0 if quick else 75.0)),
        (
            "service_realtime*",  # "*": the measure returns several keys
            lambda: bench_realtime_pinned_and_unpinned(5.0 if quick else 10.0, 1 if quick else 3),
        ),
        (
            "backends",
            lambda: bench_backends(
                15.0 if quick else 30.0, 5.0 if quick else 10.0, 1 if quick else 3
            ),
        ),  # fmt: skip
        ("service_io_floor", lambda: bench_io_floor(5.0 if quick else 10.0)),
        ("link_flood", lambda: bench_link_flood(3000.0, 5.0 if quick else 10.0)),
        ("cpu_wakes", lambda: bench_cpu_wakes(10.0 if quick else 30.0)),
        ("sitl_lockstep", lambda: asdict(lockstep_rtf(15.0 if quick else 75.0))),
        ("telemetry", lambda: bench_telemetry(quick=quick)),
        ("campaign_throughput", lambda: bench_campaign_throughput(1000, 15.0 if quick else 75.0)),
    ]
    results: dict = {
        "machine": {
            "python": platform.python_version(),
            "cpu": platform.processor() or platform.machine(),
            "cores": os.cpu_count(),
            "load_average_1min": os.getloadavg()[0],
        }
    }
    for key, measure in steps:
        print(f"measuring {key} ...", file=sys.stderr, flush=True)
        if key.endswith("*"):
            results.update(measure())
        else:
            results[key] = measure()
    print(format_bench(results))
    if json_path:
        Path(json_path).write_text(json.dumps(results, indent=2))
    return results


def cpu_over_io_floor(r: dict) -> float | None:
    """The service's CPU at 50 Hz on its own core over the CPU of its I/O alone (both from the
    same run of :func:`run_bench`), or None when either is missing or zero."""
    rt, io = r.get("service_realtime", {}), r.get("service_io_floor", {})
    cpu, floor = rt.get("cpu_percent"), io.get("cpu_percent")
    if not cpu or not floor or "skipped" in rt:
        return None
    return cpu / floor


def bench_rows(r: dict) -> list[str]:
    """The table rows, one figure each (missing figures are left out)."""
    rows = header()
    for key, label in (
        ("adaptive_step_quad", "adaptive law step, quad (us)"),
        ("adaptive_step_hexa", "adaptive law step, hexa (us)"),
        ("flight_core_cycle", "flight-core cycle, quad (us)"),
    ):
        if key in r:
            target = "(reference)" if key == "flight_core_cycle" else "p50 <= 20, p99 <= 100"
            rows.append(row(label, f"{r[key]['p50_us']:.1f}", f"{r[key]['p99_us']:.1f}", target))
    if "flight_core_after_idle" in r:
        idle = r["flight_core_after_idle"]
        cold, warm = idle["asleep_20ms"]["p50_us"], idle["busy_20ms"]["p50_us"]
        for key, label in (
            ("asleep_20ms", "20 ms asleep before"),
            ("asleep_0.2ms", "0.2 ms asleep before"),
            ("busy_20ms", "20 ms busy before"),
        ):
            rows.append(
                row(
                    f"flight-core cycle, {label} (us)",
                    f"{idle[key]['p50_us']:.1f}",
                    f"{idle[key]['p99_us']:.1f}",
                    f"(reference: asleep / busy = {cold / warm:.1f}x)"
                    if key == "asleep_20ms"
                    else "(reference)",
                )
            )
    if "simulation_quad_1khz" in r:
        sim = r["simulation_quad_1khz"]
        rows.append(
            row(
                "in-process simulation, quad, 1 kHz RK4",
                f"{sim['realtime_factor']:.0f}x",
                "",
                f">= 100x real time (median of 3: {sim['sim_s']:.0f} s in {sim['wall_s']:.2f} s)",
            )
        )
    if "service_lockstep" in r:
        ls = r["service_lockstep"]
        rows.append(
            row(
                "sensor-to-actuator latency, lockstep (us)",
                f"{ls['latency_us']['p50']:.0f}",
                f"{ls['latency_us']['p99']:.0f}",
                "p99 <= 1000",
            )
        )
        rows.append(
            row(
                "paper flight over MAVLink, lockstep",
                f"{ls['realtime_factor']:.1f}x",
                "",
                f">= 30x real time ({ls['flight_sim_s']:.0f} s in {ls['flight_wall_s']:.1f} s)",
            )
        )
    if "backends" in r:
        rows += backend_rows(r["backends"])
    from lab.bench_service import REALTIME_VARIANTS

    for key, variant in REALTIME_VARIANTS.items():
        if key not in r:
            continue
        rt, where = r[key], variant.label
        if "skipped" in rt:
            rows.append(row(f"companion run CPU at 50 Hz, {where}", "-", "", rt["skipped"]))
            continue
        if variant.pin and not rt.get("service_cpus"):
            where = "unpinned: < 2 CPUs"
        if variant.realtime_priority and not rt.get("realtime_applied"):
            where += " refused, normal priority"
        runs_cpu = rt.get("runs_cpu_percent", [rt["cpu_percent"]])
        runs_p99 = rt.get("runs_jitter_p99_us", [rt["jitter_us"]["p99"]])
        spread = (
            f" ({len(runs_cpu)} runs: {min(runs_p99):.0f}-{max(runs_p99):.0f})"
            if len(runs_p99) > 1
            else ""
        )
        rows.append(
            row(
                f"50 Hz period jitter, realtime, {where} (us)",
                f"{rt['jitter_us']['p50']:.0f}",
                f"{rt['jitter_us']['p99']:.0f}",
                ("p99 <= 500" if key == "service_realtime" else "(reference)") + spread,
            )
        )
        spread = (
            f" ({len(runs_cpu)} runs: {min(runs_cpu):.2f}-{max(runs_cpu):.2f} %)"
            if len(runs_cpu) > 1
            else ""
        )
        rows.append(
            row(
                f"companion run CPU at 50 Hz, {where}",
                f"{rt['cpu_percent']:.2f}%",
                "",
                ("<= 3 % of one core" if key == "service_realtime" else "(reference)") + spread,
            )
        )
        if key == "service_realtime":
            rows.append(
                row("companion run resident memory", f"{rt['rss_mb']:.1f} MB", "", "<= 100 MB")
            )
    if "service_io_floor" in r:
        io = r["service_io_floor"]
        rows.append(
            row(
                "the service's I/O alone at 50 Hz, own core",
                f"{io['cpu_percent']:.2f}%",
                "",
                f"(reference: wake, drain {io['datagrams_per_cycle']:.1f} datagrams, send 1)",
            )
        )
        ratio = cpu_over_io_floor(r)
        if ratio is not None:
            rows.append(
                row("companion run CPU / its I/O alone, own core", f"{ratio:.1f}x", "",
                    "(reference: the same run; the host's cost of a wake-up cancels)")
            )  # fmt: skip
    if "link_flood" in r:
        rows += link_flood_rows(r["link_flood"])
    for cpu, w in r.get("cpu_wakes", {}).items():
        rows.append(
            row(
                f"50 Hz timer wake, idle CPU {cpu}, lateness (ms)",
                f"{w['p50']:.2f}",
                f"{w['p99']:.2f}",
                f"(reference: max {w['max_ms']:.1f} ms, {w['over_5ms']} of {w['n']} over 5 ms)",
            )
        )
    if "sitl_lockstep" in r:
        sl = r["sitl_lockstep"]
        rows.append(
            row(
                "sitl serve alone, lockstep round trip (ms)",
                f"{sl['round_trip_p50_ms']:.3f}",
                f"{sl['round_trip_p99_ms']:.3f}",
                f"real-time factor {sl['rtf']:.1f}x",
            )
        )
    if "telemetry" in r:
        tm = r["telemetry"]
        rows.append(
            row(
                "telemetry publish on the loop (us)",
                f"{tm['publish_us']['p50']:.1f}",
                f"{tm['publish_us']['p99']:.1f}",
                "p50 <= 20",
            )
        )
        rows.append(
            row(
                "telemetry wake as the loop goes idle (us)",
                f"{tm['wake_us']['p50']:.1f}",
                f"{tm['wake_us']['p99']:.1f}",
                "(off the cycle's path)",
            )
        )
        rows.append(
            row(
                "telemetry delivery latency, loopback (ms)",
                f"{tm['latency_ms']['p50']:.2f}",
                f"{tm['latency_ms']['p99']:.2f}",
                f"p99 <= 2 ({100 * tm['delivered']:.1f} % delivered)",
            )
        )
    if "campaign_throughput" in r:
        c = r["campaign_throughput"]
        label = f"campaign: {c['flights']} vehicle-flights of {c['flight_s']:.0f} s"
        target = f"1000 x 75 s <= 60 s ({c['workers']} processes)"
        rows.append(row(label, f"{c['wall_s']:.1f} s", "", target))
    return rows


def backend_rows(b: dict) -> list[str]:
    """MAVLink and PX4 DDS side by side, from the same run (:func:`bench_backends`)."""
    out = []
    for key, name in (("mavlink", "MAVLink"), ("px4-dds", "PX4 1.16 DDS")):
        ls, rt = b[key]["lockstep"], b[key]["realtime"]
        runs = b[key]["runs_realtime_factor"]
        out.append(
            row(
                f"lockstep paper flight, {name}",
                f"{ls['realtime_factor']:.1f}x",
                "",
                f">= 30x real time ({len(runs)} runs: {min(runs):.1f}-{max(runs):.1f}x)",
            )
        )
        out.append(
            row(
                f"attitude in -> motors out, lockstep, {name} (us)",
                f"{ls['latency_us']['p50']:.0f}",
                f"{ls['latency_us']['p99']:.0f}",
                "p99 <= 1000",
            )
        )
        out.append(
            row(
                f"50 Hz period jitter, realtime, pinned, {name} (us)",
                f"{rt['jitter_us']['p50']:.0f}",
                f"{rt['jitter_us']['p99']:.0f}",
                "(reference)",
            )
        )
        out.append(row(f"companion run CPU at 50 Hz, pinned, {name}",
                       f"{rt['cpu_percent']:.1f} %", "", "(reference)"))  # fmt: skip
    out.append(row("companion run CPU, PX4 1.16 DDS / MAVLink", f"{b['cpu_ratio']:.2f}x", "",
                   "same run, medians"))  # fmt: skip
    if "realtime_factor_ratio" in b:
        out.append(row("lockstep real-time factor, PX4 1.16 DDS / MAVLink",
                       f"{b['realtime_factor_ratio']:.2f}x", "", "same run, medians"))  # fmt: skip
    return out


def format_bench(results: dict) -> str:
    m = results["machine"]
    foot = (
        f"measured on: Python {m['python']}, {m['cpu']}, {m.get('cores', '?')} cores, "
        f"1-min load average {m.get('load_average_1min', float('nan')):.2f} at start"
    )
    return "\n".join([*bench_rows(results), foot])
