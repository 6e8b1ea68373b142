"""``ground watch``'s model and rendering: pure functions of the telemetry messages received.

:class:`FleetView` keeps the newest of each topic per vehicle; :func:`render` turns it into a
fixed-width text table (one block per vehicle), redrawn by the CLI with plain ANSI codes.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

from companion.telemetry.messages import SchemaError, decode, split_key

CLEAR = "\x1b[H\x1b[2J"


@dataclass
class VehicleView:
    """What the station knows about one vehicle."""

    vehicle: str
    last_rx: float = 0.0
    samples: int = 0
    state: dict = field(default_factory=dict)
    command_u: dict = field(default_factory=dict)
    a_hat: dict = field(default_factory=dict)
    mode: dict = field(default_factory=dict)
    health: dict = field(default_factory=dict)
    timing: dict = field(default_factory=dict)
    last_event: dict = field(default_factory=dict)
    state_seq: tuple[int, int] | None = None  # first and last state seq seen
    state_count: int = 0


@dataclass
class FleetView:
    """Every vehicle seen under the prefix, and how many payloads were unreadable."""

    vehicles: dict[str, VehicleView] = field(default_factory=dict)
    bad: int = 0

    def update(self, key: str, payload: bytes, rx: float) -> bool:
        """Account one received sample; garbage is counted, never raised."""
        parts = split_key(key)
        try:
            msg = decode(payload)
        except SchemaError:
            self.bad += 1
            return False
        if parts is None or parts[2] not in TOPIC_FIELDS:
            self.bad += 1
            return False
        return self.apply(parts[1], parts[2], msg, rx)

    def apply(self, vehicle: str, topic: str, msg: dict, rx: float) -> bool:
        view = self.vehicles.setdefault(vehicle, VehicleView(vehicle))
        view.last_rx = rx
        view.samples += 1
        setattr(view, TOPIC_FIELDS[topic], msg)
        if topic == "state" and isinstance(msg.get("seq"), int):
            seq = msg["seq"]
            first = seq if view.state_seq is None else min(view.state_seq[0], seq)
            last = seq if view.state_seq is None else max(view.state_seq[1], seq)
            view.state_seq = (first, last)
            view.state_count += 1
        return True


TOPIC_FIELDS = {
    "state": "state",
    "command_u": "command_u",
    "a_hat": "a_hat",
    "mode": "mode",
    "health": "health",
    "timing": "timing",
    "events": "last_event",
}


TEXT_MAX = 240  # characters of a vehicle's text shown


def _num(x: Any, fmt: str, scale: float = 1.0) -> str:
    """``x`` formatted, or ``-`` for anything but a finite number (or one too big to show)."""
    if isinstance(x, bool) or not isinstance(x, int | float):
        return "-"
    try:
        value = scale * float(x)
    except OverflowError:
        return "-"
    return format(value, fmt) if math.isfinite(value) else "-"


def terminal_text(x: Any) -> str:
    """``x`` as a line of text for the terminal: non-printable characters (escape codes,
    newlines) as backslash escapes, cut to :data:`TEXT_MAX` characters."""
    out = "".join(ch if ch.isprintable() else ascii(ch)[1:-1] for ch in str(x)[: 4 * TEXT_MAX])
    return out if len(out) <= TEXT_MAX else out[: TEXT_MAX - 3] + "..."


def _first(xs: Any) -> Any:
    return xs[0] if isinstance(xs, list) and xs else None


def delivery_ratio(view: VehicleView) -> float | None:
    """Fraction of the state samples between the first and last seen that arrived."""
    if view.state_seq is None:
        return None
    first, last = view.state_seq
    return view.state_count / max(last - first + 1, 1)


def vehicle_lines(view: VehicleView, now: float) -> list[str]:
    """The view's block of one vehicle.  A field of the wrong type shows ``-``; the vehicle's
    texts are escaped (:func:`terminal_text`), so no payload reaches the terminal raw."""
    st, md, hl, tm, ah = view.state, view.mode, view.health, view.timing, view.a_hat
    mode = terminal_text(md.get("mode", st.get("mode", "?")))
    adapt = "adapting" if md.get("adapting", st.get("adapting")) else "not adapting"
    return [
        f"== {terminal_text(view.vehicle)}  t {_num(st.get('t'), '.2f')} s  mode {mode} ({adapt})  "
        f"last rx {_num(now - view.last_rx, '.2f')} s ago",
        f"   errors   {_errors(st.get('e'))}",
        f"   V' {_num(st.get('v_prime'), '.3e')}   |A_hat-A_hat_0|/|A_hat_0| "
        f"{_num(ah.get('rel_dev'), '.3f')}   z {_num(_first(st.get('beta')), '.3f')} m",
        _health_line(hl),
        _loop_line(tm, delivery_ratio(view)),
        f"   event    {_event(view.last_event)}",
    ]


def _errors(e: Any) -> str:
    if not (isinstance(e, list) and len(e) == 4):
        return "-"
    return (
        f"z~ {_num(e[0], '+.3f', 100)} cm  phi~ {_num(e[1], '+.2f', 57.29578)}  "
        f"theta~ {_num(e[2], '+.2f', 57.29578)}  psi~ {_num(e[3], '+.2f', 57.29578)} deg"
    )


def _event(ev: dict) -> str:
    if not ev:
        return "-"
    return (
        f"{_num(ev.get('t'), '.2f')} s {terminal_text(ev.get('kind', ''))}: "
        f"{terminal_text(ev.get('detail', ''))}"
    )


def _battery(link: Any) -> str:
    """The health's battery (``link.battery_status``: level, remaining 0..1, voltage V) as
    ``ok 84 % 16.25 V``; a service that sends only the text ``link.battery``: that text; ``-``
    when the autopilot reports none."""
    b = link.get("battery_status") if isinstance(link, dict) else None
    if not isinstance(b, dict):
        text = link.get("battery") if isinstance(link, dict) else None
        return terminal_text(text) if isinstance(text, str) else "-"
    return (
        f"{terminal_text(b.get('level', '-'))} {_num(b.get('remaining'), '.0f', 100)} % "
        f"{_num(b.get('voltage'), '.2f')} V"
    )


def _health_line(hl: dict) -> str:
    link = hl.get("link")
    if isinstance(link, dict):
        link = {k: v for k, v in link.items() if k not in ("battery", "battery_status")}
    return (
        f"   health   failsafe {terminal_text(hl.get('failsafe') or 'none')}  "
        f"mocap age {_num(hl.get('mocap_age'), '.3f')} s  "
        f"rejected att/mocap {terminal_text(hl.get('rejected_attitude', '-'))}/"
        f"{terminal_text(hl.get('rejected_mocap', '-'))}  "
        f"battery {_battery(hl.get('link'))}  "
        f"link {terminal_text(link or '-')}  "
        f"log drops {terminal_text(hl.get('state_log_dropped', '-'))}"
    )


def _loop_line(tm: dict, ratio: float | None) -> str:
    return (
        f"   loop     period p50 {_num(tm.get('period_p50_ms'), '.2f')} ms  "
        f"p99 {_num(tm.get('period_p99_ms'), '.2f')} ms  "
        f"compute p99 {_num(tm.get('compute_p99_ms'), '.2f')} ms  "
        f"cpu {_num(tm.get('cpu_percent'), '.1f')} %  "
        f"drops {terminal_text(tm.get('queue_drops', '-'))}  received {_num(ratio, '.1%')}"
    )


def render(fleet: FleetView, now: float, title: str = "ground watch") -> str:
    """The whole view as text (no ANSI codes; the CLI adds them)."""
    lines = [f"{title}: {len(fleet.vehicles)} vehicle(s), {fleet.bad} unreadable sample(s)"]
    for vid in sorted(fleet.vehicles):
        lines += vehicle_lines(fleet.vehicles[vid], now)
    if not fleet.vehicles:
        lines.append("   (waiting for telemetry)")
    return "\n".join(lines)
