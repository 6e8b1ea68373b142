"""The flight core's modes and failsafes (pure, and closed loop on the plant)."""

import math

import numpy as np
import pytest

from companion.core.flight import FlightCore, Mode
from companion.core.measurements import AttitudeSample, PositionSample
from sitl.plant.vehicle import load_vehicle
from sitl.simulate import Action, Scenario, fly


def level(t: float) -> AttitudeSample:
    return AttitudeSample(t, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)


def fed_core(t: float = 0.0) -> FlightCore:
    core = FlightCore()
    core.on_attitude(level(t))
    core.on_position(PositionSample(t, 0.0, 0.0, 0.0))
    return core


def test_takeoff_needs_fresh_sensors():
    core = FlightCore()
    assert not core.takeoff(0.0)
    assert core.mode is Mode.IDLE and core.events[-1].kind == "refused"
    core = fed_core()
    assert core.takeoff(0.01)
    assert core.mode is Mode.TAKEOFF


def test_idle_commands_are_zero_and_streamed():
    core = fed_core()
    out = core.step(0.02)
    assert out.stream and out.c == (0.0,) * 4 and out.mode is Mode.IDLE


def test_stale_attitude_stops_the_stream():
    core = fed_core()
    core.takeoff(0.0)
    assert core.step(0.02).stream
    out = core.step(1.0)  # no attitude for 1 s > attitude_timeout
    assert not out.stream
    assert any(e.kind == "failsafe" and "attitude stale" in e.detail for e in core.events)
    core.on_attitude(level(1.01))
    core.on_position(PositionSample(1.01, 0.0, 0.0, 0.0))
    assert core.step(1.02).stream


def test_bad_attitude_samples_are_counted_and_dropped():
    core = fed_core(1.0)
    assert not core.on_attitude(AttitudeSample(1.1, math.nan, 0, 0, 0, 0, 0))
    assert not core.on_attitude(AttitudeSample(0.5, 0, 0, 0, 0, 0, 0))  # out of order
    assert not core.on_attitude(AttitudeSample(1.2, 0, 0, 0, 500.0, 0, 0))  # absurd rate
    assert core.rejected_attitude == 3
    assert core.attitude.t == 1.0
    assert not core.on_position(PositionSample(1.1, math.inf, 0.0, 0.0))
    assert core.positions.rejected == 1


def test_set_target_refuses_out_of_range():
    core = fed_core()
    assert not core.set_target(0.0, 0.0, 0.0, 50.0)
    assert not core.set_target(0.0, math.nan, 0.0, 1.0)
    assert core.set_target(0.0, 0.5, -0.5, 1.0) and core.target == [0.5, -0.5, 1.0]


def drifting_core(x0: float, y0: float, velocity: tuple[float, float, float]):
    """A core taking off at (x0, y0) on the ground, then fed a vehicle moving at
    ``velocity`` (m/s) each cycle; yields (t, output) per cycle."""
    core = FlightCore()
    core.on_attitude(level(0.0))
    core.on_position(PositionSample(0.0, x0, y0, 0.0))
    assert core.takeoff(0.0)

    def cycles(n: int):
        for k in range(1, n + 1):
            t = 0.02 * k
            core.on_attitude(level(t))
            x, y, z = (p + v * t for p, v in zip((x0, y0, 0.0), velocity, strict=True))
            core.on_position(PositionSample(t, x, y, z))
            yield t, core.step(t)

    return core, cycles


def test_past_the_fence_the_core_lands_where_the_vehicle_is():
    core, cycles = drifting_core(3.8, 0.0, (0.5, -0.1, 0.5))
    t, out = next((t, out) for t, out in cycles(40) if out.mode is not Mode.TAKEOFF)
    assert out.mode is Mode.LAND and 0.4 <= t <= 0.46  # x passes 4 m (3 + 1) at t = 0.4 s
    assert core.target == [out.position[0], out.position[1], 0.0]
    fence = [e.detail for e in core.events if e.kind == "failsafe"]
    assert len(fence) == 1 and fence[0].startswith("outside the fence (x = 4.0")
    assert fence[0].endswith("outside arena_x [-3, 3] m by more than 1 m): landing where it is")


