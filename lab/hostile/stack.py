"""One hovering stack: ``sitl serve --clock realtime`` + ``companion run``, as a user starts them.

Both are separate processes on free 127.0.0.1 ports (:class:`lab.harness.Proc`).  The SITL
writes its ground truth (``--truth-log``, :mod:`sitl.truth_log`) and sends its mocap through a
:class:`~lab.hostile.attacks.MocapRelay` (pass-through until an attack changes its mode); with
``serial`` the MAVLink link is a pty through a :class:`~lab.hostile.attacks.SerialNoiseRelay`.
The companion's configuration is the default one except for where things are (ports, log
directory, the signing key), the control loop's real-time priority (50 by default, as in the
deployed example configuration and unit; ``sitl hostile --realtime-priority 0`` for none; the
SITL and the mocap relay, the world outside the companion, run above it where permitted) and the
sequence: ``auto_arm`` and ``auto_takeoff`` on (an unattended
take-off, also after a restart, which must then hold on the ground) and ``adapt_after = 0``
(adaptation on from the take-off).  The local command channel in particular is left at its
default, since that is what an attacker on the machine meets.

:meth:`Stack.wait_hover` blocks until the vehicle hovers at the target; :func:`measure` turns a
window of wall time into the figures of the suite (:class:`Figures`) from the truth log and the
companion's state logs.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import secrets
import signal
import socket
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from companion.logs.state_log import read_state_log
from lab.harness import Proc, free_udp_ports, toml_text, wait_for
from sitl.truth_log import Truth, parse_truth_lines

NOMINAL_PERIOD = 0.02  # s: the companion's default 50 Hz loop
LATE_FACTOR = 1.25  # a period longer than this times the nominal one is late
HOVER_TOLERANCE = 0.10  # m from the target, for at least HOVER_HOLD s, counts as hovering
HOVER_HOLD = 2.0  # s
START_TIMEOUT = 45.0  # s (wall) for the stack to be up and hovering on a loaded machine


class StackError(RuntimeError):
    """The stack cannot be started at all (not a failure of the vehicle)."""


class StartFailed(RuntimeError):
    """This start of the stack failed for a transient reason (e.g. a port picked as free was
    taken before ``sitl serve`` bound it): a fresh stack, with fresh ports, may start."""


def _last_line(text: str) -> str:
    lines = [ln for ln in text.splitlines() if ln.strip()]
    return lines[-1] if lines else "(no output)"


class TruthTail:
    """Reads a growing truth log incrementally (complete lines only)."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.truth = Truth()
        self._offset = 0
        self._first = True

    def poll(self) -> Truth:
        if not self.path.exists():
            return self.truth
        with self.path.open("rb") as fh:
            fh.seek(self._offset)
            data = fh.read()
        end = data.rfind(b"\n")
        if end < 0:
            return self.truth
        chunk = data[: end + 1].decode(errors="replace").splitlines()
        self._offset += end + 1
        part = parse_truth_lines(chunk if self._first else ["", *chunk])
        if self._first and part.header:
            self.truth.header = part.header
        self._first = False
        self.truth.records += part.records
        self.truth.events += part.events
        self.truth.bad_lines += part.bad_lines
        return self.truth

    def latest(self) -> dict | None:
        recs = self.poll().records
        return recs[-1] if recs else None


def _world_priority(pid: int, priority: int) -> None:
    """Put process ``pid`` (the SITL or the mocap relay) on ``SCHED_FIFO`` at ``priority``, so
    that the simulated world keeps its own time whatever load the machine carries, as a Pixhawk
    and a motion-capture system do beside a loaded companion board.  Without the permission
    (no ``CAP_SYS_NICE``) the world runs at normal priority."""
    if priority <= 0 or not hasattr(os, "sched_setscheduler"):
        return
    with contextlib.suppress(OSError):
        os.sched_setscheduler(pid, os.SCHED_FIFO, os.sched_param(priority))


@dataclass
class StackOptions:
    """How a stack is started (see the module docstring)."""

    seed: int = 1
    signing: bool = False
    serial: bool = False
    vehicle: str = "quad_x"
    takeoff_altitude: float = 0.8
    realtime_priority: int = 50  # scheduling.realtime_priority, as the deployed example sets it
    world_priority: int = 60  # SCHED_FIFO of the SITL and the mocap relay; 0: normal
    companion_tables: dict = field(default_factory=dict)


