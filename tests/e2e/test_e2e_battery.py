"""End to end: the autopilot's battery warning reaches the flight core over each backend.
``sitl serve --battery-endurance 40`` drains a full battery in 40 armed seconds and judges it
with PX4's default thresholds (low below 15 %, critical below 7 %); the companion, flying with
no landing of its own planned, lands once the autopilot says critical, and ends as after any
landing (``exit_when_landed``)."""

from __future__ import annotations

import pytest

from companion.service.command_socket import send_command
from tests.e2e_helpers import start_flight, wait_for

pytestmark = pytest.mark.slow


@pytest.mark.parametrize("backend", ["mavlink", "px4-dds"])
def test_a_critical_battery_lands_the_vehicle(tmp_path, backend, request):
    dds = None
    if backend == "px4-dds":
        dds = request.getfixturevalue("domain_id")
    flight = start_flight(
        tmp_path,
        sitl_flags=("--battery-endurance", "40"),
        sequence={"exit_when_landed": True},
        dds_domain=dds,
    )
    try:

        def battery():
            try:
                return send_command({"cmd": "status"}, tmp_path / "commands.sock")["battery"]
            except (OSError, KeyError, ValueError):
                return None

        assert wait_for(lambda: battery() is not None, 30.0)
        seen = battery() or {}  # as the status reply shows it (None: gone since)
        assert set(seen) in (set(), {"level", "remaining", "voltage"})
        assert wait_for(lambda: flight.companion.popen.poll() is not None, 90.0), (
            flight.companion.output()[-3000:]
        )
        out = flight.companion.output()
        assert flight.companion.popen.poll() == 0, out[-3000:]
        log = flight.state_log()
        battery = [e["detail"] for e in log.events if e["event"] == "battery"]
        assert battery[0].startswith("the autopilot says the battery is low ("), battery
        assert any(d.startswith("the autopilot says the battery is critical (") for d in battery)
        (landing,) = [e for e in log.events if e["event"] == "failsafe"
                      and e["detail"].startswith("the battery is critical")]  # fmt: skip
        assert landing["detail"].endswith(": landing")
        modes = [r["mode"] for r in log.records if r["t"] > landing["t"]]
        assert modes[0] == "land" and modes[-1] == "landed"
        assert not any(r["mode"] == "hold" for r in log.records if r["t"] > landing["t"])
    finally:
        flight.stop()
