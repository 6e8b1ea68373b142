"""The campaign's scenarios, as data: vehicles, events, set-points, trajectories, windows.

Every scenario flies with the default sensor noise and latency (:class:`sitl.plant.sensors.
SensorConfig`: attitude 0.2 deg, gyro 0.02 rad/s + bias, 4 ms; mocap 0.5 mm, 10 ms) and the
default flight configuration built from the vehicle's crude estimate (eq. 4).  Take-off is at
0.5 s to z_d = 0.8 m.  When adaptation is on (controller "adaptive" only): at 23 s in the paper's
hover (as in Sec. IV-B), otherwise from take-off -- :class:`~companion.core.flight.FlightCore`
adapts only while airborne, so it learns from lift-off on.  Faults, steps and trajectories start
well after convergence (30-35 s).

Every scenario flies the default mission (:class:`~companion.core.config.MissionConfig`), with
the fence, the tumble and the ground-contact failsafe off (:data:`BARE_FAILSAFES`: a vehicle that
strays, tumbles or comes down is measured, or counted lost).  On the
strongly mismatched random vehicles the torque imbalance tips the vehicle while its CM is still
within millimetres of the ground, so when adaptation is enabled it runs from the start of the
take-off (the lateral law waits for ``airborne_altitude``, 3 cm); gating adaptation at an
altitude instead loses some of the random quads (docs/campaign.md).

:func:`campaign_scenarios` lists them; ``quick=True`` gives a small version of every one.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from functools import lru_cache

from companion.core.config import ControlConfig, FailsafeConfig, FlightConfig, MissionConfig
from companion.core.flight import Vec3
from companion.core.trajectory import Circle, FigureEight, Trajectory, minimum_snap
from lab.metrics import MetricWindow
from sitl.plant.dynamics import Aerodynamics, Multirotor
from sitl.plant.vehicle import VehicleParams, load_vehicle, random_vehicle
from sitl.plant.wind import WindConfig
from sitl.simulate import Action, Scenario

CONTROLLERS = ("adaptive", "nominal", "oracle", "pid", "indi")
#: the outer loops a flight can fly: the paper's lateral PD (Sec. III-C) or the trajectory-grade
#: loop (:class:`companion.core.lateral.TrackingLaw`)
OUTER_LOOPS = ("paper", "tracking")
#: the controllers of a hover scenario: every inner law behind the paper's lateral PD
HOVER_VARIANTS = tuple((c, "paper") for c in CONTROLLERS)
#: the inner laws flown behind the tracking loop too: every one but the unadapted law
_TRACKED_LAWS = tuple(c for c in CONTROLLERS if c != "nominal")
#: the controllers of a trajectory scenario: adaptive, oracle, PID and INDI behind both outer loops
TRAJECTORY_VARIANTS = tuple((c, o) for c in _TRACKED_LAWS for o in OUTER_LOOPS)
#: the trajectory-grade loop behind each of them (added to a hover scenario's variants)
_TRACKED = tuple((c, "tracking") for c in _TRACKED_LAWS)
TAKEOFF_AT = 0.5
#: the campaign's wind: 3 m/s from the south-east (the air moves north-west), MIL-F-8785C
#: low-altitude Dryden gusts for a 3 m/s wind at 20 ft (sigma_u = 0.59 m/s at 1 m), seeded
#: per flight (every controller meets the same gusts)
CAMPAIGN_WIND = WindConfig(
    mean=(3.0 / math.sqrt(2.0), 3.0 / math.sqrt(2.0), 0.0), w20=3.0, seed=100
)


@lru_cache(maxsize=16)
def _preset(name: str) -> VehicleParams:
    return load_vehicle(name)


_PRESET_FOR_N = {4: "quad", 6: "hexa", 8: "octa"}


@dataclass(frozen=True)
class VehicleSpec:
    """A vehicle by recipe: a preset, a seeded random vehicle, or an underpowered one.

    ``thrust_to_weight`` (if set) rescales every true k so the vehicle has that thrust-to-weight
    ratio; the estimate (what the user believes) is left alone.
    """

    preset: str = "paper"
    random_seed: int | None = None
    n_rotors: int = 4
    thrust_to_weight: float | None = None

    @property
    def label(self) -> str:
        if self.random_seed is not None:
            return f"random{self.n_rotors}-{self.random_seed}"
        tw = f"-tw{self.thrust_to_weight:g}" if self.thrust_to_weight else ""
        return f"{self.preset}{tw}"

    def build(self) -> VehicleParams:
        if self.random_seed is not None:
            base = _preset(_PRESET_FOR_N[self.n_rotors])
            v = random_vehicle(self.random_seed, self.n_rotors, base)
        else:
            v = _preset(self.preset)
        if self.thrust_to_weight is not None:
            f = self.thrust_to_weight / v.thrust_to_weight()
            v = replace(v, name=self.label, k=tuple(k * f for k in v.k)).validate()
        return v


@dataclass(frozen=True)
class PlantEvent:
    """A payload attached (``payload``) or a motor degraded (``motor``) at time ``t``.

    payload: ``mass_fraction`` of the vehicle's mass as a point mass at ``offset`` (body FLU from
    the frame centre); motor: rotor ``rotor`` keeps ``thrust_scale`` of its thrust and torque.
    """

    t: float
    kind: str
    mass_fraction: float = 0.3
    offset: Vec3 = (0.05, 0.03, -0.06)
    rotor: int = 0
    thrust_scale: float = 0.7

    def apply(self, plant: Multirotor) -> None:
        if self.kind == "payload":
            plant.add_payload(self.mass_fraction * plant.params.mass, self.offset)
        elif self.kind == "motor":
            plant.set_rotor_thrust_scale(self.rotor, self.thrust_scale)
        else:
            raise ValueError(f"unknown plant event {self.kind!r}")


@dataclass(frozen=True)
class ScenarioSpec:
    """One campaign scenario: which flights, what happens when, where metrics are taken.

    ``flights`` pairs a vehicle with a sensor-noise seed.  ``window`` = (t0, t1) for RMS / max;
    ``settle_from`` the event settling is timed from (None: not meaningful, e.g. a trajectory).
    ``batch``: hover-only scenarios that the vectorized :mod:`lab.batch` path can fly.
    ``variants``: the (controller, outer loop) pairs flown (:data:`HOVER_VARIANTS`,
    :data:`TRAJECTORY_VARIANTS`); ``aero``: rotor drag and wind in the plant.
    """

    name: str
    description: str
    flights: tuple[tuple[VehicleSpec, int], ...]
    duration: float
    t_on: float
    window: tuple[float, float]
    settle_from: float | None
    setpoints: tuple[tuple[float, Vec3], ...] = ()
    events: tuple[PlantEvent, ...] = ()
    trajectory: tuple[float, Trajectory] | None = None
    batch: bool = False
    long_flight: bool = False
    mission: MissionConfig = MissionConfig()
    yaw_source: str = "integrated"
    control: ControlConfig = ControlConfig()
    #: rotor drag and wind in the plant (None: still air, no rotor drag)
    aero: Aerodynamics | None = None
    variants: tuple[tuple[str, str], ...] = HOVER_VARIANTS

    def plant_aero(self, seed: int) -> Aerodynamics | None:
        """The aerodynamics of the flight with sensor seed ``seed``: the wind's gusts are seeded
        by the scenario's wind seed plus ``seed`` (every controller meets the same gusts)."""
        if self.aero is None or self.aero.wind is None:
            return self.aero
        wind = replace(self.aero.wind, seed=self.aero.wind.seed + seed)
        return replace(self.aero, wind=wind)

    def flight_config(self, vehicle: VehicleParams, outer: str = "paper") -> FlightConfig:
        """This scenario's gains and limits (default: the defaults), the vehicle's crude
        estimate, this scenario's mission; ``outer`` "tracking" enables the trajectory-grade
        outer loop, "paper" flies the paper's lateral PD."""
        if outer not in OUTER_LOOPS:
            raise ValueError(f"unknown outer loop {outer!r}; one of {OUTER_LOOPS}")
        tracking = replace(self.control.tracking, enabled=outer == "tracking")
        control = replace(self.control, yaw_source=self.yaw_source, tracking=tracking)
        return FlightConfig(
            estimate=vehicle.estimate,
            control=control,
            mission=self.mission,
            failsafe=BARE_FAILSAFES,
        ).validate()

    def scenario(self, controller: str) -> Scenario:
        """The :class:`sitl.simulate.Scenario` this controller flies."""
        actions = [Action(TAKEOFF_AT, "takeoff")]
        if controller == "adaptive":
            actions.append(Action(self.t_on, "adaptation", True))
        actions += [Action(t, "setpoint", p) for t, p in self.setpoints]
        actions += [Action(e.t, "plant", e.apply) for e in self.events]
        if self.trajectory is not None:
            actions.append(Action(self.trajectory[0], "trajectory", self.trajectory[1]))
        return Scenario(self.duration, tuple(actions))

    def metric_window(self) -> MetricWindow:
        t0, t1 = self.window
        return MetricWindow(t0, t1, math.inf if self.settle_from is None else self.settle_from)


