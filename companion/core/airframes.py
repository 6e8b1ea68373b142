"""Rotor layouts in PX4's motor numbering: motor i of the companion is PX4's motor i.

Every preset is PX4's own definition of the airframe, copied from PX4-Autopilot: the control
allocation parameters ``CA_ROTORn_PX``, ``CA_ROTORn_PY`` and ``CA_ROTORn_KM`` of the airframe
files in ``ROMFS/px4fmu_common/init.d/airframes/`` (4001_quad_x, 6001_hexa_x, 7001_hexa_+,
8001_octo_x) and, for the layouts whose airframe files still name a mixer, the rotor lists of
``src/lib/mixer/MultirotorMixer/geometries/`` (quad_plus.toml, octa_plus.toml).  PX4 gives the
positions in body FRD (x forward, y right) and the spin by the sign of ``KM``: positive is a
counter-clockwise rotor seen from above (the ``CA_ROTORn_KM`` description in
``src/modules/control_allocator/module.yaml``).  Here each rotor is stored as PX4 writes it,
(px, py, km) with a unit arm, and :func:`layout` turns it into the companion's body FLU
positions (y = -py) scaled to the arm length, with ``"ccw"`` for km > 0.

The ``paper`` preset is the paper's own vehicle (Sec. IV-A: M1 front-right and M2 rear-left CW,
M3 front-left and M4 rear-right CCW), the same positions as PX4's Quadrotor X with every spin
mirrored; it keeps the paper's numbering and is never a default.

:func:`estimate_table` expands ``airframe = NAME`` and ``arm = METRES``, or
``px4_rotors = [[PX, PY, KM], ...]`` (the vehicle's ``CA_ROTORn_*`` values, read from QGroundControl
or a parameter file), in a configuration's ``[estimate]`` table into the ``positions`` and
``spins`` of :class:`~companion.core.dynamic_matrix.RotorEstimate`.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, fields
from typing import Any

from companion.core.dynamic_matrix import ARM_RANGE, RotorEstimate, check_arms, check_layout
from companion.core.errors import ConfigError

_D = math.sqrt(0.5)
_C30, _S30 = math.cos(math.radians(30.0)), 0.5
_C22, _S22 = math.cos(math.radians(22.5)), math.sin(math.radians(22.5))
CCW, CW = 0.05, -0.05  # PX4's KM: > 0 counter-clockwise


@dataclass(frozen=True)
class Airframe:
    """One rotor layout: ``rotors`` as PX4 writes them, (px, py, km), body FRD, unit arm."""

    name: str
    description: str
    source: str
    rotors: tuple[tuple[float, float, float], ...]


AIRFRAMES: dict[str, Airframe] = {
    a.name: a
    for a in (
        Airframe(
            "quad_x",
            "PX4 Quadrotor X: M1 front-right CCW, M2 rear-left CCW, M3 front-left CW, "
            "M4 rear-right CW",
            "PX4-Autopilot ROMFS/px4fmu_common/init.d/airframes/4001_quad_x",
            ((_D, _D, CCW), (-_D, -_D, CCW), (_D, -_D, CW), (-_D, _D, CW)),
        ),
        Airframe(
            "quad_plus",
            "PX4 Quadrotor +: M1 right CCW, M2 left CCW, M3 front CW, M4 rear CW",
            "PX4-Autopilot src/lib/mixer/MultirotorMixer/geometries/quad_plus.toml",
            ((0.0, 1.0, CCW), (0.0, -1.0, CCW), (1.0, 0.0, CW), (-1.0, 0.0, CW)),
        ),
        Airframe(
            "hexa_x",
            "PX4 Hexarotor X: M1 right CW, M2 left CCW, M3 front-left CW, M4 rear-right CCW, "
            "M5 front-right CCW, M6 rear-left CW",
            "PX4-Autopilot ROMFS/px4fmu_common/init.d/airframes/6001_hexa_x",
            (
                (0.0, 1.0, CW),
                (0.0, -1.0, CCW),
                (_C30, -_S30, CW),
                (-_C30, _S30, CCW),
                (_C30, _S30, CCW),
                (-_C30, -_S30, CW),
            ),
        ),
        Airframe(
            "hexa_plus",
            "PX4 Hexarotor +: M1 front CW, M2 rear CCW, M3 rear-left CW, M4 front-right CCW, "
            "M5 front-left CCW, M6 rear-right CW",
            "PX4-Autopilot ROMFS/px4fmu_common/init.d/airframes/7001_hexa_+",
            (
                (1.0, 0.0, CW),
                (-1.0, 0.0, CCW),
                (-_S30, -_C30, CW),
                (_S30, _C30, CCW),
                (_S30, -_C30, CCW),
                (-_S30, _C30, CW),
            ),
        ),
        Airframe(
            "octo_x",
            "PX4 Octorotor X: M1 front-right CW, M2 rear-left CW, M3 right-front CCW, "
            "M4 rear-right CCW, M5 front-left CCW, M6 left-rear CCW, M7 left-front CW, "
            "M8 right-rear CW",
            "PX4-Autopilot ROMFS/px4fmu_common/init.d/airframes/8001_octo_x",
            (
                (_C22, _S22, CW),
                (-_C22, -_S22, CW),
                (_S22, _C22, CCW),
                (-_C22, _S22, CCW),
                (_C22, -_S22, CCW),
                (-_S22, -_C22, CCW),
                (_S22, -_C22, CW),
                (-_S22, _C22, CW),
            ),
        ),
        Airframe(
            "octo_plus",
            "PX4 Octorotor +: M1 front CW, M2 rear CW, M3 front-right CCW, M4 rear-right CCW, "
            "M5 front-left CCW, M6 rear-left CCW, M7 left CW, M8 right CW",
            "PX4-Autopilot src/lib/mixer/MultirotorMixer/geometries/octa_plus.toml",
            (
                (1.0, 0.0, CW),
                (-1.0, 0.0, CW),
                (_D, _D, CCW),
                (-_D, _D, CCW),
                (_D, -_D, CCW),
                (-_D, -_D, CCW),
                (0.0, -1.0, CW),
                (0.0, 1.0, CW),
            ),
        ),
        Airframe(
            "paper",
            "The paper's quadrotor (Sec. IV-A): M1 front-right CW, M2 rear-left CW, "
            "M3 front-left CCW, M4 rear-right CCW (PX4's Quadrotor X positions, spins mirrored)",
            "the paper, Sec. IV-A and Fig. 4",
            ((_D, _D, CW), (-_D, -_D, CW), (_D, -_D, CCW), (-_D, _D, CCW)),
        ),
    )
}


def from_px4_rotors(
    rotors: Sequence[Sequence[float]], field: str = "px4_rotors", scale: float = 1.0
) -> tuple[tuple[tuple[float, float], ...], tuple[str, ...]]:
    """Body FLU positions (m) and spins from PX4's ``[CA_ROTORn_PX, CA_ROTORn_PY, CA_ROTORn_KM]``
    rows (body FRD, metres; KM > 0 counter-clockwise), positions times ``scale``.

    Raises :class:`ConfigError` naming ``field`` for a row that is not three finite numbers or
    a KM of zero (no spin direction)."""
    positions: list[tuple[float, float]] = []
    spins: list[str] = []
    for i, row in enumerate(rotors):
        if (
            isinstance(row, str | bytes)
            or not isinstance(row, Sequence)
            or len(row) != 3
            or not all(
                isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)
                for v in row
            )
        ):
            raise ConfigError(
                f"{field}[{i}]", f"must be [PX, PY, KM] (finite numbers), got {row!r}"
            )
        px, py, km = (float(v) for v in row)
        if km == 0.0:
            raise ConfigError(f"{field}[{i}]", "KM is 0: say the spin (> 0 CCW, < 0 CW)")
        positions.append((px * scale, -py * scale))
        spins.append("ccw" if km > 0 else "cw")
    return tuple(positions), tuple(spins)


def layout(name: str, arm: float) -> tuple[tuple[tuple[float, float], ...], tuple[str, ...]]:
    """Positions (body FLU, m, from the centre) and spins of preset ``name`` with arms of
    ``arm`` metres, in PX4's motor order (the ``paper`` preset: the paper's order)."""
    if name not in AIRFRAMES:
        raise ConfigError("estimate.airframe", f"unknown airframe {name!r}; presets: "
                          f"{', '.join(AIRFRAMES)}")  # fmt: skip
    if (
        isinstance(arm, bool)
        or not isinstance(arm, int | float)
        or not (math.isfinite(arm) and arm > 0)
    ):
        raise ConfigError("estimate.arm", f"must be a length > 0 in metres, got {arm!r}")
    lo, hi = ARM_RANGE
    if not (lo <= arm <= hi):
        raise ConfigError("estimate.arm", f"{arm:g} m is outside [{lo:g}, {hi:g}] m: the arm is "
                          "in metres, centre to hub")  # fmt: skip
    return from_px4_rotors(AIRFRAMES[name].rotors, scale=float(arm))


#: the keys that give the layout in place of ``positions`` and ``spins``
LAYOUT_KEYS = ("airframe", "arm", "px4_rotors")


def check_estimate_keys(table: Mapping[str, Any], prefix: str = "estimate") -> None:
    """An ``[estimate]`` table has only known keys, and every one of the vehicle's numbers:
    the table is required as a whole (no number of a vehicle has a default worth flying).
    ConfigError naming the first unknown key with every allowed one, or the first missing key
    with every missing one."""
    numbers = [f.name for f in fields(RotorEstimate) if f.name not in ("positions", "spins")]
    allowed = sorted({*numbers, "positions", "spins", *LAYOUT_KEYS})
    for key in table:
        if key not in allowed:
            raise ConfigError(f"{prefix}.{key}", f"unknown key; allowed keys here: {allowed}")
    missing = [k for k in numbers if k not in table]
    if not any(k in table for k in ("positions", "airframe", "px4_rotors")):
        missing.insert(0, "positions")
    if missing:
        raise ConfigError(f"{prefix}.{missing[0]}", f"is required: [{prefix}] is required as a "
                          "whole (the layout, mass, gamma, k, b, omega_max); missing: "
                          f"{', '.join(missing)}")  # fmt: skip


def estimate_table(table: Mapping[str, Any], prefix: str = "estimate") -> dict[str, Any]:
    """An ``[estimate]`` table with ``airframe`` + ``arm`` or ``px4_rotors`` replaced by the
    ``positions`` and ``spins`` they mean; any other table is returned unchanged (a copy).

    Refuses (ConfigError naming the key) a table that gives a layout two ways."""
    out = dict(table)
    given = [key for key in ("airframe", "px4_rotors", "positions") if key in out]
    if len(given) > 1:
        raise ConfigError(f"{prefix}.{given[1]}", f"give one of airframe (with arm), px4_rotors "
                          f"or positions (with spins), not {' and '.join(given)}")  # fmt: skip
    if "airframe" in out:
        if "spins" in out:
            raise ConfigError(f"{prefix}.spins", "the airframe preset sets the spins")
        if "arm" not in out:
            raise ConfigError(f"{prefix}.arm", "is required with airframe (metres, centre to hub)")
        name = out.pop("airframe")
        if not isinstance(name, str):
            raise ConfigError(f"{prefix}.airframe", f"must be a preset name, got {name!r}")
        out["positions"], out["spins"] = layout(name, out.pop("arm"))
    elif "px4_rotors" in out:
        if "spins" in out:
            raise ConfigError(f"{prefix}.spins", "px4_rotors sets the spins (the sign of KM)")
        rows = out.pop("px4_rotors")
        if isinstance(rows, str | bytes) or not isinstance(rows, Sequence):
            raise ConfigError(f"{prefix}.px4_rotors", "must be an array of [PX, PY, KM]")
        key = f"{prefix}.px4_rotors"
        out["positions"], out["spins"] = from_px4_rotors(rows, key)
        check_layout(key, key, out["positions"], out["spins"], shown=rows)
        check_arms(key, rows)
    elif "arm" in out:
        raise ConfigError(f"{prefix}.arm", "only goes with airframe")
    return out


def expand_estimate(data: Mapping[str, Any]) -> dict[str, Any]:
    """A whole configuration mapping with its ``[estimate]`` table checked whole
    (:func:`check_estimate_keys`) and through :func:`estimate_table` (a copy; a mapping without
    that table is returned as it is)."""
    out = dict(data)
    if isinstance(out.get("estimate"), Mapping):
        out["estimate"] = estimate_table(out["estimate"])
        check_estimate_keys(out["estimate"])
    return out
