"""The offboard sequence (companion.core.sequence) without sockets or clocks: each transition,
its timeouts and its refusals, driven by plain autopilot states and explicit times."""

from __future__ import annotations

from dataclasses import dataclass, replace

import pytest

from companion.core.commands import Command
from companion.core.flight import FlightCore, Mode
from companion.core.measurements import AttitudeSample, PositionSample
from companion.core.sequence import (
    DISARM_WAIT,
    OFFBOARD_WARMUP,
    READY_TIMEOUT,
    RETRY,
    Arm,
    Exit,
    Log,
    Phase,
    Sequence,
    SequenceConfig,
    SetOffboard,
)
from companion.core.vehicle_check import GeometryVerdict

AUTO = SequenceConfig(auto_arm=True, auto_takeoff=True)


@dataclass
class AP:
    """An autopilot as its HEARTBEATs report it."""

    connected: bool = True
    armed: bool = False
    offboard: bool = False
    last_heartbeat_t: float = 0.0

    def describe(self) -> str:
        return f"armed {self.armed}, offboard {self.offboard}"


def fresh(core: FlightCore, t: float, z: float = 0.0) -> None:
    """Attitude and mocap samples valid at ``t`` (the vehicle level, at height ``z``)."""
    core.on_attitude(AttitudeSample(t, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0))
    core.on_position(PositionSample(t, 0.0, 0.0, z))


def kinds(actions) -> list[type]:
    return [type(a) for a in actions if not isinstance(a, Phase)]


def events(core: FlightCore, kind: str) -> list[str]:
    return [e.detail for e in core.events if e.kind == kind]


def flying(cfg: SequenceConfig = AUTO, t: float = 2.0) -> tuple[Sequence, FlightCore, AP]:
    """A sequence that took off at ``t`` (armed in OFFBOARD, sensors fresh)."""
    seq, core, ap = Sequence(cfg), FlightCore(), AP(armed=True, offboard=True)
    seq.link_up(reconnect=False)
    fresh(core, t)
    seq.step(t, 100.0, ap, core)
    assert core.mode is Mode.TAKEOFF and seq.state.takeoff_t == t
    return seq, core, ap


def test_nothing_happens_before_the_link_is_up():
    seq, core = Sequence(AUTO), FlightCore()
    assert seq.step(5.0, 5.0, AP(connected=False), core) == []
    assert seq.state.phase == "waiting for the autopilot" and seq.state.stream_since is None


def test_offboard_is_requested_after_the_warm_up_and_retried():
    seq, core, ap = Sequence(SequenceConfig()), FlightCore(), AP()
    assert seq.link_up(reconnect=False) == [Phase("link up: streaming idle setpoints")]
    assert SetOffboard() not in seq.step(0.0, 0.0, ap, core)  # the stream starts now
    assert SetOffboard() not in seq.step(OFFBOARD_WARMUP - 0.01, 0.0, ap, core)
    t = OFFBOARD_WARMUP
    assert seq.step(t, 0.0, ap, core) == [Phase("requesting OFFBOARD"), SetOffboard()]
    assert seq.step(t + RETRY / 2, 0.0, ap, core) == []
    assert seq.step(t + RETRY, 0.0, ap, core) == [SetOffboard()]


def test_without_auto_offboard_the_pilot_switches():
    seq, core, ap = Sequence(SequenceConfig(auto_offboard=False)), FlightCore(), AP()
    seq.link_up(reconnect=False)
    out = seq.step(0.0, 0.0, ap, core) + seq.step(30.0, 0.0, ap, core)
    assert out == [Phase("streaming idle: waiting for the pilot to select OFFBOARD")]


def test_arming_waits_for_the_pilot_or_auto_arm_and_is_retried():
    core, ap = FlightCore(), AP(offboard=True)
    manual = Sequence(SequenceConfig())
    assert manual.step(0.0, 0.0, ap, core) == [Phase("OFFBOARD: waiting for the pilot to arm")]
    auto = Sequence(AUTO)
    assert auto.step(0.0, 0.0, ap, core) == [Phase("OFFBOARD: arming"), Arm(True)]
    assert auto.step(RETRY / 2, 0.0, ap, core) == []
    assert auto.step(RETRY, 0.0, ap, core) == [Arm(True)]


