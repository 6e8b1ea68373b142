"""Eq. (6) for M vehicles at once: the twin of :class:`companion.core.adaptive.AdaptiveController`.

:class:`BatchAdaptive` runs the law and its robustness parts operation for operation over a
leading vehicle axis (A_hat (M, 4, N)); vehicle i's commands and estimates equal those of an
AdaptiveController fed vehicle i's errors (``tests/core/test_adaptive_batch.py``).
"""

from __future__ import annotations

import numpy as np

from companion.core.adaptive import (
    AdaptiveGains,
    LamScale,
    Leakage,
    Robustness,
    hover_norm_sq,
    projection_box,
)
from companion.core.allocation import lower_collective
from companion.core.constants import G


class BatchAdaptive:
    """Eq. (6) for M vehicles: s = e_dot + K e, u = A_hat^-1 v, A_hat_dot = Lambda s u^T.

    With the robustness parts of :class:`~companion.core.adaptive.AdaptiveController` (command
    limits with the applied u in the update, collective desaturation, projection box, conditioning
    guard in the unit-free input space (:func:`~companion.core.adaptive.unit_free_condition_sq`),
    dead-zone, sigma-/e-modification, low-passed regressor, scheduled gain, torque-bias
    estimate), operation for operation.
    """

    def __init__(
        self, a0: np.ndarray, gains: AdaptiveGains, robust: Robustness, rate_hz: float
    ) -> None:
        self.a0 = np.array(a0, dtype=float)  # (M, 4, N)
        self.m, _, self.n = self.a0.shape
        self.r = robust
        self.dt = 1.0 / rate_hz
        self.k = np.array(gains.k, dtype=float)
        # eq. (6)'s Lambda: lam per unit of each vehicle's hover command (AdaptiveGains)
        self.lam_scale = gains.lam_scale
        self.nominal_norm = hover_norm_sq(self.a0)  # (M,)
        self.lam0_dt = np.array(gains.lam, dtype=float)[None, :, None] * self.dt
        self.gram0 = self.a0 @ np.swapaxes(self.a0, 1, 2)  # (M, 4, 4)
        self.gram0_inv = np.linalg.inv(self.gram0)
        self.lo, self.hi = projection_box(self.a0, robust)
        self.u_min, self.u_max = robust.c_min**2, robust.c_max**2
        self.a_hat = self.a0.copy()
        b, ok = self._checked_inverse(self.a_hat)
        if not ok.all():
            raise ValueError("a nominal matrix is ill-conditioned")
        self.b_hat = b
        self._scale_lam()
        self.updates = np.zeros(self.m, dtype=int)
        tau = robust.regressor_tau
        self.reg_alpha = 1.0 if tau == 0.0 else self.dt / (tau + self.dt)
        self.u_filtered: np.ndarray | None = None
        self.sched_alpha = self.dt / (robust.schedule_tau + self.dt)
        self.reference_moving: np.ndarray | None = None  # (M,) bool, set by BatchCore each cycle
        self.sched_inv_ref = 1.0 / np.array(robust.schedule_s_ref, dtype=float)
        self.s_filtered = np.zeros((self.m, 4))
        self.bias_gain_dt = np.array(robust.bias_gain, dtype=float) * self.dt
        self.bias_max = np.array(robust.bias_max, dtype=float)
        self.d_hat = np.zeros((self.m, 4))  # the torque-bias estimate (Robustness.torque_bias)

    def _checked_inverse(self, a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(right inverses A^T (A A^T)^-1, ok) -- ok False where non-finite, singular or
        ill-conditioned (AdaptiveController._checked_inverse, batched)."""
        finite = np.isfinite(a).all(axis=(1, 2))
        a = np.where(finite[:, None, None], a, self.a0)
        at = np.swapaxes(a, 1, 2)
        gram = a @ at
        det = np.linalg.det(gram)
        ok = finite & np.isfinite(det) & (np.abs(det) > 1e-300)
        gram_inv = np.linalg.inv(np.where(ok[:, None, None], gram, np.eye(4)))
        cond_sq = (gram * self.gram0_inv).sum(axis=(1, 2)) * (gram_inv * self.gram0).sum(
            axis=(1, 2)
        )
        ok &= np.isfinite(cond_sq) & (cond_sq > 0.0)
        if self.r.condition_guard:
            ok &= cond_sq <= self.r.max_condition**2
        return at @ gram_inv, ok

    def step(
        self,
        e: np.ndarray,
        e_dot: np.ndarray,
        acc_ff: np.ndarray,
        tilt_cos: np.ndarray,
        adapting: np.ndarray,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """One control period: (u (M, N), v (M, 4), saturated (M,)); adapts where ``adapting``."""
        k, r = self.k, self.r
        s = e_dot + k * e
        v = acc_ff - 2.0 * k * e_dot - k * k * e
        v[:, 0] += G
        if r.torque_bias:  # A_hat u = v - d_hat, before the tilt (AdaptiveController.update)
            v -= self.d_hat
        if r.tilt_compensation:
            v[:, 0] /= np.maximum(tilt_cos, r.min_tilt_cos)
        u_raw = (self.b_hat @ v[:, :, None])[:, :, 0]
        u = u_raw
        if r.desaturate_collective:
            u = lower_collective(u_raw, self.b_hat[:, :, 0], self.u_max)
        u = np.clip(np.nan_to_num(u, nan=self.u_min), self.u_min, self.u_max)
        saturated = (u != u_raw).any(axis=1)
        if self.u_filtered is None or self.reg_alpha == 1.0:
            self.u_filtered = u.copy()
        else:
            self.u_filtered += self.reg_alpha * (u - self.u_filtered)
        v_prime = 0.5 * (s * s).sum(axis=1)
        s_update = s
        if r.gain_schedule:  # AdaptiveController.schedule, batched
            self.s_filtered += self.sched_alpha * (s - self.s_filtered)
            x = self.s_filtered * self.sched_inv_ref
            x *= x
            lo, hi = r.schedule_min, r.schedule_max
            rho = np.minimum(hi, lo + (1.0 - lo) * x)
            if r.schedule_off_while_moving and self.reference_moving is not None:
                rho[self.reference_moving] = 1.0  # as AdaptiveController.schedule
            s_update = s * rho
        act = adapting & (v_prime >= r.dead_zone)
        if r.torque_bias:  # AdaptiveController._adapt_bias, batched: frozen while saturated
            bias = act & ~saturated
            d = np.clip(self.d_hat + self.bias_gain_dt * s_update, -self.bias_max, self.bias_max)
            self.d_hat = np.where(bias[:, None], d, self.d_hat)
        if act.any():
            self._adapt(act, s_update, self.u_filtered, v_prime)
        return u, v, saturated

    def _adapt(self, act: np.ndarray, s: np.ndarray, u: np.ndarray, v_prime: np.ndarray) -> None:
        r = self.r
        step = self.lam_dt * s[:, :, None] * u[:, None, :]
        if r.leakage is not Leakage.NONE and r.sigma > 0.0:
            gain = r.sigma if r.leakage is Leakage.SIGMA else r.sigma * np.sqrt(2.0 * v_prime)
            gain = np.broadcast_to(gain, (self.m,))[:, None, None]
            step = step - (gain * self.dt) * (self.a_hat - self.a0)
        cand = self.a_hat + step
        if r.projection:
            cand = np.clip(cand, self.lo, self.hi)
        b, ok = self._checked_inverse(cand)
        ok &= act
        self.a_hat = np.where(ok[:, None, None], cand, self.a_hat)
        self.b_hat = np.where(ok[:, None, None], b, self.b_hat)
        self.updates += ok
        if self.lam_scale is LamScale.ESTIMATE:
            self._scale_lam()

    def _scale_lam(self) -> None:
        """dt Lambda = dt lam / |u_h|^2 (M, 4, 1) for the current estimates or A_hat_0
        (AdaptiveController._scale_lam, batched)."""
        norm = self.nominal_norm
        if self.lam_scale is LamScale.ESTIMATE:
            uh = np.clip(G * self.b_hat[:, :, 0], 0.0, 1.0)
            norm = np.clip((uh * uh).sum(axis=1), 0.25 * norm, 4.0 * norm)
        self.lam_dt = self.lam0_dt / norm[:, None, None]
