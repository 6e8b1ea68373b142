"""The adaptive law (eq. 6) and each robustness part, on the pure controller."""

import math
from dataclasses import replace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from companion.core.adaptive import (
    AdaptiveController,
    AdaptiveGains,
    LamScale,
    Leakage,
    Robustness,
    gram_upper,
    hover_norm_sq,
    inverse_sym4,
    right_inverse,
    trace_weights,
    unit_free_condition_sq,
)
from companion.core.config import PAPER_ESTIMATE, ControlConfig
from companion.core.constants import G
from companion.core.dynamic_matrix import RotorEstimate, nominal_matrix
from companion.core.errors import ConfigError

A0 = nominal_matrix(PAPER_ESTIMATE)
EQ6 = Robustness(gain_schedule=False)  # Lambda constant, as in eq. 6


def hexa_estimate() -> RotorEstimate:
    angles = [math.radians(30 + 60 * i) for i in range(6)]
    pos = tuple((0.25 * math.cos(a), 0.25 * math.sin(a)) for a in angles)
    spins = tuple("cw" if i % 2 else "ccw" for i in range(6))
    return RotorEstimate(pos, spins, 2.0, 2.0, 1.25e-5, 2e-7, 820.0)


def test_quad_command_is_the_inverse():
    ctl = AdaptiveController(A0)
    out = ctl.update((0.05, 0.01, -0.02, 0.03), (0.1, 0.0, 0.05, -0.1))
    k = ctl.gains.k
    e, ed = (0.05, 0.01, -0.02, 0.03), (0.1, 0.0, 0.05, -0.1)
    v = np.array([-2 * k[i] * ed[i] - k[i] ** 2 * e[i] for i in range(4)]) + np.array([G, 0, 0, 0])
    assert not out.saturated
    assert np.allclose(out.u, np.linalg.solve(A0, v))
    assert np.allclose(out.s, [ed[i] + k[i] * e[i] for i in range(4)])
    assert math.isclose(out.v_prime, 0.5 * sum(x * x for x in out.s))
    assert np.allclose(np.square(out.c), out.u)


def test_hexa_command_is_the_minimum_norm_right_inverse():
    a0 = nominal_matrix(hexa_estimate())
    ctl = AdaptiveController(a0)
    out = ctl.update((0.0, 0.02, 0.0, 0.0), (0.0, 0.0, 0.0, 0.0))
    assert np.allclose(a0 @ out.u, out.v)
    assert np.allclose(out.u, np.linalg.pinv(a0) @ np.array(out.v))


def test_update_is_lambda_s_u_transposed_dt():
    # eq. 6's constant Lambda (the gain schedule off; its own tests are below)
    ctl = AdaptiveController(A0, robust=EQ6, rate_hz=50.0, adapting=True)
    before, lam = ctl.a_hat.copy(), np.array(ctl.lam)[:, None]  # the Lambda of this update
    out = ctl.update((-0.1, 0.01, 0.0, 0.0), (0.0, 0.0, 0.0, 0.0))
    expected = before + 0.02 * lam * np.outer(out.s, out.u)
    assert out.adapted
    assert np.allclose(ctl.a_hat, expected)
    # altitude below the set-point (s_z < 0) lowers the thrust row: the law learns a weaker k
    assert np.all(ctl.a_hat[0] < before[0])


def test_no_update_when_adaptation_off():
    ctl = AdaptiveController(A0)
    ctl.update((-0.3, 0.1, 0.1, 0.1), (0.1, 0.1, 0.1, 0.1))
    assert np.array_equal(ctl.a_hat, A0)
    ctl.set_adapting(True)
    ctl.update((-0.3, 0.1, 0.1, 0.1), (0.1, 0.1, 0.1, 0.1))
    assert not np.array_equal(ctl.a_hat, A0)
    ctl.reset()
    assert np.array_equal(ctl.a_hat, A0)


def test_dead_zone_skips_small_errors():
    ctl = AdaptiveController(A0, robust=Robustness(dead_zone=1e-3), adapting=True)
    ctl.update((0.001, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 0.0))
    assert np.array_equal(ctl.a_hat, A0) and ctl.stats.skipped_dead_zone == 1
    ctl.update((0.1, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 0.0))
    assert not np.array_equal(ctl.a_hat, A0)


