"""Bad configuration is refused at start, with an error naming the field."""

import math
import re
import tomllib

import pytest

from companion.core.config import PAPER_ESTIMATE, FlightConfig, flight_config_from_mapping
from companion.core.dynamic_matrix import RotorEstimate
from companion.core.errors import ConfigError
from companion.core.flight import FlightCore
from sitl.plant.vehicle import load_vehicle


def estimate(**changes) -> RotorEstimate:
    fields = {f: getattr(PAPER_ESTIMATE, f) for f in PAPER_ESTIMATE.__dataclass_fields__}
    fields.update(changes)
    return RotorEstimate(**fields)


@pytest.mark.parametrize(
    ("changes", "field"),
    [
        ({"mass": 0.0}, "estimate.mass"),
        ({"mass": -1.0}, "estimate.mass"),
        ({"k": math.nan}, "estimate.k"),
        ({"b": math.inf}, "estimate.b"),
        ({"gamma": 0.0}, "estimate.gamma"),
        (
            {"positions": PAPER_ESTIMATE.positions[:3], "spins": ("cw", "cw", "ccw")},
            "estimate.positions",
        ),
        ({"positions": ((0.1, 0.0), (0.2, 0.0), (-0.1, 0.0), (-0.2, 0.0))}, "estimate.positions"),
        ({"positions": ((0.1, 0.1), (0.1, 0.1), (-0.1, 0.1), (-0.1, -0.1))}, "estimate.positions"),
        (
            {"positions": ((0.1, math.nan), (-0.1, 0.1), (0.1, 0.1), (-0.1, -0.1))},
            "estimate.positions[0]",
        ),
        ({"spins": ("cw", "cw", "cw", "cw")}, "estimate.spins"),
        ({"spins": ("cw", "cw", "ccw", "up")}, "estimate.spins[3]"),
    ],
)
def test_bad_estimate_is_refused_naming_the_field(changes, field):
    with pytest.raises(ConfigError) as info:
        FlightCore(FlightConfig(estimate=estimate(**changes)))
    assert info.value.field == field


def test_collinear_and_duplicate_messages_say_what_is_wrong():
    with pytest.raises(ConfigError, match="collinear"):
        estimate(positions=((0.1, 0.0), (0.2, 0.0), (-0.1, 0.0), (-0.2, 0.0))).validate()
    with pytest.raises(ConfigError, match="same position"):
        estimate(positions=((0.1, 0.1), (0.1, 0.1), (-0.1, 0.1), (-0.1, -0.1))).validate()


def test_lateral_gains_above_attitude_gains_are_refused():
    with pytest.raises(ConfigError) as info:
        flight_config_from_mapping({"control": {"lateral": {"kp": 9.0}}})
    assert info.value.field == "control.lateral.kp"
    assert "below the attitude gains" in str(info.value)


@pytest.mark.parametrize(
    ("data", "field"),
    [
        ({"estimate": {"mass": 1.0}}, "estimate.positions"),  # required when the table is given
        ({"control": {"rate_hz": "fast"}}, "control.rate_hz"),
        ({"control": {"rate_hz": 0.5}}, "control.rate_hz"),
        ({"control": {"gains": {"k": [1, 2, 3]}}}, "control.gains.k"),
        ({"control": {"gains": {"lam": [1, 2, math.nan, 4]}}}, "control.gains.lam[2]"),
        ({"control": {"robustness": {"leakage": "lots"}}}, "control.robustness.leakage"),
        ({"control": {"yaw_source": "compass"}}, "control.yaw_source"),
        ({"mission": {"takeoff_altitude": 5.0}}, "mission.takeoff_altitude"),
        ({"mission": {"takeoff_altitude": 0.001}}, "mission.takeoff_altitude"),  # not airborne
        ({"mission": {"max_vertical_accel": 10.0}}, "mission.max_vertical_accel"),  # above g
        ({"failsafe": {"mocap_timeout": -1.0}}, "failsafe.mocap_timeout"),
        ({"failsafe": {"ground_contact_time": 0.04}}, "failsafe.ground_contact_time"),  # 2 cycles
        ({"controll": {}}, "controll"),
    ],
)
def test_bad_mapping_is_refused_naming_the_key(data, field):
    with pytest.raises(ConfigError) as info:
        flight_config_from_mapping(data)
    assert info.value.field == field


@pytest.mark.parametrize(
    ("table", "key", "value", "words"),
    [
        ("failsafe", "mocap_timeout", 1e6, "at most 2 s"),
        ("failsafe", "attitude_timeout", 100.0, "at most 1 s"),
        ("failsafe", "blind_descent_rate", 50.0, "at most 2 m/s"),
        ("failsafe", "ground_contact_time", 60.0, "at most 10 s"),
        ("spinup", "liftoff_timeout", 1e9, "at most 30 s"),
        ("mission", "climb_rate", 100.0, "at most 5 m/s"),
        ("mission", "max_speed", 1e9, "at most 20 m/s"),
        ("mission", "arena_x", [-3000.0, 3000.0], "within +-1000 m"),
        ("mission", "max_altitude", 1000.0, "at most 120 m"),
    ],
)
def test_safety_timeouts_and_limits_have_an_upper_bound_naming_the_key(table, key, value, words):
    with pytest.raises(ConfigError, match=rf"^{table}\.{key}: .*{re.escape(words)}"):
        flight_config_from_mapping({table: {key: value}})


def test_every_default_is_within_the_upper_bounds():
    from companion.core.config import FAILSAFE_LIMITS, MISSION_LIMITS

    cfg = FlightConfig().validate()
    spare = {"tumble_tilt": 1.5}  # an angle: 60 deg of at most 90
    for obj, limits in ((cfg.failsafe, FAILSAFE_LIMITS), (cfg.mission, MISSION_LIMITS)):
        for name, (hi, _) in limits.items():
            assert getattr(obj, name) <= hi / spare.get(name, 2), name  # with room to spare


def test_the_tumble_threshold_must_clear_the_commanded_tilt_limit():
    text = "[control.tracking]\nenabled = true\ntilt_max = 0.9\n"  # 51.6 deg
    with pytest.raises(ConfigError) as info:
        flight_config_from_mapping(tomllib.loads(text))
    assert str(info.value) == (
        "failsafe.tumble_tilt: 60.0 deg is within 10 deg of the commanded tilt limit "
        "(51.6 deg, control.tracking.tilt_max)"
    )
    flight_config_from_mapping(tomllib.loads(text + "[failsafe]\ntumble_tilt = 1.2\n"))
    flight_config_from_mapping(tomllib.loads(text + "[failsafe]\ntumble = false\n"))


def test_unknown_preset_is_refused():
    with pytest.raises(ConfigError) as info:
        load_vehicle("no-such-vehicle")
    assert info.value.field == "vehicle" and "paper" in str(info.value)


def test_defaults_are_valid_and_round_trip_from_a_mapping():
    assert flight_config_from_mapping({}) == FlightConfig()
    cfg = flight_config_from_mapping(
        {"control": {"gains": {"k": [2, 9, 9, 5]}}, "mission": {"x": 0.5}}
    )
    assert cfg.control.gains.k == (2.0, 9.0, 9.0, 5.0) and cfg.mission.x == 0.5