def test_auto_takeoff_needs_fresh_sensors_and_stays_pending_until_then():
    seq, core, ap = Sequence(AUTO), FlightCore(), AP(armed=True, offboard=True)
    core.on_position(PositionSample(1.0, 0.0, 0.0, 0.0))  # on the ground, no attitude yet
    seq.step(1.0, 0.0, ap, core)  # refused by the core
    assert core.mode is Mode.IDLE and seq.state.takeoff_pending and not seq.state.flown
    for k in range(1, 51):
        core.on_position(PositionSample(1.0 + 0.02 * k, 0.0, 0.0, 0.0))
    seq.step(2.0, 0.0, ap, core)
    assert core.mode is Mode.IDLE and seq.state.takeoff_pending  # still no attitude
    core.on_attitude(AttitudeSample(2.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0))
    assert seq.step(2.0, 0.0, ap, core) == [Phase("flying")]
    assert core.mode is Mode.TAKEOFF and not seq.state.takeoff_pending and seq.state.flown


def test_without_auto_takeoff_an_armed_vehicle_waits_for_the_command():
    seq, core = Sequence(SequenceConfig(auto_arm=True)), FlightCore()
    fresh(core, 1.0)
    out = seq.step(1.0, 0.0, AP(armed=True, offboard=True), core)
    assert out == [Phase("armed in OFFBOARD: on the ground, take-off on command")]
    assert core.mode is Mode.IDLE


def test_adapt_after_and_land_after_count_from_the_takeoff():
    seq, core, ap = flying(replace(AUTO, adapt_after=3.0, land_after=5.0), t=2.0)
    seq.step(4.9, 0.0, ap, core)
    assert not core.adaptation_enabled
    seq.step(5.0, 0.0, ap, core)
    assert core.adaptation_enabled and core.mode is Mode.TAKEOFF
    assert seq.step(7.0, 0.0, ap, core) == [Phase("landing (sequence.land_after)")]
    assert core.mode is Mode.LAND
    assert seq.step(8.0, 0.0, ap, core) == []  # once


def test_a_touchdown_disarms_then_exits_when_landed():
    seq, core, ap = flying(replace(AUTO, exit_when_landed=True))
    core.land(3.0)
    ap.armed, ap.last_heartbeat_t = False, 4.0  # PX4 disarmed on touchdown
    seq.step(4.0, 50.0, ap, core)
    assert core.mode is Mode.LANDED
    ap.armed = True  # not yet seen disarmed: the sequence sends the disarm
    out = seq.step(4.1, 50.0, ap, core)
    assert out == [Phase("landed: disarming"), Arm(False)] and seq.state.landed_wall == 50.0
    assert seq.exit_when_landed(50.0 + DISARM_WAIT - 0.1, ap) == []
    out = seq.exit_when_landed(50.0 + DISARM_WAIT + 0.1, ap)
    assert kinds(out) == [Log, Exit] and "not confirmed" in out[0].text
    ap.armed = False
    assert seq.exit_when_landed(50.1, ap)[-1] == Exit(0)


def test_exit_when_landed_is_off_by_default():
    seq, core, ap = flying()
    seq.state.landed_wall = 1.0
    assert seq.exit_when_landed(100.0, AP()) == []


def test_the_autopilot_leaving_offboard_stops_the_core():
    seq, core, ap = flying()
    ap.offboard, ap.last_heartbeat_t = False, 3.0
    out = seq.step(3.0, 0.0, ap, core)
    assert kinds(out) == [Log] and "left offboard control" in out[0].text
    assert out[-1] == Phase("autopilot in charge: on the ground, streaming idle")
    assert core.mode is Mode.IDLE and not seq.state.want_flight
    ap.offboard = True
    fresh(core, 4.0)
    seq.step(4.0, 0.0, ap, core)
    assert core.mode is Mode.IDLE  # never a take-off by itself


def test_the_autopilot_leaving_offboard_in_the_air_gets_no_idle_stream_to_switch_back_to():
    """A pilot (or a failsafe) takes the vehicle out of OFFBOARD in the air: from that cycle on
    no idle (motors stopped) command goes out, so the autopilot cannot switch back to OFFBOARD
    onto it; the stream resumes once the vehicle is on the ground and disarmed."""
    seq, core, ap = flying()
    for k in range(50):  # the position filter follows the climb
        fresh(core, 2.0 + 0.02 * k, z=0.6)
    ap.offboard, ap.last_heartbeat_t = False, 3.0  # POSCTL, armed, 0.6 m up
    out = seq.step(3.0, 0.0, ap, core)
    assert "left offboard control" in out[0].text and core.mode is Mode.IDLE
    assert seq.state.withhold == "z = 0.60 m"  # in the same cycle as the takeover
    assert (
        seq.state.phase == "the autopilot flies the vehicle (z = 0.60 m): setpoint stream withheld"
    )
    ap.offboard = True  # the pilot switches back: nothing of ours to apply
    fresh(core, 3.3, z=0.6)
    seq.step(3.3, 0.0, ap, core)
    assert seq.state.withhold is not None and core.mode is Mode.IDLE
    ap.armed, ap.offboard = False, False  # the autopilot landed and disarmed it
    for k in range(100):
        fresh(core, 4.0 + 0.02 * k, z=0.0)
    seq.step(6.0, 0.0, ap, core)
    assert seq.state.withhold is None and "stream resumed" in events(core, "failsafe")[-1]


