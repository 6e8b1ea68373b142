"""The PX4 behaviour of the SITL's autopilot, free of any protocol: plain data, time passed in.

:class:`Commander` owns the plant (:class:`sitl.plant.dynamics.Multirotor`), its sensors
(:class:`sitl.plant.sensors.Sensors`) and PX4's own flight control
(:class:`sitl.px4.flight_control.FlightControl`), and decides what PX4's Commander decides:

* arming (:meth:`Commander.arm`, :meth:`Commander.disarm`): allowed on the ground when
  healthy, and in OFFBOARD only with a live offboard signal; disarming refused in the air
  unless forced; ``force`` (MAVLink's 21196) skips the checks;
* modes (:meth:`Commander.request_mode`, :meth:`Commander.land`): PX4's (main, sub) custom
  modes of ``px4_custom_mode.h`` and the ``nav_state`` of ``vehicle_status`` they give;
  OFFBOARD is refused until the offboard signal has run above ``offboard_min_rate`` for
  ``offboard_warmup`` s;
* the offboard signal (:meth:`Commander.offboard_signal`): the proof of life -- over MAVLink
  every actuator setpoint, over DDS every ``OffboardControlMode``; its loss for COM_OF_LOSS_T
  while in OFFBOARD fails safe to AUTO.LAND (flown by the cascade) or to a disarm; the
  failsafe is latched until the next accepted mode change or arming;
* the actuator setpoints (:meth:`Commander.set_motors`): applied only in OFFBOARD, armed and
  not failed safe; NaN stops a motor;
* land detection: on touchdown in AUTO.LAND the vehicle disarms; after a flight it disarms
  COM_DISARM_LAND s after touchdown; armed without a take-off it disarms after
  COM_DISARM_PRFLT s;
* an own flight (``AutopilotConfig.own_flight``, :mod:`sitl.px4.own_flight`): a pilot in
  POSCTL -- arm, take off, hold a schedule of set-points, land -- with no companion involved;
* the COM_* / MPC_LAND_SPEED parameters (:meth:`Commander.set_param`, range-checked against
  :data:`PARAM_LIMITS`).

What it has to say (PX4's mavlink_log messages) is queued as :class:`Event` and taken with
:meth:`Commander.take_events`.  Results use the numbers MAVLink's MAV_RESULT and
``VehicleCommandAck.VEHICLE_CMD_RESULT_*`` share (:class:`Result`).  Time is simulated time
since boot, an integer count of physics steps (:meth:`Commander.run_to`).
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field, replace
from enum import IntEnum
from typing import Literal

from companion.core.constants import G
from companion.core.errors import ConfigError
from companion.core.measurements import AttitudeSample
from sitl.plant.dynamics import Multirotor
from sitl.plant.sensors import SensorConfig, Sensors
from sitl.plant.vehicle import VehicleParams
from sitl.px4.flight_control import FlightControl, FlightState
from sitl.px4.own_flight import OwnFlightPlan, check_plan

SENSOR_PERIOD = 0.005
"""s: the physics is integrated in chunks of at most this, the sensors sampled and PX4's own
flight control run once per chunk."""

FORCE_MAGIC = 21196
"""param2 of MAV_CMD_COMPONENT_ARM_DISARM (VEHICLE_CMD_COMPONENT_ARM_DISARM over DDS) that forces
arming / disarming."""

PWM_MIN, PWM_MAX = 1000, 2000
"""us: the PWM of motor command c = 0 (and of a disarmed motor) and of c = 1."""


def pwm_us(c: float) -> float:
    """The PWM pulse width, us, of motor command ``c`` in [0, 1] (clipped): linear from
    :data:`PWM_MIN` to :data:`PWM_MAX`, as PX4's PWM_MAIN_MINn / _MAXn map a motor's output."""
    return PWM_MIN + (PWM_MAX - PWM_MIN) * min(max(c, 0.0), 1.0)


def command_from_pwm(us: float) -> float:
    """The motor command c in [0, 1] of a PWM pulse width (the inverse of :func:`pwm_us`)."""
    return min(max((us - PWM_MIN) / (PWM_MAX - PWM_MIN), 0.0), 1.0)


class MainMode(IntEnum):
    """PX4 custom main modes (px4_custom_mode.h)."""

    MANUAL = 1
    ALTCTL = 2
    POSCTL = 3
    AUTO = 4
    ACRO = 5
    OFFBOARD = 6
    STABILIZED = 7
    RATTITUDE = 8


class AutoSubMode(IntEnum):
    """PX4 custom sub modes of AUTO."""

    READY = 1
    TAKEOFF = 2
    LOITER = 3
    MISSION = 4
    RTL = 5
    LAND = 6


class NavState(IntEnum):
    """``vehicle_status.nav_state`` (VehicleStatus.msg NAVIGATION_STATE_*) of the modes here."""

    MANUAL = 0
    ALTCTL = 1
    POSCTL = 2
    AUTO_LOITER = 4
    POSITION_SLOW = 6
    ACRO = 10
    OFFBOARD = 14
    STAB = 15
    AUTO_LAND = 18


SUPPORTED_MODES: frozenset[tuple[int, int]] = frozenset(
    {(int(m), 0) for m in MainMode if m not in (MainMode.AUTO, MainMode.RATTITUDE)}
    | {(int(MainMode.POSCTL), 1)}
    | {(int(MainMode.AUTO), int(AutoSubMode.LOITER)), (int(MainMode.AUTO), int(AutoSubMode.LAND))}
)
"""(main, sub) modes :meth:`Commander.request_mode` accepts (AUTO without a sub mode is LOITER)."""

_NAV_STATES: dict[tuple[int, int], NavState] = {
    (MainMode.MANUAL, 0): NavState.MANUAL,
    (MainMode.ALTCTL, 0): NavState.ALTCTL,
    (MainMode.POSCTL, 0): NavState.POSCTL,
    (MainMode.POSCTL, 1): NavState.POSITION_SLOW,
    (MainMode.ACRO, 0): NavState.ACRO,
    (MainMode.OFFBOARD, 0): NavState.OFFBOARD,
    (MainMode.STABILIZED, 0): NavState.STAB,
    (MainMode.AUTO, AutoSubMode.LOITER): NavState.AUTO_LOITER,
    (MainMode.AUTO, AutoSubMode.LAND): NavState.AUTO_LAND,
}

_POSITION_MODES = frozenset(
    {(int(MainMode.POSCTL), 0), (int(MainMode.POSCTL), 1),
     (int(MainMode.AUTO), int(AutoSubMode.LOITER)), (int(MainMode.AUTO), int(AutoSubMode.LAND))}
)  # fmt: skip
"""Modes in which PX4 holds the horizontal position (the others level the vehicle)."""


class Result(IntEnum):
    """A command's result: MAV_RESULT and VehicleCommandAck.VEHICLE_CMD_RESULT_* alike."""

    ACCEPTED = 0
    TEMPORARILY_REJECTED = 1
    DENIED = 2
    UNSUPPORTED = 3
    FAILED = 4


