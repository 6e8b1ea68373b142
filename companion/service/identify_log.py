"""``companion identify LOG``: A identified from a flight log, written as a model file.

The log is a PX4 ULog (``.ulg``), the companion's state log (``.jsonl``)
(:mod:`companion.logs.flight_series`) or a MAVLink telemetry log (``.tlog``: the companion's or
a ground station's, :mod:`companion.logs.tlog_series`); the prior and the model file's
vehicle are the configured estimate (``--config``, else the defaults).  For a ULog with
``CA_ROTOR*`` parameters the rotor count must match the estimate's and the layout must agree
(:func:`~companion.core.vehicle_check.layout_mismatch`: same spins, positions within 20 degrees
of direction and a factor of 2 of distance from the centre), else the identification is
refused naming the motor.
The result goes through :func:`~companion.core.identify.identify` and is written with
:func:`~companion.service.model_store.save_model`, so ``companion run`` with ``[model]
load_on_start = true`` and that ``path`` starts from it.  Exit status 0 when written, 2 when
refused (one line saying why).
"""

from __future__ import annotations

from pathlib import Path

from companion.core.adaptive import AdaptiveController
from companion.core.dynamic_matrix import nominal_matrix
from companion.core.errors import ConfigError
from companion.core.identify import IdentifyRefused, identify
from companion.core.vehicle_check import layout_mismatch
from companion.io.files import load_toml
from companion.logs.flight_series import from_state_log, from_ulog, px4_rotor_rows
from companion.logs.tlog_series import from_tlog
from companion.service.config import service_config_from_mapping
from companion.service.config_check import error_line
from companion.service.model_store import save_model


def identify_log(
    log: str | Path, config: str | Path | None, out: str | Path, partial: bool = False
) -> tuple[int, list[str]]:
    """(exit status, lines to print) of ``companion identify``."""
    try:
        cfg = service_config_from_mapping(dict(load_toml(config)) if config else {})
    except ConfigError as exc:
        return 2, [error_line(exc, config)]
    est = cfg.estimate
    a0 = nominal_matrix(est)
    try:
        suffix = Path(log).suffix
        if suffix == ".ulg":
            series, ulog = from_ulog(log)
            mismatch = layout_mismatch(est, px4_rotor_rows(ulog)) if px4_rotor_rows(ulog) else []
            if mismatch:
                raise IdentifyRefused("the log's vehicle is not the configured one: "
                                      + "; ".join(mismatch))  # fmt: skip
        elif suffix == ".jsonl":
            series = from_state_log(log)
        elif suffix == ".tlog":
            series = from_tlog(log, est.n_rotors)
        else:
            raise IdentifyRefused(f"{log}: give a PX4 ULog (.ulg), a state log (.jsonl) or a "
                                  "MAVLink telemetry log (.tlog)")  # fmt: skip
        result = identify(series, a0, partial=partial)
    except IdentifyRefused as exc:
        return 2, [f"companion identify: refused: {exc}"]
    ctl = cfg.control
    try:
        AdaptiveController(a0, ctl.gains, ctl.robustness, ctl.rate_hz).reset(result.a)
    except ConfigError as exc:
        return 2, [f"companion identify: refused: the identified A is not usable: {exc.reason}"]
    save_model(out, result.a, a0, est)
    return 0, [f"identified from {series.source}:", *("  " + line for line in result.lines()),
               f"wrote {out}: start from it with [model] path = '{out}', "
               "load_on_start = true"]  # fmt: skip