def test_the_fence_has_a_ceiling_and_a_take_off_outside_it_is_refused():
    core, cycles = drifting_core(0.0, 0.0, (0.0, 0.0, 5.0))
    for _t, out in cycles(40):
        if out.mode is not Mode.TAKEOFF:
            break
    assert out.mode is Mode.LAND and out.position[2] > 3.0
    assert "above max_altitude 2 m + 1 m" in core.events[-1].detail
    core = FlightCore()
    core.on_attitude(level(0.0))
    core.on_position(PositionSample(0.0, 0.0, -4.2, 0.0))
    assert not core.takeoff(0.01) and core.mode is Mode.IDLE
    assert core.events[-1].detail.startswith("takeoff refused: outside the fence (y = -4.20 m")


def test_tilted_past_60_deg_for_the_tumble_time_in_flight_the_motors_stop():
    from dataclasses import replace

    from companion.core.config import FlightConfig

    cfg = FlightConfig()
    core = FlightCore(replace(cfg, spinup=replace(cfg.spinup, enabled=False)))  # past lift-off
    core.on_attitude(level(0.0))
    core.on_position(PositionSample(0.0, 0.0, 0.0, 0.0))
    assert core.takeoff(0.0)
    for k in range(1, 30):
        t = 0.02 * k
        core.on_attitude(AttitudeSample(t, 1.2 if k >= 10 else 0.0, 0.3, 0.0, 0.0, 0.0, 0.0))
        core.on_position(PositionSample(t, 0.0, 0.0, 0.5))
        out = core.step(t)
        if core.crash is not None:
            break
    assert out.mode is Mode.IDLE and out.c == (0.0,) * 4
    assert t == pytest.approx(0.2 + 0.3)  # tilted from 0.2 s, for failsafe.tumble_time
    assert core.crash == (
        "tumbled: tilted 70 deg, past failsafe.tumble_tilt 60 deg, for 0.30 s of the last 2 s"
    )
    assert [e.detail for e in core.events if e.kind == "failsafe"][-1] == (
        f"{core.crash}: motors stopped"
    )
    core.on_attitude(level(0.7))
    core.on_position(PositionSample(0.7, 0.0, 0.0, 0.0))
    assert core.takeoff(0.7) and core.crash is None  # a new flight starts clean


def held_then_down(cfg=None, bounce_at: float | None = None, attitude_gaps: bool = False):
    """A core brought to hold at 0.8 m (a vehicle that follows the z reference), then fed one
    that comes down at 1 m/s from t = 6 s and sits level on the ground from 6.8 s (and, at
    ``bounce_at``, hops 15 cm for 0.1 s; with ``attitude_gaps``, no attitude for 0.3 s of every
    0.6 s from 7 s); returns the core and its (t, output) per cycle."""
    from dataclasses import replace

    from companion.core.config import FlightConfig

    cfg = cfg or FlightConfig()
    core = FlightCore(replace(cfg, spinup=replace(cfg.spinup, enabled=False)))
    core.on_attitude(level(0.0))
    core.on_position(PositionSample(0.0, 0.0, 0.0, 0.0))
    assert core.takeoff(0.0)
    outs, z = [], 0.0
    for k in range(1, 600):
        t = 0.02 * k
        if t >= 6.0:
            z = max(0.0, 0.8 - (t - 6.0))
        if bounce_at is not None and bounce_at <= t < bounce_at + 0.1:
            z = 0.15
        if not (attitude_gaps and t >= 7.0 and (t - 7.0) % 0.6 < 0.3):
            core.on_attitude(level(t))
        core.on_position(PositionSample(t, 0.0, 0.0, z))
        out = core.step(t)
        outs.append((t, out))
        z = out.beta_d[0] if t < 6.0 else z
    return core, outs


