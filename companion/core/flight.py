"""The flight core: sensors in, per-motor commands out, one call per control period.

This is everything the companion decides, as pure code over plain data (no sockets, no clocks):
the in-process simulation (:mod:`sitl.simulate`) and the MAVLink service (``companion run``)
feed it the same :class:`~companion.core.measurements.AttitudeSample` and
:class:`~companion.core.measurements.PositionSample` values and call :meth:`FlightCore.step` at the
control rate with the time of the cycle.

Per cycle: estimate beta = [z, phi, theta, psi] and its rate [z_dot, p, q, r] (beta_dot ~ omega
near hover, Sec. III-A); move the references; the lateral PD (Sec. III-C) gives phi_d, theta_d;
the adaptive law (eq. 6) gives u; c = sqrt(u).  With ``control.tracking`` enabled the
trajectory-grade outer loop (:class:`~companion.core.lateral.TrackingLaw`) replaces the lateral PD:
it gives phi_d, theta_d with their rate and acceleration references (eq. 6's beta_dot_d and
beta_dd_d for the attitude axes, from the reference's jerk and snap) and a thrust feed-forward
for the z channel.

Modes and failsafes (each tested):

* ``idle`` / ``landed`` -- on the ground, motors stopped (commands 0), nothing adapts.
* ``takeoff`` -> ``hold`` -- the z reference climbs to the target at ``climb_rate``; ``hold``
  begins once the reference is there and the *estimated* altitude is within
  :data:`REACHED_TOLERANCE` of the target ("reached z"), or, for a vehicle that settles short of
  it (an unadapted model hovers low), once it has stayed within :data:`SETTLED_BAND` for
  :data:`SETTLED_TIME` s with the reference there ("holding ... below the target").  When
  adaptation is enabled it runs from the start of the take-off (on the ground the attitude
  errors are zero, so only the thrust row learns); the lateral law waits for
  ``airborne_altitude``.
* ``land`` -- the z reference descends at ``descent_rate``; touchdown -> ``landed``.
* fence (``failsafe.fence``) -- in ``takeoff`` or ``hold`` with the position outside the
  mission's arena or above its ceiling by more than ``failsafe.fence_margin``: ``land`` where
  the vehicle is (the trajectory, if any, ends); a take-off outside the fence is refused.
* battery (``failsafe.battery``) -- the autopilot's battery warning (:meth:`FlightCore.on_battery`)
  at critical or worse in ``takeoff`` or ``hold``: ``land``; a take-off is refused.
* tumble (``failsafe.tumble``) -- in flight, tilted past ``failsafe.tumble_tilt`` (60 deg) for
  ``tumble_time`` (0.3 s) of the last :data:`TUMBLE_WINDOW` (2 s): the vehicle is lost, the
  motors stop (``idle``) and :attr:`FlightCore.crash` says why; the sequence disarms, forced in
  the air.
* ground contact (``failsafe.ground_contact``) -- in ``hold`` (or ``takeoff`` once 10 cm up),
  below :data:`GROUND_CONTACT_RISE` (10 cm) with the z reference well above the hold's steady
  offset for ``ground_contact_time`` (1 s): the vehicle came down without a landing (lost
  motors that left it level, bouncing or skidding; a collision) and pushes at the floor; the
  motors stop (``idle``), :attr:`FlightCore.crash` says why, and the sequence disarms as after
  a tumble.  Within that offset and still below ``airborne_altitude`` (an unadapted model sent
  to a set-point below its offset) it is ``landed``: no hover there, where the lateral law does
  not act.  In ``land`` the same still-below rule ends the landing of a vehicle whose mocap
  reads a few mm above the touchdown height, and a descent :data:`FALL_MARGIN` faster than the
  landing's makes its touchdown a crash.
* ``blind_descent`` -- mocap stale in flight: attitude held level on the IMU (at the roll and
  pitch set-points that last kept the vehicle still, so an unadapted bias does not drift it);
  the z channel flies an open-loop descent profile (accelerate to ``blind_descent_rate``, then
  constant rate) on top of the z command that last held the vehicle at constant altitude, and
  stops the motors once the dead-reckoned altitude is below ground plus a margin.  Adaptation
  is frozen.  Mocap back -> ``land``.
* trajectory -- in ``hold``, :meth:`FlightCore.follow` flies a time-varying reference (e.g. a
  figure-8) with its feed-forward velocity and acceleration (and jerk and snap for the tracking
  loop) instead of the filtered set-point, once it is checked against the mission's limits; at
  its end the vehicle holds the last point; leaving ``hold`` (a failsafe, a landing) ends it.
* attitude stale -- :meth:`FlightCore.step` returns ``stream=False``: the caller must stop the
  setpoint stream so that the autopilot's own offboard-loss failsafe takes over.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field
from enum import StrEnum
from typing import Protocol

import numpy as np

from companion.core.adaptive import AdaptiveController, ControlOutput
from companion.core.config import FlightConfig
from companion.core.constants import G
from companion.core.dynamic_matrix import nominal_matrix
from companion.core.estimator import PositionFilter, YawIntegrator
from companion.core.frames import wrap_pi
from companion.core.lateral import LateralTarget, TrackingLaw, attitude_setpoint
from companion.core.measurements import (
    BATTERY_CRITICAL,
    BATTERY_OK,
    AttitudeSample,
    BatterySample,
    PositionSample,
)
from companion.core.spinup import AXES, LiftOffCheck, SpinUpVerdict
from companion.core.trajectory import (
    ANCHOR_TOLERANCE,
    ReferenceAxis,
    Trajectory,
    check_limits,
    jet_of,
    max_tilt_accel,
)

MAX_RATE = 50.0  # rad/s: anything faster is not a real attitude sample
HALF_PI = 0.5 * math.pi
#: the horizontal position reference counts as moving above this speed (m/s) or acceleration
#: (m/s^2), and for MOVING_HOLD s after (the adaptive law's gain schedule is off meanwhile)
MOVING_SPEED = 0.01
MOVING_ACCEL = 0.05
MOVING_HOLD = 1.0
#: the take-off reached its altitude: the estimate within this of the target (m)
REACHED_TOLERANCE = 0.05
#: or the reference there and the estimate settled: within a SETTLED_BAND (m) for SETTLED_TIME (s)
SETTLED_TIME = 1.5
#: m, the ground-contact failsafe judges a take-off once the vehicle has risen this high in it
GROUND_CONTACT_RISE = 0.1
#: m/s, the vertical speed under which the hold's steady z offset is learnt (a slow sink to
#: the floor must not become the offset); it moves at most GROUND_CONTACT_MARGIN past the first
HOLD_OFFSET_STILL = 0.05
#: m/s, how much faster than the landing's descent a vehicle must come down to have fallen
FALL_MARGIN = 1.0
#: s, the window over which the tumble failsafe adds up the time tilted past tumble_tilt
TUMBLE_WINDOW = 2.0
#: m, how far the z reference must be above a vehicle on the ground, beyond the steady offset
#: it held altitude with (an unadapted model hovers low), for a ground contact to be a fall
GROUND_CONTACT_MARGIN = 0.1
SETTLED_BAND = 0.10


def _since(since: float | None, t: float, holds: bool) -> float | None:
    """When a condition that ``holds`` at ``t`` began (``since``, or ``t`` now); None when it
    does not hold."""
    if not holds:
        return None
    return t if since is None else since


def fence_breach(config: FlightConfig, pos) -> str | None:
    """How the position ``pos`` (x, y, z, m) is past the fence (the mission's arena and
    ceiling widened by ``failsafe.fence_margin``), or None inside it (or with the fence off)."""
    m, fs = config.mission, config.failsafe
    if not fs.fence:
        return None
    margin = fs.fence_margin
    for name, p, (lo, hi) in (("x", pos[0], m.arena_x), ("y", pos[1], m.arena_y)):
        if not lo - margin <= p <= hi + margin:
            return (f"{name} = {p:.2f} m, outside arena_{name} [{lo:g}, {hi:g}] m by more "
                    f"than {margin:g} m")  # fmt: skip
    if pos[2] > m.max_altitude + margin:
        return f"z = {pos[2]:.2f} m, above max_altitude {m.max_altitude:g} m + {margin:g} m"
    return None


class Mode(StrEnum):
    IDLE = "idle"
    TAKEOFF = "takeoff"
    HOLD = "hold"
    LAND = "land"
    BLIND_DESCENT = "blind_descent"
    LANDED = "landed"


FLYING = (Mode.TAKEOFF, Mode.HOLD, Mode.LAND, Mode.BLIND_DESCENT)


@dataclass(frozen=True, slots=True)
class Event:
    t: float
    kind: str
    detail: str


@dataclass(slots=True)
class CycleOutput:
    """What one control cycle decided, and the state it decided it from (for logs)."""

    t: float
    mode: Mode
    stream: bool  # False: stop the setpoint stream (attitude stale)
    c: tuple[float, ...]
    u: tuple[float, ...]
    beta: tuple[float, float, float, float]
    beta_d: tuple[float, float, float, float]
    e: tuple[float, float, float, float]
    e_dot: tuple[float, float, float, float]
    s: tuple[float, float, float, float]
    v_prime: float
    adapting: bool
    saturated: bool
    position: tuple[float, float, float]
    velocity: tuple[float, float, float]
    position_d: tuple[float, float, float]


ZERO4 = (0.0, 0.0, 0.0, 0.0)


def _compensates_tilt(controller) -> bool:
    """Whether the inner controller divides its thrust by the measured tilt itself (the
    adaptive law's ``robustness.tilt_compensation``, the PID baseline's own), so the tracking
    loop's thrust feed-forward must not be added on top."""
    robust = getattr(controller, "robust", None)
    if robust is not None:
        return bool(robust.tilt_compensation)
    return bool(getattr(controller, "tilt_compensated", False))