@pytest.mark.parametrize("leak", [Leakage.SIGMA, Leakage.E_MOD])
def test_leakage_pulls_toward_nominal(leak):
    sigma = 0.5 if leak is Leakage.SIGMA else 50.0  # e-modification scales sigma by |s|
    ctl = AdaptiveController(A0, robust=Robustness(leakage=leak, sigma=sigma), adapting=True)
    ctl.reset(A0 * 1.2)
    dist0 = np.linalg.norm(ctl.a_hat - A0)
    for _ in range(50):
        ctl.update((0.0, 0.0, 0.0, 0.01), (0.0, 0.0, 0.0, 0.0))
    assert np.linalg.norm(ctl.a_hat - A0) < dist0 * 0.95


def test_projection_keeps_signs_and_box():
    robust = Robustness(projection_ratio=(0.5, 2.0))
    ctl = AdaptiveController(A0, robust=robust, adapting=True)
    rng = np.random.default_rng(3)
    for _ in range(3000):
        e = tuple(rng.normal(0, 0.5, 4))
        ctl.update(e, tuple(rng.normal(0, 2.0, 4)))
    ratio = ctl.a_hat / A0
    assert np.all(ratio >= 0.5 - 1e-12) and np.all(ratio <= 2.0 + 1e-12)
    assert np.all(np.sign(ctl.a_hat) == np.sign(A0))
    assert ctl.stats.projected > 0


def test_conditioning_guard_refuses_a_near_singular_estimate():
    ctl = AdaptiveController(A0, robust=Robustness(projection=False, max_condition=20.0))
    # an estimate whose roll row almost equals the pitch row: nearly singular
    bad = A0.copy()
    bad[1] = A0[2] * 1.0001
    with pytest.raises(ConfigError, match="a_hat"):
        ctl.reset(bad)
    assert ctl.condition() == pytest.approx(1.0)
    # drive the update hard toward singularity: every refused step leaves a usable inverse
    ctl.set_adapting(True)
    for _ in range(2000):
        ctl.update((0.0, 5.0, -5.0, 0.0), (0.0, 30.0, -30.0, 0.0))
        assert ctl.condition() <= 20.0
    assert ctl.stats.rejected_ill_conditioned > 0


def octa_estimate() -> RotorEstimate:
    angles = [math.radians(22.5 + 45 * i) for i in range(8)]
    pos = tuple((0.3 * math.cos(a), 0.3 * math.sin(a)) for a in angles)
    spins = tuple("cw" if i % 2 else "ccw" for i in range(8))
    return RotorEstimate(pos, spins, 2.5, 2.0, 1.25e-5, 2e-7, 820.0)


@pytest.mark.parametrize("est", [PAPER_ESTIMATE, hexa_estimate(), octa_estimate()])
def test_guard_is_the_frobenius_condition_of_a0_pinv_a_hat_and_reuses_the_inverse(est):
    """The guard's trace formula against an SVD of A_hat_0^+ A_hat on random estimates."""
    a0 = nominal_matrix(est)
    ctl = AdaptiveController(a0, robust=Robustness(condition_guard=False))
    rng = np.random.default_rng(11)
    for _ in range(200):
        a = a0 * rng.uniform(0.3, 3.0, a0.shape) + rng.normal(0.0, 0.5, a0.shape)
        sv = np.linalg.svd(np.linalg.pinv(a0) @ a, compute_uv=False)[:4]  # rank 4
        frobenius = math.sqrt(np.sum(sv**2) * np.sum(sv**-2.0))
        gram = gram_upper(a.T.ravel().tolist())
        measured = unit_free_condition_sq(
            gram, inverse_sym4(gram), ctl._gram0_inv_weights, ctl._gram0_weights
        )
        assert math.sqrt(measured) == pytest.approx(frobenius, rel=1e-8)
        assert ctl.condition(a) == pytest.approx(sv[0] / sv[-1], rel=1e-8)
        assert ctl.condition(a) <= math.sqrt(measured) <= 4.0 * ctl.condition(a) + 1e-9
        assert np.allclose(ctl._checked_inverse(a), np.linalg.pinv(a), rtol=1e-9, atol=1e-12)
    assert ctl.condition() == pytest.approx(1.0)


