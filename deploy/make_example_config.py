#!/usr/bin/env python3
"""Write deploy/companion.example.toml from the configuration dataclasses.

    python deploy/make_example_config.py > deploy/companion.example.toml

Every key of :class:`companion.service.config.ServiceConfig` is written with its default value
and a comment: the text in :data:`DESCRIPTIONS`, else the field's trailing ``# comment`` in the
source.  The few values in :data:`EXAMPLE_VALUES` differ from the defaults (a real vehicle on a
serial port instead of the SITL on loopback); each says so and names the default.
``tests/test_deploy.py`` checks that the file is current, covers every key, and loads to the
defaults except for :data:`EXAMPLE_VALUES`.
"""

from __future__ import annotations

import dataclasses
import inspect
import json
import re
import sys
from enum import Enum
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from companion.service.config import ServiceConfig  # noqa: E402

#: Values the example sets for a vehicle on TELEM2 with a mocap relay on the ground network.
EXAMPLE_VALUES: dict[str, Any] = {
    "link.url": "/dev/serial0",
    "mocap.listen": "0.0.0.0:14600",
    "mocap.allowed_sources": ("192.168.1.10",),
    "scheduling.realtime_priority": 50,
}

SECTIONS = {
    "estimate": "The crude prior knowledge of the vehicle (paper Sec. II-C, eq. 4), body FLU, "
    "metres from the assumed centre of mass.",
    "control": "The adaptive law (eq. 6) and the lateral PD (Sec. III-C).",
    "control.gains": "K and Lambda of eq. 6 per axis [z, phi, theta, psi]; Lambda = lam / |u_h|^2 "
    "with u_h the hover command of the current estimate (docs/vehicle-bring-up.md): time "
    "constant ~ K / lam s on any vehicle and from any crude estimate; keep lam < 0.5 K^2.",
    "control.robustness": "What a real vehicle needs beyond the proof: limits, projection, "
    "conditioning guard, dead-zone, leakage, gain schedule.",
    "control.lateral": "Position PD -> attitude set-points; kp and kd must stay below the "
    "attitude gains.",
    "control.tracking": "The trajectory-grade outer loop instead of the lateral PD "
    "(docs/campaign.md); each part switchable.",
    "control.shadow": "Shadow mode (control.mode = 'shadow', docs/vehicle-bring-up.md): A "
    "identified from the autopilot's own motor outputs while it flies (MAVLink: outputs, "
    "output_rate_hz; px4-dds: actuator_outputs).",
    "mission": "Where to fly and how fast the set-points move (m, m/s, world z up).",
    "failsafe": "Stale-sensor behaviour of the flight core (s, m/s).",
    "spinup": "The lift-off check run from every take-off (docs/vehicle-bring-up.md, 'The "
    "lift-off check'): motors stopped and disarmed when the vehicle's response says the layout "
    "is wrong.",
    "autopilot": "Which autopilot backend: MAVLink (PX4 v1.13, the SITL) or PX4 uXRCE-DDS "
    "(v1.15 to v1.17, docs/px4-dds.md).",
    "link": "The MAVLink link to the autopilot (TELEM2 at 921600 on a Pixhawk).",
    "mocap": "Motion-capture input: ATT_POS_MOCAP / VISION_POSITION_ESTIMATE over UDP.",
    "sequence": "What the service does by itself once the link is up (deploy/README.md, "
    "'Restarts').",
    "commands": "Local command interface: a Unix socket, 0660, for root, the service's user and "
    "commands.group (deploy/README.md, 'Commands').",
    "telemetry": "Zenoh telemetry to the ground station (docs/telemetry.md).",
    "logging": "Logs under the state directory (/var/lib/adaptive-companion under systemd).",
    "model": "The learned A_hat kept between flights.",
    "signing": "MAVLink 2 signing on the autopilot link (deploy/README.md, 'Signing').",
    "scheduling": "The control loop's thread on SCHED_FIFO (deploy/README.md, 'Real-time "
    "scheduling'); the unit's LimitRTPRIO=50 allows up to 50.",
    "debug": "Test-only switches: keep them off on a vehicle.",
}

