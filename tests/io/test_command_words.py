"""Runtime commands written as words, the one parser of ``companion command`` and ``ground
command``."""

from __future__ import annotations

import json

import pytest

from companion.core.commands import MAX_COMMAND_BYTES, CommandError
from companion.core.errors import ConfigError
from companion.io.command_words import command_from_words, trajectory_command


def test_command_words():
    assert command_from_words(["adapt", "on"]) == {"cmd": "adapt", "on": True}
    assert command_from_words(["setpoint", "0", "0.5", "0.8"]) == {
        "cmd": "setpoint", "x": 0.0, "y": 0.5, "z": 0.8}  # fmt: skip
    assert command_from_words(["reset-adaptation"]) == {"cmd": "reset_adaptation"}
    assert command_from_words(['{"cmd": "land"}']) == {"cmd": "land"}
    assert command_from_words(["disarm"], force=True) == {"cmd": "disarm", "force": True}
    for bad in (["adapt", "maybe"], ["setpoint", "1"], ["fly"], ["land", "now"], ["{nope"]):
        with pytest.raises(ValueError):
            command_from_words(bad)
    with pytest.raises(ValueError, match="--force goes with disarm only"):
        command_from_words(["land"], force=True)


def test_both_command_line_tools_refuse_what_the_vehicle_would_refuse():
    with pytest.raises(CommandError, match="unknown key 'now'"):
        command_from_words(['{"cmd": "land", "now": true}'])
    with pytest.raises(ConfigError, match=r"trajectory.durations\[0\]"):
        command_from_words(["trajectory", "waypoints", "points=[[0.5,0,0]]", "durations=[1e-100]"])


def test_trajectory_words(tmp_path):
    assert trajectory_command(["stop"]) == {"stop": True}
    assert trajectory_command(["circle", "radius=0.5", "direction=right"]) == {
        "type": "circle", "radius": 0.5, "direction": "right"}  # fmt: skip
    assert command_from_words(["trajectory", "figure8", "duration=20"]) == {
        "cmd": "trajectory", "type": "figure8", "duration": 20}  # fmt: skip
    f = tmp_path / "t.json"
    f.write_text(json.dumps({"type": "waypoints", "points": [[0.4, 0.0, 0.0]]}))
    assert trajectory_command([str(f)])["points"] == [[0.4, 0.0, 0.0]]
    with pytest.raises(ConfigError, match="pts.csv: a trajectory file must end in .toml or .json"):
        trajectory_command(["pts.csv"])
    with pytest.raises(ConfigError, match="key=value"):
        trajectory_command(["circle", "radius"])
    with pytest.raises(ConfigError, match="trajectory.radius"):
        trajectory_command(["circle", "radius=-2"])
    many = [[0.0123456789 * i, 0.0234567891 * (i % 7), 0.0] for i in range(1, 40)]
    with pytest.raises(ConfigError, match=f"more than {MAX_COMMAND_BYTES}"):
        trajectory_command(["waypoints", f"points={json.dumps(many)}"])
