"""The paper's hover experiment (Sec. IV-B) in simulation: ``sitl paper``.

Three flights (different sensor-noise seeds) of the ``paper`` vehicle: take-off to z_d = 0.8 m,
75 s, adaptation switched on at t = 23 s.  Prints the before/after table, writes the Figs. 6-8
equivalents and, with ``--json``, the summary as
``{"flights": [{"seed": 1, "before": {...}, "after": {...}}, ...]}``.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path

from companion.core.adaptive import LamScale
from companion.core.config import PAPER_LAM, ControlConfig, FlightConfig
from companion.ground.paper_report import FlightSeries, before_after, format_table, write_figures
from sitl.plant.vehicle import VehicleParams, load_vehicle
from sitl.simulate import SimResult, fly, paper_scenario

PAPER_SEEDS = (1, 2, 3)


@dataclass
class PaperFlight:
    seed: int
    result: SimResult
    series: FlightSeries
    summary: dict


def paper_config(vehicle: VehicleParams) -> FlightConfig:
    """The paper's experiment's flight core: the vehicle's crude estimate and the paper's gains
    (:data:`~companion.core.config.PAPER_LAM` per unit of the nominal hover command, i.e. eq. 6's
    constant Lambda), the torque-bias estimate off (eq. 6's own command), everything else the
    defaults."""
    control = ControlConfig()
    control = replace(
        control,
        gains=replace(control.gains, lam=PAPER_LAM, lam_scale=LamScale.NOMINAL),
        robustness=replace(control.robustness, torque_bias=False),
    )
    return FlightConfig(estimate=vehicle.estimate, control=control).validate()


def run_flight(
    seed: int,
    vehicle: VehicleParams | None = None,
    *,
    duration: float = 75.0,
    t_on: float = 23.0,
    config: FlightConfig | None = None,
) -> PaperFlight:
    vehicle = vehicle or load_vehicle("paper")
    config = config or paper_config(vehicle)
    result = fly(vehicle, paper_scenario(duration, t_on), config=config, seed=seed)
    series = FlightSeries.from_records(result.records, label=f"seed {seed}")
    summary = {"seed": seed, **before_after(series), "crashed": result.crashed}
    return PaperFlight(seed, result, series, summary)


def run_experiment(
    seeds: Sequence[int] = PAPER_SEEDS,
    *,
    vehicle: str = "paper",
    duration: float = 75.0,
    t_on: float = 23.0,
    out_dir: str | Path | None = "paper-results",
    json_path: str | Path | None = None,
) -> list[PaperFlight]:
    params = load_vehicle(vehicle)
    flights = [run_flight(s, params, duration=duration, t_on=t_on) for s in seeds]
    print(
        f"The paper's hover experiment in simulation: vehicle '{params.name}', {duration:.0f} s, "
        f"adaptation on at {t_on:.0f} s, seeds {list(seeds)}"
    )
    print(format_table([(f"seed {f.seed}", f.summary) for f in flights]))
    if out_dir is not None:
        paths = write_figures([f.series for f in flights], out_dir)
        print("figures: " + ", ".join(str(p) for p in paths))
    if json_path is not None:
        Path(json_path).write_text(json.dumps({"flights": [f.summary for f in flights]}, indent=2))
        print(f"summary: {json_path}")
    return flights
