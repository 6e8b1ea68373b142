"""The Lyapunov-based adaptive law of the paper (Sec. III-A, eq. 6) and what a real vehicle needs.

With the tracking error e = beta - beta_d (beta = [z, phi, theta, psi]) and its rate e_dot::

    s = e_dot + K e                                     (sliding variable)
    v = beta_dd_d - 2 K e_dot - K^2 e + g               (desired [z_dd + g, w_dot])
    u = A_hat^-1 v            (N = 4)
    u = A_hat^T (A_hat A_hat^T)^-1 v   (N > 4)
    A_hat_dot = Lambda s u^T                            (eq. 6)

With V = 1/2 s^T s + 1/2 trace(A_tilde^T Lambda^-1 A_tilde) this gives V_dot = -s^T K s (the
paper's proof).  The proof assumes no saturation, no noise and an invertible A_hat; the named,
switchable parts below (docs/controller.md; Ioannou & Sun, *Robust Adaptive Control*) cover the
rest:

* command limits -- each rotor's u is clipped to [c_min^2, c_max^2] and the update uses the
  command actually applied, so the estimate does not wind up while saturated;
* collective desaturation (``desaturate_collective``) -- a rotor above its limit is first relieved
  by lowering the collective along A_hat^+ e_z (PX4's mixer does the same, and so does the PID
  baseline), so the torques survive and a vehicle at full throttle keeps its attitude;
  :mod:`companion.core.allocation` explains it;
* projection -- every entry of A_hat stays in a box around A_hat_0 with its sign kept
  (ratio bounds, as Paparazzi's INDI does), near-zero nominal entries in a small band;
* conditioning guard -- an update whose result is ill-conditioned in the unit-free input space,
  cond(A_hat_0^+ A_hat) (docs/controller.md, Conditioning guard), is refused and A_hat keeps its
  last good value, so the command never comes from a near-singular estimate; the check reuses the
  one 4 x 4 inverse the right inverse needs (:func:`unit_free_condition_sq`);
* dead-zone -- no adaptation while V' = 1/2 s^T s is below a threshold (noise floor);
* leakage -- sigma-modification (-sigma (A_hat - A_hat_0)) or e-modification
  (-sigma |s| (A_hat - A_hat_0)) against noise-driven drift;
* decorrelated regressor (``regressor_tau``) -- the update uses a first-order low-pass of the
  applied command, u_f (time constant ``regressor_tau``, updated every cycle), instead of u
  itself: A_hat_dot = Lambda s u_f^T.  Why: s and u are computed from the same noisy sample
  (s = e_dot + K e, while u = A_hat^+ v with v = -2K e_dot - K^2 e + ...), so their noise parts are
  correlated with a fixed negative sign, E[s_n u_n^T] ~ -(2K sigma_rate^2 + K^3 sigma_att^2)
  A_hat^+-scaled.  On the axes a hover hardly excites (attitude, above all yaw, whose
  effectiveness per unit u is smallest) this bias shrinks A_hat steadily, i.e. raises the loop
  gain A / A_hat until a limit cycle saturates the rotors (docs/controller.md, Decorrelated
  regressor).  A low-pass with tau >> one sample
  is nearly uncorrelated with this cycle's noise, and with tau << the ~2.5 s convergence time it
  carries the excitation the law learns from (hover level, activation, payload) almost unchanged;
  the proof's V_dot = -s^T K s picks up the term s^T A_tilde (u - u_f), small while u varies
  slowly.  ``regressor_tau = 0`` is the paper's law (u_f = u).
* scheduled adaptation gain (``gain_schedule``) -- per axis, Lambda is scaled by
  rho_i = min(rho_max, rho_min + (1 - rho_min) (s_bar_i / s_ref_i)^2), where s_bar is a
  first-order low-pass of s (time constant ``schedule_tau``): A_hat_dot = Lambda P s u_f^T with
  P = diag(rho), i.e. eq. (6) with a time-varying gain.  Why: after convergence s is sensor
  noise of zero mean, and eq. (6) integrates it into A_hat; that noise-driven motion is what
  lifts the adaptive law's noise floor (docs/campaign.md).  A real model error (take-off, a
  payload, a weak motor) gives a *persistent* s whose low-pass stands far above the noise's,
  which ``schedule_s_ref`` separates (docs/controller.md, Gain schedule).  So at the floor
  Lambda falls to about rho_min Lambda -- but does not stop, unlike the dead-zone, so A_hat
  keeps tracking slow changes, and without pulling it toward A_hat_0, unlike leakage -- while
  a transient gets rho_max Lambda (rho_max Lambda must stay below K^2 on every axis,
  AdaptiveGains).  The cancellation in the paper's proof (V_dot = -s^T K s) is exact where
  rho = 1; elsewhere V_dot = -s^T K s - s^T (I - P) A_tilde u_f (besides the regressor's term
  above), a partial cancellation like a dead-zone's.
  Moving set-points (a step, a figure-8) give persistent but small errors that the schedule
  would treat as noise, so while the
  flight core reports the horizontal reference moving (``reference_moving``, and for
  :data:`companion.core.flight.MOVING_HOLD` s after) rho = 1 (``schedule_off_while_moving``): the
  errors of a moving reference are not the noise the schedule is for.  Hover, take-off and
  the fault scenarios never move it horizontally, so their figures are unchanged.
  ``gain_schedule = False`` is eq. (6)'s constant Lambda.
* torque bias (``torque_bias``) -- an adaptive disturbance estimate d_hat per axis for the model
  beta_dd = A u - g + d, d an unknown, slowly varying acceleration (rotor drag's moment about the
  CM, an offset CM).  The command becomes A_hat u = v - d_hat and the update is

      d_hat_dot = Gamma P s                               (Gamma = ``bias_gain``, P the schedule's)

  Derivation: with A_tilde = A_hat - A and d_tilde = d_hat - d, the error obeys
  e_dd = A u - g + d - beta_dd_d = -2K e_dot - K^2 e - A_tilde u - d_tilde, so
  s_dot = -K s - A_tilde u - d_tilde.  V = 1/2 s^T s + 1/2 trace(A_tilde^T Lambda^-1 A_tilde)
  + 1/2 d_tilde^T Gamma^-1 d_tilde gives V_dot = -s^T K s - s^T A_tilde u - s^T d_tilde
  + s^T A_tilde u (eq. 6) + d_tilde^T Gamma^-1 d_hat_dot, and d_hat_dot = Gamma s cancels the
  last pair: V_dot = -s^T K s again (for constant d; with the gain schedule's P != I the
  cancellation is partial, -s^T (I - P) d_tilde, as for Lambda).  A positive d pushes beta up,
  so e and s grow positive, d_hat grows and the command takes it off.  Each entry stays in
  [-bias_max_i, bias_max_i] (projection to a box, the anti-windup); the update stops while the
  command saturates (the applied command would not carry the estimate) and while adaptation is
  off (set_adapting: d_hat is then held, as A_hat is, so the nominal law and the paper's "before"
  phase are eq. 6's PD); :meth:`AdaptiveController.reset` zeroes it.  Time scale: near hover
  eq. (6) moves A_tilde u at lam s, so both integrators act on the same s,
  s_dd + K s_dot + (lam + Gamma) s = 0 per axis, and Gamma + lam must stay within the bound
  eq. (6) keeps alone, 0.5 K^2 on z and 0.6 K^2 on the attitude axes (AdaptiveGains;
  :func:`check_bias_gain`).  Gamma is in 1/s^2 as it stands (d does not scale with u, so no
  hover-command normalisation); z gets none by default: the thrust row's update already takes
  up a constant thrust offset and spends 3 of z's 3.1 (docs/controller.md, Torque bias).  Off
  (the default) is eq. (6) exactly.
* tilt compensation of thrust (optional; off reproduces the paper).

The update is integrated explicitly at the control rate: A_hat[k+1] = A_hat[k] + dt * A_hat_dot.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from enum import StrEnum
from itertools import chain
from operator import mul

import numpy as np

from companion.core.allocation import lower_collective
from companion.core.constants import G
from companion.core.errors import ConfigError


class Leakage(StrEnum):
    NONE = "none"
    SIGMA = "sigma"
    E_MOD = "e"


class LamScale(StrEnum):
    """Whose hover command ``lam`` is per unit of (AdaptiveGains)."""

    ESTIMATE = "estimate"
    NOMINAL = "nominal"


@dataclass(frozen=True)
class AdaptiveGains:
    """K and Lambda of eq. (6), per axis [z, phi, theta, psi].

    ``lam`` is Lambda per unit of the hover command, in 1/s^2 as K^2: the update is
    A_hat_dot = (lam / |u_h|^2) s u^T with u_h = A_hat^+ [g, 0, 0, 0] the hover command of the
    current estimate (``lam_scale = "estimate"``, the default) or of A_hat_0 (``"nominal"``)
    (:func:`hover_norm_sq`, :func:`estimate_hover_norm_sq`), so that near hover the model
    error's projection on the command, A_tilde u, obeys d(A_tilde u)/dt = -lam s |u|^2/|u_h|^2:
    with s_dot = -K s + A_tilde u this is s_dd + K s_dot + lam' s = 0, lam' = lam |u|^2/|u_h|^2,
    a time constant of about K / lam' seconds (damped while lam' < K^2 / 4).  Eq. (6)'s own
    Lambda s u^T learns ~|u|^2 faster on a weak vehicle than on a strong one.  Scaled by the
    nominal hover command, lam' still carries (true / nominal effectiveness)^-2 of a crude
    A_hat_0 (a vehicle 1.5 x stronger than its estimate adapts 2.3 x slower); scaled by the
    estimate's, |u_h| follows the hover command the vehicle really needs as A_hat learns it, so
    lam' -> lam whatever the vehicle and however crude its estimate.  The factor is clamped to
    [1/4, 4] x the nominal one (the projection box bounds it about as much).  With "nominal" the
    factor is a constant positive scaling of eq. (6) and the proof holds with V's trace term
    scaled by it; with "estimate" it changes only as fast as A_hat does, and V_dot gains
    1/2 sum_i (d|u_h|^2/dt / lam_i) |A_tilde_i|^2, which vanishes as A_hat settles: that V is
    then not monotone (in the noiseless flight of tests/sitl/test_closed_loop.py it rises 28 %
    while |A_tilde u| falls 180-fold), and no proof is given for this form; it is measured in the
    campaign.
    Bound, in the same terms: lam below about 0.5 K^2 on z and 0.6 K^2 on the attitude axes, and
    schedule_max x lam for the gain schedule's transients (Robustness), and lam + bias_gain for the
    torque-bias estimate (:func:`check_bias_gain`).  Hover alone does not find it (no limit cycle at
    1.4 K^2 on z, 0.9 K^2 on roll and pitch, gain schedule off); the transients do: the payload
    flight's recovery is what a faster z lam spoils first (docs/vehicle-bring-up.md, Adaptation
    speed).  The configuration refuses schedule_max x lam > K^2 on any axis (lam > K^2 with the
    schedule off; :func:`check_lam`).  The defaults (3, 20, 20, 2) are 0.48 K^2 on z and 0.31 and
    0.13 K^2 on the attitude axes.  The paper's own Lambda (4, 20, 20, 2) on its vehicle is
    :data:`companion.core.config.PAPER_LAM` with ``lam_scale = "nominal"``, which the paper's
    experiment flies.  Yaw adapts slowest: it is the weakest axis per unit u, so its row of A_hat
    moves most per unit of noise, and every rotor's command carries that noise into thrust and
    roll/pitch through the (unlearned) yaw column of the crude model.
    """

    k: tuple[float, float, float, float] = (2.5, 8.0, 8.0, 4.0)
    lam: tuple[float, float, float, float] = (3.0, 20.0, 20.0, 2.0)
    lam_scale: LamScale = LamScale.ESTIMATE

    def validate(self, prefix: str = "control.gains") -> None:
        if not isinstance(self.lam_scale, LamScale):
            raise ConfigError(
                f"{prefix}.lam_scale",
                f"must be one of {[x.value for x in LamScale]}, not {self.lam_scale!r}",
            )
        for name, values in (("k", self.k), ("lam", self.lam)):
            if len(values) != 4:
                raise ConfigError(
                    f"{prefix}.{name}", f"needs 4 values [z, phi, theta, psi], got {len(values)}"
                )
            for i, v in enumerate(values):
                if not isinstance(v, int | float) or not math.isfinite(v) or v <= 0:
                    raise ConfigError(
                        f"{prefix}.{name}[{i}]", f"must be a finite number > 0, got {v}"
                    )


@dataclass(frozen=True)
class Robustness:
    """The parts beyond the paper, each switchable. Defaults are the flight-tested ones.

    ``max_condition`` bounds the guard's measure, the Frobenius condition ||X||_F ||X^+||_F of
    A_hat in the unit-free input space (X = R^-1 A_hat, :func:`unit_free_condition_sq`): 4 at
    A_hat_0 and between cond_2 and 4 cond_2 of A_hat_0^+ A_hat, so 50 always refuses
    cond_2 > 50 and never refuses cond_2 <= 12.5 (about 1.3-1.5 for a true A;
    docs/controller.md, Conditioning guard).

    ``gain_schedule`` and its ``schedule_*`` settings (module docstring) are measured in the
    SITL campaign only, not yet in flight; so is ``torque_bias`` with ``bias_gain`` (Gamma per
    axis [z, phi, theta, psi], 1/s^2) and ``bias_max`` (the box of d_hat, m/s^2 and rad/s^2),
    off by default (docs/campaign.md, "The torque-bias estimate, off and on").
    """

    c_min: float = 0.0
    c_max: float = 1.0
    projection: bool = True
    projection_ratio: tuple[float, float] = (0.25, 4.0)
    projection_zero_band: float = 0.25
    condition_guard: bool = True
    max_condition: float = 50.0
    dead_zone: float = 0.0
    leakage: Leakage = Leakage.NONE
    sigma: float = 0.0
    tilt_compensation: bool = False
    min_tilt_cos: float = 0.5
    regressor_tau: float = 0.2
    desaturate_collective: bool = True
    gain_schedule: bool = True
    schedule_tau: float = 0.5  # s, low-pass of s that the schedule reads
    schedule_min: float = 0.1  # rho at s_bar = 0 (the noise floor)
    schedule_max: float = 1.25  # rho of a transient; keep rho_max Lambda < K^2
    schedule_s_ref: tuple[float, float, float, float] = (0.02, 0.08, 0.08, 0.05)  # m/s, rad/s
    schedule_off_while_moving: bool = True  # rho = 1 while the horizontal reference moves
    torque_bias: bool = False  # adaptive disturbance estimate d_hat (module docstring)
    bias_gain: tuple[float, float, float, float] = (0.0, 10.0, 10.0, 2.0)  # Gamma, 1/s^2
    bias_max: tuple[float, float, float, float] = (1.0, 5.0, 5.0, 2.0)  # m/s^2, rad/s^2

    def validate(self, prefix: str = "control.robustness") -> None:
        if not (0.0 <= self.c_min < self.c_max <= 1.0):
            raise ConfigError(
                f"{prefix}.c_min", f"need 0 <= c_min < c_max <= 1, got {self.c_min}, {self.c_max}"
            )
        lo, hi = self.projection_ratio
        if not (0.0 < lo < 1.0 < hi and math.isfinite(hi)):
            raise ConfigError(
                f"{prefix}.projection_ratio",
                f"need 0 < low < 1 < high, got {self.projection_ratio}",
            )
        if not (0.0 <= self.projection_zero_band <= 1.0):
            raise ConfigError(f"{prefix}.projection_zero_band", "must be in [0, 1]")
        if not (self.max_condition > 1.0 and math.isfinite(self.max_condition)):
            raise ConfigError(
                f"{prefix}.max_condition", f"must be a finite number > 1, got {self.max_condition}"
            )
        if not (self.dead_zone >= 0.0 and math.isfinite(self.dead_zone)):
            raise ConfigError(f"{prefix}.dead_zone", f"must be >= 0, got {self.dead_zone}")
        if not (self.sigma >= 0.0 and math.isfinite(self.sigma)):
            raise ConfigError(f"{prefix}.sigma", f"must be >= 0, got {self.sigma}")
        if not (0.0 < self.min_tilt_cos <= 1.0):
            raise ConfigError(f"{prefix}.min_tilt_cos", "must be in (0, 1]")
        if not (self.regressor_tau >= 0.0 and math.isfinite(self.regressor_tau)):
            raise ConfigError(
                f"{prefix}.regressor_tau", f"must be >= 0 (seconds), got {self.regressor_tau}"
            )
        if not (self.schedule_tau > 0.0 and math.isfinite(self.schedule_tau)):
            raise ConfigError(
                f"{prefix}.schedule_tau", f"must be > 0 (seconds), got {self.schedule_tau}"
            )
        if not (0.0 < self.schedule_min <= 1.0):
            raise ConfigError(
                f"{prefix}.schedule_min", f"must be in (0, 1], got {self.schedule_min}"
            )
        if not (self.schedule_max >= 1.0 and math.isfinite(self.schedule_max)):
            raise ConfigError(f"{prefix}.schedule_max", f"must be >= 1, got {self.schedule_max}")
        if len(self.schedule_s_ref) != 4:
            raise ConfigError(
                f"{prefix}.schedule_s_ref",
                f"needs 4 values [z, phi, theta, psi], got {len(self.schedule_s_ref)}",
            )
        for i, v in enumerate(self.schedule_s_ref):
            if not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
                raise ConfigError(f"{prefix}.schedule_s_ref[{i}]", f"must be > 0, got {v}")
        for name in ("bias_gain", "bias_max"):
            values = getattr(self, name)
            if len(values) != 4:
                raise ConfigError(
                    f"{prefix}.{name}", f"needs 4 values [z, phi, theta, psi], got {len(values)}"
                )
            for i, v in enumerate(values):
                if not (isinstance(v, int | float) and math.isfinite(v) and v >= 0):
                    raise ConfigError(f"{prefix}.{name}[{i}]", f"must be >= 0, got {v}")


#: the bound on eq. (6)'s lam plus the bias gain Gamma as a fraction of K^2, per axis
#: [z, phi, theta, psi] (AdaptiveGains, the bound)
BIAS_GAIN_BOUND = (0.5, 0.6, 0.6, 0.6)


def check_lam(robust: Robustness, gains: AdaptiveGains, prefix: str = "control.gains") -> None:
    """Refuse an adaptation gain past the hard bound: rho_max lam_i <= K_i^2 on every axis.

    rho_max is ``schedule_max`` with the gain schedule on (a transient adapts at rho_max lam)
    and 1 with it off.  At the bound s_dd + K s_dot + rho_max lam s = 0 has a damping ratio
    of 0.5; the recommended tuning is well inside it, :data:`BIAS_GAIN_BOUND` (0.5 K^2 on z, 0.6
    on the attitude axes; AdaptiveGains).  Raises ConfigError naming ``{prefix}.lam[i]``.
    """
    rho = robust.schedule_max if robust.gain_schedule else 1.0
    axes = zip(gains.lam, gains.k, BIAS_GAIN_BOUND, strict=True)
    for i, (lam, k, advised) in enumerate(axes):
        if rho * lam > k * k * (1.0 + 1e-9):  # 1e-9: rounding of K^2 / rho
            scheduled = f" x schedule_max {rho:g}" if robust.gain_schedule else ""
            raise ConfigError(
                f"{prefix}.lam[{i}]",
                f"{lam:g}{scheduled} exceeds K^2 = {k * k:g} (K = {k:g}): keep lam <= "
                f"{k * k / rho:.3g} (about {advised * k * k:.3g} recommended)",
            )


def check_bias_gain(
    robust: Robustness, gains: AdaptiveGains, prefix: str = "control.robustness"
) -> None:
    """Refuse a torque-bias gain whose integrator with eq. (6)'s crosses the stability bound.

    Near hover both the update of A_hat (at lam per unit hover command) and the bias estimate
    (at Gamma) integrate s on each axis: s_dd + K s_dot + (lam + Gamma) s = 0 (module docstring),
    so with ``torque_bias`` on, every axis with Gamma_i > 0 needs
    lam_i + Gamma_i <= :data:`BIAS_GAIN_BOUND` [i] K_i^2.  Raises ConfigError naming
    ``{prefix}.bias_gain[i]``.
    """
    if not robust.torque_bias:
        return
    axes = zip(robust.bias_gain, gains.lam, gains.k, BIAS_GAIN_BOUND, strict=True)
    for i, (gamma, lam, k, bound) in enumerate(axes):
        limit = bound * k * k - lam
        if gamma > 0.0 and gamma > limit + 1e-9 * k * k:  # 1e-9: rounding of bound K^2 - lam
            raise ConfigError(
                f"{prefix}.bias_gain[{i}]",
                f"{gamma} with lam {lam} exceeds {bound} K^2 = "
                f"{bound * k * k:g} (K = {k}): keep bias_gain <= {max(limit, 0.0):.3g}",
            )


@dataclass
class AdaptiveStats:
    """Counters of everything the robustness parts did, for logs and telemetry."""

    updates: int = 0
    skipped_dead_zone: int = 0
    projected: int = 0
    rejected_ill_conditioned: int = 0
    fallbacks: int = 0
    saturated_cycles: int = 0
    bias_clipped: int = 0  # torque-bias updates that hit the box (bias_max)


@dataclass
class ControlOutput:
    """One cycle of the law: the applied command, and what produced it."""

    u: tuple[float, ...]  # applied (limited) normalized input u = c^2, length N
    c: tuple[float, ...]  # per-motor command sqrt(u) in [0, 1]
    s: tuple[float, float, float, float]
    v: tuple[float, float, float, float]  # the commanded v (less d_hat with torque_bias)
    v_prime: float  # V' = 1/2 s^T s (paper Fig. 8)
    saturated: bool
    adapted: bool


def hover_norm_sq(a0: np.ndarray) -> float:
    """|u_h|^2 of the nominal hover command u_h = A_hat_0^+ [g, 0, 0, 0] (eq. 6's right
    inverse, each entry clipped to [0, 1]): the scale of the regressor u in eq. (6) near hover,
    about N / (thrust-to-weight)^2; ``a0`` 4 x N, or a stack (M, 4, N) giving M values."""
    a0 = np.asarray(a0, dtype=float)
    stack = a0.reshape(-1, 4, a0.shape[-1])
    gram = stack @ np.swapaxes(stack, 1, 2)
    u = np.swapaxes(stack, 1, 2) @ np.linalg.solve(gram, np.array([G, 0.0, 0.0, 0.0])[:, None])
    u = np.clip(u[..., 0], 0.0, 1.0)
    norm = np.maximum((u * u).sum(axis=-1), 1e-12)
    return float(norm[0]) if a0.ndim == 2 else norm


def estimate_hover_norm_sq(b_rows: list[tuple[float, ...]], nominal: float) -> float:
    """|u_h|^2 of the estimate's hover command u_h = A_hat^+ [g, 0, 0, 0], from A_hat's right
    inverse given one 4-tuple per rotor (each entry of u_h clipped to [0, 1] as
    :func:`hover_norm_sq` does), clamped to [nominal / 4, 4 nominal] (AdaptiveGains)."""
    total = 0.0
    for row in b_rows:
        x = G * row[0]
        x = 0.0 if x < 0.0 else 1.0 if x > 1.0 else x
        total += x * x
    lo, hi = 0.25 * nominal, 4.0 * nominal
    return lo if total < lo else hi if total > hi else total


def projection_box(a0: np.ndarray, robust: Robustness) -> tuple[np.ndarray, np.ndarray]:
    """The projection's bounds (lo, hi) around A_hat_0 (4 x N, or a stack (M, 4, N)): each entry
    within ``projection_ratio`` of its nominal value with its sign kept; entries that are zero
    in A_hat_0 (below 1e-6 of their row's largest) within +-``projection_zero_band`` x that."""
    lo_r, hi_r = robust.projection_ratio
    row_scale = np.abs(a0).max(axis=-1, keepdims=True)
    band = robust.projection_zero_band * row_scale * np.ones_like(a0)
    small = np.abs(a0) < 1e-6 * row_scale
    lo = np.where(a0 > 0, lo_r * a0, hi_r * a0)
    hi = np.where(a0 > 0, hi_r * a0, lo_r * a0)
    return np.where(small, -band, lo), np.where(small, band, hi)


def gram_upper(columns: list[float]) -> tuple[float, ...]:
    """The upper triangle of G = A A^T (00, 01, 02, 03, 11, 12, 13, 22, 23, 33) of a 4 x N
    matrix A given column by column (``columns[4 j + i]`` = A[i, j]): sum over the rotors of
    each column's outer product with itself."""
    g00 = g01 = g02 = g03 = g11 = g12 = g13 = g22 = g23 = g33 = 0.0
    it = iter(columns)
    for x0, x1, x2, x3 in zip(it, it, it, it, strict=True):
        g00 += x0 * x0
        g01 += x0 * x1
        g02 += x0 * x2
        g03 += x0 * x3
        g11 += x1 * x1
        g12 += x1 * x2
        g13 += x1 * x3
        g22 += x2 * x2
        g23 += x2 * x3
        g33 += x3 * x3
    return g00, g01, g02, g03, g11, g12, g13, g22, g23, g33


def inverse_sym4(g: tuple[float, ...]) -> tuple[float, ...] | None:
    """Inverse of a symmetric 4 x 4 matrix, both as their upper triangles (:func:`gram_upper`'s
    order), by cofactors (2 x 2 minors of the top and bottom row pairs); None if the
    determinant is zero or not finite (NaN or infinity in ``g``)."""
    a00, a01, a02, a03, a11, a12, a13, a22, a23, a33 = g
    s0 = a00 * a11 - a01 * a01
    s1 = a00 * a12 - a01 * a02
    s2 = a00 * a13 - a01 * a03
    s3 = a01 * a12 - a11 * a02
    s4 = a01 * a13 - a11 * a03
    s5 = a02 * a13 - a12 * a03
    c0 = a02 * a13 - a03 * a12
    c1 = a02 * a23 - a03 * a22
    c2 = a02 * a33 - a03 * a23
    c3 = a12 * a23 - a13 * a22
    c4 = a12 * a33 - a13 * a23
    c5 = a22 * a33 - a23 * a23
    det = s0 * c5 - s1 * c4 + s2 * c3 + s3 * c2 - s4 * c1 + s5 * c0
    if not (det != 0.0 and math.isfinite(det)):
        return None
    d = 1.0 / det
    return (
        (a11 * c5 - a12 * c4 + a13 * c3) * d,
        (a02 * c4 - a01 * c5 - a03 * c3) * d,
        (a13 * s5 - a23 * s4 + a33 * s3) * d,
        (a22 * s4 - a12 * s5 - a23 * s3) * d,
        (a00 * c5 - a02 * c2 + a03 * c1) * d,
        (a23 * s2 - a03 * s5 - a33 * s1) * d,
        (a02 * s5 - a22 * s2 + a23 * s1) * d,
        (a03 * s4 - a13 * s2 + a33 * s0) * d,
        (a12 * s2 - a02 * s4 - a23 * s0) * d,
        (a02 * s3 - a12 * s1 + a22 * s0) * d,
    )


def right_inverse(columns: list[float], gram_inv: tuple[float, ...]) -> list[tuple[float, ...]]:
    """A^T (A A^T)^-1 (A^-1 for N = 4), N x 4, one row per rotor: each of A's columns times the
    symmetric ``gram_inv`` (upper triangle)."""
    i00, i01, i02, i03, i11, i12, i13, i22, i23, i33 = gram_inv
    it = iter(columns)
    return [
        (
            x0 * i00 + x1 * i01 + x2 * i02 + x3 * i03,
            x0 * i01 + x1 * i11 + x2 * i12 + x3 * i13,
            x0 * i02 + x1 * i12 + x2 * i22 + x3 * i23,
            x0 * i03 + x1 * i13 + x2 * i23 + x3 * i33,
        )
        for x0, x1, x2, x3 in zip(it, it, it, it, strict=True)
    ]


def trace_weights(m: np.ndarray) -> tuple[float, ...]:
    """Weights w with tr(G M) = sum(g_k w_k) for a symmetric G given as its upper triangle
    (:func:`gram_upper`) and a symmetric 4 x 4 ``m``: the off-diagonal entries count twice."""
    m = np.asarray(m, dtype=float)
    return tuple(float(m[i, j]) * (1.0 if i == j else 2.0) for i in range(4) for j in range(i, 4))


def unit_free_condition_sq(
    gram: tuple[float, ...],
    gram_inv: tuple[float, ...],
    gram0_inv_weights: tuple[float, ...],
    gram0_weights: tuple[float, ...],
) -> float:
    """Squared Frobenius condition of A_hat in the unit-free input space, without an SVD.

    ``gram`` = A_hat A_hat^T and ``gram_inv`` its inverse (upper triangles, :func:`gram_upper`,
    :func:`inverse_sym4`); the weights are :func:`trace_weights` of A_hat_0 A_hat_0^T's inverse
    and of A_hat_0 A_hat_0^T.  With R R^T = A_hat_0 A_hat_0^T, the matrices A_hat_0^+ A_hat
    (N x N, the unit-free cond(A_hat_0^-1 A_hat) for N > 4) and X = R^-1 A_hat (4 x N) share
    their non-zero singular values s_i, and P = X X^T = R^-1 A_hat A_hat^T R^-T needs no
    inverse of its own:

        tr(P) tr(P^-1) = tr(gram gram0^-1) tr(gram^-1 gram0) = (sum s_i^2) (sum s_i^-2)
                       = (||X||_F ||X^+||_F)^2,

    so the square root bounds cond_2 = s_max / s_min: cond_2 <= sqrt(this) <= 4 cond_2 (four
    rows); it is 4 at A_hat = A_hat_0.  A NaN or infinity in ``gram`` or ``gram_inv`` (a
    non-finite or exactly singular estimate) propagates into the result.
    """
    return sum(map(mul, gram, gram0_inv_weights)) * sum(map(mul, gram_inv, gram0_weights))


@dataclass
class AdaptiveController:
    """Eq. (6) with limits, projection, conditioning guard, dead-zone, leakage, gain schedule
    and the optional torque-bias estimate.

    ``a0`` is the nominal matrix A_hat_0 of eq. (4) (4 x N); ``rate_hz`` the control rate the
    update is discretized at.  Call :meth:`update` once per control period.
    ``gains``, ``robust`` and ``rate_hz`` are taken as validated: their checks are the
    configuration's (:meth:`companion.core.config.ControlConfig.validate`, run by the loader).
    """

    a0: np.ndarray
    gains: AdaptiveGains = field(default_factory=AdaptiveGains)
    robust: Robustness = field(default_factory=Robustness)
    rate_hz: float = 50.0
    adapting: bool = False
    #: the flight core's word that the horizontal position reference is moving (a trajectory,
    #: a set-point change); with ``schedule_off_while_moving`` the gain schedule then gives
    #: rho = 1, eq. (6)'s own Lambda (module docstring)
    reference_moving: bool = False
    stats: AdaptiveStats = field(default_factory=AdaptiveStats)

    def __post_init__(self) -> None:
        a0 = np.array(self.a0, dtype=float)
        if a0.ndim != 2 or a0.shape[0] != 4 or a0.shape[1] < 4:
            raise ConfigError("a0", f"must be 4 x N with N >= 4, got shape {a0.shape}")
        if not np.all(np.isfinite(a0)):
            raise ConfigError("a0", "contains NaN or infinity")
        self.a0 = a0
        self.n = a0.shape[1]
        self.dt = 1.0 / self.rate_hz
        self._k = tuple(float(x) for x in self.gains.k)
        self._2k = tuple(2.0 * x for x in self._k)  # eq. (6)'s 2K and K^2, per axis
        self._kk = tuple(x * x for x in self._k)
        sv = np.linalg.svd(a0 / np.abs(a0).max(axis=1, keepdims=True), compute_uv=False)
        if sv[-1] < 1e-9 * sv[0]:
            raise ConfigError(
                "a0", "nominal matrix is singular: the rotor layout cannot control all four axes"
            )
        #: |u_h|^2 of A_hat_0's hover command (AdaptiveGains)
        self.nominal_hover_norm_sq = hover_norm_sq(a0)
        gram0 = a0 @ a0.T  # constant: the guard reads the estimate's Gram matrix through it
        self._gram0_weights = trace_weights(gram0)
        self._gram0_inv_weights = trace_weights(np.linalg.inv(gram0))
        # X = R^-1 A_hat with R R^T = A_hat_0 A_hat_0^T: A_hat in the unit-free input space
        self._unit_free = np.linalg.inv(np.linalg.cholesky(gram0))
        self._max_condition_sq = self.robust.max_condition**2
        self._lo, self._hi = projection_box(a0, self.robust)
        self._lo_columns, self._hi_columns = _columns(self._lo), _columns(self._hi)
        self._a0_columns = _columns(a0)
        self._u_min = self.robust.c_min**2
        self._u_max = self.robust.c_max**2
        tau = self.robust.regressor_tau
        self._reg_alpha = 1.0 if tau == 0.0 else self.dt / (tau + self.dt)
        self._sched_alpha = self.dt / (self.robust.schedule_tau + self.dt)
        self._sched_inv_ref = tuple(1.0 / float(x) for x in self.robust.schedule_s_ref)
        self._bias_on = self.robust.torque_bias
        self._bias_gain_dt = tuple(float(x) * self.dt for x in self.robust.bias_gain)
        self._bias_max = tuple(float(x) for x in self.robust.bias_max)
        self.reset()

    # -- estimate management -------------------------------------------------------------
    # The estimate lives in plain floats, column by column (``_a_columns[4 j + i]`` =
    # A_hat[i, j], rotor j's effect on axis i), its right inverse as one 4-tuple per rotor, and
    # no numpy call is on the path of a cycle that does not saturate: at 4 x N numpy's per-call
    # overhead costs more than the arithmetic, most of all on the cold caches after the loop's
    # sleep between cycles (docs/benchmarks.md).

    def reset(self, a_hat: np.ndarray | None = None) -> None:
        """Restart from A_hat_0 (or from a given estimate, e.g. one learned earlier)."""
        start = self.a0 if a_hat is None else np.array(a_hat, dtype=float)
        if start.shape != self.a0.shape:
            raise ConfigError(
                "a_hat", f"shape {start.shape} does not match the rotor count ({self.a0.shape})"
            )
        columns = _columns(start)
        inverse = self._checked_right_inverse(columns)
        if inverse is None:
            raise ConfigError("a_hat", "estimate is ill-conditioned relative to A_hat_0")
        self._a_columns = columns
        self._b_rows = inverse
        self._scale_lam(inverse)
        self.u_filtered: list[float] | None = None  # the regressor's low-pass (seeded by u)
        self.s_filtered = [0.0, 0.0, 0.0, 0.0]  # the gain schedule's low-pass of s
        self.d_hat = [0.0, 0.0, 0.0, 0.0]  # the torque-bias estimate (m/s^2, rad/s^2)

    @property
    def a_hat(self) -> np.ndarray:
        """The current estimate A_hat (4 x N), a new array on every call."""
        return np.array(self._a_columns).reshape(self.n, 4).T.copy()

    @property
    def a_hat_flat(self) -> list[float]:
        """A_hat row by row as plain floats (``a_hat.ravel()``, the logs' layout); a new list
        on every call, so a reference handed to another thread never changes."""
        c = self._a_columns
        return [*c[0::4], *c[1::4], *c[2::4], *c[3::4]]

    @property
    def bias(self) -> tuple[float, float, float, float]:
        """The torque-bias estimate d_hat [z, phi, theta, psi] (m/s^2, rad/s^2; zeros unless
        ``torque_bias``)."""
        d = self.d_hat
        return d[0], d[1], d[2], d[3]

    def set_adapting(self, on: bool) -> None:
        """Switch the update of eq. (6) on or off (the paper switches it on mid-flight); the
        torque-bias estimate follows the same switch (held, not zeroed, while off)."""
        self.adapting = bool(on)

    def condition(self, a_hat: np.ndarray | None = None) -> float:
        """cond_2 of A_hat in the unit-free input space: of A_hat_0^+ A_hat on its row space
        (cond(A_hat_0^-1 A_hat) for N = 4); 1 at A_hat = A_hat_0."""
        a = self.a_hat if a_hat is None else a_hat
        return float(np.linalg.cond(self._unit_free @ a))

    def _checked_inverse(self, a_hat: np.ndarray) -> list[tuple[float, ...]] | None:
        """:meth:`_checked_right_inverse` of a 4 x N ``a_hat`` (N x 4, one row per rotor)."""
        return self._checked_right_inverse(_columns(a_hat))

    def _checked_right_inverse(self, columns: list[float]) -> list[tuple[float, ...]] | None:
        """The right inverse A_hat^T (A_hat A_hat^T)^-1 (A_hat^-1 for N = 4) of the estimate
        given column by column, or None if it is not finite or is ill-conditioned in the
        unit-free input space.

        One 4 x 4 inverse serves both: the guard (:func:`unit_free_condition_sq`, refused above
        ``max_condition`` squared) reads (A_hat A_hat^T)^-1 through the constant A_hat_0 A_hat_0^T,
        and that one finite check also catches NaN or infinity in the estimate and a singular
        A_hat A_hat^T.  An inverse whose guard value is not positive (it is >= 16 in exact
        arithmetic) is garbage from a numerically singular matrix and refused too.
        """
        gram = gram_upper(columns)
        gram_inv = inverse_sym4(gram)
        if gram_inv is None:
            return None
        cond_sq = unit_free_condition_sq(
            gram, gram_inv, self._gram0_inv_weights, self._gram0_weights
        )
        if not (0.0 < cond_sq < math.inf):  # False for NaN
            return None
        if self.robust.condition_guard and cond_sq > self._max_condition_sq:
            return None
        return right_inverse(columns, gram_inv)

    # -- the law ---------------------------------------------------------------------------
    def command(self, v: list[float]) -> tuple[list[float], bool]:
        """u = A_hat^-1 v (or the right inverse), limited per rotor; returns (u, saturated)."""
        v0, v1, v2, v3 = v
        u = [b0 * v0 + b1 * v1 + b2 * v2 + b3 * v3 for b0, b1, b2, b3 in self._b_rows]
        lo, hi = self._u_min, self._u_max
        saturated = False
        if self.robust.desaturate_collective and max(u) > hi:
            collective = np.array([[row[0] for row in self._b_rows]])  # A_hat^+ e_z
            u = lower_collective(np.array([u]), collective, hi)[0].tolist()
            saturated = True
        for i, x in enumerate(u):
            if x < lo:
                u[i] = lo
                saturated = True
            elif x > hi:
                u[i] = hi
                saturated = True
            elif x != x:  # NaN cannot happen with a checked inverse and finite v; be safe
                u[i] = lo
                saturated = True
        return u, saturated

    def update(
        self,
        e: tuple[float, float, float, float],
        e_dot: tuple[float, float, float, float],
        beta_dd_d: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0),
        tilt_cos: float = 1.0,
    ) -> ControlOutput:
        """One control period of eq. (6).

        ``e`` = beta - beta_d and ``e_dot`` its rate, both [z, phi, theta, psi] (yaw error
        already wrapped); ``beta_dd_d`` the desired acceleration; ``tilt_cos`` = cos(phi)cos(theta)
        for the optional tilt compensation.  Computes u from the current estimate, then
        advances the estimate by one step (if adapting).  Written out per axis in plain floats
        (four axes; loops and numpy calls would cost more than the arithmetic).
        """
        k0, k1, k2, k3 = self._k
        c0, c1, c2, c3 = self._2k
        q0, q1, q2, q3 = self._kk
        e0, e1, e2, e3 = e
        d0, d1, d2, d3 = e_dot
        f0, f1, f2, f3 = beta_dd_d
        s = (d0 + k0 * e0, d1 + k1 * e1, d2 + k2 * e2, d3 + k3 * e3)
        vv = [f0 - c0 * d0 - q0 * e0 + G, f1 - c1 * d1 - q1 * e1, f2 - c2 * d2 - q2 * e2,
              f3 - c3 * d3 - q3 * e3]  # fmt: skip
        if self._bias_on:  # A_hat u = v - d_hat (d_z a world-z acceleration, before the tilt)
            dh = self.d_hat
            vv = [vv[0] - dh[0], vv[1] - dh[1], vv[2] - dh[2], vv[3] - dh[3]]
        if self.robust.tilt_compensation:
            vv[0] /= max(tilt_cos, self.robust.min_tilt_cos)
        # NaN and infinity propagate into the sum
        if not math.isfinite(vv[0] + vv[1] + vv[2] + vv[3] + s[0] + s[1] + s[2] + s[3]):
            raise ValueError(f"non-finite tracking error: e={e}, e_dot={e_dot}")
        u, saturated = self.command(vv)
        if saturated:
            self.stats.saturated_cycles += 1
        uf, alpha = self.u_filtered, self._reg_alpha
        if uf is None or alpha == 1.0:
            uf = list(u)
        else:
            uf = [f + alpha * (x - f) for f, x in zip(uf, u, strict=True)]
        self.u_filtered = uf
        v_prime = 0.5 * (s[0] * s[0] + s[1] * s[1] + s[2] * s[2] + s[3] * s[3])
        s_update = s
        if self.robust.gain_schedule:  # s_bar follows s whether or not adaptation is on
            p0, p1, p2, p3 = self.schedule(s)
            s_update = (p0 * s[0], p1 * s[1], p2 * s[2], p3 * s[3])
        if self._bias_on and self.adapting and not saturated and v_prime >= self.robust.dead_zone:
            self._adapt_bias(s_update)
        adapted = self.adapting and self._adapt(s_update, uf, v_prime)
        c = tuple([math.sqrt(x) for x in u])
        return ControlOutput(
            u=tuple(u), c=c, s=s, v=tuple(vv), v_prime=v_prime, saturated=saturated,
            adapted=adapted,
        )  # fmt: skip

    def schedule(self, s: tuple[float, ...]) -> tuple[float, float, float, float]:
        """Advance the low-pass s_bar of s by one period; return the factors rho_i in
        [schedule_min, schedule_max] of eq. (6)'s Lambda (``gain_schedule``, module docstring):
        rho_i = min(rho_max, rho_min + (1 - rho_min) (s_bar_i / s_ref_i)^2)."""
        a = self._sched_alpha
        sb = self.s_filtered
        lo, hi = self.robust.schedule_min, self.robust.schedule_max
        if self.reference_moving and self.robust.schedule_off_while_moving:
            lo = hi = 1.0  # a moving set-point's errors are persistent, not noise
        rho = []
        for i in range(4):
            sb[i] += a * (s[i] - sb[i])
            x = sb[i] * self._sched_inv_ref[i]
            x *= x
            x = lo + (1.0 - lo) * x
            rho.append(hi if x >= hi else x)
        return rho[0], rho[1], rho[2], rho[3]

    def _adapt_bias(self, s: tuple[float, ...]) -> None:
        """d_hat += dt Gamma P s, each entry clipped to [-bias_max_i, bias_max_i] (``s`` already
        scaled by the gain schedule's P, as for :meth:`_adapt`)."""
        d = self.d_hat
        clipped = False
        for i in range(4):
            x = d[i] + self._bias_gain_dt[i] * s[i]
            hi = self._bias_max[i]
            if x > hi:
                x, clipped = hi, True
            elif x < -hi:
                x, clipped = -hi, True
            d[i] = x
        if clipped:
            self.stats.bias_clipped += 1

    def _adapt(self, s: tuple[float, ...], u: list[float], v_prime: float) -> bool:
        """A_hat += dt (Lambda P s u^T - leakage), projected; refused if ill-conditioned.

        ``u`` is the regressor: the applied command, low-passed if ``regressor_tau`` > 0; ``s``
        arrives already scaled by the gain schedule's P = diag(rho) (:meth:`schedule`; P = I
        unless ``gain_schedule``).  The dead-zone tests the unscaled V'.  Entry 4 j + i of the
        column-wise estimate moves by dt Lambda_i s_i u_j.
        """
        r = self.robust
        if v_prime < r.dead_zone:
            self.stats.skipped_dead_zone += 1
            return False
        l0, l1, l2, l3 = self._lam_dt
        step = (l0 * s[0], l1 * s[1], l2 * s[2], l3 * s[3]) * self.n  # dt Lambda P s, per entry
        u_each = chain.from_iterable(zip(u, u, u, u, strict=True))  # u_j, per entry
        a = self._a_columns
        if r.leakage is not Leakage.NONE and r.sigma > 0.0:
            gain = r.sigma if r.leakage is Leakage.SIGMA else r.sigma * math.sqrt(2.0 * v_prime)
            k = gain * self.dt
            nominal = self._a0_columns
            candidate = [
                x + g * uj - k * (x - x0)
                for x, g, uj, x0 in zip(a, step, u_each, nominal, strict=True)
            ]
        else:
            candidate = [x + g * uj for x, g, uj in zip(a, step, u_each, strict=True)]
        if r.projection:
            clipped = [
                lo if x < lo else hi if x > hi else x
                for x, lo, hi in zip(candidate, self._lo_columns, self._hi_columns, strict=True)
            ]
            if clipped != candidate:
                self.stats.projected += 1
            candidate = clipped
        inverse = self._checked_right_inverse(candidate)
        if inverse is None:
            self.stats.rejected_ill_conditioned += 1
            return False
        self._a_columns = candidate
        self._b_rows = inverse
        if self.gains.lam_scale is LamScale.ESTIMATE:
            self._scale_lam(inverse)
        self.stats.updates += 1
        return True

    def _scale_lam(self, b_rows: list[tuple[float, ...]]) -> None:
        """Set eq. (6)'s Lambda = lam / |u_h|^2 per axis for the estimate whose right inverse is
        ``b_rows`` (``lam_scale = "estimate"``) or for A_hat_0 (AdaptiveGains)."""
        nominal = self.nominal_hover_norm_sq
        if self.gains.lam_scale is LamScale.ESTIMATE:
            self.hover_norm_sq = estimate_hover_norm_sq(b_rows, nominal)
        else:
            self.hover_norm_sq = nominal
        #: eq. (6)'s Lambda, per axis: lam per unit of the hover command (AdaptiveGains)
        self.lam = tuple(float(x) / self.hover_norm_sq for x in self.gains.lam)
        self._lam_dt = tuple(x * self.dt for x in self.lam)

    def lyapunov(self, s: tuple[float, ...], a_true: np.ndarray) -> float:
        """The full V = 1/2 s^T s + 1/2 trace(A_tilde^T Lambda^-1 A_tilde) (needs the true A)."""
        a_tilde = self.a_hat - a_true
        lam = np.array(self.lam)[:, None]
        return 0.5 * float(np.dot(s, s)) + 0.5 * float(np.sum(a_tilde * a_tilde / lam))


def _columns(m: np.ndarray) -> list[float]:
    """A 4 x N matrix as plain floats, column by column (entry 4 j + i is m[i, j])."""
    return np.asarray(m, dtype=float).T.ravel().tolist()