def test_guard_refuses_non_finite_singular_and_ill_conditioned_estimates():
    for guard in (True, False):
        ctl = AdaptiveController(A0, robust=Robustness(condition_guard=guard))
        for bad in (np.where(np.eye(4, dtype=bool), math.nan, A0), A0[[0, 1, 1, 3]], 0.0 * A0):
            assert ctl._checked_inverse(bad) is None
        assert ctl._checked_inverse(A0) is not None
    # a roll row that is mostly the pitch row: invertible, but refused by the guard
    near = A0.copy()
    near[1] = A0[2] + 0.01 * A0[1]
    assert 50.0 < ctl.condition(near) < 1e4
    assert ctl._checked_inverse(near) is not None  # guard off
    assert AdaptiveController(A0)._checked_inverse(near) is None


def _upper(m: np.ndarray) -> tuple[float, ...]:
    return tuple(float(m[i, j]) for i in range(4) for j in range(i, 4))


@pytest.mark.parametrize("est", [PAPER_ESTIMATE, hexa_estimate(), octa_estimate()])
def test_plain_float_gram_inverse_and_right_inverse_match_numpy(est):
    """The law's plain-float linear algebra against numpy on random 4 x N estimates."""
    a0 = nominal_matrix(est)
    rng = np.random.default_rng(5)
    for _ in range(100):
        a = a0 * rng.uniform(0.3, 3.0, a0.shape) + rng.normal(0.0, 0.5, a0.shape)
        columns = a.T.ravel().tolist()
        gram = a @ a.T
        assert np.allclose(gram_upper(columns), _upper(gram), rtol=1e-13, atol=0.0)
        inv = np.linalg.inv(gram)
        assert np.allclose(inverse_sym4(_upper(gram)), _upper(inv), rtol=1e-8, atol=1e-12)
        b = right_inverse(columns, _upper(inv))
        assert np.allclose(b, np.linalg.pinv(a), rtol=1e-8, atol=1e-12)
        m = rng.normal(size=(4, 4))
        m = m + m.T
        assert sum(g * w for g, w in zip(_upper(gram), trace_weights(m), strict=True)) == (
            pytest.approx(float(np.trace(gram @ m)), rel=1e-10)
        )


def test_estimate_views_agree_and_never_change_under_a_reader():
    """a_hat (numpy, 4 x N) and a_hat_flat (row by row) are the same estimate, and both are
    new objects: a reader's copy (the telemetry thread's) never changes under it."""
    ctl = AdaptiveController(nominal_matrix(hexa_estimate()), adapting=True)
    ctl.update((0.1, 0.02, -0.03, 0.01), (0.0, 0.1, 0.0, 0.0))
    a, flat = ctl.a_hat, ctl.a_hat_flat
    assert a.shape == (4, 6) and a.ravel().tolist() == flat
    assert not np.allclose(a, ctl.a0)
    a[0, 0] = 99.0
    assert ctl.a_hat[0, 0] != 99.0
    ctl.update((0.1, 0.02, -0.03, 0.01), (0.0, 0.1, 0.0, 0.0))
    assert ctl.a_hat_flat != flat and a.ravel().tolist()[1:] == flat[1:]


def test_plain_float_inverse_is_none_when_singular_or_not_finite():
    gram = _upper(A0 @ A0.T)
    assert inverse_sym4(gram) is not None
    assert inverse_sym4(_upper(np.zeros((4, 4)))) is None
    assert inverse_sym4(_upper(np.ones((4, 4)))) is None  # rank 1: determinant exactly 0
    for bad in (math.nan, math.inf, -math.inf):
        assert inverse_sym4((bad, *gram[1:])) is None
    with pytest.raises(ValueError):  # a column list that is not 4 x N
        gram_upper([1.0] * 6)


