"""Benchmarks of ``companion run`` against ``sitl serve`` (figures printed, never asserted).

Each function starts the two processes on free loopback ports, flies, and returns a dict:

* :func:`bench_lockstep_paper` -- the paper flight in lockstep: the real-time factor of the
  flight (simulated time / wall time between take-off and landing, from the state log's
  per-cycle wall stamps) and the sensor-to-actuator latency (the triggering ATTITUDE received ->
  its SET_ACTUATOR_CONTROL_TARGET sent: the companion's whole reaction time), p50 / p99;
* :func:`bench_io_floor` -- for reference, the CPU of the service's I/O alone at 50 Hz (wake,
  drain both sockets, send one frame), on the same core;
* :func:`bench_realtime_hover` -- a realtime hover at 50 Hz, adapting (eq. 6 switched on
  ``ADAPT_AFTER_S`` after take-off, as the paper's experiment does mid-flight): period jitter
  (|send-to-send period - 20 ms|) p50 / p99, the service's CPU (% of one core, from /proc over
  the hover), its resident memory, and the age of the newest ATTITUDE when the setpoint goes
  out, from its kernel receive stamp (p50 / p99; the loop reads its sockets at the cycle's
  deadline, so with a 100 Hz stream and a timer-driven loop that is up to 10 ms plus the
  cycle's time by construction).  ``ground=True`` adds a ground station (a Zenoh subscriber to
  all of the vehicle's telemetry): the service then publishes every cycle at once, and Zenoh
  transmits it.  ``pin=True`` (the default) runs the service on a core of its own, as
  ``deploy/install.sh`` configures it (``CPUAffinity=``), and ``sitl serve`` -- on a vehicle
  the Pixhawk, a separate board -- on the others; ``pin=False`` lets the scheduler place both.
  ``realtime_priority`` sets ``scheduling.realtime_priority`` (:mod:`companion.service.scheduling`);
  the bench flies it at 50, as the deployed example configuration does, beside the default.
  ``idle_polled`` (root only) sets the service's core's PM QoS resume-latency limit to "n/a"
  for the hover (:func:`companion.service.scheduling.idle_latency`, what ``install.sh --idle-latency
  n/a`` sets): the core polls instead of halting, which splits the service's CPU into the
  loop's own work and the cost of coming back to cold caches.
  An unpinned service migrates between cores and starts cycles on cold caches; on a VM whose
  idle vCPU halts and whose host gives its core to other work, every cycle starts cold anyway
  (docs/benchmarks.md, "On a virtual machine and on a companion board").

``python -m lab.bench_service [--runs N] [--seconds S]`` flies the lockstep paper flight alone
over each backend, interleaved (:func:`bench_lockstep_backends`): the real-time factor and
attitude-in -> motors-out rows of ``companion bench`` in about a minute.

Targets (docs/benchmarks.md, Targets): latency p99 <= 1 ms, jitter p99 <= 0.5 ms, CPU <= 3 %, RSS <=
100 MB, lockstep >= 30x real time.
"""

from __future__ import annotations

import contextlib
import json
import os
import tempfile
import time
from pathlib import Path
from typing import NamedTuple

import numpy as np

from companion.logs.state_log import read_state_log
from companion.service.scheduling import idle_latency
from lab.experiment import MAVLINK, Autopilot, fly_experiment, sitl_args
from lab.harness import Proc, free_tcp_port, free_udp_ports

#: s after take-off at which the realtime hover switches the adaptive update on (8 s of link-up,
#: OFFBOARD, arming and climb pass before the measured hover starts)
ADAPT_AFTER_S = 1.0


