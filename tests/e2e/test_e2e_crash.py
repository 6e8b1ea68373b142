"""End to end: a vehicle that loses two motors in hold over each backend.
``sitl serve --motor-failure 8:0,2`` takes two rotors' thrust (both front, on the paper vehicle)
after 8 armed seconds;
the vehicle comes down, the core's crash failsafe (ground contact, or a tumble on the way) stops
the motors, the sequence disarms with force, and with ``exit_when_landed`` the service ends
with status 1 (a crash, not a landing)."""

from __future__ import annotations

import json

import pytest

from tests.e2e_helpers import start_flight, wait_for

pytestmark = pytest.mark.slow


@pytest.mark.parametrize("backend", ["mavlink", "px4-dds"])
def test_two_lost_motors_stop_the_rest_and_disarm(tmp_path, backend, request):
    dds = request.getfixturevalue("domain_id") if backend == "px4-dds" else None
    flight = start_flight(
        tmp_path,
        sitl_flags=("--motor-failure", "8:0,2"),
        sequence={"exit_when_landed": True},
        dds_domain=dds,
    )
    try:
        assert wait_for(lambda: flight.companion.popen.poll() is not None, 60.0), (
            flight.companion.output()[-3000:]
        )
        out = flight.companion.output()
        assert flight.companion.popen.poll() == 1, out[-3000:]
        assert "crashed, motors stopped: " in out
        log = flight.state_log()
        (crash,) = [e for e in log.events if e["event"] == "failsafe"
                    and e["detail"].endswith(": motors stopped")]  # fmt: skip
        assert crash["detail"].startswith(("down in hold: ", "tumbled: ")), crash
        held = [r for r in log.records if r["mode"] == "hold"]
        assert held and held[-1]["t"] < crash["t"]
        after = [r for r in log.records if r["t"] > crash["t"]]
        assert after and all(r["c"] == [0.0] * 4 and r["mode"] == "idle" for r in after)
        assert "landed and disarmed: exiting" in out and "disarm not confirmed" not in out
        # a restart (systemd's Restart=on-failure) holds on the ground: no spin-up by itself
        run_state = json.loads((tmp_path / "run-state.json").read_text())
        assert run_state["state"] == "crashed"
        assert crash["detail"] == run_state["detail"] + ": motors stopped"
    finally:
        flight.stop()
