"""``sitl campaign``: the adaptive law against three baselines on the same vehicles and noise.

Controllers (each fed attitude set-points by the same outer loop: the paper's lateral PD of
Sec. III-C, and on the trajectory rows also the trajectory-grade loop,
:class:`companion.core.lateral.TrackingLaw`; a row's ``outer`` says which):

* ``adaptive`` -- eq. (6) with the default robustness parts, switched on as the scenario says;
* ``nominal`` -- the same law with adaptation off (A_hat_0 of eq. 4, the paper's "before");
* ``oracle`` -- the same law with A_hat = the true A and adaptation off; after a payload or motor
  change it is given the new true A at once (an oracle of the plant, not of the noise);
* ``pid`` -- the PX4-style cascade of :mod:`sitl.px4.cascade` with the fixed eq. (4) mixer.

Each flight is one :func:`sitl.simulate.fly` (1 kHz RK4 physics, 50 Hz control) with metrics
streamed by :class:`lab.metrics.FlightMetrics`; the random-vehicle hovers go through the
vectorized :mod:`lab.batch` path (500 Hz physics).  Flights run in a process pool.  Outputs: a
markdown table, a CSV with one row per flight, PNG plots and ``--json``.
"""

from __future__ import annotations

import csv
import json
import math
import os
import sys
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field, replace
from multiprocessing import get_context
from pathlib import Path

import numpy as np

from companion.core.adaptive import check_bias_gain, check_lam
from companion.core.config import FlightConfig
from companion.core.errors import ConfigError
from companion.core.flight import FLYING, CycleOutput, FlightCore
from lab.batch import BATCH_CONTROLLERS
from lab.indi import IndiBaseline
from lab.metrics import FlightMetrics, MetricWindow
from lab.scenarios import CONTROLLERS, OUTER_LOOPS, ScenarioSpec, campaign_scenarios
from sitl.plant.dynamics import Multirotor
from sitl.plant.vehicle import VehicleParams
from sitl.px4.cascade import PidBaseline
from sitl.simulate import fly

BATCH_MIN_FLIGHTS = 16  # below this, one-at-a-time is faster than numpy over few vehicles
SERIES_EVERY = 5  # cycles between plotted samples (10 Hz at 50 Hz control)
SUMMARY_KEYS = (
    "rms_z_m",
    "max_z_m",
    "rms_att_rad",
    "max_att_rad",
    "rms_pos_m",
    "max_pos_m",
    "effort",
    "activity",
    "saturated_frac",
)


def make_core(controller: str, vehicle: VehicleParams, config: FlightConfig | None = None):
    """The FlightCore of one controller for ``vehicle`` (config: the vehicle's crude estimate)."""
    cfg = config or FlightConfig(estimate=vehicle.estimate)
    if controller in ("adaptive", "nominal"):
        return FlightCore(cfg)
    if controller == "oracle":
        return FlightCore(cfg, a0=vehicle.true_matrix())
    baseline = {"pid": PidBaseline, "indi": IndiBaseline}.get(controller)
    if baseline is not None:  # on the crude model, with the adaptive law's rate and limits
        r = cfg.control.robustness
        law = baseline(vehicle.nominal_matrix(), rate_hz=cfg.control.rate_hz,
                       c_limits=(r.c_min, r.c_max))  # fmt: skip
        return FlightCore(cfg, controller=law)
    raise ValueError(f"unknown controller {controller!r}; one of {CONTROLLERS}")


