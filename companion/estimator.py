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
        for i in range(3):
            predicted = self.pos[i] + self.vel[i] * dt
            residual = z[i] - predicted
            self.pos[i] = predicted + self.alpha * residual
            self.vel[i] += self.beta * residual / dt
        self.t = sample.t
        return True

    def predict(self, t: float) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
        """Position and velocity extrapolated to time ``t`` (at most ``max_gap`` ahead)."""
        if self.t is None:
            return (0.0, 0.0, 0.0), (0.0, 0.0, 0.0)
        dt = min(max(t - self.t, 0.0), self.max_gap)
        p = tuple(self.pos[i] + self.vel[i] * dt for i in range(3))
        return p, tuple(self.vel)  # type: ignore[return-value]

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
            dt = min(sample.t - self.t, 0.1)
            c_theta = max(math.cos(sample.theta), 0.1)
            psi_dot = (sample.q * math.sin(sample.phi) + sample.r * math.cos(sample.phi)) / c_theta
            self.psi += psi_dot * dt
        self.t = sample.t
        return self.psi

    def reset(self, psi: float = 0.0) -> None:
        self.psi = psi
