"""Run ``sitl serve`` as a separate process, and measure its lockstep real-time factor.

:class:`ServerProcess` starts ``python -m sitl serve ...`` exactly as a user would, waits for its
``--ready-file`` (the bound ports) and always stops it (SIGINT, then SIGKILL) -- the tests and
the benchmark share it.  :func:`lockstep_rtf` flies a hover in lockstep with a minimal pymavlink
client that answers each step's final ATTITUDE with one SET_ACTUATOR_CONTROL_TARGET, and reports
simulated seconds per wall second and the round-trip times.
"""

from __future__ import annotations

import json
import math
import signal
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from companion.core.constants import G
from companion.core.dynamic_matrix import right_inverse
from companion.mavlink.env import mavlink as ml
from companion.mavlink.env import mavutil
from lab.harness import REPO, Proc
from sitl.plant.vehicle import load_vehicle


class ServerProcess:
    """``sitl serve`` in a child process; use as a context manager.

    ``args`` are the serve flags; ``--ready-file`` and ``--quiet`` are added.  After entering,
    :attr:`ports` maps link names to the bound UDP ports and :attr:`serial` is the pty path.
    """

    def __init__(self, args: list[str], *, ready_timeout: float = 15.0, quiet: bool = True,
                 log_path: str | None = None) -> None:  # fmt: skip
        self._tmp = tempfile.TemporaryDirectory(prefix="sitl-serve-")
        self.ready_file = Path(self._tmp.name) / "ready.json"
        self.log_path = Path(log_path) if log_path else Path(self._tmp.name) / "serve.log"
        self.args = [*args, "--ready-file", str(self.ready_file)] + (["--quiet"] if quiet else [])
        self.ready_timeout = ready_timeout
        self.proc: Proc | None = None
        self.ports: dict[str, int] = {}
        self.serial: str | None = None
        self.returncode: int | None = None

    def __enter__(self) -> ServerProcess:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def start(self) -> None:
        self.proc = Proc(["-m", "sitl", "serve", *self.args], self.log_path,
                         env={"MAVLINK20": "1"}, cwd=REPO)  # fmt: skip
        deadline = time.monotonic() + self.ready_timeout
        try:
            while not self.ready_file.exists():
                if not self.proc.running():
                    raise RuntimeError(f"sitl serve exited early:\n{self.log()}")
                if time.monotonic() > deadline:
                    raise TimeoutError(f"sitl serve not ready:\n{self.log()}")
                time.sleep(0.02)
            info = json.loads(self.ready_file.read_text())
        except BaseException:
            self.stop()
            raise
        self.ports = info["ports"]
        self.serial = info["serial"]

    def log(self) -> str:
        return self.proc.output() if self.proc is not None else ""

    def stop(self, timeout: float = 5.0) -> int | None:
        """SIGINT, wait, then SIGKILL; returns the exit status (idempotent)."""
        if self.proc is not None and self.returncode is None:
            self.returncode = self.proc.stop(timeout, signal.SIGINT)
        return self.returncode

    def cleanup(self) -> None:
        self.stop()
        self._tmp.cleanup()


@dataclass(frozen=True)
class RtfResult:
    """The lockstep benchmark's figures."""

    sim_seconds: float
    wall_seconds: float
    steps: int
    rtf: float
    round_trip_p50_ms: float
    round_trip_p99_ms: float
    final_altitude: float

    def summary(self) -> str:
        return (
            f"lockstep: {self.sim_seconds:.1f} s simulated in {self.wall_seconds:.2f} s wall "
            f"= {self.rtf:.1f}x real time ({self.steps} steps; round trip p50 "
            f"{self.round_trip_p50_ms:.3f} ms, p99 {self.round_trip_p99_ms:.3f} ms; "
            f"final altitude {self.final_altitude:.2f} m)"
        )


class _HoverClient:
    """A crude attitude / altitude PD on ATTITUDE and LOCAL_POSITION_NED (true allocation)."""

    def __init__(self, vehicle: str) -> None:
        params = load_vehicle(vehicle)
        self.alloc = right_inverse(params.true_matrix())
        self.z = 0.0
        self.vz = 0.0

    def command(self, att: Any, z_d: float) -> list[float]:
        roll, pitch, yaw = att.roll, -att.pitch, -att.yaw  # to the controller's frame
        p, q, r = att.rollspeed, -att.pitchspeed, -att.yawspeed
        az = G + 4.0 * (z_d - self.z) - 3.0 * self.vz
        v = np.array([az, -25 * roll - 10 * p, -25 * pitch - 10 * q, -4 * yaw - 4 * r])
        u = np.clip(self.alloc @ v, 0.0, 1.0)
        return [float(x) for x in np.sqrt(u)] + [0.0] * (8 - len(u))