class Severity(IntEnum):
    """Severity of an :class:`Event` (MAV_SEVERITY and PX4's log levels alike)."""

    EMERGENCY = 0
    ALERT = 1
    CRITICAL = 2
    ERROR = 3
    WARNING = 4
    NOTICE = 5
    INFO = 6
    DEBUG = 7


@dataclass(frozen=True)
class Event:
    """Something PX4 tells the operator (a STATUSTEXT over MAVLink)."""

    severity: Severity
    text: str


@dataclass(frozen=True)
class AutopilotConfig:
    """Identity, parameters and models of the simulated autopilot (SI units).

    ``offboard_loss_timeout`` is PX4's COM_OF_LOSS_T; ``offboard_warmup`` how long the offboard
    signal must have run above ``offboard_min_rate`` before OFFBOARD is accepted;
    ``disarm_after_land`` is COM_DISARM_LAND (s on the ground after a flight; < 0 never);
    ``disarm_preflight`` COM_DISARM_PRFLT (s armed without a take-off before disarming; <= 0
    never);
    ``land_speed`` MPC_LAND_SPEED; ``idle_command`` the motor command when armed on the ground
    outside OFFBOARD; ``mocap_message`` what the mocap emitter sends (None: no mocap);
    ``position_noise`` / ``velocity_noise`` the white noise std of LOCAL_POSITION_NED (EKF2 with
    mocap fused); ``battery_endurance`` the armed seconds a full battery lasts (it drains
    linearly while armed; :meth:`Commander.battery`); ``motor_failure`` (armed seconds, rotor
    indices): after that long armed those rotors stop producing thrust, for good (a burnt ESC
    or a lost propeller); ``failure_injection`` is PX4's SYS_FAILURE_EN = 1: the
    INJECT_FAILURE command is accepted (:meth:`Commander.inject_failure`, PX4 SITL's
    ``failure motor off -i N``).
    """

    system_id: int = 1
    component_id: int = 1
    physics_hz: float = 1000.0
    sensors: SensorConfig = field(default_factory=SensorConfig)
    seed: int = 0
    offboard_loss_action: Literal["land", "disarm"] = "land"
    offboard_loss_timeout: float = 1.0
    offboard_min_rate: float = 2.0
    offboard_warmup: float = 0.9
    disarm_after_land: float = 2.0
    disarm_preflight: float = 10.0
    land_speed: float = 0.5
    idle_command: float = 0.15
    mocap_message: Literal["att_pos_mocap", "vision_position_estimate"] | None = "att_pos_mocap"
    position_noise: float = 0.001
    velocity_noise: float = 0.005
    home: tuple[float, float, float] = (47.397742, 8.545594, 488.0)
    own_flight: OwnFlightPlan | None = None
    battery_endurance: float = 1800.0
    motor_failure: tuple[float, tuple[int, ...]] | None = None
    failure_injection: bool = False

    def validate(self) -> AutopilotConfig:
        """Raise :class:`ConfigError` naming the first invalid field."""
        for name in ("system_id", "component_id"):
            if not 1 <= getattr(self, name) <= 255:
                raise ConfigError(name, f"must be in 1..255, got {getattr(self, name)}")
        for name in ("offboard_loss_timeout", "offboard_min_rate", "land_speed", "physics_hz",
                     "battery_endurance"):  # fmt: skip
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ConfigError(name, f"must be > 0, got {v}")
        for name in ("disarm_after_land", "disarm_preflight"):
            if not math.isfinite(getattr(self, name)):
                raise ConfigError(name, f"must be finite, got {getattr(self, name)}")
        for name in ("offboard_warmup", "position_noise", "velocity_noise"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ConfigError(name, f"must be >= 0, got {v}")
        if self.offboard_loss_action not in ("land", "disarm"):
            raise ConfigError("offboard_loss_action", "must be 'land' or 'disarm'")
        if self.mocap_message not in ("att_pos_mocap", "vision_position_estimate", None):
            raise ConfigError("mocap_message", f"unknown message {self.mocap_message!r}")
        if not 0.0 <= self.idle_command <= 1.0:
            raise ConfigError("idle_command", f"must be in [0, 1], got {self.idle_command}")
        if self.motor_failure is not None:
            after, rotors = self.motor_failure
            if not (math.isfinite(after) and after >= 0 and rotors):
                raise ConfigError("motor_failure", f"must be armed seconds >= 0 and at least "
                                  f"one rotor, got {self.motor_failure}")  # fmt: skip
        if self.own_flight is not None:
            try:
                check_plan(self.own_flight)
            except ValueError as exc:
                raise ConfigError("own_flight", str(exc)) from None
        self.sensors.validate()
        return self


#: (min, max) of each parameter :meth:`Commander.set_param` may change, from PX4's parameter
#: metadata where it gives bounds (COM_OF_LOSS_T 0-60 s); COM_DISARM_LAND / COM_DISARM_PRFLT
#: have none there (any value, <= 0 disables); MPC_LAND_SPEED: PX4's minimum of the releases
#: whose default was 0.5 m/s (this SITL's), at most MPC_Z_VEL_MAX_DN's upper bound (a descent
#: faster than that is capped by PX4 anyway) -- above all never <= 0, which would make LAND
#: climb or hover forever.
PARAM_LIMITS: dict[str, tuple[float, float]] = {
    "COM_OF_LOSS_T": (0.0, 60.0),
    "COM_DISARM_LAND": (-math.inf, math.inf),
    "COM_DISARM_PRFLT": (-math.inf, math.inf),
    "MPC_LAND_SPEED": (0.2, 4.0),
}


def params_from(config: AutopilotConfig) -> dict[str, float]:
    """The parameters' initial values from ``config``."""
    return {
        "COM_OF_LOSS_T": config.offboard_loss_timeout,
        "COM_DISARM_LAND": config.disarm_after_land,
        "COM_DISARM_PRFLT": config.disarm_preflight,
        "MPC_LAND_SPEED": config.land_speed,
    }


def param_refusal(name: str, value: float) -> str | None:
    """Why ``value`` is not accepted for parameter ``name`` (None: it is)."""
    if name not in PARAM_LIMITS:
        return f"unknown parameter {name!r}"
    if not math.isfinite(value):
        return f"{name} must be finite, got {value}"
    lo, hi = PARAM_LIMITS[name]
    if not lo <= value <= hi:
        return f"{name}={value:g} not in [{lo:g},{hi:g}]"
    return None


def scaled_sensors(scale: float, base: SensorConfig | None = None) -> SensorConfig:
    """The sensor model with every noise and the gyro bias multiplied by ``scale`` (0: none)."""
    b = base or SensorConfig()
    return replace(
        b,
        attitude_noise=b.attitude_noise * scale,
        gyro_noise=b.gyro_noise * scale,
        gyro_bias=tuple(x * scale for x in b.gyro_bias),  # type: ignore[arg-type]
        mocap_noise=b.mocap_noise * scale,
    )


#: (remaining below, PX4's battery_status.warning) worst first: emergency, critical, low
BATTERY_THRESHOLDS = ((0.05, 3), (0.07, 2), (0.15, 1))
#: the thrust scale of a failed rotor (the plant's parameters must stay positive)
FAILED_MOTOR_SCALE = 1e-3
#: MAV_CMD_INJECT_FAILURE / VEHICLE_CMD_INJECT_FAILURE (param1 unit, param2 type, param3
#: instance: 0 every one, N the N-th); the units and types PX4's FailureInjector handles for
#: motors, of which this SITL does OFF and OK
CMD_INJECT_FAILURE = 420
FAILURE_UNIT_SYSTEM_MOTOR = 101
FAILURE_TYPE_OK = 0
FAILURE_TYPE_OFF = 1


@dataclass
class _Signal:
    """The offboard signal, in simulated time."""

    first: float | None = None  # first message of the current unbroken run
    last: float | None = None


class Commander:
    """PX4's arming, modes, offboard supervision and land detection; see the module docstring."""

    def __init__(self, vehicle: VehicleParams, config: AutopilotConfig | None = None) -> None:
        self.config = (config or AutopilotConfig()).validate()
        c = self.config
        self.vehicle = vehicle
        self.plant = Multirotor(vehicle, rate_hz=c.physics_hz)
        if c.motor_failure is not None and not all(
            0 <= i < vehicle.n_rotors for i in c.motor_failure[1]
        ):
            raise ConfigError("motor_failure", f"rotor indices must be in 0..{vehicle.n_rotors - 1}"
                              f", got {list(c.motor_failure[1])}")  # fmt: skip
        self._motors_failed = False
        self.sensors = Sensors(c.sensors, seed=c.seed)
        period = min(SENSOR_PERIOD, c.sensors.sampling_period)  # a > 200 Hz sensor: finer
        self.sensor_steps = max(1, int(period * c.physics_hz + 1e-9))
        """Physics steps per chunk (sensor sample, flight-control period)."""
        self.flight = FlightControl(vehicle.true_matrix(), c.physics_hz / self.sensor_steps)
        self.params: dict[str, float] = params_from(c)
        self.armed = False
        self.main_mode = int(MainMode.AUTO)
        self.sub_mode = int(AutoSubMode.LOITER)
        self.failsafe = False
        self.flights_completed = 0
        """Flights ended by a disarm on the ground after being airborne."""
        self.armed_time = 0.0
        """Simulated seconds armed since boot: the battery drains with it."""
        self.attitude = AttitudeSample(0.0, *self.plant.euler(), *self.plant.rates)
        """The newest attitude sample of the sensors."""
        self.specific_force: tuple[float, float, float] = (0.0, 0.0, G)
        """Specific force of the last chunk, world (north, west, up), m/s^2."""
        self.applied: tuple[float, ...] = (0.0,) * vehicle.n_rotors
        """The per-motor commands c in [0, 1] the last chunk applied to the plant."""
        self._signal = _Signal()
        self._setpoint: tuple[float, ...] = ()
        self._auto: tuple[float, ...] | None = None  # PX4's own commands (hold / land)
        self._auto_period = -1  # the flight-control period they were computed in
        self._airborne_since_arming = False
        self._armed_at: float | None = None
        self._landed_at: float | None = None
        self._crash_reported = False
        self._events: list[Event] = []
        self._own_started = False  # the own flight has armed
        self.sensors.sample(0.0, self.plant)
        self.attitude = AttitudeSample(0.0, *self.plant.euler(), *self.plant.rates)

    # ---------------------------------------------------------------------------------------
    # state

    @property
    def t(self) -> float:
        """Simulated time since boot, s."""
        return self.plant.t

    @property
    def steps(self) -> int:
        """Simulated time in physics steps."""
        return round(self.plant.t * self.config.physics_hz)

    @property
    def offboard(self) -> bool:
        return self.main_mode == MainMode.OFFBOARD

    @property
    def landing(self) -> bool:
        """In AUTO.LAND (asked for, or the offboard-loss failsafe)."""
        return self.main_mode == MainMode.AUTO and self.sub_mode == AutoSubMode.LAND

    @property
    def nav_state(self) -> int:
        """``vehicle_status.nav_state`` of the current mode."""
        return int(_NAV_STATES[(self.main_mode, self.sub_mode)])

    @property
    def setpoints_applied(self) -> bool:
        """Actuator setpoints drive the motors now (OFFBOARD, armed, no failsafe)."""
        return self.offboard and self.armed and not self.failsafe

    def motor_commands(self) -> tuple[float, ...]:
        """The per-motor commands c in [0, 1] applied now."""
        n = self.vehicle.n_rotors
        if not self.armed:
            return (0.0,) * n
        if self.offboard and not self.failsafe:
            return self._setpoint or (0.0,) * n
        if self.plant.on_ground and not self._own_lift():
            return (self.config.idle_command,) * n
        period = self.steps // self.sensor_steps
        if self._auto is None or self._auto_period != period:
            self._auto, self._auto_period = self._fly(), period
        return self._auto

    def battery(self) -> tuple[float, int, float]:
        """(remaining 0..1, PX4's warning level, voltage V) of a 4S battery drained linearly
        over ``battery_endurance`` armed seconds, judged with PX4's default thresholds
        (BAT_LOW_THR 0.15, BAT_CRIT_THR 0.07, BAT_EMERGEN_THR 0.05)."""
        remaining = max(0.0, 1.0 - self.armed_time / self.config.battery_endurance)
        warning = next((w for thr, w in BATTERY_THRESHOLDS if remaining < thr), 0)
        return remaining, warning, 4 * (3.5 + 0.7 * remaining)

    def offboard_signal_ok(self) -> bool:
        """The offboard signal is fresh and has run for ``offboard_warmup`` s."""
        s, t = self._signal, self.t
        if s.first is None or s.last is None:
            return False
        fresh = t - s.last <= 1.0 / self.config.offboard_min_rate + 1e-9
        return fresh and t - s.first >= self.config.offboard_warmup - 1e-9

    def take_events(self) -> list[Event]:
        """The events raised since the last call, oldest first."""
        out, self._events = self._events, []
        return out

    def _event(self, severity: Severity, text: str) -> None:
        self._events.append(Event(severity, text))

    # ---------------------------------------------------------------------------------------
    # inputs

    def offboard_signal(self) -> None:
        """One message of the offboard proof of life, now."""
        s, t = self._signal, self.t
        gap = 1.0 / self.config.offboard_min_rate
        if s.last is None or s.first is None or t - s.last > gap + 1e-9:
            s.first = t
        s.last = t

    def set_motors(self, controls: Sequence[float]) -> None:
        """The offboard actuator setpoint, one value per motor (clipped to [0, 1]; NaN: stop)."""
        n = self.vehicle.n_rotors
        vals = [float(x) for x in controls[:n]]
        vals += [math.nan] * (n - len(vals))
        self._setpoint = tuple(0.0 if math.isnan(x) else min(max(x, 0.0), 1.0) for x in vals)

    def arm(self, force: bool = False) -> Result:
        if self.armed:
            return Result.ACCEPTED
        if not force and (not self.plant.on_ground or self.plant.crashed):
            self._event(Severity.CRITICAL, "Arming denied: not landed or unhealthy")
            return Result.TEMPORARILY_REJECTED
        if not force and self.offboard and not self.offboard_signal_ok():
            self._event(Severity.CRITICAL, "Arming denied: no offboard signal")
            return Result.TEMPORARILY_REJECTED
        self.armed = True
        self.failsafe = False
        self._airborne_since_arming = not self.plant.on_ground
        self._armed_at = self.t
        self._landed_at = None
        self._reset_flight()
        self._event(Severity.INFO, "Armed by external command")
        return Result.ACCEPTED

    def disarm(self, force: bool = False) -> Result:
        if not self.armed:
            return Result.ACCEPTED
        if not force and not self.plant.on_ground:
            self._event(Severity.CRITICAL, "Disarming denied: not landed")
            return Result.TEMPORARILY_REJECTED
        self._disarm("external command")
        return Result.ACCEPTED

    def _disarm(self, why: str) -> None:
        if self.armed:
            self.armed = False
            if self._airborne_since_arming and self.plant.on_ground:
                self.flights_completed += 1
            self._event(Severity.INFO, f"Disarmed by {why}"[:50])

    def request_mode(self, main: int, sub: int = 0) -> Result:
        """Switch to PX4 custom mode (main, sub); clears a latched failsafe when accepted."""
        if main == MainMode.AUTO and sub == 0:
            sub = int(AutoSubMode.LOITER)
        if (main, sub) not in SUPPORTED_MODES:
            return Result.TEMPORARILY_REJECTED
        if main == MainMode.OFFBOARD and not self.offboard_signal_ok():
            return Result.TEMPORARILY_REJECTED
        self._enter_mode(main, sub)
        self.failsafe = False
        return Result.ACCEPTED

    def land(self) -> Result:
        """MAV_CMD_NAV_LAND: AUTO.LAND where the vehicle is (armed only)."""
        if not self.armed:
            return Result.TEMPORARILY_REJECTED
        self._enter_mode(int(MainMode.AUTO), int(AutoSubMode.LAND))
        return Result.ACCEPTED

    def _enter_mode(self, main: int, sub: int) -> None:
        if (main, sub) != (self.main_mode, self.sub_mode):
            self._reset_flight()
        self.main_mode, self.sub_mode = main, sub

    def _reset_flight(self) -> None:
        """PX4's own flight control takes over here: hold where the vehicle is now."""
        self.flight.reset(self._flight_state())
        self._auto = None

    def set_param(self, name: str, value: float) -> str | None:
        """Set a known parameter; returns why it was refused (None: taken).

        An unknown name is refused silently (PX4 answers nothing); an out-of-range value
        raises an event.
        """
        if name not in self.params:
            return f"unknown parameter {name!r}"
        why = param_refusal(name, value)
        if why is not None:
            self._event(Severity.WARNING, f"Param refused: {why}")
            return why
        self.params[name] = float(value)
        return None

    # ---------------------------------------------------------------------------------------
    # time

    def run_to(self, t: float) -> Iterator[None]:
        """Integrate up to simulated time ``t`` (rounded down to a physics step), one chunk at
        a time (chunks end on the sensor grid); yields after each chunk."""
        target = math.floor(t * self.config.physics_hz + 1e-6)
        while self.steps < target:
            step = self.steps
            end = min(target, (step // self.sensor_steps + 1) * self.sensor_steps)
            self._integrate(end - step)
            yield

    def _integrate(self, steps: int) -> None:
        dt = steps / self.config.physics_hz
        v0 = self.plant.velocity
        self.applied = self.motor_commands()
        self.plant.step(self.applied, dt)
        if self.armed:
            self.armed_time += dt
            self._fail_motors()
        v1 = self.plant.velocity
        if self.plant.on_ground:
            self.specific_force = (0.0, 0.0, G)
        else:
            self.specific_force = tuple(  # type: ignore[assignment]
                (v1[i] - v0[i]) / dt + (G if i == 2 else 0.0) for i in range(3)
            )
        self.sensors.sample(self.t, self.plant)
        att = self.sensors.attitude(self.t)
        if att is not None:
            self.attitude = att
        self._supervise()

    def _fail_motors(self) -> None:
        """``motor_failure``, once its armed time is reached: those rotors off."""
        failure = self.config.motor_failure
        if failure is None or self._motors_failed or self.armed_time < failure[0]:
            return
        self._motors_failed = True
        self._set_motors_failed(failure[1], True)

    def inject_failure(self, unit: float, kind: float, instance: float) -> Result:
        """INJECT_FAILURE (param1 ``unit``, param2 ``kind``, param3 ``instance``) as PX4's
        FailureInjector takes it for motors: OFF takes motor ``instance``'s thrust (1 the
        first; 0 every motor), OK gives it back.  DENIED without ``failure_injection``
        (SYS_FAILURE_EN 0), for a motor the vehicle does not have and for a motor number that
        is not a whole number (NaN is not "all"); UNSUPPORTED for another unit or type."""
        if not self.config.failure_injection:
            return Result.DENIED
        if not (math.isfinite(unit) and math.isfinite(kind)):
            return Result.UNSUPPORTED
        if round(unit) != FAILURE_UNIT_SYSTEM_MOTOR or round(kind) not in (
            FAILURE_TYPE_OK,
            FAILURE_TYPE_OFF,
        ):
            return Result.UNSUPPORTED
        n = self.vehicle.n_rotors
        if not (math.isfinite(instance) and instance == int(instance) and 0 <= instance <= n):
            return Result.DENIED
        instance, kind = int(instance), round(kind)
        rotors = tuple(range(n)) if instance == 0 else (instance - 1,)
        self._set_motors_failed(rotors, kind == FAILURE_TYPE_OFF)
        return Result.ACCEPTED

    def _set_motors_failed(self, rotors: Sequence[int], failed: bool) -> None:
        """Rotors ``rotors`` (from 0) off (thrust to almost nothing) or back, with an event."""
        for i in rotors:
            self.plant.set_rotor_thrust_scale(i, FAILED_MOTOR_SCALE if failed else 1.0)
        if failed:
            self._event(Severity.CRITICAL, f"motor failure injected: rotors {list(rotors)} off")
        else:
            self._event(Severity.INFO, f"motor failure cleared: rotors {list(rotors)} ok")

    # ---------------------------------------------------------------------------------------
    # supervision: failsafe, landing, crash

    def _supervise(self) -> None:
        t = self.t
        if self.config.own_flight is not None:
            self._own_flight(t)
        s = self._signal
        if (
            self.offboard
            and not self.failsafe
            and (s.last is None or t - s.last > self.params["COM_OF_LOSS_T"] + 1e-9)
        ):
            self._offboard_lost()
        if self.armed:
            self._check_landing(t)
        if self.plant.crashed and not self._crash_reported:
            self._crash_reported = True
            self._event(Severity.CRITICAL, "Crash detected")

    def _offboard_lost(self) -> None:
        self.failsafe = True
        self._event(Severity.WARNING, "Offboard control lost")
        if self.config.offboard_loss_action == "disarm":
            self._event(Severity.CRITICAL, "Failsafe enabled: no offboard, disarming")
            self.main_mode, self.sub_mode = int(MainMode.AUTO), int(AutoSubMode.LOITER)
            self._disarm("offboard loss")
        else:
            self._event(Severity.CRITICAL, "Failsafe enabled: no offboard, landing")
            self._enter_mode(int(MainMode.AUTO), int(AutoSubMode.LAND))

    def _check_landing(self, t: float) -> None:
        if not self.plant.on_ground:
            self._airborne_since_arming = True
            self._landed_at = None
            return
        if not self._airborne_since_arming:
            self._check_preflight_disarm(t)
            return
        if self._landed_at is None:
            self._landed_at = t
            self._event(Severity.INFO, "Landing detected")
        if self.landing:
            self._disarm("landed")
            return
        delay = self.params["COM_DISARM_LAND"]
        if delay >= 0 and t - self._landed_at >= delay:
            self._disarm("landed")

    def _check_preflight_disarm(self, t: float) -> None:
        """COM_DISARM_PRFLT: armed, no take-off detected since arming, for that long: disarm
        (PX4 Commander's auto-disarm, pre-flight branch)."""
        delay = self.params["COM_DISARM_PRFLT"]
        if delay > 0 and self._armed_at is not None and t - self._armed_at >= delay - 1e-9:
            self._disarm("auto preflight disarming")

    # ---------------------------------------------------------------------------------------
    # the own flight (AutopilotConfig.own_flight): a pilot in POSCTL

    def _own_flight(self, t: float) -> None:
        """Arm in POSCTL once the plan starts, hold its set-point, land when it ends; only
        while the vehicle is in POSCTL (a mode change by anyone else ends the pilot's part)."""
        phase, hold = self.config.own_flight.at(t)  # type: ignore[union-attr]
        if phase == "fly" and not self._own_started:
            self._own_started = True
            self.request_mode(int(MainMode.POSCTL))
            if self.arm() is Result.ACCEPTED:
                self._event(Severity.INFO, "Own flight: armed in POSCTL, taking off")
        in_posctl = (self.main_mode, self.sub_mode) == (int(MainMode.POSCTL), 0)
        if not (self._own_started and self.armed and in_posctl):
            return
        if phase == "fly" and hold is not None and hold != self.flight.hold:
            self.flight.hold = hold
        elif phase == "land":
            self.land()

    def _own_lift(self) -> bool:
        """The own flight holds a point above the vehicle on the ground: it takes off (the
        pilot's throttle up in POSCTL)."""
        return (
            self._own_started
            and (self.main_mode, self.sub_mode) == (int(MainMode.POSCTL), 0)
            and self.flight.hold.z > self.plant.position[2] + 0.05
        )

    # ---------------------------------------------------------------------------------------
    # PX4's own flight control (outside OFFBOARD, or failed safe)

    def _flight_state(self) -> FlightState:
        p = self.plant
        return FlightState(p.position, p.velocity, p.euler(), p.rates)

    def _fly(self) -> tuple[float, ...]:
        """One period of :class:`FlightControl` in the current mode, on the true state."""
        mode = (self.main_mode, self.sub_mode)
        descend = self.params["MPC_LAND_SPEED"] if self.landing else None
        return self.flight.update(self._flight_state(), mode in _POSITION_MODES, descend)


__all__ = [
    "AutoSubMode",
    "AutopilotConfig",
    "Commander",
    "Event",
    "FORCE_MAGIC",
    "MainMode",
    "NavState",
    "PARAM_LIMITS",
    "PWM_MAX",
    "PWM_MIN",
    "Result",
    "SENSOR_PERIOD",
    "SUPPORTED_MODES",
    "Severity",
    "command_from_pwm",
    "param_refusal",
    "params_from",
    "pwm_us",
    "scaled_sensors",
]