#: the campaign measures the control laws: a vehicle that strays, tumbles or comes down is
#: measured (or counted lost), not landed by the fence nor stopped by the tumble or the
#: ground-contact failsafe
BARE_FAILSAFES = FailsafeConfig(fence=False, tumble=False, ground_contact=False)


def _fault_vehicles(quick: bool) -> tuple[tuple[VehicleSpec, int], ...]:
    paper = ((VehicleSpec("paper"), 1),)
    if quick:
        return paper
    return (
        *paper,
        (VehicleSpec("paper"), 2),
        (VehicleSpec(random_seed=101, n_rotors=4), 101),
        (VehicleSpec(random_seed=102, n_rotors=6), 102),
        (VehicleSpec(random_seed=103, n_rotors=8), 103),
    )


def campaign_scenarios(quick: bool = False, random_count: int | None = None) -> list[ScenarioSpec]:
    """Every scenario of the campaign (``quick``: fewer flights, a 5-minute 'long' flight)."""
    on = TAKEOFF_AT
    n_random = random_count or (4 if quick else 100)
    seeds = (1,) if quick else (1, 2, 3)
    faults = _fault_vehicles(quick)
    long_s = 300.0 if quick else 3600.0
    specs = [
        ScenarioSpec(
            "paper_hover",
            "the paper's hover (Sec. IV-B): paper vehicle, 75 s, adaptation on at 23 s",
            tuple((VehicleSpec("paper"), s) for s in seeds),
            75.0,
            23.0,
            (55.0, 75.0),
            23.0,
            mission=MissionConfig(),
            variants=HOVER_VARIANTS + _TRACKED,
        ),  # fmt: skip
    ]
    for n in (4, 6, 8):
        specs.append(
            ScenarioSpec(
                f"random_hover_{n}",
                f"hover on {n_random} random {n}-rotor vehicles (mass, k +-30 %, b +-50 %, arms, "
                "CM, inertia products), metrics over the last 20 s",
                tuple((VehicleSpec(random_seed=i, n_rotors=n), i) for i in range(1, n_random + 1)),
                75.0,
                on,
                (55.0, 75.0),
                on,
                batch=True,
            )
        )
    specs += [
        ScenarioSpec(
            "payload",
            "+30 % mass at (5, 3, -6) cm attached at 35 s; metrics 35-60 s",
            faults,
            60.0,
            on,
            (35.0, 60.0),
            35.0,
            events=(PlantEvent(35.0, "payload"),),
        ),
        ScenarioSpec(
            "motor_fault",
            "rotor 1 loses 30 % of its thrust (and torque) at 35 s; metrics 35-60 s",
            faults,
            60.0,
            on,
            (35.0, 60.0),
            35.0,
            events=(PlantEvent(35.0, "motor"),),
        ),
        ScenarioSpec(
            "setpoint_step",
            "set-point step (0, 0, 0.8) -> (0.6, -0.4, 1.2) m at 30 s; metrics 30-50 s",
            faults,
            50.0,
            on,
            (30.0, 50.0),
            30.0,
            setpoints=((30.0, (0.6, -0.4, 1.2)),),
        ),
        ScenarioSpec(
            "figure8",
            "figure-8, 1.6 x 0.8 m, 3 laps in 30 s (up to 0.8 m/s, 0.8 m/s^2) from 20 s, "
            "still air, no rotor drag",
            faults,
            55.0,
            on,
            (20.0, 50.0),
            None,
            trajectory=(20.0, FigureEight()),
            variants=HOVER_VARIANTS + _TRACKED,
        ),  # fmt: skip
        *trajectory_scenarios(faults),
        ScenarioSpec(
            "long_flight",
            f"{long_s / 60:.0f}-minute hover of the paper vehicle: A_hat bounded, no drift, "
            "memory flat; metrics over the last 20 % of the flight; heading from the attitude "
            "estimate (integrated yaw drifts with the gyro bias: 0.001 rad/s turns the lateral "
            "law's frame 40 deg in 11 min and every controller leaves the arena)",
            ((VehicleSpec("paper"), 7),),
            long_s,
            23.0,
            (0.8 * long_s, long_s),
            None,
            long_flight=True,
            yaw_source="attitude",
        ),
        ScenarioSpec(
            "underpowered",
            "thrust-to-weight 0.9 quad: cannot hover, must be a failure for every controller",
            ((VehicleSpec("quad", thrust_to_weight=0.9), 1),),
            20.0,
            on,
            (10.0, 20.0),
            None,
        ),
    ]
    return specs


