"""``companion check-config FILE``: validate a configuration file and summarize it.

Only validation: nothing is opened but the file itself (and, when signing is on, the key it
names is looked at so a missing key shows up before the flight; that is a warning, since the
systemd credential exists only inside the service).  Exit status 0 when valid, 2 with the
error -- which names the key and the allowed range or type -- when not.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from companion.adaptive import AdaptiveController
from companion.dynamic_matrix import nominal_matrix
from companion.errors import ConfigError
from companion.service_config import ServiceConfig, load_service_config

LAYOUTS = {4: "quadrotor", 6: "hexarotor", 8: "octorotor"}


def summary(cfg: ServiceConfig) -> list[str]:
    """Human-readable lines describing what the configuration will fly."""
    est, ctl = cfg.estimate, cfg.control
    a0 = nominal_matrix(est)
    AdaptiveController(a0, ctl.gains, ctl.robustness, ctl.rate_hz)  # refuses a singular A_hat_0
    cond = float(np.linalg.cond(a0 / np.abs(a0).max(axis=1, keepdims=True)))
    n = est.n_rotors
    sign = cfg.signing
    signing = "off"
    if sign.enabled:
        source = sign.key_file or f"credential {sign.credential_name!r}"
        signing = f"on (key from {source}, format {sign.key_format}, link id {sign.link_id})"
    lines = [
        f"vehicle estimate: {n} rotors ({LAYOUTS.get(n, 'multirotor')}), mass {est.mass} kg, "
        f"cond(row-scaled A_hat_0) = {cond:.2f}",
        f"control: {ctl.rate_hz:g} Hz, K = {list(ctl.gains.k)}, Lambda = {list(ctl.gains.lam)}, "
        f"lateral kp = {ctl.lateral.kp}, kd = {ctl.lateral.kd}, "
        f"tilt_max = {math.degrees(ctl.lateral.tilt_max):.1f} deg",
        f"robustness: projection {'on' if ctl.robustness.projection else 'off'}, "
        f"condition guard {'on' if ctl.robustness.condition_guard else 'off'} "
        f"(max {ctl.robustness.max_condition:g}), leakage {ctl.robustness.leakage.value}",
        f"mission: take-off to {cfg.mission.takeoff_altitude} m, ceiling "
        f"{cfg.mission.max_altitude} m",
        f"link: {cfg.link.url} (baud {cfg.link.baud}, clock {cfg.link.clock}), "
        f"mocap on {cfg.mocap.listen}",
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


def signing_warning(cfg: ServiceConfig) -> str | None:
    """A warning if signing is on but its key cannot be read from here."""
    if not cfg.signing.enabled:
        return None
    from companion.signing import load_key

    try:
        load_key(cfg.signing)
    except ConfigError as exc:
        return f"warning: {exc}"
    return None


def check_config(path: str | Path) -> tuple[int, list[str]]:
    """(exit status, lines to print) for ``companion check-config``."""
    try:
        cfg = load_service_config(path)
        lines = [f"OK: {path}", *("  " + line for line in summary(cfg))]
    except ConfigError as exc:
        return 2, [f"companion: configuration error in {path}: {exc}"]
    warning = signing_warning(cfg)
    if warning:
        lines.append("  " + warning)
    return 0, lines
