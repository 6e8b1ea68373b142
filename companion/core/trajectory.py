"""References for the flight core: set-point filters and the trajectories users fly.

Two kinds of reference feed the lateral and altitude laws (Sec. III-C) and, through them, the
adaptive law (eq. 6, which uses beta_d, beta_dot_d and beta_dd_d together):

* :class:`ReferenceAxis` -- a step in a set-point (take-off to z_d, a new hover point, landing)
  is passed through a critically damped second-order reference model with velocity and
  acceleration limits, giving position, velocity and acceleration that are consistent with each
  other.
* trajectories -- time-varying references with their derivatives up to snap, so that the
  trajectory-grade outer loop (:mod:`companion.core.lateral`) can map acceleration to tilt and jerk
  and snap to the attitude rate and acceleration references (differential flatness).  Each gives
  :meth:`jet` (position, velocity, acceleration, jerk, snap at ``tau`` seconds after its start,
  world (north, west, up), metres and seconds) and :meth:`sample` (the first three), starts and
  ends at rest, and knows its :class:`Bounds`, so a trajectory is checked against the mission's
  limits before it is flown (:func:`check_limits`).

  - :class:`FigureEight` -- a lemniscate x = a sin(w s), y = b sin(2 w s);
  - :class:`Circle` -- a circle through the start point;
  - :class:`PolynomialTrajectory` from :func:`minimum_snap` -- the minimum-snap piecewise
    polynomial through waypoints (one linear solve, no optimiser).

  Figure-8 and circle run on a phase s(tau) that accelerates from rest over ``ramp`` seconds
  with s' = 10x^3 - 15x^4 + 6x^5 (x = tau / ramp) and decelerates the same way at the end, so
  position through jerk are continuous and start and end at zero.

A trajectory is given as data (:func:`trajectory_from_mapping`, :func:`load_trajectory`): a TOML
or JSON table with ``type = "figure8" | "circle" | "waypoints"`` and that type's fields (the
dataclass fields below; for waypoints ``points``, ``frame``, ``speed`` or ``durations``,
``max_speed``, ``max_accel``).  Errors name the field.  The same table, as JSON, is the
``trajectory`` runtime command (:mod:`companion.core.commands`).

Offsets: figure-8, circle and relative waypoints are offsets from the set-point the vehicle holds
when the trajectory starts; absolute waypoints (``frame = "absolute"``) are world positions and
the trajectory's :attr:`~PolynomialTrajectory.anchor` is its first point, where the vehicle must
already hold (:data:`ANCHOR_TOLERANCE`).
"""

from __future__ import annotations

import bisect
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from functools import cached_property
from typing import Any, Protocol

import numpy as np

from companion.core.constants import G
from companion.core.errors import ConfigError

Vec3 = tuple[float, float, float]
#: position, velocity, acceleration, jerk, snap (each world (north, west, up))
Jet = tuple[Vec3, Vec3, Vec3, Vec3, Vec3]
ZERO3: Vec3 = (0.0, 0.0, 0.0)
#: an absolute trajectory starts only if the held set-point is this close to its first point (m)
ANCHOR_TOLERANCE = 0.1
#: samples per second taken to bound a trajectory that has no closed form (at least 400, at
#: most :data:`MAX_BOUND_SAMPLES` in all, so a check never holds the control loop for long)
BOUND_SAMPLES_PER_S = 20.0
MAX_BOUND_SAMPLES = 1200
#: s, the longest trajectory accepted (an hour: longer than any battery lasts)
MAX_DURATION = 3600.0
#: s, the shortest piece of a waypoint trajectory (five 50 Hz control periods)
MIN_PIECE = 0.1
#: m, the smallest size of a figure-8 or circle (below motion-capture noise it means nothing)
MIN_SIZE = 0.01
#: m, the largest waypoint coordinate (any arena is smaller; it keeps the arithmetic finite)
MAX_COORDINATE = 1000.0
#: pieces (waypoints after the first) in one trajectory at most: the solve grows with their
#: cube, and it runs in the control loop
MAX_PIECES = 50