class AttitudeAltitudeController(Protocol):
    """What the core needs from the inner controller (eq. 6 here; baselines in the campaign).

    ``update`` maps the tracking error of beta = [z, phi, theta, psi], its rate and the desired
    acceleration to the applied per-motor command; ``a_hat`` is the current model estimate
    (a baseline returns its fixed model), ``a_hat_flat`` the same row by row as plain floats.
    """

    a_hat: np.ndarray
    a_hat_flat: list[float]  # a_hat row by row, plain floats (logged every cycle)
    adapting: bool
    reference_moving: bool  # set each cycle: the horizontal position reference is moving

    def update(self, e, e_dot, beta_dd_d=..., tilt_cos: float = 1.0) -> ControlOutput: ...

    def reset(self, a_hat: np.ndarray | None = None) -> None: ...


Vec3 = tuple[float, float, float]


@dataclass
class FlightCore:
    """The companion's decisions, one :meth:`step` per control period.

    ``a0`` overrides the nominal matrix of eq. (4) (e.g. the true A for an oracle, or a learned
    estimate); ``controller`` replaces the adaptive law altogether (baselines).  ``config`` is
    taken as validated (:meth:`~companion.core.config.FlightConfig.validate`, the loader's).
    """

    config: FlightConfig = field(default_factory=FlightConfig)
    a0: np.ndarray | None = None
    controller: AttitudeAltitudeController | None = None

    def __post_init__(self) -> None:
        cfg = self.config
        self.a0 = nominal_matrix(cfg.estimate) if self.a0 is None else np.asarray(self.a0, float)
        self.n = self.a0.shape[1]
        self.dt = 1.0 / cfg.control.rate_hz
        if self.controller is None:
            self.controller = AdaptiveController(
                self.a0, cfg.control.gains, cfg.control.robustness, cfg.control.rate_hz
            )
        self.adaptation_enabled = cfg.control.adapt_from_start
        self.positions = PositionFilter()
        self.yaw = YawIntegrator()
        m = cfg.mission
        self._ref = [
            ReferenceAxis(m.reference_omega, m.horizontal_speed, m.reference_accel),
            ReferenceAxis(m.reference_omega, m.horizontal_speed, m.reference_accel),
            ReferenceAxis(m.reference_omega, m.climb_rate, m.reference_accel),
        ]
        self.target = [m.x, m.y, m.takeoff_altitude]
        self.psi_target = 0.0
        self.mode = Mode.IDLE
        self.attitude: AttitudeSample | None = None
        self.rejected_attitude = 0
        self.events: list[Event] = []
        self._attitude_stale = True
        self._blind: dict[str, float] = {}
        self._touchdown_since: float | None = None
        self._low_since: float | None = None  # in land: still below airborne_altitude since
        self._low_hold_since: float | None = None  # in hold: the same, within the hold's offset
        self._land_vz0: float | None = None  # m/s, the vertical speed the landing began with
        self._land_fall: float | None = None  # m/s, the fastest fall seen in the landing
        #: m, the z error (reference - estimate) this hold flew still with (its steady offset)
        self._hold_dz = self._hold_dz0 = 0.0
        self._risen = False  # the vehicle has been above GROUND_CONTACT_RISE in this flight
        self._settled: tuple[float, float, float] | None = None  # take-off: since, z min, max
        self._thrust_accel = G
        # what held the vehicle still lately: z command, roll and pitch set-points
        self._hover_v0 = G
        self._hover_att = [0.0, 0.0]
        self._hover_seen = False
        self._moving_until = -math.inf  # the horizontal reference moved until then (+ hold)
        self._trajectory: Trajectory | None = None
        self._traj_start = (0.0, [0.0, 0.0, 0.0])
        tracking = cfg.control.tracking
        self._tracking = TrackingLaw(tracking, self.dt) if tracking.enabled else None
        #: this cycle's feed-forward (acceleration, jerk, snap), each (x, y, z)
        self._ff: tuple[Vec3, Vec3, Vec3] = ((0.0,) * 3, (0.0,) * 3, (0.0,) * 3)
        self._liftoff: LiftOffCheck | None = None
        #: the failed lift-off check of the last take-off (the motors were stopped), else None
        self.liftoff_failure: SpinUpVerdict | None = None
        #: why the tumble or the ground-contact failsafe stopped the motors in the last
        #: flight (``"tumbled: ..."``, ``"down in hold: ..."``), else None
        self.crash: str | None = None
        #: the autopilot's newest battery state (None: none came)
        self.battery: BatterySample | None = None
        self._battery_worst = BATTERY_OK  # the worst level said so far
        self._tilted_since: float | None = None  # the last tilted sample's time, in a spell
        #: (time, tilted time added) of the tilted samples of the last TUMBLE_WINDOW s
        self._tilt_spells: deque[tuple[float, float]] = deque()
        self._grounded_since: float | None = None

    # -- inputs ------------------------------------------------------------------------------
    def on_attitude(self, sample: AttitudeSample) -> bool:
        """Accept one attitude sample; a non-finite, absurd or out-of-order one is counted."""
        t, phi, theta, p, q, r = sample.t, sample.phi, sample.theta, sample.p, sample.q, sample.r
        # one sum is finite only if every term is (NaN and infinity propagate); it runs 100x/s
        ok = math.isfinite(t + phi + theta + sample.psi + p + q + r)
        ok = ok and -math.pi <= phi <= math.pi and -HALF_PI <= theta <= HALF_PI
        ok = ok and -MAX_RATE <= p <= MAX_RATE and -MAX_RATE <= q <= MAX_RATE
        ok = ok and -MAX_RATE <= r <= MAX_RATE
        ok = ok and (self.attitude is None or t > self.attitude.t)
        if not ok:
            self.rejected_attitude += 1
            return False
        self.attitude = sample
        self.yaw.update(sample)
        return True

    def on_position(self, sample: PositionSample) -> bool:
        """Accept one mocap sample (see :class:`PositionFilter` for what is rejected); a
        re-acquisition after a persistent jump is logged as a ``mocap`` event."""
        positions = self.positions
        ok = positions.update(sample)
        if positions.event is not None:
            self._event(sample.t, "mocap", positions.event)
            positions.event = None
        return ok

    # -- commands ----------------------------------------------------------------------------
    def _event(self, t: float, kind: str, detail: str) -> None:
        self.events.append(Event(t, kind, detail))

    def _set_mode(self, t: float, mode: Mode, why: str) -> None:
        if mode is not self.mode:
            self._event(t, "mode", f"{self.mode.value} -> {mode.value}: {why}")
            self.mode = mode
            if mode is not Mode.HOLD:  # a trajectory is flown in hold only, never resumed
                self._end_trajectory(t, f"stopped: mode {mode.value}")
            if mode is Mode.LAND:
                self._land_vz0 = self._land_fall = None

    def sensors_ok(self, t: float) -> bool:
        fs = self.config.failsafe
        att_ok = self.attitude is not None and t - self.attitude.t <= fs.attitude_timeout
        return att_ok and self.positions.age(t) <= fs.mocap_timeout

    def takeoff(self, t: float, altitude: float | None = None) -> bool:
        """Climb to ``altitude`` (default: the mission's); refused without fresh sensors."""
        if self.mode not in (Mode.IDLE, Mode.LANDED) or not self.sensors_ok(t):
            self._event(t, "refused", f"takeoff refused in mode {self.mode.value}")
            return False
        (x, y, z), _ = self.positions.predict(t)
        why = self.takeoff_refusal(t, (x, y, z))
        if why is not None:
            self._event(t, "refused", f"takeoff refused: {why}")
            return False
        for axis, p in zip(self._ref, (x, y, z), strict=True):
            axis.reset(p)
        self._settled = None
        self.target = [x, y, self.config.mission.takeoff_altitude if altitude is None else altitude]
        self.yaw.reset(0.0)
        if self._tracking is not None:
            self._tracking.reset()
        self.psi_target = (
            0.0 if self.config.control.yaw_source == "integrated" else self.attitude.psi
        )
        self._set_mode(t, Mode.TAKEOFF, f"to z = {self.target[2]:.2f} m")
        cfg = self.config
        self.liftoff_failure = None
        self.crash = self._tilted_since = self._grounded_since = self._low_hold_since = None
        self._tilt_spells.clear()
        self._hold_dz = self._hold_dz0 = 0.0
        self._risen = False
        self._liftoff = (
            LiftOffCheck(self.a0, cfg.estimate.positions, cfg.control.rate_hz, cfg.spinup)
            if cfg.spinup.enabled
            else None
        )
        return True

    def land(self, t: float) -> None:
        if self.mode in (Mode.TAKEOFF, Mode.HOLD):
            self.target[2] = 0.0
            self._set_mode(t, Mode.LAND, "land commanded")

    def autopilot_landed(self, t: float, why: str) -> bool:
        """The autopilot detected the landing (and disarmed) while this core was bringing the
        vehicle down (``land`` or ``blind_descent``): that is a touchdown, so ``landed``.
        Returns False (and changes nothing) in any other mode."""
        if self.mode not in (Mode.LAND, Mode.BLIND_DESCENT):
            return False
        if self.mode is Mode.LAND:
            self._land(t, why)  # a fall in the landing stays a crash
        else:
            self._set_mode(t, Mode.LANDED, why)
        return True

    def stop_motors(self, t: float, why: str = "disarm commanded") -> None:
        """Motors to zero at once, whatever the mode (disarm / kill)."""
        self._set_mode(t, Mode.IDLE, why)

    def set_target(self, t: float, x: float, y: float, z: float) -> bool:
        """A new hover point; refused (with an event) outside the arena's height limit."""
        vals = (x, y, z)
        if not all(math.isfinite(v) for v in vals) or not (
            0.0 < z <= self.config.mission.max_altitude
        ):
            self._event(
                t, "refused", f"set-point {vals} outside (0, {self.config.mission.max_altitude}] m"
            )
            return False
        self.target = [float(x), float(y), float(z)]
        self._event(t, "setpoint", f"x={x:.2f} y={y:.2f} z={z:.2f}")
        return True

    def follow(self, t: float, trajectory: Trajectory | None) -> bool:
        """Fly ``trajectory`` from the current set-point, starting now (only in ``hold``).

        Refused (with an event naming the reason, :meth:`trajectory_refusal`) unless the core
        holds, the trajectory keeps the mission's limits (arena, altitudes, speed, the
        acceleration the outer loop's tilt limit allows) and, for an absolute trajectory, the
        set-point is at its first point.  ``None`` stops a trajectory in progress; the vehicle
        then holds where its reference is.
        """
        if trajectory is None:
            self._end_trajectory(t, "stopped")
            return True
        why = self.trajectory_refusal(trajectory)
        if why is not None:
            self._event(t, "refused", f"trajectory refused: {why}")
            return False
        anchor = getattr(trajectory, "anchor", None)
        origin = list(self.target) if anchor is None else [float(a) for a in anchor]
        self._trajectory = trajectory
        self._traj_start = (t, origin)
        self._event(t, "trajectory", f"started, {trajectory.duration:.1f} s")
        return True

    def trajectory_refusal(self, trajectory: Trajectory) -> str | None:
        """Why :meth:`follow` would refuse ``trajectory`` now, or None."""
        if self.mode is not Mode.HOLD:
            return f"mode {self.mode.value} (trajectories start in hold)"
        if self._trajectory is not None:
            return "a trajectory is running: stop it first (the vehicle then holds where it is)"
        m = self.config.mission
        anchor = getattr(trajectory, "anchor", None)
        origin = self.target if anchor is None else anchor
        if anchor is not None:
            gap = math.dist(self.target, anchor)
            if gap > ANCHOR_TOLERANCE:
                a = ", ".join(f"{x:.2f}" for x in anchor)
                return f"it starts at ({a}), {gap:.2f} m from the set-point: fly there first"
        tracking, lateral = self.config.control.tracking, self.config.control.lateral
        if tracking.enabled:
            max_accel = max_tilt_accel(tracking.tilt_max)
        else:  # the paper's PD limits the acceleration it maps to an angle (lateral.py)
            max_accel = G * (math.sin(lateral.tilt_max) if lateral.full_form else lateral.tilt_max)
        return check_limits(
            trajectory,
            origin,
            arena_x=m.arena_x,
            arena_y=m.arena_y,
            z_range=(m.min_altitude, m.max_altitude),
            max_speed=m.max_speed,
            max_accel=max_accel,
            max_accel_z=m.max_vertical_accel,
        )

    @property
    def following(self) -> bool:
        """True while a trajectory is flown."""
        return self._trajectory is not None

    def _end_trajectory(self, t: float, why: str) -> None:
        if self._trajectory is not None:
            self._trajectory = None
            self.target[0], self.target[1] = self._ref[0].p, self._ref[1].p
            self._event(t, "trajectory", why)

    def _references(self, t: float) -> list[tuple[float, float, float]]:
        """(position, velocity, acceleration) references for x, y, z this cycle."""
        if self._trajectory is not None and self.mode is not Mode.HOLD:
            self._end_trajectory(t, f"stopped: mode {self.mode.value}")
        traj = self._trajectory
        if traj is None:
            m, zref = self.config.mission, self._ref[2]
            zref.v_max = m.climb_rate if self.target[2] >= zref.p else m.descent_rate
            (rx, ry, _), (tx, ty, tz), dt = self._ref, self.target, self.dt
            refs = [rx.step(tx, dt), ry.step(ty, dt), zref.step(tz, dt)]
            if self._tracking is not None:
                zero = (0.0, 0.0, 0.0)
                self._ff = ((refs[0][2], refs[1][2], refs[2][2]), zero, zero)
            return refs
        t0, origin = self._traj_start
        tau = min(t - t0, traj.duration)
        p, v, a, j, s = jet_of(traj, tau)
        self._ff = (a, j, s)
        refs = [(o + pi, vi, ai) for o, pi, vi, ai in zip(origin, p, v, a, strict=True)]
        for axis, (pp, vv, aa) in zip(self._ref, refs, strict=True):
            axis.p, axis.v, axis.a = pp, vv, aa  # the filters continue from here afterwards
        if tau >= traj.duration:
            self.target = [r[0] for r in refs]
            self._end_trajectory(t, "complete")
        return refs

    def set_adaptation(self, t: float, on: bool) -> None:
        if on != self.adaptation_enabled:
            self.adaptation_enabled = on
            self._event(t, "adaptation", "enabled" if on else "disabled")

    def reset_adaptation(self, t: float, a_hat: np.ndarray | None = None) -> None:
        self.controller.reset(a_hat)
        self._event(t, "adaptation", "reset to nominal" if a_hat is None else "loaded estimate")

    # -- the cycle -----------------------------------------------------------------------------
    def step(self, t: float) -> CycleOutput:
        cfg = self.config
        att = self.attitude
        if att is None or t - att.t > cfg.failsafe.attitude_timeout:
            if not self._attitude_stale:
                self._event(t, "failsafe", "attitude stale: setpoint stream stopped")
                self._attitude_stale = True
            self._tilted_since = None  # a tumble is judged on attitudes that keep coming
            return self._no_output(t)
        if self._attitude_stale:
            self._attitude_stale = False
            self._event(t, "health", "attitude fresh")
        pos, vel = self.positions.predict(t)
        mocap_ok = self.positions.age(t) <= cfg.failsafe.mocap_timeout
        if self.mode in (Mode.TAKEOFF, Mode.HOLD, Mode.LAND) and not mocap_ok:
            self._enter_blind_descent(t, pos, vel)
        elif self.mode in (Mode.TAKEOFF, Mode.HOLD):
            self._check_fence(t, pos)
            self._check_battery(t)
        elif self.mode is Mode.BLIND_DESCENT and mocap_ok:
            self.target[2] = 0.0
            self._set_mode(t, Mode.LAND, "mocap restored")
        psi = self.yaw.psi if cfg.control.yaw_source == "integrated" else att.psi
        beta = (pos[2], att.phi, att.theta, psi)
        if self.mode in FLYING and (self._tumbled(t, att) or self._down(t, pos, vel)):
            return self._idle_output(t, beta, pos, vel)
        if self.mode in (Mode.IDLE, Mode.LANDED):
            return self._idle_output(t, beta, pos, vel)
        if self.mode is Mode.BLIND_DESCENT:
            return self._blind_cycle(t, beta, pos, vel, att)
        return self._check_liftoff(t, self._tracking_cycle(t, beta, pos, vel, att), att)

    def _tumbled(self, t: float, att: AttitudeSample) -> bool:
        """The tumble failsafe: tilted past ``failsafe.tumble_tilt`` for ``tumble_time`` s in
        flight -- counted over the last :data:`TUMBLE_WINDOW` s, so that a vehicle that flips
        again and again (a lost motor, hopping over the floor) is caught as one that stays
        over -- the vehicle is lost: the motors stop (mode ``idle``) and :attr:`crash` says
        why.  Time is counted between consecutive tilted samples only (an attitude outage adds
        none).  True on the cycle it acts."""
        fs = self.config.failsafe
        tilt = math.acos(max(-1.0, min(1.0, math.cos(att.phi) * math.cos(att.theta))))
        spells = self._tilt_spells
        while spells and spells[0][0] < t - TUMBLE_WINDOW:
            spells.popleft()
        if not fs.tumble or tilt <= fs.tumble_tilt:
            self._tilted_since = None
            return False
        if self._tilted_since is not None:
            spells.append((t, t - self._tilted_since))
        self._tilted_since = t
        tilted = sum(d for _, d in spells)
        if tilted < fs.tumble_time - 1e-9:
            return False
        self._crashed(t, "tumbled", f"tilted {math.degrees(tilt):.0f} deg, past failsafe."
                      f"tumble_tilt {math.degrees(fs.tumble_tilt):.0f} deg, for {tilted:.2f} s "
                      f"of the last {TUMBLE_WINDOW:g} s")  # fmt: skip
        return True

    def _crashed(self, t: float, what: str, how: str) -> None:
        """A crash failsafe acts: the motors stop (mode ``idle``), :attr:`crash` is
        ``"{what}: {how}"``, and an event says so."""
        self.crash = f"{what}: {how}"
        self._event(t, "failsafe", f"{self.crash}: motors stopped")
        self.stop_motors(t, f"{what}: motors stopped")

    def _down(self, t: float, pos, vel) -> bool:
        """The ground-contact failsafe, in ``hold`` or in a ``takeoff`` the vehicle has risen
        above :data:`GROUND_CONTACT_RISE` in, for ``ground_contact_time`` s:

        * below :data:`GROUND_CONTACT_RISE` with the z reference above it by more than the
          steady offset the hold flew with plus :data:`GROUND_CONTACT_MARGIN`, whether still,
          skidding or bouncing: the vehicle fell; the motors stop (mode ``idle``) and
          :attr:`crash` says why;
        * otherwise, in hold, below ``airborne_altitude`` and still (vertical speed under
          0.1 m/s): an unadapted model holding its reference low, down at the ground, where
          the lateral law does not act: it has landed (mode ``landed``).

        True on the cycle it acts.  Judged on mocap: an attitude outage does not restart it."""
        fs, m, z = self.config.failsafe, self.config.mission, float(pos[2])
        self._risen = self._risen or z > GROUND_CONTACT_RISE
        judged = fs.ground_contact and (
            self.mode is Mode.HOLD or (self.mode is Mode.TAKEOFF and self._risen)
        )
        zref = self._ref[2].p
        fallen = (
            judged
            and z < GROUND_CONTACT_RISE
            and (zref - z > self._hold_dz + GROUND_CONTACT_MARGIN)
        )
        low = judged and self.mode is Mode.HOLD and z < m.airborne_altitude and abs(vel[2]) < 0.1
        self._grounded_since = _since(self._grounded_since, t, fallen)
        self._low_hold_since = _since(self._low_hold_since, t, low and not fallen)
        where = f"z {round(z, 2) + 0.0:.2f} m, the reference {zref:.2f} m"
        if self._grounded_since is not None:
            since = t - self._grounded_since
            if since < fs.ground_contact_time - 1e-9:
                return False
            self._crashed(t, f"down in {self.mode.value}", f"at the ground ({where}) for "
                          f"{since:.2f} s")  # fmt: skip
            return True
        if self._low_hold_since is None or t - self._low_hold_since < fs.ground_contact_time - 1e-9:
            return False
        why = (f"holding below airborne_altitude ({where}, the hold's offset "
               f"{self._hold_dz:.2f} m) for {t - self._low_hold_since:.2f} s: the lateral law "
               "does not act there")  # fmt: skip
        self._event(t, "failsafe", f"{why}: landed")
        self._set_mode(t, Mode.LANDED, why)
        return True

    def _check_liftoff(self, t: float, out: CycleOutput, att: AttitudeSample) -> CycleOutput:
        """The take-off's lift-off check (:class:`~companion.core.spinup.LiftOffCheck`) on this
        cycle's command: on a failure the motors stop at once (this cycle's output is idle) and
        :attr:`liftoff_failure` says why; a pass is an event."""
        check = self._liftoff
        if check is None or check.done:
            return out
        rates = (att.p, att.q, att.r)
        v = check.update(t, out.position[2], att.phi, att.theta, out.u, rates, out.e[1:])
        if v is None:
            return out
        if v.ok:
            ratios = ", ".join(f"{a} {r:+.2f}" if math.isfinite(r) else f"{a} - (not excited)"
                               for a, r in zip(AXES, v.ratios, strict=True))  # fmt: skip
            self._event(t, "spinup", f"lift-off check passed (measured / predicted: {ratios})")
            return out
        self.liftoff_failure = v
        self._event(t, "spinup", f"lift-off check FAILED: {v.reason}")
        self.stop_motors(t, "lift-off check failed: motors stopped")
        return self._idle_output(t, out.beta, out.position, out.velocity)

    def _tracking_cycle(self, t, beta, pos, vel, att) -> CycleOutput:
        cfg, m = self.config, self.config.mission
        refs = self._references(t)
        (xd, vxd, axd), (yd, vyd, ayd), (zd, vzd, azd) = refs
        airborne = pos[2] > m.airborne_altitude
        if self._tracking is not None:
            return self._tracked_cycle(t, beta, pos, vel, att, refs, airborne)
        if airborne:
            lat_target = LateralTarget(xd, yd, vxd, vyd, axd, ayd)
            phi_d, theta_d = attitude_setpoint(
                cfg.control.lateral,
                lat_target,
                pos[0],
                pos[1],
                vel[0],
                vel[1],
                beta[3],
                self._thrust_accel,
            )
        else:
            phi_d = theta_d = 0.0
        beta_d = (zd, phi_d, theta_d, self.psi_target)
        e = (beta[0] - zd, beta[1] - phi_d, beta[2] - theta_d, wrap_pi(beta[3] - self.psi_target))
        e_dot = (vel[2] - vzd, att.p, att.q, att.r)
        # adapting from the start of the take-off, not from an altitude: on the ground the
        # attitude errors are zero (nothing to learn there) and a badly mismatched vehicle tips
        # while its CM is still within millimetres of the ground (docs/campaign.md)
        adapt = self.adaptation_enabled and (airborne or self.mode is Mode.TAKEOFF)
        if max(abs(vxd), abs(vyd)) > MOVING_SPEED or max(abs(axd), abs(ayd)) > MOVING_ACCEL:
            self._moving_until = t + MOVING_HOLD
        self.controller.reference_moving = t <= self._moving_until
        out = self._control(e, e_dot, (azd, 0.0, 0.0, 0.0), att, adapt)
        if airborne and self.mode is Mode.HOLD:
            self._remember_hover(out.v[0], phi_d, theta_d, vel, zd - pos[2])
        self._advance_modes(t, pos, vel, zd)
        return self._output(t, beta, beta_d, e, e_dot, out, adapt, pos, vel, (xd, yd, zd))

    def _tracked_cycle(self, t, beta, pos, vel, att, refs, airborne: bool) -> CycleOutput:
        """:meth:`_tracking_cycle` with the trajectory-grade outer loop
        (:class:`~companion.core.lateral.TrackingLaw`): attitude set-points with their rate and
        acceleration references, and the thrust feed-forward on the z channel."""
        (xd, vxd, axd), (yd, vyd, ayd), (zd, vzd, azd) = refs
        if airborne:
            estimate = self.mode in (Mode.TAKEOFF, Mode.HOLD, Mode.LAND)
            lat = self._tracking.update(
                (xd, yd, zd), (vxd, vyd, vzd), self._ff, pos, vel, beta[1:], estimate
            )
            phi_d, theta_d, rates, accels = lat.phi_d, lat.theta_d, lat.rates, lat.accels
            thrust_ff = 0.0 if _compensates_tilt(self.controller) else lat.thrust_ff
        else:
            phi_d = theta_d = thrust_ff = 0.0
            rates = accels = (0.0, 0.0, 0.0)
        beta_d = (zd, phi_d, theta_d, self.psi_target)
        e = (beta[0] - zd, beta[1] - phi_d, beta[2] - theta_d, wrap_pi(beta[3] - self.psi_target))
        e_dot = (vel[2] - vzd, att.p - rates[0], att.q - rates[1], att.r - rates[2])
        adapt = self.adaptation_enabled and (airborne or self.mode is Mode.TAKEOFF)
        if max(abs(vxd), abs(vyd)) > MOVING_SPEED or max(abs(axd), abs(ayd)) > MOVING_ACCEL:
            self._moving_until = t + MOVING_HOLD
        self.controller.reference_moving = t <= self._moving_until
        out = self._control(e, e_dot, (azd + thrust_ff, *accels), att, adapt)
        if airborne and self.mode is Mode.HOLD:
            self._remember_hover(out.v[0] - thrust_ff, phi_d, theta_d, vel, zd - pos[2])
        self._advance_modes(t, pos, vel, zd)
        return self._output(t, beta, beta_d, e, e_dot, out, adapt, pos, vel, (xd, yd, zd))

    def _advance_modes(self, t: float, pos, vel, zd: float) -> None:
        m = self.config.mission
        if self.mode is Mode.TAKEOFF:
            self._advance_takeoff(t, pos[2], zd)
        if self.mode is Mode.LAND:
            # on the ground and still for 0.5 s; the reference may still be above the ground
            # when an unadapted model flies below it (the paper vehicle hovers 21 cm low)
            still, fs = abs(vel[2]) < 0.1, self.config.failsafe
            self._touchdown_since = _since(self._touchdown_since, t,
                                           still and pos[2] < m.touchdown_altitude)  # fmt: skip
            # or, with the ground-contact failsafe, still below airborne_altitude for its time:
            # a mocap that reads a few mm above its ground must not keep the motors at hover
            self._low_since = _since(self._low_since, t, fs.ground_contact and still
                                     and pos[2] < m.airborne_altitude)  # fmt: skip
            self._watch_landing_fall(vel[2])
            if self._touchdown_since is not None and t - self._touchdown_since > 0.5:
                self._land(t, "touchdown")
            elif self._low_since is not None and t - self._low_since >= fs.ground_contact_time:
                low = t - self._low_since
                self._land(t, f"touchdown (z {round(pos[2], 3) + 0.0:.3f} m, below "
                           f"airborne_altitude and still for {low:.2f} s)")  # fmt: skip

    def _watch_landing_fall(self, vz: float) -> None:
        """A landing descends at ``descent_rate`` (or at the speed it began with, at most the
        mission's ``max_speed``: a fall already under way does not set it): a descent
        :data:`FALL_MARGIN` m/s faster than both is a fall (a lost motor in the landing)."""
        if self._land_vz0 is None:
            self._land_vz0 = max(vz, -self.config.mission.max_speed)
        limit = min(self._land_vz0, -self.config.mission.descent_rate) - FALL_MARGIN
        if vz < limit and (self._land_fall is None or vz < self._land_fall):
            self._land_fall = vz

    def _land(self, t: float, why: str) -> None:
        """``land`` -> ``landed``; after a fall in the landing a crash (:attr:`crash`)."""
        self._set_mode(t, Mode.LANDED, why)
        if self._land_fall is not None and self.config.failsafe.ground_contact:
            self.crash = (f"fell in land: down at {-self._land_fall:.1f} m/s, the landing "
                          f"descends at {self.config.mission.descent_rate:g} m/s")  # fmt: skip
            self._event(t, "failsafe", f"{self.crash}: a crash, not a landing")

    def _advance_takeoff(self, t: float, z: float, zd: float) -> None:
        """TAKEOFF -> HOLD from the estimated altitude ``z`` (see the module docstring): not
        from the reference ``zd``, which arrives whether or not the vehicle follows."""
        target = self.target[2]
        if abs(zd - target) >= 0.01:
            self._settled = None
            return
        if abs(z - target) <= REACHED_TOLERANCE:
            self._hold_dz = self._hold_dz0 = max(0.0, target - z)  # the hold's first offset
            self._set_mode(t, Mode.HOLD, f"reached z = {target:.2f} m (estimate {z:.2f} m)")
            return
        since, lo, hi = self._settled or (t, z, z)
        lo, hi = min(lo, z), max(hi, z)
        if hi - lo > SETTLED_BAND:
            since, lo, hi = t, z, z  # still moving: the band starts again here
        self._settled = (since, lo, hi)
        if t - since >= SETTLED_TIME:
            self._hold_dz = self._hold_dz0 = max(0.0, target - z)  # the hold's first offset
            where = "below" if z < target else "above"
            self._set_mode(t, Mode.HOLD, f"holding at z = {z:.2f} m, {abs(z - target):.2f} m "
                           f"{where} the {target:.2f} m target")  # fmt: skip

    def _remember_hover(self, v0: float, phi_d: float, theta_d: float, vel, dz: float) -> None:
        """Track the commands that hold the vehicle still (2 s moving average while nearly still).

        With an unadapted model the vehicle holds altitude only with a steady-state error
        (v0 = g + K^2 |z~|) and stays level only with a biased attitude set-point, so "g and
        zero tilt through A_hat" would not hold it: a blind descent that trusted A_hat_0 would
        fall at the model's error (12 % of g for the paper's vehicle) and drift sideways.  The
        remembered commands are what really held it.
        """
        if abs(vel[2]) < 0.2 and math.hypot(vel[0], vel[1]) < 0.3:
            a = self.dt / 2.0 if self._hover_seen else 1.0  # the first still cycle seeds it
            self._hover_seen = True
            self._hover_v0 += a * (v0 - self._hover_v0)
            self._hover_att[0] += a * (phi_d - self._hover_att[0])
            self._hover_att[1] += a * (theta_d - self._hover_att[1])
            if abs(vel[2]) < HOLD_OFFSET_STILL:  # the hold's offset: learnt while still, at
                cap = self._hold_dz0 + GROUND_CONTACT_MARGIN  # most a margin past its first
                self._hold_dz += self.dt / 2.0 * (min(max(0.0, dz), cap) - self._hold_dz)

    @property
    def motors_stopped_by(self) -> str | None:
        """Why a failsafe stopped the motors in the last flight (:attr:`crash`, or the failed
        lift-off check), or None."""
        failure = self.liftoff_failure
        if self.crash is not None or failure is None:
            return self.crash
        return f"lift-off check failed: {failure.reason}"

    def fence_breach(self, pos) -> str | None:
        """:func:`fence_breach` of this core's configuration."""
        return fence_breach(self.config, pos)

    def on_battery(self, sample: BatterySample) -> None:
        """The autopilot's battery state (the newest); a level worse than any before is an
        event (a warning that flaps between two levels is said once)."""
        self.battery = sample
        if sample.warning > self._battery_worst:
            self._battery_worst = sample.warning
            self._event(sample.t, "battery", f"the autopilot says the battery is "
                        f"{sample.describe}")  # fmt: skip

    def takeoff_refusal(self, t: float, pos=None) -> str | None:
        """Why :meth:`takeoff` would refuse for the battery or the fence now (the position
        ``pos``, by default the one predicted at ``t``; none yet: not judged), or None."""
        why = self.battery_refusal()
        if why is None and self.positions.t is not None:
            outside = self.fence_breach(self.positions.predict(t)[0] if pos is None else pos)
            why = None if outside is None else f"outside the fence ({outside})"
        return why

    def battery_refusal(self) -> str | None:
        """Why a take-off is refused for the battery (critical or worse), or None."""
        b = self.battery
        if not self.config.failsafe.battery or b is None or b.warning < BATTERY_CRITICAL:
            return None
        return f"the battery is {b.describe}"

    def _check_battery(self, t: float) -> None:
        """Critical or worse in take-off or hold: land (``failsafe.battery``)."""
        why = self.battery_refusal()
        if why is not None and self.mode in (Mode.TAKEOFF, Mode.HOLD):  # (the fence may land)
            self._event(t, "failsafe", f"{why}: landing")
            self.target[2] = 0.0
            self._set_mode(t, Mode.LAND, why)

    def _check_fence(self, t: float, pos) -> None:
        """Past the fence in take-off or hold: land where the vehicle is (neither flying on
        nor back over the arena's edge), the trajectory, if any, ended."""
        why = self.fence_breach(pos)
        if why is None:
            return
        self._event(t, "failsafe", f"outside the fence ({why}): landing where it is")
        self._set_mode(t, Mode.LAND, f"outside the fence ({why})")
        self.target = [float(pos[0]), float(pos[1]), 0.0]

    def _enter_blind_descent(self, t: float, pos, vel) -> None:
        self._blind = {"z": pos[2], "v": min(vel[2], 0.0), "t": t}
        self._set_mode(t, Mode.BLIND_DESCENT, "mocap stale: level attitude, controlled descent")
        self._event(t, "failsafe", "mocap stale")

    def _blind_cycle(self, t, beta, pos, vel, att) -> CycleOutput:
        fs = self.config.failsafe
        b = self._blind
        v_old = b["v"]
        v_new = max(v_old - fs.blind_descent_accel * self.dt, -fs.blind_descent_rate)
        accel = (v_new - v_old) / self.dt
        b["v"] = v_new
        b["z"] += 0.5 * (v_old + v_new) * self.dt
        if b["z"] < 0.0:
            b.setdefault("ground_t", t)
            if t - b["ground_t"] > fs.blind_margin:
                self._set_mode(t, Mode.LANDED, "blind descent complete (dead-reckoned)")
                return self._idle_output(t, beta, pos, vel)
        phi_d, theta_d = self._hover_att  # the attitude that held the vehicle level and still
        beta_d = (beta[0], phi_d, theta_d, self.psi_target)
        e = (0.0, beta[1] - phi_d, beta[2] - theta_d, wrap_pi(beta[3] - self.psi_target))
        e_dot = (0.0, att.p, att.q, att.r)
        # fly the descent profile through the command that last held altitude
        hover = self._hover_v0
        z_cmd = hover - G + accel * hover / G
        out = self._control(e, e_dot, (z_cmd, 0.0, 0.0, 0.0), att, False)
        return self._output(
            t, beta, beta_d, e, e_dot, out, False, pos, vel, (pos[0], pos[1], b["z"])
        )

    def _control(self, e, e_dot, beta_dd_d, att: AttitudeSample, adapt: bool) -> ControlOutput:
        ctl = self.controller
        ctl.adapting = adapt
        tilt = math.cos(att.phi) * math.cos(att.theta)
        out = ctl.update(e, e_dot, beta_dd_d, tilt)
        self._thrust_accel = out.v[0]
        return out

    def _output(
        self, t, beta, beta_d, e, e_dot, out: ControlOutput, adapt, pos, vel, pos_d
    ) -> CycleOutput:
        return CycleOutput(
            t=t,
            mode=self.mode,
            stream=True,
            c=out.c,
            u=out.u,
            beta=beta,
            beta_d=beta_d,
            e=e,
            e_dot=e_dot,
            s=out.s,
            v_prime=out.v_prime,
            adapting=adapt,
            saturated=out.saturated,
            position=pos,
            velocity=vel,
            position_d=pos_d,
        )

    def _idle_output(self, t, beta, pos, vel, stream: bool = True) -> CycleOutput:
        """Motors at zero: on the ground (streamed), or with the stream stopped."""
        zeros = (0.0,) * self.n
        return CycleOutput(
            t=t,
            mode=self.mode,
            stream=stream,
            c=zeros,
            u=zeros,
            beta=beta,
            beta_d=beta,
            e=ZERO4,
            e_dot=ZERO4,
            s=ZERO4,
            v_prime=0.0,
            adapting=False,
            saturated=False,
            position=pos,
            velocity=vel,
            position_d=pos,
        )

    def _no_output(self, t: float) -> CycleOutput:
        z3 = (0.0, 0.0, 0.0)
        return self._idle_output(t, ZERO4, z3, z3, stream=False)
