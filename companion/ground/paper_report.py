"""The paper's before/after analysis (Sec. IV-B, Figs. 6-8) from a flight's cycle records.

The same records come from the in-process simulation, the companion's state log and a Zenoh
recording, so every path produces the same table and figures.

Windows: "before" is the 20 s before adaptation is switched on, "after" the last 20 s of the
flight.  Metrics per window: mean |z_tilde| (m), RMS of phi_tilde, theta_tilde, psi_tilde (rad),
and mean V' = 1/2 s^T s (paper Fig. 8).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from companion.logs.state_log import field_problem, is_time

WINDOW_S = 20.0
METRIC_KEYS = ("z_abs_mean_m", "phi_rms_rad", "theta_rms_rad", "psi_rms_rad", "v_mean")


@dataclass
class FlightSeries:
    """Arrays of one flight, time-aligned, ready for metrics and plots."""

    label: str
    t: np.ndarray
    beta: np.ndarray  # (n, 4)
    beta_d: np.ndarray  # (n, 4)
    e: np.ndarray  # (n, 4)
    v_prime: np.ndarray
    adapting: np.ndarray
    t_on: float | None  # first cycle with adaptation active
    dropped: int = 0  # records left out: fields of the wrong shape

    @classmethod
    def from_records(cls, records: Sequence[dict], label: str = "flight") -> FlightSeries:
        """The flying cycles (streamed, not idle or landed) of ``records``; a record whose
        fields have the wrong shape (:func:`~companion.logs.state_log.field_problem`, or no
        time) is left out and counted in ``dropped``.  ValueError if no flying cycle is left."""
        usable = [r for r in records if is_time(r.get("t")) and field_problem(r) is None]
        recs = [
            r for r in usable if r.get("stream", True) and r.get("mode") not in ("idle", "landed")
        ]
        if not recs:
            raise ValueError(f"{label}: no flying cycles in the records")

        def col(key: str, width: int | None = None) -> np.ndarray:
            vals = [r.get(key) for r in recs]
            if width:
                vals = [
                    [math.nan if x is None else x for x in (v or [math.nan] * width)] for v in vals
                ]
            else:
                vals = [math.nan if v is None else v for v in vals]
            return np.asarray(vals, dtype=float)

        adapting = np.asarray([bool(r.get("adapting")) for r in recs])
        t = col("t")
        on = np.flatnonzero(adapting)
        return cls(
            label=label,
            t=t,
            beta=col("beta", 4),
            beta_d=col("beta_d", 4),
            e=col("e", 4),
            v_prime=col("v_prime"),
            adapting=adapting,
            t_on=float(t[on[0]]) if on.size else None,
            dropped=len(records) - len(usable),
        )


def window_metrics(series: FlightSeries, t0: float, t1: float) -> dict[str, float]:
    """The paper's metrics over t0 <= t < t1."""
    sel = (series.t >= t0) & (series.t < t1)
    if not np.any(sel):
        raise ValueError(f"{series.label}: no samples in window [{t0:.1f}, {t1:.1f}) s")
    e = series.e[sel]
    return {
        "z_abs_mean_m": float(np.mean(np.abs(e[:, 0]))),
        "phi_rms_rad": float(np.sqrt(np.mean(e[:, 1] ** 2))),
        "theta_rms_rad": float(np.sqrt(np.mean(e[:, 2] ** 2))),
        "psi_rms_rad": float(np.sqrt(np.mean(e[:, 3] ** 2))),
        "v_mean": float(np.mean(series.v_prime[sel])),
        "t0": float(t0),
        "t1": float(t1),
    }


def before_after(series: FlightSeries, window: float = WINDOW_S, t_on: float | None = None) -> dict:
    """{"before": metrics of the window before activation, "after": of the last window}."""
    t_on = series.t_on if t_on is None else t_on
    if t_on is None:
        raise ValueError(f"{series.label}: adaptation was never switched on")
    t_end = float(series.t[-1]) + 1e-9
    return {
        "t_on": t_on,
        "before": window_metrics(series, max(t_on - window, float(series.t[0])), t_on),
        "after": window_metrics(series, t_end - window, t_end),
    }


