"""PX4's behaviour without a protocol (sitl.px4.commander): arming, modes, offboard signal and
its loss, land detection, and the modes PX4 flies itself with the cascade."""

from __future__ import annotations

import math

import pytest

from sitl.plant.vehicle import load_vehicle
from sitl.px4.commander import (
    AutopilotConfig,
    AutoSubMode,
    Commander,
    MainMode,
    NavState,
    Result,
    scaled_sensors,
)

PERIOD = 0.02


@pytest.fixture(scope="module")
def vehicle():
    return load_vehicle("paper")


def make(vehicle, **kw) -> Commander:
    base = AutopilotConfig(sensors=scaled_sensors(0.0), position_noise=0.0, velocity_noise=0.0)
    return Commander(vehicle, AutopilotConfig(**{**base.__dict__, **kw}))


def run(c: Commander, seconds: float, signal: bool = False, motors=None) -> None:
    """Advance ``seconds`` in control periods, sending the offboard signal (and motors)."""
    for _ in range(round(seconds / PERIOD)):
        if signal:
            c.offboard_signal()
        if motors is not None:
            c.set_motors(motors)
        for _ in c.run_to(c.t + PERIOD):
            pass


def airborne(vehicle, z: float = 1.0, **kw) -> Commander:
    c = make(vehicle, **kw)
    c.plant.hover(z)
    assert c.arm(force=True) is Result.ACCEPTED
    return c


def texts(c: Commander) -> list[str]:
    return [e.text for e in c.take_events()]


def test_offboard_needs_the_signal_and_reports_nav_state(vehicle):
    c = make(vehicle)
    assert c.nav_state == NavState.AUTO_LOITER
    assert c.request_mode(MainMode.OFFBOARD) is Result.TEMPORARILY_REJECTED
    run(c, 1.0, signal=True)
    assert c.request_mode(MainMode.OFFBOARD) is Result.ACCEPTED
    assert c.nav_state == NavState.OFFBOARD == 14
    assert c.arm() is Result.ACCEPTED
    c.set_motors((0.2, math.nan, 1.5, -1.0))  # NaN stops the motor; clipped to [0, 1]
    assert c.motor_commands() == (0.2, 0.0, 1.0, 0.0)
    assert c.request_mode(MainMode.POSCTL) is Result.ACCEPTED
    assert c.nav_state == NavState.POSCTL
    assert c.request_mode(9, 0) is Result.TEMPORARILY_REJECTED


def test_disarm_refused_in_the_air_unless_forced(vehicle):
    c = airborne(vehicle)
    assert c.disarm() is Result.TEMPORARILY_REJECTED and c.armed
    assert "Disarming denied: not landed" in texts(c)
    assert c.disarm(force=True) is Result.ACCEPTED and not c.armed


@pytest.mark.parametrize("mode", [(MainMode.POSCTL, 0), (MainMode.AUTO, AutoSubMode.LOITER)])
def test_position_hold_keeps_the_position_within_a_few_cm(vehicle, mode):
    c = make(vehicle)
    c.plant.set_state(position=(0.3, -0.2, 1.5), velocity=(0.4, 0.3, -0.2))
    assert c.arm(force=True) is Result.ACCEPTED
    assert c.request_mode(*mode) is Result.ACCEPTED  # holds where it was, braking first
    assert (c.flight.hold.x, c.flight.hold.y, c.flight.hold.z) == (0.3, -0.2, 1.5)
    run(c, 5.0)
    worst = 0.0
    for _ in range(50):
        run(c, 0.04)
        worst = max(worst, math.dist(c.plant.position, (0.3, -0.2, 1.5)))
    assert worst < 0.03, worst
    assert c.armed and not c.plant.on_ground


def test_land_descends_at_mpc_land_speed_lands_and_disarms(vehicle):
    c = airborne(vehicle, z=2.0)
    assert c.set_param("MPC_LAND_SPEED", 0.7) is None
    assert c.land() is Result.ACCEPTED and c.nav_state == NavState.AUTO_LAND
    run(c, 1.0)
    z0 = c.plant.position[2]
    run(c, 1.0)
    assert c.plant.position[2] - z0 == pytest.approx(-0.7, abs=0.1)
    for _ in range(10):
        run(c, 1.0)
        if not c.armed:
            break
    assert c.plant.on_ground and not c.armed and not c.plant.crashed
    assert math.hypot(*c.plant.position[:2]) < 0.05  # straight down
    assert c.plant.max_touchdown_speed < 1.0
    assert "Disarmed by landed" in texts(c) and c.flights_completed == 1


def test_offboard_loss_fails_safe_to_a_land_that_flies(vehicle):
    c = make(vehicle, offboard_loss_timeout=0.5)
    run(c, 1.0, signal=True)
    assert c.request_mode(MainMode.OFFBOARD) is Result.ACCEPTED
    assert c.arm() is Result.ACCEPTED
    climb = tuple(float(x) * 1.05 for x in vehicle.hover_command())
    run(c, 1.5, signal=True, motors=climb)
    assert not c.plant.on_ground
    texts(c)
    lost_at = c.plant.position
    run(c, 0.4, motors=climb)  # motors still come, the signal does not
    assert c.offboard and not c.failsafe
    run(c, 0.2, motors=climb)
    assert c.failsafe and c.nav_state == NavState.AUTO_LAND
    assert "Failsafe enabled: no offboard, landing" in texts(c)
    # the setpoints no longer reach the motors: PX4 flies the descent itself
    assert c.motor_commands() != climb
    for _ in range(15):
        run(c, 1.0, motors=climb)
        if not c.armed:
            break
    assert c.plant.on_ground and not c.armed and not c.plant.crashed
    assert c.plant.max_touchdown_speed < 1.0
    assert math.dist(c.plant.position[:2], lost_at[:2]) < 0.3
    assert c.flights_completed == 1
    # latched until a mode change is accepted
    assert c.failsafe


