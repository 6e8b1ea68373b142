"""``companion check-link``: what the companion sees of the autopilot and the mocap, before flying.

For ``seconds`` it opens the configured autopilot backend (MAVLink, signed if configured, or
PX4's uXRCE-DDS topics) and the mocap socket as ``companion run`` does, reads everything, and
commands nothing: no set-point, no offboard keep-alive, no mode or arming request (the MAVLink
backend sends the companion's HEARTBEAT and asks for its message rates with
MAV_CMD_SET_MESSAGE_INTERVAL, as it always does; the DDS backend opens read-only, with no
DataWriter, so a flying companion sees no second writer of ``actuator_motors``).  Then one
line per finding, and ``OK`` or one ``FAIL:`` line per problem (exit status 0 or 2):

* the autopilot: connected, with its status (armed or not, ``nav_state``), or not within the
  time (naming ``link.target_system`` when only other systems' status came);
* attitude samples and their rate: the control loop reads one per cycle, so below half the
  control rate (``[control] rate_hz``) is a failure;
* mocap positions accepted and their rate, each refusal counted by its reason, and the last
  position: outside the fence (:func:`~companion.core.flight.fence_breach`), where a take-off
  is refused, is a failure;
* the autopilot's battery state (not a failure when unreported; critical or worse, where a
  take-off is refused, is one);
* the backend's warnings, e.g. over DDS a topic PX4 publishes for another release or namespace.

A port the configuration binds that is already in use (``companion run`` is running) is one
line naming the key, exit status 2.  The I/O shell is :func:`check_link`; :func:`findings` turns
what was seen into the lines.
"""

from __future__ import annotations

import errno
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

from companion.autopilot.factory import MavlinkSigning, make_autopilot
from companion.autopilot.interface import AutopilotStatus
from companion.core.errors import ConfigError
from companion.core.flight import fence_breach
from companion.core.measurements import BATTERY_CRITICAL, BatterySample
from companion.io.clock import RealtimeClock
from companion.io.instance import StartError
from companion.mavlink.signing import load_key
from companion.service.config import ServiceConfig, service_config_from_mapping
from companion.service.config_check import error_line, load_toml
from companion.service.mocap_receiver import MocapReceiver
from companion.service.ports import port_in_use_error

DEFAULT_SECONDS = 5.0
POLL_S = 0.005  # s between two reads of both inputs


@dataclass
class Seen:
    """What a check saw: ``attitude_t`` / ``mocap_t`` the service times of the samples."""

    endpoint: str
    mocap_listen: str
    seconds: float
    rate_hz: float
    target_system: int = 1  # link.target_system: the autopilot's system id
    status: AutopilotStatus = field(default_factory=AutopilotStatus)
    attitude_t: list[float] = field(default_factory=list)
    mocap_t: list[float] = field(default_factory=list)
    mocap_last: tuple[float, float, float] | None = None  # m, the last accepted position
    #: m, mission.touchdown_altitude and airborne_altitude: a vehicle at rest on the ground
    #: must read below the first (a landing ends there), and the lateral law acts above the other
    ground_band: tuple[float, float] = (0.015, 0.03)
    fence: str | None = None  # how mocap_last is past the fence (flight.fence_breach), or None
    battery: BatterySample | None = None  # the autopilot's, as last reported
    battery_failsafe: bool = True  # failsafe.battery: critical or worse refuses a take-off
    mocap_rejected: dict[str, int] = field(default_factory=dict)
    link_rejected: dict[str, int] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)


def _rate(times: list[float]) -> float:
    """Samples per second over their own span (0 with fewer than two)."""
    if len(times) < 2 or times[-1] <= times[0]:
        return 0.0
    return (len(times) - 1) / (times[-1] - times[0])


def _ground_check(seen: Seen, z: float, lines: list[str], problems: list[str]) -> None:
    """A disarmed vehicle's mocap z against the ground the core assumes (z = 0 at rest): off
    by more than touchdown_altitude a landing ends only by the ground-contact rule (within
    airborne_altitude) or never; beyond airborne_altitude the lateral law also acts on the
    ground.  (A vehicle on a stand reads its height: the line says so.)"""
    touchdown, airborne = seen.ground_band
    if not seen.status.connected or seen.status.armed or abs(z) <= touchdown:
        return
    what = (f"mocap z reads {z:+.3f} m with the vehicle disarmed: at rest on the ground it must "
            f"read 0 (a landing ends below mission.touchdown_altitude {touchdown:g} m; put the "
            "rigid body's origin at the ground contact), unless the vehicle is not on the "
            "ground")  # fmt: skip
    if abs(z) <= airborne:
        lines.append(f"warning: {what}")
    else:
        problems.append(f"{what}; beyond mission.airborne_altitude {airborne:g} m the lateral "
                        "law acts on the ground and a landing never ends")  # fmt: skip