@dataclass
class ReferenceAxis:
    """x_dd = w^2 (target - x) - 2 w x_dot, with |x_dot| <= v_max and |x_dd| <= a_max."""

    omega: float = 1.5
    v_max: float = 0.5
    a_max: float = 1.0
    p: float = 0.0
    v: float = 0.0
    a: float = 0.0

    def reset(self, p: float) -> None:
        self.p, self.v, self.a = p, 0.0, 0.0

    def step(self, target: float, dt: float) -> tuple[float, float, float]:
        w, a_max, v_max = self.omega, self.a_max, self.v_max
        a = w * w * (target - self.p) - 2.0 * w * self.v
        a = a if a < a_max else a_max  # max(-a_max, min(a_max, a)), without two calls
        a = a if a > -a_max else -a_max
        v = self.v + a * dt
        v = v if v < v_max else v_max
        v = v if v > -v_max else -v_max
        a = (v - self.v) / dt
        self.p += 0.5 * (self.v + v) * dt
        self.v, self.a = v, a
        return self.p, self.v, self.a


# -- bounds and limits --------------------------------------------------------------------------


@dataclass(frozen=True)
class Bounds:
    """What a trajectory needs: the box its position offsets stay in (m), its largest speed
    (m/s, 3-D), its largest horizontal acceleration and its largest vertical acceleration,
    up or down (m/s^2)."""

    lo: Vec3
    hi: Vec3
    max_speed: float
    max_accel: float
    max_accel_z: float = 0.0


class Trajectory(Protocol):
    """A time-varying position reference (see the module docstring).

    ``sample(tau)`` gives (position offset, velocity, acceleration) at ``tau`` seconds after the
    start (0 <= tau <= ``duration``); trajectories of this module also give ``jet(tau)`` (up to
    snap), ``bounds`` and ``anchor`` (None: offsets from the start set-point).
    """

    duration: float

    def sample(self, tau: float) -> tuple[Vec3, Vec3, Vec3]: ...


def jet_of(traj: Trajectory, tau: float) -> Jet:
    """The trajectory's jet at ``tau``: its own :meth:`jet` if it has one, otherwise its
    ``sample`` with zero jerk and snap."""
    jet = getattr(traj, "jet", None)
    if jet is not None:
        return jet(tau)
    p, v, a = traj.sample(tau)
    return p, v, a, ZERO3, ZERO3


def trajectory_bounds(traj: Trajectory) -> Bounds:
    """The trajectory's own :class:`Bounds`, or sampled ones if it has none."""
    b = getattr(traj, "bounds", None)
    if isinstance(b, Bounds):
        return b
    return _sampled_bounds(traj)


def _sampled_bounds(traj: Trajectory) -> Bounds:
    n = min(MAX_BOUND_SAMPLES, max(400, int(traj.duration * BOUND_SAMPLES_PER_S)))
    return _bounds_of(traj.sample(traj.duration * k / n) for k in range(n + 1))


def _bounds_of(samples) -> Bounds:
    """The :class:`Bounds` of (position, velocity, acceleration) samples (each leading three of
    a jet)."""
    lo, hi = [math.inf] * 3, [-math.inf] * 3
    vmax = amax = azmax = 0.0
    for p, v, a, *_ in samples:
        for i in range(3):
            lo[i] = p[i] if p[i] < lo[i] else lo[i]
            hi[i] = p[i] if p[i] > hi[i] else hi[i]
        vmax = max(vmax, math.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2]))
        amax = max(amax, math.hypot(a[0], a[1]))
        azmax = max(azmax, abs(a[2]))
    return Bounds((lo[0], lo[1], lo[2]), (hi[0], hi[1], hi[2]), vmax, amax, azmax)


