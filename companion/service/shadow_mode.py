"""Shadow mode's service side (``[control] mode = "shadow"``): the companion watches.

:class:`ShadowMode` asks the autopilot for its motor outputs, feeds them with the attitude
samples and the position filter's altitude to the pure
:class:`~companion.core.shadow.ShadowIdentifier`, and every
``control.shadow.identify_interval`` s (between cycles: shadow mode sends no setpoints, so
nothing waits on it) identifies A.  The report goes out as a ``shadow`` event; an estimate the
controller accepts becomes its A_hat (so the state log and telemetry carry it) and is saved
through :class:`~companion.service.learned_model.LearnedModel`.
"""

from __future__ import annotations

import logging
from typing import Any

from companion.autopilot.interface import Autopilot, MotorOutputs
from companion.core.errors import ConfigError
from companion.core.measurements import AttitudeSample
from companion.core.shadow import ShadowIdentifier
from companion.service.config import ServiceConfig
from companion.service.learned_model import EventSink, LearnedModel

log = logging.getLogger("companion.service.shadow_mode")


class ShadowMode:
    """The identifier between the link, the position filter and the model store."""

    def __init__(
        self, cfg: ServiceConfig, link: Autopilot, controller: Any, event: EventSink
    ) -> None:
        sc = cfg.control.shadow
        link.watch_outputs(sc.outputs, sc.output_rate_hz)
        text = (f"shadow mode: never OFFBOARD, never armed, no motor commands; reading "
                f"{sc.outputs.upper()} at {sc.output_rate_hz:g} Hz, identifying A every "
                f"{sc.identify_interval:g} s")  # fmt: skip
        log.info("%s", text)
        event(0.0, "shadow", text)
        self.controller = controller
        self.event = event
        self.mocap_timeout = cfg.failsafe.mocap_timeout
        #: its prior: the estimate the controller starts from (A_hat_0 or the loaded model)
        self.identifier = ShadowIdentifier(sc, controller.a_hat, cfg.estimate.n_rotors)

    @classmethod
    def start(
        cls, cfg: ServiceConfig, link: Autopilot, controller: Any, event: EventSink
    ) -> ShadowMode | None:
        """Shadow mode if ``control.mode`` says so, else None."""
        return cls(cfg, link, controller, event) if cfg.control.mode == "shadow" else None

    @property
    def rejected_outputs(self) -> int:
        """Motor-output messages the identifier refused (too few values, not finite)."""
        return self.identifier.rejected_outputs

    def add_attitude(self, sample: AttitudeSample) -> None:
        self.identifier.add_attitude(sample)

    def add_outputs(self, outputs: MotorOutputs) -> None:
        self.identifier.add_outputs(outputs.t, outputs.pwm)

    def add_altitude(self, t: float, positions: Any) -> None:
        """The position filter's altitude and vertical velocity at ``t`` (fresh mocap only)."""
        if positions.t is None or positions.age(t) > self.mocap_timeout:
            return
        (_, _, z), (_, _, vz) = positions.predict(t)
        self.identifier.add_altitude(t, z, vz)

    def due(self, t: float) -> bool:
        return self.identifier.due(t)

    def identify(self, t: float, model: LearnedModel) -> None:
        """One identification: reported; an estimate the controller accepts becomes its A_hat
        and is saved in the background."""
        report = self.identifier.identify(t)
        text = report.text()
        if report.result is not None:
            try:
                self.controller.reset(report.result.a)
            except ConfigError as exc:
                self.identifier.best = None
                text = f"estimate not usable ({exc.reason}): {text}"
            else:
                path = model.save_soon(report.result.a)
                if path is not None:
                    text += f"; saved to {path}"
        self.event(t, "shadow", text)

    def finish(self, model: LearnedModel) -> None:
        """At the exit: the newest accepted estimate saved (or what the controller learned)."""
        best = self.identifier.best
        model.finish(best.a if best is not None else None)
