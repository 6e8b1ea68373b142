"""``companion`` command line."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from companion.errors import ConfigError


def _bench(args: argparse.Namespace) -> int:
    from companion.bench import run_bench

    run_bench(args.json, quick=args.quick)
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="companion", description="Adaptive flight companion.")
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("bench", help="print measured performance figures")
    p.add_argument("--json", help="also write the figures as JSON")
    p.add_argument("--quick", action="store_true", help="fewer samples")
    p.set_defaults(func=_bench)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except ConfigError as exc:
        print(f"companion: configuration error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
