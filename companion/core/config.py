"""Configuration of the flight core: the vehicle estimate, gains, limits, mission, failsafes.

Every value has a default that flies the SITL's default vehicle (PX4's Quadrotor X numbering,
:mod:`companion.core.airframes`);
:func:`flight_config_from_mapping` builds it from a TOML table and :meth:`FlightConfig.validate`
refuses anything out of range with
an error naming the key.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Any, Literal

from companion.core.adaptive import AdaptiveGains, Robustness, check_bias_gain, check_lam
from companion.core.airframes import expand_estimate, layout
from companion.core.config_loader import check_upper_limits, from_mapping
from companion.core.constants import G
from companion.core.dynamic_matrix import RotorEstimate
from companion.core.errors import ConfigError
from companion.core.lateral import (
    LateralConfig,
    TrackingConfig,
    check_gain_separation,
    check_tracking_separation,
)
from companion.core.shadow import ShadowConfig
from companion.core.spinup import SpinUpConfig

_PAPER_POSITIONS, _PAPER_SPINS = layout("paper", 0.18)
_QUAD_X_POSITIONS, _QUAD_X_SPINS = layout("quad_x", 0.18)

#: The paper's crude knowledge (Sec. IV-B): all arms 0.18 m from a CM assumed under the Pixhawk,
#: X layout, M1 front-right and M2 rear-left CW, M3 front-left and M4 rear-right CCW (the
#: ``paper`` airframe, the paper's numbering), m = 1.07 kg, gamma = 2.  k, b and Omega_max are
#: the propeller data sheet's (the SITL's truth differs).
#: The paper's Lambda (4, 20, 20, 2) per unit of its vehicle's hover command (|u_h|^2 = 0.39),
#: as ``[control.gains] lam``: what the paper's experiment flies (``sitl paper``, ``companion
#: experiment``); the defaults are faster on every vehicle (docs/vehicle-bring-up.md).
PAPER_LAM: tuple[float, float, float, float] = (1.56, 7.8, 7.8, 0.78)

PAPER_ESTIMATE = RotorEstimate(
    positions=_PAPER_POSITIONS,
    spins=_PAPER_SPINS,
    mass=1.07,
    gamma=2.0,
    k=1.25e-5,
    b=2.0e-7,
    omega_max=820.0,
)

#: The default estimate: PX4's Quadrotor X (airframe ``quad_x``: M1 front-right CCW, M2 rear-left
#: CCW, M3 front-left CW, M4 rear-right CW), 0.18 m arms, with the paper's mass and propeller
#: data; it flies the SITL's default vehicle (``sitl serve``, preset ``quad_x``).
DEFAULT_ESTIMATE = replace(PAPER_ESTIMATE, positions=_QUAD_X_POSITIONS, spins=_QUAD_X_SPINS)


@dataclass(frozen=True)
class ControlConfig:
    rate_hz: float = 50.0
    gains: AdaptiveGains = field(default_factory=AdaptiveGains)
    robustness: Robustness = field(default_factory=Robustness)
    lateral: LateralConfig = field(default_factory=LateralConfig)
    #: the trajectory-grade outer loop; off (the default) flies the paper's lateral PD
    tracking: TrackingConfig = field(default_factory=TrackingConfig)
    yaw_source: Literal["integrated", "attitude"] = "integrated"
    adapt_from_start: bool = False
    #: ``offboard`` flies the vehicle; ``shadow`` never commands it and identifies A while the
    #: autopilot flies (companion.core.shadow, the ``[control.shadow]`` table)
    mode: Literal["offboard", "shadow"] = "offboard"
    shadow: ShadowConfig = field(default_factory=ShadowConfig)

    def validate(self, prefix: str = "control") -> None:
        if not (1.0 <= self.rate_hz <= 1000.0):
            raise ConfigError(f"{prefix}.rate_hz", f"must be in [1, 1000] Hz, got {self.rate_hz}")
        if self.mode not in ("offboard", "shadow"):
            raise ConfigError(f"{prefix}.mode", f'must be "offboard" or "shadow": {self.mode!r}')
        self.shadow.validate(f"{prefix}.shadow")
        self.gains.validate(f"{prefix}.gains")
        self.robustness.validate(f"{prefix}.robustness")
        check_lam(self.robustness, self.gains, f"{prefix}.gains")
        check_bias_gain(self.robustness, self.gains, f"{prefix}.robustness")
        self.lateral.validate(f"{prefix}.lateral")
        check_gain_separation(self.lateral, self.gains.k[1:], f"{prefix}.lateral")
        self.tracking.validate(f"{prefix}.tracking")
        if self.tracking.enabled:
            check_tracking_separation(
                self.tracking, self.gains.k[1:], self.rate_hz, f"{prefix}.tracking"
            )


#: the largest value of each [mission] rate and limit (unit, for the message): far above
#: any indoor or outdoor flight of the companion, below a typing mistake
MISSION_LIMITS = {
    "climb_rate": (5.0, "m/s"),
    "descent_rate": (3.0, "m/s"),
    "horizontal_speed": (10.0, "m/s"),
    "max_speed": (20.0, "m/s"),
    "reference_omega": (10.0, "rad/s"),
    "reference_accel": (10.0, "m/s^2"),
    "max_altitude": (120.0, "m"),
}
#: m, the farthest an arena bound may be from the origin
ARENA_LIMIT_M = 1000.0


@dataclass(frozen=True)
class MissionConfig:
    """Where to fly and how fast the set-points move."""

    takeoff_altitude: float = 0.8
    x: float = 0.0
    y: float = 0.0
    climb_rate: float = 0.5
    descent_rate: float = 0.3
    horizontal_speed: float = 0.5
    reference_omega: float = 1.5
    reference_accel: float = 1.0
    # the lateral law acts above airborne_altitude, adaptation (in hold) too; mocap z must read 0
    # with the vehicle on the ground
    airborne_altitude: float = 0.03
    touchdown_altitude: float = 0.015
    max_altitude: float = 2.0
    #: m, world x (north) and y (west) range of every set-point a command or a trajectory may
    #: give: the arena (companion.core.commands.check_limits,
    #: companion.core.flight.FlightCore.follow)
    arena_x: tuple[float, float] = (-3.0, 3.0)
    arena_y: tuple[float, float] = (-3.0, 3.0)
    min_altitude: float = 0.2  # m, lowest point of a trajectory, set-point or take-off
    max_speed: float = 2.5  # m/s, fastest a trajectory may ask for
    #: m/s^2, the largest vertical acceleration (up or down) a trajectory may ask for; below g,
    #: since downwards the motors can only let go
    max_vertical_accel: float = 2.0

    def validate(self, prefix: str = "mission") -> None:
        for name in (
            "climb_rate",
            "descent_rate",
            "horizontal_speed",
            "reference_omega",
            "reference_accel",
            "airborne_altitude",
            "touchdown_altitude",
            "max_altitude",
        ):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ConfigError(f"{prefix}.{name}", f"must be > 0, got {v}")
        if not (0 < self.takeoff_altitude <= self.max_altitude):
            raise ConfigError(
                f"{prefix}.takeoff_altitude",
                f"must be in (0, max_altitude={self.max_altitude}], got {self.takeoff_altitude}",
            )
        if self.touchdown_altitude >= self.airborne_altitude:
            raise ConfigError(f"{prefix}.touchdown_altitude", "must be below airborne_altitude")
        self._validate_trajectory_limits(prefix)
        check_upper_limits(prefix, self, MISSION_LIMITS)
        for name in ("arena_x", "arena_y"):
            if max(abs(v) for v in getattr(self, name)) > ARENA_LIMIT_M:
                raise ConfigError(f"{prefix}.{name}", f"must lie within +-{ARENA_LIMIT_M:g} m, "
                                  f"got {list(getattr(self, name))}")  # fmt: skip

    def _validate_trajectory_limits(self, prefix: str) -> None:
        for axis in ("x", "y"):
            name = f"arena_{axis}"
            lo, hi = getattr(self, name)
            if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
                raise ConfigError(f"{prefix}.{name}", f"needs finite [low, high], low < high, got "
                                  f"{getattr(self, name)}")  # fmt: skip
            if not (lo <= getattr(self, axis) <= hi):
                raise ConfigError(f"{prefix}.{axis}", f"must be inside {name} = [{lo}, {hi}]")
        if not (0.0 < self.min_altitude < self.max_altitude):
            raise ConfigError(
                f"{prefix}.min_altitude",
                f"must be in (0, max_altitude={self.max_altitude}), got {self.min_altitude}",
            )
        if self.takeoff_altitude < self.min_altitude:
            raise ConfigError(
                f"{prefix}.takeoff_altitude",
                f"must be at least min_altitude = {self.min_altitude} m, got "
                f"{self.takeoff_altitude}",
            )
        if not (math.isfinite(self.max_speed) and self.max_speed > 0):
            raise ConfigError(f"{prefix}.max_speed", f"must be > 0, got {self.max_speed}")
        if not (0.0 < self.max_vertical_accel < G):
            raise ConfigError(
                f"{prefix}.max_vertical_accel",
                f"must be in (0, {G}) m/s^2, got {self.max_vertical_accel}",
            )


#: the largest value of each [failsafe] key: beyond, the failsafe would come too late to help
#: (a mocap or attitude loss held for seconds) or land too hard (unit, for the message)
FAILSAFE_LIMITS = {
    "mocap_timeout": (2.0, "s"),
    "attitude_timeout": (1.0, "s"),
    "blind_descent_rate": (2.0, "m/s"),
    "blind_descent_accel": (5.0, "m/s^2"),
    "blind_margin": (10.0, "s"),
    "fence_margin": (10.0, "m"),
    "tumble_tilt": (math.pi / 2, "rad"),
    "tumble_time": (2.0, "s"),
    "ground_contact_time": (10.0, "s"),
}


#: rad, how far the tumble threshold must clear the outer loop's commanded tilt limit
TUMBLE_CLEARANCE = math.radians(10.0)
#: s, the shortest tumble_time and ground_contact_time: a few control cycles, not one noisy
#: sample
TUMBLE_TIME_MIN = 0.1


@dataclass(frozen=True)
class FailsafeConfig:
    """Stale-sensor behaviour of the core (the service adds link-level failsafes)."""

    mocap_timeout: float = 0.3
    attitude_timeout: float = 0.2
    blind_descent_rate: float = 0.4
    blind_descent_accel: float = 1.0
    blind_margin: float = 1.5
    #: the fence: the mission's arena (x, y) and ceiling (max_altitude) widened by
    #: ``fence_margin`` (m); a vehicle past it in take-off or hold lands where it is
    fence: bool = True
    fence_margin: float = 1.0
    #: tumble: tilted past ``tumble_tilt`` (rad, from level) for ``tumble_time`` s in flight,
    #: the vehicle is lost: the core stops the motors and the sequence disarms (forced)
    tumble: bool = True
    #: battery: the autopilot's warning at critical or worse (PX4's BAT_CRIT_THR) lands the
    #: vehicle from take-off or hold and refuses a take-off
    battery: bool = True
    tumble_tilt: float = math.radians(60.0)
    tumble_time: float = 0.3
    #: ground contact: in hold (or a take-off risen 10 cm), below 10 cm with the z reference
    #: well above for ``ground_contact_time`` s, the vehicle came down without landing (a lost
    #: motor, a collision): the core stops the motors and the sequence disarms (forced); a fall
    #: in a landing is a crash too (companion.core.flight, FlightCore._down)
    ground_contact: bool = True
    ground_contact_time: float = 1.0

    def validate(self, prefix: str = "failsafe") -> None:
        for name in (
            "mocap_timeout",
            "attitude_timeout",
            "blind_descent_rate",
            "blind_descent_accel",
            "blind_margin",
            "fence_margin",
            "tumble_tilt",
            "tumble_time",
            "ground_contact_time",
        ):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ConfigError(f"{prefix}.{name}", f"must be > 0, got {v}")
        check_upper_limits(prefix, self, FAILSAFE_LIMITS)
        if self.tumble_time < TUMBLE_TIME_MIN:
            raise ConfigError(f"{prefix}.tumble_time", f"must be at least {TUMBLE_TIME_MIN} s (a "
                              f"few control cycles), got {self.tumble_time}")  # fmt: skip
        if self.ground_contact_time < TUMBLE_TIME_MIN:
            raise ConfigError(f"{prefix}.ground_contact_time", f"must be at least "
                              f"{TUMBLE_TIME_MIN} s, got {self.ground_contact_time}")  # fmt: skip


@dataclass(frozen=True)
class FlightConfig:
    estimate: RotorEstimate = DEFAULT_ESTIMATE
    control: ControlConfig = field(default_factory=ControlConfig)
    mission: MissionConfig = field(default_factory=MissionConfig)
    failsafe: FailsafeConfig = field(default_factory=FailsafeConfig)
    spinup: SpinUpConfig = field(default_factory=SpinUpConfig)

    def validate(self) -> FlightConfig:
        self.estimate.validate("estimate")
        self.control.validate("control")
        self.mission.validate("mission")
        self.failsafe.validate("failsafe")
        self._check_tumble_tilt()
        self.spinup.validate("spinup")
        return self

    def _check_tumble_tilt(self) -> None:
        """The tumble threshold clear of every tilt the outer loops may command (10 deg)."""
        lateral, tracking = self.control.lateral, self.control.tracking
        commanded = tracking.tilt_max if tracking.enabled else lateral.tilt_max
        if self.failsafe.tumble and self.failsafe.tumble_tilt < commanded + TUMBLE_CLEARANCE:
            raise ConfigError(
                "failsafe.tumble_tilt",
                f"{math.degrees(self.failsafe.tumble_tilt):.1f} deg is within "
                f"{math.degrees(TUMBLE_CLEARANCE):.0f} deg of the commanded tilt limit "
                f"({math.degrees(commanded):.1f} deg, control."
                f"{'tracking' if tracking.enabled else 'lateral'}.tilt_max)",
            )


def flight_config_from_mapping(data: dict[str, Any]) -> FlightConfig:
    """A validated FlightConfig from a TOML-like mapping (errors name the key)."""
    return from_mapping(FlightConfig, expand_estimate(data)).validate()
