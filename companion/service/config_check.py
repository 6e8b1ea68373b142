"""What ``companion run`` checks before it flies, ``companion check-config FILE`` and
``companion check-vehicle [--config FILE]``.

:func:`checked_config` is the one check both commands call: the file's form and every key
(:func:`~companion.service.config.service_config_from_mapping`), the numeric sanity of the
vehicle estimate (A_hat_0 of eq. 4 finite, the rotors able to lift the estimated mass, the
adaptive law accepting it) and of its layout
(:func:`~companion.core.vehicle_check.check_vehicle`: full rank, yaw balanced, thrust-to-weight
in range, a level hover within reach), every file the configuration names (telemetry secrets
and certificates readable, the signing key readable and well-formed: a systemd credential is
there only inside the unit, where ``ExecStartPre=`` runs the check too), the command
socket's group, the link's address (its host resolves and, where the link listens, is an
address of this machine), the mocap addresses (the sources resolve, ``listen`` is an address
of this machine), the telemetry's endpoints (ports in range, hosts resolve, ``listen`` hosts
are addresses of this machine; a ``listen`` port taken now is a warning), the log directory
(writable, or creatable) and the run-state and model files (writable, or creatable, and not
directories).  Any problem is one :class:`~companion.core.errors.ConfigError` naming the key
or the file; :func:`error_line` makes it the single line both commands print.  Exit status 0
when valid, 2 when not.
"""

from __future__ import annotations

import math
import os
import socket
import stat
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from companion.core.adaptive import AdaptiveController
from companion.core.dynamic_matrix import nominal_matrix
from companion.core.errors import ConfigError
from companion.core.vehicle_check import (
    check_vehicle,
    layout_lines,
    thrust_to_weight,
    thrust_to_weight_problem,
)
from companion.io.files import load_toml
from companion.io.instance import port_in_use
from companion.service.config import ServiceConfig, service_config_from_mapping
from companion.telemetry.config import TelemetryConfig, endpoint_address

LAYOUTS = {4: "quadrotor", 6: "hexarotor", 8: "octorotor"}


def _yes(flag: bool) -> str:
    return "yes" if flag else "no"


def _autopilot(cfg: ServiceConfig) -> str:
    a = cfg.autopilot
    if a.backend == "mavlink":
        link = cfg.link
        return f"MAVLink, PX4 {a.release}, {link.url} (baud {link.baud}, clock {link.clock})"
    ns = a.namespace.strip("/") or "none"
    return f"PX4 {a.release} over uXRCE-DDS, domain {a.domain_id}, namespace {ns}"


def _failsafes(cfg: ServiceConfig) -> str:
    fs = cfg.failsafe
    fence = f"fence {fs.fence_margin:g} m past the arena" if fs.fence else "fence OFF"
    tumble = (f"tumble past {math.degrees(fs.tumble_tilt):.0f} deg for {fs.tumble_time:g} s"
              if fs.tumble else "tumble OFF")  # fmt: skip
    ground = (f"ground contact for {fs.ground_contact_time:g} s" if fs.ground_contact
              else "ground contact OFF")  # fmt: skip
    battery = "battery (lands at critical)" if fs.battery else "battery OFF"
    return (
        f"mocap {fs.mocap_timeout:g} s, attitude {fs.attitude_timeout:g} s, {fence}, "
        f"{tumble}, {ground}, {battery}"
    )


def _telemetry(tm: TelemetryConfig) -> str:
    if not tm.enabled:
        return "off"
    where = ", ".join([*(f"listen {e}" for e in tm.listen), *(f"connect {e}" for e in tm.connect)])
    auth = " and ".join(a for a, on in (("usrpwd", tm.usrpwd), ("mutual TLS", tm.tls_mtls)) if on)
    commands = "on" if tm.commands_enabled else "off"
    return (f"{tm.prefix}/{tm.vehicle_id}/*, Zenoh {tm.mode}, {where}, authentication "
            f"{auth or 'none'}, ground commands {commands}")  # fmt: skip