@dataclass
class Stack:
    """A running SITL + companion pair; always :meth:`stop` it (or use it as a context)."""

    workdir: Path
    options: StackOptions = field(default_factory=StackOptions)
    sitl: Proc | None = None
    companion: Proc | None = None
    companions: list[Proc] = field(default_factory=list)
    ports: dict[str, int] = field(default_factory=dict)
    mocap_relay: Any = None  # attacks.Remote of a MocapRelay
    serial_relay: Any = None  # attacks.Remote of a SerialNoiseRelay
    link_url: str = ""
    key_file: Path | None = None
    target: tuple[float, float, float] | None = None
    truth: TruthTail | None = None
    _runs: int = 0

    # -- start / stop ---------------------------------------------------------------------------
    def __enter__(self) -> Stack:
        try:
            self.start()
        except BaseException:
            self.stop()
            raise
        return self

    def __exit__(self, *exc) -> None:
        self.stop()

    @property
    def log_dir(self) -> Path:
        return self.workdir / "logs"

    @property
    def config_path(self) -> Path:
        return self.workdir / "companion.toml"

    @property
    def truth_path(self) -> Path:
        return self.workdir / "truth.jsonl"

    def start(self) -> None:
        from lab.hostile.attacks import Remote

        self.workdir.mkdir(parents=True, exist_ok=True)
        self.log_dir.mkdir(exist_ok=True)
        if self.options.companion_tables.get("commands", {}).get("enabled", True):
            self._check_default_commands_free()
        names = ("offboard_bind", "offboard_target", "mocap")
        self.ports = dict(zip(names, free_udp_ports(len(names)), strict=True))
        self.mocap_relay = Remote("mocap_relay", dst_port=self.ports["mocap"])
        self.truth = TruthTail(self.truth_path)
        args = [
            "-m", "sitl", "serve", "--clock", "realtime", "--quiet",
            "--seed", str(self.options.seed), "--vehicle", self.options.vehicle,
            "--offboard-bind", f"127.0.0.1:{self.ports['offboard_bind']}",
            "--offboard-target", f"127.0.0.1:{self.ports['offboard_target']}",
            "--mocap-target", f"127.0.0.1:{self.mocap_relay.info['port']}",
            "--no-gcs", "--truth-log", str(self.truth_path),
        ]  # fmt: skip
        if self.options.signing:
            self.key_file = self.workdir / "signing.key"
            self.key_file.write_text(secrets.token_hex(32) + "\n")
            os.chmod(self.key_file, 0o600)
            args += ["--signing-key", str(self.key_file)]
        path_file = self.workdir / "pty.path"
        if self.options.serial:
            args += ["--serial", "pty", "--serial-path-file", str(path_file)]
        self.sitl = Proc(args, self.workdir / "sitl.out")
        for pid in (self.sitl.pid, self.mocap_relay.proc.pid):
            _world_priority(pid, self.options.world_priority)
        self.link_url = f"udpin:127.0.0.1:{self.ports['offboard_target']}"
        if self.options.serial:
            if not wait_for(path_file.exists, 30.0):
                raise StartFailed(f"sitl serve wrote no pty path: {_last_line(self.sitl.output())}")
            self.serial_relay = Remote("serial_relay", sitl_path=path_file.read_text().strip())
            self.link_url = self.serial_relay.info["companion_path"]
        self.config_path.write_text(toml_text(self.companion_config()))
        self.companion = self.start_companion()

    def _check_default_commands_free(self) -> None:
        """The companion keeps its default local command endpoint(s): refuse to start when a UDP
        one is taken by another process (a concurrent run), with a clear reason."""
        from lab.hostile.attacks import command_endpoints

        for kind, where in command_endpoints(self.workdir):
            if kind != "udp":
                continue
            with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
                try:
                    s.bind(where)
                except OSError as exc:
                    raise StackError(
                        f"the default local command port {where[0]}:{where[1]} is in use by "
                        f"another process ({exc.strerror}): one UDP stack at a time"
                    ) from None

    def companion_config(self) -> dict:
        """The companion's configuration: defaults but for locations (module docstring)."""
        tables: dict[str, dict] = {
            "link": {"url": self.link_url, "clock": "realtime"},
            "mocap": {"listen": f"127.0.0.1:{self.ports['mocap']}"},
            "sequence": {"auto_arm": True, "auto_takeoff": True, "adapt_after": 0.0},
            "logging": {"directory": str(self.log_dir)},
            "mission": {"takeoff_altitude": self.options.takeoff_altitude},
            "scheduling": {"realtime_priority": self.options.realtime_priority},
        }
        if self.options.signing and self.key_file is not None:
            tables["signing"] = {"enabled": True, "key_file": str(self.key_file)}
        for name, table in self.options.companion_tables.items():
            tables.setdefault(name, {}).update(table)
        return tables

    def start_companion(self, *extra: str, config: Path | None = None) -> Proc:
        """Another ``companion run`` (the flying one, a restart or an intruder)."""
        self._runs += 1
        proc = Proc(
            ["-m", "companion", "run", "--config", str(config or self.config_path), *extra],
            self.workdir / f"companion{self._runs}.out",
        )
        self.companions.append(proc)
        return proc

    def stop(self) -> None:
        for proc in reversed(self.companions):  # a second signal: stop at once, no landing
            for _ in range(2):
                proc.signal(signal.SIGINT)
                time.sleep(0.1)
            proc.stop()
        if self.sitl is not None:
            self.sitl.stop()
        for relay in (self.mocap_relay, self.serial_relay):
            if relay is not None:
                relay.close()

    # -- state ------------------------------------------------------------------------------------
    def crashed(self) -> bool:
        """Whether the SITL has detected a crash so far (its flag stays set)."""
        rec = self.latest()
        return bool(rec and rec["crashed"])

    def alive(self) -> bool:
        return all(p is not None and p.popen.poll() is None for p in (self.sitl, self.companion))

    def latest(self) -> dict | None:
        return self.truth.latest() if self.truth is not None else None

    def wait_hover(self, timeout: float = START_TIMEOUT) -> tuple[float, float, float]:
        """Block until the vehicle is armed in OFFBOARD within HOVER_TOLERANCE of its take-off
        altitude for HOVER_HOLD s; returns the hover target (the take-off point at that height).
        Raises RuntimeError with the processes' output when it does not."""
        deadline = time.monotonic() + timeout
        since = None
        z_d = self.options.takeoff_altitude
        armed_once = False
        while time.monotonic() < deadline:
            if not self.alive():
                break
            rec = self.latest()
            if rec is not None and (rec["crashed"] or (armed_once and not rec["armed"])):
                break  # crashed or disarmed again on the way up: no hover will come
            armed_once = armed_once or bool(rec and rec["armed"])
            ok = (
                rec is not None
                and rec["armed"]
                and rec["mode"] == "OFFBOARD"
                and abs(rec["p"][2] - z_d) < HOVER_TOLERANCE
            )
            if ok:
                since = since or time.monotonic()
                if time.monotonic() - since >= HOVER_HOLD:
                    self.target = self._hover_target(z_d)
                    return self.target
            else:
                since = None
            time.sleep(0.05)
        raise RuntimeError(f"the stack did not reach a hover\n{self.tail()}")

    def _hover_target(self, z_d: float) -> tuple[float, float, float]:
        """Where the companion holds: x, y of the take-off point (the first airborne truth
        record's horizontal position is within millimetres of it), z the take-off altitude."""
        recs = self.truth.poll().records
        x, y = next(((r["p"][0], r["p"][1]) for r in recs if r["armed"]), (0.0, 0.0))
        return (x, y, z_d)

    def tail(self, n: int = 1500) -> str:
        parts = []
        named = [("sitl", self.sitl)] + [(f"companion{i + 1}", p)
                                          for i, p in enumerate(self.companions)]  # fmt: skip
        for name, proc in named:
            if proc is not None:
                parts.append(f"--- {name} (exit {proc.popen.poll()}):\n{proc.output()[-n:]}")
        return "\n".join(parts)

    def sleep(self, seconds: float) -> None:
        """Wait ``seconds`` while watching that the processes live (returns early if not)."""
        wait_for(lambda: not self.alive(), seconds, interval=0.05)


