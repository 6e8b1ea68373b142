"""A PX4-style cascade as the campaign's baseline (d): what the autopilot would already do.

Per axis of beta = [z, phi, theta, psi], with the same errors the adaptive law gets (e = beta -
beta_d, e_dot = [z_dot - z_dot_d, p, q, r]) and the same attitude set-points from the lateral
controller (Sec. III-C)::

    attitude P:      w_d   = sat(-P_att e_att, rate_max)                (PX4 mc_att_control)
    body-rate PID:   alpha = P_r (w_d - w) + I_r int(w_d - w) - D_r d(w)/dt   (mc_rate_control)
    altitude:        v_zd  = z_dot_d - P_z e_z                          (PX4 MPC_Z_P)
                     a_z   = z_dd_d + P_v (v_zd - z_dot) + I_v int(v_zd - z_dot) + g
    fixed mixer:     u     = A_hat_0^+ [a_z / cos(tilt), alpha]          (control allocator)

The mixer is the pseudo-inverse of the crude eq. (4) matrix A_hat_0 -- the same geometry a user
would give PX4's control allocator (CA_ROTORx_PX/PY, CA_ROTORx_KM) -- and never changes.  The
derivative acts on the measured rate (no set-point kick) through a first-order low-pass.

Anti-windup (both, as PX4): integrators are clamped to +-``*_i_limit``, and they stop integrating
while the mixer saturates (conditional integration; PX4 freezes the rate integrator in the
saturating direction).  Upper saturation is first relieved by lowering the collective thrust so the
torques survive (PX4's desaturation keeps attitude authority before thrust), then each u is
clipped to [c_min^2, c_max^2].

Tuning (documented choice, :class:`PidGains`).  PX4's defaults are MC_ROLL_P = MC_PITCH_P = 6.5,
MC_ROLLRATE_P = 0.15, _I = 0.2, _D = 0.003, MC_YAW_P = 2.8, MC_YAWRATE_P = 0.2, _I = 0.1;
MPC_Z_P = 1.0, MPC_Z_VEL_P_ACC = 4.0, MPC_Z_VEL_I_ACC = 2.0.  PX4's rate gains act on a torque
normalized to the allocator's authority; on the 1.07 kg quad of eq. (4) a unit normalized roll
torque is about 4 x 0.5 x 93 = 185 rad/s^2, so MC_ROLLRATE_P = 0.15 is a rate-loop bandwidth of
about 28 rad/s -- right for PX4's 1 kHz rate loop, unstable at this companion's 50 Hz with 30 ms
motor lag and ~20 ms sensing delay (~70 ms in the loop: 112 deg of phase at 28 rad/s).  So the
PX4 *ratios* are kept (I/P = 1.33 /s, D/P = 0.02 s, yaw I/P = 0.5 /s) and the bandwidth is set
to the adaptive law's own: P_r = 2K and P_att = K/2 give the same P-D polynomial as eq. (6)
(alpha = -K^2 e - 2K w) with K = 8 (roll, pitch) and 4 (yaw), i.e. the baseline differs from the
nominal controller exactly by its integrators and saturation handling.  Altitude gains are PX4's
defaults as they are (already in m/s^2 per m/s).  PX4's hover-thrust estimator is not modelled:
the velocity integrator removes the same steady error.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from companion.core.adaptive import AdaptiveGains, ControlOutput
from companion.core.allocation import lower_collective
from companion.core.constants import G
from companion.core.dynamic_matrix import right_inverse
from companion.core.errors import ConfigError

Vec3 = tuple[float, float, float]


@dataclass(frozen=True)
class PidGains:
    """Cascade gains in physical units (rad/s^2 per rad/s etc.), roll/pitch/yaw order."""

    att_p: Vec3 = (4.0, 4.0, 2.0)  # 1/s       (PX4 MC_*_P, scaled: K/2)
    rate_p: Vec3 = (16.0, 16.0, 8.0)  # 1/s     (PX4 MC_*RATE_P, scaled: 2K)
    rate_i: Vec3 = (21.0, 21.0, 4.0)  # 1/s^2   (PX4 I/P ratio 1.33 /s; yaw 0.5 /s)
    rate_d: Vec3 = (0.32, 0.32, 0.0)  # -       (PX4 D/P ratio 0.02 s)
    rate_i_limit: Vec3 = (40.0, 40.0, 10.0)  # rad/s^2 (PX4 MC_*R_INT_LIM 0.3 of authority)
    rate_max: Vec3 = (3.84, 3.84, 3.49)  # rad/s (PX4 MC_ROLLRATE_MAX 220, MC_YAWRATE_MAX 200 deg/s)
    d_cutoff_hz: float = 10.0  # low-pass on the D term (PX4 IMU_DGYRO_CUTOFF, below Nyquist)
    z_p: float = 1.0  # 1/s       (MPC_Z_P)
    z_vel_p: float = 4.0  # 1/s   (MPC_Z_VEL_P_ACC)
    z_vel_i: float = 2.0  # 1/s^2 (MPC_Z_VEL_I_ACC)
    z_i_limit: float = 6.0  # m/s^2
    z_vel_max: tuple[float, float] = (3.0, 1.0)  # m/s up, down (MPC_Z_VEL_MAX_UP / _DN)
    tilt_compensation: bool = True
    min_tilt_cos: float = 0.5

    def validate(self, prefix: str = "pid") -> None:
        for name in ("att_p", "rate_p", "rate_i", "rate_d", "rate_i_limit", "rate_max"):
            vals = getattr(self, name)
            if len(vals) != 3 or not all(math.isfinite(v) and v >= 0 for v in vals):
                raise ConfigError(f"{prefix}.{name}", f"needs 3 finite values >= 0, got {vals}")
        for name in ("d_cutoff_hz", "z_p", "z_vel_p", "min_tilt_cos"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ConfigError(f"{prefix}.{name}", f"must be > 0, got {v}")
        for name in ("z_vel_i", "z_i_limit"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ConfigError(f"{prefix}.{name}", f"must be >= 0, got {v}")


class PidLaw:
    """The cascade for M vehicles at once (arrays with a leading vehicle axis).

    ``a0`` is one 4 x N matrix or an (M, 4, N) stack (the fixed mixer of each vehicle).  The
    scalar :class:`PidBaseline` uses M = 1; :mod:`lab.batch` uses it directly.
    """

    def __init__(
        self,
        a0: np.ndarray,
        gains: PidGains | None = None,
        rate_hz: float = 50.0,
        c_limits: tuple[float, float] = (0.0, 1.0),
        m: int | None = None,
    ) -> None:
        self.gains = gains or PidGains()
        self.gains.validate()
        a0 = np.asarray(a0, dtype=float)
        if a0.ndim == 2:
            a0 = np.broadcast_to(a0, (m or 1, *a0.shape))
        if a0.shape[1] != 4 or a0.shape[2] < 4:
            raise ConfigError("a0", f"must be 4 x N with N >= 4, got {a0.shape[1:]}")
        self.m, _, self.n = a0.shape
        self.a0 = np.array(a0)
        self.mixer = np.stack([right_inverse(a) for a in self.a0])  # (M, N, 4)
        # the collective direction: the u that changes thrust but no torque
        coll = self.mixer[:, :, 0]
        self._collective = coll / np.max(np.abs(coll), axis=1, keepdims=True)
        self.dt = 1.0 / rate_hz
        self.u_min, self.u_max = c_limits[0] ** 2, c_limits[1] ** 2
        g = self.gains
        self._att_p = np.array(g.att_p)
        self._rate_p = np.array(g.rate_p)
        self._rate_i = np.array(g.rate_i)
        self._rate_d = np.array(g.rate_d)
        self._rate_i_lim = np.array(g.rate_i_limit)
        self._rate_max = np.array(g.rate_max)
        rc = 1.0 / (2.0 * math.pi * g.d_cutoff_hz)
        self._d_alpha = self.dt / (self.dt + rc)
        self.reset()

    def reset(self, mask: np.ndarray | None = None) -> None:
        """Zero the integrators and the derivative filter (of the vehicles in ``mask``)."""
        if mask is None:
            self.i_rate = np.zeros((self.m, 3))
            self.i_z = np.zeros(self.m)
            self.prev_rate = np.zeros((self.m, 3))
            self.d_rate = np.zeros((self.m, 3))
            self.started = np.zeros(self.m, dtype=bool)
        else:
            for arr in (self.i_rate, self.i_z, self.prev_rate, self.d_rate):
                arr[mask] = 0.0
            self.started[mask] = False

    def step(
        self, e: np.ndarray, e_dot: np.ndarray, acc_ff: np.ndarray, tilt_cos: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """One control period for all vehicles: (u (M, N), v = [a_z, alpha] (M, 4), saturated)."""
        g = self.gains
        dt = self.dt
        rate = e_dot[:, 1:]
        # attitude P -> rate set-point, body-rate PID with D on the measurement
        w_d = np.clip(-self._att_p * e[:, 1:], -self._rate_max, self._rate_max)
        w_err = w_d - rate
        raw_d = np.where(self.started[:, None], (rate - self.prev_rate) / dt, 0.0)
        self.d_rate += self._d_alpha * (raw_d - self.d_rate)
        self.prev_rate = rate.copy()
        self.started[:] = True
        alpha = acc_ff[:, 1:] + self._rate_p * w_err + self.i_rate - self._rate_d * self.d_rate
        a_z, thrust, vz_err = altitude_command(g, e[:, 0], e_dot[:, 0], acc_ff[:, 0], self.i_z,
                                               tilt_cos)  # fmt: skip
        v = np.column_stack([thrust, alpha])
        u, saturated = self._mix(v)
        # conditional integration + clamping (anti-windup)
        grow = ~saturated
        self.i_rate = np.where(
            grow[:, None],
            np.clip(self.i_rate + self._rate_i * w_err * dt, -self._rate_i_lim, self._rate_i_lim),
            self.i_rate,
        )
        self.i_z = np.where(grow, altitude_integral(g, self.i_z, vz_err, dt), self.i_z)
        return u, np.column_stack([a_z, alpha]), saturated

    def _mix(self, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return fixed_mix(self.mixer, self._collective, v, self.u_min, self.u_max)


def altitude_command(g: PidGains, e_z, e_z_dot, acc_d, i_z, tilt_cos):
    """The cascade's altitude loop (PX4's MPC_Z: position P -> velocity PI), on scalars or on
    arrays of vehicles: (vertical acceleration command a_z, the thrust that carries it --
    divided by the measured tilt with ``tilt_compensation`` --, the velocity error)."""
    vz_d = np.clip(-g.z_p * e_z, -g.z_vel_max[1], g.z_vel_max[0])
    vz_err = vz_d - e_z_dot
    a_z = acc_d + g.z_vel_p * vz_err + i_z + G
    thrust = a_z / np.maximum(tilt_cos, g.min_tilt_cos) if g.tilt_compensation else a_z
    return a_z, thrust, vz_err


def altitude_integral(g: PidGains, i_z, vz_err, dt: float):
    """The altitude loop's integrator one period on, clamped to +-``z_i_limit`` (to be kept
    only while the mixer does not saturate: conditional integration)."""
    return np.clip(i_z + g.z_vel_i * vz_err * dt, -g.z_i_limit, g.z_i_limit)


def fixed_mix(
    mixer: np.ndarray, collective: np.ndarray, v: np.ndarray, u_min: float, u_max: float
) -> tuple[np.ndarray, np.ndarray]:
    """Fixed pseudo-inverse allocation for M vehicles (``mixer`` (M, N, 4), ``collective`` (M, N),
    ``v`` (M, 4)), the collective lowered first on upper saturation (PX4's desaturation keeps
    the torques), then each u clipped to [u_min, u_max]: (u (M, N), saturated (M,))."""
    raw = np.einsum("mnk,mk->mn", mixer, v)
    u = lower_collective(raw, collective, u_max)
    limited = np.clip(u, u_min, u_max)
    saturated = np.any(raw > u_max, axis=1) | np.any(limited != u, axis=1)
    return limited, saturated


def check_finite_errors(e, e_dot, beta_dd_d, tilt_cos: float) -> None:
    """The ValueError a baseline raises on a non-finite input (as the adaptive law does)."""
    if not all(math.isfinite(x) for x in (*e, *e_dot, *beta_dd_d, tilt_cos)):
        raise ValueError(f"non-finite tracking error: e={e}, e_dot={e_dot}")


def baseline_output(
    u: np.ndarray, v: Sequence[float], saturated: bool, e, e_dot, report_k: Sequence[float]
) -> ControlOutput:
    """A baseline's cycle as the adaptive law reports one: u, c = sqrt(u), the commanded v, and
    s and V' with the adaptive law's K (``report_k``) for comparable logs; nothing adapted."""
    s = tuple(float(e_dot[i] + report_k[i] * e[i]) for i in range(4))
    u0 = tuple(float(x) for x in u)
    return ControlOutput(
        u=u0,
        c=tuple(math.sqrt(x) for x in u0),
        s=s,
        v=tuple(float(x) for x in v),
        v_prime=0.5 * sum(x * x for x in s),
        saturated=bool(saturated),
        adapted=False,
    )


@dataclass
class FixedModelBaseline:
    """What a campaign baseline shares behind the FlightCore's controller Protocol (one
    vehicle): ``a0``, the crude A_hat_0, is its fixed model (``a_hat``, never adapted);
    ``adapting`` and ``reference_moving`` are accepted and ignored; ``s`` and ``V'`` are
    reported with the adaptive law's K (``report_k``) for comparable logs."""

    a0: np.ndarray
    rate_hz: float = field(default=50.0, kw_only=True)
    c_limits: tuple[float, float] = field(default=(0.0, 1.0), kw_only=True)
    report_k: tuple[float, float, float, float] = field(default=AdaptiveGains().k, kw_only=True)
    adapting: bool = field(default=False, kw_only=True)
    reference_moving: bool = field(default=False, kw_only=True)

    def __post_init__(self) -> None:
        self.a0 = np.asarray(self.a0, dtype=float)
        if self.a0.ndim != 2 or self.a0.shape[0] != 4 or self.a0.shape[1] < 4:
            raise ConfigError("a0", f"must be 4 x N with N >= 4, got {self.a0.shape}")
        self.a_hat = self.a0.copy()
        self.n = self.a0.shape[1]

    @property
    def a_hat_flat(self) -> list[float]:
        """The fixed model row by row (``a_hat.ravel()``), as the adaptive law gives it."""
        return self.a_hat.ravel().tolist()


