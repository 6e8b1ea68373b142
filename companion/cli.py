"""``companion`` command line."""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from typing import Any

from companion.autopilot.interface import PX4_VERSIONS
from companion.core.errors import ConfigError, run_command
from companion.io.pipes import quiet_when_closed

#: ``companion run`` flags that override configuration keys: flag dest -> (table, key)
RUN_OVERRIDES = {
    "autopilot": ("autopilot", "backend"),
    "px4_version": ("autopilot", "px4_version"),
    "dds_domain_id": ("autopilot", "domain_id"),
    "dds_namespace": ("autopilot", "namespace"),
    "url": ("link", "url"),
    "baud": ("link", "baud"),
    "clock": ("link", "clock"),
    "mocap_listen": ("mocap", "listen"),
    "commands": ("commands", "enabled"),
    "commands_socket": ("commands", "socket"),
    "log_dir": ("logging", "directory"),
    "log_level": ("logging", "level"),
    "auto_offboard": ("sequence", "auto_offboard"),
    "auto_arm": ("sequence", "auto_arm"),
    "auto_takeoff": ("sequence", "auto_takeoff"),
    "adapt_after": ("sequence", "adapt_after"),
    "land_after": ("sequence", "land_after"),
    "exit_when_landed": ("sequence", "exit_when_landed"),
}


def run_config(args: argparse.Namespace):
    """The service configuration: the file (or defaults), then the flags on top, checked as
    ``check-config`` checks it (:func:`companion.service.config_check.checked_config`)."""
    from companion.io.files import load_toml
    from companion.service.config_check import checked_config

    data = load_toml(args.config) if args.config else {}
    for dest, (table, key) in RUN_OVERRIDES.items():
        value = getattr(args, dest, None)
        if value is not None:
            section = data.setdefault(table, {})
            if not isinstance(section, dict):
                from companion.core.errors import ConfigError

                raise ConfigError(table, f"must be a table, got {type(section).__name__}")
            section[key] = value
    return checked_config(data)


def flag_of(args: argparse.Namespace, exc: ConfigError) -> str | None:
    """The ``run`` flag that gave the value ``exc`` refuses (``--adapt-after``), or None when
    the value came from the file or a default."""
    for dest, (table, key) in RUN_OVERRIDES.items():
        if getattr(args, dest, None) is not None and exc.field == f"{table}.{key}":
            return "--" + dest.replace("_", "-")
    return None


def run_error_line(args: argparse.Namespace, exc: ConfigError) -> str:
    """The one line for a refused ``run``: a flag's value named by its flag, not the file."""
    from companion.service.config_check import error_line

    flag = flag_of(args, exc)
    if flag is None:
        return error_line(exc, args.config)
    return f"companion: bad {flag}: {exc.field}: {' '.join(exc.reason.split())}"


def _run(args: argparse.Namespace) -> int:
    from companion.logs.log_files import configure_logging
    from companion.service.sdnotify import SdNotifier

    try:
        cfg = run_config(args)
    except ConfigError as exc:
        print(run_error_line(args, exc), file=sys.stderr)
        return 2
    configure_logging(cfg.logging.level, sys.stdout)  # journald-aware: levels, no timestamps
    from companion.service.service import run_service
    from companion.telemetry.publisher import make_telemetry

    telemetry = make_telemetry(cfg.telemetry, cfg.control.rate_hz)  # None: disabled / failed
    try:
        return run_service(
            cfg, run_id=args.run_id, watchdog=SdNotifier.from_environment(), telemetry=telemetry
        )
    except ConfigError as exc:  # what this machine refused at the start, as check-config says it
        print(run_error_line(args, exc), file=sys.stderr)
        return 2
    finally:
        if telemetry is not None:
            telemetry.close()


def _check_config(args: argparse.Namespace) -> int:
    from companion.service.config_check import check_config

    status, lines = check_config(args.file)
    print("\n".join(lines), file=sys.stdout if status == 0 else sys.stderr)
    return status


def _check_vehicle(args: argparse.Namespace) -> int:
    from companion.service.config_check import check_vehicle_config

    status, lines = check_vehicle_config(args.config)
    print("\n".join(lines), file=sys.stdout if status == 0 else sys.stderr)
    return status


