"""Rotor layouts in PX4's numbering (companion.core.airframes) and their use in configurations."""

from __future__ import annotations

import math

import numpy as np
import pytest

from companion.core.airframes import AIRFRAMES, estimate_table, from_px4_rotors, layout
from companion.core.config import DEFAULT_ESTIMATE, PAPER_ESTIMATE, FlightConfig
from companion.core.dynamic_matrix import RotorEstimate, nominal_matrix
from companion.core.errors import ConfigError
from companion.service.config import ServiceConfig, service_config_from_mapping

NUMBERS = {"mass": 1.07, "gamma": 2.0, "k": 1.25e-5, "b": 2.0e-7, "omega_max": 820.0}


def where(p: tuple[float, float]) -> str:
    """front/rear and left/right of an FLU position (y left)."""
    fb = "front" if p[0] > 1e-9 else "rear" if p[0] < -1e-9 else ""
    lr = "left" if p[1] > 1e-9 else "right" if p[1] < -1e-9 else ""
    return "-".join(x for x in (fb, lr) if x)


def test_quad_x_is_px4s_motor_numbering():
    positions, spins = layout("quad_x", 0.18)
    assert [where(p) for p in positions] == ["front-right", "rear-left", "front-left", "rear-right"]
    assert spins == ("ccw", "ccw", "cw", "cw")
    assert all(math.hypot(*p) == pytest.approx(0.18) for p in positions)


def test_paper_preset_is_the_papers_vehicle_and_quad_x_mirrors_its_spins():
    positions, spins = layout("paper", 0.18)
    assert positions == PAPER_ESTIMATE.positions
    assert spins == PAPER_ESTIMATE.spins == ("cw", "cw", "ccw", "ccw")
    assert DEFAULT_ESTIMATE.positions == positions
    assert DEFAULT_ESTIMATE.spins == tuple("ccw" if s == "cw" else "cw" for s in spins)


def test_the_default_estimate_is_px4s_quad_x():
    assert FlightConfig().estimate == DEFAULT_ESTIMATE
    assert ServiceConfig().estimate == DEFAULT_ESTIMATE
    assert DEFAULT_ESTIMATE.spins == layout("quad_x", 0.18)[1]


def test_plus_and_hexa_and_octo_layouts_follow_px4():
    assert [where(p) for p in layout("quad_plus", 1.0)[0]] == ["right", "left", "front", "rear"]
    assert layout("quad_plus", 1.0)[1] == ("ccw", "ccw", "cw", "cw")
    hexa_x = layout("hexa_x", 1.0)
    assert [where(p) for p in hexa_x[0]] == [
        "right", "left", "front-left", "rear-right", "front-right", "rear-left"
    ]  # fmt: skip
    assert hexa_x[1] == ("cw", "ccw", "cw", "ccw", "ccw", "cw")
    hexa_plus = layout("hexa_plus", 1.0)
    assert [where(p) for p in hexa_plus[0]] == [
        "front", "rear", "rear-left", "front-right", "front-left", "rear-right"
    ]  # fmt: skip
    assert layout("octo_x", 1.0)[1] == ("cw", "cw", "ccw", "ccw", "ccw", "ccw", "cw", "cw")
    octo_plus = layout("octo_plus", 1.0)
    assert [where(p) for p in octo_plus[0]][:2] == ["front", "rear"]
    assert octo_plus[1] == ("cw", "cw", "ccw", "ccw", "ccw", "ccw", "cw", "cw")


@pytest.mark.parametrize("name", sorted(AIRFRAMES))
def test_every_preset_is_a_balanced_controllable_layout(name):
    positions, spins = layout(name, 0.2)
    est = RotorEstimate(positions=positions, spins=spins, **NUMBERS)
    a0 = nominal_matrix(est)
    assert np.linalg.matrix_rank(a0) == 4
    assert spins.count("cw") == spins.count("ccw")
    # a uniform command gives thrust and no torque: the layout is centred and balanced
    torque = a0[1:] @ np.ones(len(spins))
    assert np.allclose(torque, 0.0, atol=1e-9 * np.abs(a0[1:]).max())


def test_px4_rotor_rows_become_flu_positions_and_spins():
    # CA_ROTORn_PX / PY / KM of a PX4 SITL quad (FRD, KM > 0 counter-clockwise)
    rows = [[0.1515, 0.245, 0.05], [-0.1515, -0.1875, 0.05], [0.1515, -0.245, -0.05],
            [-0.1515, 0.1875, -0.05]]  # fmt: skip
    positions, spins = from_px4_rotors(rows)
    assert positions[0] == (0.1515, -0.245)  # front-right: FLU y is -PY
    assert spins == ("ccw", "ccw", "cw", "cw")
    with pytest.raises(ConfigError, match=r"px4_rotors\[1\].*KM is 0"):
        from_px4_rotors([[1, 1, 0.05], [1, -1, 0.0]])
    with pytest.raises(ConfigError, match=r"px4_rotors\[0\].*\[PX, PY, KM\]"):
        from_px4_rotors([[1, 1]])