def test_down_in_hold_on_the_ground_for_the_contact_time_the_motors_stop():
    core, outs = held_then_down()
    assert all(out.mode is Mode.HOLD for t, out in outs if 5.0 < t < 7.6)
    (t_stop,) = [e.t for e in core.events if e.kind == "failsafe"]
    # below GROUND_CONTACT_RISE (10 cm), far below the reference, from 6.7 s (still falling:
    # speed is not asked), for ground_contact_time
    assert 7.65 < t_stop < 7.8
    assert all(out.mode is Mode.IDLE and out.c == (0.0,) * 4 for t, out in outs if t >= t_stop)
    assert all(out.stream for t, out in outs)  # zeros streamed: the sequence disarms
    assert core.crash == "down in hold: at the ground (z 0.00 m, the reference 0.80 m) for 1.00 s"
    assert core.events[-1].detail == "hold -> idle: down in hold: motors stopped"
    core.on_attitude(level(12.0))
    core.on_position(PositionSample(12.0, 0.0, 0.0, 0.0))
    assert core.takeoff(12.0) and core.crash is None  # a new flight starts clean


def test_a_hop_restarts_the_ground_contact_timer_and_the_failsafe_can_be_switched_off():
    from dataclasses import replace

    from companion.core.config import FlightConfig

    _, plain = held_then_down()
    core, outs = held_then_down(bounce_at=7.5)
    t_plain = next(t for t, out in plain if out.mode is Mode.IDLE)
    t_hop = next(t for t, out in outs if out.mode is Mode.IDLE)
    assert t_hop - t_plain > 0.5  # counted again from the hop's landing at 7.6 s
    cfg = FlightConfig()
    core, outs = held_then_down(replace(cfg, failsafe=replace(cfg.failsafe, ground_contact=False)))
    assert core.crash is None and outs[-1][1].mode is Mode.HOLD


def test_attitude_outages_do_not_restart_the_ground_contact_time():
    _, plain = held_then_down()
    core, outs = held_then_down(attitude_gaps=True)  # the stream stops 0.3 s of every 0.6 s
    t_plain = next(t for t, out in plain if out.mode is Mode.IDLE)
    t_gaps = next(t for t, out in outs if out.mode is Mode.IDLE)
    assert core.crash is not None and t_gaps - t_plain < 0.35  # at most the outage it fell in


def test_an_unadapted_model_holding_low_at_the_ground_has_landed_not_crashed():
    """The paper vehicle's crude model holds 21 cm below its reference; sent to 0.23 m it
    comes down to about 2 cm, the offset the hold flew with: not a fall, but no hover either
    (the lateral law does not act below airborne_altitude: it drifted 4 m to the fence)."""
    res = flight([Action(0.5, "takeoff"), Action(10.0, "setpoint", (0.0, 0.0, 0.23))], 20.0)
    (low,) = [e for e in res.events if e["event"] == "failsafe"]
    assert low["detail"].startswith("holding below airborne_altitude (z 0.0")
    assert low["detail"].endswith("the lateral law does not act there: landed")
    assert res.core.crash is None and res.records[-1]["mode"] == "landed"
    after = [r for r in res.records if r["t"] > low["t"]]
    assert all(r["c"] == [0.0] * 4 for r in after)
    assert max(abs(r["position"][1]) for r in res.records) < 1.0


def test_a_vehicle_that_falls_in_its_take_off_climb_is_down_in_take_off():
    def two_lost(p):
        p.set_rotor_thrust_scale(0, 0.01)
        p.set_rotor_thrust_scale(2, 0.01)

    from dataclasses import replace

    from companion.core.config import FlightConfig

    vehicle = load_vehicle("paper")
    cfg = FlightConfig(estimate=vehicle.estimate)
    cfg = replace(cfg, mission=replace(cfg.mission, takeoff_altitude=1.5))
    acts = (Action(0.5, "takeoff"), Action(2.5, "plant", two_lost))  # lift-off check passed
    res = fly(vehicle, Scenario(10.0, acts), config=cfg, seed=3)
    (down,) = [e for e in res.events if e["detail"].startswith("down in takeoff")]
    ground = next(r["t"] for r in res.records if r["t"] > 2.5 and r["position"][2] < 0.03)
    assert down["t"] - ground < 1.5  # ground_contact_time after it is still, not after the climb
    assert all(r["c"] == [0.0] * 4 for r in res.records if r["t"] > down["t"])