# -- figures ---------------------------------------------------------------------------------------
@dataclass
class Figures:
    """What one attack window measured.

    ``late_periods`` / ``periods``: control periods (from the companion's state-log ``wall``)
    longer than LATE_FACTOR x the nominal period; ``worst_error_m``: the largest 3-D distance
    of the true position from the hover target; ``crashed``: the SITL's impact detection or its
    "Crash detected"; ``flight_ended``: landed, disarmed, out of OFFBOARD or in failsafe at any
    time of the window; ``counts``: what the attack and the companion counted.
    """

    periods: int = 0
    late_periods: int = 0
    max_period_ms: float = 0.0
    worst_error_m: float = math.nan
    max_tilt_deg: float = math.nan
    crashed: bool = False
    flight_ended: bool = False
    ended_how: str = ""
    counts: dict = field(default_factory=dict)

    @property
    def late_percent(self) -> float:
        return 100.0 * self.late_periods / self.periods if self.periods else math.nan


def state_records(log_dir: Path) -> list[list[dict]]:
    """Cycle records of every state log in ``log_dir`` (one list per companion run, in order)."""
    runs: dict[str, list[dict]] = {}
    for path in sorted(log_dir.glob("*.state*.jsonl")):
        if path.is_symlink():
            continue
        with contextlib.suppress(ValueError, OSError):
            log = read_state_log(path)
            runs.setdefault(str(log.header.get("run_id", path.name)), []).extend(log.records)
    return [sorted(r, key=lambda rec: rec.get("wall", 0.0)) for r in runs.values() if r]


