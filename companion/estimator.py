"""State estimation at the companion: position and velocity from mocap, yaw from the yaw rate.

* :class:`PositionFilter` -- an alpha-beta filter on the mocap samples (the paper differentiates
  the mocap position for the lateral and altitude rates); it rejects non-finite and out-of-order
  samples and predicts to the control instant.
* :class:`YawIntegrator` -- the paper's indoor choice (Sec. IV-A): yaw integrated from the body
  rates, psi_dot = (q sin(phi) + r cos(phi)) / cos(theta), instead of the magnetometer heading.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from companion.measurements import AttitudeSample, PositionSample


@dataclass
class PositionFilter:
    """Alpha-beta filter of mocap position -> (position, velocity), world (north, west, up)."""

    alpha: float = 0.5
    beta: float = 0.1
    max_gap: float = 0.5  # s; a longer gap restarts the filter instead of extrapolating
    t: float | None = None
    rejected: int = 0

    def __post_init__(self) -> None:
        self.pos = [0.0, 0.0, 0.0]
        self.vel = [0.0, 0.0, 0.0]

    def update(self, sample: PositionSample) -> bool:
        """Fuse one sample; returns False (and counts it) if it is rejected."""
        z = (sample.x, sample.y, sample.z)
        if not math.isfinite(z[0] + z[1] + z[2] + sample.t):  # NaN / infinity propagate
            self.rejected += 1
            return False
        if self.t is not None and sample.t <= self.t:
            self.rejected += 1
            return False
        if self.t is None or sample.t - self.t > self.max_gap:
            self.pos = list(z)
            self.vel = [0.0, 0.0, 0.0]
            self.t = sample.t
            return True
        dt = sample.t - self.t
        alpha, beta, pos, vel = self.alpha, self.beta, self.pos, self.vel
        for i in range(3):
            predicted = pos[i] + vel[i] * dt
            residual = z[i] - predicted
            pos[i] = predicted + alpha * residual
            vel[i] += beta * residual / dt
        self.t = sample.t
        return True

    def predict(self, t: float) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
        """Position and velocity extrapolated to time ``t`` (at most ``max_gap`` ahead)."""
        if self.t is None:
            return (0.0, 0.0, 0.0), (0.0, 0.0, 0.0)
        dt = t - self.t
        dt = 0.0 if dt < 0.0 else dt  # min(max(dt, 0), max_gap) without two calls (NaN alike)
        dt = self.max_gap if dt > self.max_gap else dt
        (x, y, z), (vx, vy, vz) = self.pos, self.vel
        return (x + vx * dt, y + vy * dt, z + vz * dt), (vx, vy, vz)

    def age(self, t: float) -> float:
        """Seconds since the newest accepted sample (infinite before the first)."""
        return math.inf if self.t is None else t - self.t


@dataclass
class YawIntegrator:
    """psi integrated from body rates (paper Sec. IV-A); ``reset`` zeroes the heading."""

    psi: float = 0.0
    t: float | None = None

    def update(self, sample: AttitudeSample) -> float:
        if self.t is not None and sample.t > self.t:
            dt = sample.t - self.t
            dt = 0.1 if dt > 0.1 else dt  # min(dt, 0.1), max(cos, 0.1) without the calls
            c_theta = math.cos(sample.theta)
            c_theta = 0.1 if c_theta < 0.1 else c_theta
            psi_dot = (sample.q * math.sin(sample.phi) + sample.r * math.cos(sample.phi)) / c_theta
            self.psi += psi_dot * dt
        self.t = sample.t
        return self.psi

    def reset(self, psi: float = 0.0) -> None:
        self.psi = psi
