"""The lockstep round trip of ``sitl serve`` over DDS against the same over MAVLink, one run.

    python -m lab.bench_sitl_dds [--steps N] [--blocks B] [--px4-version V] [--domain-id D]

Starts ``sitl serve --clock lockstep`` twice as child processes (:class:`lab.bench_server.
ServerProcess`): once with its MAVLink face (UDP on 127.0.0.1) and once with
``--interface px4-dds`` (Cyclone DDS on 127.0.0.1).  A minimal client of each sends one
actuator message (SET_ACTUATOR_CONTROL_TARGET / ``actuator_motors``) and waits for the attitude
(ATTITUDE / ``vehicle_attitude``) stamped at the end of the step it caused; that wall time is
one round trip.  The two alternate in ``blocks`` blocks of ``steps`` steps, so both see the
same host load; prints median and p99 (ms) of each and their ratio.  The vehicle stays on the
ground, disarmed: what is measured is the link and the step, not a flight.
"""

from __future__ import annotations

import argparse
import math
import time

from companion.autopilot.dds.transport import DdsTransport
from companion.autopilot.interface import DDS_DEFAULT, DDS_RELEASES
from companion.mavlink.env import mavutil
from lab.bench_dds import percentile
from lab.bench_server import ServerProcess

STEP_MS = 20
WAIT_S = 10.0


class MavlinkClient:
    def __init__(self) -> None:
        self.conn = mavutil.mavlink_connection(
            "udpin:127.0.0.1:0", source_system=1, source_component=191
        )
        self.port = self.conn.port.getsockname()[1]
        self.t_ms = 0

    def args(self) -> list[str]:
        target = f"127.0.0.1:{self.port}"
        return ["--clock", "lockstep", "--offboard-bind", "0", "--no-gcs", "--no-mocap",
                "--offboard-target", target, "--lockstep-timeout", "30"]  # fmt: skip

    def ready(self) -> None:
        if self.conn.recv_match(type="HEARTBEAT", blocking=True, timeout=WAIT_S) is None:
            raise TimeoutError("no HEARTBEAT from sitl serve")

    def step(self) -> float:
        """One round trip, s."""
        expected = self.t_ms + STEP_MS
        sent = time.perf_counter()
        self.conn.mav.set_actuator_control_target_send(0, 0, 1, 1, [0.0] * 8)
        deadline = time.monotonic() + WAIT_S
        while time.monotonic() < deadline:
            msg = self.conn.recv_match(type="ATTITUDE", blocking=True, timeout=WAIT_S)
            if msg is not None and msg.time_boot_ms >= expected:
                self.t_ms = msg.time_boot_ms
                return time.perf_counter() - sent
        raise TimeoutError(f"no ATTITUDE of t={expected} ms")

    def close(self) -> None:
        self.conn.close()


class DdsClient:
    def __init__(self, version: str, domain_id: int) -> None:
        self.version, self.domain_id = version, domain_id
        self.tr = DdsTransport(version, domain_id=domain_id)
        self.t_us = 0

    def args(self) -> list[str]:
        return ["--interface", "px4-dds", "--px4-version", self.version, "--dds-domain-id",
                str(self.domain_id), "--clock", "lockstep", "--no-mocap",
                "--lockstep-timeout", "30"]  # fmt: skip

    def ready(self) -> None:
        deadline = time.monotonic() + WAIT_S
        while not (self.tr.matched("actuator_motors") and self.tr.matched("vehicle_attitude")):
            if time.monotonic() > deadline:
                raise TimeoutError("the DDS topics of sitl serve never matched")
            time.sleep(0.01)
        self.tr.poll()

    def step(self) -> float:
        expected = self.t_us + STEP_MS * 1000
        motors = self.tr.new("actuator_motors", control=[math.nan] * 12)
        sent = time.perf_counter()
        self.tr.write("actuator_motors", motors)
        deadline = time.monotonic() + WAIT_S
        while time.monotonic() < deadline:
            for r in self.tr.poll()["vehicle_attitude"]:
                if r.data.timestamp >= expected:
                    self.t_us = r.data.timestamp
                    return time.perf_counter() - sent
            self.tr.wait(WAIT_S)
        raise TimeoutError(f"no vehicle_attitude of t={expected} us")

    def close(self) -> None:
        self.tr.close()


def run(steps: int, blocks: int, version: str, domain_id: int) -> dict[str, list[float]]:
    """Round trips, ms, of each interface."""
    clients = {"mavlink": MavlinkClient(), "px4-dds": DdsClient(version, domain_id)}
    servers = {name: ServerProcess(c.args()) for name, c in clients.items()}
    out: dict[str, list[float]] = {name: [] for name in clients}
    try:
        for name, server in servers.items():
            server.start()
            clients[name].ready()
        for c in clients.values():  # warm-up: imports, first-step caches
            for _ in range(20):
                c.step()
        for _ in range(blocks):
            for name, c in clients.items():
                out[name].extend(c.step() * 1e3 for _ in range(steps))
    finally:
        for server in servers.values():
            server.cleanup()
        for c in clients.values():
            c.close()
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--steps", type=int, default=200, help="steps per block")
    ap.add_argument("--blocks", type=int, default=5)
    ap.add_argument("--px4-version", default=DDS_DEFAULT, choices=DDS_RELEASES)
    ap.add_argument("--domain-id", type=int, default=91)
    a = ap.parse_args()
    rtts = run(a.steps, a.blocks, a.px4_version, a.domain_id)
    p50 = {k: percentile(v, 0.5) for k, v in rtts.items()}
    p99 = {k: percentile(v, 0.99) for k, v in rtts.items()}
    for name, v in rtts.items():
        print(f"{name:8s} lockstep round trip over {len(v)} steps: median {p50[name]:.3f} ms, "
              f"p99 {p99[name]:.3f} ms")  # fmt: skip
    print(f"px4-dds / mavlink: median x{p50['px4-dds'] / p50['mavlink']:.2f}, "
          f"p99 x{p99['px4-dds'] / p99['mavlink']:.2f}")  # fmt: skip


if __name__ == "__main__":
    main()
