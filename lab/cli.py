"""The lab's commands on the product's command lines (entry points, ``pyproject.toml``):
``companion experiment | bench`` and ``sitl paper | campaign | hostile | scaling | liftoff``."""

from __future__ import annotations

import argparse
import math
from collections.abc import Sequence
from pathlib import Path

from companion.autopilot.interface import DDS_DEFAULT, DDS_RELEASES, MAVLINK_MAX_PX4, dds_release
from companion.core.errors import ConfigError


def _bench(args: argparse.Namespace) -> int:
    from lab.bench import run_bench

    run_bench(args.json, quick=args.quick)
    return 0


def check_schedule(duration: float, t_on: float, out: str | None) -> None:
    """Refuse, before anything flies, a flight that cannot give the paper's before/after
    report: ``duration`` finite in (0, 3600] s, ``t_on`` (adaptation on) finite in [0,
    ``duration``), ``out`` a directory or a path that can become one. ConfigError naming the
    flag."""
    if not (math.isfinite(duration) and 0.0 < duration <= 3600.0):
        raise ConfigError("--duration", f"must be in (0, 3600] s, got {duration}")
    if not (math.isfinite(t_on) and 0.0 <= t_on < duration):
        raise ConfigError("--t-on", f"must be in [0, --duration = {duration:g}) s, got {t_on}")
    if out is not None:
        p = Path(out)
        parent = next((q for q in (p, *p.parents) if q.exists()), Path("."))
        if not parent.is_dir():
            raise ConfigError("--out", f"{parent} is not a directory")


def _experiment(args: argparse.Namespace) -> int:
    from companion.autopilot.dds.cyclone_config import check_domain_id
    from lab.experiment import Autopilot, run_paper_experiment

    check_schedule(args.duration, args.t_on, args.out)
    if args.autopilot == "px4-dds":
        check_domain_id(args.dds_domain_id)
        version = dds_release(args.px4_version, "--px4-version")
    elif args.px4_version not in (None, "1.13"):
        raise ConfigError("--px4-version", f"MAVLink speaks PX4 1.13, not {args.px4_version}")
    else:
        version = "1.13"
    results = run_paper_experiment(
        autopilot=Autopilot(args.autopilot, version, args.dds_domain_id),
        json_path=args.json,
        realtime=args.realtime,
        duration=args.duration,
        t_on=args.t_on,
        vehicle=args.vehicle,
        seeds=args.seeds,
        out_dir=args.out,
        figures=not args.no_figures,
        compare=args.compare,
    )
    return max(r.exit_code for r in results)


def add_experiment(sub) -> None:
    p = sub.add_parser(
        "experiment",
        help="fly the paper's experiment: sitl serve + companion run over MAVLink or DDS, then "
        "report",
    )
    p.add_argument("--autopilot", choices=("mavlink", "px4-dds"), default="mavlink",
                   help="mavlink: PX4 1.13's MAVLink; px4-dds: PX4 1.15+'s uXRCE-DDS "
                   "topics (sitl serve --interface px4-dds)")  # fmt: skip
    p.add_argument("--px4-version", choices=(MAVLINK_MAX_PX4, *DDS_RELEASES),
                   help=f"{MAVLINK_MAX_PX4} (mavlink), {DDS_DEFAULT} (px4-dds)")  # fmt: skip
    p.add_argument("--dds-domain-id", type=int, default=0, help="px4-dds: DDS domain (0..232)")
    p.add_argument("--json", help="also write the summary there (the shape of sitl paper --json)")
    p.add_argument("--realtime", action="store_true", help="wall-clock speed (default lockstep)")
    p.add_argument("--duration", type=float, default=75.0, help="flight length (s)")
    p.add_argument("--t-on", type=float, default=23.0, help="adaptation switched on at (s)")
    p.add_argument("--vehicle", default="paper")
    p.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3],
                   help="one flight per SITL noise seed (the paper flew 3)")  # fmt: skip
    p.add_argument("--out", default="experiment-results", help="logs, figures and summary")
    p.add_argument("--no-figures", action="store_true")
    p.add_argument("--compare", action="store_true",
                   help="also fly the in-process `sitl paper` flight and print both")  # fmt: skip
    p.set_defaults(func=_experiment)


def add_bench(sub) -> None:
    p = sub.add_parser("bench", help="print measured performance figures")
    p.add_argument("--json", help="also write the figures as JSON")
    p.add_argument("--quick", action="store_true", help="fewer samples")
    p.set_defaults(func=_bench)


