"""The SITL's ground truth as JSON Lines (``sitl serve --truth-log FILE``).

Line 1 is a header ``{"schema": "adaptive-flight/truth-log", "version": 1, "period": P}``; then
one record every ``P`` simulated seconds (default 0.01 s), also while a server catches up after
a stall or steps more than ``P`` at once (:meth:`TruthLog.steps_to`)::

    {"t": 12.34, "wall": 5012.345678, "p": [x, y, z], "v": [vx, vy, vz], "tilt_deg": 1.2,
     "armed": true, "mode": "OFFBOARD", "failsafe": false, "ground": false, "crashed": false}

``t`` is simulated time since boot (s); ``wall`` is ``time.monotonic()`` when the record was
taken (one clock for every process on the machine, the same as the ``wall`` of the companion's
state log); ``p`` the true position of the vehicle's frame centre and ``v`` its velocity, both
world north-west-up (m, m/s); ``tilt_deg`` the angle between the body z axis and the vertical;
``mode`` PX4's main mode name (``AUTO.LAND``, ``AUTO.LOITER`` for AUTO with a sub mode);
``crashed`` is the plant's impact detection (touchdown faster than its crash speed or tilted past
its crash tilt).  Every STATUSTEXT the autopilot sends is an event line
``{"event": "statustext", "t": .., "wall": .., "text": ..}``.  On DDS (``--interface px4-dds``)
every ``vehicle_visual_odometry`` the autopilot receives is one too::

    {"event": "visual_odometry", "t": .., "wall": .., "t_sample": .., "pose_frame": 1,
     "p": [x, y, z], "reset_counter": 0, "quality": 100, "no_orientation": true}

``t_sample`` its ``timestamp_sample`` (s); ``p`` its NED position turned world north-west-up,
as ``p`` of the records (for ``pose_frame`` 1; otherwise as sent).

A reader (:func:`read_truth_log`) skips a line cut off by a kill, as the state-log reader does.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from companion.core.frames import ned_to_ctrl

POSE_FRAME_NED = 1  # VehicleOdometry.POSE_FRAME_NED
SCHEMA = "adaptive-flight/truth-log"
VERSION = 1
DEFAULT_PERIOD = 0.01  # s of simulated time between records
FLUSH_EVERY = 0.1  # s of wall time between flushes of the file


def mode_name(main: int, sub: int) -> str:
    """PX4's name of (main, sub) custom mode, e.g. ``OFFBOARD`` or ``AUTO.LAND``."""
    from sitl.px4.autopilot import AutoSubMode, MainMode

    try:
        name = MainMode(main).name
    except ValueError:
        return str(main)
    if main == MainMode.AUTO:
        try:
            return f"{name}.{AutoSubMode(sub).name}"
        except ValueError:
            return f"{name}.{sub}"
    return name


def tilt_deg(q: tuple[float, float, float, float]) -> float:
    """Angle between the body z axis and the world vertical (deg) of a unit quaternion."""
    w, x, y, z = q
    cos_tilt = 1.0 - 2.0 * (x * x + y * y)
    return math.degrees(math.acos(max(-1.0, min(1.0, cos_tilt))))


