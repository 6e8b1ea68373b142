"""An independent participant (another process, its own types from the .msg text) reads what
the transport writes on rt/fmu/in/actuator_motors and rt/fmu/in/offboard_control_mode."""

from __future__ import annotations

import json
import math
import subprocess
import sys
import time
from pathlib import Path

import pytest

from companion.autopilot.dds.transport import DdsTransport
from companion.autopilot.interface import DDS_RELEASES

ROOT = Path(__file__).resolve().parents[3]
TIMEOUT_S = 30.0


def run_peer(domain_id: int, release: str, write) -> dict:
    """Start the peer, call ``write(transport, i)`` every 20 ms until it reports, return it."""
    peer = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "tests.autopilot.dds.independent_peer",
            str(domain_id),
            release,
            "--motors",
            "20",
            "--offboard",
            "5",
            "--timeout",
            str(TIMEOUT_S),
        ],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert json.loads(peer.stdout.readline()) == {"ready": True}
        with DdsTransport(release, domain_id=domain_id) as transport:
            deadline = time.monotonic() + TIMEOUT_S + 5
            i = 0
            while peer.poll() is None and time.monotonic() < deadline:
                write(transport, i)
                i += 1
                time.sleep(0.02)
        out, _ = peer.communicate(timeout=TIMEOUT_S)
    finally:
        if peer.poll() is None:
            peer.kill()
            peer.wait(timeout=10)
    return json.loads(out.strip().splitlines()[-1])


def motors_for(i: int) -> list[float]:
    return [math.nan if m == 11 else (i % 100) / 100 + m / 1000 for m in range(12)]


@pytest.mark.parametrize("release", DDS_RELEASES)
def test_independent_reader_sees_types_qos_and_values(domain_id, release):
    def write(transport, i):
        transport.write(
            "actuator_motors",
            transport.new(
                "actuator_motors",
                timestamp=1000 + i,
                timestamp_sample=500 + i,
                reversible_flags=0b101,
                control=motors_for(i),
            ),
        )
        if i % 5 == 0:
            transport.write(
                "offboard_control_mode",
                transport.new("offboard_control_mode", timestamp=1000 + i, direct_actuator=True),
            )

    report = run_peer(domain_id, release, write)
    pubs = report["publications"]
    motors_pub = pubs["rt/fmu/in/actuator_motors"]
    offboard_pub = pubs["rt/fmu/in/offboard_control_mode"]
    assert motors_pub["type_name"] == "px4_msgs::msg::dds_::ActuatorMotors_"
    assert offboard_pub["type_name"] == "px4_msgs::msg::dds_::OffboardControlMode_"
    for pub in (motors_pub, offboard_pub):
        assert pub["Reliability"] == "Reliability.BestEffort"
        assert pub["Durability"] == "Durability.Volatile"
        assert pub["xcdr1"] is True and pub["xcdr2"] is False

    motors = report["samples"]["actuator_motors"]
    assert len(motors) >= 20
    for sample in motors:
        i = sample["timestamp"] - 1000
        assert sample["timestamp_sample"] == 500 + i
        assert sample["reversible_flags"] == 0b101
        want = motors_for(i)
        assert sample["control"][:11] == pytest.approx(want[:11], abs=1e-6)
        assert math.isnan(sample["control"][11])
    stamps = [s["timestamp"] for s in motors]
    assert stamps == sorted(stamps)

    offboard = report["samples"]["offboard_control_mode"]
    assert len(offboard) >= 5
    for sample in offboard:
        assert sample["direct_actuator"] is True
        assert not any(
            sample[k]
            for k in (
                "position",
                "velocity",
                "acceleration",
                "attitude",
                "body_rate",
                "thrust_and_torque",
            )
        )
