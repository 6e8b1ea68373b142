"""The hover path of :class:`companion.core.flight.FlightCore` for M vehicles at once.

:class:`BatchCore` is FlightCore's idle -> take-off -> hold path with set-points, over numpy arrays
(vehicle axis last for positions (3, M), first for errors (M, 4)): alpha-beta position filter
(:class:`~companion.core.estimator.PositionFilter` on clean samples), integrated yaw (Sec. IV-A),
critically damped references (:class:`~companion.core.trajectory.ReferenceAxis`), the lateral PD
(Sec. III-C, :func:`~companion.core.lateral.attitude_setpoint`) and a batched inner law
(:class:`~companion.core.adaptive_batch.BatchAdaptive`).  Fed the same samples, vehicle i's
motor commands equal FlightCore's (``tests/core/test_flight_batch.py``).

Not covered (FlightCore only): landing, mocap loss / blind descent, sample rejection,
trajectories, the tracking law, and the lift-off check
(:class:`~companion.core.spinup.LiftOffCheck`;
``sitl liftoff`` flies the campaign's random vehicles through FlightCore with it).
"""

from __future__ import annotations

import math

import numpy as np

from companion.core.config import FlightConfig
from companion.core.constants import G
from companion.core.flight import MOVING_ACCEL, MOVING_HOLD, MOVING_SPEED
from companion.core.frames import wrap_pi_batch

BATCH_ACTIONS = ("takeoff", "adaptation", "setpoint")


class _Ref:
    """M critically damped references (:class:`companion.core.trajectory.ReferenceAxis`)."""

    def __init__(self, m: int, omega: float, v_max: float, a_max: float) -> None:
        self.w, self.v_max, self.a_max = omega, np.full(m, v_max), a_max
        self.p, self.v, self.a = np.zeros(m), np.zeros(m), np.zeros(m)

    def step(self, target: np.ndarray, dt: float):
        w = self.w
        a = np.clip(w * w * (target - self.p) - 2.0 * w * self.v, -self.a_max, self.a_max)
        v = np.clip(self.v + a * dt, -self.v_max, self.v_max)
        a = (v - self.v) / dt
        self.p = self.p + 0.5 * (self.v + v) * dt
        self.v, self.a = v, a
        return self.p, self.v, self.a


def _lateral(cfg, xd, yd, vxd, vyd, axd, ayd, x, y, vx, vy, psi, thrust_accel):
    """:func:`companion.core.lateral.attitude_setpoint`, vectorized: (phi_d, theta_d)."""
    ax = axd - cfg.kd * (vx - vxd) - cfg.kp * (x - xd)
    ay = ayd - cfg.kd * (vy - vyd) - cfg.kp * (y - yd)
    cpsi, spsi = np.cos(psi), np.sin(psi)
    a_fwd = cpsi * ax + spsi * ay
    a_left = -spsi * ax + cpsi * ay
    t_over_m = np.maximum(thrust_accel, 0.25 * G) if cfg.full_form else G
    limit = t_over_m * (math.sin(cfg.tilt_max) if cfg.full_form else cfg.tilt_max)
    norm = np.hypot(a_fwd, a_left)
    scale = np.where(norm > limit, limit / np.where(norm > 0, norm, 1.0), 1.0)
    a_fwd, a_left = a_fwd * scale, a_left * scale
    if not cfg.full_form:
        return -a_left / G, a_fwd / G
    theta_d = np.arcsin(np.clip(a_fwd / t_over_m, -1.0, 1.0))
    phi_d = np.arcsin(np.clip(-a_left / (t_over_m * np.cos(theta_d)), -1.0, 1.0))
    return phi_d, theta_d


