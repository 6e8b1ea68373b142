"""``companion experiment``: the paper's hover experiment flown over MAVLink or PX4's uXRCE-DDS
topics, as a user would.

Starts ``sitl serve`` (lockstep by default, or realtime) and ``companion run`` as two processes
on free loopback ports (``autopilot = "px4-dds"``: ``sitl serve --interface px4-dds`` and
``[autopilot] backend = "px4-dds"`` on a DDS domain, Cyclone on 127.0.0.1; mocap over UDP
either way), with a service configuration that flies the paper's schedule unattended
(Sec. IV-B): take-off to z_d = 0.8 m, adaptation on at t = 23 s, land at t = 75 s, disarm, exit.
Times are flight times with the take-off at 0.5 s, exactly as the in-process ``sitl paper``
scenario (:func:`sitl.simulate.paper_scenario`), so the two are directly comparable: the service
gets ``adapt_after = t_on - 0.5`` and ``land_after = duration - 0.5`` (seconds after take-off).

Afterwards the figures and the before/after table come from the companion's own state log
(``latest.state.jsonl`` in the run's log directory) through :mod:`companion.ground.paper_report`;
the cycles from the landing on are left out, as the in-process flight ends at ``duration`` without
landing.
"""

from __future__ import annotations

import contextlib
import json
import subprocess
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

from companion.core.config import PAPER_LAM
from companion.ground.paper_report import FlightSeries, before_after, format_table, write_figures
from companion.logs.state_log import read_state_log
from lab.harness import Proc, free_udp_ports, udp_port_bound, wait_for
from sitl.plant.vehicle import load_vehicle

TAKEOFF_AT = 0.5  # s: the in-process scenario's take-off time (sitl.simulate.paper_scenario)
REPO = Path(__file__).resolve().parents[1]
SITL_EXIT_GRACE = 3.0  # s: the SITL's own exit after the companion's, before it is stopped


@dataclass
class ExperimentResult:
    exit_code: int
    summary: dict | None = None
    state_log: Path | None = None
    tlog: Path | None = None
    wall_s: float = 0.0
    sim_s: float = 0.0
    figures: list[Path] = field(default_factory=list)
    companion_exit: int | None = None
    sitl_exit: int | None = None


def flight_records(records: Sequence[dict]) -> list[dict]:
    """The cycles up to the first landing (or failsafe) after take-off: the analysed flight."""
    out, flying = [], False
    for r in records:
        mode = r.get("mode")
        if mode in ("takeoff", "hold"):
            flying = True
        elif flying and mode not in ("takeoff", "hold"):
            break
        out.append(r)
    return out


def shift_to_flight_time(records: Sequence[dict]) -> list[dict]:
    """Records re-timed so that the take-off happens at TAKEOFF_AT (as in ``sitl paper``)."""
    t_takeoff = next((r["t"] for r in records if r.get("mode") == "takeoff"), None)
    if t_takeoff is None:
        raise ValueError("the flight never took off")
    offset = t_takeoff - TAKEOFF_AT
    return [{**r, "t": r["t"] - offset} for r in records]


def analyse_state_log(path: str | Path, label: str = "companion") -> tuple[FlightSeries, dict]:
    """The paper's before/after summary of one ``companion run`` state log."""
    log = read_state_log(path)
    records = shift_to_flight_time(flight_records(log.records))
    series = FlightSeries.from_records(records, label=label)
    return series, before_after(series)


@dataclass(frozen=True)
class Autopilot:
    """Which link the experiment flies: ``backend`` "mavlink" (PX4 1.13's MAVLink) or
    "px4-dds" (PX4 ``px4_version``'s uXRCE-DDS topics on DDS domain ``domain_id``)."""

    backend: str = "mavlink"
    px4_version: str = "1.16"
    domain_id: int = 0

    @property
    def label(self) -> str:
        return "MAVLink" if self.backend == "mavlink" else f"PX4 {self.px4_version} DDS"


MAVLINK = Autopilot()


