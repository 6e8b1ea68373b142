"""``ground report``: the paper's before/after table and Figs. 6-8 from a recording or a log.

Both inputs become the same cycle records (:func:`companion.ground.recording.load_flights`),
and the analysis is :mod:`companion.ground.paper_report`'s, so the two paths give the same report.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from companion.ground.paper_report import (
    WINDOW_S,
    FlightSeries,
    before_after,
    format_table,
    write_figures,
)
from companion.ground.recording import read_flights


@dataclass
class Report:
    """The table, the before/after metrics and figures, and what reading the file left out:
    ``bad_lines`` lines (MCAP: messages) skipped, ``dropped`` records of the wrong shape,
    ``truncated`` why the file ends early, ``header_lost`` whether line 1 was unreadable."""

    table: str
    summaries: dict[str, dict]
    series: dict[str, FlightSeries]
    figures: list[Path]
    bad_lines: int = 0
    dropped: int = 0
    truncated: str = ""
    header_lost: bool = False
    skipped: dict[str, str] = field(default_factory=dict)  # vehicle (run) -> why not reported


def build_report(
    path: str | Path,
    out_dir: str | Path | None = None,
    *,
    vehicles: list[str] | None = None,
    window: float = WINDOW_S,
    prefix: str = "",
) -> Report:
    """Table (always) and PNG figures (when ``out_dir`` is given) for every vehicle in ``path``
    (for a vehicle that restarted while recorded, every run: ``<vid>``, ``<vid>#2``, ...).
    A vehicle or run that cannot be reported (no flying cycles, adaptation never on) is left
    out and named in ``skipped``; ValueError if none can be reported."""
    read = read_flights(path)
    flights = read.records
    if vehicles:
        missing = [v for v in vehicles if v not in flights]
        if missing:
            raise ValueError(f"{path}: no records of {missing}; found {sorted(flights)}")
        flights = {v: flights[v] for v in vehicles}
    if not flights:
        raise ValueError(f"{path}: no cycle records")
    series: dict[str, FlightSeries] = {}
    summaries: dict[str, dict] = {}
    skipped: dict[str, str] = {}
    for vid, recs in flights.items():
        try:
            s = FlightSeries.from_records(recs, label=vid)
            summaries[vid] = before_after(s, window)
        except ValueError as exc:
            skipped[vid] = str(exc)
            continue
        series[vid] = s
    if not series:
        raise ValueError("; ".join(skipped.values()))
    table = format_table(list(summaries.items()))
    figures = write_figures(list(series.values()), out_dir, prefix) if out_dir is not None else []
    dropped = sum(s.dropped for s in series.values())
    return Report(table, summaries, series, figures, read.bad_lines, dropped, read.truncated,
                  read.header_lost, skipped)  # fmt: skip
