"""``python -m lab.tilt_budget``: where the tilt that carries a trajectory's drag comes from.

One flight per inner law (adaptive, oracle, pid, indi) behind the paper's lateral PD (Sec. III-C)
on a campaign trajectory scenario (its first flight, the paper vehicle with sensor seed 1, i.e. the
``--quick`` flight, or another with ``--flight``), logging the true attitude, the attitude
set-point, position, velocity and the reference every control cycle. On a figure-8 or a circle
every signal is periodic, so each horizontal axis is taken at its harmonic k w of the
trajectory's frequency w (figure-8: x at w, y at 2 w; circle: both at w), fitted by least
squares over the steady part (the ramps and a second either side left out). At that frequency,
per unit reference velocity v_r (phasors, 1/s; the real part is in phase with the velocity):

* ``drag`` D = -(a - a_tilt) / v: the acceleration a_tilt = g tan(tilt) (the thrust that holds
  altitude) does not explain, i.e. the plant's drag rate;
* ``pd`` = (g beta_d - a_r) / v_r: what the PD's position-error feedback adds to the reference's
  acceleration a_r (the paper's hover form, tilt_d = a / g);
* ``loop`` = (a_tilt - g beta_d) / v_r: what the attitude loop adds by not following its
  set-point exactly; a lag tau contributes about (k w)^2 tau.

The vehicle tracks when pd + loop = D; the shortfall of its real part times v_r, divided by
(k w)^2, is that axis's position error.  Two probes (experiments, not features: they patch the
set-point the flight core computes for the length of one flight): ``--setpoint-lag`` low-passes
the adaptive law's attitude set-point (s), ``--drag-feedforward`` adds D v_r to the PD's
acceleration feed-forward for every law (1/s).
"""

from __future__ import annotations

import argparse
import contextlib
import math
from collections.abc import Iterator, Sequence

import numpy as np

import companion.core.flight as flight
from companion.core.constants import G
from companion.core.trajectory import Circle, FigureEight
from lab.campaign import make_core
from lab.scenarios import ScenarioSpec, scenario_by_name
from sitl.simulate import Action, Scenario, fly

LAWS = ("adaptive", "oracle", "pid", "indi")
COLUMNS = ("t", "x", "y", "z", "xd", "yd", "zd", "vx", "vy", "vz", "phi", "theta", "psi",
           "phi_d", "theta_d")  # fmt: skip


def harmonic(t: np.ndarray, x: np.ndarray, omega: float, harmonics: int = 4) -> list[complex]:
    """Least-squares phasors of ``x(t)`` at k ``omega``, k = 1 .. ``harmonics`` (with a mean):
    ``x ~ c0 + sum Re(X_k exp(j k omega t))``; returns [X_1, ..., X_harmonics]."""
    cols = [np.ones_like(t)]
    for k in range(1, harmonics + 1):
        cols += [np.cos(k * omega * t), np.sin(k * omega * t)]
    c, *_ = np.linalg.lstsq(np.array(cols).T, x, rcond=None)
    return [complex(c[2 * k - 1], -c[2 * k]) for k in range(1, harmonics + 1)]


def axis_harmonics(spec: ScenarioSpec) -> tuple[float, tuple[int, int], tuple[float, float]]:
    """(w rad/s, (k_x, k_y), steady window (t0, t1) s) of a figure-8 or circle scenario."""
    if spec.trajectory is None:
        raise ValueError(f"{spec.name} flies no trajectory")
    t0, traj = spec.trajectory
    if isinstance(traj, FigureEight):
        ks = (1, 2)
    elif isinstance(traj, Circle):
        ks = (1, 1)
    else:
        raise ValueError(f"{spec.name}: a figure-8 or a circle has a frequency; {type(traj)} not")
    omega = 2.0 * math.pi * traj.laps / (traj.duration - traj.ramp)
    return omega, ks, (t0 + traj.ramp + 1.0, t0 + traj.duration - traj.ramp - 1.0)


