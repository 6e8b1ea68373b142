"""Trajectories users fly: figure-8, circle, minimum snap; as data, files and command words."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from companion.core.constants import G
from companion.core.errors import ConfigError
from companion.core.trajectory import (
    MAX_BOUND_SAMPLES,
    MAX_DURATION,
    Circle,
    FigureEight,
    check_limits,
    jet_of,
    minimum_snap,
    trajectory_bounds,
    trajectory_from_mapping,
)
from companion.io.files import load_trajectory

POINTS = [[0, 0, 0], [1.0, 0, 0.2], [1.0, 1.0, 0.5], [0, 1.0, 0]]


def _curves():
    return [
        FigureEight(),
        FigureEight(duration=24.0, a=1.5, b=0.75),
        Circle(),
        Circle(direction="right", laps=1, duration=12.0),
        minimum_snap(POINTS, speed=0.5),
    ]


@pytest.mark.parametrize("traj", _curves(), ids=lambda t: type(t).__name__)
def test_every_derivative_is_the_derivative_of_the_one_before(traj):
    """Velocity, acceleration, jerk and snap against central differences of the order below."""
    h = 1e-4
    for tau in np.linspace(0.05, traj.duration - 0.05, 97):
        lo, mid, hi = (np.array(traj.jet(x)) for x in (tau - h, tau, tau + h))
        for k in range(4):
            fd = (hi[k] - lo[k]) / (2 * h)
            assert np.allclose(fd, mid[k + 1], atol=1e-5 * (1.0 + np.abs(mid[k + 1]).max())), k


@pytest.mark.parametrize("traj", _curves(), ids=lambda t: type(t).__name__)
def test_trajectories_start_and_end_at_rest(traj):
    for tau in (0.0, traj.duration):
        p, v, a, j, _ = traj.jet(tau)
        assert np.allclose(v, 0.0, atol=1e-9) and np.allclose(a, 0.0, atol=1e-9)
        assert np.allclose(j, 0.0, atol=1e-9)
    assert np.allclose(traj.jet(0.0)[0], 0.0, atol=1e-12)
    # before the start and after the end the reference holds its end points
    assert traj.jet(-1.0) == traj.jet(0.0) and traj.jet(traj.duration + 5.0) == traj.jet(
        traj.duration
    )


def test_figure_eight_and_circle_have_their_size_and_speed():
    f8 = FigureEight()
    b = f8.bounds
    assert b.hi[0] == pytest.approx(0.8, rel=1e-3) and b.lo[1] == pytest.approx(-0.4, rel=1e-3)
    assert b.max_speed == pytest.approx(f8.omega * math.hypot(0.8, 0.8), rel=1e-3)
    c = Circle(radius=0.6)
    for tau in np.linspace(0.0, c.duration, 50):
        p = c.jet(tau)[0]
        assert math.hypot(p[0], p[1] - 0.6) == pytest.approx(0.6, abs=1e-12)  # centre (0, r)
    assert Circle(direction="right").bounds.hi[1] == pytest.approx(0.0, abs=1e-12)


def test_minimum_snap_passes_its_waypoints_with_continuous_derivatives():
    traj = minimum_snap(POINTS, speed=0.5)
    knots = np.cumsum((0.0, *traj.durations))
    for k, point in zip(knots, POINTS, strict=True):
        assert np.allclose(traj.jet(k)[0], point, atol=1e-9)
    for k in knots[1:-1]:  # C^4 (the optimum is C^6) at the interior waypoints
        before, after = np.array(traj.jet(k - 1e-9)), np.array(traj.jet(k + 1e-9))
        assert np.allclose(before, after, atol=1e-6)


def test_minimum_snap_is_the_optimum_of_the_snap_integral():
    """The closed-form C^6 spline against the equality-constrained QP (KKT system) that
    minimises the integrated squared snap with only position continuity and C^3 imposed."""
    pts = np.array(POINTS, float)
    durations = np.array([2.0, 1.5, 2.5])
    traj = minimum_snap(pts, durations=list(durations))
    m = len(durations)

    def row(t, n):
        r = np.zeros(8)
        for k in range(n, 8):
            r[k] = math.factorial(k) / math.factorial(k - n) * t ** (k - n)
        return r

    cost = np.zeros((8 * m, 8 * m))
    for i, d in enumerate(durations):
        for a in range(4, 8):
            for b in range(4, 8):
                ca = math.factorial(a) / math.factorial(a - 4)
                cb = math.factorial(b) / math.factorial(b - 4)
                cost[8 * i + a, 8 * i + b] = ca * cb * d ** (a + b - 7) / (a + b - 7)
    eqs, rhs = [], []

    def add(entries, value):
        r = np.zeros(8 * m)
        for i, vec in entries:
            r[8 * i : 8 * i + 8] += vec
        eqs.append(r)
        rhs.append(value)

    for i, d in enumerate(durations):
        add([(i, row(0.0, 0))], pts[i])
        add([(i, row(d, 0))], pts[i + 1])
    for n in (1, 2, 3):
        add([(0, row(0.0, n))], np.zeros(3))
        add([(m - 1, row(durations[-1], n))], np.zeros(3))
    for i in range(m - 1):
        for n in (1, 2, 3):
            add([(i, row(durations[i], n)), (i + 1, -row(0.0, n))], np.zeros(3))
    a = np.array(eqs)
    kkt = np.block([[2 * cost, a.T], [a, np.zeros((len(a), len(a)))]])
    sol = np.linalg.solve(kkt, np.vstack([np.zeros((8 * m, 3)), np.array(rhs)]))[: 8 * m]
    start = 0.0
    for i, d in enumerate(durations):
        for x in (0.2, 0.5, 0.9):
            qp = row(x * d, 0) @ sol[8 * i : 8 * i + 8]
            assert np.allclose(traj.jet(start + x * d)[0], qp, atol=1e-9)
        start += d


def test_time_scaling_keeps_speed_and_acceleration_limits():
    fast = minimum_snap(POINTS, speed=3.0)
    assert fast.bounds.max_speed > 1.0
    slow = minimum_snap(POINTS, speed=3.0, max_speed=0.5, max_accel=0.4)
    assert slow.bounds.max_speed <= 0.5 + 1e-9 and slow.bounds.max_accel <= 0.4 + 1e-9
    assert slow.duration > fast.duration
    # the path is the same, only slower
    for x in (0.3, 0.6):
        assert np.allclose(slow.jet(x * slow.duration)[0], fast.jet(x * fast.duration)[0])


def test_a_protocol_trajectory_without_jet_or_bounds_is_sampled():
    class Line:
        duration = 4.0

        def sample(self, tau):
            return (0.25 * tau, 0.0, 0.0), (0.25, 0.0, 0.0), (0.0, 0.0, 0.0)

    b = trajectory_bounds(Line())
    assert b.hi[0] == pytest.approx(1.0) and b.max_speed == pytest.approx(0.25)
    assert jet_of(Line(), 1.0)[3] == (0.0, 0.0, 0.0)


LIMITS = dict(arena_x=(-1.0, 1.0), arena_y=(-1.0, 1.0), z_range=(0.2, 2.0), max_speed=1.0,
              max_accel=2.0)  # fmt: skip


@pytest.mark.parametrize(
    ("traj", "origin", "words"),
    [
        (FigureEight(), (0.5, 0.0, 1.0), "x spans"),
        (Circle(radius=0.6), (0.0, 0.0, 1.0), "y spans"),
        (minimum_snap([[0, 0, 0], [0, 0, 1.5]], speed=0.2), (0, 0, 1.0), "z spans"),
        (FigureEight(duration=8.0, laps=2, ramp=2.0), (0.0, 0.0, 1.0), "speed up to"),
        (Circle(radius=0.1, duration=12.0, laps=10, ramp=1.5), (0, 0, 1.0), "acceleration"),
    ],
)
def test_limits_are_checked_with_the_reason(traj, origin, words):
    why = check_limits(traj, origin, **LIMITS)
    assert why is not None and words in why
    assert check_limits(FigureEight(), (0.0, 0.0, 1.0), **LIMITS) is None


# -- as data ----------------------------------------------------------------------------------


def test_tables_build_each_type():
    f8 = trajectory_from_mapping({"type": "figure8", "duration": 20, "a": 1.0, "laps": 2})
    assert f8 == FigureEight(duration=20.0, a=1.0, laps=2)
    c = trajectory_from_mapping({"type": "circle", "radius": 0.5, "direction": "right"})
    assert c == Circle(radius=0.5, direction="right")
    rel = trajectory_from_mapping({"type": "waypoints", "points": [[1, 0, 0], [1, 1, 0]]})
    assert rel.anchor is None and np.allclose(rel.jet(rel.duration)[0], (1, 1, 0))
    absolute = trajectory_from_mapping(
        {"type": "waypoints", "frame": "absolute", "points": [[0.5, 0, 1], [1, 0, 1]],
         "durations": [4.0]}
    )  # fmt: skip
    assert absolute.anchor == (0.5, 0.0, 1.0) and absolute.duration == pytest.approx(4.0)
    assert np.allclose(absolute.jet(4.0)[0], (0.5, 0.0, 0.0))  # offsets from the anchor


@pytest.mark.parametrize(
    ("table", "field"),
    [
        ({"type": "spiral"}, "trajectory.type"),
        ({"type": "figure8", "laps": 1.5}, "trajectory.laps"),
        ({"type": "figure8", "a": -1.0}, "trajectory.a"),
        ({"type": "figure8", "ramp": 20.0}, "trajectory.ramp"),
        ({"type": "figure8", "radius": 1.0}, "trajectory.radius"),
        ({"type": "circle", "direction": "up"}, "trajectory.direction"),
        ({"type": "circle", "duration": float("nan")}, "trajectory.duration"),
        ({"type": "waypoints"}, "trajectory.points"),
        ({"type": "waypoints", "points": [[0, 0, 0]]}, "trajectory.points"),
        # indices are the user's, also where the relative frame puts the origin in front
        ({"type": "waypoints", "points": [[1, 2]]}, "trajectory.points[0]"),
        ({"type": "waypoints", "points": [[1, 0, 0], [1, 0, 0]]}, "trajectory.points[1]"),
        (
            {"type": "waypoints", "points": [[0, 0, 0], [1, 0, 0], [1, 0, 0]]},
            "trajectory.points[2]",
        ),
        ({"type": "waypoints", "points": [[0, 0, 1e-4]]}, "trajectory.points[0]"),
        (
            {"type": "waypoints", "frame": "absolute", "points": [[0, 0, 1], [1, 2]]},
            "trajectory.points[1]",
        ),
        # values that would overflow, divide by zero or stall the loop are refused by name
        (
            {"type": "waypoints", "points": [[0.5, 0, 0]], "durations": [1e-100]},
            "trajectory.durations[0]",
        ),
        (
            {"type": "waypoints", "points": [[0.5, 0, 0]], "durations": [1e100]},
            "trajectory.durations[0]",
        ),
        ({"type": "waypoints", "points": [[0.5, 0, 0]], "speed": 1e-300}, "trajectory.speed"),
        (
            {"type": "waypoints", "points": [[0.5, 0, 0]], "max_speed": 1e-300},
            "trajectory.max_speed",
        ),
        (
            {"type": "waypoints", "points": [[0.5, 0, 0]], "max_accel": 1e-300},
            "trajectory.max_accel",
        ),
        ({"type": "waypoints", "points": [[1e300, 0, 0]]}, "trajectory.points[0]"),
        (
            {"type": "waypoints", "points": [[0.01 * (i + 1), 0, 0] for i in range(51)]},
            "trajectory.points",
        ),
        ({"type": "figure8", "duration": 1e5}, "trajectory.duration"),
        ({"type": "circle", "radius": 1e-300}, "trajectory.radius"),
        ({"type": "waypoints", "points": [[1, 0, 0]], "durations": [1, 2]}, "trajectory.durations"),
        ({"type": "waypoints", "points": [[1, 0, 0]], "speed": 0}, "trajectory.speed"),
        ({"type": "waypoints", "points": [[1, 0, 0]], "frame": "body"}, "trajectory.frame"),
        ({"type": "waypoints", "points": [[1, 0, 0]], "max_accel": -1}, "trajectory.max_accel"),
    ],
)
def test_bad_tables_name_the_field(table, field):
    with pytest.raises(ConfigError) as err:
        trajectory_from_mapping(table)
    assert err.value.field == field


def test_a_repeated_start_is_named_as_such():
    with pytest.raises(ConfigError, match="repeats the start set-point"):
        trajectory_from_mapping({"type": "waypoints", "points": [[0, 0, 1e-4], [1, 0, 0]]})


def test_long_curves_are_bounded_on_a_bounded_grid(monkeypatch):
    """An hour of figure-8 is bounded on at most MAX_BOUND_SAMPLES jets, and gets the same
    bounds as the short flight of the same laps (the motion repeats every lap)."""
    calls = []
    jet = FigureEight.jet
    monkeypatch.setattr(FigureEight, "jet", lambda self, tau: calls.append(tau) or jet(self, tau))
    long = FigureEight(duration=MAX_DURATION, laps=400, ramp=3.0)
    b = long.bounds
    assert len(calls) <= MAX_BOUND_SAMPLES + 2
    assert 0.0 in calls and MAX_DURATION in calls  # both ends, the ramps with them
    lap = (MAX_DURATION - 3.0) / 400
    short = FigureEight(duration=3.0 + 3 * lap, laps=3, ramp=3.0).bounds
    assert b.lo == pytest.approx(short.lo, abs=1e-4) and b.hi == pytest.approx(short.hi, abs=1e-4)
    assert b.max_speed == pytest.approx(short.max_speed, rel=1e-3)
    assert b.max_accel == pytest.approx(short.max_accel, rel=1e-3)


def test_vertical_acceleration_is_bounded_and_stretched():
    drop = trajectory_from_mapping({"type": "waypoints", "points": [[0, 0, -0.6]],
                                    "durations": [0.55]})  # fmt: skip
    assert drop.bounds.max_accel_z > G  # faster than free fall, down and then up
    limits = {"arena_x": (-3, 3), "arena_y": (-3, 3), "z_range": (0.2, 2.0), "max_speed": 2.5,
              "max_accel": 5.0}  # fmt: skip
    why = check_limits(drop, (0, 0, 0.8), max_accel_z=2.0, **limits)
    assert why is not None and "vertical acceleration" in why and "max_vertical_accel" in why
    assert check_limits(drop, (0, 0, 0.8), **limits) is None  # without the vertical limit
    slow = trajectory_from_mapping({"type": "waypoints", "points": [[0, 0, -0.6]],
                                    "durations": [0.55], "max_accel": 1.0})  # fmt: skip
    assert slow.bounds.max_accel_z <= 1.0 + 1e-6
    assert check_limits(slow, (0, 0, 0.8), max_accel_z=2.0, **limits) is None


def test_files_in_toml_and_json(tmp_path):
    toml = tmp_path / "loop.toml"
    toml.write_text('type = "waypoints"\npoints = [[0.5, 0, 0], [0.5, 0.5, 0.2]]\nspeed = 0.3\n')
    traj = load_trajectory(toml)
    assert np.allclose(traj.jet(traj.duration)[0], (0.5, 0.5, 0.2))
    js = tmp_path / "f8.json"
    js.write_text(json.dumps({"type": "figure8", "duration": 25}))
    assert load_trajectory(js) == FigureEight(duration=25.0)
    for name, text, words in (
        ("bad.toml", "type = ", "not valid TOML"),
        ("bad.json", "[1, 2]", "must be an object"),
        ("bad.csv", "x,y,z", "must end in .toml or .json"),
    ):
        (tmp_path / name).write_text(text)
        with pytest.raises(ConfigError, match=words):
            load_trajectory(tmp_path / name)
    with pytest.raises(ConfigError, match="cannot read"):
        load_trajectory(tmp_path / "missing.toml")