def test_a_landing_whose_mocap_reads_above_the_touchdown_height_still_ends():
    """A mocap that reads 8 mm on the ground (touchdown wants 1.5 cm or less, still): below
    airborne_altitude and still for ground_contact_time, the landing is over all the same."""
    core, cycles = drifting_core(0.0, 0.0, (0.0, 0.0, 0.0))
    core.mode, core.target = Mode.LAND, [0.0, 0.0, 0.0]
    t = 0.0
    for k in range(1, 200):
        t = 0.02 * k
        core.on_attitude(level(t))
        core.on_position(PositionSample(t, 0.0, 0.0, 0.02))
        if core.step(t).mode is Mode.LANDED:
            break
    assert core.mode is Mode.LANDED and 1.0 <= t <= 1.2
    assert core.events[-1].detail.startswith("land -> landed: touchdown (z 0.020 m, below "
                                             "airborne_altitude and still for 1.")  # fmt: skip


def test_a_fall_in_the_landing_is_a_crash_not_a_touchdown():
    def two_lost(p):
        p.set_rotor_thrust_scale(0, 1e-3)
        p.set_rotor_thrust_scale(1, 1e-3)

    base = [Action(0.5, "takeoff"), Action(3.0, "adaptation", True), Action(12.0, "land")]
    res = flight(base, 25.0)
    assert res.core.crash is None and res.records[-1]["mode"] == "landed"  # a landing
    res = flight([*base, Action(12.2, "plant", two_lost)], 25.0)
    assert res.records[-1]["mode"] == "landed" and res.records[-1]["c"] == [0.0] * 4
    assert res.core.crash.startswith("fell in land: down at ")
    assert res.core.crash.endswith(" m/s, the landing descends at 0.3 m/s")


def fed_hold(core: FlightCore, until: float) -> float:
    """Take ``core`` off and feed a vehicle that follows its z reference to ``until`` s."""
    core.on_attitude(level(0.0))
    core.on_position(PositionSample(0.0, 0.0, 0.0, 0.0))
    assert core.takeoff(0.0)
    z, t = 0.0, 0.0
    for k in range(1, round(until / 0.02)):
        t = 0.02 * k
        core.on_attitude(level(t))
        core.on_position(PositionSample(t, 0.0, 0.0, z))
        z = core.step(t).beta_d[0]
    assert core.mode is Mode.HOLD
    return t


def test_a_fall_in_the_landing_stays_a_crash_when_the_autopilot_reports_the_touchdown():
    from dataclasses import replace

    from companion.core.config import FlightConfig

    cfg = FlightConfig()
    core = FlightCore(replace(cfg, spinup=replace(cfg.spinup, enabled=False)))
    t0 = fed_hold(core, 6.0)
    core.land(t0)
    for k in range(1, 20):  # falls at 2 m/s from 0.8 m
        t = t0 + 0.02 * k
        core.on_attitude(level(t))
        core.on_position(PositionSample(t, 0.0, 0.0, max(0.0, 0.8 - 2.0 * (t - t0))))
        core.step(t)
    assert core.autopilot_landed(t, "the autopilot detected the landing and disarmed")
    assert core.mode is Mode.LANDED and core.crash.startswith("fell in land: down at ")


def test_a_fall_already_under_way_when_the_landing_begins_is_a_fall():
    """A battery landing that begins while the vehicle falls (4 m/s down and accelerating):
    the landing's own speed is at most the mission's max_speed, not the fall's."""
    from dataclasses import replace

    from companion.core.config import FlightConfig

    cfg = FlightConfig()
    core = FlightCore(replace(cfg, spinup=replace(cfg.spinup, enabled=False)))
    t0 = fed_hold(core, 6.0)
    for k in range(1, 60):  # from 0.8 m: 2.5 m/s down at first, then free fall
        t, tau = t0 + 0.02 * k, 0.02 * k
        if k == 8:
            core.land(t)  # the fall is under way: about 4 m/s down, 28 cm up
        core.on_attitude(level(t))
        core.on_position(PositionSample(t, 0.0, 0.0, max(0.0, 0.8 - 2.5 * tau - 4.9 * tau**2)))
        core.step(t)
    assert core.mode is Mode.LANDED and core.crash is not None
    assert core.crash.startswith("fell in land: down at ")


