"""``ground`` command line: watch, record, report, convert, live, mocap-relay, command."""

from __future__ import annotations

import argparse
import json
import queue
import signal
import struct
import sys
import threading
import time
from collections.abc import Sequence
from contextlib import contextmanager

from companion.ground.connect import add_zenoh_args, open_ground_session, wait_for_peers
from companion.ground.view import CLEAR, FleetView, render, terminal_text
from companion.io.pipes import quiet_when_closed


@contextmanager
def _stop_on_signals(stop: threading.Event):
    """SIGINT and SIGTERM set ``stop`` (so the main loop closes files cleanly)."""

    def handler(signum, frame) -> None:
        stop.set()

    old = {s: signal.signal(s, handler) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for s, h in old.items():
            signal.signal(s, h)


def _subscribe_queue(session, key: str) -> tuple[object, queue.SimpleQueue]:
    """A subscriber whose callback only queues (key, payload, receive time)."""
    q: queue.SimpleQueue = queue.SimpleQueue()

    def on_sample(sample) -> None:
        q.put((str(sample.key_expr), sample.payload.to_bytes(), time.time()))

    return session.declare_subscriber(key, on_sample), q


def _drain(q: queue.SimpleQueue, timeout: float):
    try:
        yield q.get(timeout=timeout)
    except queue.Empty:
        return
    while True:
        try:
            yield q.get_nowait()
        except queue.Empty:
            return


#: What a sink may raise on one malformed sample: counted, the loop goes on.  (OSError is
#: not among them: a full disk or a closed file ends the recording with its error.)
SAMPLE_ERRORS = (ValueError, TypeError, OverflowError, RecursionError, struct.error,
                 KeyError, IndexError, AttributeError)  # fmt: skip


class SampleGuard:
    """Hands each sample to ``sink``; one that fails with :data:`SAMPLE_ERRORS` is counted
    in ``failed`` (the first one said on stderr) instead of ending the loop."""

    def __init__(self, tool: str, sink) -> None:
        self.tool, self.sink, self.failed = tool, sink, 0

    def __call__(self, key: str, payload: bytes, rx: float) -> None:
        try:
            self.sink(key, payload, rx)
        except SAMPLE_ERRORS as exc:
            self.failed += 1
            if self.failed == 1:
                print(f"ground {self.tool}: a sample on {key!r} could not be handled "
                      f"({type(exc).__name__}: {exc}); counting such samples and going on",
                      file=sys.stderr, flush=True)  # fmt: skip


def _watch(args: argparse.Namespace) -> int:
    stop = threading.Event()
    with _stop_on_signals(stop):  # from the start: a signal while Zenoh opens is not lost
        return _watch_until(args, stop)


def _watch_until(args: argparse.Namespace, stop: threading.Event) -> int:
    fleet = FleetView()
    session = open_ground_session(args)
    sub, q = _subscribe_queue(session, f"{args.prefix}/*/**")
    update = SampleGuard("watch", fleet.update)
    deadline = time.monotonic() + (args.duration if args.duration else float("inf"))
    period = 1.0 / args.rate
    next_draw = time.monotonic() + period
    try:
        while not stop.is_set() and time.monotonic() < deadline:
            for sample in _drain(q, 0.05):
                update(*sample)
            if args.once and any(v.state for v in fleet.vehicles.values()):
                time.sleep(min(args.settle, max(deadline - time.monotonic(), 0.0)))
                for sample in _drain(q, 0.0):
                    update(*sample)
                break
            if not args.once and time.monotonic() >= next_draw:
                text = render(fleet, time.time())
                sys.stdout.write(text + "\n" if args.plain else CLEAR + text + "\n")
                sys.stdout.flush()
                next_draw += period
        print(render(fleet, time.time()))
        if args.json:
            print(json.dumps(_fleet_summary(fleet)))
    finally:
        sub.undeclare()
        session.close()
    return 0 if fleet.vehicles or not args.once else 3


def _fleet_summary(fleet: FleetView) -> dict:
    from companion.ground.view import delivery_ratio

    return {
        vid: {
            "mode": v.mode.get("mode", v.state.get("mode")),
            "t": v.state.get("t"),
            "state_samples": v.state_count,
            "state_seq": v.state_seq,
            "delivery": delivery_ratio(v),
            "samples": v.samples,
        }
        for vid, v in fleet.vehicles.items()
    }


def _record(args: argparse.Namespace) -> int:
    stop = threading.Event()
    with _stop_on_signals(stop):  # from the start: a signal while Zenoh opens is not lost
        return _record_until(args, stop)


def _record_until(args: argparse.Namespace, stop: threading.Event) -> int:
    from companion.ground.mcap_files import McapRecorder
    from companion.ground.recording import Recorder

    key = f"{args.prefix}/**"
    kind = McapRecorder if str(args.file).endswith(".mcap") else Recorder
    try:
        recorder = kind(args.file, key, flush_s=args.flush, force=args.force)
    except FileExistsError:
        raise ValueError(f"{args.file} exists; --force overwrites it") from None
    try:
        session = open_ground_session(args)
    except BaseException:
        recorder.close()
        raise
    fleet = FleetView()

    def keep(key: str, payload: bytes, rx: float) -> None:
        fleet.update(key, payload, rx)
        recorder.write(key, payload, rx)

    write = SampleGuard("record", keep)
    sub, q = _subscribe_queue(session, key)
    deadline = time.monotonic() + (args.duration if args.duration else float("inf"))
    print(f"ground record: {key} -> {args.file}", file=sys.stderr, flush=True)
    try:
        while not stop.is_set() and time.monotonic() < deadline:
            for sample in _drain(q, 0.05):
                write(*sample)
            recorder.maybe_flush()
    finally:
        sub.undeclare()
        for sample in _drain(q, 0.0):
            write(*sample)
        recorder.close()
        session.close()
    failed = f", {write.failed} not written" if write.failed else ""
    print(
        f"ground record: {recorder.samples} samples ({recorder.bad} unreadable{failed}) "
        f"in {args.file}",
        file=sys.stderr,
    )
    for line in record_coverage(fleet):
        print(f"ground record: {line}", file=sys.stderr)
    return 0


def record_coverage(fleet: FleetView) -> list[str]:
    """One line per vehicle: the state cycles recorded, the share of them between the first
    and last received, and the cycles the vehicle ran before the first received (a recording
    started late, or Zenoh still connecting: its ``seq`` n is the vehicle's n-th cycle)."""
    from companion.ground.view import delivery_ratio

    lines = []
    for vid, v in sorted(fleet.vehicles.items()):
        if v.state_seq is None:
            lines.append(f"{terminal_text(vid)}: no state samples")
            continue
        first, last = v.state_seq
        ratio = delivery_ratio(v) or 0.0
        early = (f"; its first {first - 1} cycles are not in the recording (before it "
                 "connected)" if first > 1 else "")  # fmt: skip
        lines.append(f"{terminal_text(vid)}: cycles {first}..{last}, {v.state_count} recorded "
                     f"({100.0 * ratio:.1f} %){early}")  # fmt: skip
    return lines


def _report(args: argparse.Namespace) -> int:
    from companion.ground.report import build_report

    rep = build_report(args.file, args.out, vehicles=args.vehicle, window=args.window)
    _say_what_was_skipped("report", args.file, rep.bad_lines + rep.dropped, rep.truncated,
                          rep.header_lost)  # fmt: skip
    for vid, why in rep.skipped.items():
        print(f"ground report: {vid} not reported: {why}", file=sys.stderr)
    restarted = sorted({v.split("#")[0] for v in (*rep.series, *rep.skipped) if "#" in v})
    for vid in restarted:
        print(f"ground report: {vid} restarted while recorded (seq or t went backwards): "
              f"one row per run, {vid}#2 the second", file=sys.stderr)  # fmt: skip
    print(rep.table)
    for p in rep.figures:
        print(f"figure: {p}")
    if args.json:
        with open(args.json, "w", encoding="utf-8") as fh:
            json.dump(rep.summaries, fh, indent=2)
    return 0


def _say_what_was_skipped(
    tool: str, path: str, bad: int, truncated: str, header_lost: bool = False
) -> None:
    """On stderr: how many lines (or messages) of ``path`` were skipped, whether its header
    was unreadable, and whether the file ends early."""
    if header_lost:
        print(f"ground {tool}: {path}: header line unreadable; recognised by its records",
              file=sys.stderr)  # fmt: skip
    if bad:
        print(f"ground {tool}: {path}: {bad} bad line(s) skipped (cut off, corrupt or of the "
              "wrong shape)", file=sys.stderr)  # fmt: skip
    if truncated:
        print(f"ground {tool}: {path}: file truncated ({truncated}); read up to the cut",
              file=sys.stderr)  # fmt: skip


def _convert(args: argparse.Namespace) -> int:
    from companion.ground.convert import convert

    done = convert(args.input, args.output, force=args.force)
    _say_what_was_skipped("convert", args.input, done.bad_lines, done.truncated, done.header_lost)
    print(f"ground convert: {done.what}: {done.written} written to {args.output}",
          file=sys.stderr)  # fmt: skip
    return 0


def _live(args: argparse.Namespace) -> int:
    stop = threading.Event()
    with _stop_on_signals(stop):  # from the start: a signal while Zenoh opens is not lost
        return _live_until(args, stop)


def _live_until(args: argparse.Namespace, stop: threading.Event) -> int:
    from companion.ground.live import start_live_server

    server, bridge = start_live_server(args.address)
    publish = SampleGuard("live", bridge.publish)
    host = args.address.rpartition(":")[0]
    try:
        session = open_ground_session(args)
    except BaseException:
        bridge.close()
        server.stop()
        raise
    sub, q = _subscribe_queue(session, f"{args.prefix}/**")
    deadline = time.monotonic() + (args.duration if args.duration else float("inf"))
    print(f"ground live: {args.prefix}/** -> ws://{host}:{server.port}", file=sys.stderr,
          flush=True)  # fmt: skip
    try:
        while not stop.is_set() and time.monotonic() < deadline:
            for sample in _drain(q, 0.05):
                publish(*sample)
    finally:
        sub.undeclare()
        session.close()
        bridge.close()
        server.stop()
    failed = f", {publish.failed} not published" if publish.failed else ""
    print(f"ground live: {bridge.messages} messages ({bridge.bad} unreadable{failed})",
          file=sys.stderr)  # fmt: skip
    return 0


def _mocap_relay(args: argparse.Namespace) -> int:
    from companion.core.frames import AxisMap
    from companion.ground.mocap_relay import (
        MocapRelay,
        motioncapture_frames,
        parse_options,
        parse_target,
    )

    target = parse_target(args.to)
    axes = AxisMap.parse(args.axes)
    options = parse_options(args.option or [])
    if args.hostname:
        options.setdefault("hostname", args.hostname)
    relay = MocapRelay(args.body, target, axes, args.max_rate, args.max_repeats)
    stop = threading.Event()
    if args.duration:
        timer = threading.Timer(args.duration, stop.set)
        timer.daemon = True
        timer.start()
    print(
        f"ground mocap-relay: {args.backend} body {args.body!r} axes {args.axes} -> udp {args.to}",
        file=sys.stderr,
        flush=True,
    )
    try:
        with _stop_on_signals(stop):
            frames = motioncapture_frames(args.backend, options)
            stats = relay.run(frames, stop, lambda line: print(line, flush=True), args.stats_every)
    finally:
        relay.close()
    if stats.source_error:
        print(f"ground mocap-relay: stopped: {stats.source_error}", file=sys.stderr)
        return 2
    return 0 if stats.sent else 3


def _command(args: argparse.Namespace) -> int:
    from companion.ground.command import EXIT_NO_REPLY, send_command
    from companion.io.command_words import command_from_words

    try:
        obj = command_from_words(args.words)
    except ValueError as exc:
        print(f"ground command: {exc}", file=sys.stderr)
        return 2
    session = open_ground_session(args)
    try:
        if not wait_for_peers(session, args.connect_timeout):
            print("ground command: no vehicle or router reachable", file=sys.stderr)
            return EXIT_NO_REPLY
        time.sleep(args.settle)  # let the vehicle's declarations arrive
        result = send_command(session, args.prefix, args.vehicle, obj, args.timeout)
    finally:
        session.close()
    for reply in result.replies:
        print(json.dumps(reply))
    for err in result.errors:
        print(f"error: {err}")
    if result.exit_code == EXIT_NO_REPLY:
        print(
            f"no reply from {args.prefix}/{args.vehicle}/command: not authorized, commands "
            "disabled on the vehicle, or the vehicle is unreachable",
            file=sys.stderr,
        )
    return result.exit_code


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="ground", description="Adaptive-flight ground station.")
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("watch", help="live view of every vehicle")
    add_zenoh_args(p)
    p.add_argument("--rate", type=float, default=4.0, help="redraws per second")
    p.add_argument("--once", action="store_true", help="print one view once data arrived, exit")
    p.add_argument("--settle", type=float, default=1.0, help="--once: collect this long first")
    p.add_argument("--duration", type=float, default=0.0, help="stop after this many seconds")
    p.add_argument("--plain", action="store_true", help="no ANSI screen clearing")
    p.add_argument("--json", action="store_true", help="also print a JSON summary at the end")
    p.set_defaults(func=_watch)

    p = sub.add_parser("record", help="record everything received (FILE.mcap: MCAP, else JSONL)")
    add_zenoh_args(p)
    p.add_argument("file", help="FILE.mcap for MCAP (Foxglove, PlotJuggler), else JSON Lines")
    p.add_argument("--duration", type=float, default=0.0, help="stop after this many seconds")
    p.add_argument("--flush", type=float, default=0.2,
                   help="write out what was received at least this often (s); MCAP closes "
                   "its open chunk each time")  # fmt: skip
    p.add_argument("--force", action="store_true", help="overwrite FILE if it exists")
    p.set_defaults(func=_record)

    p = sub.add_parser("report", help="table and Figs. 6-8 from a recording or a state log "
                       "(JSON Lines or MCAP)")  # fmt: skip
    p.add_argument("file")
    p.add_argument("--out", default="report", help="directory for the PNG figures")
    p.add_argument("--vehicle", action="append", help="only this vehicle (repeatable)")
    p.add_argument("--window", type=float, default=20.0, help="before/after window (s)")
    p.add_argument("--json", help="also write the before/after metrics as JSON")
    p.set_defaults(func=_report)

    p = sub.add_parser("convert", help="state log / recording / .tlog <-> MCAP (by OUT's suffix)")
    p.add_argument("input", help="a state log, a ground recording, a .tlog, or an MCAP file")
    p.add_argument("output", help="OUT.mcap, or OUT.jsonl for an MCAP input")
    p.add_argument("--force", action="store_true", help="overwrite OUT if it exists")
    p.set_defaults(func=_convert)

    p = sub.add_parser("live", help="Foxglove WebSocket server of every vehicle's telemetry")
    add_zenoh_args(p)
    p.add_argument("--address", default="127.0.0.1:8765", help="HOST:PORT of the WebSocket server")
    p.add_argument("--duration", type=float, default=0.0, help="stop after this many seconds")
    p.set_defaults(func=_live)

    p = sub.add_parser("mocap-relay", help="motion capture -> ATT_POS_MOCAP over UDP")
    p.add_argument("--backend", default="optitrack", help="motioncapture backend (or mock)")
    p.add_argument("--hostname", default="", help="mocap server address")
    p.add_argument("--option", action="append", help="KEY=VALUE for motioncapture.connect")
    p.add_argument("--body", required=True, help="the vehicle's rigid-body name")
    p.add_argument("--to", default="127.0.0.1:14600", help="companion mocap HOST:PORT")
    p.add_argument("--axes", default="yup", help="yup | zup | N,E,D axes such as x,z,-y")
    p.add_argument("--max-rate", type=float, default=0.0, help="cap the send rate (Hz)")
    p.add_argument("--max-repeats", type=int, default=0, help="identical poses before stale")
    p.add_argument("--stats-every", type=float, default=1.0, help="stats line period (s)")
    p.add_argument("--duration", type=float, default=0.0, help="stop after this many seconds")
    p.set_defaults(func=_mocap_relay)

    p = sub.add_parser("command", help="send a command to a vehicle and print the reply")
    add_zenoh_args(p)
    p.add_argument("--vehicle", default="vehicle1")
    p.add_argument("--timeout", type=float, default=3.0)
    p.add_argument("--connect-timeout", type=float, default=3.0)
    p.add_argument("--settle", type=float, default=0.3)
    p.add_argument("words", nargs="+", help="adapt on|off, setpoint X Y Z, takeoff, land, ...")
    p.set_defaults(func=_command)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return quiet_when_closed(lambda: args.func(args))  # ``ground ... | head -1``
    except (ValueError, OSError, RuntimeError) as exc:
        print(f"ground {args.command}: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
