"""The INDI baseline: its filter, motor model, saturation handling and closed-loop hover."""

from __future__ import annotations

import math

import numpy as np
import pytest

from companion.core.config import FlightConfig
from companion.core.constants import G
from companion.core.dynamic_matrix import right_inverse
from companion.core.errors import ConfigError
from companion.core.flight import FlightCore
from lab.campaign import make_core, plan_tasks
from lab.indi import IndiBaseline, IndiGains, LowPass2
from lab.scenarios import HOVER_VARIANTS, TRAJECTORY_VARIANTS, campaign_scenarios
from sitl.plant.vehicle import load_vehicle, random_vehicle
from sitl.simulate import fly, paper_scenario

ZERO = (0.0, 0.0, 0.0, 0.0)


def _tail(records, t0: float, key: str) -> np.ndarray:
    return np.array([r[key] for r in records if r["t"] >= t0])


def test_the_low_pass_passes_a_constant_and_stops_high_frequencies() -> None:
    lp = LowPass2(4.0, 50.0)
    assert lp(np.array([2.0]))[0] == 2.0  # the first sample fills the history: no transient
    assert all(lp(np.array([2.0]))[0] == pytest.approx(2.0) for _ in range(20))
    lp = LowPass2(4.0, 50.0)
    out = [lp(np.array([math.sin(2 * math.pi * 20.0 * k / 50.0)]))[0] for k in range(200)]
    assert max(abs(x) for x in out[100:]) < 0.06  # 20 Hz through a 4 Hz second-order filter
    lp = LowPass2(4.0, 50.0)
    lp(np.array([0.0]))
    step = [lp(np.array([1.0]))[0] for _ in range(50)]
    assert 0.5 < step[4] < 0.95 and step[-1] == pytest.approx(1.0, abs=1e-3)


def test_zero_error_first_command_is_the_pseudo_inverse_hover_command() -> None:
    a0 = load_vehicle("hexa").nominal_matrix()
    indi = IndiBaseline(a0)
    out = indi.update(ZERO, ZERO)
    assert np.allclose(out.u, right_inverse(a0) @ np.array([G, 0.0, 0.0, 0.0]))
    assert not out.saturated and not out.adapted
    assert np.array_equal(indi.a_hat, a0)  # the effectiveness model never changes


def test_an_unexplained_angular_acceleration_is_cancelled_by_the_increment() -> None:
    """A roll acceleration the model does not explain (measured while the commands stay at
    hover, so the model predicts none) is asked back of the motors within the filter's time."""
    a0 = load_vehicle("quad").nominal_matrix()
    indi = IndiBaseline(a0, IndiGains(delay_steps=0))
    hover = right_inverse(a0) @ np.array([G, 0.0, 0.0, 0.0])
    indi.update(ZERO, ZERO)
    disturbance, rate = 3.0, 0.0  # rad/s^2 measured on roll beyond the model
    for _ in range(100):
        rate += disturbance * indi.dt
        out = indi.update(ZERO, (0.0, rate, 0.0, 0.0))
        indi._applied[-1] = hover  # as if the motors had not moved: the model explains nothing
    # the P-D asks -2K rate; the increment adds the cancellation of the measured acceleration
    pd_only = -2.0 * indi.gains.k[0] * rate
    assert out.v[1] - pd_only == pytest.approx(-disturbance, rel=0.02)


def test_the_motor_model_follows_the_applied_command_with_its_lag() -> None:
    a0 = load_vehicle("quad").nominal_matrix()
    gains = IndiGains(motor_tau=0.05, delay_steps=2)
    indi = IndiBaseline(a0, gains)
    hover = indi._actuator_estimate().copy()
    target = hover + 0.1
    indi._applied = [target] * 3  # three cycles of a raised command
    est = indi._actuator_estimate()
    # two cycles are still held back; the first one moved the model by 1 - exp(-dt/tau)
    assert len(indi._applied) == 2
    assert np.allclose(est - hover, 0.1 * (1.0 - math.exp(-0.02 / 0.05)))