def service_toml(ports: dict[str, int], log_dir: Path, *, lockstep: bool, duration: float,
                 t_on: float, vehicle: str = "paper",
                 autopilot: Autopilot = MAVLINK) -> str:  # fmt: skip
    """The ``companion run`` configuration of the experiment, with the SITL vehicle's own crude
    estimate (for ``paper``: the paper's airframe and numbers, the paper's motor numbering), the
    paper's gains (:data:`~companion.core.config.PAPER_LAM`, eq. 6's constant Lambda), the
    torque-bias estimate off and the autopilot backend ``autopilot``."""
    e = load_vehicle(vehicle).estimate
    positions = ", ".join(f"[{x!r}, {y!r}]" for x, y in e.positions)
    spins = ", ".join(f'"{s}"' for s in e.spins)
    dds = ""
    if autopilot.backend == "px4-dds":
        dds = f"""
[autopilot]
backend = "px4-dds"
px4_version = "{autopilot.px4_version}"
domain_id = {autopilot.domain_id}
"""
    return f"""# written by `companion experiment`
[estimate]
positions = [{positions}]
spins = [{spins}]
mass = {e.mass!r}
gamma = {e.gamma!r}
k = {e.k!r}
b = {e.b!r}
omega_max = {e.omega_max!r}

[control.gains]
lam = [{", ".join(repr(x) for x in PAPER_LAM)}]
lam_scale = "nominal"

[control.robustness]
torque_bias = false

[link]
url = "udpin:127.0.0.1:{ports["offboard_target"]}"
clock = "{"lockstep" if lockstep else "realtime"}"
{dds}
[mocap]
listen = "127.0.0.1:{ports["mocap"]}"

[sequence]
auto_arm = true
auto_takeoff = true
run_state = "{log_dir.parent / "run-state.json"}"
adapt_after = {t_on - TAKEOFF_AT}
land_after = {duration - TAKEOFF_AT}
exit_when_landed = true

[logging]
directory = "{log_dir}"
"""


def sitl_args(ports: dict[str, int], *, lockstep: bool, vehicle: str, seed: int,
              autopilot: Autopilot = MAVLINK) -> list[str]:  # fmt: skip
    if autopilot.backend == "px4-dds":
        link = ["--interface", "px4-dds", "--px4-version", autopilot.px4_version,
                "--dds-domain-id", str(autopilot.domain_id)]  # fmt: skip
    else:
        link = ["--offboard-bind", f"127.0.0.1:{ports['offboard_bind']}",
                "--offboard-target", f"127.0.0.1:{ports['offboard_target']}"]  # fmt: skip
    return [
        "-m", "sitl", "serve",
        "--clock", "lockstep" if lockstep else "realtime",
        "--vehicle", vehicle,
        "--seed", str(seed),
        *link,
        "--no-gcs",
        "--mocap-target", f"127.0.0.1:{ports['mocap']}",
        "--exit-after-landed",
        "--quiet",
    ]  # fmt: skip


def fly_experiment(
    out_dir: str | Path,
    *,
    autopilot: Autopilot = MAVLINK,
    realtime: bool = False,
    duration: float = 75.0,
    t_on: float = 23.0,
    vehicle: str = "paper",
    seed: int = 1,
    timeout: float | None = None,
) -> ExperimentResult:
    """Run ``sitl serve`` + ``companion run`` until the companion exits after landing."""
    out = Path(out_dir).resolve()
    log_dir = out / "logs"
    log_dir.mkdir(parents=True, exist_ok=True)
    names = ("offboard_bind", "offboard_target", "mocap")
    ports = dict(zip(names, free_udp_ports(len(names)), strict=True))
    lockstep = not realtime
    # every flight starts a new simulated vehicle on the ground: what an earlier companion of
    # this directory left in its run state (say, a flight stopped by a timeout) does not apply
    (out / "run-state.json").unlink(missing_ok=True)
    cfg_path = out / "companion.toml"
    cfg_path.write_text(
        service_toml(
            ports,
            log_dir,
            lockstep=lockstep,
            duration=duration,
            t_on=t_on,
            vehicle=vehicle,
            autopilot=autopilot,
        )  # fmt: skip
    )
    timeout = timeout or (duration + 60.0 if realtime else max(120.0, duration * 2))
    t0 = time.monotonic()
    companion = Proc(["-m", "companion", "run", "--config", str(cfg_path)], out / "companion.out")
    if autopilot.backend == "mavlink":
        # the SITL free-runs until the first actuator message and greets at 1 Hz: started before
        # the companion listens, the flight would begin a second later on a slow start-up
        wait_for(lambda: udp_port_bound(ports["offboard_target"]) is not False
                 or companion.popen.poll() is not None, 30.0)  # fmt: skip
    args = sitl_args(ports, lockstep=lockstep, vehicle=vehicle, seed=seed, autopilot=autopilot)
    sitl = Proc(args, out / "sitl.out")
    result = ExperimentResult(exit_code=1)
    try:
        try:
            result.companion_exit = companion.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            print(f"companion experiment: no landing within {timeout:.0f} s", file=sys.stderr)
        result.wall_s = time.monotonic() - t0
        if result.companion_exit is not None:
            # the SITL ends itself after the landing too (--exit-after-landed): a SIGTERM while
            # it is already exiting would land in the interpreter's shutdown (exit -15)
            with contextlib.suppress(subprocess.TimeoutExpired):
                sitl.wait(timeout=SITL_EXIT_GRACE)
    finally:
        result.companion_exit = companion.stop()
        result.sitl_exit = sitl.stop()
    latest = log_dir / "latest.state.jsonl"
    if latest.exists():
        result.state_log = latest.resolve()
        result.tlog = (log_dir / "latest.tlog").resolve()
        records = read_state_log(latest).records
        if records:
            result.sim_s = records[-1]["t"] - records[0]["t"]
    result.exit_code = 0 if result.companion_exit == 0 and result.state_log else 1
    return result