def _paper(args: argparse.Namespace) -> int:
    from lab.paper import run_experiment

    check_schedule(args.duration, args.t_on, None if args.no_figures else args.out)
    flights = run_experiment(
        args.seeds,
        vehicle=args.vehicle,
        duration=args.duration,
        t_on=args.t_on,
        out_dir=None if args.no_figures else args.out,
        json_path=args.json,
    )
    return 1 if any(f.result.crashed for f in flights) else 0


def add_paper(sub) -> None:
    p = sub.add_parser("paper", help="the paper's hover experiment, in-process (no network)")
    p.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3])
    p.add_argument("--vehicle", default="paper", help="preset name or TOML file (default: paper)")
    p.add_argument("--duration", type=float, default=75.0)
    p.add_argument("--t-on", type=float, default=23.0, help="adaptation switched on at (s)")
    p.add_argument("--out", default="paper-results", help="directory for the PNG figures")
    p.add_argument("--no-figures", action="store_true")
    p.add_argument("--json", help="write the summary as JSON to this file")
    p.set_defaults(func=_paper)


def _field_overrides(items: Sequence[str] | None, cls, flag: str, exclude=()) -> dict | None:
    """``KEY=VALUE`` pairs as fields of the dataclass ``cls``, each parsed as its default's kind:
    true/false, a number, comma-separated numbers (a tuple), or a named choice."""
    if not items:
        return None
    from dataclasses import fields
    from enum import Enum

    default = cls()
    names = [f.name for f in fields(cls) if f.name not in exclude]
    out: dict = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or key not in names:
            raise ConfigError(flag, f"expected KEY=VALUE with KEY one of {', '.join(names)}; "
                              f"got {item!r}")  # fmt: skip
        kind = getattr(default, key)
        try:
            if isinstance(kind, bool):
                if value not in ("true", "false"):
                    raise ValueError("must be true or false")
                out[key] = value == "true"
            elif isinstance(kind, Enum):
                out[key] = type(kind)(value)
            elif isinstance(kind, tuple):
                out[key] = tuple(float(x) for x in value.split(","))
            else:
                out[key] = float(value)
        except ValueError as exc:
            what = {bool: "must be true or false", tuple: "must be comma-separated numbers"}
            text = next((w for k, w in what.items() if isinstance(kind, k)), "must be a number")
            if isinstance(kind, Enum):
                text = f"must be one of {', '.join(m.value for m in type(kind))}"
            raise ConfigError(f"{flag} {key}", f"{text}, got {value!r}") from exc
    return out


def _tracking_overrides(items: Sequence[str] | None) -> dict | None:
    """``--tracking KEY=VALUE`` pairs as TrackingConfig fields (true/false, numbers)."""
    from companion.core.lateral import TrackingConfig

    return _field_overrides(items, TrackingConfig, "--tracking", exclude=("enabled",))


def _robustness_overrides(items: Sequence[str] | None) -> dict | None:
    """``--robustness KEY=VALUE`` pairs as fields of the adaptive law's Robustness."""
    from companion.core.adaptive import Robustness

    return _field_overrides(items, Robustness, "--robustness")


def _campaign(args: argparse.Namespace) -> int:
    from lab.campaign import run_campaign

    res = run_campaign(
        tracking=_tracking_overrides(args.tracking),
        robustness=_robustness_overrides(args.robustness),
        controllers=args.controllers,
        lam=args.lam,
        quick=args.quick,
        out_dir=args.out,
        json_path=args.json,
        workers=args.workers,
        scenarios=args.scenarios,
        random_count=args.random_count,
        plots=not args.no_plots,
    )
    return 0 if res.rows else 1


