"""The pre-flight check of the configured layout (companion.core.vehicle_check) and
``companion check-vehicle`` / ``companion run`` refusing an insane one."""

from __future__ import annotations

import dataclasses
import subprocess
import sys

import pytest

from companion.core.airframes import AIRFRAMES, layout
from companion.core.config import DEFAULT_ESTIMATE, PAPER_ESTIMATE
from companion.core.errors import ConfigError
from companion.core.vehicle_check import (
    GEOMETRY_RETRY,
    GEOMETRY_TRIES,
    GeometryCheck,
    GeometryVerdict,
    check_vehicle,
    layout_lines,
    matching_preset,
)
from companion.service.config_check import check_vehicle_config, checked_config

EST = {"mass": 1.07, "gamma": 2.0, "k": 1.25e-5, "b": 2.0e-7, "omega_max": 820.0}


@pytest.mark.parametrize("name", sorted(AIRFRAMES))
def test_every_preset_passes(name):
    positions, spins = layout(name, 0.2)
    est = dataclasses.replace(DEFAULT_ESTIMATE, positions=positions, spins=spins)
    assert check_vehicle(est) == []


def test_unbalanced_spins_fail_with_a_reason():
    est = dataclasses.replace(DEFAULT_ESTIMATE, spins=("ccw", "ccw", "ccw", "cw"))
    (line,) = check_vehicle(est)
    assert line.startswith("yaw is unbalanced: 1 CW and 3 CCW rotors")


def test_thrust_to_weight_out_of_range_fails():
    heavy = dataclasses.replace(DEFAULT_ESTIMATE, mass=3.0)
    assert any("thrust-to-weight" in p and "1.14" in p for p in check_vehicle(heavy))
    light = dataclasses.replace(DEFAULT_ESTIMATE, mass=0.1)
    assert any("thrust-to-weight" in p for p in check_vehicle(light))


def test_a_singular_layout_fails():
    # the rear pair on the front pair's line through the centre: pitch is lost with roll
    est = dataclasses.replace(
        DEFAULT_ESTIMATE,
        positions=((0.1, -0.1), (-0.1, 0.1), (0.1, 0.1000001), (-0.1, -0.1)),
        spins=("ccw", "cw", "cw", "ccw"),
    )
    problems = check_vehicle(est)
    assert any("singular" in p or "yaw" in p for p in problems), problems


def test_the_layout_is_described_and_a_mirror_is_named():
    assert layout_lines(DEFAULT_ESTIMATE)[0].startswith("motor 1: front-right")
    assert matching_preset(DEFAULT_ESTIMATE) == ("quad_x", False)
    assert matching_preset(PAPER_ESTIMATE) == ("paper", False)
    mirrored = dataclasses.replace(DEFAULT_ESTIMATE, positions=layout("hexa_x", 0.25)[0],
                                   spins=tuple("cw" if s == "ccw" else "ccw"
                                               for s in layout("hexa_x", 0.25)[1]))  # fmt: skip
    assert matching_preset(mirrored) == ("hexa_x", True)
    assert "every spin mirrored" in layout_lines(mirrored)[-1]