def summary(cfg: ServiceConfig) -> list[str]:
    """Human-readable lines describing what the configuration will fly."""
    est, ctl = cfg.estimate, cfg.control
    a0 = nominal_matrix(est)  # checked by check_estimate
    cond = float(np.linalg.cond(a0 / np.abs(a0).max(axis=1, keepdims=True)))
    n = est.n_rotors
    sign = cfg.signing
    signing = "off"
    if sign.enabled:
        source = sign.key_file or f"credential {sign.credential_name!r}"
        signing = f"on (key from {source}, format {sign.key_format}, link id {sign.link_id})"
    sq, cm = cfg.sequence, cfg.commands
    commands = "off"
    if cm.enabled:
        commands = f"socket {cm.socket}, mode 0660, group {cm.group or 'of the service'}"
    lines = [
        f"vehicle estimate: {n} rotors ({LAYOUTS.get(n, 'multirotor')}), mass {est.mass} kg, "
        f"cond(row-scaled A_hat_0) = {cond:.2f}",
        f"control: {ctl.rate_hz:g} Hz, K = {list(ctl.gains.k)}, "
        f"lam = {list(ctl.gains.lam)} (per unit of the {ctl.gains.lam_scale.value} hover "
        "command), "
        f"lateral kp = {ctl.lateral.kp}, kd = {ctl.lateral.kd}, "
        f"tilt_max = {math.degrees(ctl.lateral.tilt_max):.1f} deg",
        f"robustness: projection {'on' if ctl.robustness.projection else 'off'}, "
        f"condition guard {'on' if ctl.robustness.condition_guard else 'off'} "
        f"(max {ctl.robustness.max_condition:g}), leakage {ctl.robustness.leakage.value}",
        f"mission: take-off to {cfg.mission.takeoff_altitude} m, ceiling "
        f"{cfg.mission.max_altitude} m, arena x {list(cfg.mission.arena_x)} m, "
        f"y {list(cfg.mission.arena_y)} m",
        f"sequence: auto OFFBOARD {_yes(sq.auto_offboard)}, auto arm {_yes(sq.auto_arm)}, "
        f"auto take-off {_yes(sq.auto_takeoff)}; run state {sq.run_state} (an unclean end "
        "holds the next start on the ground)",
        f"failsafes: {_failsafes(cfg)}",
        f"commands: {commands}",
        f"telemetry: {_telemetry(cfg.telemetry)}",
        f"autopilot: {_autopilot(cfg)}, mocap on {cfg.mocap.listen}",
        f"signing: {signing}",
        f"logs: {cfg.logging.directory} (tlog {'on' if cfg.logging.tlog else 'off'}, state log "
        f"{'on' if cfg.logging.state_log else 'off'}, within {cfg.logging.max_total_mb:g} MB)",
        f"model: {cfg.model.path}, load on start "
        f"{'yes' if cfg.model.load_on_start else 'no'}, save "
        f"{'yes' if cfg.model.save else 'no'}",
    ]
    if cfg.debug.allow_fault_injection:
        lines.append("WARNING: debug.allow_fault_injection is on (tests only, never on a vehicle)")
    return lines


def check_estimate(cfg: ServiceConfig) -> np.ndarray:
    """A_hat_0 (eq. 4) of the configured estimate, refused unless it is finite, its
    thrust-to-weight N k Omega_max^2 / (m g) is in
    :data:`~companion.core.vehicle_check.THRUST_TO_WEIGHT` (the same line as check-vehicle's)
    and the adaptive law accepts it (conditioning)."""
    est, ctl = cfg.estimate, cfg.control
    with np.errstate(over="raise", invalid="raise", divide="raise"):
        try:
            a0 = nominal_matrix(est)
        except (FloatingPointError, OverflowError, ZeroDivisionError) as exc:
            raise ConfigError("estimate", f"A_hat_0 (eq. 4) overflows ({exc}): check "
                              "positions, mass, k, b and omega_max") from None  # fmt: skip
    weak = thrust_to_weight_problem(est)  # before the law divides by it
    if weak is not None:
        raise ConfigError("estimate", weak)
    try:
        with np.errstate(over="raise", invalid="raise", divide="raise"):
            AdaptiveController(a0, ctl.gains, ctl.robustness, ctl.rate_hz)
    except (np.linalg.LinAlgError, FloatingPointError, ValueError, OverflowError) as exc:
        why = exc.reason if isinstance(exc, ConfigError) else str(exc)
        raise ConfigError("estimate", f"A_hat_0 (eq. 4) is not usable: {why}: check "
                          "positions, mass, gamma, k, b and omega_max") from None  # fmt: skip
    return a0