def run_paper_experiment(
    *,
    autopilot: Autopilot = MAVLINK,
    json_path: str | Path | None = None,
    realtime: bool = False,
    duration: float = 75.0,
    t_on: float = 23.0,
    vehicle: str = "paper",
    seeds: Sequence[int] = (1, 2, 3),
    out_dir: str | Path = "experiment-results",
    figures: bool = True,
    compare: bool = False,
) -> list[ExperimentResult]:
    """``companion experiment``: fly each seed over ``autopilot``'s link, then print the table
    and write the figures and ``summary.json`` (and ``json_path`` if given), the same shape as
    ``sitl paper --json``: ``{"flights": [{"seed", "before", "after", ..., "crashed"}]}``, where
    ``crashed`` is a flight that did not end landed."""
    clock = "realtime" if realtime else "lockstep"
    print(
        f"The paper's hover experiment over {autopilot.label}: sitl serve --clock {clock} + "
        "companion run,"
        f" vehicle '{vehicle}', {duration:.0f} s, adaptation on at {t_on:.0f} s,"
        f" seeds {list(seeds)}"
    )
    out = Path(out_dir)
    results, rows, flights, summaries = [], [], [], []
    for seed in seeds:
        result = fly_experiment(
            out / f"seed{seed}", autopilot=autopilot, realtime=realtime, duration=duration,
            t_on=t_on, vehicle=vehicle, seed=seed,
        )  # fmt: skip
        results.append(result)
        print(
            f"seed {seed}: flown in {result.wall_s:.1f} s of wall time for {result.sim_s:.1f} s "
            f"of flight ({result.sim_s / max(result.wall_s, 1e-9):.1f}x real time); companion "
            f"exit {result.companion_exit}, sitl exit {result.sitl_exit}; "
            f"state log {result.state_log}, tlog {result.tlog}"
        )
        if result.state_log is None:
            print(f"companion experiment: seed {seed}: no state log was written", file=sys.stderr)
            result.exit_code = 1
            continue
        series, summary = analyse_state_log(result.state_log, label=f"seed {seed}")
        result.summary = summary
        landed = read_state_log(result.state_log).records[-1].get("mode") == "landed"
        summaries.append({"seed": seed, **summary, "crashed": not landed})
        rows.append((f"seed {seed}", summary))
        flights.append(series)
        if compare:
            from lab.paper import run_flight

            ref = run_flight(seed, duration=duration, t_on=t_on)
            rows.append((f"in-proc {seed}", ref.summary))
    if rows:
        print(format_table(rows))
    out.mkdir(parents=True, exist_ok=True)
    if figures and flights:
        paths = write_figures(flights, out)
        print("figures: " + ", ".join(str(p) for p in paths))
    text = json.dumps({"flights": summaries}, indent=2)
    (out / "summary.json").write_text(text)
    print(f"summary: {out / 'summary.json'}")
    if json_path is not None:
        Path(json_path).write_text(text)
        print(f"summary: {json_path}")
    return results