def test_offboard_loss_disarms_when_so_configured(vehicle):
    c = make(vehicle, offboard_loss_action="disarm")
    run(c, 1.0, signal=True)
    c.request_mode(MainMode.OFFBOARD)
    c.arm()
    run(c, 1.2)
    assert not c.armed and c.failsafe
    assert "Disarmed by offboard loss" in texts(c)


def test_the_own_flight_arms_in_posctl_takes_off_steps_and_lands(vehicle):
    from sitl.px4.own_flight import ALTITUDE, ARM_AT, CLIMB, STEP_PERIOD, STEPS, OwnFlightPlan

    c = make(vehicle, own_flight=OwnFlightPlan("steps", fly_for=10.0))
    run(c, ARM_AT - 0.1)
    assert not c.armed  # it waits first
    run(c, 0.2)
    assert c.armed and c.nav_state == NavState.POSCTL
    run(c, CLIMB)
    assert c.plant.position[2] == pytest.approx(ALTITUDE, abs=0.15)
    run(c, 1.5 * STEP_PERIOD)  # into the second step
    x, y, dz, psi = STEPS[1]
    assert (c.flight.hold.x, c.flight.hold.y, c.flight.hold.psi) == (x, y, psi)
    assert c.flight.hold.z == pytest.approx(ALTITUDE + dz)
    run(c, 10.0)  # the landing (AUTO.LAND) and the disarm on touchdown
    assert not c.armed and c.flights_completed == 1 and c.plant.on_ground
    assert "Own flight: armed in POSCTL, taking off" in texts(c)


def test_without_an_own_flight_the_armed_vehicle_idles_on_the_ground(vehicle):
    c = make(vehicle)
    assert c.request_mode(MainMode.POSCTL) is Result.ACCEPTED
    assert c.arm() is Result.ACCEPTED
    run(c, 1.0)
    assert c.plant.on_ground and c.motor_commands() == (c.config.idle_command,) * 4


def test_an_own_flight_that_ends_before_its_climb_is_refused():
    from companion.core.errors import ConfigError
    from sitl.px4.own_flight import OwnFlightPlan

    with pytest.raises(ConfigError, match="own_flight"):
        AutopilotConfig(own_flight=OwnFlightPlan("hover", fly_for=1.0)).validate()


def test_sitl_serve_refuses_an_own_flight_shorter_than_its_climb(capsys):
    from sitl.cli import main as sitl_main

    assert sitl_main(["serve", "--autopilot-flies", "hover", "--autopilot-flies-for", "1"]) == 2
    assert "--autopilot-flies-for: own flight must last more than" in capsys.readouterr().err


def test_an_injected_motor_failure_takes_the_rotors_thrust_after_the_armed_time(vehicle):
    c = airborne(vehicle, motor_failure=(0.5, (0, 2)))
    k0 = list(c.plant.params.k)
    run(c, 0.4)
    assert list(c.plant.params.k) == k0
    assert not [t for t in texts(c) if "motor failure" in t]
    run(c, 0.2)
    k = list(c.plant.params.k)
    assert k[0] < 1e-2 * k0[0] and k[2] < 1e-2 * k0[2] and (k[1], k[3]) == (k0[1], k0[3])
    assert "motor failure injected: rotors [0, 2] off" in texts(c)
    run(c, 1.0)
    assert list(c.plant.params.k) == k and not [t for t in texts(c) if "motor failure" in t]


def test_inject_failure_takes_and_gives_back_a_motors_thrust_as_px4s_failure_command(vehicle):
    from sitl.px4.commander import FAILURE_TYPE_OFF, FAILURE_TYPE_OK, FAILURE_UNIT_SYSTEM_MOTOR

    motor, off, ok = FAILURE_UNIT_SYSTEM_MOTOR, FAILURE_TYPE_OFF, FAILURE_TYPE_OK
    c = airborne(vehicle)
    k0 = list(c.plant.params.k)
    assert c.inject_failure(motor, off, 2) is Result.DENIED  # SYS_FAILURE_EN 0
    assert list(c.plant.params.k) == k0
    c = airborne(vehicle, failure_injection=True)
    assert c.inject_failure(motor, off, 2) is Result.ACCEPTED  # the second motor: rotor 1
    k = list(c.plant.params.k)
    assert k[1] < 1e-2 * k0[1] and [k[0], *k[2:]] == [k0[0], *k0[2:]]
    assert "motor failure injected: rotors [1] off" in texts(c)
    assert c.inject_failure(motor, ok, 0) is Result.ACCEPTED  # every motor back
    assert list(c.plant.params.k) == k0
    assert "motor failure cleared: rotors [0, 1, 2, 3] ok" in texts(c)
    assert c.inject_failure(motor, off, 5) is Result.DENIED  # a quad has no fifth motor
    for bad in (math.nan, math.inf, -0.4, 1.5, -1.0):  # none of them "every motor"
        assert c.inject_failure(motor, off, bad) is Result.DENIED
    assert c.inject_failure(0, off, 1) is Result.UNSUPPORTED  # a gyro
    assert c.inject_failure(motor, 2, 1) is Result.UNSUPPORTED  # stuck
    assert list(c.plant.params.k) == k0