def rss_bytes() -> int:
    """Resident set size of this process now (Linux /proc; peak RSS elsewhere)."""
    try:
        with open("/proc/self/statm") as fh:
            return int(fh.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
    except (OSError, ValueError, IndexError):
        import resource

        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024


class _Stop(Exception):
    """Raised by the observer to end a diverged flight early."""


@dataclass
class _Observer:
    """Feeds one flight's cycles to the metrics; keeps the oracle's A true; long-flight probes."""

    controller: str
    window: MetricWindow
    keep_series: bool = False
    probe_at: float | None = None  # long flight: snapshot A_hat and RSS here and at the end
    early: MetricWindow | None = None
    extra: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.metrics = FlightMetrics(1, self.window, SERIES_EVERY if self.keep_series else 0)
        self.early_metrics = FlightMetrics(1, self.early) if self.early else None
        self._params = None
        self._a_dev_max = 0.0

    def __call__(self, out: CycleOutput, core: FlightCore, plant: Multirotor) -> None:
        if self.controller == "oracle" and plant.params is not self._params:
            if self._params is not None:
                core.controller.reset(plant.params.true_matrix())
            self._params = plant.params
        phi, theta, _ = plant.euler()
        pos = plant.frame_position()
        pd = out.position_d
        bd = out.beta_d
        ez = pos[2] - bd[0]
        att = (phi - bd[1], theta - bd[2], out.e[3])
        pe = math.sqrt(sum((pos[i] - pd[i]) ** 2 for i in range(3)))
        flying = out.stream and out.mode in FLYING
        args = (
            np.array([flying]),
            np.array([ez]),
            np.array([att]),
            np.array([pe]),
            np.array([max(abs(phi), abs(theta))]),
            np.array([pos[2]]),
            np.array([out.c]),
            np.array([out.saturated]),
            np.array([plant.crashed]),
        )
        self.metrics.add(out.t, *args)
        if self.early_metrics is not None:
            self.early_metrics.add(out.t, *args)
        if self.probe_at is not None:
            self._probe(out.t, core)
        if self.metrics.diverged[0]:
            raise _Stop

    def _probe(self, t: float, core: FlightCore) -> None:
        ctl = core.controller
        a0 = core.a0
        scale = np.abs(a0).max(axis=1, keepdims=True)
        dev = float(np.max(np.abs(ctl.a_hat - a0) / scale))
        self._a_dev_max = max(self._a_dev_max, dev)
        if "a_hat_probe" not in self.extra and t >= self.probe_at:
            self.extra["a_hat_probe"] = ctl.a_hat.copy()
            self.extra["rss_probe_mb"] = rss_bytes() / 2**20

    def long_flight_summary(self, core: FlightCore) -> dict:
        """A_hat bounded / no drift / memory flat, as numbers."""
        ctl = core.controller
        a0 = core.a0
        scale = np.abs(a0).max(axis=1, keepdims=True)
        probe = self.extra.get("a_hat_probe", ctl.a_hat)
        early = self.early_metrics.finish()[0] if self.early_metrics else {}
        cond = ctl.condition() if hasattr(ctl, "condition") else 1.0
        return {
            "a_hat_max_rel_dev": self._a_dev_max,
            "a_hat_drift_rel": float(np.max(np.abs(ctl.a_hat - probe) / scale)),
            "a_hat_condition_end": float(cond),
            "rss_probe_mb": self.extra.get("rss_probe_mb", math.nan),
            "rss_end_mb": rss_bytes() / 2**20,
            "early_rms_z_m": early.get("rms_z_m", math.nan),
            "early_rms_att_rad": early.get("rms_att_rad", math.nan),
        }


def fly_flight(
    spec: ScenarioSpec,
    index: int,
    controller: str,
    keep_series: bool = False,
    outer: str = "paper",
) -> dict:
    """One flight of ``spec`` (its ``index``-th vehicle/seed pair) with ``controller`` behind
    the ``outer`` loop ("paper" or "tracking")."""
    vspec, seed = spec.flights[index]
    vehicle = vspec.build()
    early = None
    probe_at = None
    if spec.long_flight:
        probe_at = 0.2 * spec.duration
        early = MetricWindow(spec.t_on + 60.0, spec.t_on + 60.0 + 0.2 * spec.duration, math.inf)
    obs = _Observer(controller, spec.metric_window(), keep_series, probe_at, early)
    core = make_core(controller, vehicle, spec.flight_config(vehicle, outer))
    t0 = time.perf_counter()
    rss0 = rss_bytes()
    try:
        fly(
            vehicle,
            spec.scenario(controller),
            core=core,
            seed=seed,
            record_every=0,
            observer=obs,
            aero=spec.plant_aero(seed),
        )
    except _Stop:
        pass
    except ValueError as exc:  # non-finite tracking error or command: diverged
        obs.metrics.mark("nan", np.array([True]), math.nan)
        obs.extra["error"] = str(exc)[:200]
    row = {
        "scenario": spec.name,
        "controller": controller,
        "outer": outer,
        "vehicle": vspec.label,
        "seed": seed,
        "wall_s": time.perf_counter() - t0,
        **obs.metrics.finish()[0],
    }
    if spec.long_flight:
        row.update(obs.long_flight_summary(core))
        row["rss_start_mb"] = rss0 / 2**20
    if keep_series:
        row["series"] = obs.metrics.series
    return row


def fly_batch_flights(spec: ScenarioSpec, indices: Sequence[int], controller: str) -> list[dict]:
    """Flights ``indices`` of a hover scenario at once through :mod:`lab.batch`."""
    from lab.batch import fly_batch

    pairs = [spec.flights[i] for i in indices]
    vehicles = [v.build() for v, _ in pairs]
    t0 = time.perf_counter()
    res = fly_batch(
        vehicles,
        spec.scenario(controller),
        controller=controller,
        seeds=[s for _, s in pairs],
        config=spec.flight_config(vehicles[0]),
        window=spec.metric_window(),
    )
    wall = (time.perf_counter() - t0) / len(pairs)
    return [
        {
            "scenario": spec.name,
            "controller": controller,
            "outer": "paper",
            "vehicle": vs.label,
            "seed": seed,
            "wall_s": wall,
            **m,
        }
        for (vs, seed), m in zip(pairs, res.metrics, strict=True)
    ]


# -- the pool ----------------------------------------------------------------------------------


@dataclass(frozen=True)
class Task:
    scenario: str
    controller: str
    outer: str
    indices: tuple[int, ...]
    batch: bool
    keep_series: bool
    cost: float  # rough seconds, to start the longest first


def plan_tasks(specs: Iterable[ScenarioSpec], workers: int) -> list[Task]:
    tasks = []
    for spec in specs:
        n = len(spec.flights)
        batched = spec.batch and n >= BATCH_MIN_FLIGHTS  # INDI flies one at a time
        for ctl, outer in spec.variants:
            if batched and outer == "paper" and ctl in BATCH_CONTROLLERS:
                chunks = max(1, min(workers, n // (BATCH_MIN_FLIGHTS // 2)))
                for c in range(chunks):
                    idx = tuple(range(c, n, chunks))
                    cost = 0.1 * len(idx) + 3.0
                    tasks.append(Task(spec.name, ctl, outer, idx, True, False, cost))
            else:
                cost = spec.duration / (50.0 if spec.aero is not None else 70.0)
                for i in range(n):
                    keep = i == 0 and not spec.long_flight
                    tasks.append(Task(spec.name, ctl, outer, (i,), False, keep, cost))
    return sorted(tasks, key=lambda t: -t.cost)


_SPECS: dict[str, ScenarioSpec] = {}


def _specs(
    quick: bool,
    random_count: int | None,
    tracking: dict | None,
    controllers: Sequence[str] | None = None,
    lam: Sequence[float] | None = None,
    robustness: dict | None = None,
) -> list[ScenarioSpec]:
    """The campaign's scenarios, with ``tracking`` (field -> value) replacing fields of the
    tracking loop's configuration in every one of them (ablations: ``sitl campaign
    --tracking observer=false``); ``controllers`` keeps only those variants ("adaptive",
    "adaptive+tracking", ..., as :func:`variant` names them); ``lam`` replaces the adaptive
    law's ``control.gains.lam`` (4 values, z, roll, pitch, yaw) in every scenario, and
    ``robustness`` (field -> value) fields of its ``control.robustness`` (``sitl campaign
    --robustness torque_bias=true``)."""
    specs = campaign_scenarios(quick, random_count)
    if lam is not None:
        gains = [replace(s.control.gains, lam=tuple(float(x) for x in lam)) for s in specs]
        for g in gains:
            g.validate("--lam")
        specs = [replace(s, control=replace(s.control, gains=g)) for s, g in zip(specs, gains,
                 strict=True)]  # fmt: skip
    if robustness:
        out = []
        for s in specs:
            r = replace(s.control.robustness, **robustness)
            r.validate("--robustness")
            check_bias_gain(r, s.control.gains, "--robustness")
            out.append(replace(s, control=replace(s.control, robustness=r)))
        specs = out
    for s in specs:
        check_lam(s.control.robustness, s.control.gains, "--lam")
    if controllers:
        known = {variant({"controller": c, "outer": o}) for s in specs for c, o in s.variants}
        unknown = set(controllers) - known
        if unknown:
            raise ConfigError("--controllers", f"unknown {sorted(unknown)}; known: {sorted(known)}")
        keep = set(controllers)
        specs = [
            replace(s, variants=tuple(
                (c, o) for c, o in s.variants if variant({"controller": c, "outer": o}) in keep))
            for s in specs
        ]  # fmt: skip
    if not tracking:
        return specs
    out = []
    for spec in specs:
        cfg = replace(spec.control.tracking, **tracking)
        cfg.validate("--tracking")
        out.append(replace(spec, control=replace(spec.control, tracking=cfg)))
    return out


def _init_worker(
    quick: bool,
    random_count: int | None,
    tracking=None,
    controllers=None,
    lam=None,
    robustness=None,
) -> None:
    _SPECS.clear()
    specs = _specs(quick, random_count, tracking, controllers, lam, robustness)
    _SPECS.update({s.name: s for s in specs})


def _run_task(task: Task) -> list[dict]:
    spec = _SPECS[task.scenario]
    if task.batch:
        return fly_batch_flights(spec, task.indices, task.controller)
    return [fly_flight(spec, task.indices[0], task.controller, task.keep_series, task.outer)]


def _progress(done: int, total: int, t0: float, label: str) -> None:
    width = 30
    frac = done / max(total, 1)
    el = time.perf_counter() - t0
    eta = el / frac - el if frac > 0 else math.nan
    bar = "#" * int(width * frac) + "." * (width - int(width * frac))
    sys.stderr.write(f"\r[{bar}] {done}/{total} tasks  {el:5.0f} s  eta {eta:4.0f} s  {label:<28}")
    if done == total:
        sys.stderr.write("\n")
    sys.stderr.flush()


def run_flights(
    quick: bool = False,
    workers: int | None = None,
    scenarios: Sequence[str] | None = None,
    random_count: int | None = None,
    progress: bool = True,
    tracking: dict | None = None,
    controllers: Sequence[str] | None = None,
    lam: Sequence[float] | None = None,
    robustness: dict | None = None,
) -> list[dict]:
    """Every flight of the campaign (or of the named scenarios), one dict each; ``tracking``
    overrides fields of the tracking loop's configuration, ``controllers`` keeps only those
    variants, ``lam`` replaces the adaptive law's lam, ``robustness`` fields of its
    robustness parts (:func:`_specs`)."""
    if workers is not None and workers < 1:
        raise ConfigError("--workers", f"must be at least 1, got {workers}")
    if random_count is not None and random_count < 1:
        raise ConfigError("--random-count", f"must be at least 1, got {random_count}")
    workers = workers or min(2, os.cpu_count() or 1)
    specs = _specs(quick, random_count, tracking, controllers, lam, robustness)
    if scenarios:
        known = {s.name for s in specs}
        unknown = set(scenarios) - known
        if unknown:
            raise ConfigError("--scenarios", f"unknown {sorted(unknown)}; known: {sorted(known)}")
        specs = [s for s in specs if s.name in scenarios]
    tasks = plan_tasks(specs, workers)
    rows: list[dict] = []
    t0 = time.perf_counter()
    if workers <= 1:
        _init_worker(quick, random_count, tracking, controllers, lam, robustness)
        results: Iterable[list[dict]] = map(_run_task, tasks)
        for i, r in enumerate(results, 1):
            rows += r
            if progress:
                _progress(i, len(tasks), t0, _label(r[0]))
        return rows
    ctx = get_context("fork" if sys.platform.startswith("linux") else "spawn")
    init = (quick, random_count, tracking, controllers, lam, robustness)
    with ctx.Pool(workers, _init_worker, init) as pool:
        for i, r in enumerate(pool.imap_unordered(_run_task, tasks), 1):
            rows += r
            if progress:
                _progress(i, len(tasks), t0, _label(r[0]))
    return rows


def _label(row: dict) -> str:
    return f"{row['scenario']}/{variant(row)}"


def variant(row: dict) -> str:
    """A row's controller with its outer loop when that is not the paper's ("adaptive",
    "adaptive+tracking")."""
    outer = row.get("outer", "paper")
    return row["controller"] if outer == "paper" else f"{row['controller']}+{outer}"


def _variant_order(ctl: str, outer: str) -> int:
    return OUTER_LOOPS.index(outer) * len(CONTROLLERS) + CONTROLLERS.index(ctl)


# -- summary -----------------------------------------------------------------------------------


def aggregate(rows: Sequence[dict]) -> list[dict]:
    """One result per (scenario, controller, outer loop): counts, means over held flights,
    worst settle, worst maximum position error."""
    order = {s.name: i for i, s in enumerate(campaign_scenarios(True))}
    groups: dict[tuple[str, str, str], list[dict]] = {}
    for r in rows:
        groups.setdefault((r["scenario"], r["controller"], r.get("outer", "paper")), []).append(r)
    out = []
    for (scen, ctl, outer), rs in sorted(
        groups.items(),
        key=lambda kv: (order.get(kv[0][0], 99), _variant_order(kv[0][1], kv[0][2])),
    ):
        held = [r for r in rs if not r["diverged"]]
        res: dict = {"scenario": scen, "controller": ctl, "outer": outer, "flights": len(rs)}
        res["diverged"] = len(rs) - len(held)
        reasons: dict[str, int] = {}
        for r in rs:
            if r["diverged"]:
                reasons[r["reason"]] = reasons.get(r["reason"], 0) + 1
        res["reasons"] = reasons
        for key in SUMMARY_KEYS:
            vals = [r[key] for r in held]
            res[key] = float(np.mean(vals)) if vals else math.nan
        worst = [r["max_pos_m"] for r in held]
        res["worst_max_pos_m"] = float(max(worst)) if worst else math.nan
        settles = [r["settle_s"] for r in held if not math.isnan(r["settle_s"])]
        res["settle_s"] = float(max(settles)) if settles else math.nan
        res["settle_median_s"] = float(np.median(settles)) if settles else math.nan
        for key in ("a_hat_max_rel_dev", "a_hat_drift_rel", "rss_probe_mb", "rss_end_mb"):
            vals = [r[key] for r in held if key in r]
            if vals:
                res[key] = float(max(vals))
        for key in ("early_rms_z_m", "early_rms_att_rad"):
            vals = [r[key] for r in held if key in r]
            if vals:
                res[key] = float(np.mean(vals))
        out.append(res)
    return out


def _find(summary: Sequence[dict], scen: str, ctl: str, outer: str = "paper") -> dict | None:
    return next(
        (
            r
            for r in summary
            if r["scenario"] == scen and r["controller"] == ctl and r.get("outer") == outer
        ),
        None,
    )


#: the trajectory targets: scenario -> largest 3-D RMS position error of the adaptive law behind
#: the tracking loop (m), on the campaign's figure-8 with sensor noise and the crude model
POSITION_TARGETS = {"figure8_drag": 0.025, "figure8_wind": 0.04}


def check_targets(rows: Sequence[dict], summary: Sequence[dict]) -> list[tuple[str, bool, str]]:
    """The campaign's targets (docs/campaign.md, Targets), each (name, met, detail)."""
    out = []
    by_flight: dict[tuple, dict[str, bool]] = {}
    for r in rows:
        key = (r["scenario"], r.get("outer", "paper"), r["vehicle"], r["seed"])
        by_flight.setdefault(key, {})[r["controller"]] = r["diverged"]
    bad = [
        k
        for k, d in by_flight.items()
        if d.get("adaptive") and any(not d[c] for c in d if c != "adaptive")
    ]
    out.append(
        (
            "adaptive never diverges where a baseline holds",
            not bad,
            f"{len(bad)} flights" + (f": {bad[:5]}" if bad else ""),
        )
    )
    for scen in sorted({r["scenario"] for r in summary if r["scenario"].startswith("random")}):
        a, o, p = (_find(summary, scen, c) for c in ("adaptive", "oracle", "pid"))
        if not (a and o and p):
            continue
        for key in ("rms_z_m", "rms_att_rad"):
            ratio = a[key] / o[key] if o[key] > 0 else math.inf
            out.append(
                (
                    f"{scen} {key}: adaptive <= 1.5x oracle and < pid",
                    ratio <= 1.5 and a[key] < p[key],
                    f"adaptive {a[key]:.4g}, oracle {o[key]:.4g} ({ratio:.2f}x), pid {p[key]:.4g}",
                )
            )
    for scen in ("payload", "motor_fault"):
        a = _find(summary, scen, "adaptive")
        if a:
            out.append(
                (
                    f"{scen}: adaptive recovers within 3 s",
                    a["settle_s"] <= 3.0,
                    f"worst {a['settle_s']:.2f} s, median {a['settle_median_s']:.2f} s",
                )
            )
    for scen, limit in POSITION_TARGETS.items():
        a = _find(summary, scen, "adaptive", "tracking")
        if a:
            out.append(
                (
                    f"{scen}: adaptive+tracking rms position error <= {limit * 100:g} cm",
                    a["rms_pos_m"] <= limit and a["diverged"] == 0,
                    f"{a['rms_pos_m'] * 100:.2f} cm (max {a['worst_max_pos_m'] * 100:.1f} cm, "
                    f"{a['diverged']} of {a['flights']} diverged)",
                )
            )
    trajectory_rows = sorted({(r["scenario"], r.get("outer", "paper")) for r in summary
                              if _is_trajectory(r["scenario"])})  # fmt: skip
    for scen, outer in trajectory_rows:
        a, p = _find(summary, scen, "adaptive", outer), _find(summary, scen, "pid", outer)
        if a and p:
            out.append(
                (
                    f"{scen} ({outer} loop): adaptive rms position error <= pid",
                    a["rms_pos_m"] <= p["rms_pos_m"] and a["diverged"] <= p["diverged"],
                    f"adaptive {a['rms_pos_m'] * 100:.2f} cm, pid {p['rms_pos_m'] * 100:.2f} cm",
                )
            )
    return out


def _is_trajectory(scenario: str) -> bool:
    return scenario.startswith(("figure8", "circle", "waypoints"))


def _fmt(x: float, scale: float = 1.0, digits: int = 2) -> str:
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return "-"
    if math.isinf(x):
        return "never"
    return f"{x * scale:.{digits}f}"


def format_markdown(summary: Sequence[dict], targets=(), timing: dict | None = None) -> str:
    """The campaign table (cm, degrees) plus the targets."""
    head = (
        "| scenario | controller | outer loop | flights | diverged | rms z~ cm | max z~ cm | "
        "rms att~ deg | max att~ deg | rms pos cm | max pos cm | settle s (worst) | effort | "
        "sat % |"
    )
    lines = [head, "|" + "---|" * 14]
    deg = 180.0 / math.pi
    for r in summary:
        div = f"{r['diverged']}" + (
            " (" + ", ".join(f"{k} {v}" for k, v in r["reasons"].items()) + ")"
            if r["reasons"]
            else ""
        )
        lines.append(
            f"| {r['scenario']} | {r['controller']} | {r.get('outer', 'paper')} | "
            f"{r['flights']} | {div} | "
            f"{_fmt(r['rms_z_m'], 100)} | {_fmt(r['max_z_m'], 100)} | "
            f"{_fmt(r['rms_att_rad'], deg)} | {_fmt(r['max_att_rad'], deg)} | "
            f"{_fmt(r['rms_pos_m'], 100)} | {_fmt(r.get('worst_max_pos_m'), 100)} | "
            f"{_fmt(r['settle_s'], 1, 1)} | "
            f"{_fmt(r['effort'], 1, 3)} | {_fmt(r['saturated_frac'], 100, 1)} |"
        )
    longs = [r for r in summary if "a_hat_drift_rel" in r]
    if longs:
        lines += ["", "| long flight | controller | max rel. A_hat-A_hat_0 | A_hat drift after "
                  "20 % | RSS at 20 % MB | RSS end MB | early rms z~ cm | late rms z~ cm |",
                  "|---|---|---|---|---|---|---|---|"]  # fmt: skip
        for r in longs:
            lines.append(
                f"| {r['scenario']} | {r['controller']} | {_fmt(r['a_hat_max_rel_dev'], 1, 3)} | "
                f"{_fmt(r['a_hat_drift_rel'], 1, 4)} | {_fmt(r['rss_probe_mb'], 1, 1)} | "
                f"{_fmt(r['rss_end_mb'], 1, 1)} | {_fmt(r.get('early_rms_z_m'), 100, 3)} | "
                f"{_fmt(r['rms_z_m'], 100, 3)} |"
            )
    if targets:
        lines += ["", "Targets:"]
        lines += [f"- [{'x' if ok else ' '}] {name}: {detail}" for name, ok, detail in targets]
    if timing:
        lines += ["", ", ".join(f"{k}: {v}" for k, v in timing.items())]
    return "\n".join(lines)


def write_csv(rows: Sequence[dict], path: Path) -> None:
    keys: list[str] = []
    for r in rows:
        keys += [k for k in r if k not in keys and k != "series"]
    with path.open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=keys, extrasaction="ignore")
        w.writeheader()
        for r in sorted(rows, key=lambda r: (r["scenario"], r["controller"], str(r["vehicle"]))):
            w.writerow(r)


def write_plots(rows: Sequence[dict], summary: Sequence[dict], out_dir: Path) -> list[Path]:
    """Per scenario: error time series of the first flight, all controllers; plus RMS bars."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    paths = []
    scenarios = []
    for r in rows:
        if "series" in r and r["scenario"] not in scenarios:
            scenarios.append(r["scenario"])
    for scen in scenarios:
        fig, axes = plt.subplots(3, 1, figsize=(9, 7), sharex=True)
        for r in rows:
            if r["scenario"] != scen or "series" not in r:
                continue
            s = r["series"]
            t = np.asarray(s["t"])
            axes[0].plot(t, 100 * np.asarray(s["z"]), lw=0.8, label=variant(r))
            axes[1].plot(t, np.degrees(s["att"]), lw=0.8)
            axes[2].plot(t, 100 * np.asarray(s["pos"]), lw=0.8)
        axes[0].set_ylabel("z~ (cm)")
        axes[1].set_ylabel("max |att~| (deg)")
        axes[2].set_ylabel("|p - p_d| (cm)")
        axes[2].set_xlabel("t (s)")
        axes[0].legend(loc="upper right", fontsize=8)
        axes[0].set_title(f"{scen}: first flight, window metrics only")
        fig.tight_layout()
        p = out_dir / f"campaign_{scen}.png"
        fig.savefig(p, dpi=110)
        plt.close(fig)
        paths.append(p)
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.5))
    scens = list(dict.fromkeys(r["scenario"] for r in summary))
    x = np.arange(len(scens))
    variants = list(dict.fromkeys((r["controller"], r.get("outer", "paper")) for r in summary))
    width = 0.8 / max(len(variants), 1)
    for j, (ctl, outer) in enumerate(variants):
        label = ctl if outer == "paper" else f"{ctl}+{outer}"
        for ax, key, scale in ((axes[0], "rms_z_m", 100), (axes[1], "rms_att_rad", 180 / math.pi)):
            vals = [(_find(summary, s, ctl, outer) or {}).get(key, math.nan) * scale for s in scens]
            ax.bar(x + (j - 0.5 * (len(variants) - 1)) * width, vals, width, label=label)
    for ax, lab in ((axes[0], "rms z~ (cm)"), (axes[1], "rms att~ (deg)")):
        ax.set_xticks(x, scens, rotation=30, ha="right", fontsize=8)
        ax.set_yscale("log")
        ax.set_ylabel(lab)
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    p = out_dir / "campaign_rms.png"
    fig.savefig(p, dpi=110)
    plt.close(fig)
    paths.append(p)
    return paths


def _json_clean(x):
    if isinstance(x, float) and not math.isfinite(x):
        return None if math.isnan(x) else ("inf" if x > 0 else "-inf")
    if isinstance(x, dict):
        return {k: _json_clean(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_json_clean(v) for v in x]
    if isinstance(x, np.generic):
        return x.item()
    return x


@dataclass
class CampaignResult:
    rows: list[dict]
    summary: list[dict]
    targets: list[tuple[str, bool, str]]
    wall_s: float
    files: list[Path]


def run_campaign(
    *,
    quick: bool = False,
    out_dir: str | Path | None = "campaign-results",
    json_path: str | Path | None = None,
    workers: int | None = None,
    scenarios: Sequence[str] | None = None,
    random_count: int | None = None,
    plots: bool = True,
    progress: bool = True,
    tracking: dict | None = None,
    controllers: Sequence[str] | None = None,
    lam: Sequence[float] | None = None,
    robustness: dict | None = None,
) -> CampaignResult:
    """Run, summarize, print the table and write the files (``tracking``, ``controllers``,
    ``lam``, ``robustness``: :func:`run_flights`')."""
    t0 = time.perf_counter()
    rows = run_flights(
        quick, workers, scenarios, random_count, progress, tracking, controllers, lam, robustness
    )
    wall = time.perf_counter() - t0
    summary = aggregate(rows)
    targets = check_targets(rows, summary)
    timing = {
        **({"tracking": ", ".join(f"{k}={v}" for k, v in tracking.items())} if tracking else {}),
        **({"lam": ", ".join(f"{x:g}" for x in lam)} if lam is not None else {}),
        **(
            {"robustness": ", ".join(f"{k}={v}" for k, v in robustness.items())}
            if robustness
            else {}
        ),
        "flights": len(rows),
        "wall": f"{wall:.0f} s",
        "workers": workers or min(2, os.cpu_count() or 1),
        "mode": "quick" if quick else "full",
    }
    table = format_markdown(summary, targets, timing)
    print(table)
    files: list[Path] = []
    if out_dir is not None:
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        (out / "campaign.md").write_text(table + "\n")
        write_csv(rows, out / "campaign.csv")
        files += [out / "campaign.md", out / "campaign.csv"]
        if plots:
            files += write_plots(rows, summary, out)
        print("wrote: " + ", ".join(str(p) for p in files))
    if json_path is not None:
        doc = {
            "results": summary,
            "targets": [{"name": n, "met": ok, "detail": d} for n, ok, d in targets],
            "timing": timing,
            "flights": [{k: v for k, v in r.items() if k != "series"} for r in rows],
        }
        Path(json_path).write_text(json.dumps(_json_clean(doc), indent=2))
        print(f"json: {json_path}")
    return CampaignResult(rows, summary, targets, wall, files)
