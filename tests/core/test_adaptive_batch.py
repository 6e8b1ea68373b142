"""BatchAdaptive is AdaptiveController, vehicle by vehicle (the twin cannot drift from the law)."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from companion.core.adaptive import AdaptiveController, AdaptiveGains, Leakage, Robustness
from companion.core.adaptive_batch import BatchAdaptive
from companion.core.config import FlightConfig
from sitl.plant.vehicle import load_vehicle, random_vehicle

CFG = FlightConfig().control
VARIANTS = {
    "default": CFG.robustness,
    "no_schedule_sigma": replace(
        CFG.robustness, gain_schedule=False, leakage=Leakage.SIGMA, sigma=0.05
    ),
    "emod_tilt_unfiltered": replace(
        CFG.robustness,
        leakage=Leakage.E_MOD,
        sigma=0.2,
        tilt_compensation=True,
        regressor_tau=0.0,
        dead_zone=1e-4,
    ),  # fmt: skip
    "torque_bias": replace(
        CFG.robustness, torque_bias=True, bias_gain=(0.5, 10.0, 10.0, 2.0), tilt_compensation=True
    ),
    # the conditioning guard stays on: without it A_hat reaches condition numbers where the
    # rounding of two correct inverses differs visibly
    "bare": Robustness(
        projection=False, desaturate_collective=False, gain_schedule=False, regressor_tau=0.0
    ),  # fmt: skip
}


def _a0s(n_rotors: int, m: int) -> np.ndarray:
    """Nominal matrices of m random vehicles, each off its vehicle's own by up to 30 %."""
    rng = np.random.default_rng(n_rotors)
    a0 = [random_vehicle(s, n_rotors).nominal_matrix() for s in range(m)]
    return np.stack([a * rng.uniform(0.7, 1.3, a.shape) for a in a0])


@pytest.mark.parametrize(
    ("variant", "n_rotors"),
    [("default", 4), ("default", 6), ("no_schedule_sigma", 6), ("emod_tilt_unfiltered", 4),
     ("bare", 6), ("torque_bias", 4), ("torque_bias", 8)],
)  # fmt: skip
def test_batch_law_equals_the_controller_over_random_vehicles_and_errors(
    variant: str, n_rotors: int
) -> None:
    robust, m, steps = VARIANTS[variant], 5, 300
    gains = AdaptiveGains(lam=tuple(4.0 * x for x in CFG.gains.lam))  # let the estimates move
    a0 = _a0s(n_rotors, m)
    single = [AdaptiveController(a, gains, robust, 50.0) for a in a0]
    law = BatchAdaptive(a0, gains, robust, 50.0)
    rng = np.random.default_rng(len(variant))
    saturated = 0
    for k in range(steps):
        scale = 0.3 if k < 100 else 0.01  # a transient (saturating), then small errors
        e, e_dot = rng.normal(0.0, scale, (m, 4)), rng.normal(0.0, 3 * scale, (m, 4))
        acc_ff = rng.normal(0.0, 0.5, (m, 4))
        tilt = np.cos(rng.uniform(0.0, 0.8, m))
        adapting = rng.random(m) < 0.8
        moving = rng.random(m) < 0.3
        law.reference_moving = moving
        u, v, sat = law.step(e, e_dot, acc_ff, tilt, adapting)
        for i, ctl in enumerate(single):
            ctl.adapting, ctl.reference_moving = bool(adapting[i]), bool(moving[i])
            out = ctl.update(tuple(e[i]), tuple(e_dot[i]), tuple(acc_ff[i]), float(tilt[i]))
            assert np.allclose(u[i], out.u, rtol=1e-9, atol=1e-9), (k, i)
            assert np.allclose(v[i], out.v, rtol=1e-9, atol=1e-9), (k, i)
            assert sat[i] == out.saturated, (k, i)
            saturated += out.saturated
    for i, ctl in enumerate(single):
        assert np.allclose(law.a_hat[i], ctl.a_hat, rtol=1e-9, atol=1e-9)
        assert not np.allclose(ctl.a_hat, a0[i], rtol=1e-3)  # it adapted: not a trivial match
        assert law.updates[i] == ctl.stats.updates > 0
        assert np.allclose(law.d_hat[i], ctl.bias, rtol=1e-9, atol=1e-12)
    # the torque-bias estimate moved where it is on (frozen on a vehicle that always saturates)
    assert any(any(ctl.bias) for ctl in single) == robust.torque_bias
    assert saturated > 0  # the limits were exercised


def test_batch_adaptive_refuses_ill_conditioned_updates() -> None:
    a0 = load_vehicle("quad").nominal_matrix()[None]
    law = BatchAdaptive(np.repeat(a0, 2, axis=0), CFG.gains, CFG.robustness, 50.0)
    bad = law.a_hat.copy()
    bad[0, 1] = bad[0, 2]  # two equal rows: singular
    bad[1, 0, 0] = math.nan
    _, ok = law._checked_inverse(bad)
    assert not ok.any()
    _, ok = law._checked_inverse(law.a0)
    assert ok.all()


@pytest.mark.parametrize("n_rotors", [4, 6])
def test_batch_guard_and_inverse_agree_with_the_controller(n_rotors: int) -> None:
    a0 = load_vehicle("quad" if n_rotors == 4 else "hexa").nominal_matrix()
    single = AdaptiveController(a0, CFG.gains, CFG.robustness)
    rng = np.random.default_rng(2)
    cands = a0 * rng.uniform(0.2, 5.0, (400, *a0.shape))
    cands[:, 3] *= 10.0 ** rng.uniform(-3.0, 0.0, (400, 1))  # a weak yaw row: some ill-conditioned
    law = BatchAdaptive(np.repeat(a0[None], len(cands), axis=0), CFG.gains, CFG.robustness, 50.0)
    b, ok = law._checked_inverse(cands)
    assert 0 < ok.sum() < len(cands)
    for i, cand in enumerate(cands):
        inverse = single._checked_inverse(cand)
        assert ok[i] == (inverse is not None)
        if ok[i]:
            assert np.allclose(b[i], inverse, rtol=1e-12, atol=1e-15)