DESCRIPTIONS = {
    "estimate.positions": "[x, y] of each rotor (m, x forward, y left), in PX4's motor order "
    "(here PX4's Quadrotor X with 0.18 m arms); instead of positions and spins: airframe = "
    "'quad_x', 'quad_plus', 'hexa_x', 'hexa_plus', 'octo_x', 'octo_plus' or 'paper' with arm = "
    "METRES, or px4_rotors = [[CA_ROTORn_PX, CA_ROTORn_PY, CA_ROTORn_KM], ...]; check with: "
    "companion check-vehicle --config FILE",
    "estimate.spins": "'cw' or 'ccw' per rotor, same order (PX4: KM > 0 is 'ccw')",
    "estimate.mass": "kg, estimated total mass",
    "estimate.gamma": "estimated airframe-to-rotor-unit mass ratio",
    "estimate.k": "thrust coefficient N/(rad/s)^2 (data sheet)",
    "estimate.b": "drag torque coefficient N m/(rad/s)^2 (data sheet)",
    "estimate.omega_max": "rad/s at command 1.0",
    "control.rate_hz": "control loop rate, 1..1000 Hz",
    "control.yaw_source": "'integrated' (gyro, drift-free start at 0) or 'attitude' (ATTITUDE.yaw)",
    "control.adapt_from_start": "adapt from take-off instead of on command / sequence.adapt_after",
    "control.mode": "'offboard' flies the vehicle; 'shadow' never requests OFFBOARD, never arms, "
    "sends no motor command, and identifies A while the autopilot flies (saved to [model] path)",
    "control.shadow.outputs": "'actuator_output_status' or 'servo_output_raw': the MAVLink "
    "message of the autopilot's motor outputs (PWM on PX4 v1.13)",
    "control.shadow.output_rate_hz": "Hz the outputs are requested at, 1..500",
    "control.shadow.pwm_min": "us of motor command 0 (PX4 PWM_MAIN_MINn), < pwm_max",
    "control.shadow.pwm_max": "us of motor command 1 (PX4 PWM_MAIN_MAXn), <= 3000",
    "control.shadow.identify_interval": "s between identifications, 0.5..600",
    "control.shadow.buffer_seconds": "s of samples kept (the newest), min_seconds..600",
    "control.shadow.motor_tau": "s, the motor lag the commands are delayed by, 0..0.5",
    "control.shadow.min_seconds": "s airborne before an identification, >= 1",
    "control.gains.k": "K, all > 0",
    "control.gains.lam": "lam, Lambda per unit hover command, 1/s^2, all > 0",
    "control.gains.lam_scale": "whose hover command lam is per unit of: 'estimate' (the current "
    "A_hat's) or 'nominal' (A_hat_0's: eq. 6's constant Lambda, as the paper's experiment flies)",
    "control.robustness.c_min": "lowest motor command while flying, 0 <= c_min < c_max",
    "control.robustness.c_max": "highest motor command, <= 1",
    "control.robustness.projection": "keep every A_hat entry in a box around A_hat_0",
    "control.robustness.projection_ratio": "[low, high] factor of each nominal entry, "
    "0 < low < 1 < high",
    "control.robustness.projection_zero_band": "band for near-zero nominal entries, fraction "
    "of the row scale, 0..1",
    "control.robustness.condition_guard": "refuse an update that makes A_hat ill-conditioned",
    "control.robustness.max_condition": "largest allowed Frobenius cond(A_hat_0^+ A_hat), > 1",
    "control.robustness.dead_zone": "no adaptation while 1/2 s^T s is below this, >= 0",
    "control.robustness.leakage": "'none', 'sigma' or 'e' (e-modification)",
    "control.robustness.sigma": "leakage gain toward A_hat_0, >= 0",
    "control.robustness.tilt_compensation": "divide the thrust command by cos(phi) cos(theta)",
    "control.robustness.min_tilt_cos": "lower bound of that cosine, (0, 1]",
    "control.robustness.regressor_tau": (
        "s: low-pass of u in the update (removes the noise bias that shrinks A_hat); 0 = paper"
    ),
    "control.robustness.desaturate_collective": (
        "a rotor above its limit lowers the collective first, keeping the torques (as PX4)"
    ),
    "control.robustness.gain_schedule": (
        "scale Lambda by rho in [schedule_min, schedule_max] from the low-passed s: "
        "full gain on a real error, a fraction on noise; false = eq. 6's constant Lambda"
    ),
    "control.robustness.schedule_tau": "s: low-pass of s the schedule reads, > 0",
    "control.robustness.schedule_min": "rho at the noise floor, (0, 1]",
    "control.robustness.schedule_max": "rho of a transient, >= 1; keep schedule_max * lam < k^2",
    "control.robustness.schedule_s_ref": (
        "[z m/s, phi, theta, psi rad/s]: low-passed |s| where rho reaches 1, all > 0"
    ),
    "control.robustness.schedule_off_while_moving": (
        "rho = 1 while the horizontal reference moves (trajectory, set-point change) and 1 s after"
    ),
    "control.robustness.torque_bias": (
        "disturbance estimate: A_hat u = v - d_hat, d_hat' = Gamma s; false = eq. 6"
    ),
    "control.robustness.bias_gain": (
        "Gamma [z, phi, theta, psi], 1/s^2, >= 0; lam + Gamma <= 0.4 k^2 on every axis"
    ),
    "control.robustness.bias_max": "[z m/s^2, phi, theta, psi rad/s^2]: box of d_hat, >= 0",
    "control.lateral.kp": "1/s^2, below every attitude gain",
    "control.lateral.kd": "1/s, below every attitude gain",
    "control.lateral.tilt_max": "rad, largest commanded tilt, (0, 60 deg)",
    "control.lateral.full_form": "false: hover approximation T = m g (the paper's formulas)",
    "mission.takeoff_altitude": "m, in (0, max_altitude]",
    "mission.x": "m, hover point x (world, north after the frame change)",
    "mission.y": "m, hover point y",
    "mission.climb_rate": "m/s, > 0",
    "mission.descent_rate": "m/s, > 0",
    "mission.horizontal_speed": "m/s, > 0",
    "mission.reference_omega": "rad/s, bandwidth of the reference filter, > 0",
    "mission.reference_accel": "m/s^2, reference acceleration limit, > 0",
    "mission.airborne_altitude": "m, above this the vehicle counts as airborne",
    "mission.touchdown_altitude": "m, below this (and airborne_altitude) it has touched down",
    "mission.max_altitude": "m, set-points and take-off altitudes above are refused",
    "mission.arena_x": "m, [low, high] of x any set-point (command or trajectory) may give",
    "mission.arena_y": "m, [low, high] of y any set-point (command or trajectory) may give",
    "failsafe.mocap_timeout": "s without mocap before the blind descent",
    "spinup.enabled": "run the check from every take-off (off only for a rig without physics)",
    "spinup.ground_tilt_max": "rad of roll or pitch before lift-off that stops the take-off",
    "spinup.tilt_max": "rad of roll or pitch within the window after lift-off that stops it",
    "spinup.rate_max": "rad/s about any axis from the take-off command to the window's end",
    "spinup.lift_height": "m of climb above the take-off point that counts as lift-off",
    "spinup.liftoff_timeout": "s from the take-off command to lift-off before the motors stop",
    "spinup.every": "cycles between two verdicts of the sign test",
    "spinup.window": "s of flight after lift-off the sign test reads",
    "spinup.min_samples": "cycles after lift-off before the sign test may fail (>= 4)",
    "spinup.motor_tau": "s, the motor lag applied to the commands",
    "spinup.min_t_stat": "standard errors below zero a measured / predicted ratio must be to fail",
    "spinup.min_excitation": "rad/s of predicted rate change below which an axis is not judged",
    "spinup.hint_residual_ratio": "a passing check still names a single spin or order fault "
    "that leaves less than this fraction of the layout's residual (a hint, not a failure)",
    "failsafe.attitude_timeout": "s without ATTITUDE before the set-point stream stops "
    "(the autopilot's offboard-loss failsafe then acts)",
    "failsafe.blind_descent_rate": "m/s, descent rate without mocap",
    "failsafe.blind_descent_accel": "m/s^2, to reach that rate",
    "failsafe.blind_margin": "s of extra descent after the dead-reckoned ground",
    "failsafe.fence": "land where the vehicle is once it is past the fence (the mission's "
    "arena and max_altitude, widened by fence_margin) in take-off or hold",
    "failsafe.fence_margin": "m the fence extends past arena_x, arena_y and max_altitude",
    "failsafe.battery": "land when the autopilot says the battery is critical or worse (PX4's "
    "BAT_CRIT_THR), and refuse a take-off then",
    "failsafe.tumble": "stop the motors and disarm (forced) once the vehicle has tilted past "
    "tumble_tilt for tumble_time in flight: it is lost",
    "failsafe.tumble_tilt": "rad from level (60 deg); at least 10 deg above the outer loop's "
    "tilt_max",
    "failsafe.tumble_time": "s past tumble_tilt before the motors stop",
    "failsafe.ground_contact": "stop the motors and disarm (forced) once the vehicle has been "
    "below 10 cm, the reference well above it, for ground_contact_time in hold or in a take-off "
    "it rose 10 cm in: it came down without landing (still, near its hold's offset: it has "
    "landed); a fall in a landing is a crash too",
    "failsafe.ground_contact_time": "s on the ground in hold before the motors stop",
    "autopilot.backend": "'mavlink' (the [link] table) or 'px4-dds' (PX4 v1.15 and later: "
    "MAVLink cannot command motors there)",
    "autopilot.px4_version": "'1.13', '1.15', '1.16', '1.17' or 'auto' (1.13 for mavlink, 1.16 for "
    "px4-dds)",
    "autopilot.namespace": "px4-dds: PX4's uxrce_dds_client namespace (-n); empty: none",
    "autopilot.domain_id": "px4-dds: DDS domain id, PX4's UXRCE_DDS_DOM_ID, 0..232",
    "autopilot.link_timeout": "px4-dds: s without any sample of PX4 before the link counts as "
    "lost (4x this without vehicle_status)",
    "autopilot.forward_mocap": "px4-dds: each accepted mocap position to PX4's EKF2 as "
    "vehicle_visual_odometry (used with EKF2_EV_CTRL; docs/px4-dds.md); mavlink: not forwarded",
    "autopilot.forward_mocap_rate": "px4-dds: Hz of sample time, at most, of those positions "
    "(1..500; not above the mocap rate)",
    "autopilot.mocap_position_std": "px4-dds: m, 1 sigma of each coordinate sent as its "
    "variance; 0: not given (PX4 then uses EKF2_EVP_NOISE)",
    "link.url": "pymavlink URL: udpin:HOST:PORT, udpout:HOST:PORT or a serial device",
    "link.baud": "serial baud rate (921600 on TELEM2)",
    "link.system_id": "our MAVLink system id, 0..255",
    "link.target_system": "the autopilot's system id",
    "link.target_component": "the autopilot's component id (1: MAV_COMP_ID_AUTOPILOT1)",
    "link.clock": "'realtime' (a vehicle) or 'lockstep' (sitl serve --clock lockstep)",
    "link.heartbeat_timeout": "s without a valid frame from the autopilot before the link "
    "counts as lost (4x this without a HEARTBEAT)",
    "link.attitude_rate_hz": "ATTITUDE rate requested with MAV_CMD_SET_MESSAGE_INTERVAL",
    "link.reconnect_interval": "s between reconnection attempts",
    "mocap.listen": "HOST:PORT to bind",
    "mocap.allowed_sources": "source addresses accepted; anything else is dropped",
    "sequence.auto_arm": "arm once in OFFBOARD; false: the pilot or a takeoff command arms",
    "sequence.auto_takeoff": "take off once OFFBOARD and armed; false: on a takeoff command",
    "sequence.run_state": "relative: under the state directory; after an unclean end of the "
    "previous run the next start waits on the ground for a takeoff command",
    "commands.enabled": "serve the local command socket (companion command ...)",
    "commands.socket": "relative: under the runtime directory (/run/adaptive-companion)",
    "commands.group": "the socket's group: its members may command; empty: the service's own",
    "telemetry.enabled": "publish telemetry over Zenoh",
    "telemetry.vehicle_id": "key chunk naming this vehicle",
    "telemetry.prefix": "first key chunk of every key expression",
    "telemetry.mode": "'peer' or 'client' (then connect to a router)",
    "telemetry.listen": "Zenoh endpoints to listen on",
    "telemetry.connect": "Zenoh endpoints to connect to",
    "telemetry.commands_enabled": "accept ground commands through the queryable",
    "telemetry.auth_user": "usrpwd user name of this vehicle",
    "telemetry.auth_password_file": "file holding this vehicle's password",
    "telemetry.auth_dictionary_file": "file of user:password lines this vehicle accepts",
    "telemetry.command_users": "users allowed to send commands",
    "telemetry.command_cert_common_names": "TLS certificate CNs allowed to send commands",
    "telemetry.tls_root_ca": "CA certificate file for tls/ endpoints",
    "telemetry.tls_cert": "this vehicle's certificate file",
    "telemetry.tls_key": "its private key file",
    "telemetry.tls_mtls": "require client certificates (mutual TLS)",
    "logging.directory": "relative: under the state directory",
    "logging.tlog": "write the MAVLink telemetry log (.tlog)",
    "logging.state_log": "write the per-cycle controller state log",
    "logging.format": "state log format: 'jsonl' (loses at most a line on a crash) or 'mcap' "
    "(Foxglove / PlotJuggler; loses up to a chunk, ~2 s)",
    "logging.level": "'debug', 'info', 'warning' or 'error'",
    "logging.max_total_mb": "MB all log files together may use (oldest deleted first)",
    "logging.max_file_mb": "MB at which a log file is closed and a new one started",
    "logging.keep": "at most this many log files, 2..100000",
    "model.path": "relative: under the state directory",
    "model.load_on_start": "start from the saved A_hat (refused -> A_hat_0, with a message)",
    "model.save": "save A_hat at the end of each flight",
    "model.save_interval_s": "also every this many s while it changes; 0: only at the end",
    "signing.enabled": "sign every message to the autopilot",
    "signing.key_file": "key file; empty: the systemd credential below",
    "signing.credential_name": "LoadCredential= name ($CREDENTIALS_DIRECTORY/<name>)",
    "signing.key_format": "'auto', 'raw' (32 bytes), 'hex' (64 digits) or 'passphrase' "
    "(SHA-256, as MAVProxy)",
    "signing.link_id": "MAVLink signing link id, 0..255",
    "signing.allow_unsigned_in": "accept unsigned autopilot messages the link does not act on "
    "(tlog only); HEARTBEAT, ATTITUDE, COMMAND_ACK are never accepted unsigned",
    "debug.allow_fault_injection": "SIGUSR1 hangs the control loop (watchdog test). NEVER on a "
    "vehicle",
    "debug.hang_s": "s the loop hangs after SIGUSR1",
}