def test_upper_saturation_lowers_the_collective_and_freezes_the_altitude_integrator() -> None:
    a0 = load_vehicle("quad").nominal_matrix()
    indi = IndiBaseline(a0)
    for _ in range(50):  # 5 m below the set-point and falling: more thrust than there is
        out = indi.update((-5.0, 0.02, 0.0, 0.0), (-3.0, 0.0, 0.0, 0.0))
        assert out.saturated
        assert max(out.u) <= 1.0 + 1e-12 and min(out.u) >= 0.0
    assert indi._i_z == 0.0


@pytest.mark.parametrize(
    ("gains", "key"),
    [
        (IndiGains(filter_hz=25.0), "indi.filter_hz"),
        (IndiGains(filter_hz=0.0), "indi.filter_hz"),
        (IndiGains(motor_tau=-0.01), "indi.motor_tau"),
        (IndiGains(delay_steps=-1), "indi.delay_steps"),
        (IndiGains(k=(8.0, 0.0, 4.0)), "indi.k"),
    ],
)
def test_bad_gains_name_the_key(gains, key) -> None:
    with pytest.raises(ConfigError) as info:
        IndiBaseline(load_vehicle("quad").nominal_matrix(), gains)
    assert info.value.field == key


def test_indi_cancels_the_paper_vehicles_unmodelled_moments() -> None:
    """The paper vehicle's crude model leaves the P-D law a 5 degree yaw error (a torque-model
    error, a moment the model does not explain); INDI cancels it, and the PID baseline's
    altitude loop holds the altitude."""
    paper = load_vehicle("paper")
    core = FlightCore(FlightConfig(estimate=paper.estimate),
                      controller=IndiBaseline(paper.nominal_matrix()))  # fmt: skip
    indi = fly(paper, paper_scenario(30.0, t_on=1e9), core=core, seed=1)
    nominal = fly(paper, paper_scenario(30.0, t_on=1e9), seed=1)
    assert not indi.crashed
    e_indi, e_nom = _tail(indi.records, 20.0, "e"), _tail(nominal.records, 20.0, "e")
    assert np.sqrt(np.mean(e_nom[:, 3] ** 2)) > math.radians(5.0)
    assert np.sqrt(np.mean(e_indi[:, 3] ** 2)) < math.radians(0.5)
    assert np.degrees(np.sqrt(np.mean(e_indi[:, 1:3] ** 2))) < 0.5
    assert np.mean(np.abs(e_indi[:, 0])) < 0.01


@pytest.mark.parametrize("seed", [11, 12])
def test_indi_hovers_random_vehicles(seed) -> None:
    vehicle = random_vehicle(seed, 6 if seed % 2 else 8)
    res = fly(vehicle, paper_scenario(20.0, t_on=1e9), core=make_core("indi", vehicle), seed=2)
    assert not res.crashed
    e = _tail(res.records, 12.0, "e")
    assert np.degrees(np.sqrt(np.mean(e[:, 1:3] ** 2))) < 1.0
    assert np.mean(np.abs(e[:, 0])) < 0.02


def test_the_campaign_flies_indi_everywhere_one_flight_at_a_time() -> None:
    assert ("indi", "paper") in TRAJECTORY_VARIANTS and ("indi", "tracking") in TRAJECTORY_VARIANTS
    assert ("indi", "paper") in HOVER_VARIANTS
    (random_quads,) = [s for s in campaign_scenarios(quick=False) if s.name == "random_hover_4"]
    tasks = [t for t in plan_tasks([random_quads], workers=2)]
    assert {t.batch for t in tasks if t.controller == "indi"} == {False}
    assert sum(len(t.indices) for t in tasks if t.controller == "indi") == len(random_quads.flights)
    assert any(t.batch for t in tasks if t.controller == "adaptive")
    core = make_core("indi", load_vehicle("quad"))
    assert isinstance(core.controller, IndiBaseline)