def budget(log: dict[str, np.ndarray], omega: float, ks: tuple[int, int],
           window: tuple[float, float]) -> dict[str, dict[str, complex | float]]:  # fmt: skip
    """Per axis ("x", "y"; an axis the reference does not move along is left out): the phasors
    ``drag``, ``pd``, ``loop`` (module docstring, 1/s), the harmonic ``k`` and the attitude
    loop's ``lag_s`` at k w (phase of attitude over set-point, s), from a log of
    :data:`COLUMNS` arrays (world x, y; heading zero; angles in rad)."""
    t = log["t"]
    w = (t >= window[0]) & (t <= window[1])
    t = t[w]
    col = {name: log[name][w] for name in COLUMNS}
    phi, theta = col["phi"], col["theta"]
    axes = {
        "x": (G * np.tan(theta), G * col["theta_d"], theta, col["theta_d"], "vx", "xd"),
        "y": (-G * np.tan(phi) / np.cos(theta), -G * col["phi_d"], phi, col["phi_d"], "vy", "yd"),
    }
    out = {}
    for (name, (a_tilt, a_set, att, att_d, v, ref)), k in zip(axes.items(), ks, strict=True):
        wk = k * omega
        a = np.gradient(col[v], t)
        ph = {key: harmonic(t, sig, omega)[k - 1] for key, sig in
              (("a", a), ("a_tilt", a_tilt), ("a_set", a_set), ("att", att), ("att_d", att_d),
               ("v", col[v]), ("ref", col[ref]))}  # fmt: skip
        if abs(ph["ref"]) < 1e-6:  # the reference does not move along this axis
            continue
        v_r = 1j * wk * ph["ref"]
        a_r = 1j * wk * v_r
        out[name] = {
            "k": k,
            "drag": -(ph["a"] - ph["a_tilt"]) / ph["v"],
            "pd": (ph["a_set"] - a_r) / v_r,
            "loop": (ph["a_tilt"] - ph["a_set"]) / v_r,
            "lag_s": -float(np.angle(ph["att"] / ph["att_d"])) / wk,
        }
    return out


@contextlib.contextmanager
def setpoint_probe(lag_s: float = 0.0, drag_rate: float = 0.0, dt: float = 0.02) -> Iterator[None]:
    """For the length of the block, the paper's PD (:func:`companion.core.lateral.
    attitude_setpoint` as the flight core calls it) gets ``drag_rate`` x the reference velocity
    added to its acceleration feed-forward, and its set-point is low-passed with time constant
    ``lag_s`` (one step per call, ``dt`` s apart).  A probe for this module's experiments."""
    inner = flight.attitude_setpoint
    state: list[tuple[float, float]] = []

    def probe(cfg, target, *args):
        if drag_rate:
            target = target._replace(ax=target.ax + drag_rate * target.vx,
                                     ay=target.ay + drag_rate * target.vy)  # fmt: skip
        sp = inner(cfg, target, *args)
        if lag_s <= 0.0:
            return sp
        a = dt / (lag_s + dt)
        last = state[-1] if state else sp
        state[:] = [tuple(f + a * (s - f) for f, s in zip(last, sp, strict=True))]
        return state[0]

    flight.attitude_setpoint = probe
    try:
        yield
    finally:
        flight.attitude_setpoint = inner


def fly_logged(
    spec: ScenarioSpec, controller: str, freeze_at: float | None = None, flight_index: int = 0
) -> dict[str, np.ndarray]:
    """The scenario's ``flight_index``-th flight (vehicle and sensor seed) with ``controller``
    behind the paper's PD; :data:`COLUMNS`.  ``freeze_at`` (s): the adaptive law stops adapting
    then (its estimate is kept)."""
    vspec, seed = spec.flights[flight_index]
    vehicle = vspec.build()
    core = make_core(controller, vehicle, spec.flight_config(vehicle, "paper"))
    rows: list[tuple[float, ...]] = []

    def observe(out, _core, plant) -> None:
        rows.append((out.t, *plant.frame_position(), *out.position_d, *plant.velocity,
                     *plant.euler(), out.beta_d[1], out.beta_d[2]))  # fmt: skip

    scenario = spec.scenario(controller)
    if freeze_at is not None and controller == "adaptive":
        stop = Action(freeze_at, "adaptation", False)
        scenario = Scenario(scenario.duration, (*scenario.actions, stop))
    fly(vehicle, scenario, core=core, seed=seed, record_every=0,
        observer=observe, aero=spec.plant_aero(seed))  # fmt: skip
    arr = np.array(rows)
    return {name: arr[:, i] for i, name in enumerate(COLUMNS)}