class TruthLog:
    """Writes the records of the module docstring from an :class:`~sitl.px4.autopilot.Autopilot`."""

    def __init__(self, path: str | Path, period: float = DEFAULT_PERIOD) -> None:
        if not period > 0:
            raise ValueError(f"truth-log period must be > 0, got {period}")
        self.path = Path(path)
        self.period = period
        self._fh = self.path.open("w", encoding="utf-8")
        self._next_t = -math.inf
        self._next_flush = 0.0
        self.records = 0
        self._write({"schema": SCHEMA, "version": VERSION, "period": period})

    def _write(self, obj: dict) -> None:
        self._fh.write(json.dumps(obj, separators=(",", ":")) + "\n")
        wall = time.monotonic()
        if wall >= self._next_flush:
            self._next_flush = wall + FLUSH_EVERY
            self._fh.flush()

    def observe(self, ap: Any, outgoing: list) -> None:
        """After the autopilot produced ``outgoing``: its STATUSTEXTs, and a record if due."""
        wall = time.monotonic()
        for o in outgoing:
            if o.msg.get_type() == "STATUSTEXT":
                text = o.msg.text
                text = text.decode(errors="replace") if isinstance(text, bytes) else str(text)
                self._write({"event": "statustext", "t": round(ap.t, 4), "wall": wall,
                             "text": text.rstrip("\x00")})  # fmt: skip
        if ap.t + 1e-9 < self._next_t:
            return
        self._next_t = (math.floor(ap.t / self.period + 1e-9) + 1) * self.period
        plant = ap.plant
        self._write(
            {
                "t": round(ap.t, 4),
                "wall": wall,
                "p": [round(c, 5) for c in plant.frame_position()],
                "v": [round(c, 4) for c in plant.velocity],
                "tilt_deg": round(tilt_deg(plant.quaternion), 2),
                "armed": ap.armed,
                "mode": mode_name(ap.main_mode, ap.sub_mode),
                "failsafe": ap.failsafe,
                "ground": plant.on_ground,
                "crashed": plant.crashed,
            }
        )
        self.records += 1

    def steps_to(self, t_from: float, t_to: float) -> list[float]:
        """The simulated times to advance through, from ``t_from`` to ``t_to``, so that the
        record of every period between falls due in a call of its own: each record time of
        the grid after ``t_from`` and before ``t_to``, then ``t_to``.  A server catching up
        after a stall (or stepping more than a period at once) advances through them, one
        :meth:`observe` each, instead of integrating the gap in one call with one record."""
        first = math.floor(t_from / self.period + 1e-9) + 1
        last = math.ceil(t_to / self.period - 1e-9)
        return [k * self.period for k in range(first, last)] + [t_to]

    def visual_odometry(self, t: float, vo: Any) -> None:
        """The event of a ``vehicle_visual_odometry`` (a :class:`sitl.px4.dds_face.VisualOdometry`)
        received at simulated time ``t``."""
        p = ned_to_ctrl(vo.position) if vo.pose_frame == POSE_FRAME_NED else vo.position
        self._write({"event": "visual_odometry", "t": round(t, 4), "wall": time.monotonic(),
                     "t_sample": vo.timestamp_sample * 1e-6, "pose_frame": vo.pose_frame,
                     "p": [round(c, 5) for c in p], "reset_counter": vo.reset_counter,
                     "quality": vo.quality, "no_orientation": vo.no_orientation})  # fmt: skip

    def close(self) -> None:
        if not self._fh.closed:
            self._fh.close()


@dataclass
class Truth:
    """A parsed truth log: header, records and events (STATUSTEXT, visual odometry), in file
    order."""

    header: dict = field(default_factory=dict)
    records: list[dict] = field(default_factory=list)
    events: list[dict] = field(default_factory=list)
    bad_lines: int = 0


def parse_truth_lines(lines) -> Truth:
    out = Truth()
    for i, line in enumerate(lines):
        line = line.strip()
        if not line:
            continue
        try:
            obj = json.loads(line)
        except json.JSONDecodeError:
            out.bad_lines += 1
            continue
        if not isinstance(obj, dict):
            out.bad_lines += 1
        elif i == 0 and obj.get("schema") == SCHEMA:
            out.header = obj
        elif "event" in obj:
            out.events.append(obj)
        elif "p" in obj and "wall" in obj:
            out.records.append(obj)
        else:
            out.bad_lines += 1
    return out


def read_truth_log(path: str | Path) -> Truth:
    """Read a truth log written so far (a partial last line is skipped and counted)."""
    with Path(path).open(encoding="utf-8", errors="replace") as fh:
        return parse_truth_lines(fh)
