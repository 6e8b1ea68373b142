"""The cycle records the service writes to its state log (``RunRecorder``)."""

from __future__ import annotations

import logging

import pytest

from companion.core.adaptive import Robustness
from companion.core.config import ControlConfig, FlightConfig
from companion.core.flight import FlightCore
from companion.service.run_logs import RunRecorder, bias_estimate
from sitl.plant.vehicle import load_vehicle
from sitl.px4.cascade import PidBaseline


class Sink:
    """A state log that keeps what it is given."""

    def __init__(self) -> None:
        self.records: list[dict] = []

    def record(self, rec: dict) -> None:
        self.records.append(rec)

    def event(self, t: float, kind: str, detail: str) -> None:
        pass


class Telemetry:
    def publish_event(self, event) -> None:
        pass


def _record(core: FlightCore) -> dict:
    sink = Sink()
    RunRecorder(sink, Telemetry(), logging.getLogger("test")).cycle(
        core.step(0.0), core, sent=False, latency_us=None, late_us=0.0
    )
    (rec,) = sink.records
    return rec


@pytest.mark.parametrize("on", [False, True])
def test_the_torque_bias_estimate_is_in_each_record_when_it_is_on(on):
    cfg = FlightConfig(control=ControlConfig(robustness=Robustness(torque_bias=on)))
    core = FlightCore(cfg)
    core.controller.d_hat = [0.01, -0.2, 0.3, 0.04]
    rec = _record(core)
    if on:
        assert rec["d_hat"] == [0.01, -0.2, 0.3, 0.04]
    else:
        assert "d_hat" not in rec and bias_estimate(core.controller) is None
    assert len(rec["a_hat"]) == 4 * core.n  # the record's other parts as before


def test_a_baseline_has_no_torque_bias_estimate():
    vehicle = load_vehicle("quad")
    core = FlightCore(FlightConfig(estimate=vehicle.estimate),
                      controller=PidBaseline(vehicle.nominal_matrix()))  # fmt: skip
    assert bias_estimate(core.controller) is None
    assert "d_hat" not in _record(core)