def test_a_stale_heartbeat_from_before_the_takeoff_is_not_a_takeover():
    seq, core, ap = flying(t=2.0)
    ap.offboard, ap.last_heartbeat_t = False, 1.0  # reported before the take-off
    seq.step(2.1, 0.0, ap, core)
    assert core.mode is Mode.TAKEOFF


def test_the_autopilot_disarming_on_the_ground_is_not_rearmed():
    seq, core = Sequence(replace(AUTO, auto_takeoff=False)), FlightCore()
    fresh(core, 0.0)
    seq.step(0.0, 0.0, AP(armed=True, offboard=True), core)
    out = seq.step(1.0, 0.0, AP(armed=False, offboard=True), core)
    assert Arm(True) not in out and not seq.state.want_flight
    assert events(core, "autopilot") and seq.state.phase.startswith("disarmed by the autopilot")
    assert seq.step(2.0, 0.0, AP(offboard=True), core) == []


def test_the_idle_stream_is_withheld_while_the_autopilot_may_fly_in_offboard():
    seq, core, ap = Sequence(AUTO), FlightCore(), AP(armed=True, offboard=True)
    seq.step(0.0, 0.0, ap, core)
    assert seq.state.withhold == "no mocap position yet" and not seq.state.want_flight
    assert "the autopilot had the vehicle armed in the air" in seq.state.hold
    assert "setpoint stream withheld" in events(core, "failsafe")[0]
    fresh(core, 1.0, z=1.0)
    seq.step(1.0, 0.0, ap, core)
    assert seq.state.withhold is not None and core.mode is Mode.IDLE  # never a take-off
    for k in range(100):  # back on the ground (the position filter follows)
        fresh(core, 2.0 + 0.02 * k, z=0.0)
    seq.step(4.0, 0.0, ap, core)
    assert seq.state.withhold is None and "stream resumed" in events(core, "failsafe")[-1]


def test_no_offboard_request_while_the_autopilot_flies_the_vehicle():
    seq, core, ap = Sequence(AUTO), FlightCore(), AP(armed=True, offboard=False)
    fresh(core, 5.0, z=1.0)
    out = seq.step(0.0, 0.0, ap, core) + seq.step(5.0, 0.0, ap, core)
    assert SetOffboard() not in out
    assert seq.state.phase.startswith("the autopilot flies the vehicle")


def test_a_restart_hold_waits_for_a_takeoff_command_which_clears_it():
    seq, core, ap = Sequence(AUTO, hold="unclean exit"), FlightCore(), AP(armed=True, offboard=True)
    seq.link_up(reconnect=False)
    fresh(core, 5.0)
    assert kinds(seq.step(5.0, 0.0, ap, core)) == [] and core.mode is Mode.IDLE
    ok, message, out = seq.takeoff(5.0, 1.2, ap, core)
    assert ok and message == "taking off" and core.mode is Mode.TAKEOFF
    assert kinds(out) == [Log] and "hold cleared" in out[0].text and seq.state.hold is None
    assert events(core, "restart") == ["hold cleared by a takeoff command"]
    assert core.target[2] == 1.2


def test_a_takeoff_command_before_offboard_starts_the_sequence():
    seq, core, ap = Sequence(SequenceConfig(auto_offboard=False)), FlightCore(), AP()
    ok, message, _ = seq.takeoff(0.0, None, ap, core)
    assert ok and "switching to OFFBOARD" in message
    seq.step(0.0, 0.0, ap, core)
    assert seq.step(OFFBOARD_WARMUP, 0.0, ap, core)[-1] == SetOffboard()  # commanded
    assert seq.step(OFFBOARD_WARMUP + RETRY, 0.0, AP(offboard=True), core) == [
        Phase("OFFBOARD: arming"),
        Arm(True),
    ]