def check_readable(key: str, value: str) -> None:
    """The file named by configuration key ``key`` is a readable regular file."""
    p = Path(value)
    try:
        st = p.stat()
    except OSError as exc:
        raise ConfigError(key, f"cannot read {value}: {exc.strerror or exc}") from None
    if not stat.S_ISREG(st.st_mode):
        raise ConfigError(key, f"{value} is not a regular file")
    if not os.access(p, os.R_OK):
        raise ConfigError(key, f"cannot read {value}: permission denied")


def check_files(cfg: ServiceConfig) -> None:
    """Every file the configuration names: telemetry secrets and certificates, the signing
    key (read and parsed as the service will), the command socket's group."""
    tm = cfg.telemetry
    if tm.enabled:
        for name in ("auth_password_file", "auth_dictionary_file", "tls_root_ca", "tls_cert",
                     "tls_key"):  # fmt: skip
            if getattr(tm, name):
                check_readable(f"telemetry.{name}", getattr(tm, name))
    if cfg.signing.enabled:
        from companion.mavlink.signing import load_key

        load_key(cfg.signing)
    if cfg.commands.enabled:
        from companion.service.command_socket import group_id

        group_id(cfg.commands.group)


def check_directory(key: str, path: Path) -> None:
    """``path`` (named by ``key``) is a directory this process can write to, or one it can
    create: the nearest existing directory above it is writable."""
    p = path
    try:
        while not p.exists() and p != p.parent:
            p = p.parent
        is_dir = p.is_dir()
    except OSError as exc:
        raise ConfigError(key, f"cannot use {path}: {exc.strerror or exc}") from None
    if not is_dir:
        raise ConfigError(key, f"cannot use {path}: {p} is not a directory")
    if not os.access(p, os.W_OK | os.X_OK):
        raise ConfigError(key, f"cannot use {path}: {p} is not writable")


def check_state_file(key: str, path: Path) -> None:
    """``path`` (named by ``key``) can be written as the service writes its state files
    (:func:`~companion.service.model_store.atomic_write`: a temporary file beside it, then a
    rename): not a directory or other non-file, in a directory that is writable or creatable."""
    try:
        st = path.stat()
    except FileNotFoundError:
        st = None
    except OSError as exc:
        raise ConfigError(key, f"cannot use {path}: {exc.strerror or exc}") from None
    if st is not None and not stat.S_ISREG(st.st_mode):
        what = "a directory" if stat.S_ISDIR(st.st_mode) else "not a regular file"
        raise ConfigError(key, f"cannot write {path}: it is {what}")
    check_directory(key, path.parent)


def check_machine(cfg: ServiceConfig) -> None:
    """What the service's start needs of this machine, without taking anything a running
    companion holds: the link's address (MAVLink: the host resolves and, where it listens, is
    an address here; :func:`~companion.autopilot.mavlink_port.check_link_address`), the mocap
    addresses (:func:`~companion.service.mocap_receiver.check_addresses`:
    the sources resolve, ``listen`` is an address here; its port may be busy), the log
    directory (there and writable, or creatable), the run state and, when it is saved, the
    learned model (files that can be written: :func:`check_state_file`)."""
    from companion.autopilot.mavlink_port import check_link_address
    from companion.io.files import state_path
    from companion.service.mocap_receiver import check_addresses

    if cfg.autopilot.backend == "mavlink":
        check_link_address(cfg.link.url)
    check_addresses(cfg.mocap)
    check_telemetry_addresses(cfg.telemetry)
    check_directory("logging.directory", state_path(cfg.logging.directory))
    check_state_file("sequence.run_state", state_path(cfg.sequence.run_state))
    if cfg.model.save:
        check_state_file("model.path", state_path(cfg.model.path))


def _telemetry_endpoints(tm: TelemetryConfig) -> list[tuple[str, str, str, tuple[str, int]]]:
    """(key, endpoint, protocol, (host, port)) of each IP endpoint of ``[telemetry]``."""
    out = []
    for name in ("listen", "connect") if tm.enabled else ():
        for ep in getattr(tm, name):
            address = endpoint_address(ep, f"telemetry.{name}", listening=name == "listen")
            if address is not None:
                out.append((f"telemetry.{name}", ep, ep.partition("/")[0], address))
    return out