def test_lambda_is_lam_per_unit_of_the_estimates_hover_command():
    """AdaptiveGains.lam_scale: Lambda = lam / |u_h|^2 of the current estimate (clamped to
    [1/4, 4] x the nominal |u_h|^2), or of A_hat_0 throughout."""
    lam = np.array(AdaptiveGains().lam)
    ctl = AdaptiveController(A0, adapting=True)
    assert ctl.gains.lam_scale is LamScale.ESTIMATE
    assert np.allclose(ctl.lam, lam / hover_norm_sq(A0))
    ctl.reset(0.7 * A0)  # a weaker estimate hovers at a larger command: a smaller Lambda
    assert hover_norm_sq(0.7 * A0) > 1.9 * hover_norm_sq(A0)
    assert np.allclose(ctl.lam, lam / hover_norm_sq(0.7 * A0))
    ctl.reset(0.1 * A0)  # its hover command clipped at 1 and the factor at 4 x nominal
    assert np.allclose(ctl.lam, lam / (4.0 * hover_norm_sq(A0)))
    ctl.reset()
    assert np.allclose(ctl.lam, lam / hover_norm_sq(A0))
    # an update moves Lambda with the estimate: s_z < 0 weakens the thrust row, Lambda falls
    before = ctl.lam
    for _ in range(50):
        ctl.update((-0.2, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 0.0))
    assert np.allclose(ctl.lam, lam / hover_norm_sq(ctl.a_hat))
    assert all(after < b for after, b in zip(ctl.lam, before, strict=True))
    fixed = AdaptiveController(A0, gains=AdaptiveGains(lam_scale=LamScale.NOMINAL), adapting=True)
    fixed.reset(0.7 * A0)
    for _ in range(50):
        fixed.update((-0.2, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 0.0))
    assert np.allclose(fixed.lam, lam / hover_norm_sq(A0))
    with pytest.raises(ConfigError, match=r"^control\.gains\.lam_scale"):
        AdaptiveGains(lam_scale="fast").validate()


def test_saturated_command_is_limited_and_update_uses_applied():
    robust = Robustness(c_min=0.1, c_max=0.9, gain_schedule=False)
    ctl = AdaptiveController(A0, robust=robust, adapting=True)
    before, lam = ctl.a_hat.copy(), np.array(ctl.lam)[:, None]
    out = ctl.update((-5.0, 1.0, 0.0, 0.0), (-3.0, 5.0, 0.0, 0.0))
    assert out.saturated
    assert min(out.c) >= 0.1 - 1e-12 and max(out.c) <= 0.9 + 1e-12
    assert np.allclose(
        ctl.a_hat, np.clip(before + 0.02 * lam * np.outer(out.s, out.u), ctl._lo, ctl._hi)
    )


def test_tilt_compensation_scales_thrust_only_when_on():
    plain = AdaptiveController(A0).update((0, 0, 0, 0), (0, 0, 0, 0), tilt_cos=0.9)
    comp = AdaptiveController(A0, robust=Robustness(tilt_compensation=True)).update(
        (0, 0, 0, 0), (0, 0, 0, 0), tilt_cos=0.9
    )
    assert plain.v[0] == pytest.approx(G)
    assert comp.v[0] == pytest.approx(G / 0.9)


def test_non_finite_error_is_refused():
    ctl = AdaptiveController(A0)
    with pytest.raises(ValueError, match="non-finite"):
        ctl.update((math.nan, 0, 0, 0), (0, 0, 0, 0))


def test_bad_gains_are_refused_by_their_configuration_with_the_full_key():
    """The law's gains are checked once, by the configuration (the loader's edge)."""
    with pytest.raises(ConfigError, match=r"^control\.gains\.k\[1\]"):
        ControlConfig(gains=AdaptiveGains(k=(1.0, -1.0, 1.0, 1.0))).validate()
    with pytest.raises(ConfigError, match=r"^control\.gains\.lam\[3\]"):
        ControlConfig(gains=AdaptiveGains(lam=(1.0, 1.0, 1.0, 0.0))).validate()
    with pytest.raises(ConfigError, match=r"^control\.robustness\.c_min"):
        ControlConfig(robustness=Robustness(c_min=0.9, c_max=0.5)).validate()