def test_takeoff_command_refusals():
    seq, core, ap = flying()
    ok, message, _ = seq.takeoff(3.0, None, ap, core)
    assert not ok and message.startswith("already flying")
    idle = FlightCore()
    ok, message, _ = Sequence(AUTO).takeoff(0.0, None, AP(connected=False), idle)
    assert not ok and message == "no autopilot link"
    fresh(idle, 1.0, z=1.0)  # not flown by the core, yet in the air
    ok, message, _ = Sequence(AUTO).takeoff(1.0, None, AP(armed=True), idle)
    assert not ok and "in the air" in message and idle.mode is Mode.IDLE


def test_disarm_in_the_air_needs_force_and_is_then_forced():
    seq, core, ap = flying()
    refusal, out = seq.disarm(3.0, Command("disarm", {}), core)
    assert refusal is not None and "airborne" in refusal and out == []
    refusal, out = seq.disarm(3.0, Command("disarm", {"force": True}), core)
    assert refusal is None and kinds(out) == [Log] and out[0].level == "critical"
    assert seq.state.disarm_force and not seq.state.want_flight
    core.stop_motors(3.0)  # what apply_command does next
    assert Arm(False, force=True) in seq.step(3.0, 0.0, ap, core)
    ap.armed = False
    seq.step(3.0 + RETRY, 0.0, ap, core)
    assert not seq.state.disarm_wanted and not seq.state.disarm_force


def test_a_stop_lands_then_exits_once_disarmed():
    seq, core, ap = flying()
    seq.request_stop()
    out = seq.stopping(3.0, 10.0, ap, core)
    assert kinds(out) == [Log] and core.mode is Mode.LAND
    assert events(core, "shutdown") == ["stop requested"]
    core.stop_motors(4.0, "touchdown")  # on the ground now, still armed
    assert seq.stopping(4.0, 11.0, ap, core) == [] and seq.state.disarm_wanted
    ap.armed = False
    assert seq.stopping(5.0, 12.0, ap, core) == [Exit(0)]


def test_a_stop_past_its_timeout_or_a_second_stop_cuts_the_motors():
    for second in (False, True):
        seq, core, ap = flying(replace(AUTO, shutdown_timeout=30.0))
        seq.request_stop()
        seq.stopping(3.0, 10.0, ap, core)
        if second:
            seq.request_stop()
        wall = 11.0 if second else 40.1
        out = seq.stopping(3.1, wall, ap, core)
        assert kinds(out) == [Log, Arm, Exit] and out[1] == Arm(False)
        assert core.mode is Mode.IDLE


def test_the_link_lost_and_back_holds_the_vehicle_on_the_ground():
    seq, core, ap = flying()
    assert seq.link_lost(3.0, core) == [Phase("autopilot link lost: waiting for it to return")]
    assert core.mode is Mode.IDLE and not seq.state.want_flight
    out = seq.link_up(reconnect=True)
    assert out == [Phase("reconnected: on the ground, streaming idle (take-off on command)")]
    assert seq.state.stream_since is None
    fresh(core, 4.0)
    seq.step(4.0, 0.0, ap, core)
    assert core.mode is Mode.IDLE


def test_a_failed_lift_off_check_disarms_and_waits_for_a_takeoff_command():
    cfg = replace(AUTO, exit_when_landed=True)
    seq, core, ap = flying(cfg)
    t = 2.0
    core.on_attitude(AttitudeSample(t + 0.02, 0.8, 0.0, 0.0, 0.0, 0.0, 0.0))  # rolled 46 deg
    core.on_position(PositionSample(t + 0.02, 0.0, 0.0, 0.0))
    out = core.step(t + 0.02)
    assert core.mode is Mode.IDLE and out.c == (0.0,) * 4 and core.liftoff_failure is not None
    actions = seq.step(t + 0.04, 100.0, ap, core)
    (critical,) = [a for a in actions if isinstance(a, Log)]
    assert critical.level == "critical" and "tipping toward motors" in critical.text
    assert Arm(False) in actions and not seq.state.want_flight
    assert "lift-off check failed" in seq.state.phase
    assert Arm(False) not in seq.step(t + 0.06, 100.0, ap, core)  # once, then on RETRY
    ap.armed = False
    fresh(core, t + 0.1)
    assert seq.step(t + 0.1, 100.5, ap, core) == []  # not armed again by itself
    assert seq.exit_when_landed(100.5, ap) == [
        Phase("landed and disarmed: exiting (sequence.exit_when_landed)"),
        Exit(1),
    ]


