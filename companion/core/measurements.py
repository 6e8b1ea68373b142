"""Sensor samples as the controller core sees them, already in the controller's frames.

The MAVLink link (``companion.autopilot.mavlink_link``) and the in-process simulation
(``sitl.plant.sensors``) both produce these; the conversion from NED/FRD happens once, in
:mod:`companion.core.frames`.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass


@dataclass(frozen=True, slots=True)
class AttitudeSample:
    """Attitude and body rates, as the Pixhawk's estimator reports them (ATTITUDE).

    ``t`` is the time of validity in seconds on the controller's clock; angles are ZYX Euler
    (phi, theta, psi) of body FLU in world (north, west, up); rates are body FLU, rad/s.
    """

    t: float
    phi: float
    theta: float
    psi: float
    p: float
    q: float
    r: float


@dataclass(frozen=True, slots=True)
class PositionSample:
    """A motion-capture position of the vehicle, world (north, west, up), metres.

    ``t`` is the time of validity on the controller's clock (arrival time minus known latency
    where the source gives one).
    """

    t: float
    x: float
    y: float
    z: float


#: PX4's battery warning levels (uORB ``battery_status.warning``; MAVLink BATTERY_STATUS
#: ``charge_state`` maps onto them), worst last; UNKNOWN: the autopilot gave none
BATTERY_UNKNOWN, BATTERY_OK, BATTERY_LOW, BATTERY_CRITICAL, BATTERY_EMERGENCY, BATTERY_FAILED = (
    -1, 0, 1, 2, 3, 4,
)  # fmt: skip
BATTERY_LEVELS = {
    BATTERY_UNKNOWN: "unknown",
    BATTERY_OK: "ok",
    BATTERY_LOW: "low",
    BATTERY_CRITICAL: "critical",
    BATTERY_EMERGENCY: "emergency",
    BATTERY_FAILED: "failed",
}


@dataclass(frozen=True, slots=True)
class BatterySample:
    """The autopilot's judgement of its battery: ``warning`` one of the ``BATTERY_*`` levels
    (PX4's thresholds BAT_LOW_THR, BAT_CRIT_THR, BAT_EMERGEN_THR decide it), ``remaining``
    0..1 (NaN: unknown), ``voltage`` V (NaN: unknown), ``t`` its arrival on the service clock."""

    t: float
    warning: int
    remaining: float
    voltage: float

    @property
    def level(self) -> str:
        return BATTERY_LEVELS.get(self.warning, "unknown")

    @property
    def figures(self) -> str:
        """``"62 %, 15.60 V"``, the known ones (``"no figures"`` when neither is)."""
        parts = [f"{100 * self.remaining:.0f} %" if math.isfinite(self.remaining) else "",
                 f"{self.voltage:.2f} V" if math.isfinite(self.voltage) else ""]  # fmt: skip
        return ", ".join(p for p in parts if p) or "no figures"

    @property
    def describe(self) -> str:
        """``"critical (6 %, 14.10 V)"``: the level and the figures."""
        return f"{self.level} ({self.figures})"


def worst_battery(batteries: Mapping[int, BatterySample]) -> BatterySample | None:
    """The battery of the highest warning level (the newest of equals), None when none."""
    if not batteries:
        return None
    return max(batteries.values(), key=lambda b: (b.warning, b.t))
