"""Runtime commands: their form, their limits (those of the mission's set-points), and the
forced disarm in the air."""

from __future__ import annotations

import pytest

from companion.core.commands import (
    Command,
    CommandError,
    airborne,
    apply_command,
    check_limits,
    parse_command,
)
from companion.core.config import FlightConfig, MissionConfig
from companion.core.flight import FlightCore, Mode
from companion.core.measurements import AttitudeSample, PositionSample

MISSION = MissionConfig(max_altitude=2.0, arena_x=(-1.5, 2.5), arena_y=(-1.0, 1.0))


def core_at(z: float, t: float = 1.0) -> FlightCore:
    core = FlightCore(FlightConfig(mission=MISSION))
    core.on_attitude(AttitudeSample(t, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0))
    core.on_position(PositionSample(t, 0.0, 0.0, z))
    return core


@pytest.mark.parametrize(
    ("obj", "words"),
    [
        ({"cmd": "takeoff", "z": 3.5}, ["takeoff", "'z' = 3.5", "mission.max_altitude = 2"]),
        ({"cmd": "takeoff", "z": -1}, ["takeoff", "'z' = -1", "above the ground"]),
        ({"cmd": "takeoff", "z": 0}, ["'z' = 0", "above the ground"]),
        ({"cmd": "takeoff", "z": 1e-9}, ["'z' = 1e-09", "below mission.min_altitude = 0.2"]),
        ({"cmd": "setpoint", "x": 0, "y": 0, "z": 0.01}, ["'z' = 0.01", "mission.min_altitude"]),
        ({"cmd": "setpoint", "x": 0, "y": 0, "z": 9}, ["setpoint", "'z' = 9", "max_altitude"]),
        ({"cmd": "setpoint", "x": 0, "y": 0, "z": -0.1}, ["'z' = -0.1", "above the ground"]),
        ({"cmd": "setpoint", "x": 3, "y": 0, "z": 1}, ["'x' = 3", "mission.arena_x = [-1.5, 2.5]"]),
        ({"cmd": "setpoint", "x": -1.6, "y": 0, "z": 1}, ["'x' = -1.6", "arena_x"]),
        ({"cmd": "setpoint", "x": 0, "y": 1e9, "z": 1}, ["'y' = 1e+09", "mission.arena_y"]),
    ],
)
def test_commands_out_of_the_limits_are_refused_naming_field_and_limit(obj, words):
    cmd = parse_command(obj)
    with pytest.raises(CommandError) as err:
        check_limits(cmd, MISSION)
    for w in words:
        assert w in str(err.value)
    core = core_at(0.0)
    ok, message = apply_command(core, 1.0, cmd)  # the same check where the core applies it
    assert not ok and message == str(err.value)
    assert core.mode is Mode.IDLE and core.target[2] == MISSION.takeoff_altitude


@pytest.mark.parametrize(
    "obj",
    [
        {"cmd": "takeoff", "z": 2.0},
        {"cmd": "takeoff"},
        {"cmd": "setpoint", "x": 2.5, "y": -1.0, "z": 0.2},
        {"cmd": "setpoint", "x": -1.5, "y": 1.0, "z": 2.0},
    ],
)
def test_commands_on_the_limits_pass(obj):
    check_limits(parse_command(obj), MISSION)


def test_a_takeoff_within_the_limits_is_applied():
    core = core_at(0.0)
    ok, _ = apply_command(core, 1.0, parse_command({"cmd": "takeoff", "z": 1.5}))
    assert ok and core.mode is Mode.TAKEOFF and core.target[2] == 1.5


@pytest.mark.parametrize(
    ("payload", "words"),
    [
        (b"{not json", "not JSON"),
        (b'{"cmd": "fly-to-the-moon"}', "'cmd' must be one of"),
        (b'{"cmd": "setpoint", "x": 0, "y": 0, "z": NaN}', "'z' must be a finite number"),
        (b'{"cmd": "setpoint", "x": 0, "y": 0}', "'z' must be a finite number"),
        (b'{"cmd": "disarm", "force": 1}', "'force' must be true or false"),
        (b'{"cmd": "disarm", "forse": true}', "unknown key 'forse'"),
        (b'{"cmd": "land", "now": true}', "unknown key 'now'"),
        (b'{"cmd": "takeoff", "z": ' + b"9" * 5000 + b"}", "too long"),
        (b'{"cmd": "takeoff", "z": ' + b"9" * 900 + b"}", "integer too large"),
        (b"[" * 1000, "not JSON"),
        (b"\xff\xfe", "not UTF-8"),
        (b"[1, 2]", "JSON object"),
    ],
)
def test_malformed_commands_are_refused_with_a_reason(payload, words):
    with pytest.raises(CommandError, match=words):
        parse_command(payload)