@pytest.mark.parametrize(
    ("crash", "z"), [("tumbled: tilted 95 deg ...", 1.2), ("down in hold: on the ground ...", 0.0)]
)
def test_a_crash_is_a_forced_disarm_with_the_idle_stream_kept_up(crash, z):
    cfg = replace(AUTO, exit_when_landed=True)
    seq, core, ap = flying(cfg)
    core.crash = crash  # what the core's tumble or ground-contact failsafe sets, then
    core.stop_motors(3.0, "motors stopped")
    fresh(core, 3.0, z=z)  # still in the air, or on the ground
    actions = seq.step(3.02, 100.0, ap, core)
    (critical,) = [a for a in actions if isinstance(a, Log)]
    assert critical == Log("critical", f"crashed, motors stopped: {crash}")
    assert Arm(False, force=True) in actions
    assert seq.state.withhold is None  # zeros streamed, not the autopilot's failsafe
    assert seq.state.phase == "crashed: motors stopped, disarming (take-off on command)"
    ap.armed = False
    fresh(core, 3.5)
    assert seq.step(3.5, 100.5, ap, core) == []  # acted on once; not armed again by itself
    assert seq.exit_when_landed(100.5, ap)[-1] == Exit(1)


def test_on_a_critical_battery_the_sequence_neither_switches_arms_nor_takes_off():
    from companion.core.measurements import BATTERY_CRITICAL, BatterySample

    seq, core, ap = Sequence(AUTO), FlightCore(), AP()
    seq.link_up(reconnect=False)
    core.on_battery(BatterySample(0.0, BATTERY_CRITICAL, 0.05, 13.9))
    fresh(core, 0.0)
    seq.step(0.0, 100.0, ap, core)  # the idle stream starts
    fresh(core, OFFBOARD_WARMUP + 0.1)
    out = seq.step(OFFBOARD_WARMUP + 0.1, 100.0, ap, core)  # past the warm-up
    assert SetOffboard() not in out and Arm(True) not in out
    assert seq.state.phase == ("not flying: the battery is critical (5 %, 13.90 V) (take-off "
                               "on command)")  # fmt: skip
    ok, reply, _ = seq.takeoff(OFFBOARD_WARMUP + 0.2, None, ap, core)
    assert not ok and reply == "take-off refused: the battery is critical (5 %, 13.90 V)"
    core.on_battery(BatterySample(5.0, 1, 0.09, 14.6))  # rested: PX4 says low again
    fresh(core, 5.0)
    out = seq.step(5.0, 100.0, ap, core)
    assert SetOffboard() not in out and Arm(True) not in out  # given up: on command only


def test_outside_the_fence_the_sequence_neither_switches_arms_nor_takes_off_by_itself():
    seq, core, ap = Sequence(AUTO), FlightCore(), AP()
    seq.link_up(reconnect=False)
    core.on_attitude(AttitudeSample(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0))
    core.on_position(PositionSample(0.0, 4.2, 0.0, 0.0))  # arena +-3 m, fence 1 m further
    seq.step(0.0, 100.0, ap, core)
    ok, reply, _ = seq.takeoff(0.1, None, ap, core)
    assert not ok and reply.startswith("take-off refused: outside the fence (x = 4.20 m")
    for k in range(1, 40):  # carried in by hand, slowly
        t = 0.1 * k
        core.on_attitude(AttitudeSample(t, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0))
        core.on_position(PositionSample(t, 4.2 - 0.05 * k, 0.0, 0.0))
        out = seq.step(t, 100.0, ap, core)
        assert SetOffboard() not in out and Arm(True) not in out
    assert core.mode is Mode.IDLE and "take-off on command" in seq.state.phase


def test_a_takeoff_command_in_the_cycle_of_a_crash_is_refused_until_the_crash_is_handled():
    seq, core, ap = flying(replace(AUTO, exit_when_landed=True))
    core.crash = "down in hold: ..."  # the core's failsafe acted in this cycle; a command
    core.stop_motors(3.0, "motors stopped")  # comes before the sequence's next step
    fresh(core, 3.0)
    ok, reply, _ = seq.takeoff(3.0, None, ap, core)
    assert not ok and reply == "take-off refused: the motors were just stopped (down in hold: ...)"
    assert core.crash is not None  # not erased by a take-off
    actions = seq.step(3.02, 100.0, ap, core)
    assert Log("critical", "crashed, motors stopped: down in hold: ...") in actions
    assert Arm(False, force=True) in actions