def findings(seen: Seen) -> tuple[int, list[str]]:
    """(exit status, lines) for what a check saw (pure)."""
    lines, problems = [], []
    st = seen.status
    if st.connected:
        lines.append(f"autopilot at {seen.endpoint}: connected, {st.describe()}")
    elif seen.link_rejected.get("other_system"):
        problems.append(f"no status of system {seen.target_system} (link.target_system) at "
                        f"{seen.endpoint} within {seen.seconds:g} s, "
                        f"{seen.link_rejected['other_system']} of other systems dropped "
                        "(the warning names them)")  # fmt: skip
    else:
        problems.append(f"no autopilot status at {seen.endpoint} within {seen.seconds:g} s")
    att = _rate(seen.attitude_t)
    lines.append(f"attitude: {len(seen.attitude_t)} samples, {att:.1f} Hz")
    if not seen.attitude_t:
        problems.append("no attitude sample")
    elif att < 0.5 * seen.rate_hz:
        problems.append(f"attitude at {att:.1f} Hz: the {seen.rate_hz:g} Hz control loop reads "
                        "one per cycle (PX4: the link's ATTITUDE rate, or the bridge's rate "
                        "limit of vehicle_attitude)")  # fmt: skip
    pos = _rate(seen.mocap_t)
    lines.append(f"mocap on {seen.mocap_listen}: {len(seen.mocap_t)} positions accepted, "
                 f"{pos:.1f} Hz")  # fmt: skip
    if not seen.mocap_t:
        problems.append(f"no mocap position accepted on {seen.mocap_listen} "
                        "([mocap] listen, allowed_sources)")  # fmt: skip
    if seen.mocap_last is not None:
        x, y, z = (v + 0.0 for v in seen.mocap_last)  # + 0.0: no "-0.000"
        lines.append(f"vehicle at x {x:+.3f} m, y {y:+.3f} m, z {z:+.3f} m (the last mocap "
                     "position; world north, west, up)")  # fmt: skip
        _ground_check(seen, z, lines, problems)
    b = seen.battery
    lines.append("battery: not reported by the autopilot" if b is None
                 else f"battery: {b.level} ({b.figures}; the autopilot's judgement)")  # fmt: skip
    if b is not None and b.warning >= BATTERY_CRITICAL and seen.battery_failsafe:
        problems.append(f"the battery is {b.describe}: a take-off is refused")
    if seen.fence is not None:
        problems.append(f"the vehicle is outside the fence ({seen.fence}): a take-off is "
                        "refused; set [mission] arena_x, arena_y to the flight area in the "
                        "mocap's frame")  # fmt: skip
    for what, counts in (("mocap", seen.mocap_rejected), ("autopilot", seen.link_rejected)):
        refused = {k: v for k, v in counts.items() if v}
        if refused:
            lines.append(f"{what} refused: " + ", ".join(f"{k} {v}" for k, v in refused.items()))
    lines += [f"warning: {w}" for w in seen.warnings]
    if problems:
        return 2, [*lines, *(f"FAIL: {p}" for p in problems)]
    return 0, [*lines, "OK: autopilot connected, attitude and mocap arriving"]


def check_link(path: str | Path | None, seconds: float | None = None) -> tuple[int, list[str]]:
    """(exit status, lines to print) for ``companion check-link [--config FILE] [--seconds S]``
    (``seconds`` None: :data:`DEFAULT_SECONDS`)."""
    seconds = DEFAULT_SECONDS if seconds is None else seconds
    if not (0.5 <= seconds <= 600.0):  # a flag's value: not the file's
        return 2, [f"companion: bad --seconds: must be in [0.5, 600] s, got {seconds:g}"]
    try:
        # the link's and the mocap's keys only: the estimate and the log directory are not used
        cfg = service_config_from_mapping(dict(load_toml(path)) if path is not None else {})
    except ConfigError as exc:
        return 2, [error_line(exc, path)]
    try:
        seen = _watch(cfg, seconds)
    except ConfigError as exc:
        return 2, [error_line(exc, path)]
    except StartError as exc:
        return 2, [f"companion: cannot check: {exc}"]
    return findings(seen)


def _watch(cfg: ServiceConfig, seconds: float) -> Seen:
    """Read the autopilot and the mocap for ``seconds``, commanding nothing."""
    clock = RealtimeClock()
    signing = None
    if cfg.autopilot.backend == "mavlink" and cfg.signing.enabled:
        signing = MavlinkSigning(load_key(cfg.signing), cfg.signing.link_id,
                                 cfg.signing.allow_unsigned_in)  # fmt: skip
    link = make_autopilot(cfg.autopilot, cfg.link, clock, signing=signing, read_only=True)
    try:
        mocap = MocapReceiver(cfg.mocap)
    except OSError as exc:
        if exc.errno != errno.EADDRINUSE:
            raise
        raise port_in_use_error(cfg) from None
    seen = Seen(link.endpoint, cfg.mocap.listen, seconds, cfg.control.rate_hz,
                cfg.link.target_system)  # fmt: skip
    seen.ground_band = (cfg.mission.touchdown_altitude, cfg.mission.airborne_altitude)
    try:
        link.open()  # a link that does not open now is retried by its housekeeping
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            seen.attitude_t += [s.t for s in link.poll()]
            for p in mocap.poll(clock.now()):
                seen.mocap_t.append(p.t)
                seen.mocap_last = (p.x, p.y, p.z)
            link.housekeeping()
            seen.warnings += [e.detail for e in link.drain_events() if e.kind == "warning"]
            time.sleep(POLL_S)
        seen.status = replace(link.status)  # as it was, whatever closing the link does
        seen.battery = link.status.battery
        seen.battery_failsafe = cfg.failsafe.battery
        seen.mocap_rejected = mocap.counters.rejected()
        if seen.mocap_last is not None:
            seen.fence = fence_breach(cfg, seen.mocap_last)
        seen.link_rejected = link.counters.rejected()
    finally:
        link.close()
        mocap.close()
    return seen