def _pct(values, scale: float = 1.0) -> dict[str, float]:
    a = np.asarray([v for v in values if v is not None], dtype=float) * scale
    if a.size == 0:
        return {"p50": float("nan"), "p99": float("nan"), "n": 0}
    return {"p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99)), "n": a.size}


def _flying(records: list[dict]) -> list[dict]:
    return [r for r in records if r.get("mode") in ("takeoff", "hold") and r.get("sent")]


def bench_lockstep_paper(
    duration: float = 75.0, out_dir: str | Path | None = None, autopilot: Autopilot = MAVLINK
) -> dict:
    """Real-time factor and sensor-to-actuator latency (attitude in -> motors out) of the
    lockstep paper flight over ``autopilot``'s link."""
    with tempfile.TemporaryDirectory() as tmp:
        result = fly_experiment(out_dir or tmp, duration=duration, t_on=min(23.0, duration / 2),
                                autopilot=autopilot)  # fmt: skip
        if result.state_log is None:
            raise RuntimeError("the lockstep flight wrote no state log")
        records = _flying(read_state_log(result.state_log).records)
    sim = records[-1]["t"] - records[0]["t"]
    wall = records[-1]["wall"] - records[0]["wall"]
    return {
        "flight_sim_s": sim,
        "flight_wall_s": wall,
        "realtime_factor": sim / wall,
        "process_wall_s": result.wall_s,
        "latency_us": _pct(r["latency_us"] for r in records),
        "period_us": _pct(np.diff([r["wall"] for r in records]), 1e6),
    }


def _cpu_seconds(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    return float("nan")


def core_split(available: set[int] | None = None) -> tuple[set[int], set[int]] | None:
    """(the service's CPU, the SITL's CPUs): the highest available CPU for the service, the
    rest for the SITL; None with fewer than two CPUs."""
    cpus = sorted(os.sched_getaffinity(0) if available is None else available)
    if len(cpus) < 2:
        return None
    return {cpus[-1]}, set(cpus[:-1])


def bench_realtime_hover(
    hover_s: float = 10.0,
    pin: bool = True,
    ground: bool = False,
    realtime_priority: int = 0,
    idle_polled: bool = False,
    autopilot: Autopilot = MAVLINK,
) -> dict:
    """CPU, RSS, period jitter and attitude age of the realtime service in hover over
    ``autopilot``'s link (``pin``: on
    a core of its own, see the module docstring).  ``ground``: a Zenoh subscriber to all of
    the vehicle's telemetry in this process (a ground station), so that the service publishes
    every cycle as it is produced; without one it publishes in batches (docs/telemetry.md).
    ``telemetry_per_s``: the samples that subscriber received per second of the hover.
    ``realtime_priority``: ``scheduling.realtime_priority`` of the service; whether it was
    granted is ``realtime_applied`` (from the service's ``scheduling`` event).  ``idle_polled``
    (with ``pin``): the service's core limited to polling when idle (:func:`idle_latency`
    "n/a"), so the vCPU never halts between cycles and the host does not empty its caches
    meanwhile: the service's CPU with and without it splits the figure into the loop's own
    work and the cost of coming back to cold caches (docs/benchmarks.md)."""
    from companion.telemetry.session import open_session, session_config

    split = core_split() if pin else None
    service_cpus, sitl_cpus = split if split is not None else (None, None)
    names = ("offboard_bind", "offboard_target", "mocap")
    ports = dict(zip(names, free_udp_ports(len(names)), strict=True))
    zenoh_endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    received = [0]
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp)
        cfg = out / "companion.toml"
        cfg.write_text(
            f'[link]\nurl = "udpin:127.0.0.1:{ports["offboard_target"]}"\n'
            f'[mocap]\nlisten = "127.0.0.1:{ports["mocap"]}"\n'
            f'[telemetry]\nlisten = ["{zenoh_endpoint}"]\n'
            f'[logging]\ndirectory = "{out / "logs"}"\nlevel = "warning"\n'
            f"[sequence]\nadapt_after = {ADAPT_AFTER_S}\nauto_arm = true\nauto_takeoff = true\n"
            f'run_state = "{out / "run-state.json"}"\n'
            f"[scheduling]\nrealtime_priority = {realtime_priority}\n"
            + (f'[autopilot]\nbackend = "px4-dds"\npx4_version = "{autopilot.px4_version}"\n'
               f"domain_id = {autopilot.domain_id}\n" if autopilot.backend == "px4-dds" else "")
        )  # fmt: skip
        args = sitl_args(ports, lockstep=False, vehicle="quad_x", seed=1, autopilot=autopilot)
        companion = Proc(["-m", "companion", "run", "--config", str(cfg)], out / "c.out",
                         cpus=service_cpus)  # fmt: skip
        sitl = Proc(args, out / "s.out", cpus=sitl_cpus)
        session = None
        idle = contextlib.ExitStack()
        try:
            if idle_polled and service_cpus:
                idle.enter_context(idle_latency(service_cpus))
            if ground:
                session = open_session(session_config(connect=[zenoh_endpoint]))
                session.declare_subscriber("adaptive/**", lambda _: received.__setitem__(
                    0, received[0] + 1))  # fmt: skip
            time.sleep(8.0)  # link up, OFFBOARD, arm, climb to the set-point
            cpu0, w0, n0 = _cpu_seconds(companion.pid), time.monotonic(), received[0]
            time.sleep(hover_s)
            wall = time.monotonic() - w0
            cpu = (_cpu_seconds(companion.pid) - cpu0) / wall
            telemetry_per_s = (received[0] - n0) / wall
            rss = _rss_mb(companion.pid)
        finally:
            if session is not None:
                session.close()
            idle.close()
            companion.stop()
            sitl.stop()
        log = read_state_log(out / "logs" / "latest.state.jsonl")
        records = [r for r in log.records if r.get("mode") == "hold" and r.get("sent")]
        applied = any(e["event"] == "scheduling" and "SCHED_FIFO" in e["detail"]
                      for e in log.events)  # fmt: skip
    periods = np.diff([r["wall"] for r in records])
    return {
        "hover_s": hover_s,
        "service_cpus": sorted(service_cpus) if service_cpus else None,
        "cpu_percent": 100.0 * cpu,
        "telemetry_per_s": telemetry_per_s,
        "rss_mb": rss,
        "period_mean_us": float(np.mean(periods) * 1e6),
        "jitter_us": _pct(np.abs(periods - 0.02), 1e6),
        "attitude_age_us": _pct(r["latency_us"] for r in records),
        "adapting_fraction": float(np.mean([bool(r.get("adapting")) for r in records])),
        "realtime_priority": realtime_priority,
        "realtime_applied": applied,
        "idle_polled": bool(idle_polled and service_cpus),
    }


def bench_backends(lockstep_s: float = 30.0, hover_s: float = 10.0, runs: int = 3,
                   domain_id: int = 57) -> dict:  # fmt: skip
    """Each autopilot backend in the same run, interleaved ``runs`` times (a shared host's
    state drifts): the lockstep paper flight (real-time factor; attitude-in -> motors-out
    latency) and the pinned realtime hover (CPU, period jitter), over MAVLink and over PX4
    1.16's DDS topics on ``domain_id``.  ``{"mavlink": ..., "px4-dds": ...}``, each the run of
    median real-time factor / CPU, and ``cpu_ratio`` and ``realtime_factor_ratio`` (px4-dds /
    mavlink, medians)."""
    backends = {"mavlink": MAVLINK, "px4-dds": Autopilot("px4-dds", "1.16", domain_id)}
    lock: dict[str, list[dict]] = {k: [] for k in backends}
    hover: dict[str, list[dict]] = {k: [] for k in backends}
    for _ in range(runs):
        for key, ap in backends.items():
            lock[key].append(bench_lockstep_paper(lockstep_s, autopilot=ap))
            hover[key].append(bench_realtime_hover(hover_s, autopilot=ap))
    out: dict = {}
    for key in backends:
        ls = sorted(lock[key], key=lambda r: r["realtime_factor"])[len(lock[key]) // 2]
        rt = sorted(hover[key], key=lambda r: r["cpu_percent"])[len(hover[key]) // 2]
        out[key] = {"lockstep": ls, "realtime": rt,
                    "runs_realtime_factor": [r["realtime_factor"] for r in lock[key]],
                    "runs_cpu_percent": [r["cpu_percent"] for r in hover[key]]}  # fmt: skip
    out["cpu_ratio"] = out["px4-dds"]["realtime"]["cpu_percent"] / max(
        out["mavlink"]["realtime"]["cpu_percent"], 1e-9
    )
    out["realtime_factor_ratio"] = out["px4-dds"]["lockstep"]["realtime_factor"] / max(
        out["mavlink"]["lockstep"]["realtime_factor"], 1e-9
    )
    return out


def bench_io_floor(duration_s: float = 10.0, pin: bool = True) -> dict:
    """The CPU of the service's I/O alone, for reference: this process, on the core the service
    would have, wakes at 50 Hz as the service does (1 ns timer slack, one blocking wait per
    cycle), drains the link and mocap sockets as the service does (poll, then read, with kernel
    receive stamps) and sends one pre-packed SET_ACTUATOR_CONTROL_TARGET per cycle to a
    realtime ``sitl serve`` -- no decoding, no control law, no logs, no telemetry.  What
    ``companion run`` costs above this is the Python work of the cycle."""
    import select
    import socket

    from companion.autopilot.mavlink_link import _ACTUATOR_TARGET
    from companion.io import rx_stamps
    from companion.io.clock import precise_timers
    from companion.mavlink.codec import pack_frame
    from companion.mavlink.env import mavlink
    from companion.service.config import LinkConfig

    names = ("offboard_bind", "offboard_target", "mocap")
    ports = dict(zip(names, free_udp_ports(len(names)), strict=True))
    split = core_split() if pin else None
    mine = os.sched_getaffinity(0)
    socks = []
    for name in ("offboard_target", "mocap"):
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sock.bind(("127.0.0.1", ports[name]))
        sock.setblocking(False)
        rx_stamps.enable(sock)
        socks.append(sock)
    drains = [(sock, rx_stamps.waiting(sock).poll) for sock in socks]  # as the service drains
    autopilot = ("127.0.0.1", ports["offboard_bind"])
    mav = mavlink.MAVLink(None, srcSystem=245, srcComponent=mavlink.MAV_COMP_ID_ONBOARD_COMPUTER)
    unused = LinkConfig().unused_streams  # the streams the service switches off
    interval = mavlink.MAV_CMD_SET_MESSAGE_INTERVAL
    setup = [
        mav.command_long_encode(1, 1, interval, 0, getattr(mavlink, f"MAVLINK_MSG_ID_{n}"), -1,
                                0, 0, 0, 0, 0).pack(mav)
        for n in unused
    ]  # fmt: skip
    frame = pack_frame(_ACTUATOR_TARGET, (0, *[0.0] * 8, 0, 1, 1), 0, 245, 191)
    with tempfile.TemporaryDirectory() as tmp:
        args = sitl_args(ports, lockstep=False, vehicle="quad_x", seed=1)
        sitl = Proc(args, Path(tmp) / "s.out", cpus=split[1] if split else None)
        try:
            if split:
                os.sched_setaffinity(0, split[0])
            precise_timers()
            time.sleep(1.0)
            for msg in setup:
                socks[0].sendto(msg, autopilot)
            time.sleep(1.0)
            received, cycles = 0, 0
            cpu0, w0 = time.thread_time(), time.monotonic()
            deadline = w0
            while deadline - w0 < duration_s:
                deadline += 0.02
                select.select([], [], [], max(0.0, deadline - time.monotonic()))
                for sock, waiting in drains:
                    while waiting(0):
                        rx_stamps.recv_stamped(sock, 65535)
                        received += 1
                socks[0].sendto(frame, autopilot)
                cycles += 1
            wall = time.monotonic() - w0
            cpu = time.thread_time() - cpu0
        finally:
            os.sched_setaffinity(0, mine)
            sitl.stop()
            for sock in socks:
                sock.close()
    return {
        "duration_s": wall,
        "cpu_percent": 100.0 * cpu / wall,
        "datagrams_per_cycle": received / max(cycles, 1),
        "service_cpus": sorted(split[0]) if split else None,
    }


#: a 50 Hz sleeper on one CPU (argv: its seconds): how late each wake is, as JSON in ms
_WAKE_PROBE = """
import json, sys, time
from companion.io.clock import precise_timers
precise_timers()
late, t = [], time.monotonic()
end = t + float(sys.argv[1])
while t < end:
    t += 0.02
    time.sleep(max(0.0, t - time.monotonic()))
    late.append((time.monotonic() - t) * 1e3)
print(json.dumps(late))
"""


def bench_cpu_wakes(duration_s: float = 20.0) -> dict:
    """For each CPU, how late a 50 Hz timer wake-up comes when nothing else runs there: one
    sleeper process pinned to each CPU, all at once, for ``duration_s`` (the service does this
    at every cycle).  A CPU that stalls for milliseconds now and then (interrupts, kernel work,
    or on a VM the host) is one to keep the service off: ``install.sh --cpu``.  ``{cpu: {p50,
    p99 (ms), max_ms, over_5ms}}``."""
    with tempfile.TemporaryDirectory() as tmp:
        procs = {
            cpu: Proc(["-c", _WAKE_PROBE, str(duration_s)], Path(tmp) / f"cpu{cpu}.out", cpus={cpu})
            for cpu in sorted(os.sched_getaffinity(0))
        }
        try:
            for proc in procs.values():
                proc.wait(timeout=duration_s + 30.0)
        finally:
            for proc in procs.values():
                proc.stop()
        out = {}
        for cpu in procs:
            late = json.loads((Path(tmp) / f"cpu{cpu}.out").read_text())
            out[str(cpu)] = {
                **_pct(late),
                "max_ms": max(late),
                "over_5ms": sum(x > 5.0 for x in late),
            }
    return out


class HoverVariant(NamedTuple):
    """One configuration of :func:`bench_realtime_hover` and its label in the bench table."""

    pin: bool
    ground: bool
    realtime_priority: int
    idle_polled: bool
    label: str


REALTIME_VARIANTS = {
    "service_realtime": HoverVariant(True, False, 0, False, "own core"),
    "service_realtime_fifo": HoverVariant(True, False, 50, False, "own core, FIFO"),
    "service_realtime_ground": HoverVariant(True, True, 0, False, "own core + ground"),
    "service_realtime_unpinned": HoverVariant(False, False, 0, False, "unpinned"),
    "service_realtime_polled": HoverVariant(True, False, 0, True, "own core, polled"),
}


def bench_realtime_pinned_and_unpinned(hover_s: float = 10.0, runs: int = 3) -> dict:
    """:func:`bench_realtime_hover` in each of :data:`REALTIME_VARIANTS` (pinned, pinned on
    SCHED_FIFO, pinned with a ground subscriber, unpinned, pinned with its core polling when
    idle), ``runs`` times each, interleaved (the host's state drifts between runs on a shared
    VM): ``{key: ...}`` for each key, the run of median CPU with every run's CPU and jitter
    p99 beside it (``runs_cpu_percent``, ``runs_jitter_p99_us``); ``{key: {"skipped": why}}``
    for a variant this machine cannot fly."""
    skipped = _unavailable_variants()
    results: dict[str, list[dict]] = {key: [] for key in REALTIME_VARIANTS if key not in skipped}
    for _ in range(runs):
        for key in results:
            v = REALTIME_VARIANTS[key]
            results[key].append(
                bench_realtime_hover(hover_s, v.pin, v.ground, v.realtime_priority, v.idle_polled)
            )
    out: dict[str, dict] = {key: {"skipped": why} for key, why in skipped.items()}
    for key, runs_of in results.items():
        rs = sorted(runs_of, key=lambda r: r["cpu_percent"])
        out[key] = {
            **rs[len(rs) // 2],
            "runs_cpu_percent": [r["cpu_percent"] for r in runs_of],
            "runs_jitter_p99_us": [r["jitter_us"]["p99"] for r in runs_of],
        }
    return out


def _unavailable_variants() -> dict[str, str]:
    """{key: why} for the variants this machine cannot fly: the polled idle needs a core of
    its own and a writable PM QoS limit (root)."""
    split = core_split()
    if split is None:
        return {"service_realtime_polled": "not measured: fewer than two CPUs"}
    try:
        with idle_latency(split[0]):
            pass
    except OSError as exc:
        return {"service_realtime_polled": f"not measured (needs root): {exc.strerror}"}
    return {}


def bench_lockstep_backends(lockstep_s: float = 30.0, runs: int = 5,
                            domain_id: int = 57) -> dict[str, list[dict]]:  # fmt: skip
    """The lockstep paper flight alone over each backend (:func:`bench_lockstep_paper`),
    interleaved ``runs`` times, the backends' order turned each run (a shared host's state
    drifts): ``{"mavlink": [run, ...], "px4-dds": [...]}``, each run with the 1-min load
    average at its start (``load_average``)."""
    backends = [("mavlink", MAVLINK), ("px4-dds", Autopilot("px4-dds", "1.16", domain_id))]
    out: dict[str, list[dict]] = {key: [] for key, _ in backends}
    for i in range(runs):
        for key, ap in backends[i % 2 :] + backends[: i % 2]:
            load = os.getloadavg()[0]
            out[key].append(
                {**bench_lockstep_paper(lockstep_s, autopilot=ap), "load_average": load}
            )
    return out


def main(argv: list[str] | None = None) -> int:
    """``python -m lab.bench_service [--runs N] [--seconds S]``: the lockstep rows of
    ``companion bench`` for both backends (:func:`bench_lockstep_backends`), each run and the
    medians."""
    import argparse

    parser = argparse.ArgumentParser(prog="python -m lab.bench_service")
    parser.add_argument("--runs", type=int, default=5, help="runs of each backend (default 5)")
    parser.add_argument("--seconds", type=float, default=30.0, help="flight, s (default 30)")
    args = parser.parse_args(argv)
    results = bench_lockstep_backends(args.seconds, args.runs)
    for key, runs_of in results.items():
        for r in runs_of:
            print(f"{key:8s} load {r['load_average']:4.2f}  {_lockstep_line(r)}")
    medians = {}
    for key, runs_of in results.items():
        medians[key] = median = {
            "realtime_factor": float(np.median([r["realtime_factor"] for r in runs_of])),
            "latency_us": {
                q: float(np.median([r["latency_us"][q] for r in runs_of])) for q in ("p50", "p99")
            },
        }
        print(f"{key:8s} median of {len(runs_of)}: {_lockstep_line(median)}")
    ratio = medians["px4-dds"]["realtime_factor"] / max(medians["mavlink"]["realtime_factor"], 1e-9)
    print(f"px4-dds / mavlink real-time factor, medians of the same runs: {ratio:.2f}")
    return 0


def _lockstep_line(r: dict) -> str:
    lat = r["latency_us"]
    return (f"{r['realtime_factor']:5.1f}x real time, attitude in -> motors out "
            f"p50 {lat['p50']:5.0f} us, p99 {lat['p99']:5.0f} us")  # fmt: skip


if __name__ == "__main__":
    raise SystemExit(main())
