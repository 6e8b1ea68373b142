"""Where the tilt that carries a trajectory's drag comes from (lab.tilt_budget)."""

import math

import numpy as np
import pytest

import companion.core.flight as flight
from companion.core.constants import G
from companion.core.lateral import LateralConfig, LateralTarget
from lab.scenarios import scenario_by_name
from lab.tilt_budget import COLUMNS, axis_harmonics, budget, harmonic, report, setpoint_probe

W = 0.7


def test_harmonic_recovers_the_phasor_of_each_frequency():
    t = np.arange(0.0, 30.0, 0.02)
    x = 0.3 + 2.0 * np.cos(W * t - 0.4) + 0.5 * np.cos(2 * W * t + 1.0)
    x1, x2, x3, _ = harmonic(t, x, W)
    assert x1 == pytest.approx(2.0 * np.exp(-0.4j), abs=1e-9)
    assert x2 == pytest.approx(0.5 * np.exp(1.0j), abs=1e-9)
    assert abs(x3) < 1e-9


def _synthetic_log(tau: float, drag: float) -> dict[str, np.ndarray]:
    """A vehicle on x = sin(W t) whose set-point is the reference's acceleration (hover form),
    whose pitch follows it tau s late, and whose drag rate is ``drag``."""
    t = np.arange(0.0, 40.0, 0.002)
    xd = np.sin(W * t)
    theta_d = -(W**2) * np.sin(W * t) / G
    theta = -(W**2) * np.sin(W * (t - tau)) / G
    # a = g tan(theta) - D v, integrated for v; v's own mean removed as a periodic solution
    a_tilt = G * np.tan(theta)
    v_ss = np.real(harmonic(t, a_tilt, W, 1)[0] / (1j * W + drag) * np.exp(1j * W * t))
    zero = np.zeros_like(t)
    cols = {"t": t, "x": xd, "y": zero, "z": zero, "xd": xd, "yd": zero, "zd": zero,
            "vx": v_ss, "vy": zero, "vz": zero, "phi": zero, "theta": theta, "psi": zero,
            "phi_d": zero, "theta_d": theta_d}  # fmt: skip
    return {name: cols[name] for name in COLUMNS}


def test_a_lagging_attitude_loop_supplies_a_tilt_in_phase_with_velocity():
    """A lag tau turns the set-point's acceleration into a tilt in phase with the velocity of
    w sin(w tau) ~ w^2 tau per unit velocity; the drag rate is read from the residual."""
    tau, drag = 0.2, 0.45
    b = budget(_synthetic_log(tau, drag), W, (1, 1), (10.0, 38.0))["x"]
    assert b["loop"].real == pytest.approx(W * math.sin(W * tau), rel=0.02)
    assert b["lag_s"] == pytest.approx(tau, rel=0.01)
    assert b["drag"].real == pytest.approx(drag, rel=0.02)
    assert abs(b["pd"]) < 1e-3  # the set-point is the reference's acceleration alone


def test_no_lag_supplies_nothing():
    b = budget(_synthetic_log(0.0, 0.45), W, (1, 1), (10.0, 38.0))["x"]
    assert abs(b["loop"]) < 1e-3


def test_the_probe_changes_the_setpoint_only_inside_its_block():
    inner = flight.attitude_setpoint
    cfg, target = LateralConfig(), LateralTarget(vx=1.0, vy=-0.5)
    args = (0.0, 0.0, 1.0, -0.5, 0.0)  # x, y, vx, vy, psi: no error
    assert inner(cfg, target, *args) == (0.0, 0.0)
    with setpoint_probe(drag_rate=0.5):
        phi_d, theta_d = flight.attitude_setpoint(cfg, target, *args)
    assert flight.attitude_setpoint is inner
    assert theta_d == pytest.approx(0.5 / G) and phi_d == pytest.approx(
        0.25 / G
    )  # roll left for -y
    with setpoint_probe(lag_s=0.02, dt=0.02):  # a = 1/2: halfway each call from the first
        first = flight.attitude_setpoint(cfg, LateralTarget(ax=1.0), 0.0, 0.0, 0.0, 0.0, 0.0)
        second = flight.attitude_setpoint(cfg, LateralTarget(ax=3.0), 0.0, 0.0, 0.0, 0.0, 0.0)
    assert first[1] == pytest.approx(1.0 / G) and second[1] == pytest.approx(2.0 / G)
    assert flight.attitude_setpoint is inner


def test_the_trajectory_frequencies_of_figure8_and_circle():
    omega, ks, window = axis_harmonics(scenario_by_name("figure8_drag", quick=True))
    assert omega == pytest.approx(2 * math.pi * 3 / 27) and ks == (1, 2)
    assert window == (16.0, 38.0)
    assert axis_harmonics(scenario_by_name("circle_drag", quick=True))[1] == (1, 1)
    with pytest.raises(ValueError, match="frequency"):
        axis_harmonics(scenario_by_name("waypoints_drag", quick=True))


@pytest.mark.slow
def test_report_flies_each_law_and_budgets_each_axis():
    lines = report("circle_drag", ("adaptive", "pid"))
    rows = [line for line in lines if line.startswith("| adaptive") or line.startswith("| pid")]
    assert len(rows) == 4  # two laws, two axes
    drag = [float(r.split("|")[4]) for r in rows]
    assert all(0.3 < d < 0.6 for d in drag), drag  # the plant's drag rate, 1/s


def test_a_flight_the_row_does_not_have_is_refused():
    with pytest.raises(ValueError, match="--flight: circle_drag has flights 0 to 4"):
        report("circle_drag", ("pid",), flight_index=5)