def check_limits(
    traj: Trajectory,
    origin: Sequence[float],
    *,
    arena_x: tuple[float, float],
    arena_y: tuple[float, float],
    z_range: tuple[float, float],
    max_speed: float,
    max_accel: float,
    max_accel_z: float = math.inf,
) -> str | None:
    """Why ``traj`` flown from ``origin`` breaks a limit, or None if it keeps them all.

    Every position (origin + offset) must lie in ``arena_x`` x ``arena_y`` x ``z_range``; the
    speed at most ``max_speed``; the horizontal acceleration at most ``max_accel`` (what the
    outer loop's tilt limit can give), the vertical one at most ``max_accel_z`` (m/s^2); the
    duration at most :data:`MAX_DURATION`.
    """
    if not (math.isfinite(traj.duration) and 0.0 < traj.duration <= MAX_DURATION):
        return f"duration must be in (0, {MAX_DURATION:g}] s, got {traj.duration}"
    b = trajectory_bounds(traj)
    for i, (name, (lo, hi)) in enumerate((("x", arena_x), ("y", arena_y), ("z", z_range))):
        p_lo, p_hi = origin[i] + b.lo[i], origin[i] + b.hi[i]
        if p_lo < lo - 1e-9 or p_hi > hi + 1e-9:
            return f"{name} spans [{p_lo:.2f}, {p_hi:.2f}] m, outside the arena's [{lo}, {hi}] m"
    if b.max_speed > max_speed + 1e-9:
        return f"speed up to {b.max_speed:.2f} m/s, above the mission's {max_speed} m/s"
    if b.max_accel > max_accel + 1e-9:
        return (
            f"horizontal acceleration up to {b.max_accel:.2f} m/s^2, above the "
            f"{max_accel:.2f} m/s^2 the tilt limit allows"
        )
    if b.max_accel_z > max_accel_z + 1e-9:
        return (
            f"vertical acceleration up to {b.max_accel_z:.2f} m/s^2, above "
            f"mission.max_vertical_accel = {max_accel_z:g} m/s^2"
        )
    return None


# -- phase-based curves -------------------------------------------------------------------------


def _phase(tau: float, duration: float, ramp: float) -> tuple[float, float, float, float, float]:
    """(s, s', s'', s''', s'''') of the phase: s' rises 0 -> 1 over ``ramp`` (smootherstep),
    stays 1, and falls back to 0 over the last ``ramp`` seconds; s(duration) = duration - ramp."""
    d, r = duration, ramp
    tau = 0.0 if tau < 0.0 else d if tau > d else tau
    if r < tau < d - r:
        return tau - 0.5 * r, 1.0, 0.0, 0.0, 0.0
    end = tau >= d - r and tau > r
    x = (d - tau) / r if end else tau / r
    x2 = x * x
    x3 = x2 * x
    integral = r * x3 * x * (2.5 - 3.0 * x + x2)
    h = x3 * (10.0 - 15.0 * x + 6.0 * x2)
    h1 = 30.0 * x2 * (1.0 - 2.0 * x + x2) / r
    h2 = 60.0 * x * (1.0 - 3.0 * x + 2.0 * x2) / (r * r)
    h3 = 60.0 * (1.0 - 6.0 * x + 6.0 * x2) / (r * r * r)
    if end:  # mirrored: d/dtau = -d/dx / r flips the odd derivatives of s'
        return (d - r) - integral, h, -h1, h2, -h3
    return integral, h, h1, h2, h3


def _compose(g: Sequence[float], s: Sequence[float]) -> tuple[float, float, float, float, float]:
    """Derivatives 0..4 of g(s(tau)) from g, g', ..., g'''' at s and s, s', ..., s''''
    (Faa di Bruno)."""
    g0, g1, g2, g3, g4 = g
    _, s1, s2, s3, s4 = s
    s1s1 = s1 * s1
    return (
        g0,
        g1 * s1,
        g2 * s1s1 + g1 * s2,
        g3 * s1s1 * s1 + 3.0 * g2 * s1 * s2 + g1 * s3,
        g4 * s1s1 * s1s1 + 6.0 * g3 * s1s1 * s2 + g2 * (3.0 * s2 * s2 + 4.0 * s1 * s3) + g1 * s4,
    )


def _sine(amp: float, f: float, s: float) -> tuple[float, float, float, float, float]:
    """amp sin(f s) and its four derivatives in s."""
    sn, cs = math.sin(f * s), math.cos(f * s)
    f2 = f * f
    return amp * sn, amp * f * cs, -amp * f2 * sn, -amp * f2 * f * cs, amp * f2 * f2 * sn


