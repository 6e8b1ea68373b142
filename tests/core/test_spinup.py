"""The lift-off check (companion.core.spinup): on synthetic rates and on the in-process plant."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from companion.core.config import PAPER_ESTIMATE, FlightConfig
from companion.core.dynamic_matrix import nominal_matrix
from companion.core.errors import ConfigError
from companion.core.spinup import LiftOffCheck, SpinUpConfig, SpinUpDetector
from lab.liftoff import reversed_motor, swapped

RATE = 50.0


def synthetic(
    a_true: np.ndarray, a0: np.ndarray, seconds: float = 1.0, seed: int = 0, t_stat: float = 4.0
):
    """A detector for a0 fed the rates a_true gives for random commands around hover; judged at
    ``t_stat`` standard errors (the default's 8 is for closed loop, where the controller's own
    reactions correlate the commands with the rates)."""
    rng = np.random.default_rng(seed)
    det = SpinUpDetector(a0, RATE, SpinUpConfig(min_t_stat=t_stat))
    rates = np.zeros(3)
    u_lag = np.full(a0.shape[1], 0.3)
    for _ in range(round(seconds * RATE)):
        u = 0.3 + rng.uniform(-0.1, 0.1, a0.shape[1])
        det.add(u, tuple(rates + rng.normal(0.0, 0.002, 3)))
        u_lag += (u - u_lag) * (1 / RATE) / (0.03 + 1 / RATE)
        rates = rates + (a_true[1:] @ u_lag + np.array([0.2, -0.1, 0.05])) / RATE
    return det.verdict()


def test_rates_that_follow_the_layout_pass():
    a0 = nominal_matrix(FlightConfig().estimate)
    v = synthetic(a0 * np.array([[1.0], [0.7], [1.3], [0.6]]), a0)
    assert v.ok, v.reason
    assert v.ratios == pytest.approx((0.7, 1.3, 0.6), rel=0.25)


def test_a_mirrored_layout_fails_yaw_and_names_the_mirror():
    a0 = nominal_matrix(FlightConfig().estimate)
    v = synthetic(nominal_matrix(PAPER_ESTIMATE), a0)
    assert not v.ok
    assert v.failed_axes == ("yaw",)
    assert v.suspect == "every spin mirrored"
    assert "yaw acceleration disagrees" in v.reason


def test_one_reversed_motor_passes_the_sign_test_and_is_named_as_a_hint():
    """Three of four yaw entries right: yaw still follows its torque (ratio > 0), so the sign
    test passes; the single-fault search names the motor (the take-off envelope is what stops
    such a vehicle, when its yaw torque runs away)."""
    a0 = nominal_matrix(FlightConfig().estimate)
    a_true = a0.copy()
    a_true[3, 2] *= -1.0  # motor 3 spins the wrong way
    v = synthetic(a_true, a0)
    assert v.ok and v.ratios[2] > 0.0
    assert v.motors == (3,)
    assert "better explained by: motor 3 spins the wrong way" in v.reason


def test_two_swapped_motors_are_named():
    a0 = nominal_matrix(FlightConfig().estimate)
    a_true = a0[:, [2, 1, 0, 3]]  # motors 1 and 3 exchanged
    v = synthetic(a_true, a0)
    assert not v.ok
    assert v.motors == (1, 3)


def test_too_few_samples_are_not_judged_and_the_window_ends():
    a0 = nominal_matrix(FlightConfig().estimate)
    det = SpinUpDetector(a0, RATE, SpinUpConfig(window=0.2))
    det.add([0.3] * 4, (0.0, 0.0, 0.0))
    assert det.verdict().ok and "too few" in det.verdict().reason
    for _ in range(30):
        det.add([0.3] * 4, (0.0, 0.0, 0.0))
    assert det.full and det.samples == 10
    with pytest.raises(ConfigError, match="spinup.window"):
        SpinUpConfig(window=0.0).validate()


def test_config_errors_name_the_key():
    for key, value in (("rate_max", 0.0), ("tilt_max", 2.0), ("liftoff_timeout", -1.0),
                       ("lift_height", float("nan")), ("every", 0)):  # fmt: skip
        with pytest.raises(ConfigError, match=f"spinup.{key}"):
            SpinUpConfig(**{key: value}).validate()


# -- the lift-off check of the flight core ---------------------------------------------------
def _check(**kw) -> LiftOffCheck:
    a0 = nominal_matrix(FlightConfig().estimate)
    return LiftOffCheck(a0, FlightConfig().estimate.positions, RATE, SpinUpConfig(**kw))


def test_a_tip_before_lift_off_names_the_low_side():
    check = _check()
    assert check.update(0.0, 0.0, 0.0, 0.0, [0.3] * 4, (0.0, 0.0, 0.0)) is None
    # rolled right (phi > 0 in FLU: the left side up): motors 1 and 4 (front-, rear-right) low
    v = check.update(0.02, 0.0, math.radians(40.0), 0.0, [0.3] * 4, (0.0, 0.0, 0.0))
    assert v is not None and not v.ok and v.failed_axes == ("roll",)
    assert v.motors == (1, 4) and "before lift-off" in v.reason and check.done
    assert check.update(0.04, 0.0, 0.0, 0.0, [0.3] * 4, (0.0, 0.0, 0.0)) is None  # judged


def test_no_lift_off_in_time_fails_and_a_fast_rate_fails():
    check = _check(liftoff_timeout=1.0)
    for k in range(50):
        assert check.update(k * 0.02, 0.0, 0.0, 0.0, [0.9] * 4, (0.0, 0.0, 0.0)) is None
    v = check.update(1.02, 0.0, 0.0, 0.0, [0.9] * 4, (0.0, 0.0, 0.0))
    assert not v.ok and "no lift-off within 1.0 s" in v.reason and "0.90" in v.reason
    spin = _check()
    spin.update(0.0, 0.0, 0.0, 0.0, [0.3] * 4, (0.0, 0.0, 0.0))
    v = spin.update(0.02, 0.05, 0.0, 0.0, [0.3] * 4, (0.0, 0.0, 4.0))
    assert not v.ok and v.failed_axes == ("yaw",) and "yaw rate +229 deg/s" in v.reason


def test_a_fast_rate_counts_only_while_it_turns_away_from_the_set_point():
    """A vehicle pitched +10 deg from its set-point and braking at 4 rad/s toward it is doing
    what the attitude law asks; the same rate away from the set-point is a fault."""
    toward = _check()
    toward.update(0.0, 0.0, 0.0, 0.0, [0.3] * 4, (0.0, 0.0, 0.0))
    errors = (0.0, math.radians(10.0), 0.0)
    assert toward.update(0.02, 0.05, 0.0, 0.1, [0.3] * 4, (0.0, -4.0, 0.0), errors) is None
    away = _check()
    away.update(0.0, 0.0, 0.0, 0.0, [0.3] * 4, (0.0, 0.0, 0.0))
    v = away.update(0.02, 0.05, 0.0, 0.1, [0.3] * 4, (0.0, 4.0, 0.0), errors)
    assert not v.ok and v.failed_axes == ("pitch",) and "pitch rate +229 deg/s" in v.reason
    # without set-points: away from level
    level = _check()
    level.update(0.0, 0.0, 0.0, 0.0, [0.3] * 4, (0.0, 0.0, 0.0))
    assert level.update(0.02, 0.05, 0.0, 0.1, [0.3] * 4, (0.0, -4.0, 0.0)) is None


# -- on the in-process plant, in closed loop from the take-off command -------------------------
def _fly(vehicle, config, adapt: bool = False):
    """(the lift-off event, lift-off time, crashed) of a take-off at 0.5 s."""
    from sitl.simulate import Action, Scenario, fly

    actions = (Action(0.5, "takeoff"),) + ((Action(0.5, "adaptation", True),) if adapt else ())
    result = fly(vehicle, Scenario(3.0, actions), config=config, seed=2)
    (event,) = [e for e in result.events if e["event"] == "spinup"]
    lift = next(r["t"] for r in result.records if r["position"][2] > 0.02)
    return event, lift, result


@pytest.mark.slow
def test_on_the_plant_the_right_layout_passes_and_wrong_ones_are_stopped_in_the_first_second():
    """PX4's quad X on both sides passes; the paper's mirrored spins, two motors swapped and one
    motor reversed are each stopped within the first second of flight, the motors at zero; the
    first two without a crash."""
    from sitl.plant.vehicle import load_vehicle

    vehicle = load_vehicle("quad_x")
    good, _, result = _fly(vehicle, FlightConfig())
    assert "passed" in good["detail"] and result.core.liftoff_failure is None
    assert result.records[-1]["mode"] in ("takeoff", "hold") and not result.crashed
    faults = {
        "mirrored": (vehicle, FlightConfig(estimate=PAPER_ESTIMATE)),
        "1-3 swapped": (swapped(vehicle, 0, 2), FlightConfig()),
        "3-4 swapped": (swapped(vehicle, 2, 3), FlightConfig()),
        "1 reversed": (reversed_motor(vehicle, 0), FlightConfig()),
    }
    for name, (plant_vehicle, config) in faults.items():
        event, lift, result = _fly(plant_vehicle, config)
        assert "FAILED" in event["detail"], name
        assert event["t"] - lift < 1.0, name
        assert result.core.liftoff_failure is not None, name
        after = [r for r in result.records if r["t"] > event["t"]]
        assert after and all(max(r["c"]) == 0.0 for r in after), name
        if name != "1 reversed":  # it tips so fast that the motors stop too late to save it
            assert not result.crashed, name
    mirrored, _, _ = _fly(*faults["mirrored"])
    assert "yaw" in mirrored["detail"]


@pytest.mark.slow
def test_crude_but_right_models_are_not_stopped():
    """The campaign's random vehicles (per-rotor k and b, CM offset, mass and inertia off the
    estimate) tip hard at lift-off and still fly with adaptation: the check passes them all."""
    from lab.scenarios import scenario_by_name
    from sitl.plant.vehicle import random_vehicle

    spec = scenario_by_name("random_hover_4", random_count=15)
    cases = [(v.build(), None) for v, _ in spec.flights]
    cases += [(random_vehicle(seed, 6), None) for seed in range(4)]
    for vehicle, _ in cases:
        config = (
            spec.flight_config(vehicle)
            if vehicle.n_rotors == 4
            else dataclasses.replace(FlightConfig(), estimate=vehicle.estimate)
        )
        event, _, result = _fly(vehicle, config, adapt=True)
        assert "passed" in event["detail"], (vehicle.name, event["detail"])
        assert not result.crashed