def test_lam_past_k_squared_is_refused_naming_the_axis():
    """rho_max lam <= K^2 per axis: 100 times the default z lam is refused, the defaults, the
    paper's gains and the lab's measured ones (z 4.5, roll and pitch 40) are accepted."""
    with pytest.raises(ConfigError, match=r"^control\.gains\.lam\[0\]: 300 x schedule_max 1\.25"):
        ControlConfig(gains=AdaptiveGains(lam=(300.0, 20.0, 20.0, 2.0))).validate()
    with pytest.raises(ConfigError, match=r"^control\.gains\.lam\[3\].*keep lam <= 12\.8"):
        ControlConfig(gains=AdaptiveGains(lam=(3.0, 20.0, 20.0, 13.0))).validate()
    edge = AdaptiveGains(lam=(5.0, 51.2, 51.2, 12.8))  # exactly K^2 / 1.25
    ControlConfig(gains=edge).validate()
    with pytest.raises(ConfigError, match=r"^control\.gains\.lam\[1\]"):
        ControlConfig(gains=replace(edge, lam=(5.0, 51.3, 51.2, 12.8))).validate()
    unscheduled = AdaptiveGains(lam=(6.25, 64.0, 64.0, 16.0))
    ControlConfig(gains=unscheduled, robustness=EQ6).validate()
    with pytest.raises(ConfigError, match=r"^control\.gains\.lam\[0\]: 6\.25 x schedule_max"):
        ControlConfig(gains=unscheduled).validate()
    for lam in ((3.0, 20.0, 20.0, 2.0), (4.5, 40.0, 40.0, 2.0), (1.56, 7.8, 7.8, 0.78)):
        ControlConfig(gains=AdaptiveGains(lam=lam)).validate()


def test_bad_matrices_are_refused():
    with pytest.raises(ConfigError, match="a0"):
        AdaptiveController(np.ones((4, 4)))
    with pytest.raises(ConfigError, match="a0"):
        AdaptiveController(np.full((4, 4), np.nan))


@settings(max_examples=200, deadline=None)
@given(
    st.lists(st.floats(-1e3, 1e3), min_size=4, max_size=4),
    st.lists(st.floats(-1e3, 1e3), min_size=4, max_size=4),
    st.floats(0.05, 20.0),
    st.integers(0, 2**31 - 1),
)
def test_poor_estimate_and_extreme_errors_stay_finite_and_limited(e, e_dot, scale, seed):
    """A deliberately poor A_hat_0 and any error: no NaN, commands within limits, cond bounded."""
    rng = np.random.default_rng(seed)
    poor = A0 * scale * rng.uniform(0.3, 3.0, A0.shape)
    try:
        ctl = AdaptiveController(poor, robust=Robustness(c_min=0.05, c_max=0.95), adapting=True)
    except ConfigError:
        return  # a singular nominal matrix is refused at start, which is also correct
    for _ in range(5):
        out = ctl.update(tuple(e), tuple(e_dot))
        assert all(math.isfinite(c) and 0.05 - 1e-12 <= c <= 0.95 + 1e-12 for c in out.c)
        assert np.all(np.isfinite(ctl.a_hat))
        assert ctl.condition() < 50.0


def _noise_hover(robust: Robustness, a0: np.ndarray, cycles: int = 6000) -> np.ndarray:
    """Adapt on pure zero-mean sensor noise at a perfect hover; returns diag(A_hat A_hat_0^+).

    Yaw adapts at Lambda = 8 here (the default is 2) so two minutes show the bias clearly."""
    gains = AdaptiveGains(lam=(4.0, 20.0, 20.0, 8.0))
    ctl = AdaptiveController(a0, gains=gains, robust=robust, adapting=True)
    rng = np.random.default_rng(5)
    for _ in range(cycles):
        e = tuple(rng.normal(0.0, [5e-4, 3.5e-3, 3.5e-3, 3.5e-3]))
        e_dot = tuple(rng.normal(0.0, [5e-3, 0.02, 0.02, 0.02]))
        ctl.update(e, e_dot)
    return np.diag(ctl.a_hat @ np.linalg.pinv(a0))


