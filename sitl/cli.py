"""``sitl`` command line: ``sitl serve``; the lab adds ``paper``, ``campaign`` and ``hostile``."""

from __future__ import annotations

import argparse
import math
import sys
from collections.abc import Sequence

from companion.autopilot.interface import DDS_DEFAULT, DDS_RELEASES, MAVLINK_MAX_PX4, dds_release
from companion.cli import add_lab_commands
from companion.core.errors import ConfigError, run_command
from companion.io.pipes import quiet_when_closed


def _signing_key(path: str | None) -> bytes | None:
    """The 32-byte key from --signing-key FILE (raw, hex or passphrase;
    companion.mavlink.signing)."""
    if path is None:
        return None
    from pathlib import Path

    from companion.mavlink.signing import parse_key, read_key_file

    return parse_key(read_key_file(Path(path), "--signing-key"), "auto", "--signing-key")


def _serve(args: argparse.Namespace) -> int:
    """``sitl serve``: a PX4-like autopilot over MAVLink (or DDS) plus a mocap emitter."""
    from dataclasses import replace

    from sitl.px4.autopilot import AutopilotConfig, scaled_sensors
    from sitl.server import ServerConfig, parse_address, serve

    _check_serve_numbers(args)
    try:
        noise = {"on": 1.0, "off": 0.0}.get(args.sensor_noise)
        noise = float(args.sensor_noise) if noise is None else noise
        if not noise >= 0.0:
            raise ValueError
    except ValueError:
        raise ConfigError(
            "--sensor-noise", f"must be on, off or a scale >= 0, got {args.sensor_noise!r}"
        ) from None
    sensors = scaled_sensors(noise)
    own = None
    if args.autopilot_flies is not None:
        from sitl.px4.own_flight import OwnFlightPlan, check_plan

        own = OwnFlightPlan(args.autopilot_flies, args.autopilot_flies_for)
        try:
            check_plan(own)
        except ValueError as exc:
            raise ConfigError("--autopilot-flies-for", str(exc)) from None
    if args.mocap_rate is not None:
        sensors = replace(sensors, mocap_rate=args.mocap_rate)
    autopilot = AutopilotConfig(
        physics_hz=args.physics_hz,
        sensors=sensors,
        seed=args.seed,
        offboard_loss_action=args.offboard_loss,
        offboard_loss_timeout=args.offboard_loss_timeout,
        mocap_message=None if args.no_mocap else args.mocap_message,
        position_noise=0.001 * noise,
        velocity_noise=0.005 * noise,
        own_flight=own,
        battery_endurance=args.battery_endurance,
        motor_failure=_motor_failure(args.motor_failure),
        failure_injection=args.failure_injection,
    )
    if args.interface == "px4-dds":
        return _serve_dds(args, autopilot)
    if args.px4_version not in (None, "1.13"):
        raise ConfigError(
            "--px4-version", f"PX4 {args.px4_version} takes --interface px4-dds (MAVLink: 1.13)"
        )
    try:
        config = ServerConfig(
            clock=args.clock,
            vehicle=args.vehicle,
            control_period=args.control_period,
            offboard_bind=parse_address(args.offboard_bind),
            offboard_target=parse_address(args.offboard_target),
            gcs=not args.no_gcs,
            gcs_bind=parse_address(args.gcs_bind),
            gcs_target=parse_address(args.gcs_target),
            mocap_target=None if args.no_mocap else parse_address(args.mocap_target),
            serial=args.serial,
            serial_path_file=args.serial_path_file,
            baud=args.baud,
            lockstep_timeout=args.lockstep_timeout,
            lockstep_spin=args.lockstep_spin,
            duration=args.duration,
            exit_after_landed=args.exit_after_landed,
            quiet=args.quiet,
            ready_file=args.ready_file,
            signing_key=_signing_key(args.signing_key),
            truth_log=args.truth_log,
            px4_geometry=args.px4_geometry,
            autopilot=autopilot,
        )
    except ValueError as exc:
        raise ConfigError("serve", str(exc)) from None
    return serve(config)


def _motor_failure(text: str | None) -> tuple[float, tuple[int, ...]] | None:
    """``--motor-failure S:I[,J...]`` -> (S armed seconds, rotor indices); ConfigError."""
    if text is None:
        return None
    after, sep, rotors = text.partition(":")
    try:
        if not sep:
            raise ValueError
        failure = (float(after), tuple(int(i) for i in rotors.split(",")))
    except ValueError:
        raise ConfigError("--motor-failure", f"must be S:I[,J...] (armed seconds, rotor "
                          f"indices from 0), got {text!r}") from None  # fmt: skip
    if not (math.isfinite(failure[0]) and failure[0] >= 0):
        raise ConfigError("--motor-failure", f"armed seconds must be >= 0, got {after}")
    return failure