def _check_link(args: argparse.Namespace) -> int:
    from companion.service.link_check import check_link

    try:
        status, lines = check_link(args.config, args.seconds)
    except KeyboardInterrupt:
        print("companion check-link: interrupted", file=sys.stderr)
        return 130
    print("\n".join(lines), file=sys.stdout if status == 0 else sys.stderr)
    return status


def _identify(args: argparse.Namespace) -> int:
    from companion.service.identify_log import identify_log

    status, lines = identify_log(args.log, args.config, args.out, partial=args.partial)
    print("\n".join(lines), file=sys.stdout if status == 0 else sys.stderr)
    return status


def _command(args: argparse.Namespace) -> int:

    from companion.io.command_words import command_from_words
    from companion.service.command_socket import default_socket, send_command

    try:
        obj = command_from_words(args.words, args.force)
    except ValueError as exc:  # a CommandError or ConfigError (a bad trajectory file) too
        print(f"companion command: {exc}", file=sys.stderr)
        return 2
    name = obj["cmd"]
    path = args.socket or default_socket()
    try:
        reply = send_command(obj, path, args.timeout)
    except TimeoutError:
        print(f"companion command: no reply from {path} in {args.timeout} s", file=sys.stderr)
        return 1
    except (OSError, ValueError) as exc:
        print(f"companion command: {exc}", file=sys.stderr)
        return 1
    print(json.dumps(reply) if args.json else reply.get("message", reply))
    if not args.json and name == "status":
        print(json.dumps({k: v for k, v in reply.items() if k not in ("ok", "message")}))
    return 0 if reply.get("ok") else 1


def _bool_flag(p: argparse.ArgumentParser, name: str, help: str) -> None:
    p.add_argument(f"--{name}", dest=name.replace("-", "_"), action=argparse.BooleanOptionalAction,
                   default=None, help=help)  # fmt: skip


def _add_run(sub) -> None:
    p = sub.add_parser(
        "run", help="the flight service (MAVLink or PX4 uXRCE-DDS to the autopilot, 50 Hz loop)"
    )
    p.add_argument("--config", help="service configuration (TOML); flags override its keys")
    p.add_argument("--autopilot", choices=("mavlink", "px4-dds"), help="autopilot.backend")
    p.add_argument("--px4-version", choices=PX4_VERSIONS,
                   help="autopilot.px4_version")  # fmt: skip
    p.add_argument("--dds-domain-id", type=int, help="autopilot.domain_id (px4-dds)")
    p.add_argument("--dds-namespace", help="autopilot.namespace (px4-dds)")
    p.add_argument("--url", help="link.url: udpin:HOST:PORT, udpout:HOST:PORT or a serial device")
    p.add_argument("--baud", type=int, help="link.baud (serial)")
    p.add_argument("--clock", choices=("realtime", "lockstep"), help="link.clock")
    p.add_argument("--mocap-listen", help="mocap.listen HOST:PORT")
    _bool_flag(p, "commands", "commands.enabled: serve the local command socket")
    p.add_argument("--commands-socket", help="commands.socket (path of the command socket)")
    p.add_argument("--log-dir", help="logging.directory")
    p.add_argument("--log-level", choices=("debug", "info", "warning", "error"))
    p.add_argument("--run-id", help="names the log files (default: date-time-pid)")
    _bool_flag(p, "auto-offboard", "sequence.auto_offboard")
    _bool_flag(p, "auto-arm", "sequence.auto_arm")
    _bool_flag(p, "auto-takeoff", "sequence.auto_takeoff")
    _bool_flag(p, "exit-when-landed", "sequence.exit_when_landed")
    p.add_argument("--adapt-after", type=float, help="sequence.adapt_after (s after take-off)")
    p.add_argument("--land-after", type=float, help="sequence.land_after (s after take-off)")
    p.set_defaults(func=_run)


