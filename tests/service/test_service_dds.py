"""The service on the px4-dds backend, end to end against the in-process fake PX4 bridge: link
up, idle stream (stopped motors + keep-alive), OFFBOARD, arming, disarm at stop."""

from __future__ import annotations

import math
import threading
import time

from companion.service.config import service_config_from_mapping
from tests.autopilot.dds.fake_px4 import NAV_OFFBOARD, FakePx4
from tests.e2e_helpers import free_udp_ports, wait_for
from tests.service.test_service import Running


class Stepping:
    """The fake PX4 stepped at ~100 Hz in a thread of its own."""

    def __init__(self, fake: FakePx4) -> None:
        self.fake = fake
        self._stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            self.fake.step()
            time.sleep(0.01)

    def close(self) -> None:
        self._stop.set()
        self.thread.join(timeout=5.0)
        self.fake.close()


def dds_service_config(tmp_path, domain_id: int):
    """The service on PX4 1.16's DDS topics of ``domain_id``, arming by itself, its files in
    ``tmp_path``."""
    (mocap,) = free_udp_ports(1)
    return service_config_from_mapping(
        {
            "autopilot": {"backend": "px4-dds", "px4_version": "1.16", "domain_id": domain_id},
            "mocap": {"listen": f"127.0.0.1:{mocap}"},
            "sequence": {"auto_arm": True, "run_state": str(tmp_path / "run-state.json")},
            "logging": {"directory": str(tmp_path)},
        }
    )


def test_service_flies_the_sequence_over_dds(tmp_path, domain_id):
    cfg = dds_service_config(tmp_path, domain_id)
    px4 = Stepping(FakePx4("1.16", domain_id))
    run = Running(cfg)
    svc, fake = run.service, px4.fake
    try:
        assert wait_for(lambda: svc.link.status.connected, 20.0)
        assert wait_for(lambda: fake.nav_state == NAV_OFFBOARD and fake.armed, 20.0)
        assert wait_for(lambda: svc.link.status.armed and svc.link.status.offboard, 5.0)
        commands = [c.command for c in fake.commands]
        assert 176 in commands and 400 in commands
        assert fake.keepalives and all(k.direct_actuator for k in fake.keepalives)
        # on the ground, not flying: every motor stopped
        assert fake.motors and all(math.isnan(c) for c in fake.motors[-1])
        assert svc.stats.sent > 0 and svc.summary()["link"]["keepalives"] > 0
    finally:
        code = run.stop()
        disarmed = wait_for(lambda: not fake.armed, 5.0)
        px4.close()
    assert code == 0 and disarmed
    assert fake.commands[-1].command == 400 and fake.commands[-1].param1 == 0.0


def test_a_refused_mode_request_is_a_warning_and_shown_in_status(tmp_path, domain_id, caplog):
    """PX4 refuses OFFBOARD (TEMPORARILY_REJECTED) at every try: one warning in words, the
    refusal and its count in the status reply while the sequence retries; gone once PX4
    accepts."""
    cfg = dds_service_config(tmp_path, domain_id)
    why = "the OFFBOARD mode request refused by the autopilot: TEMPORARILY_REJECTED (result 1)"
    px4 = Stepping(FakePx4("1.16", domain_id, ack_result=1))
    run = Running(cfg)
    svc, fake = run.service, px4.fake
    try:
        assert wait_for(lambda: any("3 times" in r for r in svc.autopilot_refusals()), 20.0)
        assert svc.autopilot_refusals()[0].startswith(why + ", ")
        assert svc.status()["autopilot_refusals"][0].startswith(why)
        warned = [r for r in caplog.records if r.levelname == "WARNING" and r.message == why]
        assert len(warned) == 1  # said once while it repeats
        fake.ack_result = None  # PX4 accepts from now on
        assert wait_for(lambda: fake.nav_state == NAV_OFFBOARD and fake.armed, 20.0)
        assert wait_for(lambda: svc.status()["autopilot_refusals"] == [], 5.0)
    finally:
        run.stop()
        px4.close()
