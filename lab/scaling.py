"""``sitl scaling``: the adaptation's convergence time on vehicles from thrust-to-weight 1.5 to 10,
and with estimates from 30 % too strong to 60 % too weak.

Each flight: a seeded random quadrotor (:func:`sitl.plant.vehicle.random_vehicle` with small
spreads) whose true thrust coefficient is ``k_error`` times the estimate's (default 0.88: 12 %
below, the paper's model error, Sec. IV-B), with its mass (truth and estimate alike) scaled to
give the wanted thrust-to-weight ratio; take-off at 0.5 s to 0.8 m with adaptation on from the
take-off, default gains (or ``lam_scale``), default sensor noise.  Figures per flight:

* ``t_conv`` -- seconds from the take-off command until |z - z_d| stays below 2 cm for good;
* ``z_std_cm`` and ``att_std_deg`` over the last 5 s (a limit cycle shows as a large value);
* ``saturated`` -- fraction of cycles with a command at its limit over the last 5 s.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from companion.core.adaptive import LamScale, hover_norm_sq
from companion.core.config import ControlConfig, FlightConfig
from companion.core.dynamic_matrix import nominal_matrix
from sitl.plant.vehicle import VehicleParams, load_vehicle, random_vehicle
from sitl.simulate import Action, Scenario, fly

TAKEOFF_AT = 0.5
DURATION = 25.0
Z_BAND = 0.02  # m
K_ERROR = 0.88  # true k / estimated k


@dataclass(frozen=True)
class ScalingFlight:
    thrust_to_weight: float
    k_error: float
    seed: int
    t_conv: float
    z_std_cm: float
    att_std_deg: float
    saturated: float
    crashed: bool


def scaled_vehicle(thrust_to_weight: float, seed: int, k_error: float = K_ERROR) -> VehicleParams:
    """A random quad whose true k is ``k_error`` x the estimate's, at the given thrust-to-weight:
    the same motors carrying more or less mass (true and estimated mass, inertia scaled)."""
    base = load_vehicle("quad")
    v = random_vehicle(seed, base=base, mass_spread=0.1, k_spread=0.05, b_spread=0.2,
                       arm_spread=0.1, cm_offset_max=0.003)  # fmt: skip
    v = replace(v, k=tuple(k * k_error for k in v.k))
    f = v.thrust_to_weight() / thrust_to_weight
    inertia = tuple(tuple(x * f for x in row) for row in v.inertia)
    est = replace(v.estimate, mass=v.estimate.mass * f)
    return replace(v, mass=v.mass * f, inertia=inertia, estimate=est).validate()


#: eq. (6)'s constant Lambda of the law before its normalisation by the hover command
UNNORMALISED_LAMBDA = (4.0, 20.0, 20.0, 2.0)


def fly_one(
    thrust_to_weight: float,
    seed: int,
    normalised: bool = True,
    *,
    k_error: float = K_ERROR,
    lam_scale: LamScale | None = None,
) -> ScalingFlight:
    """One flight; ``normalised=False`` flies eq. (6) with the constant Lambda
    :data:`UNNORMALISED_LAMBDA` whatever the vehicle (lam = Lambda |u_h|^2 of the nominal hover
    command); ``lam_scale`` replaces the default gains' (AdaptiveGains)."""
    v = scaled_vehicle(thrust_to_weight, seed, k_error)
    control = ControlConfig(adapt_from_start=True)
    gains = control.gains
    if lam_scale is not None:
        gains = replace(gains, lam_scale=lam_scale)
    if not normalised:
        norm = hover_norm_sq(nominal_matrix(v.estimate))
        lam = tuple(x * norm for x in UNNORMALISED_LAMBDA)
        gains = replace(gains, lam=lam, lam_scale=LamScale.NOMINAL)
    control = replace(control, gains=gains)
    cfg = FlightConfig(estimate=v.estimate, control=control)
    res = fly(v, Scenario(DURATION, (Action(TAKEOFF_AT, "takeoff"),)), config=cfg, seed=seed)
    t = np.array([r["t"] for r in res.records])
    z = np.array([r["true_position"][2] for r in res.records])
    att = np.array([r["true_euler"][:2] for r in res.records])
    sat = np.array([r["saturated"] for r in res.records], dtype=float)
    outside = np.nonzero(np.abs(z - 0.8) >= Z_BAND)[0]
    t_conv = (t[outside[-1]] if len(outside) else t[0]) - TAKEOFF_AT
    last = t >= DURATION - 5.0
    return ScalingFlight(
        thrust_to_weight, k_error, seed, float(t_conv), float(np.std(z[last]) * 100),
        float(np.degrees(np.std(att[last], axis=0).max())), float(sat[last].mean()),
        res.crashed,
    )  # fmt: skip


def run_scaling(
    ratios=(1.5, 2.5, 4.0, 6.0, 10.0),
    seeds=(1, 2),
    normalised: bool = True,
    k_errors=(K_ERROR,),
    lam_scale: LamScale | None = None,
) -> list[ScalingFlight]:
    """Every (ratio, k_error, seed) flight, printed as a table with the spread of ``t_conv``."""
    flights = [
        fly_one(r, s, normalised, k_error=k, lam_scale=lam_scale)
        for r in ratios
        for k in k_errors
        for s in seeds
    ]
    scale = (lam_scale or ControlConfig().gains.lam_scale).value
    print(f"lam per unit of the {scale} hover command" if normalised else
          f"eq. (6) with the constant Lambda {UNNORMALISED_LAMBDA}")  # fmt: skip
    print(f"{'T/W':>5} {'k/k_est':>7} {'seed':>4} {'t_conv s':>8} {'z std cm':>8} "
          f"{'att std deg':>11} {'sat':>5}")  # fmt: skip
    for f in flights:
        crashed = "  CRASHED" if f.crashed else ""
        print(f"{f.thrust_to_weight:5.1f} {f.k_error:7.2f} {f.seed:4d} {f.t_conv:8.2f} "
              f"{f.z_std_cm:8.3f} {f.att_std_deg:11.3f} {f.saturated:5.2f}{crashed}")  # fmt: skip
    times = [f.t_conv for f in flights]
    print(
        f"t_conv from {min(times):.2f} to {max(times):.2f} s: ratio {max(times) / min(times):.2f}"
    )
    return flights
