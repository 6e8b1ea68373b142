"""Incremental nonlinear dynamic inversion (INDI) of the attitude, as a campaign baseline.

INDI (Smeur, Chu and de Croon, "Adaptive incremental nonlinear dynamic inversion for attitude
control of micro air vehicles", JGCD 39(3), 2016) needs of the vehicle only its control
effectiveness: what a change of the motor commands does to the angular acceleration.  It
measures the angular acceleration the vehicle has and asks the motors for the increment that
turns it into the desired one, so unmodelled moments (an offset centre of mass, rotor drag, a
wrong inertia) are cancelled within the filter's time, and an error in the effectiveness only
scales the increment.  Per cycle, with G the attitude rows of the crude eq. (4) matrix A_hat_0::

    nu        = beta_dd_d - K^2 e - 2 K e_dot                   (eq. 6's P-D, the same K)
    alpha_m   = d(e_dot)/dt + beta_dd_d                         (measured angular acceleration)
    u_a       = motor model of the applied command              (first order, ``motor_tau``,
                                                                 ``delay_steps`` cycles back)
    alpha_cmd = LPF(G u_a) + nu - LPF(alpha_m)                  (the same low-pass on both)
    u         = A_hat_0^+ [thrust, alpha_cmd]

LPF(alpha_m) - LPF(G u_a) is the moment the model does not explain, filtered (INDI as a
disturbance observer); passing the actuator estimate through the same filter as the
measurement keeps the two in step.  The thrust comes from the PID baseline's altitude loop
(:class:`sitl.px4.cascade.PidGains`: PX4's MPC_Z gains, tilt compensation), so INDI and the PID
differ in the attitude channel alone.  On upper saturation the collective is lowered first
(as the PID does); the motor model follows the command actually applied, which keeps the
increment from winding up, and the altitude integrator stops while the mixer saturates.

INDI is usually run at the rate loop's rate (500 Hz or more) on the IMU's angular acceleration.
Here it runs in the companion's 50 Hz loop on the attitude samples the adaptive law gets, with
the motor lag and sensing delay that loop has; ``filter_hz`` and ``delay_steps`` are chosen for
that (docs/campaign.md, "INDI").
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from companion.core.adaptive import AdaptiveGains, ControlOutput
from companion.core.constants import G
from companion.core.dynamic_matrix import right_inverse
from companion.core.errors import ConfigError
from sitl.px4.cascade import (
    FixedModelBaseline,
    PidGains,
    altitude_command,
    altitude_integral,
    baseline_output,
    check_finite_errors,
    fixed_mix,
)

Vec3 = tuple[float, float, float]


@dataclass(frozen=True)
class IndiGains:
    """``k``: the attitude P-D (roll, pitch, yaw; nu = -K^2 e - 2K e_dot, eq. 6's); ``filter_hz``:
    the cut-off of the second-order Butterworth low-pass on the measured and the modelled angular
    acceleration; ``motor_tau`` (s): the actuator model's time constant; ``delay_steps``: cycles
    by which the actuator estimate is held back to meet the measurement; ``altitude``: the
    thrust loop (the PID baseline's, :func:`~sitl.px4.cascade.altitude_command`)."""

    k: Vec3 = AdaptiveGains().k[1:]
    filter_hz: float = 2.0
    motor_tau: float = 0.03
    delay_steps: int = 1
    altitude: PidGains = field(default_factory=PidGains)

    def validate(self, rate_hz: float, prefix: str = "indi") -> None:
        if len(self.k) != 3 or not all(math.isfinite(v) and v > 0 for v in self.k):
            raise ConfigError(f"{prefix}.k", f"needs 3 finite values > 0, got {self.k}")
        if not (math.isfinite(self.filter_hz) and 0 < self.filter_hz < 0.5 * rate_hz):
            raise ConfigError(
                f"{prefix}.filter_hz", f"must be in (0, {0.5 * rate_hz:g}) Hz, got {self.filter_hz}"
            )
        if not (math.isfinite(self.motor_tau) and self.motor_tau >= 0):
            raise ConfigError(f"{prefix}.motor_tau", f"must be >= 0 s, got {self.motor_tau}")
        if not (isinstance(self.delay_steps, int) and 0 <= self.delay_steps <= 10):
            raise ConfigError(f"{prefix}.delay_steps", f"must be 0..10, got {self.delay_steps}")
        self.altitude.validate(f"{prefix}.altitude")


class LowPass2:
    """A second-order Butterworth low-pass (bilinear transform) on a vector signal; the first
    sample fills its history, so it starts without a transient."""

    def __init__(self, cutoff_hz: float, rate_hz: float) -> None:
        w = math.tan(math.pi * cutoff_hz / rate_hz)
        norm = 1.0 / (1.0 + math.sqrt(2.0) * w + w * w)
        self.b0 = w * w * norm
        self.a1 = 2.0 * (w * w - 1.0) * norm
        self.a2 = (1.0 - math.sqrt(2.0) * w + w * w) * norm
        self.reset()

    def reset(self) -> None:
        self._x: np.ndarray | None = None

    def __call__(self, x: np.ndarray) -> np.ndarray:
        if self._x is None:
            self._x = np.array([x, x])
            self._y = np.array([x, x])
            return np.array(x, dtype=float)
        x1, x2 = self._x
        y1, y2 = self._y
        y = self.b0 * (x + 2.0 * x1 + x2) - self.a1 * y1 - self.a2 * y2
        self._x = np.array([x, x1])
        self._y = np.array([y, y1])
        return y


@dataclass
class IndiBaseline(FixedModelBaseline):
    """INDI behind the FlightCore's controller Protocol (one vehicle); the crude A_hat_0 ``a0``
    (:class:`~sitl.px4.cascade.FixedModelBaseline`) gives the control effectiveness (its
    attitude rows) and the mixer (its right inverse)."""

    gains: IndiGains = field(default_factory=IndiGains)

    def __post_init__(self) -> None:
        self.gains.validate(self.rate_hz)
        super().__post_init__()
        self.tilt_compensated = self.gains.altitude.tilt_compensation
        self.dt = 1.0 / self.rate_hz
        self._mixer = right_inverse(self.a0)
        coll = self._mixer[:, 0]
        self._collective = coll / np.max(np.abs(coll))
        self._effectiveness = self.a0[1:]
        self._u_min, self._u_max = self.c_limits[0] ** 2, self.c_limits[1] ** 2
        tau = self.gains.motor_tau
        self._lag = 1.0 - math.exp(-self.dt / tau) if tau > 0 else 1.0
        k = np.array(self.gains.k)
        self._kp, self._kd = k * k, 2.0 * k
        self._measured = LowPass2(self.gains.filter_hz, self.rate_hz)
        self._modelled = LowPass2(self.gains.filter_hz, self.rate_hz)
        self.reset()

    def reset(self, a_hat: np.ndarray | None = None) -> None:
        """Forget the filters, the motor model and the altitude integrator (the model is
        fixed; ``a_hat`` is ignored)."""
        self._measured.reset()
        self._modelled.reset()
        self._prev_rate_error: np.ndarray | None = None
        self._u_actuator: np.ndarray | None = None
        self._applied: list[np.ndarray] = []
        self._i_z = 0.0

    def update(
        self,
        e: tuple[float, float, float, float],
        e_dot: tuple[float, float, float, float],
        beta_dd_d: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0),
        tilt_cos: float = 1.0,
    ) -> ControlOutput:
        check_finite_errors(e, e_dot, beta_dd_d, tilt_cos)
        ea, rate_error, acc_d = np.array(e[1:]), np.array(e_dot[1:]), np.array(beta_dd_d[1:])
        measured = acc_d if self._prev_rate_error is None else (
            (rate_error - self._prev_rate_error) / self.dt + acc_d
        )  # fmt: skip
        self._prev_rate_error = rate_error
        modelled = self._effectiveness @ self._actuator_estimate()
        nu = acc_d - self._kp * ea - self._kd * rate_error
        alpha = self._modelled(modelled) + nu - self._measured(measured)
        alt = self.gains.altitude
        a_z, thrust, vz_err = altitude_command(alt, e[0], e_dot[0], beta_dd_d[0], self._i_z,
                                               tilt_cos)  # fmt: skip
        v = np.concatenate(([thrust], alpha))
        u, sat = fixed_mix(self._mixer[None], self._collective[None], v[None], self._u_min,
                           self._u_max)  # fmt: skip
        limited, saturated = u[0], bool(sat[0])
        if not saturated:
            self._i_z = float(altitude_integral(alt, self._i_z, vz_err, self.dt))
        self._applied.append(limited)
        return baseline_output(limited, (a_z, *alpha), saturated, e, e_dot, self.report_k)

    def _actuator_estimate(self) -> np.ndarray:
        """The motor model's state: the commands applied ``delay_steps`` cycles back and
        earlier, each through a first-order lag of ``motor_tau`` over its cycle (before the
        first command: the hover command of A_hat_0)."""
        d = self.gains.delay_steps
        if self._u_actuator is None:
            self._u_actuator = np.clip(self._mixer @ np.array([G, 0.0, 0.0, 0.0]), 0.0, 1.0)
        while len(self._applied) > d:
            command = self._applied.pop(0)
            self._u_actuator = self._u_actuator + self._lag * (command - self._u_actuator)
        return self._u_actuator