@dataclass
class PidBaseline(FixedModelBaseline):
    """The cascade behind the FlightCore's controller Protocol (one vehicle); ``a_hat`` is the
    fixed mixer model A_hat_0 (:class:`FixedModelBaseline`)."""

    gains: PidGains = field(default_factory=PidGains)

    def __post_init__(self) -> None:
        super().__post_init__()
        #: the cascade divides its thrust by the measured tilt itself (``gains.tilt_compensation``)
        self.tilt_compensated = self.gains.tilt_compensation
        self.law = PidLaw(self.a0, self.gains, self.rate_hz, self.c_limits)

    def reset(self, a_hat: np.ndarray | None = None) -> None:
        """Zero the integrators (the mixer model is fixed; ``a_hat`` is ignored)."""
        self.law.reset()

    def update(
        self,
        e: tuple[float, float, float, float],
        e_dot: tuple[float, float, float, float],
        beta_dd_d: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0),
        tilt_cos: float = 1.0,
    ) -> ControlOutput:
        check_finite_errors(e, e_dot, beta_dd_d, tilt_cos)
        u, v, sat = self.law.step(
            np.array([e]), np.array([e_dot]), np.array([beta_dd_d]), np.array([tilt_cos])
        )
        return baseline_output(u[0], v[0], sat[0], e, e_dot, self.report_k)
