"""Collective desaturation (companion/core/allocation.py) and its use by the adaptive law."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from companion.core.adaptive import AdaptiveController, Robustness
from companion.core.allocation import lower_collective
from companion.core.config import ControlConfig
from companion.core.constants import G
from companion.core.dynamic_matrix import right_inverse
from lab.campaign import fly_flight
from lab.scenarios import scenario_by_name
from sitl.plant.vehicle import load_vehicle

A0 = load_vehicle("paper").nominal_matrix()
HEXA = load_vehicle("hexa").nominal_matrix()


def _collective(a: np.ndarray) -> np.ndarray:
    return right_inverse(a)[:, 0][None, :]


@settings(max_examples=60, deadline=None)
@given(
    thrust=st.floats(0.5 * G, 6.0 * G),
    torques=st.tuples(*[st.floats(-30.0, 30.0)] * 2, st.floats(-3.0, 3.0)),
    hexa=st.booleans(),
)
def test_shift_keeps_torques_and_fixes_the_most_saturated_rotor(thrust, torques, hexa) -> None:
    a = HEXA if hexa else A0
    v = np.array([thrust, *torques])
    raw = (right_inverse(a) @ v)[None, :]
    u = lower_collective(raw, _collective(a), 1.0)
    assert np.allclose((a @ u[0])[1:], v[1:], atol=1e-9)  # torques untouched
    if raw.max() > 1.0:
        assert u.max() == pytest.approx(1.0)  # just enough, not more
        assert (a @ u[0])[0] < thrust  # thrust given up
    else:
        assert np.array_equal(u, raw)  # nothing saturated: nothing moves


def test_rotor_that_the_collective_cannot_relieve_is_ignored() -> None:
    raw = np.array([[1.4, 0.5, 0.5, 0.5]])
    d = np.array([[-0.1, 0.2, 0.2, 0.2]])  # rotor 0 does not rise with the collective
    assert np.array_equal(lower_collective(raw, d, 1.0), raw)  # no absurd shift; caller clips


def test_adaptive_law_keeps_roll_torque_at_full_throttle_only_with_desaturation() -> None:
    e, e_dot = (-3.0, 0.05, 0.0, 0.0), (-2.0, 0.0, 0.0, 0.0)  # far below, rolled 3 deg
    on = AdaptiveController(A0).update(e, e_dot)
    off = AdaptiveController(A0, robust=Robustness(desaturate_collective=False)).update(e, e_dot)
    assert on.saturated and off.saturated
    assert max(on.c) <= 1.0 + 1e-12 and max(off.c) <= 1.0 + 1e-12
    wanted = on.v[1]
    assert (A0 @ on.u)[1] == pytest.approx(wanted, rel=1e-9)  # roll authority kept
    assert abs((A0 @ off.u)[1] - wanted) > 0.2 * abs(wanted)  # clipping alone distorts it


def test_update_uses_the_desaturated_command() -> None:
    # eq. 6's constant Lambda, so the step is Lambda s u^T dt exactly
    ctl = AdaptiveController(A0, robust=Robustness(gain_schedule=False), adapting=True)
    before, lam = ctl.a_hat.copy(), np.array(ctl.lam)[:, None]  # the Lambda of this update
    out = ctl.update((-3.0, 0.05, 0.0, 0.0), (-2.0, 0.0, 0.0, 0.0))
    expected = np.clip(before + ctl.dt * lam * np.outer(out.s, out.u), ctl._lo, ctl._hi)
    assert np.allclose(ctl.a_hat, expected)


def test_payload_at_full_throttle_keeps_attitude_with_desaturation() -> None:
    """The campaign's payload on random quad 101, which it drives to full throttle."""
    spec = scenario_by_name("payload")
    index = next(i for i, (v, _) in enumerate(spec.flights) if v.random_seed == 101)
    on = fly_flight(spec, index, "adaptive")
    control = ControlConfig(robustness=Robustness(desaturate_collective=False))
    off = fly_flight(replace(spec, control=control), index, "adaptive")
    assert not on["diverged"] and not off["diverged"]
    assert on["max_att_rad"] < 0.8 * off["max_att_rad"]
    assert on["rms_att_rad"] < 0.8 * off["rms_att_rad"]
    assert math.isfinite(on["settle_s"])
