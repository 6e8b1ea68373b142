"""The learned model over one run: loaded at the start, saved while and after it is learned.

:class:`LearnedModel` is the service's use of :mod:`companion.service.model_store`:

* at the start, with ``model.load_on_start``, the saved A_hat is loaded into the controller
  (refused, with the reason: A_hat_0 is used;
  :func:`~companion.service.model_store.start_estimate`);
* with ``model.save``, A_hat is saved in the background every ``model.save_interval_s`` s of
  the loop's clock while adaptation is on and A_hat changes, in the background at touchdown,
  and synchronously at the exit -- only if the controller accepted at least one update (nothing
  learned keeps what is saved).
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from typing import Any

import numpy as np

from companion.core.dynamic_matrix import RotorEstimate
from companion.io.files import state_path
from companion.service.model_store import ModelConfig, ModelSaver, start_estimate

log = logging.getLogger("companion.service.learned_model")

#: ``event(t, kind, detail)``: an event for the service log, the state log and telemetry
EventSink = Callable[[float, str, str], None]


class LearnedModel:
    """Load and save the controller's A_hat as ``[model]`` says (one thread: the loop's)."""

    def __init__(
        self, cfg: ModelConfig, estimate: RotorEstimate, controller: Any, event: EventSink
    ) -> None:
        self.controller = controller
        path = state_path(cfg.path)
        if cfg.load_on_start:
            start = start_estimate(path, estimate, controller)
            (log.info if start.loaded else log.warning)("%s", start.message)
            event(0.0, "model", start.message)
        self.saver: ModelSaver | None = None
        if cfg.save:
            self.saver = ModelSaver(
                path, estimate, controller.a0, cfg.save_interval_s,
                on_error=lambda e: log.warning("cannot save the learned model: %s", e),
            )  # fmt: skip
        self._was_flying = False

    def on_cycle(self, t: float, flying: bool, adapting: bool) -> None:
        """After each cycle: a background save at touchdown, or when the interval is due."""
        saver = self.saver
        if saver is None or not self._learned():
            return
        if self._was_flying and not flying:
            saver.save_soon(self.controller.a_hat)
        elif adapting and saver.due(t):
            saver.maybe_save(t, self.controller.a_hat)
        self._was_flying = flying

    def save_soon(self, a_hat: np.ndarray) -> str | None:
        """Queue ``a_hat`` (an estimate from elsewhere: shadow mode's) for a background save;
        the file's path, or None when saving is off."""
        if self.saver is None:
            return None
        self.saver.save_soon(a_hat)
        return str(self.saver.path)

    def finish(self, preferred: np.ndarray | None = None) -> None:
        """At the exit: ``preferred`` (shadow mode's newest estimate) or, if the controller
        learned anything, its A_hat, written synchronously; the saver stopped."""
        saver = self.saver
        if saver is None:
            return
        if preferred is not None:
            saver.save_now(preferred)
        elif self._learned():
            saver.save_now(self.controller.a_hat)
        saver.close()

    def _learned(self) -> bool:
        stats = getattr(self.controller, "stats", None)
        return stats is not None and stats.updates > 0