def test_a_slow_sink_to_the_floor_in_hold_is_a_fall_not_the_holds_offset():
    from dataclasses import replace

    from companion.core.config import FlightConfig

    cfg = FlightConfig()
    core = FlightCore(replace(cfg, spinup=replace(cfg.spinup, enabled=False)))
    t0 = fed_hold(core, 6.0)
    t = t0
    for k in range(1, 3000):  # sinks at 2 cm/s (a weakening motor), then sits
        t = t0 + 0.02 * k
        core.on_attitude(level(t))
        core.on_position(PositionSample(t, 0.0, 0.0, max(0.0, 0.8 - 0.02 * (t - t0))))
        if core.step(t).mode is not Mode.HOLD:
            break
    assert core.mode is Mode.IDLE and core.crash.startswith("down in hold: at the ground")


def test_a_vehicle_that_hops_over_the_floor_after_a_lost_motor_is_stopped():
    """One motor of the paper vehicle lost in hold: it hops up to 40 cm, flipping past 60 deg
    for less than the tumble time each time (the tumble time is added up over 2 s); another
    motor: it bounces a few cm over the floor, never still (ground contact asks no stillness
    of a vehicle far below its reference)."""
    from dataclasses import replace

    from companion.core.config import FlightConfig

    vehicle = load_vehicle("paper")
    cfg = FlightConfig(estimate=vehicle.estimate)
    cfg = replace(cfg, failsafe=replace(cfg.failsafe, fence=False))
    for rotor, kind in ((0, "tumbled"), (1, "down in hold")):
        lost = Action(9.0, "plant", lambda p, r=rotor: p.set_rotor_thrust_scale(r, 1e-3))
        res = fly(vehicle, Scenario(16.0, (Action(0.5, "takeoff"), lost)), config=cfg, seed=1)
        (stop,) = [e for e in res.events if e["detail"].endswith(": motors stopped")
                   and e["event"] == "failsafe"]  # fmt: skip
        assert stop["detail"].startswith(kind) and stop["t"] < 11.5, stop
        assert res.records[-1]["mode"] == "idle" and math.hypot(*res.plant.position[:2]) < 1.5


def test_two_lost_motors_that_leave_the_vehicle_level_on_the_ground_stop_the_rest():
    def two_lost(p):
        p.set_rotor_thrust_scale(0, 0.01)
        p.set_rotor_thrust_scale(2, 0.01)

    base = [Action(0.5, "takeoff"), Action(3.0, "adaptation", True)]
    res = flight([*base, Action(10.0, "plant", two_lost)], 16.0)
    (down,) = [e for e in res.events if e["detail"].startswith("down in hold")]
    assert 10.5 < down["t"] < 12.5  # the fall (0.8 m) and ground_contact_time
    after = [r for r in res.records if r["t"] > down["t"]]
    assert after and all(r["c"] == [0.0] * 4 and r["mode"] == "idle" for r in after)
    assert res.plant.position[2] == 0.0


