"""``sitl`` command line: ``sitl paper`` (in-process experiment); more subcommands register here."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from companion.errors import ConfigError


def _paper(args: argparse.Namespace) -> int:
    from sitl.paper import run_experiment

    flights = run_experiment(
        args.seeds,
        vehicle=args.vehicle,
        duration=args.duration,
        t_on=args.t_on,
        out_dir=None if args.no_figures else args.out,
        json_path=args.json,
    )
    return 1 if any(f.result.crashed for f in flights) else 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="sitl", description="Multirotor SITL and simulations.")
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("paper", help="the paper's hover experiment, in-process (no network)")
    p.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3])
    p.add_argument("--vehicle", default="paper", help="preset name or TOML file (default: paper)")
    p.add_argument("--duration", type=float, default=75.0)
    p.add_argument("--t-on", type=float, default=23.0, help="adaptation switched on at (s)")
    p.add_argument("--out", default="paper-results", help="directory for the PNG figures")
    p.add_argument("--no-figures", action="store_true")
    p.add_argument("--json", help="write the summary as JSON to this file")
    p.set_defaults(func=_paper)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except ConfigError as exc:
        print(f"sitl: configuration error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
