"""The hostile suite: ``sitl serve`` + ``companion run`` hovering in realtime under attack.

A lab tool (nothing of the vehicle's runtime imports it): :mod:`lab.hostile.stack` starts and
measures a stack, :mod:`lab.hostile.attacks` holds the attacks, :mod:`lab.hostile.scenarios`
the scenarios and their targets; :func:`main` is ``sitl hostile`` (docs/safety.md).
"""

from __future__ import annotations

import json
import math
import shutil
import sys
import tempfile
from collections.abc import Sequence
from dataclasses import asdict
from pathlib import Path

from lab.hostile.scenarios import (
    BY_NAME,
    LONG_FLOOD_RATES,
    SCENARIOS,
    Durations,
    Result,
    run_scenarios,
)

SHORT = Durations(attack=6.0, recovery=2.0)
LONG = Durations(attack=30.0, recovery=3.0)
LONG_SEEDS = (1, 2, 3, 4, 5)


def _counts_text(r: Result) -> str:
    f = r.figures
    c = dict(f.counts) if f else {}
    rejected = c.pop("companion_rejected", {})
    keep = []
    for k in ("stalls", "stall_ms_max", "bursts", "future_frames", "random_time_frames",
              "shifted_frames",
              "junk_sent", "rate", "sent", "sent_back", "sent_back_mavlink", "spoofed_sent",
              "bad_frames_sent", "unsigned_sent", "noise_kB_per_s", "delivered", "accepted",
              "intruder_exit", "landed", "took_off_again", "took_over_in_air",
              "restarted_alive", "companion_cpu_percent"):  # fmt: skip
        if k in c:
            keep.append(f"{k}={c[k]}")
    if rejected:
        keep.append(f"rejected={sum(rejected.values())}")
    return " ".join(keep)


def format_table(results: Sequence[Result]) -> str:
    head = (f"{'scenario':<31} {'seed':>4} {'late %':>7} {'late/periods':>12} {'max ms':>7} "
            f"{'worst cm':>8} {'tilt':>5} {'crash':>5} {'ended':>5}  verdict / counts")  # fmt: skip
    lines = [head, "-" * len(head)]
    for r in results:
        f = r.figures
        if f is None and r.failures:
            lines.append(f"{r.scenario:<31} {r.seed:>4} {'':>60}FAIL: {'; '.join(r.failures)}")
            continue
        if f is None:
            why = r.not_run.splitlines()[0][:90] if r.not_run else ""
            lines.append(f"{r.scenario:<31} {r.seed:>4} {'':>7} {'':>12} {'':>7} {'':>8} "
                         f"{'':>5} {'':>5} {'':>5}  NOT RUN: {why}")  # fmt: skip
            continue

        def num(x: float, fmt: str) -> str:
            return "-" if x is None or (isinstance(x, float) and math.isnan(x)) else fmt % x

        verdict = "ok" if r.ok else "FAIL: " + "; ".join(r.failures)
        lines.append(
            f"{r.scenario:<31} {r.seed:>4} {num(f.late_percent, '%.1f'):>7} "
            f"{f'{f.late_periods}/{f.periods}':>12} {num(f.max_period_ms, '%.0f'):>7} "
            f"{num(100 * f.worst_error_m, '%.1f'):>8} {num(f.max_tilt_deg, '%.0f'):>5} "
            f"{'YES' if f.crashed else 'no':>5} {'YES' if f.flight_ended else 'no':>5}  "
            f"{verdict} | {_counts_text(r)}"
        )
    return "\n".join(lines)


def results_json(results: Sequence[Result]) -> list[dict]:
    out = []
    for r in results:
        d = {"scenario": r.scenario, "seed": r.seed, "ok": r.ok, "failures": r.failures,
             "not_run": r.not_run, "extra": r.extra}  # fmt: skip
        if r.figures is not None:
            d["figures"] = {**asdict(r.figures), "late_percent": r.figures.late_percent}
        out.append(d)
    return out


def main(args) -> int:
    """``sitl hostile``: run the scenarios, print the table; exit 1 if any failed."""
    names = args.scenarios or [s.name for s in SCENARIOS]
    unknown = [n for n in names if n not in BY_NAME]
    if unknown:
        print(f"sitl hostile: unknown scenario(s) {unknown}; known: {list(BY_NAME)}",
              file=sys.stderr)  # fmt: skip
        return 2
    durations = LONG if args.long else SHORT
    if args.attack is not None:
        durations = Durations(args.attack, durations.recovery, durations.settle)
    seeds = args.seeds or (LONG_SEEDS if args.long else (1,))
    rates = LONG_FLOOD_RATES if args.long else (args.flood_rate,)
    keep = args.out is not None
    work = Path(args.out) if keep else Path(tempfile.mkdtemp(prefix="hostile-"))
    print(f"hostile suite: {len(names)} scenario(s), seeds {list(seeds)}, attack "
          f"{durations.attack:.0f} s + recovery {durations.recovery:.0f} s, "
          f"{'shared stacks' if args.shared else 'one stack per scenario'}, work dir {work}",
          flush=True)  # fmt: skip
    try:
        results = run_scenarios(
            names, work, seeds, durations, shared=args.shared, flood_rates=rates,
            fanout_ports=2000 if args.long else 500,
            realtime_priority=args.realtime_priority,
            log=lambda s: print(s, file=sys.stderr, flush=True),
        )  # fmt: skip
    finally:
        if not keep:
            shutil.rmtree(work, ignore_errors=True)
    print(format_table(results))
    failed = [r for r in results if not r.ok]
    print(f"{len(results) - len(failed)} of {len(results)} scenario runs met their targets")
    if args.json:
        Path(args.json).write_text(json.dumps(results_json(results), indent=1, default=str))
    return 1 if failed else 0
