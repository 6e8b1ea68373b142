"""Runtime commands to the flight core, whatever transport carries them.

The local command socket (:mod:`companion.service.command_socket`) and the Zenoh queryable both hand
a JSON object to :func:`parse_command`; the service checks the result against the vehicle's
limits with :func:`check_limits` and applies it with :func:`apply_command` inside its control
loop, between cycles, so a command never races the controller.

Commands (JSON; any other key is refused)::

    {"cmd": "adapt", "on": true}            enable / disable the adaptive update (eq. 6)
    {"cmd": "reset_adaptation"}             A_hat back to A_hat_0
    {"cmd": "setpoint", "x": 0, "y": 0, "z": 0.8}   a new hover point, in hold only
    {"cmd": "takeoff"}                      (optional "z")
    {"cmd": "land"}
    {"cmd": "disarm"}                       motors stopped at once, on the ground only;
    {"cmd": "disarm", "force": true}        ... also in the air (the vehicle falls)
    {"cmd": "status"}                       no action; the reply carries the mode
    {"cmd": "trajectory", "type": "figure8", ...}   fly a trajectory from the held set-point
    {"cmd": "trajectory", "stop": true}     stop it: hold where the reference is

A trajectory is the table of :func:`companion.core.trajectory.trajectory_from_mapping` (figure8,
circle or waypoints with their fields); the core accepts it only in hold, while no other
trajectory runs, and only if it keeps the mission's limits
(:meth:`companion.core.flight.FlightCore.follow`).  A set-point is accepted only in hold while
no trajectory runs: in take-off, landing or the blind descent it would quietly replace what the
vehicle is doing (a landing would become a hover), and in idle the take-off starts from where
the vehicle stands anyway.  ``trajectory stop`` is refused when no trajectory runs.

Limits (the same as for the mission's own set-points,
:class:`~companion.core.config.MissionConfig`): ``z`` of ``setpoint`` and ``takeoff`` in
[``mission.min_altitude``, ``mission.max_altitude``] m, ``x`` and ``y`` of ``setpoint``
within ``mission.arena_x`` / ``mission.arena_y`` m.  A refusal names the field, its value and
the limit.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from typing import Any

from companion.core.config import MissionConfig
from companion.core.errors import ConfigError
from companion.core.flight import FLYING, FlightCore, Mode
from companion.core.trajectory import trajectory_from_mapping

COMMANDS = (
    "adapt", "reset_adaptation", "setpoint", "takeoff", "land", "disarm", "status", "trajectory",
)  # fmt: skip
MAX_COMMAND_BYTES = 1024
#: the keys each command may carry besides "cmd"
ARGUMENTS = {
    "adapt": ("on",),
    "setpoint": ("x", "y", "z"),
    "takeoff": ("z",),
    "disarm": ("force",),
}


class CommandError(ValueError):
    """A command that cannot be parsed or is out of limits; the message names what was wrong."""


@dataclass(frozen=True)
class Command:
    """One parsed command: its name and arguments as sent; a ``trajectory`` command also
    carries the trajectory its parse built (``built``), so that applying it does not solve it
    again in the control loop."""

    name: str
    args: dict[str, Any] = field(default_factory=dict)
    built: Any = field(default=None, compare=False, repr=False)


def _number(obj: dict, key: str) -> float:
    v = obj.get(key)
    try:
        ok = not isinstance(v, bool) and isinstance(v, int | float) and math.isfinite(v)
    except OverflowError:  # an integer beyond any float
        raise CommandError(f"'{key}' must be a finite number, got an integer too large") from None
    if not ok:
        raise CommandError(f"'{key}' must be a finite number, got {v!r}")
    return float(v)


def _flag(obj: dict, key: str) -> bool:
    v = obj.get(key)
    if not isinstance(v, bool):
        raise CommandError(f"'{key}' must be true or false, got {v!r}")
    return v


def _decode(data: bytes | bytearray | str | dict) -> dict:
    if isinstance(data, bytes | bytearray):
        if len(data) > MAX_COMMAND_BYTES:
            raise CommandError(f"command too long ({len(data)} bytes > {MAX_COMMAND_BYTES})")
        try:
            data = data.decode("utf-8")
        except UnicodeDecodeError:
            raise CommandError("command is not UTF-8") from None
    if isinstance(data, str):
        try:
            data = json.loads(data)
        except (json.JSONDecodeError, RecursionError) as exc:
            raise CommandError(f"command is not JSON: {getattr(exc, 'msg', exc)}") from None
        except ValueError as exc:  # e.g. an integer of more digits than Python converts
            raise CommandError(f"command is not usable JSON: {exc}") from None
    if not isinstance(data, dict):
        raise CommandError("command must be a JSON object")
    return data


def parse_command(data: bytes | str | dict) -> Command:
    """Parse and check one command's form; raises :class:`CommandError` naming the problem.

    Limits that depend on the vehicle are :func:`check_limits`'s."""
    data = _decode(data)
    name = data.get("cmd")
    if name not in COMMANDS:
        raise CommandError(f"'cmd' must be one of {list(COMMANDS)}, got {name!r}")
    if name == "trajectory":  # its table's keys are the trajectory's own (checked there)
        return _trajectory_command(data)
    allowed = ARGUMENTS.get(name, ())
    unknown = sorted(k for k in data if k != "cmd" and k not in allowed)
    if unknown:
        raise CommandError(f"{name}: unknown key {unknown[0]!r}; allowed: {list(allowed)}")
    if name == "adapt":
        return Command(name, {"on": _flag(data, "on")})
    if name == "setpoint":
        return Command(name, {k: _number(data, k) for k in ("x", "y", "z")})
    if name == "takeoff" and "z" in data:
        return Command(name, {"z": _number(data, "z")})
    if name == "disarm" and "force" in data:
        return Command(name, {"force": _flag(data, "force")})
    return Command(name)