def lockstep_rtf(
    duration: float = 75.0,
    *,
    vehicle: str = "paper",
    altitude: float = 0.8,
    extra_args: tuple[str, ...] = ("--no-gcs",),
    timeout: float = 120.0,
) -> RtfResult:
    """Fly a hover for ``duration`` simulated seconds in lockstep; real-time factor and RTTs.

    The client switches to OFFBOARD after streaming idle targets for 1 s, arms, and answers every
    step's final ATTITUDE with one actuator message (hovering at ``altitude``), as the companion
    does.  Mocap goes to a socket nobody reads (its cost is included).
    """
    conn = mavutil.mavlink_connection("udpin:127.0.0.1:0", source_system=1, source_component=191)
    port = conn.port.getsockname()[1]
    args = ["--clock", "lockstep", "--vehicle", vehicle, "--offboard-bind", "0",
            "--gcs-bind", "0", "--offboard-target", f"127.0.0.1:{port}", *extra_args]  # fmt: skip
    client = _HoverClient(vehicle)
    server = ServerProcess(args)
    try:
        server.start()
        if conn.recv_match(type="HEARTBEAT", blocking=True, timeout=10) is None:
            raise TimeoutError("no heartbeat from sitl serve")
        rtts: list[float] = []
        t_end_ms = None
        armed = False
        start_wall = None
        t0_ms = next_ms = 0
        deadline = time.monotonic() + timeout
        sent_at = time.perf_counter()
        _send(conn, [0.0] * 8)
        while time.monotonic() < deadline:
            msg = conn.recv_match(blocking=True, timeout=2.0)
            if msg is None:
                _send(conn, [0.0] * 8)  # lost: restart the chain
                continue
            kind = msg.get_type()
            if kind == "LOCAL_POSITION_NED":
                client.z, client.vz = -msg.z, -msg.vz
            if kind == "COMMAND_ACK" and msg.result != ml.MAV_RESULT_ACCEPTED:
                raise RuntimeError(f"sitl serve refused command {msg.command}")
            if kind != "ATTITUDE" or msg.time_boot_ms < next_ms:
                continue
            rtts.append(time.perf_counter() - sent_at)
            t_ms = msg.time_boot_ms
            next_ms = t_ms + 20
            if t_end_ms is None:
                t0_ms = t_ms
                t_end_ms = t_ms + round((duration + 1.0) * 1000)
            if not armed and t_ms - t0_ms >= 1000:
                _command(conn, ml.MAV_CMD_DO_SET_MODE, 1, 6)
                _command(conn, ml.MAV_CMD_COMPONENT_ARM_DISARM, 1)
                armed = True
                start_wall = time.perf_counter()
                t_start_ms = t_ms
            if t_ms >= t_end_ms:
                break
            c = client.command(msg, altitude) if armed else [0.0] * 8
            sent_at = time.perf_counter()
            _send(conn, c)
        else:
            raise TimeoutError("lockstep benchmark did not finish")
        wall = time.perf_counter() - (start_wall or sent_at)
        sim = (t_ms - t_start_ms) / 1000.0 if armed else 0.0
        r = np.asarray(rtts[10:] or [math.nan]) * 1e3
        return RtfResult(
            sim_seconds=sim,
            wall_seconds=wall,
            steps=round(sim / 0.02),
            rtf=sim / wall if wall > 0 else math.nan,
            round_trip_p50_ms=float(np.percentile(r, 50)),
            round_trip_p99_ms=float(np.percentile(r, 99)),
            final_altitude=client.z,
        )
    finally:
        server.cleanup()
        conn.close()


def _send(conn: Any, controls: list[float]) -> None:
    conn.mav.set_actuator_control_target_send(0, 0, 1, 1, controls)


def _command(conn: Any, command: int, *params: float) -> None:
    p = [*params, *([0.0] * (7 - len(params)))]
    conn.mav.command_long_send(1, 1, command, 0, *p)


if __name__ == "__main__":
    print(lockstep_rtf(float(sys.argv[1]) if len(sys.argv) > 1 else 75.0).summary())