def test_check_vehicle_command_and_run_refuse_an_insane_layout(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text('[estimate]\nairframe = "quad_x"\narm = 0.2\nmass = 3.0\ngamma = 2.0\n'
                   "k = 1.25e-5\nb = 2e-7\nomega_max = 820.0\n")  # fmt: skip
    status, lines = check_vehicle_config(bad)
    assert status == 2 and lines[-1].startswith("FAIL: thrust-to-weight")
    status, lines = check_vehicle_config(None)
    assert status == 0 and lines[-1].startswith("OK")
    with pytest.raises(ConfigError, match="thrust-to-weight"):
        checked_config({"estimate": {"airframe": "quad_x", "arm": 0.2, **EST, "mass": 3.0}})
    for args in (["check-vehicle", "--config", str(bad)], ["run", "--config", str(bad)]):
        proc = subprocess.run([sys.executable, "-m", "companion", *args], capture_output=True,
                              text=True, timeout=120)  # fmt: skip
        assert proc.returncode == 2, proc.stderr
        assert "thrust-to-weight" in proc.stderr


# -- the autopilot's geometry (GeometryCheck) --------------------------------------------------
QUAD_X_ROWS = [[0.15, 0.15, 0.05], [-0.15, -0.15, 0.05], [0.15, -0.15, -0.05],
               [-0.15, 0.15, -0.05]]  # fmt: skip


def answer(check: GeometryCheck, rows, count=None, ctrl_alloc: float | None = 1.0) -> None:
    """The autopilot's PARAM_VALUEs for ``rows`` ([PX, PY, KM] each), decoded."""
    if ctrl_alloc is not None:
        check.on_value("SYS_CTRL_ALLOC", ctrl_alloc)
    check.on_value("CA_ROTOR_COUNT", len(rows) if count is None else count)
    for i, row in enumerate(rows):
        for k, v in zip(("PX", "PY", "KM"), row, strict=True):
            check.on_value(f"CA_ROTOR{i}_{k}", v)


def test_geometry_check_asks_for_the_count_and_each_rotor_row_then_matches():
    check = GeometryCheck(DEFAULT_ESTIMATE)
    names = check.requests(0.0)
    assert names[:3] == ["SYS_CTRL_ALLOC", "CA_ROTOR_COUNT", "CA_ROTOR0_PX"]
    assert len(names) == 2 + 3 * 4
    assert check.requests(0.1) == []  # nothing due before the retry interval
    answer(check, QUAD_X_ROWS)
    assert check.verdict == GeometryVerdict(
        "match", "autopilot geometry matches the estimate (4 rotors)", refuse=False
    )


def test_one_mirrored_spin_refuses_naming_the_motor():
    check = GeometryCheck(DEFAULT_ESTIMATE)
    check.requests(0.0)
    rows = [list(r) for r in QUAD_X_ROWS]
    rows[2][2] = 0.05  # motor 3 CCW where the estimate says CW
    answer(check, rows)
    assert check.verdict.status == "mismatch" and check.verdict.refuse
    assert "motor 3: the autopilot says CCW, the estimate CW" in check.verdict.text
    assert "motor 1" not in check.verdict.text


def test_a_different_count_refuses_at_once_and_swapped_positions_name_both_motors():
    check = GeometryCheck(DEFAULT_ESTIMATE)
    check.requests(0.0)
    check.on_value("CA_ROTOR_COUNT", 6)
    assert check.verdict.refuse
    assert "CA_ROTOR_COUNT 6, the estimate 4 rotors" in check.verdict.text
    check = GeometryCheck(DEFAULT_ESTIMATE)
    rows = [
        QUAD_X_ROWS[1],
        QUAD_X_ROWS[0],
        *QUAD_X_ROWS[2:],
    ]  # motors 1 and 2 in each other's place
    answer(check, rows)
    assert check.verdict.refuse
    assert "motor 1: the autopilot has it at" in check.verdict.text
    assert "motor 2: the autopilot has it at" in check.verdict.text


def test_no_answer_warns_after_the_bounded_retries_or_refuses_when_required():
    for require in (False, True):
        check = GeometryCheck(DEFAULT_ESTIMATE, require=require)
        sent = [check.requests(i * GEOMETRY_RETRY) for i in range(GEOMETRY_TRIES + 2)]
        assert [bool(s) for s in sent] == [True] * GEOMETRY_TRIES + [False, False]
        assert check.verdict.status == "unavailable"
        assert check.verdict.refuse is require
        assert "no answer for CA_ROTOR_COUNT" in check.verdict.text
        assert ("refusing to fly" in check.verdict.text) is require


def test_only_unanswered_parameters_are_asked_again_and_a_missing_mixer_switch_is_fine():
    check = GeometryCheck(DEFAULT_ESTIMATE)
    check.requests(0.0)
    answer(check, QUAD_X_ROWS[:2], count=4, ctrl_alloc=None)
    again = check.requests(GEOMETRY_RETRY)
    assert "CA_ROTOR0_PX" not in again and "CA_ROTOR2_PX" in again and "SYS_CTRL_ALLOC" in again
    answer(check, QUAD_X_ROWS, ctrl_alloc=None)  # PX4 after v1.13: no SYS_CTRL_ALLOC
    assert check.verdict is None  # its requests are not spent yet
    for i in range(2, GEOMETRY_TRIES + 2):
        check.requests(i * GEOMETRY_RETRY)
    assert check.verdict.status == "match"


def test_a_mixer_based_autopilot_or_a_backend_without_parameters_is_unavailable():
    check = GeometryCheck(DEFAULT_ESTIMATE)
    check.on_value("SYS_CTRL_ALLOC", 0)
    assert check.verdict.status == "unavailable" and not check.verdict.refuse
    assert "SYS_CTRL_ALLOC = 0" in check.verdict.text
    check = GeometryCheck(DEFAULT_ESTIMATE, require=True)
    check.not_available("geometry not available over DDS")
    assert check.verdict.refuse and "geometry not available over DDS" in check.verdict.text


def test_a_km_of_zero_from_the_autopilot_is_named():
    check = GeometryCheck(DEFAULT_ESTIMATE)
    rows = [list(r) for r in QUAD_X_ROWS]
    rows[1][2] = 0.0
    answer(check, rows)
    assert check.verdict.refuse and "CA_ROTOR1: KM is 0" in check.verdict.text


def test_arms_in_another_unit_than_the_autopilots_refuse_naming_the_motor():
    """Directions alike, but the estimate's arms 10 times the autopilot's (cm against dm):
    a mismatch; a crude arm within a factor of 2 either way still matches."""
    for arm, status in ((1.8, "mismatch"), (0.05, "mismatch"), (0.4, "match"), (0.11, "match")):
        positions, spins = layout("quad_x", arm)
        check = GeometryCheck(dataclasses.replace(DEFAULT_ESTIMATE, positions=positions))
        answer(check, QUAD_X_ROWS)  # arms of 0.212 m
        assert check.verdict.status == status, (arm, check.verdict.text)
        if status == "mismatch":
            assert check.verdict.refuse
            assert "motor 1: the autopilot has it at (+0.150, -0.150) m FLU" in check.verdict.text


# -- the plausibility of the estimate's numbers ----------------------------------------------
QUAD = {"airframe": "quad_x", "arm": 0.18, **EST}


@pytest.mark.parametrize(
    ("change", "key", "words"),
    [
        ({"arm": 180}, "estimate.arm", "180 m is outside [0.02, 3] m"),  # mm
        ({"arm": 18}, "estimate.arm", "in metres"),  # cm
        ({"arm": 0.01}, "estimate.arm", "outside"),
        ({"b": 1e-30}, "estimate.b", "b / k = 8e-26 m"),
        ({"b": 1.0}, "estimate.b", "outside [0.001, 0.2] m"),
        ({"b": EST["k"]}, "estimate.b", "b / k = 1 m"),
        ({"gamma": 1e9}, "estimate.gamma", "more than 100"),
        ({"mass": 1070.0, "k": 1.25e-2}, "estimate.mass", "kilograms"),  # g, thrust to match
    ],
)
def test_numbers_no_multirotor_has_are_refused_naming_the_key(change, key, words):
    with pytest.raises(ConfigError, match="^" + key.replace(".", r"\.") + ": ") as exc:
        checked_config({"estimate": {**QUAD, **change}})
    assert words in str(exc.value)


def test_rotor_positions_in_millimetres_name_the_key_written():
    mm = [[127.3, 127.3, 0.05], [-127.3, -127.3, 0.05], [127.3, -127.3, -0.05],
          [-127.3, 127.3, -0.05]]  # fmt: skip
    est = {k: v for k, v in QUAD.items() if k not in ("airframe", "arm")}
    with pytest.raises(ConfigError, match=r"^estimate\.px4_rotors\[0\]: motor 1 is 180 m from"):
        checked_config({"estimate": {**est, "px4_rotors": mm}})
    positions = [row[:2] for row in mm]
    spins = ["ccw", "ccw", "cw", "cw"]
    with pytest.raises(ConfigError, match=r"^estimate\.positions\[0\]: motor 1"):
        checked_config({"estimate": {**est, "positions": positions, "spins": spins}})


@pytest.mark.parametrize(
    ("airframe", "arm", "mass", "k", "b"),
    [
        ("quad_x", 0.033, 0.1, 2.0e-8, 1.0e-10),  # a 100 g whoop: 31 mm props, 40000 rpm
        ("octo_x", 1.0, 25.0, 1.0e-3, 3.0e-5),  # 25 kg heavy-lift, 30-inch props
        ("hexa_x", 0.25, 2.0, 2.0e-5, 4.0e-7),
    ],
)
def test_real_multirotors_from_100_g_to_25_kg_are_accepted(airframe, arm, mass, k, b):
    n = len(AIRFRAMES[airframe].rotors)
    omega = (2.5 * mass * 9.81 / (n * k)) ** 0.5  # thrust-to-weight 2.5
    table = {"airframe": airframe, "arm": arm, "mass": mass, "gamma": 4.0, "k": k, "b": b,
             "omega_max": omega}  # fmt: skip
    checked_config({"estimate": table})