def test_a_takeoff_command_after_a_tumble_clears_the_forced_disarm():
    seq, core, ap = flying()
    for k in range(1, 51):
        fresh(core, 2.0 + 0.02 * k)  # mocap at its rate
    core.crash = "tumbled: tilted 95 deg ..."
    core.stop_motors(3.0, "tumbled: motors stopped")
    seq.step(3.02, 100.0, ap, core)
    assert seq.state.disarm_force
    for k in range(1, 6):
        fresh(core, 3.0 + 0.02 * k)
    ok, reply, _ = seq.takeoff(3.1, None, ap, core)  # before the autopilot confirmed the disarm
    assert ok, reply
    assert not seq.state.disarm_force and not seq.state.disarm_wanted


# -- the autopilot's rotor geometry ------------------------------------------------------------
def test_no_offboard_or_arming_while_the_geometry_is_read_then_the_sequence_goes_on():
    seq, core, ap = Sequence(AUTO), FlightCore(), AP()
    seq.wait_for_geometry()
    seq.link_up(reconnect=False)
    for t in (0.0, OFFBOARD_WARMUP, OFFBOARD_WARMUP + 1.0):
        assert SetOffboard() not in seq.step(t, t, ap, core)
    assert seq.state.phase == "reading the autopilot's rotor geometry"
    ok, message, _ = seq.takeoff(2.5, None, ap, core)
    assert ok and "geometry" in message
    armed = AP(armed=True, offboard=True)
    fresh(core, 2.5)
    seq.step(2.5, 2.5, armed, core)
    assert core.mode is Mode.IDLE  # no take-off either
    verdict = GeometryVerdict("match", "autopilot geometry matches the estimate (4 rotors)", False)
    out = seq.geometry_checked(3.0, core, verdict)
    assert Log("info", verdict.text) in out
    assert events(core, "geometry") == [verdict.text]
    fresh(core, 3.0)
    seq.step(3.0, 3.0, armed, core)
    assert core.mode is Mode.TAKEOFF


def test_a_refusing_verdict_stops_the_sequence_and_the_takeoff_command_says_why():
    seq, core, ap = Sequence(AUTO), FlightCore(), AP()
    seq.wait_for_geometry()
    seq.link_up(reconnect=False)
    why = "autopilot geometry differs from the estimate: motor 1: the autopilot says CW, ..."
    out = seq.geometry_checked(0.5, core, GeometryVerdict("mismatch", why, True))
    assert Log("critical", f"not flying: {why}") in out
    for t in (1.0, 3.0, 5.0):
        assert not {SetOffboard, Arm} & set(kinds(seq.step(t, t, ap, core)))
    assert seq.state.phase == f"refusing to fly: {why}"
    ok, message, actions = seq.takeoff(5.0, None, ap, core)
    assert not ok and message == f"take-off refused: {why}" and actions == []
    armed = AP(armed=True, offboard=True)  # a pilot armed it in OFFBOARD anyway
    fresh(core, 6.0)
    ok, message, _ = seq.takeoff(6.0, None, armed, core)
    assert not ok and core.mode is Mode.IDLE


def test_refused_requests_are_given_up_so_the_vehicle_never_arms_by_itself_much_later():
    """The autopilot accepts OFFBOARD but refuses every arming: the requests stop after
    READY_TIMEOUT (a warning and a refused event), and only a takeoff command asks again."""
    seq, core, ap = Sequence(AUTO), FlightCore(), AP()
    seq.link_up(reconnect=False)
    arms, t = [], 0.0
    while t < READY_TIMEOUT + 5.0:
        fresh(core, t)
        out = seq.step(t, t, ap, core)
        ap.offboard = ap.offboard or SetOffboard() in out
        arms += [a for a in out if a == Arm(True)]
        t += 0.02
    assert arms and seq.state.phase == "arming not confirmed: on the ground, take-off on command"
    assert not seq.state.want_flight and "did not confirm arming" in events(core, "refused")[0]
    quiet = seq.step(t, t, ap, core) + seq.step(t + 1.0, t + 1.0, ap, core)
    assert Arm(True) not in quiet
    fresh(core, t + 1.0)
    ok, _, _ = seq.takeoff(t + 1.0, None, ap, core)
    assert ok and Arm(True) in seq.step(t + 1.0, t + 1.0, ap, core)  # a new attempt