def test_disarm_in_the_air_needs_force_and_names_land():
    core = core_at(0.0)
    assert core.takeoff(1.0)
    ok, message = apply_command(core, 1.0, parse_command({"cmd": "disarm"}))
    assert not ok and "airborne (mode takeoff)" in message and "'land'" in message
    assert '"force": true' in message and core.mode is Mode.TAKEOFF
    ok, message = apply_command(core, 1.0, parse_command({"cmd": "disarm", "force": True}))
    assert ok and "forced disarm" in message and core.mode is Mode.IDLE
    assert "FORCED DISARM IN THE AIR" in core.events[-1].detail


def test_disarm_counts_a_vehicle_above_the_ground_as_airborne_whatever_the_core_mode():
    """After the autopilot took over (core idle) the vehicle may still be in the air."""
    core = core_at(0.8)
    assert core.mode is Mode.IDLE and airborne(core, 1.0) == "z = 0.80 m"
    ok, message = apply_command(core, 1.0, Command("disarm"))
    assert not ok and "z = 0.80 m" in message
    assert apply_command(core, 1.0, Command("disarm", {"force": False}))[0] is False


def test_disarm_on_the_ground_needs_no_force():
    core = core_at(0.005)
    assert airborne(core, 1.0) is None
    assert apply_command(core, 1.0, Command("disarm")) == (True, "motors stopped")
    assert airborne(FlightCore(), 0.0) is None  # no position ever: never flown by the core


def test_arena_must_hold_the_mission_hover_point():
    from companion.core.errors import ConfigError

    with pytest.raises(ConfigError, match="mission.x"):
        MissionConfig(x=3.5).validate()
    with pytest.raises(ConfigError, match="mission.arena_y"):
        MissionConfig(arena_y=(1.0, -1.0)).validate()


def holding_core() -> FlightCore:
    """A core in hold at 0.8 m over the origin (fed until the take-off has settled)."""
    core = core_at(0.0)
    assert core.takeoff(1.0)
    t = 1.0
    while core.mode is not Mode.HOLD:
        t += 0.02
        z = min(0.8, core.step(t).position_d[2])
        core.on_attitude(AttitudeSample(t, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0))
        core.on_position(PositionSample(t, 0.0, 0.0, z))
        assert t < 20.0
    return core


SETPOINT = Command("setpoint", {"x": 0.3, "y": 0.0, "z": 1.0})


def test_a_setpoint_is_taken_in_hold_only():
    """In idle, take-off, landing and the blind descent a set-point would quietly replace what
    the vehicle is doing (a landing would become a hover): refused, naming the mode."""
    core = core_at(0.0)
    for mode in (Mode.IDLE, Mode.TAKEOFF, Mode.LAND, Mode.BLIND_DESCENT, Mode.LANDED):
        core.mode = mode
        ok, message = apply_command(core, 1.0, SETPOINT)
        assert not ok and f"mode {mode.value}" in message and "hold only" in message
        assert core.mode is mode and core.target != [0.3, 0.0, 1.0]
    core = holding_core()
    ok, message = apply_command(core, core.attitude.t, SETPOINT)
    assert ok and core.target == [0.3, 0.0, 1.0]


def test_while_a_trajectory_runs_setpoints_and_new_trajectories_are_refused():
    core = holding_core()
    t = core.attitude.t
    circle = {"type": "circle", "radius": 0.3, "duration": 10.0}
    assert apply_command(core, t, parse_command({"cmd": "trajectory", **circle}))[0]
    ok, message = apply_command(core, t + 0.1, SETPOINT)
    assert not ok and "trajectory is running" in message and "'trajectory stop'" in message
    ok, message = apply_command(core, t + 0.1, parse_command({"cmd": "trajectory", **circle}))
    assert not ok and "a trajectory is running: stop it first" in message
    assert core.following
    assert apply_command(core, t + 0.2, parse_command({"cmd": "trajectory", "stop": True}))[0]
    assert not core.following
    ok, message = apply_command(core, t + 0.2, parse_command({"cmd": "trajectory", "stop": True}))
    assert not ok and message == "no trajectory is running (mode hold)"


def test_a_trajectory_beyond_the_vertical_acceleration_limit_is_refused():
    core = holding_core()
    drop = {"cmd": "trajectory", "type": "waypoints", "points": [[0, 0, -0.5]], "durations": [0.6]}
    ok, message = apply_command(core, core.attitude.t, parse_command(drop))
    assert not ok and "vertical acceleration" in message and "max_vertical_accel = 2" in message
    assert not core.following and core.mode is Mode.HOLD


def test_a_parsed_trajectory_is_not_solved_again_when_applied(monkeypatch):
    import companion.core.commands as commands

    core = holding_core()
    cmd = parse_command({"cmd": "trajectory", "type": "waypoints", "points": [[0.3, 0, 0]]})
    monkeypatch.setattr(commands, "trajectory_from_mapping", lambda spec: 1 / 0)
    ok, message = apply_command(core, core.attitude.t, cmd)
    assert ok and core.following and message.startswith("trajectory started")