def rms_position(log: dict[str, np.ndarray], window: tuple[float, float]) -> float:
    """3-D RMS position error (m) over ``window``."""
    w = (log["t"] >= window[0]) & (log["t"] <= window[1])
    e2 = sum((log[p][w] - log[p + "d"][w]) ** 2 for p in ("x", "y", "z"))
    return float(np.sqrt(np.mean(e2)))


def _fmt(z: complex) -> str:
    return f"{z.real:+.3f}{z.imag:+.3f}j"


def report(
    name: str,
    laws: Sequence[str],
    lag_s: float = 0.0,
    drag_rate: float = 0.0,
    freeze_at: float | None = None,
    flight_index: int = 0,
) -> list[str]:
    """Markdown lines: per law the RMS over the trajectory and, on a figure-8 or circle, the
    budget of each axis (probes and ``freeze_at``: :func:`setpoint_probe`, :func:`fly_logged`;
    ``flight_index``: which of the full campaign's flights, 0 the ``--quick`` one)."""
    spec = scenario_by_name(name)
    if not 0 <= flight_index < len(spec.flights):
        raise ValueError(f"--flight: {name} has flights 0 to {len(spec.flights) - 1}")
    t0, traj = spec.trajectory
    try:
        freq = axis_harmonics(spec)
    except ValueError:
        freq = None
    frozen = "" if freeze_at is None else f", adaptation frozen at {freeze_at} s"
    vehicle = spec.flights[flight_index][0].label
    title = (
        f"{name} ({vehicle}): set-point lag {lag_s} s (adaptive), drag feed-forward {drag_rate} /s"
    )
    lines = [title + frozen,
             "", "| law | 3-D RMS cm | axis | drag D | pd | loop | pd + loop | loop lag ms |",
             "| --- | --- | --- | --- | --- | --- | --- | --- |"]  # fmt: skip
    for law in laws:
        with setpoint_probe(lag_s if law == "adaptive" else 0.0, drag_rate):
            log = fly_logged(spec, law, freeze_at, flight_index)
        rms = 100.0 * rms_position(log, (t0, t0 + traj.duration))
        if freq is None:
            lines.append(f"| {law} | {rms:.2f} | | | | | | |")
            continue
        for axis, b in budget(log, *freq).items():
            lines.append(
                f"| {law} | {rms:.2f} | {axis} at {b['k']}w | {b['drag'].real:.3f} | "
                f"{_fmt(b['pd'])} | {_fmt(b['loop'])} | {_fmt(b['pd'] + b['loop'])} | "
                f"{1000 * b['lag_s']:.0f} |"
            )
    return lines


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m lab.tilt_budget", description=__doc__.split("\n")[0]
    )
    ap.add_argument("scenarios", nargs="+", help="campaign trajectory scenarios (figure8_drag ...)")
    ap.add_argument("--laws", nargs="+", default=list(LAWS), choices=LAWS)
    ap.add_argument("--setpoint-lag", type=float, default=0.0, help="s, the adaptive law only")
    ap.add_argument("--drag-feedforward", type=float, default=0.0, help="1/s, every law")
    ap.add_argument("--freeze-at", type=float, help="s: the adaptive law stops adapting then")
    ap.add_argument(
        "--flight", type=int, default=0, help="which of the row's flights (0: --quick's)"
    )
    args = ap.parse_args(argv)
    for name in args.scenarios:
        print(
            "\n".join(
                report(
                    name,
                    args.laws,
                    args.setpoint_lag,
                    args.drag_feedforward,
                    args.freeze_at,
                    args.flight,
                )
            ),
            "\n",
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