def _check_serve_numbers(args: argparse.Namespace) -> None:
    """The numeric flags of ``sitl serve`` in their ranges (ConfigError naming the flag)."""

    def finite(flag: str, v: float | None, low: float, high: float, low_open: bool) -> None:
        if v is None:
            return
        ok = math.isfinite(v) and (v > low if low_open else v >= low) and v <= high
        if not ok:
            bracket = "(" if low_open else "["
            raise ConfigError(flag, f"must be a finite number in {bracket}{low:g}, {high:g}], "
                              f"got {v}")  # fmt: skip

    finite("--physics-hz", args.physics_hz, 0.0, 1e5, True)
    finite("--control-period", args.control_period, 0.0, 1.0, True)
    finite("--duration", args.duration, 0.0, 1e7, True)
    finite("--lockstep-timeout", args.lockstep_timeout, 0.0, 3600.0, True)
    finite("--lockstep-spin", args.lockstep_spin, 0.0, 1.0, False)
    finite("--autopilot-flies-for", args.autopilot_flies_for, 0.0, 1e5, True)
    finite("--battery-endurance", args.battery_endurance, 0.0, 1e6, True)
    steps = args.control_period * args.physics_hz
    if abs(steps - round(steps)) > 1e-6:
        raise ConfigError("--control-period", f"must be a whole number of physics steps (1 / "
                          f"--physics-hz = {1.0 / args.physics_hz:g} s), got "
                          f"{args.control_period}")  # fmt: skip
    if not 0 <= args.seed < 2**32:
        raise ConfigError("--seed", f"must be in 0..{2**32 - 1}, got {args.seed}")
    if args.baud <= 0:
        raise ConfigError("--baud", f"must be > 0, got {args.baud}")


def _serve_dds(args: argparse.Namespace, autopilot) -> int:
    """``sitl serve --interface px4-dds``: PX4 1.15+'s uXRCE-DDS bridge (sitl.dds_server)."""
    from companion.autopilot.dds.cyclone_config import DOMAIN_ID_MAX
    from companion.autopilot.dds.topics import check_namespace
    from sitl.dds_server import DdsServerConfig, serve_dds
    from sitl.server import parse_address

    version = dds_release(args.px4_version, "--px4-version")
    if not 0 <= args.dds_domain_id <= DOMAIN_ID_MAX:
        raise ConfigError(
            "--dds-domain-id", f"must be in 0..{DOMAIN_ID_MAX}, not {args.dds_domain_id}"
        )
    try:
        check_namespace(args.dds_namespace)
    except ConfigError:
        raise ConfigError(
            "--dds-namespace",
            f"{args.dds_namespace!r} is not a DDS namespace (letters, digits, "
            "_ and /, each part not starting with a digit)",
        ) from None
    try:
        config = DdsServerConfig(
            px4_version=version,
            domain_id=args.dds_domain_id,
            namespace=args.dds_namespace,
            clock=args.clock,
            vehicle=args.vehicle,
            control_period=args.control_period,
            lockstep_timeout=args.lockstep_timeout,
            angular_velocity=not args.dds_no_angular_velocity,
            mocap_target=None if args.no_mocap else parse_address(args.mocap_target),
            duration=args.duration,
            exit_after_landed=args.exit_after_landed,
            quiet=args.quiet,
            ready_file=args.ready_file,
            truth_log=args.truth_log,
            autopilot=autopilot,
        )
    except ValueError as exc:
        raise ConfigError("serve", str(exc)) from None
    return serve_dds(config)