def check_telemetry_addresses(tm: TelemetryConfig) -> None:
    """Every IP endpoint's host resolves and a ``listen`` host is an address of this machine
    (probed on a free port: a running companion may hold the configured one)."""
    for key, ep, _, (host, _port) in _telemetry_endpoints(tm):
        try:
            family, _, _, _, sockaddr = socket.getaddrinfo(host, None)[0]
        except (OSError, UnicodeError) as exc:
            raise ConfigError(key, f"{ep!r}: host {host!r} does not resolve ({exc})") from exc
        if key.endswith("listen"):
            with socket.socket(family, socket.SOCK_STREAM) as probe:
                try:
                    probe.bind((sockaddr[0], 0))
                except OSError as exc:
                    raise ConfigError(key, f"{ep!r}: {host} is not an address of this "
                                      f"machine ({exc.strerror})") from exc  # fmt: skip


def busy_telemetry_ports(tm: TelemetryConfig) -> list[str]:
    """The TCP-based ``listen`` endpoints (tcp, tls, ws) whose port is taken now: by a running
    companion, or by another program (a Zenoh router), when ``companion run`` would start
    without telemetry."""
    busy = []
    for key, ep, proto, (host, port) in _telemetry_endpoints(tm):
        if key.endswith("listen") and proto in ("tcp", "tls", "ws") and port:
            family, _, _, _, sockaddr = socket.getaddrinfo(host, port)[0]
            if port_in_use(sockaddr, socket.SOCK_STREAM, family):
                busy.append(ep)
    return busy


def check_layout_sanity(cfg: ServiceConfig) -> None:
    """The physical sanity of the configured layout (:func:`check_vehicle`: A_hat_0 full rank,
    yaw balanced, thrust-to-weight in range, a level hover within reach); ConfigError
    ``estimate`` with every reason, ``;``-separated."""
    problems = check_vehicle(cfg.estimate)
    if problems:
        raise ConfigError("estimate", "; ".join(problems))


def checked_config(data: Mapping[str, Any]) -> ServiceConfig:
    """The configuration from a TOML mapping, with everything ``companion run`` checks before
    it starts (see the module docstring); ConfigError naming the key or file."""
    cfg = service_config_from_mapping(dict(data))
    check_estimate(cfg)
    check_layout_sanity(cfg)
    check_files(cfg)
    check_machine(cfg)
    return cfg


def check_vehicle_config(path: str | Path | None) -> tuple[int, list[str]]:
    """(exit status, lines to print) for ``companion check-vehicle [--config FILE]``: each
    motor as configured, the preset it matches, then ``OK`` or one line per problem."""
    try:
        cfg = service_config_from_mapping(dict(load_toml(path)) if path is not None else {})
    except ConfigError as exc:
        return 2, [error_line(exc, path)]
    est = cfg.estimate
    lines = [f"vehicle estimate of {path or 'the defaults'}: {est.n_rotors} rotors, "
             f"mass {est.mass:g} kg, thrust-to-weight {thrust_to_weight(est):.2f}",
             *("  " + line for line in layout_lines(est))]  # fmt: skip
    problems = check_vehicle(est)
    if problems:
        return 2, [*lines, *(f"FAIL: {p}" for p in problems)]
    return 0, [*lines, "OK: A_hat_0 full rank, yaw balanced, thrust-to-weight in range, "
               "level hover within reach"]  # fmt: skip


def error_line(exc: ConfigError, path: str | Path | None = None) -> str:
    """The one line both commands print for ``exc`` (any line break in it flattened)."""
    where = f" in {path}" if path is not None and exc.field != str(path) else ""
    text = " ".join(str(exc).split())
    return f"companion: configuration error{where}: {text}"


def check_config(path: str | Path) -> tuple[int, list[str]]:
    """(exit status, lines to print) for ``companion check-config``."""
    try:
        cfg = checked_config(load_toml(path))
        lines = [f"OK: {path}", *("  " + line for line in summary(cfg))]
        lines += [f"  WARNING: telemetry.listen {ep} is in use now: by a running companion, "
                  "or by another program (a Zenoh router?), when companion run would start "
                  "without telemetry" for ep in busy_telemetry_ports(cfg.telemetry)]  # fmt: skip
    except ConfigError as exc:
        return 2, [error_line(exc, path)]
    return 0, lines
