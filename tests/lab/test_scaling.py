"""The adaptation's speed does not depend on the vehicle (lab.scaling, AdaptiveGains.lam)."""

import pytest

from lab.scaling import fly_one


@pytest.mark.slow
def test_convergence_time_is_the_same_from_thrust_to_weight_1_5_to_10():
    flights = [fly_one(r, seed=2) for r in (1.5, 4.0, 10.0)]
    times = [f.t_conv for f in flights]
    assert max(times) < 2.0 * min(times), times
    for f in flights:
        assert not f.crashed
        assert f.z_std_cm < 0.1 and f.att_std_deg < 0.3  # no limit cycle at the end
        assert f.saturated == 0.0
    # eq. (6)'s constant Lambda learns several times slower on the strong vehicle
    weak, strong = fly_one(1.5, 2, normalised=False), fly_one(10.0, 2, normalised=False)
    assert strong.t_conv > 2.0 * weak.t_conv


@pytest.mark.slow
def test_convergence_does_not_depend_on_how_crude_the_estimates_thrust_is():
    """lam per unit of the estimate's hover command: an estimate 30 % too strong or 60 % too
    weak converges alike; per unit of A_hat_0's, the too-weak estimate learns far slower."""
    from companion.core.adaptive import LamScale

    flights = [fly_one(4.0, seed=2, k_error=k) for k in (0.7, 1.6)]
    times = [f.t_conv for f in flights]
    assert max(times) < 1.5 * min(times), times
    for f in flights:
        assert not f.crashed and f.z_std_cm < 0.1 and f.att_std_deg < 0.3
    nominal = fly_one(4.0, seed=2, k_error=1.6, lam_scale=LamScale.NOMINAL)
    assert nominal.t_conv > 1.8 * flights[1].t_conv, (nominal.t_conv, flights[1].t_conv)