def _add_serve(sub: argparse._SubParsersAction) -> None:
    s = sub.add_parser(
        "serve",
        help="a PX4-like autopilot over MAVLink (1.13) or uXRCE-DDS (1.15+), with mocap",
    )
    s.add_argument("--clock", choices=("realtime", "lockstep"), default="realtime")
    s.add_argument(
        "--interface",
        choices=("mavlink", "px4-dds"),
        default="mavlink",
        help="mavlink: PX4 1.13 over MAVLink (UDP / serial); px4-dds: PX4 1.15+'s "
        "uXRCE-DDS bridge topics on 127.0.0.1 (lockstep on each actuator_motors)",
    )
    s.add_argument(
        "--px4-version",
        choices=(MAVLINK_MAX_PX4, *DDS_RELEASES),
        help=f"{MAVLINK_MAX_PX4} (mavlink), {DDS_DEFAULT} (px4-dds)",
    )
    s.add_argument("--dds-domain-id", type=int, default=0, help="px4-dds: DDS domain (0..232)")
    s.add_argument("--dds-namespace", help="px4-dds: PX4's client namespace (rt/<ns>/fmu/...)")
    s.add_argument(
        "--dds-no-angular-velocity",
        action="store_true",
        help="px4-dds: do not bridge vehicle_angular_velocity (PX4's default dds_topics.yaml); "
        "body rates then come in vehicle_odometry only",
    )
    s.add_argument(
        "--vehicle",
        default="quad_x",
        help="preset name or TOML file (default: quad_x, PX4's Quadrotor X)",
    )
    s.add_argument(
        "--px4-geometry",
        metavar="VEHICLE",
        help="the vehicle (preset or TOML) the autopilot's CA_ROTOR* parameters describe, when "
        "not the flown one: a vehicle wired otherwise than PX4 is configured (MAVLink)",
    )
    s.add_argument("--physics-hz", type=float, default=1000.0)
    s.add_argument(
        "--control-period",
        type=float,
        default=0.02,
        help="lockstep: simulated seconds per actuator message",
    )
    s.add_argument("--offboard-bind", default="127.0.0.1:14580", help="[HOST:]PORT")
    s.add_argument("--offboard-target", default="127.0.0.1:14540", help="HOST:PORT")
    s.add_argument("--gcs-bind", default="127.0.0.1:18570", help="[HOST:]PORT")
    s.add_argument("--gcs-target", default="127.0.0.1:14550", help="HOST:PORT")
    s.add_argument("--no-gcs", action="store_true", help="no ground-station link")
    s.add_argument("--mocap-target", default="127.0.0.1:14600", help="HOST:PORT")
    s.add_argument(
        "--mocap-message",
        choices=("att_pos_mocap", "vision_position_estimate"),
        default="att_pos_mocap",
    )
    s.add_argument("--mocap-rate", type=float, default=None, help="Hz (default: 100)")
    s.add_argument("--no-mocap", action="store_true")
    s.add_argument("--serial", help="'pty' (a new pseudo-terminal) or a serial device")
    s.add_argument("--serial-path-file", help="write the pty's slave path here")
    s.add_argument("--baud", type=int, default=921600)
    s.add_argument("--offboard-loss", choices=("land", "disarm"), default="land")
    s.add_argument("--offboard-loss-timeout", type=float, default=1.0, help="COM_OF_LOSS_T, s")
    s.add_argument("--battery-endurance", type=float, default=1800.0, metavar="S",
                   help="armed seconds a full battery lasts (linear drain; PX4's default "
                   "thresholds: low 15 %%, critical 7 %%, emergency 5 %%)")  # fmt: skip
    s.add_argument("--motor-failure", metavar="S:I[,J]",
                   help="after S armed seconds rotors I, J, ... (from 0) lose their thrust for "
                   "good (a burnt ESC, a lost propeller)")  # fmt: skip
    s.add_argument("--failure-injection", action="store_true",
                   help="accept MAV_CMD_INJECT_FAILURE (VEHICLE_CMD_INJECT_FAILURE over DDS) for "
                   "motors, as PX4 with SYS_FAILURE_EN = 1: unit 101, type 1 off / 0 ok, "
                   "instance N (1 the first) or 0 (all)")  # fmt: skip
    s.add_argument(
        "--lockstep-timeout",
        type=float,
        default=0.5,
        help="free-run on the wall clock after this long without actuator targets",
    )
    s.add_argument(
        "--lockstep-spin",
        type=float,
        default=0.001,
        help="lockstep, MAVLink face: busy-poll this many wall s for the next actuator target "
        "after a step before sleeping (0: always sleep; spares a wake-up per step on each side; "
        "the px4-dds face always sleeps on its readers)",
    )
    s.add_argument(
        "--autopilot-flies",
        choices=("hover", "steps"),
        help="the autopilot arms itself 1 s after boot and flies in POSCTL, as a pilot would: "
        "hover at 1 m, or steps of position, altitude and heading (the flight a companion "
        "watches in shadow mode), then lands",
    )
    s.add_argument(
        "--autopilot-flies-for", type=float, default=25.0,
        help="s of simulated time from arming to the landing of --autopilot-flies",
    )  # fmt: skip
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--sensor-noise", default="on", help="on, off or a scale factor")
    s.add_argument("--duration", type=float, default=None, help="exit after this many wall s")
    s.add_argument(
        "--exit-after-landed",
        action="store_true",
        help="exit once the vehicle has flown, landed and disarmed",
    )
    s.add_argument("--quiet", action="store_true", help="no status line on stderr")
    s.add_argument("--signing-key", help="MAVLink 2 signing key file (32 bytes raw, 64 hex "
                   "digits or a passphrase): unsigned or wrongly signed actuator targets and "
                   "commands are rejected and counted")  # fmt: skip
    s.add_argument("--ready-file", help="write JSON (ports, pty) here once the links are open")
    s.add_argument(
        "--truth-log",
        help="write the ground truth (position, velocity, tilt, armed, mode, crash) every "
        "10 ms of simulated time as JSON Lines here",
    )
    s.set_defaults(func=_serve)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="sitl", description="Multirotor SITL and simulations.")
    sub = parser.add_subparsers(dest="command", required=True)
    _add_serve(sub)
    add_lab_commands(sub, "adaptive_flight.sitl_commands")
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    return quiet_when_closed(lambda: run_command(build_parser(), argv))  # ... | head -1


if __name__ == "__main__":
    sys.exit(main())