def _jet_from_axes(x, y, z) -> Jet:
    return tuple((x[k], y[k], z[k]) for k in range(5))  # type: ignore[return-value]


_FLAT = (0.0, 0.0, 0.0, 0.0, 0.0)


def _check_phase(prefix: str, duration: float, ramp: float, laps: int) -> None:
    _positive(f"{prefix}.duration", duration, MAX_DURATION)
    _positive(f"{prefix}.ramp", ramp)
    if ramp > 0.5 * duration:
        raise ConfigError(f"{prefix}.ramp", f"must be at most half the duration, got {ramp}")
    if isinstance(laps, bool) or not isinstance(laps, int) or laps < 1:
        raise ConfigError(f"{prefix}.laps", f"must be an integer >= 1, got {laps!r}")


@dataclass(frozen=True)
class FigureEight:
    """A lemniscate x = a sin(w s), y = b sin(2 w s) flown ``laps`` times in ``duration`` s.

    ``a``, ``b``: half-length along x and half-width along y (m); ``ramp``: seconds of the
    smooth start and stop (module docstring); w = 2 pi laps / (duration - ramp).  The campaign's
    default: 1.6 x 0.8 m, 3 laps in 30 s, up to 0.8 m/s.
    """

    duration: float = 30.0
    a: float = 0.8
    b: float = 0.4
    laps: int = 3
    ramp: float = 3.0
    anchor = None

    def validate(self, prefix: str = "trajectory") -> FigureEight:
        _check_phase(prefix, self.duration, self.ramp, self.laps)
        _size(f"{prefix}.a", self.a)
        _size(f"{prefix}.b", self.b)
        return self

    @property
    def omega(self) -> float:
        return 2.0 * math.pi * self.laps / (self.duration - self.ramp)

    def jet(self, tau: float) -> Jet:
        s = _phase(tau, self.duration, self.ramp)
        w = self.omega
        x = _compose(_sine(self.a, w, s[0]), s)
        y = _compose(_sine(self.b, 2.0 * w, s[0]), s)
        return _jet_from_axes(x, y, _FLAT)

    def sample(self, tau: float) -> tuple[Vec3, Vec3, Vec3]:
        p, v, a, _, _ = self.jet(tau)
        return p, v, a

    @cached_property
    def bounds(self) -> Bounds:
        return _sampled_jet_bounds(self)


@dataclass(frozen=True)
class Circle:
    """A circle of ``radius`` through the start point, flown ``laps`` times in ``duration`` s.

    It leaves the start along +x and turns ``direction`` ("left": counter-clockwise seen from
    above, centre at (0, radius); "right": centre at (0, -radius)); phase as the figure-8's.
    """

    duration: float = 20.0
    radius: float = 0.6
    laps: int = 2
    ramp: float = 3.0
    direction: str = "left"
    anchor = None

    def validate(self, prefix: str = "trajectory") -> Circle:
        _check_phase(prefix, self.duration, self.ramp, self.laps)
        _size(f"{prefix}.radius", self.radius)
        if self.direction not in ("left", "right"):
            raise ConfigError(
                f"{prefix}.direction", f"must be 'left' or 'right', got {self.direction!r}"
            )
        return self

    @property
    def omega(self) -> float:
        return 2.0 * math.pi * self.laps / (self.duration - self.ramp)

    def jet(self, tau: float) -> Jet:
        s = _phase(tau, self.duration, self.ramp)
        w, r = self.omega, self.radius
        sign = 1.0 if self.direction == "left" else -1.0
        x = _compose(_sine(r, w, s[0]), s)
        sn, cs = math.sin(w * s[0]), math.cos(w * s[0])
        w2 = w * w
        # sign r (1 - cos(w s)) and its derivatives in s
        g = (sign * r * (1.0 - cs), sign * r * w * sn, sign * r * w2 * cs,
             -sign * r * w2 * w * sn, -sign * r * w2 * w2 * cs)  # fmt: skip
        y = _compose(g, s)
        return _jet_from_axes(x, y, _FLAT)

    def sample(self, tau: float) -> tuple[Vec3, Vec3, Vec3]:
        p, v, a, _, _ = self.jet(tau)
        return p, v, a

    @cached_property
    def bounds(self) -> Bounds:
        return _sampled_jet_bounds(self)