@pytest.mark.parametrize("a0", [A0, nominal_matrix(hexa_estimate())], ids=["quad", "hexa"])
def test_low_passed_regressor_removes_the_noise_bias_that_shrinks_a_hat(a0):
    # s and u = A_hat^+ v share this cycle's noise with a negative correlation: with the
    # paper's regressor (tau = 0) white noise alone shrinks the attitude rows, most of all yaw
    # (the gain schedule off: it would slow the bias 10-fold along with all noise-driven motion)
    paper = _noise_hover(Robustness(regressor_tau=0.0, gain_schedule=False), a0)
    filtered = _noise_hover(Robustness(regressor_tau=0.2, gain_schedule=False), a0)
    # (measured: yaw -3 % on the paper quad, -39 % on the hexa in 2 minutes; the tilt is 10x less)
    assert np.all(paper[1:] < 1.0) and paper[3] < 0.99
    assert np.all(np.abs(filtered[1:] - 1.0) < 0.2 * np.abs(paper[1:] - 1.0))
    if a0.shape[1] > 4:
        assert paper[3] < 0.8 and filtered[3] > 0.95


def test_regressor_is_the_low_passed_applied_command():
    tau, rate = 0.2, 50.0
    robust = Robustness(regressor_tau=tau, gain_schedule=False)
    ctl = AdaptiveController(A0, robust=robust, rate_hz=rate, adapting=True)
    first = ctl.update((-0.1, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 0.0))
    assert np.array_equal(ctl.u_filtered, first.u)  # seeded by the first applied command
    before, uf0 = ctl.a_hat.copy(), np.array(ctl.u_filtered)
    lam = np.array(ctl.lam)[:, None]
    out = ctl.update((0.05, 0.02, -0.01, 0.0), (0.1, 0.0, 0.0, 0.0))
    alpha = (1.0 / rate) / (tau + 1.0 / rate)
    uf = uf0 + alpha * (np.array(out.u) - uf0)
    assert np.allclose(ctl.u_filtered, uf)
    assert np.allclose(ctl.a_hat, before + lam / rate * np.outer(out.s, uf))
    assert not np.allclose(ctl.a_hat, before + lam / rate * np.outer(out.s, out.u))
    ctl.reset()
    assert ctl.u_filtered is None
    with pytest.raises(ConfigError, match=r"^control\.robustness\.regressor_tau"):
        Robustness(regressor_tau=-1.0).validate()


def test_gain_schedule_scales_lambda_by_rho_of_the_low_passed_s():
    rate = 50.0
    robust = Robustness(gain_schedule=True, schedule_tau=0.5, schedule_min=0.1, schedule_max=1.25)
    gains = AdaptiveGains(lam=(2.2, 10.0, 10.0, 1.0))  # slow enough to stay inside the box
    ctl = AdaptiveController(A0, gains=gains, robust=robust, rate_hz=rate, adapting=True)
    alpha = (1.0 / rate) / (0.5 + 1.0 / rate)
    s_ref = np.array(robust.schedule_s_ref)
    s_bar = np.zeros(4)
    rng = np.random.default_rng(3)
    for scale in (1e-4, 1e-3, 3.0):  # noise-sized s, then a persistent model error
        for _ in range(40):
            e = tuple(rng.normal(0.0, scale, 4))
            e_dot = tuple(rng.normal(0.0, scale, 4))
            before, lam = ctl.a_hat.copy(), np.array(ctl.lam)[:, None] / rate
            out = ctl.update(e, e_dot)
            s_bar += alpha * (np.array(out.s) - s_bar)
            x = (s_bar / s_ref) ** 2
            rho = np.minimum(1.25, 0.1 + 0.9 * x)
            assert np.allclose(ctl.s_filtered, s_bar, rtol=1e-12, atol=1e-15)
            assert np.allclose(ctl.a_hat, before + lam * np.outer(rho * out.s, ctl.u_filtered))
        if scale == 1e-4:
            assert np.all(rho < 0.11)  # the floor: a tenth of Lambda, never zero
        if scale == 3.0:
            assert np.all(rho == 1.25)  # a real error: schedule_max x eq. 6's Lambda
    ctl.reset()
    assert ctl.s_filtered == [0.0, 0.0, 0.0, 0.0]