def add_campaign(sub) -> None:
    p = sub.add_parser("campaign", help="adaptive vs nominal, oracle and PX4-style PID, in-process")
    p.add_argument("--quick", action="store_true", help="a small version of every scenario")
    p.add_argument("--out", default="campaign-results", help="directory for table, CSV, plots")
    p.add_argument("--json", help="write the results as JSON to this file")
    p.add_argument("--workers", type=int, default=None, help="processes (default: up to 2)")
    p.add_argument("--scenarios", nargs="+", help="only these scenarios (default: all)")
    p.add_argument("--random-count", type=int, help="vehicles per random-hover scenario")
    p.add_argument("--no-plots", action="store_true")
    p.add_argument("--lam", type=float, nargs=4, metavar=("Z", "ROLL", "PITCH", "YAW"),
                   help="the adaptive law's lam per unit hover command in every flight "
                   "(default: [control.gains] lam's defaults)")  # fmt: skip
    p.add_argument(
        "--controllers",
        nargs="+",
        metavar="NAME",
        help="only these controllers (adaptive, pid, ..., adaptive+tracking, ...)",
    )
    p.add_argument(
        "--tracking",
        nargs="+",
        metavar="KEY=VALUE",
        help="override the tracking loop's configuration in every flight that flies it "
        "(ablations: observer=false, drag_estimate=false, integral_gain=0.1, ...)",
    )
    p.add_argument(
        "--robustness",
        nargs="+",
        metavar="KEY=VALUE",
        help="override the adaptive law's [control.robustness] in every flight "
        "(torque_bias=true, bias_gain=0,10,10,2, gain_schedule=false, ...)",
    )
    p.set_defaults(func=_campaign)


def _scaling(args: argparse.Namespace) -> int:
    from companion.core.adaptive import LamScale
    from lab.scaling import run_scaling

    flights = run_scaling(
        tuple(args.ratios), tuple(args.seeds), normalised=not args.unnormalised,
        k_errors=tuple(args.k_errors),
        lam_scale=None if args.lam_scale is None else LamScale(args.lam_scale),
    )  # fmt: skip
    return 1 if any(f.crashed for f in flights) else 0


def add_scaling(sub) -> None:
    p = sub.add_parser(
        "scaling",
        help="adaptation convergence time on vehicles of thrust-to-weight 1.5 to 10 and estimates "
        "of their k too strong or too weak, in-process",
    )
    p.add_argument("--ratios", type=float, nargs="+", default=[1.5, 2.5, 4.0, 6.0, 10.0])
    p.add_argument("--k-errors", type=float, nargs="+", default=[0.88], metavar="K",
                   help="true k / the estimate's k (default 0.88)")  # fmt: skip
    p.add_argument("--lam-scale", choices=["estimate", "nominal"],
                   help="whose hover command lam is per unit of (default: the gains')")  # fmt: skip
    p.add_argument("--seeds", type=int, nargs="+", default=[1, 2])
    p.add_argument("--unnormalised", action="store_true",
                   help="eq. (6)'s constant Lambda (4, 20, 20, 2), for comparison")  # fmt: skip
    p.set_defaults(func=_scaling)


def _liftoff(args: argparse.Namespace) -> int:
    from lab.liftoff import run_liftoff

    return 0 if run_liftoff(args.random) else 1


def add_liftoff(sub) -> None:
    p = sub.add_parser(
        "liftoff",
        help="the lift-off check against faulty layouts and the campaign's random vehicles",
    )
    p.add_argument("--random", type=int, default=100, metavar="N",
                   help="random vehicles per rotor count (default 100)")  # fmt: skip
    p.set_defaults(func=_liftoff)


def _hostile(args: argparse.Namespace) -> int:
    from lab.hostile import main

    return main(args)


def add_hostile(sub) -> None:
    p = sub.add_parser(
        "hostile",
        help="attacks and faults against a hovering sitl serve + companion run (realtime), "
        "with measured figures (docs/safety.md)",
    )
    p.add_argument("--scenarios", nargs="+", help="only these scenarios (default: all)")
    p.add_argument("--seeds", type=int, nargs="+", help="default 1; with --long 1-5")
    p.add_argument(
        "--long",
        action="store_true",
        help="30 s attacks, seeds 1-5, floods at 1000 and 3000/s, 2000 fan-out ports",
    )
    p.add_argument("--attack", type=float, help="attack duration, s (default 6; --long 30)")
    p.add_argument("--flood-rate", type=float, default=3000.0, help="junk datagrams/s")
    p.add_argument(
        "--realtime-priority",
        type=int,
        default=50,
        help="the companion's scheduling.realtime_priority (default 50, as deployed; 0: none)",
    )
    p.add_argument(
        "--shared",
        action="store_true",
        help="one stack per kind (udp, signed, serial) instead of one per scenario",
    )
    p.add_argument("--out", help="keep every stack's logs under this directory")
    p.add_argument("--json", help="also write the results as JSON to this file")
    p.set_defaults(func=_hostile)