def test_the_tumble_timer_starts_again_after_an_attitude_outage():
    from dataclasses import replace

    from companion.core.config import FlightConfig

    cfg = FlightConfig()
    core = FlightCore(replace(cfg, spinup=replace(cfg.spinup, enabled=False)))
    core.on_attitude(level(0.0))
    core.on_position(PositionSample(0.0, 0.0, 0.0, 0.0))
    assert core.takeoff(0.0)
    core.on_attitude(AttitudeSample(0.12, 1.2, 0.0, 0.0, 0.0, 0.0, 0.0))  # one 69 deg sample
    core.on_position(PositionSample(0.12, 0.0, 0.0, 0.3))
    core.step(0.12)
    for k in range(7, 41):  # no attitude for 0.7 s (stale after 0.2 s)
        core.on_position(PositionSample(0.02 * k, 0.0, 0.0, 0.3))
        core.step(0.02 * k)
    core.on_attitude(AttitudeSample(0.82, 1.1, 0.0, 0.0, 0.0, 0.0, 0.0))  # 63 deg, once
    core.on_position(PositionSample(0.82, 0.0, 0.0, 0.3))
    core.step(0.82)
    assert core.crash is None  # two samples 0.7 s apart are no 0.3 s of tumbling


def test_a_lost_motor_tumbles_the_quad_and_stops_the_rest_a_recovered_flip_does_not():
    lost = Action(12.0, "plant", lambda p: p.set_rotor_thrust_scale(0, 0.01))
    flip = Action(12.0, "plant", lambda p: p.set_state(euler=(2.6, 0.0, 0.0)))
    base = [Action(0.5, "takeoff"), Action(3.0, "adaptation", True),
            Action(6.0, "setpoint", (0.0, 0.0, 1.8))]  # fmt: skip
    res = flight([*base, lost], 16.0)
    (tumble,) = [e for e in res.events if e["detail"].startswith("tumbled")]
    assert 12.3 < tumble["t"] < 12.9
    after = [r for r in res.records if r["t"] > tumble["t"]]
    assert all(r["c"] == [0.0] * 4 and r["mode"] == "idle" for r in after)
    res = flight([*base, flip], 16.0)  # upside down, righted within 0.3 s
    assert not [e for e in res.events if e["detail"].startswith("tumbled")]
    assert not res.crashed and res.records[-1]["mode"] == "hold"


def test_the_autopilots_critical_battery_lands_from_hold_and_refuses_a_take_off():
    from companion.core.measurements import (
        BATTERY_CRITICAL,
        BATTERY_LOW,
        BATTERY_OK,
        BatterySample,
    )

    core, cycles = drifting_core(0.0, 0.0, (0.0, 0.0, 0.0))
    core.on_battery(BatterySample(0.0, BATTERY_OK, 0.5, 15.2))
    core.on_battery(BatterySample(0.01, BATTERY_LOW, 0.12, 14.6))
    assert [e.detail for e in core.events if e.kind == "battery"] == [
        "the autopilot says the battery is low (12 %, 14.60 V)"]  # fmt: skip
    _, out = next(cycles(1))
    assert out.mode is Mode.TAKEOFF  # low: flies on
    core.on_battery(BatterySample(0.03, BATTERY_CRITICAL, 0.06, math.nan))
    _, out = next(cycles(1))
    assert out.mode is Mode.LAND and core.target[2] == 0.0
    assert core.events[-2].detail == "the battery is critical (6 %): landing"
    core.on_battery(BatterySample(1.03, BATTERY_LOW, 0.08, math.nan))  # flapping: said once
    core.on_battery(BatterySample(2.03, BATTERY_CRITICAL, 0.06, math.nan))
    assert len([e for e in core.events if e.kind == "battery"]) == 2
    fresh = FlightCore()
    fresh.on_attitude(level(0.0))
    fresh.on_position(PositionSample(0.0, 0.0, 0.0, 0.0))
    fresh.on_battery(BatterySample(0.0, BATTERY_CRITICAL, math.nan, math.nan))
    assert not fresh.takeoff(0.01)
    assert fresh.events[-1].detail == "takeoff refused: the battery is critical (no figures)"


def test_a_vehicle_knocked_out_of_the_arena_lands_outside_it_and_not_back_over_it():
    """A 3.5 m/s kick near the arena's edge carries the vehicle past the fence: it lands
    close to where it crossed it."""
    kick = Action(16.0, "plant", lambda p: p.set_state(velocity=(3.5, 0.0, 0.0)))
    res = flight([Action(0.5, "takeoff"), Action(3.0, "adaptation", True),
                  Action(8.0, "setpoint", (2.8, 0.0, 1.0)), kick])  # fmt: skip
    fence = [e for e in res.events if e["event"] == "failsafe" and "fence" in e["detail"]]
    assert len(fence) == 1 and 16.0 < fence[0]["t"] < 17.0
    assert res.records[-1]["mode"] == "landed" and not res.crashed
    assert 3.8 < res.plant.position[0] < 4.5  # where it crossed 4 m, not back at 2.8 m