def source_comments(cls: type) -> dict[str, str]:
    """Field comments in the dataclass source, by field name: a trailing ``# comment`` or a
    ``#:`` block above the field."""
    out: dict[str, str] = {}
    block: list[str] = []
    for line in inspect.getsource(cls).splitlines():
        doc = re.match(r"\s+#:\s?(.*)$", line)
        if doc:
            block.append(doc.group(1).strip())
            continue
        field_match = re.match(r"\s+(\w+):[^#]*=[^#]*?(?:#\s*(.+))?$", line)
        if field_match:
            text = field_match.group(2) or " ".join(block)
            if text:
                out[field_match.group(1)] = text.strip()
        block = []
    return out


def toml_value(v: Any) -> str:
    if isinstance(v, Enum):
        v = v.value
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int | float):
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, tuple | list):
        return "[" + ", ".join(toml_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {v!r} as TOML")


def describe(key: str, name: str, cls: type) -> str:
    text = DESCRIPTIONS.get(key) or source_comments(cls).get(name)
    if not text:
        raise KeyError(f"no description for configuration key {key!r}: add it to DESCRIPTIONS")
    return text


def table_lines(obj: Any, path: str) -> list[str]:
    lines = ["", f"# {SECTIONS.get(path, '')}".rstrip(), f"[{path}]"]
    subtables = []
    for f in dataclasses.fields(obj):
        key = f"{path}.{f.name}"
        value = getattr(obj, f.name)
        if dataclasses.is_dataclass(value):
            subtables.append((value, key))
            continue
        comment = describe(key, f.name, type(obj))
        if key in EXAMPLE_VALUES:
            comment += f"  (example value; default: {toml_value(value)})"
            value = EXAMPLE_VALUES[key]
        lines.append(f"# {comment}")
        lines.append(f"{f.name} = {toml_value(value)}")
    for value, key in subtables:
        lines.extend(table_lines(value, key))
    return lines


def example_config() -> str:
    """The text of companion.example.toml."""
    head = [
        "# adaptive-companion configuration: every key, with its default value.",
        "# Generated by deploy/make_example_config.py; check with: companion check-config FILE",
        "# Values marked 'example value' differ from the defaults (the defaults fly the SITL).",
        "# A file gives only what differs, except [estimate]: given at all, it is given whole.",
    ]
    cfg = ServiceConfig()
    body = []
    for f in dataclasses.fields(cfg):
        body.extend(table_lines(getattr(cfg, f.name), f.name))
    return "\n".join(head + body) + "\n"


if __name__ == "__main__":
    sys.stdout.write(example_config())