def test_configuration_takes_an_airframe_and_arm():
    cfg = service_config_from_mapping({"estimate": {"airframe": "hexa_x", "arm": 0.25, **NUMBERS}})
    assert cfg.estimate.n_rotors == 6
    assert cfg.estimate.spins == layout("hexa_x", 0.25)[1]
    rows = [[0.1, 0.1, 0.05], [-0.1, -0.1, 0.05], [0.1, -0.1, -0.05], [-0.1, 0.1, -0.05]]
    cfg = service_config_from_mapping({"estimate": {"px4_rotors": rows, **NUMBERS}})
    assert cfg.estimate.spins == ("ccw", "ccw", "cw", "cw")


@pytest.mark.parametrize(
    ("table", "key", "why"),
    [
        ({"airframe": "quad_h", "arm": 0.2}, "estimate.airframe", "unknown airframe 'quad_h'"),
        ({"airframe": "quad_x"}, "estimate.arm", "is required with airframe"),
        ({"airframe": "quad_x", "arm": -1.0}, "estimate.arm", "must be a length > 0"),
        ({"airframe": "quad_x", "arm": 0.2, "spins": ["cw"] * 4}, "estimate.spins", "sets the"),
        ({"airframe": "quad_x", "arm": 0.2, "positions": []}, "estimate.positions", "give one"),
        ({"arm": 0.2}, "estimate.arm", "only goes with airframe"),
    ],
)
def test_a_bad_layout_in_the_configuration_names_the_key(table, key, why):
    with pytest.raises(ConfigError) as err:
        service_config_from_mapping({"estimate": {**table, **NUMBERS}})
    assert err.value.field == key
    assert why in err.value.reason


def test_a_table_without_a_preset_is_unchanged():
    table = {"positions": [[1, 0]], "spins": ["cw"]}
    assert estimate_table(table) == table


def test_a_partial_estimate_names_every_missing_key_at_once():
    from companion.core.config import flight_config_from_mapping

    with pytest.raises(ConfigError) as info:
        flight_config_from_mapping({"estimate": {"airframe": "quad_x", "arm": 0.2}})
    assert info.value.field == "estimate.mass"
    assert "required as a whole" in info.value.reason
    assert info.value.reason.endswith("missing: mass, gamma, k, b, omega_max")
    with pytest.raises(ConfigError, match=r"^estimate\.positions: .*missing: positions, gamma"):
        flight_config_from_mapping({"estimate": {"mass": 1.2}})


def test_an_unknown_estimate_key_lists_the_layout_keys_too():
    from companion.core.config import flight_config_from_mapping

    with pytest.raises(ConfigError, match=r"^estimate\.mas: unknown key") as info:
        flight_config_from_mapping({"estimate": {"mas": 3.0}})
    for key in ("airframe", "arm", "px4_rotors", "positions", "mass"):
        assert repr(key) in info.value.reason


def test_layout_errors_number_motors_from_1_and_name_the_key_written():
    from companion.core.config import flight_config_from_mapping

    numbers = {"mass": 1.07, "gamma": 2.0, "k": 1.25e-5, "b": 2e-7, "omega_max": 820.0}
    rows = [[0.1515, 0.245, 0.05], [0.1515, 0.245, 0.05], [0.1515, -0.245, -0.05],
            [-0.1515, 0.1875, -0.05]]  # fmt: skip
    with pytest.raises(ConfigError) as info:
        flight_config_from_mapping({"estimate": {"px4_rotors": rows, **numbers}})
    assert str(info.value) == (
        "estimate.px4_rotors: motors 1 and 2 are at the same position [0.1515, 0.245]"
    )
    positions = [[0.1, -0.1], [-0.1, 0.1], [0.1, -0.1], [-0.1, -0.1]]
    spins = ["cw", "cw", "ccw", "ccw"]
    with pytest.raises(ConfigError) as info:
        flight_config_from_mapping({"estimate": {"positions": positions, "spins": spins,
                                                 **numbers}})  # fmt: skip
    assert (
        str(info.value) == "estimate.positions: motors 1 and 3 are at the same position [0.1, -0.1]"
    )