class BatchCore:
    """The FlightCore hover path for M vehicles (idle -> take-off -> hold, set-points)."""

    def __init__(self, config: FlightConfig, ctl, m: int) -> None:
        if config.control.tracking.enabled:
            raise ValueError("batch flights fly the paper's lateral PD only (tracking disabled)")
        self.cfg = config
        self.ctl = ctl
        self.m = m
        self.dt = 1.0 / config.control.rate_hz
        mi = config.mission
        self.refs = [
            _Ref(m, mi.reference_omega, mi.horizontal_speed, mi.reference_accel),
            _Ref(m, mi.reference_omega, mi.horizontal_speed, mi.reference_accel),
            _Ref(m, mi.reference_omega, mi.climb_rate, mi.reference_accel),
        ]
        self.target = np.zeros((3, m))
        self.flying = False
        self.taking_off = np.zeros(self.m, dtype=bool)  # FlightCore's TAKEOFF mode, per vehicle
        self.moving_until = np.full(m, -np.inf)  # FlightCore._moving_until, per vehicle
        self.adapting = False
        self.att = None  # newest attitude sample tuple
        self.yaw = np.zeros(m)
        self.psi_target = np.zeros(m)
        self.yaw_t: float | None = None
        self.f_t: float | None = None
        self.pos = np.zeros((3, m))
        self.vel = np.zeros((3, m))
        self.thrust_accel = np.full(m, G)
        self.c = np.zeros((m, ctl.a_hat.shape[2]))

    def on_attitude(self, s) -> None:
        t, phi, theta, _psi, p, q, r = s
        if self.yaw_t is not None and t > self.yaw_t:
            dt = min(t - self.yaw_t, 0.1)
            c_theta = np.maximum(np.cos(theta), 0.1)
            self.yaw = self.yaw + (q * np.sin(phi) + r * np.cos(phi)) / c_theta * dt
        self.yaw_t = t
        self.att = s

    def on_position(self, sample) -> None:
        """:class:`companion.core.estimator.PositionFilter` (alpha 0.5, beta 0.1, restart gap 0.5
        s)."""
        t, z = sample
        if self.f_t is not None and t <= self.f_t:
            return
        if self.f_t is None or t - self.f_t > 0.5:
            self.pos, self.vel = z.copy(), np.zeros_like(z)
        else:
            dt = t - self.f_t
            predicted = self.pos + self.vel * dt
            residual = z - predicted
            self.pos = predicted + 0.5 * residual
            self.vel = self.vel + 0.1 * residual / dt
        self.f_t = t

    def predict(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        if self.f_t is None:
            return np.zeros_like(self.pos), np.zeros_like(self.vel)
        dt = min(max(t - self.f_t, 0.0), 0.5)
        return self.pos + self.vel * dt, self.vel

    def sensors_ok(self, t: float) -> bool:
        fs = self.cfg.failsafe
        att_ok = self.att is not None and t - self.att[0] <= fs.attitude_timeout
        return att_ok and self.f_t is not None and t - self.f_t <= fs.mocap_timeout

    def apply(self, kind: str, value, t: float) -> None:
        mi = self.cfg.mission
        if kind == "takeoff" and not self.flying and self.sensors_ok(t):
            p, _ = self.predict(t)
            for axis, pi in zip(self.refs, p, strict=True):
                axis.p, axis.v, axis.a = pi.copy(), np.zeros(self.m), np.zeros(self.m)
            self.target = np.array([p[0], p[1], np.full(self.m, mi.takeoff_altitude)])
            self.yaw = np.zeros(self.m)
            integrated = self.cfg.control.yaw_source == "integrated"
            self.psi_target = np.zeros(self.m) if integrated else self.att[3].copy()
            self.flying = True
            self.taking_off[:] = True
        elif kind == "adaptation":
            self.adapting = bool(value)
        elif kind == "setpoint":
            x, y, z = value
            if all(math.isfinite(v) for v in value) and 0.0 < z <= mi.max_altitude:
                self.target = np.array([np.full(self.m, x), np.full(self.m, y), np.full(self.m, z)])
        elif kind not in BATCH_ACTIONS:
            raise ValueError(f"batch flights do not support action {kind!r}")

    def step(self, t: float, dead: np.ndarray) -> dict | None:
        """One cycle; returns the quantities the metrics need, None while not flying/streaming."""
        att = self.att
        if att is None or t - att[0] > self.cfg.failsafe.attitude_timeout:
            return None
        if not self.flying:
            self.c = np.zeros_like(self.c)
            return None
        cfg, mi = self.cfg, self.cfg.mission
        pos, vel = self.predict(t)
        zref = self.refs[2]
        zref.v_max = np.where(self.target[2] >= zref.p, mi.climb_rate, mi.descent_rate)
        (xd, vxd, axd), (yd, vyd, ayd), (zd, vzd, azd) = (
            r.step(tg, self.dt) for r, tg in zip(self.refs, self.target, strict=True)
        )
        _, phi, theta, _, p, q, r = att
        psi = self.yaw if cfg.control.yaw_source == "integrated" else att[3]
        airborne = pos[2] > mi.airborne_altitude
        phi_d, theta_d = _lateral(
            cfg.control.lateral, xd, yd, vxd, vyd, axd, ayd, pos[0], pos[1], vel[0], vel[1],
            psi, self.thrust_accel,
        )  # fmt: skip
        phi_d = np.where(airborne, phi_d, 0.0)
        theta_d = np.where(airborne, theta_d, 0.0)
        e = np.column_stack(
            [pos[2] - zd, phi - phi_d, theta - theta_d, wrap_pi_batch(psi - self.psi_target)]
        )
        e_dot = np.column_stack([vel[2] - vzd, p, q, r])
        acc_ff = np.column_stack([azd, np.zeros((self.m, 3))])
        live = ~dead
        e = np.where(live[:, None], e, 0.0)
        e_dot = np.where(live[:, None], e_dot, 0.0)
        tilt = np.cos(phi) * np.cos(theta)
        adapt = self.adapting & (airborne | self.taking_off) & live  # as FlightCore
        moving = (np.maximum(np.abs(vxd), np.abs(vyd)) > MOVING_SPEED) | (
            np.maximum(np.abs(axd), np.abs(ayd)) > MOVING_ACCEL
        )
        self.moving_until = np.where(moving, t + MOVING_HOLD, self.moving_until)
        self.ctl.reference_moving = t <= self.moving_until  # as FlightCore
        u, v, sat = self.ctl.step(e, e_dot, acc_ff, tilt, adapt)
        self.taking_off &= ~(np.abs(zd - self.target[2]) < 0.01)  # -> hold, after the cycle
        self.thrust_accel = v[:, 0]
        self.c = np.where(live[:, None], np.sqrt(u), 0.0)
        return {"beta_d": (zd, phi_d, theta_d), "e_psi": e[:, 3], "pd": (xd, yd, zd), "sat": sat}