def flight(actions, duration=30.0, seed=3):
    return fly(load_vehicle("paper"), Scenario(duration, tuple(actions)), seed=seed)


def test_land_command_touches_down_and_stops_the_motors():
    res = flight(
        [Action(0.5, "takeoff"), Action(3.0, "adaptation", True), Action(12.0, "land")], 25.0
    )
    modes = [r["mode"] for r in res.records]
    assert "land" in modes and modes[-1] == "landed"
    assert res.records[-1]["c"] == [0.0] * 4
    assert not res.crashed and res.plant.max_touchdown_speed < 0.6
    assert res.plant.position[2] == 0.0


@pytest.mark.parametrize("adapted", [True, False])
def test_mocap_loss_gives_a_controlled_descent_and_landing(adapted):
    """With the learned model or with the crude nominal one (12 % thrust error), the same."""
    actions = [Action(0.5, "takeoff"), Action(15.0, "mocap", False)]
    if adapted:
        actions.append(Action(5.0, "adaptation", True))
    res = flight(actions, 30.0)
    modes = [r["mode"] for r in res.records]
    t_blind = next(r["t"] for r in res.records if r["mode"] == "blind_descent")
    assert 15.0 < t_blind < 15.0 + 0.5  # within the mocap timeout
    assert modes[-1] == "landed"
    assert not res.crashed
    assert res.plant.max_touchdown_speed < 0.6  # the profile descends at 0.4 m/s
    # attitude stayed level during the blind descent
    blind = [r for r in res.records if r["mode"] == "blind_descent"]
    tilt = np.array([r["true_euler"][:2] for r in blind])
    assert np.abs(tilt).max() < math.radians(5)
    # and adaptation was frozen while blind
    assert not any(r["adapting"] for r in blind)
    events = [e["detail"] for e in res.events]
    assert any("mocap stale" in d for d in events)


def test_disarm_stops_motors_at_once():
    core = fed_core()
    core.takeoff(0.0)
    core.step(0.02)
    core.stop_motors(0.03)
    out = core.step(0.04)
    assert core.mode is Mode.IDLE and out.c == (0.0,) * 4


def test_yaw_source_integrated_or_from_the_attitude_estimate():
    from companion.core.config import ControlConfig, FlightConfig

    for source, expected in (("integrated", 0.1 * 0.5), ("attitude", 1.0)):
        core = FlightCore(FlightConfig(control=ControlConfig(yaw_source=source)))
        # a heading of 1 rad reported by the autopilot while turning at 0.1 rad/s for 0.5 s
        for k in range(51):
            t = k * 0.01
            core.on_attitude(AttitudeSample(t, 0.0, 0.0, 1.0, 0.0, 0.0, 0.1))
        core.on_position(PositionSample(0.5, 0.0, 0.0, 0.0))
        out = core.step(0.5)
        assert out.beta[3] == pytest.approx(expected, abs=1e-6), source


def test_unadapted_landing_touches_down_while_the_reference_is_still_above_ground():
    """The nominal model flies 21 cm below its reference: touchdown is detected on the ground."""
    res = flight([Action(0.5, "takeoff"), Action(10.0, "land")], 20.0)
    landed = next(r for r in res.records if r["mode"] == "landed")
    assert landed["t"] < 14.5  # 0.8 m at 0.3 m/s from 10 s, minus the 21 cm deficit, + 0.5 s
    assert not res.crashed and res.plant.max_touchdown_speed < 0.6


