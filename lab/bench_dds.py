"""What one pass of the loop pays for DDS input: the cost of :meth:`DdsTransport.poll`.

    python -m lab.bench_dds [--polls N] [--domain-id D] [--px4-version V]

Prints median and p99 (microseconds) of one poll of the five readers with nothing pending and
with one vehicle_attitude sample pending, with and without the wake pipe, of one write of
actuator_motors, and through the backend (:class:`~companion.autopilot.dds.backend.DdsAutopilot`)
of one poll with an attitude and its rates pending and of one motor command. A stand-in for
PX4's side writes in the same process, on loopback.
"""

from __future__ import annotations

import argparse
import math
import time
from collections.abc import Callable

from companion.autopilot.dds import topics
from companion.autopilot.dds.backend import DdsAutopilot
from companion.autopilot.dds.transport import DdsTransport
from companion.autopilot.interface import AutopilotConfig, MotorCommand
from companion.autopilot.mavlink_link import LinkConfig
from companion.io.clock import RealtimeClock


def percentile(values: list[float], q: float) -> float:
    """The ``q`` quantile (0..1) of ``values`` by the nearest-rank rule."""
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, max(0, math.ceil(q * len(ordered)) - 1))]


def timed(action: Callable[[], object], before: Callable[[], object] | None, n: int) -> list[float]:
    """Microseconds of each of ``n`` calls of ``action`` (``before`` runs untimed first)."""
    out = []
    for _ in range(n):
        if before is not None:
            before()
        start = time.perf_counter_ns()
        action()
        out.append((time.perf_counter_ns() - start) / 1000)
    return out


def run(polls: int, domain_id: int, px4_version: str) -> list[tuple[str, list[float]]]:
    rows: list[tuple[str, list[float]]] = []
    px4 = DdsTransport(
        px4_version,
        domain_id=domain_id,
        inputs=topics.OUTPUTS,
        outputs=topics.INPUTS,
        writer_qos=topics.PX4_WRITER,
    )
    try:
        for wake in (False, True):
            label = "wake pipe" if wake else "no wake pipe"
            with DdsTransport(px4_version, domain_id=domain_id, wake_fd=wake) as companion:
                deadline = time.monotonic() + 10
                while companion.matched("vehicle_attitude") == 0:
                    if time.monotonic() > deadline:
                        raise RuntimeError("the stand-in writer never matched")
                    time.sleep(0.01)
                companion.poll()
                sample = px4.new("vehicle_attitude", q=[1.0, 0.0, 0.0, 0.0])

                def one_pending(companion=companion, sample=sample) -> None:
                    px4.write("vehicle_attitude", sample)
                    companion.wait(1.0)

                rows.append(
                    (f"poll, 5 readers, none pending ({label})", timed(companion.poll, None, polls))
                )
                rows.append(
                    (
                        f"poll, 5 readers, one sample ({label})",
                        timed(companion.poll, one_pending, polls),
                    )
                )
                if not wake:
                    motors = companion.new("actuator_motors", control=[0.5] * 12)
                    rows.append(
                        (
                            "write actuator_motors",
                            timed(
                                lambda c=companion, m=motors: c.write("actuator_motors", m),
                                None,
                                polls,
                            ),
                        )
                    )
        rows.extend(backend_rows(px4, polls, domain_id, px4_version))
    finally:
        px4.close()
    return rows


def backend_rows(
    px4: DdsTransport, polls: int, domain_id: int, px4_version: str
) -> list[tuple[str, list[float]]]:
    """The backend's poll (one attitude and its rates pending) and one motor command."""
    cfg = AutopilotConfig(backend="px4-dds", px4_version=px4_version, domain_id=domain_id)
    ap = DdsAutopilot(cfg, LinkConfig(), RealtimeClock())
    ap.open()
    try:
        deadline = time.monotonic() + 10
        while ap.transport.matched("vehicle_attitude") == 0:
            if time.monotonic() > deadline:
                raise RuntimeError("the stand-in writer never matched the backend")
            time.sleep(0.01)
        ap.poll()
        stamp = [0]

        def pending() -> None:  # PX4's timestamps advance: each attitude is a new one
            stamp[0] += 4000
            t = stamp[0]
            px4.write("vehicle_angular_velocity", px4.new("vehicle_angular_velocity", timestamp=t))
            px4.write("vehicle_attitude", px4.new("vehicle_attitude", timestamp=t,
                                                  q=[1.0, 0.0, 0.0, 0.0]))  # fmt: skip
            ap.transport.wait(1.0)

        produced = []
        poll = timed(lambda: produced.extend(ap.poll()), pending, polls)
        cmd = MotorCommand(0.0, (0.5, 0.5, 0.5, 0.5))
        send = timed(lambda: ap.send_motors(cmd), None, polls)
        return [
            (f"backend poll, attitude + rates ({len(produced)} samples)", poll),
            ("backend send_motors (the keep-alive follows in housekeeping)", send),
        ]
    finally:
        ap.close()


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m lab.bench_dds")
    parser.add_argument("--polls", type=int, default=2000, help="polls per row (default 2000)")
    parser.add_argument("--domain-id", type=int, default=230, help="DDS domain (default 230)")
    parser.add_argument("--px4-version", default="1.16", help="message set (default 1.16)")
    args = parser.parse_args(argv)
    print(f"PX4 {args.px4_version} types, domain {args.domain_id}, {args.polls} calls per row")
    for label, values in run(args.polls, args.domain_id, args.px4_version):
        median = percentile(values, 0.5)
        p99 = percentile(values, 0.99)
        print(f"{label:<45} median {median:8.1f} us   p99 {p99:8.1f} us")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
