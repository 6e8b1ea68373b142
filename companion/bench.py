"""``companion bench``: measured performance figures, printed (never asserted in tests).

Each figure is measured in this run on this machine: the adaptive law's step (eq. 6 with all
robustness parts on, N = 4 and N = 6), the whole flight-core cycle, and the in-process
simulation's real-time factor for one quad at 1 kHz physics.
"""

from __future__ import annotations

import json
import platform
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np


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
    from companion.adaptive import AdaptiveController
    from companion.dynamic_matrix import nominal_matrix
    from sitl.vehicle import load_vehicle

    vehicle = load_vehicle({4: "paper", 6: "hexa", 8: "octa"}[n_rotors])
    ctl = AdaptiveController(nominal_matrix(vehicle.estimate))
    ctl.set_adapting(True)
    rng = np.random.default_rng(0)
    errs = [tuple(float(x) for x in rng.normal(0, 0.01, 4)) for _ in range(256)]
    return time_calls(lambda i: ctl.update(errs[i & 255], errs[(i + 7) & 255]), n)


def bench_flight_core(n: int = 20000) -> dict[str, float]:
    from companion.flight import FlightCore
    from companion.measurements import AttitudeSample, PositionSample

    core = FlightCore()
    core.on_attitude(AttitudeSample(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0))
    core.on_position(PositionSample(0.0, 0.0, 0.0, 0.0))
    core.takeoff(0.0)
    core.set_adaptation(0.0, True)
    state = {"t": 0.0}

    def cycle(i: int) -> None:
        t = state["t"] = state["t"] + 0.02
        core.on_attitude(AttitudeSample(t, 0.01, -0.01, 0.0, 0.0, 0.0, 0.0))
        core.on_position(PositionSample(t, 0.0, 0.0, 0.3))
        core.step(t)

    return time_calls(cycle, n)


def bench_simulation(duration: float = 20.0) -> dict[str, float]:
    from sitl.simulate import fly, paper_scenario
    from sitl.vehicle import load_vehicle

    vehicle = load_vehicle("paper")
    t0 = time.perf_counter()
    fly(vehicle, paper_scenario(duration, t_on=5.0), seed=1, physics_hz=1000.0)
    wall = time.perf_counter() - t0
    return {"sim_s": duration, "wall_s": wall, "realtime_factor": duration / wall}


def _campaign_chunk(args: tuple[list[int], float]) -> int:
    from sitl.batch import fly_batch
    from sitl.simulate import paper_scenario
    from sitl.vehicle import load_vehicle, random_vehicle

    seeds, duration = args
    base = load_vehicle("quad")
    vehicles = [random_vehicle(s, 4, base) for s in seeds]
    fly_batch(vehicles, paper_scenario(duration, t_on=0.5), controller="adaptive", seeds=seeds)
    return len(seeds)


def bench_campaign_throughput(
    n_flights: int = 1000, duration: float = 75.0, workers: int = 2
) -> dict[str, float]:
    """Vehicle-flights of ``duration`` s through the vectorized batch (sitl.batch), 500 Hz RK4,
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
    n = 3000 if quick else 20000
    results = {
        "machine": {
            "python": platform.python_version(),
            "cpu": platform.processor() or platform.machine(),
        },
        "adaptive_step_quad": bench_adaptive_step(4, n),
        "adaptive_step_hexa": bench_adaptive_step(6, n),
        "flight_core_cycle": bench_flight_core(n),
        "simulation_quad_1khz": bench_simulation(5.0 if quick else 20.0),
        "campaign_throughput": bench_campaign_throughput(100 if quick else 1000),
    }
    print(format_bench(results))
    if json_path:
        Path(json_path).write_text(json.dumps(results, indent=2))
    return results


def format_bench(results: dict) -> str:
    lines = [f"{'figure':<34} {'p50':>10} {'p99':>10}  target", "-" * 72]
    targets = {
        "adaptive_step_quad": "p50 <= 20 us, p99 <= 100 us",
        "adaptive_step_hexa": "p50 <= 20 us, p99 <= 100 us",
        "flight_core_cycle": "(whole cycle, for reference)",
    }
    for key, target in targets.items():
        r = results[key]
        lines.append(f"{key + ' (us)':<34} {r['p50_us']:>10.1f} {r['p99_us']:>10.1f}  {target}")
    sim = results["simulation_quad_1khz"]
    lines.append(
        f"{'in-process sim, quad, 1 kHz RK4':<34} {sim['realtime_factor']:>9.0f}x "
        f"{'':>10}  >= 100x real time ({sim['sim_s']:.0f} s simulated in {sim['wall_s']:.2f} s)"
    )
    if "campaign_throughput" in results:
        c = results["campaign_throughput"]
        lines.append(
            f"{'campaign, batch vehicle-flights':<34} {c['wall_per_1000_s']:>8.1f} s "
            f"{'':>10}  1000 x {c['flight_s']:.0f} s flights <= 60 s on {c['workers']} cores "
            f"({c['flights']} flown in {c['wall_s']:.1f} s)"
        )
    m = results["machine"]
    lines.append(f"measured on: Python {m['python']}, {m['cpu']}")
    return "\n".join(lines)
