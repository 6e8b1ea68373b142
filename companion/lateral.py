"""The lateral controller of the paper (Sec. III-C): position PD -> attitude set-points.

    [x_dd, y_dd] = (T/m) [sin(theta), -sin(phi) cos(theta)]
                 = [x_dd_d - kd (x_dot - x_dot_d) - kp (x - x_d),
                    y_dd_d - kd (y_dot - y_dot_d) - kp (y - y_d)]

The desired horizontal acceleration is rotated into the heading frame (by -psi), limited so the
tilt stays below ``tilt_max``, and turned into (phi_d, theta_d) either in the hover approximation
(T = m g: theta_d = a_f / g, phi_d = -a_l / g, the paper's formulas) or in the full form with the
current thrust T/m (theta_d = asin(a_f m / T), phi_d = asin(-a_l m / (T cos theta_d))).

The paper requires kp, kd below the attitude gains so the attitude loop converges faster than the
set-points it is given move; :func:`check_gain_separation` refuses a configuration that breaks
that.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

from companion.constants import G
from companion.errors import ConfigError


@dataclass(frozen=True)
class LateralConfig:
    kp: float = 1.5  # 1/s^2
    kd: float = 2.0  # 1/s
    tilt_max: float = math.radians(20.0)
    full_form: bool = False  # False: hover approximation T = m g (the paper's formulas)

    def validate(self, prefix: str = "lateral") -> None:
        for name in ("kp", "kd"):
            v = getattr(self, name)
            if not isinstance(v, int | float) or not math.isfinite(v) or v <= 0:
                raise ConfigError(f"{prefix}.{name}", f"must be a finite number > 0, got {v}")
        if not (0.0 < self.tilt_max < math.radians(60.0)):
            raise ConfigError(
                f"{prefix}.tilt_max", f"must be in (0, 60 deg), got {self.tilt_max} rad"
            )


def check_gain_separation(
    lateral: LateralConfig, attitude_k: tuple[float, float, float], prefix: str = "lateral"
) -> None:
    """Refuse lateral gains that are not below every attitude gain (paper Sec. III-C)."""
    slowest = min(attitude_k)
    for name in ("kp", "kd"):
        v = getattr(lateral, name)
        if v >= slowest:
            raise ConfigError(
                f"{prefix}.{name}",
                f"{v} must be below the attitude gains k_phi, k_theta, k_psi (smallest {slowest}): "
                "the attitude loop has to converge faster than the set-points it is given "
                "(paper Sec. III-C)",
            )


class LateralTarget(NamedTuple):
    """Position set-point with its feed-forward velocity and acceleration (world, m).

    Immutable; a named tuple because one is built every control cycle (a frozen dataclass's
    constructor costs ~1 us, this one a tenth of that).
    """

    x: float = 0.0
    y: float = 0.0
    vx: float = 0.0
    vy: float = 0.0
    ax: float = 0.0
    ay: float = 0.0


def attitude_setpoint(
    cfg: LateralConfig,
    target: LateralTarget,
    x: float,
    y: float,
    vx: float,
    vy: float,
    psi: float,
    thrust_accel: float = G,
) -> tuple[float, float]:
    """(phi_d, theta_d) from the position error (Sec. III-C).

    ``thrust_accel`` is T/m, used only in the full form (e.g. the z channel's commanded
    z_dd + g); values below g/4 are treated as g/4 so a descending vehicle does not ask for
    extreme angles.
    """
    ax = target.ax - cfg.kd * (vx - target.vx) - cfg.kp * (x - target.x)
    ay = target.ay - cfg.kd * (vy - target.vy) - cfg.kp * (y - target.y)
    cpsi, spsi = math.cos(psi), math.sin(psi)
    a_fwd = cpsi * ax + spsi * ay
    a_left = -spsi * ax + cpsi * ay
    t_over_m = max(thrust_accel, 0.25 * G) if cfg.full_form else G
    # the hover approximation maps acceleration linearly to angle (angle = a / g), the full form
    # through asin: limit the acceleration so the resulting tilt stays below tilt_max either way
    limit = t_over_m * (math.sin(cfg.tilt_max) if cfg.full_form else cfg.tilt_max)
    norm = math.hypot(a_fwd, a_left)
    if norm > limit:
        a_fwd *= limit / norm
        a_left *= limit / norm
    if not cfg.full_form:
        return -a_left / G, a_fwd / G
    theta_d = math.asin(max(-1.0, min(1.0, a_fwd / t_over_m)))
    phi_d = math.asin(max(-1.0, min(1.0, -a_left / (t_over_m * math.cos(theta_d)))))
    return phi_d, theta_d