def test_gain_schedule_gives_eq_6_lambda_while_the_reference_moves():
    """A moving set-point's errors are persistent, not noise: rho = 1 while the flight core
    reports the reference moving (unless schedule_off_while_moving is off); s_bar still runs."""
    for off_while_moving in (True, False):
        robust = Robustness(gain_schedule=True, schedule_off_while_moving=off_while_moving)
        ctl = AdaptiveController(A0, robust=robust, adapting=True)
        for _ in range(20):
            ctl.update((1e-4, 1e-4, -1e-4, 1e-4), (0.0, 0.0, 0.0, 0.0))  # s_bar at the floor
        ctl.reference_moving = True
        rho = ctl.schedule((1e-4, 1e-4, -1e-4, 1e-4))
        if off_while_moving:
            assert rho == (1.0, 1.0, 1.0, 1.0)
        else:
            assert all(r < 0.11 for r in rho)
        assert ctl.s_filtered[0] > 0.0
        ctl.reference_moving = False
        assert all(r < 0.11 for r in ctl.schedule((1e-4, 1e-4, -1e-4, 1e-4)))


def test_gain_schedule_off_is_eq_6_and_bad_settings_are_refused():
    out = []
    for on in (False, True):
        ctl = AdaptiveController(A0, robust=Robustness(gain_schedule=on), adapting=True)
        ctl.update((0.3, 0.2, -0.2, 0.1), (0.5, 0.4, 0.0, -0.3))
        out.append(ctl.a_hat.copy())  # s_bar starts at 0: the first step is scaled down
    assert not np.allclose(out[0], out[1])
    for kw, key in (
        ({"schedule_tau": 0.0}, "schedule_tau"),
        ({"schedule_min": 0.0}, "schedule_min"),
        ({"schedule_min": 1.5}, "schedule_min"),
        ({"schedule_max": 0.9}, "schedule_max"),
        ({"schedule_s_ref": (0.02, 0.06, 0.06)}, "schedule_s_ref"),
        ({"schedule_s_ref": (0.02, 0.06, -1.0, 0.05)}, r"schedule_s_ref\[2\]"),
    ):
        with pytest.raises(ConfigError, match=rf"^control\.robustness\.{key}"):
            Robustness(**kw).validate()


# -- torque bias (Robustness.torque_bias) ---------------------------------------------------------
BIAS = Robustness(gain_schedule=False, projection_ratio=(0.99, 1.01), torque_bias=True)


def _hover_with_a_torque(robust: Robustness, d: tuple[float, ...], seconds: float = 30.0):
    """The true model beta_dd = A u - g + d with A = A_hat_0, flown by the law at 50 Hz with
    adaptation on; returns (controller, final e)."""
    ctl = AdaptiveController(A0, robust=robust, adapting=True)
    e, e_dot = np.zeros(4), np.zeros(4)
    for _ in range(int(seconds * 50)):
        out = ctl.update(tuple(e), tuple(e_dot))
        acc = A0 @ np.array(out.u) - np.array([G, 0.0, 0.0, 0.0]) + np.array(d)
        e_dot = e_dot + 0.02 * acc
        e = e + 0.02 * e_dot
    return ctl, e


def test_torque_bias_removes_the_standing_error_of_a_constant_torque():
    # the projection box holds A_hat within 1 % of A_hat_0, so eq. (6) cannot absorb the torque
    d = (0.0, 3.0, -3.0, 0.5)  # rad/s^2 on roll, pitch, yaw
    _, e_off = _hover_with_a_torque(replace(BIAS, torque_bias=False), d)
    ctl, e_on = _hover_with_a_torque(BIAS, d)
    k = np.array(ctl.gains.k)
    assert np.all(np.abs(e_off[1:]) > 0.5 * np.abs(d[1:]) / k[1:] ** 2)  # ~ d / K^2 stands
    assert np.all(np.abs(e_on[1:]) < 1e-4)
    assert ctl.bias[0] == 0.0  # bias_gain[0] = 0 by default: the thrust row has it
    assert np.all(np.sign(ctl.bias[1:]) == np.sign(d[1:]))  # d_hat_dot = Gamma s: d_hat -> d