def _check_altitude(name: str, z: float, mission: MissionConfig) -> None:
    if z <= 0.0:
        raise CommandError(f"{name}: 'z' = {z:g} m must be above the ground (> 0 m)")
    if z < mission.min_altitude:  # too close to the ground to count as airborne or hold
        raise CommandError(
            f"{name}: 'z' = {z:g} m is below mission.min_altitude = {mission.min_altitude:g} m"
        )
    if z > mission.max_altitude:
        raise CommandError(
            f"{name}: 'z' = {z:g} m is above mission.max_altitude = {mission.max_altitude:g} m"
        )


def check_limits(cmd: Command, mission: MissionConfig) -> None:
    """Refuse a command outside the vehicle's limits (:class:`CommandError` naming the field,
    its value and the limit): ``takeoff`` / ``setpoint`` altitude in [min_altitude,
    max_altitude] m,
    ``setpoint`` x / y within the arena (m)."""
    a = cmd.args
    if cmd.name == "takeoff" and "z" in a:
        _check_altitude("takeoff", a["z"], mission)
    elif cmd.name == "setpoint":
        for key, (low, high) in (("x", mission.arena_x), ("y", mission.arena_y)):
            if not (low <= a[key] <= high):
                raise CommandError(
                    f"setpoint: '{key}' = {a[key]:g} m is outside "
                    f"mission.arena_{key} = [{low:g}, {high:g}] m"
                )
        _check_altitude("setpoint", a["z"], mission)


def airborne(core: FlightCore, t: float) -> str | None:
    """Why the vehicle may be in the air (the core flies it, or the latest mocap position is
    above ``mission.airborne_altitude``), or None when it is on the ground."""
    if core.mode in FLYING:
        return f"mode {core.mode.value}"
    if core.positions.t is None:
        return None  # no position yet: the core cannot have flown it
    (_, _, z), _ = core.positions.predict(t)
    if z > core.config.mission.airborne_altitude:
        return f"z = {z:.2f} m"
    return None


def disarm_refusal(core: FlightCore, t: float, cmd: Command) -> str | None:
    """The refusal of a ``disarm`` without ``"force": true`` while airborne, else None."""
    why = airborne(core, t)
    if why is None or cmd.args.get("force"):
        return None
    return (
        f"disarm refused: the vehicle is airborne ({why}) and would fall; send 'land' to bring "
        'it down, or {"cmd": "disarm", "force": true} to stop the motors in the air'
    )


def setpoint_refusal(core: FlightCore) -> str | None:
    """Why a ``setpoint`` command is refused now (not in hold, or a trajectory runs), or None."""
    if core.mode is not Mode.HOLD:
        return f"set-point refused in mode {core.mode.value}: set-points are taken in hold only"
    if core.following:
        return "set-point refused: a trajectory is running; send 'trajectory stop' first"
    return None


def _trajectory_command(data: dict) -> Command:
    """``trajectory``: ``stop`` alone, or a trajectory table (built and checked here; the
    command's arguments stay the table the sender wrote)."""
    spec = {k: v for k, v in data.items() if k != "cmd"}
    if "stop" in spec:
        if spec != {"stop": True}:
            raise CommandError("'stop' must be true and come alone")
        return Command("trajectory", {"stop": True})
    try:
        built = trajectory_from_mapping(spec)
    except ConfigError as exc:
        raise CommandError(str(exc)) from None
    return Command("trajectory", spec, built)


def apply_command(core: FlightCore, t: float, cmd: Command) -> tuple[bool, str]:
    """Check ``cmd`` against the core's limits and apply it at time ``t``: (accepted, message)."""
    try:
        check_limits(cmd, core.config.mission)
    except CommandError as exc:
        return False, str(exc)
    name, a = cmd.name, cmd.args
    if name == "adapt":
        core.set_adaptation(t, a["on"])
        return True, f"adaptation {'on' if a['on'] else 'off'}"
    if name == "reset_adaptation":
        core.reset_adaptation(t)
        return True, "A_hat reset to A_hat_0"
    if name == "setpoint":
        why = setpoint_refusal(core)
        if why is not None:
            return False, why
        ok = core.set_target(t, a["x"], a["y"], a["z"])
        return ok, "set-point accepted" if ok else "set-point refused"
    if name == "takeoff":
        ok = core.takeoff(t, a.get("z"))
        return ok, "taking off" if ok else f"take-off refused in mode {core.mode.value}"
    if name == "land":
        if core.mode not in FLYING:
            return False, f"not flying (mode {core.mode.value})"
        core.land(t)
        return True, "landing"
    if name == "disarm":
        refusal = disarm_refusal(core, t, cmd)
        if refusal is not None:
            return False, refusal
        why = airborne(core, t)
        if why is not None:
            core.stop_motors(t, f"FORCED DISARM IN THE AIR ({why})")
            return True, f"motors stopped in the air ({why}): forced disarm"
        core.stop_motors(t)
        return True, "motors stopped"
    if name == "trajectory":
        if a.get("stop"):
            if not core.following:
                return False, f"no trajectory is running (mode {core.mode.value})"
            core.follow(t, None)
            return True, "trajectory stopped: holding"
        trajectory = cmd.built if cmd.built is not None else trajectory_from_mapping(a)
        why = core.trajectory_refusal(trajectory)
        if not core.follow(t, trajectory):  # which records the refusal as an event too
            return False, f"trajectory refused: {why}"
        return True, f"trajectory started ({trajectory.duration:.1f} s)"
    return True, f"mode {core.mode.value}"