def _reply_timeout(text: str) -> float:
    """``--timeout``: seconds in (0, 60]; argparse names the flag on a refusal."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not (0.0 < value <= 60.0):  # also NaN
        raise argparse.ArgumentTypeError(f"must be in (0, 60] s, got {text}")
    return value


def _add_command(sub) -> None:
    p = sub.add_parser(
        "command",
        help="send a runtime command to a running service",
        description="land | disarm [--force] | adapt on|off | setpoint X Y Z | takeoff [Z] | "
        "trajectory NAME [KEY=VALUE ...] | reset-adaptation | status.  Through the service's "
        "command socket (commands.enabled): as root, as the service's user or as a member of "
        "commands.group.",
    )
    p.add_argument("words", nargs="+", help="the command and its arguments")
    p.add_argument("--socket", help="the service's command socket (default: "
                   "$RUNTIME_DIRECTORY/commands.sock, else /run/adaptive-companion/commands.sock "
                   "if it exists, else ./commands.sock)")  # fmt: skip
    p.add_argument("--force", action="store_true",
                   help="disarm even in the air: the vehicle falls (use land)")  # fmt: skip
    p.add_argument("--timeout", type=_reply_timeout, default=2.0,
                   help="s to wait for the reply, in (0, 60] (default 2)")  # fmt: skip
    p.add_argument("--json", action="store_true", help="print the whole reply as JSON")
    p.set_defaults(func=_command)


#: the entry-point groups through which the lab tools add their commands to ``companion`` and
#: ``sitl`` (pyproject.toml): data, not an import, so the product never imports the lab
def add_lab_commands(sub: Any, group: str) -> None:
    """Add the subcommands registered under entry-point ``group``: each entry is a function
    taking the subparsers; one that cannot be loaded (the lab not installed) is left out."""
    from importlib.metadata import entry_points

    for ep in sorted(entry_points(group=group), key=lambda e: e.name):
        try:
            add = ep.load()
        except ImportError:
            continue
        add(sub)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="companion", description="Adaptive flight companion.")
    sub = parser.add_subparsers(dest="command", required=True)
    _add_run(sub)
    p = sub.add_parser("check-config", help="validate a configuration file (exit 0 or 2)")
    p.add_argument("file", help="the service configuration (TOML)")
    p.set_defaults(func=_check_config)
    p = sub.add_parser(
        "check-vehicle",
        help="check the configured rotor layout before a first flight (exit 0 or 2)",
    )
    p.add_argument("--config", help="the service configuration (TOML); default: the defaults")
    p.set_defaults(func=_check_vehicle)
    p = sub.add_parser(
        "check-link",
        help="watch the autopilot and the mocap for a few seconds, commanding nothing "
        "(exit 0 or 2)",
    )
    p.add_argument("--config", help="the service configuration (TOML); default: the defaults")
    p.add_argument("--seconds", type=float, help="how long to watch (default 5)")
    p.set_defaults(func=_check_link)
    p = sub.add_parser(
        "identify",
        help="identify A from a flight log (PX4 .ulg, the state log .jsonl or a MAVLink .tlog) "
        "into a model file",
    )
    p.add_argument(
        "log",
        help="a PX4 ULog (.ulg), a companion state log (.jsonl) or a MAVLink telemetry log "
        "(.tlog: ATTITUDE, motor outputs as SET_ACTUATOR_CONTROL_TARGET, ACTUATOR_OUTPUT_STATUS "
        "or SERVO_OUTPUT_RAW, and LOCAL_POSITION_NED, ATT_POS_MOCAP or "
        "VISION_POSITION_ESTIMATE; the companion's own tlog lacks the height by default)",
    )
    p.add_argument("--config", help="the service configuration (its estimate is the prior)")
    p.add_argument(
        "--out", default="model.json", help="the model file to write ([model] path, load_on_start)"
    )
    p.add_argument(
        "--partial", action="store_true", help="keep A_hat_0's row for an axis not excited"
    )
    p.set_defaults(func=_identify)
    _add_command(sub)
    add_lab_commands(sub, "adaptive_flight.companion_commands")
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    return quiet_when_closed(lambda: run_command(build_parser(), argv))  # ... | head -1


if __name__ == "__main__":
    sys.exit(main())