def _sampled_jet_bounds(traj) -> Bounds:
    """Bounds of a phase-based curve from its jet on a fine grid, done once.

    Between the ramps the motion repeats every lap ((duration - ramp) / laps seconds), so the
    grid covers the start ramp and the lap after it, and the lap before the end ramp and that
    ramp: every value the curve takes, on at most :data:`MAX_BOUND_SAMPLES` samples however
    long it is flown.
    """
    d, r = traj.duration, traj.ramp
    lap = (d - r) / traj.laps
    start, end = (0.0, r + lap), (d - r - lap, d)
    windows = [(0.0, d)] if start[1] >= end[0] else [start, end]
    per_s = BOUND_SAMPLES_PER_S
    cap = MAX_BOUND_SAMPLES // len(windows)
    times = []
    for t0, t1 in windows:
        n = min(cap, max(400 // len(windows), int((t1 - t0) * per_s)))
        times += [t0 + (t1 - t0) * k / n for k in range(n + 1)]
    return _bounds_of(traj.jet(t) for t in times)


# -- minimum snap through waypoints ---------------------------------------------------------------

DEGREE = 7  # minimum snap: 7th-order pieces, C^6 at the interior waypoints
_FACT = [math.factorial(k) for k in range(DEGREE + 1)]


def _basis_row(x: float, n: int) -> np.ndarray:
    """d^n/dx^n of [1, x, ..., x^7] at x."""
    row = np.zeros(DEGREE + 1)
    for k in range(n, DEGREE + 1):
        row[k] = _FACT[k] / _FACT[k - n] * x ** (k - n)
    return row


def _snap_coefficients(points: np.ndarray, durations: np.ndarray) -> np.ndarray:
    """Coefficients (segments, 8, 3) in the normalized time x = (t - t_i) / T_i of each piece.

    The minimum of the integrated squared snap through the waypoints, at rest (velocity,
    acceleration and jerk zero) at both ends: its Euler-Lagrange equation makes every piece a
    7th-order polynomial and the optimum is C^6 at the interior waypoints, so it is the solution
    of one linear system of 8 m equations (m pieces): the waypoints (2 m), the end conditions (6)
    and the continuity of derivatives 1-6 at the m - 1 interior waypoints.  Derivative rows are
    written in normalized time (d^n/dt^n = T^-n d^n/dx^n, scaled by T^n), so the system's
    conditioning does not depend on the time scale.
    """
    m = len(durations)
    n = 8 * m
    a = np.zeros((n, n))
    rhs = np.zeros((n, 3))
    row = 0
    zero, one = _basis_row(0.0, 0), _basis_row(1.0, 0)
    for i in range(m):
        a[row, 8 * i : 8 * i + 8] = zero
        rhs[row] = points[i]
        a[row + 1, 8 * i : 8 * i + 8] = one
        rhs[row + 1] = points[i + 1]
        row += 2
    for k in (1, 2, 3):
        a[row, 0:8] = _basis_row(0.0, k)
        a[row + 1, 8 * (m - 1) :] = _basis_row(1.0, k)
        row += 2
    for i in range(m - 1):
        ratio = durations[i] / durations[i + 1]
        for k in range(1, 7):
            a[row, 8 * i : 8 * i + 8] = _basis_row(1.0, k)
            a[row, 8 * i + 8 : 8 * i + 16] = -_basis_row(0.0, k) * ratio**k
            row += 1
    return np.linalg.solve(a, rhs).reshape(m, 8, 3)


@dataclass(frozen=True)
class PolynomialTrajectory:
    """Piecewise 7th-order polynomials (from :func:`minimum_snap`): ``coefficients`` (m, 8, 3)
    in each piece's normalized time, ``durations`` (m,) in seconds, position offsets from the
    first point; ``anchor`` the first point in world coordinates for an absolute trajectory."""

    coefficients: tuple
    durations: tuple[float, ...]
    anchor: Vec3 | None = None

    def __post_init__(self) -> None:
        c = np.asarray(self.coefficients, dtype=float)
        knots = [0.0]
        for d in self.durations:
            knots.append(knots[-1] + d)
        object.__setattr__(self, "_knots", knots)
        tables = []
        for piece, d in zip(c, self.durations, strict=True):
            axes = []
            for ax in range(3):
                coef = piece[:, ax].tolist()
                per_order = []
                for n in range(5):  # d^n/dt^n, highest power first, for Horner
                    dn = [coef[k] * _FACT[k] / _FACT[k - n] / d**n for k in range(n, DEGREE + 1)]
                    per_order.append(tuple(reversed(dn)))
                axes.append(per_order)
            tables.append(axes)
        object.__setattr__(self, "_tables", tables)

    @property
    def duration(self) -> float:
        return self._knots[-1]

    def jet(self, tau: float) -> Jet:
        knots = self._knots
        tau = 0.0 if tau < 0.0 else knots[-1] if tau > knots[-1] else tau
        i = min(bisect.bisect_right(knots, tau) - 1, len(self.durations) - 1)
        x = (tau - knots[i]) / self.durations[i]
        out = [[0.0, 0.0, 0.0] for _ in range(5)]
        for ax, per_order in enumerate(self._tables[i]):
            for n, coef in enumerate(per_order):
                acc = 0.0
                for c in coef:
                    acc = acc * x + c
                out[n][ax] = acc
        return tuple(tuple(o) for o in out)  # type: ignore[return-value]

    def sample(self, tau: float) -> tuple[Vec3, Vec3, Vec3]:
        p, v, a, _, _ = self.jet(tau)
        return p, v, a

    def grid(self, per_piece: int = 64) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Positions, velocities and accelerations (K, 3) on ``per_piece`` points per piece."""
        c = np.asarray(self.coefficients, dtype=float)
        x = np.linspace(0.0, 1.0, per_piece)
        out = []
        for n in range(3):
            basis = np.stack([_basis_row(xi, n) for xi in x])  # (K, 8)
            parts = [basis @ piece / d**n for piece, d in zip(c, self.durations, strict=True)]
            out.append(np.concatenate(parts))
        return out[0], out[1], out[2]

    @cached_property
    def bounds(self) -> Bounds:
        p, v, a = self.grid()
        return Bounds(
            tuple(float(x) for x in p.min(axis=0)),  # type: ignore[arg-type]
            tuple(float(x) for x in p.max(axis=0)),  # type: ignore[arg-type]
            float(np.sqrt((v * v).sum(axis=1)).max()),
            float(np.hypot(a[:, 0], a[:, 1]).max()),
            float(np.abs(a[:, 2]).max()),
        )


def minimum_snap(
    points: Sequence[Sequence[float]],
    *,
    speed: float | None = 0.5,
    durations: Sequence[float] | None = None,
    max_speed: float | None = None,
    max_accel: float | None = None,
    absolute: bool = False,
    prefix: str = "trajectory",
    first_index: int = 0,
) -> PolynomialTrajectory:
    """The minimum-snap trajectory through ``points`` (world m), at rest at both ends.

    Piece durations are ``durations`` if given, otherwise each piece's length over ``speed``
    (at least 1 s), doubled for the first and the last piece, which start or end at rest (a
    path of one or two pieces therefore averages half of ``speed``; on longer ones the mean
    speed stays near it and a corner is not overshot by much).  Then all durations are
    stretched by one factor until the speed stays below ``max_speed`` and the horizontal and
    the vertical acceleration each below ``max_accel`` (if given): a uniform time scaling keeps
    the path and the normalized coefficients and divides speed by the factor and acceleration
    by its square.  Every piece lasts at least :data:`MIN_PIECE`, the whole at most
    :data:`MAX_DURATION`, and there are at most :data:`MAX_PIECES` pieces.  ``absolute``: the
    first point is a world position (the trajectory's anchor); otherwise every point is an
    offset and the first must be the origin.  ``first_index``: the index the first point has in
    the list the user wrote (-1 when the relative frame's origin was put in front of it), for
    the names in errors.  Raises :class:`ConfigError` naming the field.
    """
    pts = _points(f"{prefix}.points", points, first_index)
    if len(pts) - 1 > MAX_PIECES:
        raise ConfigError(
            f"{prefix}.points", f"at most {MAX_PIECES} pieces ({MAX_PIECES + 1} points with the "
            f"start), got {len(pts) - 1}"
        )  # fmt: skip
    if not absolute and np.max(np.abs(pts[0])) > 1e-9:
        raise ConfigError(
            f"{prefix}.points[0]", "must be [0, 0, 0] in the relative frame (the start set-point)"
        )
    lengths = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    if np.any(lengths < 1e-3):
        i = int(np.argmax(lengths < 1e-3)) + 1 + first_index
        before = "the start set-point" if i == 0 else "the point before it"
        raise ConfigError(f"{prefix}.points[{i}]", f"repeats {before}")
    if durations is not None:
        if isinstance(durations, str | bytes) or not isinstance(durations, Sequence):
            raise ConfigError(f"{prefix}.durations", "must be an array of seconds")
        if len(durations) != len(pts) - 1:
            raise ConfigError(
                f"{prefix}.durations",
                f"needs one duration per piece ({len(pts) - 1}), got {len(durations)}",
            )
        for i, d in enumerate(durations):
            _positive(f"{prefix}.durations[{i}]", d, MAX_DURATION)
            if d < MIN_PIECE:
                raise ConfigError(f"{prefix}.durations[{i}]", f"must be at least {MIN_PIECE} s, "
                                  f"got {d!r}")  # fmt: skip
        dur = np.array(durations, dtype=float)
        given = "durations"
    else:
        if speed is None:
            raise ConfigError(f"{prefix}.speed", "give speed or durations")
        _positive(f"{prefix}.speed", speed)
        dur = np.maximum(lengths / float(speed), 1.0)
        dur[0] *= 2.0  # the pieces that start or end at rest
        dur[-1] *= 2.0 if len(dur) > 1 else 1.0
        given = "speed"
    _check_total(f"{prefix}.{given}", float(dur.sum()))
    for name, v in (("max_speed", max_speed), ("max_accel", max_accel)):
        if v is not None:
            _positive(f"{prefix}.{name}", v)
    coef = _snap_coefficients(pts - pts[0], dur)
    traj = PolynomialTrajectory(coef.tolist(), tuple(float(d) for d in dur))
    b = traj.bounds
    k, by = 1.0, given
    if max_speed is not None and b.max_speed / max_speed > k:
        k, by = b.max_speed / max_speed, "max_speed"
    if max_accel is not None:
        ka = math.sqrt(max(b.max_accel, b.max_accel_z) / max_accel)
        k, by = (ka, "max_accel") if ka > k else (k, by)
    _check_total(f"{prefix}.{by}", float(dur.sum()) * k)
    anchor = tuple(float(x) for x in pts[0]) if absolute else None
    if k > 1.0 or anchor is not None:
        traj = PolynomialTrajectory(
            coef.tolist(),
            tuple(float(d) * k * (1.0 + 1e-9) for d in dur),
            anchor,  # type: ignore[arg-type]
        )
    return traj


def _check_total(name: str, duration: float) -> None:
    if not duration <= MAX_DURATION:  # also NaN
        raise ConfigError(name, f"makes the trajectory last {duration:.3g} s, longer than the "
                          f"{MAX_DURATION:g} s a trajectory may last")  # fmt: skip


def _points(field_name: str, points: Any, first_index: int = 0) -> np.ndarray:
    if isinstance(points, np.ndarray):
        points = points.tolist()
    if isinstance(points, str | bytes) or not isinstance(points, Sequence) or len(points) < 2:
        raise ConfigError(field_name, "needs at least 2 points [x, y, z]")
    out = []
    for i, p in enumerate(points):
        ok = not isinstance(p, str | bytes) and isinstance(p, Sequence) and len(p) == 3
        ok = ok and all(_is_number(v) and abs(v) <= MAX_COORDINATE for v in p)  # NaN too
        if not ok:
            raise ConfigError(
                f"{field_name}[{i + first_index}]",
                f"must be 3 finite numbers [x, y, z] within +-{MAX_COORDINATE:g} m, got {p!r}",
            )
        out.append([float(v) for v in p])
    return np.array(out)


# -- trajectories as data ----------------------------------------------------------------------

TRAJECTORY_TYPES = ("figure8", "circle", "waypoints")
_FIELDS = {
    "figure8": {"duration": float, "a": float, "b": float, "laps": int, "ramp": float},
    "circle": {"duration": float, "radius": float, "laps": int, "ramp": float, "direction": str},
    "waypoints": {"points": list, "frame": str, "speed": float, "durations": list,
                  "max_speed": float, "max_accel": float},
}  # fmt: skip


def trajectory_from_mapping(data: Mapping[str, Any], prefix: str = "trajectory") -> Trajectory:
    """A validated trajectory from a table (module docstring); errors name the field."""
    if not isinstance(data, Mapping):
        raise ConfigError(prefix, f"must be a table, got {type(data).__name__}")
    kind = data.get("type")
    if kind not in TRAJECTORY_TYPES:
        raise ConfigError(
            f"{prefix}.type", f"must be one of {list(TRAJECTORY_TYPES)}, got {kind!r}"
        )
    fields = _FIELDS[kind]
    args: dict[str, Any] = {}
    for key, value in data.items():
        if key == "type":
            continue
        if key not in fields:
            raise ConfigError(
                f"{prefix}.{key}", f"is not a field of a {kind} trajectory ({', '.join(fields)})"
            )
        tp = fields[key]
        if tp is float and not (_is_number(value) and math.isfinite(value)):
            raise ConfigError(f"{prefix}.{key}", f"must be a finite number, got {value!r}")
        if tp is int and (isinstance(value, bool) or not isinstance(value, int)):
            raise ConfigError(f"{prefix}.{key}", f"must be an integer, got {value!r}")
        if tp is str and not isinstance(value, str):
            raise ConfigError(f"{prefix}.{key}", f"must be a string, got {value!r}")
        if tp is list and not isinstance(value, list | tuple):
            raise ConfigError(f"{prefix}.{key}", f"must be an array, got {value!r}")
        args[key] = float(value) if tp is float else value
    if kind == "figure8":
        return FigureEight(**args).validate(prefix)
    if kind == "circle":
        return Circle(**args).validate(prefix)
    frame = args.pop("frame", "relative")
    if frame not in ("relative", "absolute"):
        raise ConfigError(f"{prefix}.frame", f"must be 'relative' or 'absolute', got {frame!r}")
    if "points" not in args:
        raise ConfigError(f"{prefix}.points", "is missing")
    points = args.pop("points")
    if frame == "relative":
        first = 0 if isinstance(points, list | tuple) and points and _is_origin(points[0]) else -1
        points = [[0.0, 0.0, 0.0], *points[1 + first :]]
    else:
        first = 0
    if "durations" in args and "speed" in args:
        raise ConfigError(f"{prefix}.speed", "give speed or durations, not both")
    return minimum_snap(
        points, absolute=frame == "absolute", prefix=prefix, first_index=first, **args
    )


def _is_number(v: Any) -> bool:
    return not isinstance(v, bool) and isinstance(v, int | float)


def _is_origin(p: Any) -> bool:
    return isinstance(p, list | tuple) and len(p) == 3 and all(_is_number(v) and v == 0 for v in p)


def _positive(name: str, v: Any, most: float = math.inf) -> None:
    if not (_is_number(v) and math.isfinite(v) and 0 < v <= most):
        bound = "" if most == math.inf else f" and at most {most:g}"
        raise ConfigError(name, f"must be a finite number > 0{bound}, got {v!r}")


def _size(name: str, v: Any) -> None:
    _positive(name, v, MAX_COORDINATE)
    if v < MIN_SIZE:
        raise ConfigError(name, f"must be at least {MIN_SIZE} m, got {v!r}")


def max_tilt_accel(tilt_max: float) -> float:
    """The horizontal acceleration a level-altitude flight gets at tilt ``tilt_max``: g tan."""
    return G * math.tan(tilt_max)
