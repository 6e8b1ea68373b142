"""Smooth references for the set-points: position, velocity and acceleration per axis.

A step in a set-point (take-off to z_d, a new hover point, landing) is passed through a
critically damped second-order reference model with velocity and acceleration limits, so the
adaptive law receives beta_d, beta_dot_d and beta_dd_d that are consistent with each other
(eq. 6 uses all three).
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass
class ReferenceAxis:
    """x_dd = w^2 (target - x) - 2 w x_dot, with |x_dot| <= v_max and |x_dd| <= a_max."""

    omega: float = 1.5
    v_max: float = 0.5
    a_max: float = 1.0
    p: float = 0.0
    v: float = 0.0
    a: float = 0.0

    def reset(self, p: float) -> None:
        self.p, self.v, self.a = p, 0.0, 0.0

    def step(self, target: float, dt: float) -> tuple[float, float, float]:
        w, a_max, v_max = self.omega, self.a_max, self.v_max
        a = w * w * (target - self.p) - 2.0 * w * self.v
        a = a if a < a_max else a_max  # max(-a_max, min(a_max, a)), without two calls
        a = a if a > -a_max else -a_max
        v = self.v + a * dt
        v = v if v < v_max else v_max
        v = v if v > -v_max else -v_max
        a = (v - self.v) / dt
        self.p += 0.5 * (self.v + v) * dt
        self.v, self.a = v, a
        return self.p, self.v, self.a