def format_table(rows: Sequence[tuple[str, dict]]) -> str:
    """The before/after table (degrees and centimetres for humans)."""
    head = (
        f"{'flight':<10} {'window':<7} {'mean|z~| cm':>11} {'rms phi~ deg':>12} "
        f"{'rms theta~ deg':>14} {'rms psi~ deg':>12} {'mean V_prime':>12}"
    )
    lines = [head, "-" * len(head)]
    for label, res in rows:
        for name in ("before", "after"):
            m = res[name]
            lines.append(
                f"{label:<10} {name:<7} {100 * m['z_abs_mean_m']:>11.2f} "
                f"{math.degrees(m['phi_rms_rad']):>12.3f} "
                f"{math.degrees(m['theta_rms_rad']):>14.3f} "
                f"{math.degrees(m['psi_rms_rad']):>12.3f} {m['v_mean']:>12.5f}"
            )
        ratio = res["before"]["v_mean"] / max(res["after"]["v_mean"], 1e-12)
        lines.append(f"{label:<10} {'V_prime before/after':<30} {ratio:>8.1f}x")
    return "\n".join(lines)


def write_figures(
    flights: Sequence[FlightSeries], out_dir: str | Path, prefix: str = ""
) -> list[Path]:
    """PNG equivalents of the paper's Figs. 6 (z, phi, theta vs set-points), 7 (errors), 8 (V')."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    colors = ["tab:blue", "tab:red", "tab:green", "tab:orange", "tab:purple", "tab:brown"]
    paths = []

    def mark_on(ax) -> None:
        for f in flights:
            if f.t_on is not None:
                ax.axvline(f.t_on, color="k", lw=1.2)

    fig, axes = plt.subplots(3, 1, figsize=(9, 8), sharex=True)
    for j, f in enumerate(flights):
        col = colors[j % len(colors)]
        axes[0].plot(f.t, f.beta[:, 0], color=col, lw=1, label=f.label)
        for k, ax in ((1, axes[1]), (2, axes[2])):
            ax.plot(f.t, np.degrees(f.beta[:, k]), color=col, lw=0.8)
            ax.plot(f.t, np.degrees(f.beta_d[:, k]), color=col, lw=0.8, ls="--")
    axes[0].plot(flights[0].t, flights[0].beta_d[:, 0], "m:", lw=1.5, label="z_d")
    axes[0].set_ylabel("z (m)")
    axes[1].set_ylabel("phi (deg)")
    axes[2].set_ylabel("theta (deg)")
    axes[2].set_xlabel("t (s)")
    axes[0].legend(loc="lower right", fontsize=8)
    for ax in axes:
        mark_on(ax)
        ax.grid(alpha=0.3)
    fig.suptitle(
        "Fig. 6: altitude and attitude with set-points (dashed); adaptation on at black line"
    )
    paths.append(_save(fig, out / f"{prefix}fig6_states.png"))

    fig, axes = plt.subplots(4, 1, figsize=(9, 9), sharex=True)
    labels = ("z~ (m)", "phi~ (deg)", "theta~ (deg)", "psi~ (deg)")
    for j, f in enumerate(flights):
        col = colors[j % len(colors)]
        axes[0].plot(f.t, f.e[:, 0], color=col, lw=1, label=f.label)
        for k in (1, 2, 3):
            axes[k].plot(f.t, np.degrees(f.e[:, k]), color=col, lw=0.8)
    for ax, lab in zip(axes, labels, strict=True):
        ax.set_ylabel(lab)
        ax.axhline(0.0, color="gray", lw=0.5)
        mark_on(ax)
        ax.grid(alpha=0.3)
    axes[0].legend(loc="lower right", fontsize=8)
    axes[3].set_xlabel("t (s)")
    fig.suptitle("Fig. 7: tracking errors beta~ = beta - beta_d")
    paths.append(_save(fig, out / f"{prefix}fig7_errors.png"))

    fig, ax = plt.subplots(1, 1, figsize=(9, 4))
    for j, f in enumerate(flights):
        ax.semilogy(
            f.t, np.maximum(f.v_prime, 1e-8), color=colors[j % len(colors)], lw=0.8, label=f.label
        )
    mark_on(ax)
    ax.set_xlabel("t (s)")
    ax.set_ylabel("V' = 1/2 s^T s")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8)
    fig.suptitle("Fig. 8: partial Lyapunov function V'")
    paths.append(_save(fig, out / f"{prefix}fig8_lyapunov.png"))
    return paths


def _save(fig, path: Path) -> Path:
    import matplotlib.pyplot as plt

    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
