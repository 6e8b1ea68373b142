"""The lift-off check: do the body rates follow the torques A_hat_0 predicts for the commands?

A wrong spin (a mirrored layout, one reversed motor or propeller) or a wrong motor order cannot
be learned away (projection keeps every entry of A_hat at its nominal sign), and it shows in the
first moments of flight: the measured roll, pitch or yaw acceleration opposes the one the
commanded torque should give.  :class:`SpinUpDetector` is fed, every control cycle from lift-off
on, the applied command u (= c^2) and the gyro rates; it compares the measured rate changes with
those predicted by rows 1-3 of A_hat_0 (eq. 4) acting on u through the motor lag, per axis:

    w_a(t) = alpha_a + beta_a t + s_a P_a(t),   P(t) = integral of A_hat_0[1:4] u_lag dt

(alpha and beta absorb the initial rate and any constant torque, e.g. a CM offset).  With the
right layout s_a is positive (the ratio of true to estimated effectiveness, 0.25-4 inside the
projection box); a negative s_a, significant at :attr:`SpinUpConfig.min_t_stat`, fails the
axis.  The same fit is repeated with A_hat_0 modified by every single fault a bring-up can
have: all spins mirrored, one motor's spin reversed, two motors' order swapped; the fault that
explains the rates best (every s_a > 0, least residual) is named.  It does not fail the check
by itself: on the campaign's crude models a better-fitting single fault over a 1 s window is
noise as often as not (2 % of 300 random vehicles), so a passing verdict only mentions it.

:class:`LiftOffCheck` is what the flight core runs from every take-off command: the detector
from lift-off (``lift_height`` above where the take-off began; the ground holds the rates
before) for its window, and around it an envelope no take-off leaves, the last resort against a
fault the fit has not judged yet: roll or pitch beyond ``ground_tilt_max`` before lift-off or
``tilt_max`` after it, a rate beyond ``rate_max`` turning the vehicle away from its attitude
set-point, or no lift-off within ``liftoff_timeout`` s (too little thrust: a dead motor, a
propeller upside down or of the wrong hand).  A tip names the motors on the low side.  The
envelope is wide on purpose: a vehicle as mismatched as the campaign's random ones tips up to
30 degrees on the ground and 120 deg/s at lift-off, or brakes at 200 deg/s after sliding on the
ground, and the adaptive law still flies it; the sign test is what tells a wrong layout from a
crude one.

Pure: no clocks, the caller feeds samples at the control rate.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from itertools import combinations

import numpy as np

from companion.core.errors import ConfigError

#: s, the longest ``liftoff_timeout``: a motor that has not lifted the vehicle by then is not
#: going to
LIFTOFF_TIMEOUT_MAX = 30.0

AXES = ("roll", "pitch", "yaw")


@dataclass(frozen=True)
class SpinUpConfig:
    """``window`` s of flight the detector reads; ``min_samples`` before it may fail;
    ``motor_tau`` s, the motor lag applied to u; ``min_t_stat``: how many standard errors
    below zero s_a must be to fail; ``min_excitation``: rad/s of predicted rate change (its
    standard deviation over the window) below which an axis is not judged;
    ``hint_residual_ratio``: a passing verdict still names a single fault whose fit leaves less
    than this fraction of the configured layout's residual on some axis (a hint, not a failure:
    on crude models a short window's residuals overfit noise).  :class:`LiftOffCheck` (the
    flight core's, with ``enabled``): ``lift_height`` m of climb that is lift-off,
    ``ground_tilt_max`` and ``tilt_max`` rad of roll or pitch before and after it, ``rate_max``
    rad/s about any axis, ``liftoff_timeout`` s from the take-off command to lift-off; ``every``
    cycles between two
    verdicts (the fault search, 1 + N + N(N-1)/2 fits, runs only on a failure and at the
    window's end)."""

    enabled: bool = True
    ground_tilt_max: float = math.radians(35.0)
    tilt_max: float = math.radians(35.0)
    rate_max: float = 3.5
    lift_height: float = 0.01
    liftoff_timeout: float = 4.0
    every: int = 1
    window: float = 1.0
    min_samples: int = 6
    motor_tau: float = 0.03
    min_t_stat: float = 8.0
    min_excitation: float = 0.01
    hint_residual_ratio: float = 0.25

    def validate(self, prefix: str = "spinup") -> None:
        for name in ("window", "motor_tau", "min_t_stat", "min_excitation"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0.0) or (name == "window" and v == 0.0):
                raise ConfigError(f"{prefix}.{name}", f"must be a finite number > 0, got {v}")
        if self.min_samples < 4:
            raise ConfigError(f"{prefix}.min_samples", "must be >= 4")
        for name in ("rate_max", "lift_height", "liftoff_timeout"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0.0):
                raise ConfigError(f"{prefix}.{name}", f"must be a finite number > 0, got {v}")
        for name in ("ground_tilt_max", "tilt_max"):
            if not (0.0 < getattr(self, name) < math.pi / 2):
                raise ConfigError(f"{prefix}.{name}", "must be in (0, pi/2) rad")
        if self.every < 1:
            raise ConfigError(f"{prefix}.every", "must be >= 1")
        if self.liftoff_timeout > LIFTOFF_TIMEOUT_MAX:
            raise ConfigError(f"{prefix}.liftoff_timeout", f"must be at most "
                              f"{LIFTOFF_TIMEOUT_MAX:g} s (the check off: spinup.enabled = "
                              f"false), got {self.liftoff_timeout:g}")  # fmt: skip


@dataclass(frozen=True)
class SpinUpVerdict:
    """``ok`` False when an axis opposes its commanded torque; ``failed_axes`` those axes;
    ``ratios`` the fitted s_a per axis (NaN: not excited); ``suspect`` the best single fault
    ("" when none explains the rates better), ``motors`` its motors (1-based, PX4's numbers);
    ``reason`` one line for the operator; ``samples`` the samples read."""

    ok: bool
    failed_axes: tuple[str, ...]
    ratios: tuple[float, float, float]
    suspect: str
    motors: tuple[int, ...]
    reason: str
    samples: int


def _fit(w: np.ndarray, t: np.ndarray, p: np.ndarray) -> tuple[float, float, float]:
    """(s, its standard error, residual sum of squares) of w = alpha + beta t + s p."""
    x = np.column_stack([np.ones_like(t), t, p])
    coef, _, rank, _ = np.linalg.lstsq(x, w, rcond=None)
    r = w - x @ coef
    rss = float(r @ r)
    dof = max(len(w) - 3, 1)
    try:
        cov = np.linalg.inv(x.T @ x) * (rss / dof)
        se = math.sqrt(max(float(cov[2, 2]), 0.0))
    except np.linalg.LinAlgError:
        se = math.inf
    return float(coef[2]) if rank == 3 else 0.0, se, rss


def _faults(a0: np.ndarray) -> list[tuple[str, tuple[int, ...], np.ndarray]]:
    """Every single bring-up fault as (description, motors 1-based, its torque rows)."""
    rows = a0[1:4]
    n = rows.shape[1]
    out = [("every spin mirrored", tuple(range(1, n + 1)), rows * np.array([[1], [1], [-1]]))]
    for j in range(n):
        h = rows.copy()
        h[2, j] = -h[2, j]
        out.append(
            (f"motor {j + 1} spins the wrong way (motor or propeller reversed)", (j + 1,), h)
        )
    for i, j in combinations(range(n), 2):
        h = rows.copy()
        h[:, [i, j]] = h[:, [j, i]]
        out.append((f"motors {i + 1} and {j + 1} swapped (order or wiring)", (i + 1, j + 1), h))
    return out


class SpinUpDetector:
    """Feed :meth:`add` every control cycle from lift-off; :meth:`verdict` at any time."""

    def __init__(self, a0: np.ndarray, rate_hz: float, config: SpinUpConfig | None = None):
        self.config = config or SpinUpConfig()
        self.config.validate()
        self.a0 = np.asarray(a0, dtype=float)
        if self.a0.ndim != 2 or self.a0.shape[0] != 4:
            raise ConfigError("a0", f"must be 4 x N, got shape {self.a0.shape}")
        self.dt = 1.0 / rate_hz
        tau = self.config.motor_tau
        self._alpha = 1.0 if tau == 0.0 else self.dt / (tau + self.dt)
        self._u_lag: np.ndarray | None = None
        self._integral = np.zeros(self.a0.shape[1])
        self._u_int: list[np.ndarray] = []
        self._rates: list[tuple[float, float, float]] = []

    @property
    def samples(self) -> int:
        return len(self._rates)

    @property
    def full(self) -> bool:
        """The window is read: further samples are ignored."""
        return self.samples * self.dt >= self.config.window - 1e-9

    def add(self, u: tuple[float, ...] | list[float], rates: tuple[float, float, float]) -> None:
        """One cycle: the applied u (= c^2, per motor) and the body rates (p, q, r) rad/s, FLU."""
        if self.full:
            return
        x = np.asarray(u, dtype=float)
        self._u_lag = (
            x.copy() if self._u_lag is None else self._u_lag + self._alpha * (x - self._u_lag)
        )
        self._u_int.append(self._integral.copy())
        self._integral = self._integral + self._u_lag * self.dt
        self._rates.append((float(rates[0]), float(rates[1]), float(rates[2])))

    def _score(self, rows: np.ndarray, t, w, u_int) -> tuple[list[float], list[float], list]:
        pred = u_int @ rows.T  # predicted rate change per axis (T x 3)
        s_all, se_all, rss_all = [], [], []
        for a in range(3):
            s, se, rss = _fit(w[:, a], t, pred[:, a])
            excited = float(np.std(pred[:, a])) >= self.config.min_excitation
            s_all.append(s if excited else math.nan)
            se_all.append(se)
            rss_all.append(rss)
        return s_all, se_all, rss_all

    def verdict(self, search: bool = True) -> SpinUpVerdict:
        """The verdict on the samples so far (ok while too few to judge); ``search`` False skips
        the single-fault search while every axis follows its torque (a cheaper verdict, which
        names no suspect)."""
        n = self.samples
        nan3 = (math.nan, math.nan, math.nan)
        if n < self.config.min_samples:
            return SpinUpVerdict(True, (), nan3, "", (), f"{n} samples: too few to judge", n)
        t = np.arange(n) * self.dt
        w = np.array(self._rates)
        u_int = np.array(self._u_int)
        s, se, rss0 = self._score(self.a0[1:4], t, w, u_int)
        failed = tuple(
            AXES[a]
            for a in range(3)
            if not math.isnan(s[a]) and s[a] < 0.0 and s[a] < -self.config.min_t_stat * se[a]
        )
        ratios = (s[0], s[1], s[2])
        if not (failed or search):
            return SpinUpVerdict(True, (), ratios, "", (), "rates follow the commanded torques", n)
        # a fault explains the rates better when it leaves a fraction of the layout's residual
        # on some axis and no more on any: (description, motors, per-axis residual ratios)
        best: tuple[str, tuple[int, ...], list[float]] = ("", (), [math.inf])
        for name, motors, rows in _faults(self.a0):
            s_h, _, rss = self._score(rows, t, w, u_int)
            # an axis the layout fits exactly (no motion at all) is explained no better by a fault
            ratio = [r / r0 if r0 > 1e-12 else 1.0 for r, r0 in zip(rss, rss0, strict=True)]
            if all(math.isnan(x) or x > 0.0 for x in s_h) and sum(ratio) < sum(best[2]):
                best = (name, motors, ratio)
        explained = best[0] != "" and max(best[2]) <= 1.0 + 1e-9
        measured = ", ".join(f"{AXES[a]} {s[a]:+.2f}" for a in range(3) if not math.isnan(s[a]))
        if not failed:
            hint = ""
            if explained and min(best[2]) < self.config.hint_residual_ratio:
                hint = f"; but the rates are better explained by: {best[0]}"
            reason = f"rates follow the commanded torques (measured / predicted: {measured}){hint}"
            return SpinUpVerdict(True, (), ratios, best[0] if hint else "",
                                 best[1] if hint else (), reason, n)  # fmt: skip
        axes = " and ".join(failed)
        reason = (f"{axes} acceleration disagrees with the commanded torque (measured / "
                  f"predicted: {measured})")  # fmt: skip
        if explained:
            reason += f"; best explained by: {best[0]}"
        else:
            reason += "; no single spin or order fault explains it: check the layout"
        return SpinUpVerdict(False, failed, ratios, best[0], best[1], reason, n)


class LiftOffCheck:
    """One take-off's check, fed every cycle from the take-off command (:meth:`update`).

    ``a0`` the nominal matrix (4 x N), ``positions`` the rotors' body positions (m, FLU) to name
    the motors on the low side of a tip-over."""

    def __init__(
        self,
        a0: np.ndarray,
        positions: tuple[tuple[float, float], ...],
        rate_hz: float,
        config: SpinUpConfig | None = None,
    ) -> None:
        self.config = config or SpinUpConfig()
        self.detector = SpinUpDetector(a0, rate_hz, self.config)
        self.positions = positions
        self._start: tuple[float, float] | None = None  # (t, z) at the first update
        self.lifted = False
        self.verdict: SpinUpVerdict | None = None  # the failing or the final one

    @property
    def done(self) -> bool:
        """Judged: failed, or the whole window read after lift-off."""
        return self.verdict is not None

    def update(
        self,
        t: float,
        z: float,
        phi: float,
        theta: float,
        u,
        rates: tuple[float, float, float],
        errors: tuple[float, float, float] | None = None,
    ) -> SpinUpVerdict | None:
        """One cycle at time ``t`` (s): altitude ``z`` (m, up), roll and pitch (rad), the
        applied ``u``, the body rates (rad/s, FLU) and the attitude errors (roll, pitch, yaw
        minus their set-points, rad; None: set-points level).  Returns the verdict once judged
        (``ok`` False: stop), else None."""
        if self.done:
            return None
        if self._start is None:
            self._start = (t, z)
        t0, z0 = self._start
        if not self.lifted and z - z0 > self.config.lift_height:
            self.lifted = True
        if not self.lifted and t - t0 > self.config.liftoff_timeout:
            self.verdict = SpinUpVerdict(
                False, (), (math.nan,) * 3, "", (),
                f"no lift-off within {self.config.liftoff_timeout:.1f} s of the take-off "
                f"command (mean command {sum(u) / len(u):.2f}): too little thrust (a dead motor "
                "or ESC, a propeller upside down or of the wrong hand, too heavy)", 0,
            )  # fmt: skip
            return self.verdict
        det = self.detector
        if self.lifted:
            det.add(u, rates)
        excess = self._envelope(phi, theta, rates, errors)
        if excess is not None:
            self.verdict = self._out_of_envelope(phi, theta, rates, *excess)
            return self.verdict
        if self.lifted and (det.full or det.samples % self.config.every == 0):
            v = det.verdict(search=det.full)
            if not v.ok or det.full:
                self.verdict = v
                return v
        return None

    def _envelope(self, phi, theta, rates, errors) -> tuple[tuple[str, ...], str] | None:
        """(axes, description) when the attitude or a rate leaves the take-off's envelope (on
        the ground: ``ground_tilt_max``).  A rate counts only while it turns the vehicle away
        from its set-point (rate x error > 0; with ``errors`` None, away from level and the
        take-off heading): a fast turn the attitude law commands, e.g. to brake a vehicle that
        slid on the ground, is not a fault; a miswired vehicle turns away from it."""
        cfg = self.config
        tilt_max = cfg.tilt_max if self.lifted else cfg.ground_tilt_max
        out = [(a, f"{a} {math.degrees(v):+.0f} deg") for a, v in (("roll", phi), ("pitch", theta))
               if abs(v) > tilt_max]  # fmt: skip
        away = errors if errors is not None else (phi, theta, None)
        for a, w, e in zip(AXES, rates, away, strict=True):
            if abs(w) > cfg.rate_max and (e is None or w * e > 0.0):
                out.append((a, f"{a} rate {math.degrees(w):+.0f} deg/s"))
        if not out:
            return None
        axes = tuple(dict.fromkeys(a for a, _ in out))
        return axes, ", ".join(d for _, d in out)

    def _out_of_envelope(self, phi, theta, rates, axes, what: str) -> SpinUpVerdict:
        """The failing verdict: the axes, the motors on the side the vehicle tips to (too
        little thrust there) or, with a yaw only, the detector's suspect."""
        when = (f"within {self.config.window:.1f} s of lift-off" if self.lifted
                else "on the ground, before lift-off")  # fmt: skip
        det = self.detector
        v = det.verdict() if det.samples else None
        ratios = v.ratios if v is not None else (math.nan, math.nan, math.nan)
        reason = f"out of the take-off envelope {when} ({what})"
        motors: tuple[int, ...] = ()
        if "roll" in axes or "pitch" in axes:
            # gravity's sideways direction in the body (FLU) 0.1 s ahead: the low side
            ahead_phi, ahead_theta = phi + 0.1 * rates[0], theta + 0.1 * rates[1]
            dx = math.sin(ahead_theta)
            dy = -math.sin(ahead_phi) * math.cos(ahead_theta)
            motors = tuple(i + 1 for i, (x, y) in enumerate(self.positions) if x * dx + y * dy > 0)
            reason += (
                f": tipping toward motors {', '.join(map(str, motors))}, which give too little "
                "thrust for what the layout predicts (a propeller of the wrong hand or upside "
                "down, a dead motor or ESC, motors in the wrong order)"
            )
        suspect = v.suspect if v is not None else ""
        if suspect:
            reason += f"; best explained by: {suspect}"
            motors = motors or v.motors
        elif "yaw" in axes:
            reason += ": a yaw torque the layout does not predict (a motor spinning the wrong way?)"
        return SpinUpVerdict(False, axes, ratios, suspect, motors, reason, det.samples)