def test_autopilot_detected_landing_ends_a_landing_only():
    core = fed_core()
    assert not core.autopilot_landed(0.0, "landing detected")  # idle: nothing to end
    core.takeoff(0.0)
    assert not core.autopilot_landed(0.1, "landing detected")  # taking off: not a landing
    core.land(0.2)
    assert core.autopilot_landed(0.3, "landing detected") and core.mode is Mode.LANDED


def test_adaptation_runs_from_the_start_of_the_take_off_when_enabled():
    """On the ground the attitude errors are zero, so only the thrust row learns; a badly
    mismatched vehicle tips while its CM is still within millimetres of the ground, so waiting
    for an altitude before adapting loses it (the campaign's take-off losses)."""
    core = fed_core()
    core.set_adaptation(0.0, True)
    core.takeoff(0.0)
    out = core.step(0.02)  # still on the ground (z = 0), taking off
    assert out.mode is Mode.TAKEOFF and out.adapting
    off = fed_core()
    off.takeoff(0.0)
    assert not off.step(0.02).adapting  # disabled stays disabled (the paper switches it at 23 s)


def test_a_badly_mismatched_quad_survives_its_take_off_when_adapting():
    """random4-15 of the campaign (per-rotor k +-30 %): the nominal law tips it over at lift-off;
    adapting from the start of the take-off flies it."""
    from lab.scenarios import scenario_by_name

    spec = scenario_by_name("random_hover_4", random_count=15)
    vspec, noise = spec.flights[14]
    vehicle = vspec.build()
    cfg = spec.flight_config(vehicle)
    scenario = Scenario(10.0, (Action(0.5, "takeoff"), Action(0.5, "adaptation", True)))
    adaptive = fly(vehicle, scenario, config=cfg, seed=noise)
    nominal = fly(vehicle, Scenario(10.0, (Action(0.5, "takeoff"),)), config=cfg, seed=noise)
    assert nominal.crashed  # the vehicle really is that badly mismatched
    assert not adaptive.crashed
    end = adaptive.records[-1]
    assert end["mode"] == "hold" and abs(end["e"][0]) < 0.05
    assert max(abs(x) for x in end["true_position"][:2]) < 1.5


def _climb(core: FlightCore, z_of_t, until: float, t0: float = 0.0) -> list:
    """Step the core from t0 to ``until`` at 50 Hz with the vehicle at altitude z_of_t(t)."""
    events_before = len(core.events)
    t = t0
    while t < until - 1e-9:
        t = round(t + 0.02, 6)
        core.on_attitude(level(t))
        core.on_position(PositionSample(t, 0.0, 0.0, z_of_t(t)))
        core.step(t)
    return core.events[events_before:]


def test_reached_z_is_declared_from_the_estimate_not_the_reference():
    """The reference gets to 0.8 m in ~2 s whatever the vehicle does; a vehicle that is still on
    its way (here at 0.3 m, climbing slowly) is not declared there."""
    core = fed_core()
    assert core.takeoff(0.0)
    _climb(core, lambda t: min(0.3, 0.2 * t), 3.5)  # the reference is at 0.8 m by now
    assert core.mode is Mode.TAKEOFF, core.events
    events = _climb(core, lambda t: 0.3 + 0.12 * (t - 3.5), 6.5, 3.5)  # still climbing
    assert core.mode is Mode.TAKEOFF
    events = _climb(core, lambda t: min(0.8, 0.66 + 0.2 * (t - 6.5)), 8.0, 6.5)
    (hold,) = [e for e in events if e.kind == "mode" and "hold" in e.detail]
    assert "reached z = 0.80 m" in hold.detail and core.mode is Mode.HOLD
    assert hold.t >= 6.9  # the vehicle came within 5 cm of 0.8 m at 6.95 s


def test_a_vehicle_settled_short_of_the_target_holds_and_says_where():
    core = fed_core()
    assert core.takeoff(0.0)
    events = _climb(core, lambda t: min(0.59, 0.5 * t), 8.0)
    (hold,) = [e for e in events if e.kind == "mode" and "hold" in e.detail]
    assert "holding at z = 0.59 m, 0.21 m below the 0.80 m target" in hold.detail
    assert "reached" not in hold.detail and core.mode is Mode.HOLD