def state_events(log_dir: Path) -> list[dict]:
    """Events of every state log in ``log_dir``, with ``wall`` added (from the cycle records'
    offset between the service clock ``t`` and ``wall``)."""
    out = []
    for path in sorted(log_dir.glob("*.state*.jsonl")):
        if path.is_symlink():
            continue
        with contextlib.suppress(ValueError, OSError):
            log = read_state_log(path)
            rec = next((r for r in log.records if "wall" in r), None)
            offset = rec["wall"] - rec["t"] if rec else math.nan
            run = str(log.header.get("run_id", path.name))
            out += [{**e, "wall": e["t"] + offset, "run": run} for e in log.events]
    return out


def period_figures(runs: list[list[dict]], w0: float, w1: float) -> tuple[int, int, float]:
    """(periods, late periods, longest period in ms) of the cycles within [w0, w1]."""
    n = late = 0
    longest = 0.0
    limit = LATE_FACTOR * NOMINAL_PERIOD
    for recs in runs:
        walls = [r["wall"] for r in recs if "wall" in r and w0 <= r["wall"] <= w1]
        for a, b in zip(walls, walls[1:], strict=False):
            d = b - a
            n += 1
            late += d > limit
            longest = max(longest, d)
    return n, late, 1000.0 * longest


def truth_figures(truth: Truth, target, w0: float, w1: float) -> dict:
    recs = [r for r in truth.records if w0 <= r["wall"] <= w1]
    out = {"worst_error_m": math.nan, "max_tilt_deg": math.nan, "crashed": False,
           "flight_ended": False, "ended_how": ""}  # fmt: skip
    if not recs:
        return out
    if target is not None:
        out["worst_error_m"] = max(math.dist(r["p"], target) for r in recs)
    out["max_tilt_deg"] = max(r["tilt_deg"] for r in recs)
    crash_texts = [e for e in truth.events if w0 <= e["wall"] <= w1 and "Crash" in e["text"]]
    before = [r for r in truth.records if r["wall"] < w0]
    latched = bool(before) and before[-1]["crashed"]  # the plant keeps its crash flag
    out["crashed"] = (not latched and any(r["crashed"] for r in recs)) or bool(crash_texts)
    for r in recs:
        why = []
        if r["ground"]:
            why.append("on the ground")
        if not r["armed"]:
            why.append("disarmed")
        if r["mode"] != "OFFBOARD":
            why.append(f"mode {r['mode']}")
        if r["failsafe"]:
            why.append("failsafe")
        if why:
            out["flight_ended"] = True
            out["ended_how"] = f"{', '.join(why)} at z = {r['p'][2]:.2f} m"
            break
    return out


def rejected_delta(events: list[dict], w0: float, w1: float) -> dict[str, int]:
    """How the companion's rejected-input counters grew over [w0, w1] (its "rejected" events,
    logged at most once a second, and the exit summary), summed over its runs (a restarted
    companion counts from zero again)."""

    def counts_at(ordered: list[dict], w: float) -> dict[str, int]:
        best: dict[str, int] = {}
        for e in ordered:
            if e["wall"] > w:
                break
            with contextlib.suppress(ValueError, TypeError, KeyError):
                if e["event"] == "rejected":
                    best = json.loads(e["detail"])
                elif e["event"] == "summary":
                    best = json.loads(e["detail"]).get("rejected", best)
        return best

    total: dict[str, int] = {}
    for run in {e.get("run", "") for e in events}:
        ordered = sorted((e for e in events if e.get("run", "") == run), key=lambda e: e["wall"])
        before = counts_at(ordered, w0)
        after = counts_at(ordered, w1 + 1.5)  # the next event may come a second late
        for k, v in after.items():
            if v - before.get(k, 0):
                total[k] = total.get(k, 0) + v - before.get(k, 0)
    return total


def measure(stack: Stack, w0: float, w1: float, counts: dict | None = None) -> Figures:
    """The figures of the window [w0, w1] of wall time (call after the companion flushed)."""
    runs = state_records(stack.log_dir)
    n, late, longest = period_figures(runs, w0, w1)
    tf = truth_figures(stack.truth.poll(), stack.target, w0, w1)
    fig = Figures(periods=n, late_periods=late, max_period_ms=longest, **tf)
    fig.counts = dict(counts or {})
    rejected = rejected_delta(state_events(stack.log_dir), w0, w1)
    if rejected:
        fig.counts["companion_rejected"] = rejected
    return fig