def test_torque_bias_update_is_gamma_s_dt_bounded_frozen_and_reset():
    robust = replace(BIAS, projection_ratio=(0.25, 4.0), bias_max=(1.0, 0.05, 0.05, 0.05))
    ctl = AdaptiveController(A0, robust=robust, adapting=True)
    out = ctl.update((0.0, 0.01, -0.002, 0.0), (0.0, 0.0, 0.0, 0.001))
    gamma = robust.bias_gain
    assert ctl.bias == pytest.approx(tuple(0.02 * g * s for g, s in zip(gamma, out.s, strict=True)))
    # the command carries it: A_hat u = v - d_hat
    before = ctl.bias
    out = ctl.update((0.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 0.0))
    assert out.v[1] == pytest.approx(-before[1]) and out.v[2] == pytest.approx(-before[2])
    for _ in range(200):  # a large persistent error: the box holds
        assert not ctl.update((0.0, 0.02, -0.02, 0.02), (0.0, 0.0, 0.0, 0.0)).saturated
    assert ctl.bias[1:] == pytest.approx((0.05, -0.05, 0.05))
    assert ctl.stats.bias_clipped > 0
    held = ctl.bias
    ctl.set_adapting(False)  # held while adaptation is off
    ctl.update((0.0, -0.02, 0.02, -0.02), (0.0, 0.0, 0.0, 0.0))
    assert ctl.bias == held
    ctl.reset()
    assert ctl.bias == (0.0, 0.0, 0.0, 0.0)


def test_torque_bias_is_frozen_while_the_command_saturates():
    ctl = AdaptiveController(A0, robust=replace(BIAS, c_max=0.5), adapting=True)
    out = ctl.update((-5.0, 0.2, 0.0, 0.0), (-3.0, 1.0, 0.0, 0.0))
    assert out.saturated
    assert ctl.bias == (0.0, 0.0, 0.0, 0.0)


def test_torque_bias_off_is_eq_6_exactly():
    on = AdaptiveController(A0, robust=replace(BIAS, bias_gain=(0.0, 0.0, 0.0, 0.0)))
    off = AdaptiveController(A0, robust=replace(BIAS, torque_bias=False))
    for c in (on, off):
        c.set_adapting(True)
    rng = np.random.default_rng(5)
    for _ in range(50):
        e, ed = tuple(rng.normal(0, 0.05, 4)), tuple(rng.normal(0, 0.1, 4))
        assert on.update(e, ed).u == off.update(e, ed).u
    assert np.array_equal(on.a_hat, off.a_hat)


def test_bad_torque_bias_settings_are_refused_naming_the_key():
    with pytest.raises(ConfigError, match=r"^control\.robustness\.bias_gain\[1\]"):
        ControlConfig(robustness=Robustness(bias_gain=(0.0, -1.0, 1.0, 1.0))).validate()
    with pytest.raises(ConfigError, match=r"^control\.robustness\.bias_max"):
        ControlConfig(robustness=Robustness(bias_max=(1.0, 1.0, 1.0))).validate()
    with pytest.raises(ConfigError, match=r"^control\.robustness\.bias_max\[3\]"):
        ControlConfig(robustness=Robustness(bias_max=(1.0, 1.0, 1.0, math.inf))).validate()
    # lam + Gamma <= 0.6 K^2 on roll: 20 + 20 > 0.6 * 64
    fast = Robustness(torque_bias=True, bias_gain=(0.0, 20.0, 10.0, 2.0))
    with pytest.raises(ConfigError, match=r"^control\.robustness\.bias_gain\[1\].*0\.6 K\^2"):
        ControlConfig(robustness=fast).validate()
    ControlConfig(robustness=replace(fast, torque_bias=False)).validate()  # off: not checked
    ControlConfig(robustness=Robustness(torque_bias=True)).validate()  # the defaults pass