#: when the trajectory scenarios start their trajectory (s): after take-off and convergence
TRAJECTORY_AT = 12.0
#: the campaign's minimum-snap waypoints (relative to the hover point, m): a 3-D loop
WAYPOINTS = ((0.0, 0.0, 0.0), (0.8, 0.0, 0.3), (0.8, 0.8, 0.5), (-0.4, 0.8, 0.2), (-0.4, -0.4, 0.0),
             (0.0, 0.0, 0.0))  # fmt: skip


def trajectory_scenarios(
    flights: tuple[tuple[VehicleSpec, int], ...],
) -> list[ScenarioSpec]:
    """The trajectory rows, all with rotor drag in the plant: figure-8 (the campaign's and a
    fast one), circle and minimum-snap waypoints, the figure-8 and circle also in the
    campaign's gusty wind, and a payload attached during a figure-8; metrics over the
    trajectory (:data:`TRAJECTORY_AT` s on)."""
    t0 = TRAJECTORY_AT
    drag = Aerodynamics()
    wind = Aerodynamics(wind=CAMPAIGN_WIND)
    f8, fast = FigureEight(), FigureEight(duration=24.0, a=1.5, b=0.75, laps=3)
    circle = Circle(duration=20.0, radius=0.6, laps=2)
    snap = minimum_snap(WAYPOINTS, speed=0.4)
    wind_text = "3 m/s wind with Dryden gusts (W20 3 m/s)"

    def spec(name, text, traj, aero, events=()):
        return ScenarioSpec(
            name, text, flights, t0 + traj.duration + 3.0, TAKEOFF_AT, (t0, t0 + traj.duration),
            None, events=events, trajectory=(t0, traj), aero=aero,
            variants=TRAJECTORY_VARIANTS,
        )  # fmt: skip

    return [
        spec("figure8_drag", "the campaign's figure-8 with rotor drag, still air", f8, drag),
        spec("figure8_wind", f"the campaign's figure-8 with rotor drag in a {wind_text}", f8,
             wind),
        spec("figure8_fast", "fast figure-8, 3 x 1.5 m, 3 laps in 24 s (up to 1.9 m/s, "
             "2.5 m/s^2), rotor drag", fast, drag),
        spec("figure8_payload", "the campaign's figure-8 with rotor drag; +30 % mass at "
             "(5, 3, -6) cm attached 12 s into it", f8, drag, (PlantEvent(t0 + 12.0, "payload"),)),
        spec("circle_drag", "circle, r 0.6 m, 2 laps in 20 s (up to 0.45 m/s), rotor drag",
             circle, drag),
        spec("circle_wind", f"the circle with rotor drag in a {wind_text}", circle, wind),
        spec("waypoints_drag", "minimum-snap through 5 waypoints in 3-D (up to 1.5 x 1.2 x 0.5 "
             f"m, {snap.duration:.0f} s), rotor drag", snap, drag),
    ]  # fmt: skip


def scenario_by_name(name: str, quick: bool = False, random_count: int | None = None):
    for spec in campaign_scenarios(quick, random_count):
        if spec.name == name:
            return spec
    raise KeyError(name)
