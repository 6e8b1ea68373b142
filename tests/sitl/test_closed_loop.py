"""Closed-loop behaviour of the law on the plant: eq. (7), the Lyapunov function, N > 4."""

import dataclasses
import math

import numpy as np
import pytest

from companion.core.adaptive import AdaptiveController, AdaptiveGains, LamScale, Robustness
from companion.core.config import FlightConfig
from companion.core.frames import wrap_pi
from sitl.plant.dynamics import Multirotor
from sitl.plant.vehicle import load_vehicle
from sitl.simulate import Action, Scenario, fly

CONTROL_HZ = 500.0  # close to continuous time, so the discrete loop can be held to eq. (7)


def ideal(name: str):
    """The vehicle with (nearly) instantaneous motors and no drag: the model of eq. (5)."""
    v = load_vehicle(name)
    return dataclasses.replace(v, motor_tau=1e-4, linear_drag=0.0, angular_drag=0.0)


def truth_errors(plant: Multirotor, z_d: float) -> tuple[tuple, tuple]:
    phi, theta, psi = plant.euler()
    p, q, r = plant.rates
    e = (plant.position[2] - z_d, phi, theta, wrap_pi(psi))
    e_dot = (plant.velocity[2], p, q, r)
    return e, e_dot


def fly_truth(ctl: AdaptiveController, plant: Multirotor, z_d: float, seconds: float, each=None):
    dt = 1.0 / CONTROL_HZ
    log = []
    for k in range(round(seconds * CONTROL_HZ)):
        e, e_dot = truth_errors(plant, z_d)
        out = ctl.update(e, e_dot)
        log.append((k * dt, e, out))
        if each is not None:
            each(out)
        plant.step(out.c, dt)
    return log


def test_known_matrix_gives_the_critically_damped_response_of_eq7():
    vehicle = ideal("paper")
    plant = Multirotor(vehicle, rate_hz=1000.0)
    plant.hover(z=0.7)
    e_phi0 = math.radians(5.0)
    plant.set_state(euler=(e_phi0, 0.0, 0.0))
    ctl = AdaptiveController(vehicle.true_matrix(), rate_hz=CONTROL_HZ)
    log = fly_truth(ctl, plant, z_d=0.8, seconds=3.0)
    kz, kphi = ctl.gains.k[0], ctl.gains.k[1]
    worst_z = worst_phi = 0.0
    for t, e, _ in log:
        # eq. (7) with e(0) = e0, e_dot(0) = 0:  e(t) = e0 (1 + K t) exp(-K t)
        z_exact = -0.1 * (1 + kz * t) * math.exp(-kz * t)
        phi_exact = e_phi0 * (1 + kphi * t) * math.exp(-kphi * t)
        worst_z = max(worst_z, abs(e[0] - z_exact))
        worst_phi = max(worst_phi, abs(e[1] - phi_exact))
    assert worst_z < 0.003  # 3 % of the 10 cm step
    assert worst_phi < 0.03 * e_phi0
    # and it is the response of eq. (7), not just any convergent one: halfway through the
    # z transient the error is where the analytic curve says, not where a wrong K would put it
    t_half = 1.0 / kz
    e_half = next(e for t, e, _ in log if t >= t_half)[0]
    assert e_half == pytest.approx(-0.1 * 2 * math.exp(-1), abs=0.002)


def test_lyapunov_function_does_not_increase_without_noise_or_saturation():
    """V = 1/2 s^T s + 1/2 tr(A~^T Lambda^-1 A~) is non-increasing (the paper's proof)."""
    vehicle = ideal("paper")
    a_true = vehicle.true_matrix()
    plant = Multirotor(vehicle, rate_hz=1000.0)
    plant.hover(z=0.8)
    ctl = AdaptiveController(
        vehicle.nominal_matrix(),
        # the proof's constant Lambda: the gain schedule (Lambda P(t)) cancels only where rho = 1,
        # and lam per unit of the estimate's hover command moves Lambda with A_hat
        gains=AdaptiveGains(lam_scale=LamScale.NOMINAL),
        robust=Robustness(projection=False, gain_schedule=False),
        rate_hz=CONTROL_HZ,
        adapting=True,
    )
    values, dissipation, saturated = [], [], []
    k = np.array(ctl.gains.k)

    def each(out):
        s = np.array(out.s)
        values.append(ctl.lyapunov(out.s, a_true))
        dissipation.append(float(s @ (k * s)) / CONTROL_HZ)
        saturated.append(out.saturated)

    fly_truth(ctl, plant, 0.8, 8.0, each=each)
    values = np.asarray(values)
    assert not any(saturated)
    # discretisation allows only round-off-sized increases, relative to the starting value
    assert np.diff(values).max() <= 1e-4 * values[0]
    # and V_dot = -s^T K s: the total decrease is the integrated dissipation (within 10 %)
    decrease = values[0] - values[-1]
    assert decrease > 0.01 * values[0]
    assert decrease == pytest.approx(sum(dissipation[:-1]), rel=0.1)


@pytest.mark.parametrize("preset", ["hexa", "octa"])
def test_hexa_and_octa_hover_with_the_right_inverse(preset):
    vehicle = load_vehicle(preset)
    scenario = Scenario(25.0, (Action(0.5, "takeoff"), Action(8.0, "adaptation", True)))
    result = fly(vehicle, scenario, config=FlightConfig(estimate=vehicle.estimate), seed=4)
    assert not result.crashed
    last = [r for r in result.records if r["t"] > 20.0]
    e = np.array([r["e"] for r in last])
    assert np.mean(np.abs(e[:, 0])) < 0.02
    assert np.all(np.sqrt(np.mean(e[:, 1:] ** 2, axis=0)) < math.radians(1.0))
    assert all(r["mode"] == "hold" for r in last)
    assert len(last[0]["u"]) == vehicle.n_rotors


def test_the_default_estimate_flies_the_default_sitl_vehicle_and_the_papers_spins_do_not():
    """PX4's Quadrotor X on both sides hovers; the paper's mirrored spins on the same vehicle
    cannot be learned away (projection keeps A_hat's signs): the yaw runs off (with the lift-off
    check off; with it, the motors stop within the first second)."""
    from dataclasses import replace

    from companion.core.config import PAPER_ESTIMATE
    from companion.core.spinup import SpinUpConfig

    vehicle = load_vehicle("quad_x")
    scenario = Scenario(12.0, (Action(0.5, "takeoff"), Action(0.5, "adaptation", True)))
    good = fly(vehicle, scenario, config=FlightConfig(), seed=3)
    assert not good.crashed
    last = good.records[-50:]
    assert all(abs(r["true_position"][2] - 0.8) < 0.1 for r in last)
    assert max(abs(r["true_euler"][2]) for r in good.records) < math.radians(20)
    unchecked = FlightConfig(estimate=PAPER_ESTIMATE, spinup=SpinUpConfig(enabled=False))
    bad = fly(vehicle, scenario, config=unchecked, seed=3)
    worst_yaw = max(abs(r["true_euler"][2]) for r in bad.records)
    assert bad.crashed or worst_yaw > math.radians(90)
    checked = fly(vehicle, scenario, config=replace(unchecked, spinup=SpinUpConfig()), seed=3)
    assert checked.core.liftoff_failure is not None and not checked.crashed
    assert checked.records[-1]["mode"] == "idle"
