"""Vehicle parameters for the SITL plant: the truth, and what the user believes (the estimate).

A vehicle is data (docs/design.md, Architecture): the presets live in ``sitl/plant/vehicles/*.toml``
and are loaded with :func:`load_vehicle`; :func:`vehicle_to_toml` writes a (generated) vehicle back
so that it reloads identically; :func:`random_vehicle` perturbs a symmetric preset, seeded.

Frames are the paper's: body x forward, y left, z up (FLU).  ``rotor_positions`` are measured from
the geometric centre of the frame (where the Pixhawk sits, the CM the user *assumes*, Sec. IV-B);
``cm_offset`` is the true CM from that centre, so the lever arms of eqs. (1)-(2) are
``rotor_positions - cm_offset`` (:meth:`VehicleParams.positions_from_cm`).  The per-motor command
is ``c`` in [0, 1] with ``Omega = omega_max * c``; the controller's input is ``u = c**2``.
"""

from __future__ import annotations

import math
import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from companion.core.airframes import estimate_table
from companion.core.constants import G
from companion.core.dynamic_matrix import (
    RotorEstimate,
    check_layout,
    check_positive,
    exact_matrix,
    nominal_inertia,
    nominal_matrix,
    right_inverse,
)
from companion.core.errors import ConfigError
from companion.io.files import read_text_file

VEHICLES_DIR = Path(__file__).with_name("vehicles")

Vec3 = tuple[float, float, float]
Matrix3 = tuple[Vec3, Vec3, Vec3]


@dataclass(frozen=True, kw_only=True)
class VehicleParams:
    """The true physical parameters of one multirotor, plus the user's crude estimate of them.

    Units: kg, m, kg m^2, N/(rad/s)^2 (``k``), N m/(rad/s)^2 (``b``), rad/s, s, N/(m/s),
    N m/(rad/s), N/(m/s)/(rad/s) (``rotor_drag``).  ``k`` and ``b`` are per rotor (the paper's
    prototype had CW and CCW propellers with "vastly different" b, Sec. IV-B).  ``inertia`` is
    the full tensor about the true CM in body FLU, products of inertia included (the paper's
    "non-diagonal inertia matrix").
    """

    name: str
    mass: float
    inertia: Matrix3
    rotor_positions: tuple[Vec3, ...]
    spins: tuple[str, ...]
    k: tuple[float, ...]
    b: tuple[float, ...]
    omega_max: float
    cm_offset: Vec3
    estimate: RotorEstimate
    motor_tau: float = 0.03
    linear_drag: float = 0.1
    angular_drag: float = 1e-3
    #: in-plane drag of each rotor per unit airspeed and rotor speed, N / (m/s) / (rad/s)
    #: (blade flapping and induced drag; modelled only when the plant is given aerodynamics)
    rotor_drag: float = 0.0
    description: str = ""

    @property
    def n_rotors(self) -> int:
        """N, the number of rotors."""
        return len(self.rotor_positions)

    def positions_from_cm(self) -> np.ndarray:
        """The true lever arms r_i (N x 3): rotor hubs from the true CM, body FLU, metres."""
        return np.asarray(self.rotor_positions, dtype=float) - np.asarray(self.cm_offset, float)

    def inertia_matrix(self) -> np.ndarray:
        """The inertia tensor as a 3 x 3 array."""
        return np.asarray(self.inertia, dtype=float)

    def true_matrix(self) -> np.ndarray:
        """The true dynamic matrix A = M^-1 A' (eqs. 1, 3, 5), in units of u = c**2."""
        return exact_matrix(
            self.positions_from_cm(),
            self.spins,
            self.k,
            self.b,
            self.mass,
            self.inertia_matrix(),
            self.omega_max,
        )

    def nominal_matrix(self) -> np.ndarray:
        """The controller's initial estimate A_hat_0 of eq. (4) from :attr:`estimate`."""
        return nominal_matrix(self.estimate)

    def thrust_to_weight(self) -> float:
        """Total thrust at full command over weight: sum(k_i) omega_max^2 / (m g)."""
        return sum(self.k) * self.omega_max**2 / (self.mass * G)

    def hover_u(self) -> np.ndarray:
        """u = c**2 that holds a level hover: A u = [g, 0, 0, 0] with the right inverse (eq. 6)."""
        return right_inverse(self.true_matrix()) @ np.array([G, 0.0, 0.0, 0.0])

    def hover_command(self) -> np.ndarray:
        """The per-motor command c = sqrt(u) for a level hover with the true matrix.

        Raises :class:`ConfigError` (field ``vehicle``) if that needs a command outside [0, 1].
        """
        u = self.hover_u()
        if np.any(u < -1e-12) or np.any(u > 1.0 + 1e-12):
            raise ConfigError(
                "vehicle",
                f"{self.name!r} cannot hover level: needs u = c^2 = {np.round(u, 4).tolist()}",
            )
        return np.sqrt(np.clip(u, 0.0, 1.0))

    def hover_omega(self) -> np.ndarray:
        """Steady-state rotor speeds (rad/s) at :meth:`hover_command`."""
        return self.omega_max * self.hover_command()

    def validate(self) -> VehicleParams:
        """Refuse physically meaningless data; raises :class:`ConfigError` naming the field."""
        if not isinstance(self.name, str) or not self.name:
            raise ConfigError("name", "must be a non-empty string")
        check_positive("mass", self.mass)
        check_positive("omega_max", self.omega_max)
        _check_nonnegative("motor_tau", self.motor_tau)
        _check_nonnegative("linear_drag", self.linear_drag)
        _check_nonnegative("angular_drag", self.angular_drag)
        _check_nonnegative("rotor_drag", self.rotor_drag)
        n = len(self.rotor_positions)
        for i, p in enumerate(self.rotor_positions):
            _check_vector(f"rotor_positions[{i}]", p, 3)
        _check_vector("cm_offset", self.cm_offset, 3)
        for field, values in (("spins", self.spins), ("k", self.k), ("b", self.b)):
            if len(values) != n:
                raise ConfigError(field, f"has {len(values)} entries for {n} rotors")
        for i, v in enumerate(self.k):
            check_positive(f"k[{i}]", v)
        for i, v in enumerate(self.b):
            check_positive(f"b[{i}]", v)
        check_layout("rotor_positions", "spins", self.positions_from_cm().tolist(), self.spins)
        _check_inertia("inertia", self.inertia)
        if not isinstance(self.estimate, RotorEstimate):
            raise ConfigError("estimate", "must be a RotorEstimate")
        self.estimate.validate("estimate")
        if self.estimate.n_rotors != n:
            raise ConfigError(
                "estimate.positions", f"has {self.estimate.n_rotors} rotors, vehicle has {n}"
            )
        return self


def _check_nonnegative(field: str, value: float) -> None:
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise ConfigError(field, f"must be a finite number, got {value!r}")
    if value < 0.0:
        raise ConfigError(field, f"must be >= 0, got {value}")


def _check_vector(field: str, v: Sequence[float], n: int) -> None:
    if isinstance(v, str | bytes) or not isinstance(v, Sequence) or len(v) != n:
        raise ConfigError(field, f"must be {n} numbers, got {v!r}")
    for x in v:
        if isinstance(x, bool) or not isinstance(x, int | float) or not math.isfinite(x):
            raise ConfigError(field, f"must be finite numbers, got {v!r}")


def _check_inertia(field: str, inertia: Sequence[Sequence[float]]) -> None:
    if not isinstance(inertia, Sequence) or len(inertia) != 3:
        raise ConfigError(field, "must be a 3 x 3 matrix")
    for i, row in enumerate(inertia):
        _check_vector(f"{field}[{i}]", row, 3)
    a = np.asarray(inertia, dtype=float)
    scale = float(np.max(np.abs(a)))
    if scale == 0.0 or np.max(np.abs(a - a.T)) > 1e-9 * scale:
        raise ConfigError(field, "must be symmetric and non-zero")
    if float(np.min(np.linalg.eigvalsh(a))) <= 1e-9 * scale:
        raise ConfigError(field, "must be positive definite")


# --------------------------------------------------------------------------------------------
# TOML presets


def list_presets() -> list[str]:
    """Names of the vehicle presets shipped in ``sitl/plant/vehicles/``."""
    return sorted(p.stem for p in VEHICLES_DIR.glob("*.toml"))


def load_vehicle(name_or_path: str) -> VehicleParams:
    """A preset by name (``paper``, ``quad``, ...) or a vehicle TOML file by path, validated."""
    text_path = Path(name_or_path)
    if name_or_path.endswith(".toml") or text_path.is_file():
        path = text_path
        if not path.is_file():
            raise ConfigError("vehicle", f"no such vehicle file: {name_or_path}")
    else:
        path = VEHICLES_DIR / f"{name_or_path}.toml"
        if not path.is_file():
            raise ConfigError(
                "vehicle",
                f"unknown preset {name_or_path!r}; presets: {', '.join(list_presets())}",
            )
    text = read_text_file(path)  # a ConfigError naming the file if it cannot be read as text
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ConfigError("vehicle", f"{path}: {e}") from e
    try:
        return vehicle_from_dict(data, default_name=path.stem)
    except ConfigError as e:  # the key as it was, the file in the message
        raise ConfigError(e.field, f"{e.reason} (in {path})") from None


#: the keys of a vehicle file: its top level, each ``[[rotor]]`` and its ``[estimate]``
VEHICLE_KEYS = frozenset({
    "name", "description", "mass", "inertia", "omega_max", "cm_offset", "motor_tau",
    "linear_drag", "angular_drag", "rotor_drag", "rotor", "estimate",
})  # fmt: skip
ROTOR_KEYS = frozenset({"position", "arm", "angle_deg", "height", "spin", "k", "b"})
ESTIMATE_KEYS = frozenset({
    "positions", "arms", "angles_deg", "spins", "airframe", "arm", "px4_rotors", "mass",
    "gamma", "k", "b", "omega_max",
})  # fmt: skip


def _check_keys(table: Mapping[str, Any], allowed: frozenset[str], prefix: str) -> None:
    unknown = sorted(k for k in table if k not in allowed)
    if unknown:
        where = f"{prefix}.{unknown[0]}" if prefix else unknown[0]
        raise ConfigError(where, f"unknown key; allowed here: {', '.join(sorted(allowed))}")


def vehicle_from_dict(data: Mapping[str, Any], default_name: str = "vehicle") -> VehicleParams:
    """Build and validate a vehicle from the TOML table layout documented in the presets.

    Each ``[[rotor]]`` gives either ``position = [x, y, z]`` or ``arm``, ``angle_deg`` (from +x
    towards +y) and optional ``height``; plus ``spin``, ``k`` and ``b``.  ``[estimate]`` gives
    ``positions = [[x, y], ...]`` or ``arms`` and ``angles_deg``, and ``spins`` (defaults to the
    rotors' spins), or a layout preset ``airframe`` and ``arm`` or PX4's ``px4_rotors``
    (:func:`companion.core.airframes.estimate_table`), ``mass``, ``gamma``, ``k``, ``b`` and
    ``omega_max``.
    """
    _check_keys(data, VEHICLE_KEYS, "")
    rotors = data.get("rotor")
    if not isinstance(rotors, list) or not rotors:
        raise ConfigError("rotor", "needs a [[rotor]] table per rotor")
    positions: list[Vec3] = []
    spins: list[str] = []
    ks: list[float] = []
    bs: list[float] = []
    for i, r in enumerate(rotors):
        if not isinstance(r, Mapping):
            raise ConfigError(f"rotor[{i}]", "must be a table")
        _check_keys(r, ROTOR_KEYS, f"rotor[{i}]")
        positions.append(_rotor_position(f"rotor[{i}]", r))
        spins.append(_get(r, "spin", f"rotor[{i}]"))
        ks.append(_get(r, "k", f"rotor[{i}]"))
        bs.append(_get(r, "b", f"rotor[{i}]"))
    est = data.get("estimate")
    if not isinstance(est, Mapping):
        raise ConfigError("estimate", "needs an [estimate] table")
    _check_keys(est, ESTIMATE_KEYS, "estimate")
    est = estimate_table(est)
    if "positions" in est:
        est_pos = tuple(tuple(p) for p in est["positions"])
    elif "arms" in est and "angles_deg" in est:
        if len(est["arms"]) != len(est["angles_deg"]):
            raise ConfigError("estimate.arms", "needs as many entries as estimate.angles_deg")
        est_pos = tuple(
            _polar(float(r), float(a))[:2]
            for r, a in zip(est["arms"], est["angles_deg"], strict=True)
        )
    else:
        raise ConfigError("estimate.positions", "give positions or arms and angles_deg")
    estimate = RotorEstimate(
        positions=est_pos,
        spins=tuple(est.get("spins", spins)),
        mass=_get(est, "mass", "estimate"),
        gamma=_get(est, "gamma", "estimate"),
        k=_get(est, "k", "estimate"),
        b=_get(est, "b", "estimate"),
        omega_max=_get(est, "omega_max", "estimate"),
    )
    inertia = _get(data, "inertia", "")
    if not isinstance(inertia, list) or not all(isinstance(row, list) for row in inertia):
        raise ConfigError("inertia", "must be a 3 x 3 array of arrays")
    params = VehicleParams(
        name=str(data.get("name", default_name)),
        description=str(data.get("description", "")),
        mass=_get(data, "mass", ""),
        inertia=tuple(tuple(row) for row in inertia),  # type: ignore[arg-type]
        rotor_positions=tuple(positions),
        spins=tuple(spins),
        k=tuple(ks),
        b=tuple(bs),
        omega_max=_get(data, "omega_max", ""),
        cm_offset=tuple(data.get("cm_offset", (0.0, 0.0, 0.0))),  # type: ignore[arg-type]
        motor_tau=data.get("motor_tau", 0.03),
        linear_drag=data.get("linear_drag", 0.1),
        angular_drag=data.get("angular_drag", 1e-3),
        rotor_drag=data.get("rotor_drag", 0.0),
        estimate=estimate,
    )
    return params.validate()


def _get(table: Mapping[str, Any], key: str, prefix: str) -> Any:
    field = f"{prefix}.{key}" if prefix else key
    if key not in table:
        raise ConfigError(field, "is missing")
    return table[key]


def _polar(arm: float, angle_deg: float, height: float = 0.0) -> Vec3:
    a = math.radians(angle_deg)
    return (arm * math.cos(a), arm * math.sin(a), float(height))


def _rotor_position(prefix: str, r: Mapping[str, Any]) -> Vec3:
    if "position" in r:
        p = r["position"]
        _check_vector(f"{prefix}.position", p, 3)
        return (float(p[0]), float(p[1]), float(p[2]))
    if "arm" in r and "angle_deg" in r:
        arm, ang, h = r["arm"], r["angle_deg"], r.get("height", 0.0)
        _check_vector(f"{prefix}.arm", (arm, ang, h), 3)
        check_positive(f"{prefix}.arm", arm)
        return _polar(float(arm), float(ang), float(h))
    raise ConfigError(f"{prefix}.position", "give position = [x, y, z] or arm and angle_deg")


def _fmt(x: float) -> str:
    """A float as TOML, exactly round-tripping (repr is the shortest exact form)."""
    return repr(float(x))


def _fmt_list(values: Sequence[float]) -> str:
    return "[" + ", ".join(_fmt(v) for v in values) + "]"


def vehicle_to_toml(params: VehicleParams) -> str:
    """The vehicle as TOML text that :func:`load_vehicle` reads back to an equal VehicleParams."""
    e = params.estimate
    lines = [
        f"# Vehicle {params.name!r}, written by sitl.plant.vehicle.vehicle_to_toml.",
        f"name = {_toml_str(params.name)}",
        f"description = {_toml_str(params.description)}",
        f"mass = {_fmt(params.mass)}",
        "inertia = [" + ", ".join(_fmt_list(row) for row in params.inertia) + "]",
        f"cm_offset = {_fmt_list(params.cm_offset)}",
        f"omega_max = {_fmt(params.omega_max)}",
        f"motor_tau = {_fmt(params.motor_tau)}",
        f"linear_drag = {_fmt(params.linear_drag)}",
        f"angular_drag = {_fmt(params.angular_drag)}",
        f"rotor_drag = {_fmt(params.rotor_drag)}",
        "",
    ]
    for p, s, k, b in zip(params.rotor_positions, params.spins, params.k, params.b, strict=True):
        lines += [
            "[[rotor]]",
            f"position = {_fmt_list(p)}",
            f"spin = {_toml_str(s)}",
            f"k = {_fmt(k)}",
            f"b = {_fmt(b)}",
            "",
        ]
    lines += [
        "[estimate]",
        "positions = [" + ", ".join(_fmt_list(p) for p in e.positions) + "]",
        "spins = [" + ", ".join(_toml_str(s) for s in e.spins) + "]",
        f"mass = {_fmt(e.mass)}",
        f"gamma = {_fmt(e.gamma)}",
        f"k = {_fmt(e.k)}",
        f"b = {_fmt(e.b)}",
        f"omega_max = {_fmt(e.omega_max)}",
        "",
    ]
    return "\n".join(lines)


def _toml_str(s: str) -> str:
    escaped = s.replace("\\", "\\\\").replace('"', '\\"').replace("\n", "\\n")
    return f'"{escaped}"'


# --------------------------------------------------------------------------------------------
# Generated vehicles


def symmetric_vehicle(
    n_rotors: int,
    *,
    name: str | None = None,
    mass: float = 1.07,
    arm: float = 0.18,
    k: float = 1.1e-5,
    b: float = 1.8e-7,
    omega_max: float = 820.0,
    gamma: float = 2.0,
) -> VehicleParams:
    """A symmetric X-layout vehicle whose estimate equals its geometry (eq. 4 inertia).

    Rotor i sits at angle 180/N + 360 i/N degrees (an X: no rotor on the nose), spins alternate
    cw/ccw, CM at the geometric centre; the true inertia is the diagonal guess of eq. (4).
    """
    if n_rotors < 4:
        raise ConfigError("n_rotors", f"needs at least 4 rotors, got {n_rotors}")
    pos = tuple(_polar(arm, 180.0 / n_rotors + 360.0 * i / n_rotors) for i in range(n_rotors))
    spins = tuple("cw" if i % 2 == 0 else "ccw" for i in range(n_rotors))
    est = RotorEstimate(
        positions=tuple((p[0], p[1]) for p in pos),
        spins=spins,
        mass=mass,
        gamma=gamma,
        k=k,
        b=b,
        omega_max=omega_max,
    )
    inertia = nominal_inertia(est)
    return VehicleParams(
        name=name or f"symmetric{n_rotors}",
        mass=mass,
        inertia=_as_matrix3(inertia),
        rotor_positions=pos,
        spins=spins,
        k=(k,) * n_rotors,
        b=(b,) * n_rotors,
        omega_max=omega_max,
        cm_offset=(0.0, 0.0, 0.0),
        estimate=est,
    ).validate()


def _as_matrix3(a: np.ndarray) -> Matrix3:
    return tuple(tuple(float(x) for x in row) for row in a)  # type: ignore[return-value]


_PRESET_FOR_N = {4: "quad", 6: "hexa", 8: "octa"}


def random_vehicle(
    seed: int,
    n_rotors: int = 4,
    base: VehicleParams | None = None,
    *,
    mass_spread: float = 0.3,
    k_spread: float = 0.3,
    b_spread: float = 0.5,
    arm_spread: float = 0.2,
    cm_offset_max: float = 0.01,
    inertia_product_fraction: float = 0.1,
) -> VehicleParams:
    """A seeded random perturbation of ``base`` (default: the symmetric preset with N rotors).

    Each spread is a relative half-width of a uniform draw: mass x (1 +- mass_spread); per-rotor
    k_i and b_i x (1 +- spread); arm lengths x (1 +- arm_spread) and angles +- arm_spread times
    half the angular rotor spacing (so rotors never swap places); a CM offset of norm up to
    ``cm_offset_max`` metres; principal moments scaled with the mass and x (1 +- 0.2); products
    of inertia up to ``inertia_product_fraction`` x sqrt(I_ii I_jj) (shrunk until positive
    definite).  The estimate stays the base's: what the user believes.  Same seed, same vehicle.
    With ``base`` given, ``n_rotors`` must be left at its default or equal ``base.n_rotors``.
    """
    if base is None:
        base = (
            load_vehicle(_PRESET_FOR_N[n_rotors])
            if n_rotors in _PRESET_FOR_N
            else symmetric_vehicle(n_rotors)
        )
    elif base.n_rotors != n_rotors and n_rotors != 4:
        raise ConfigError("n_rotors", f"is {n_rotors} but base has {base.n_rotors} rotors")
    for field, v, hi in (
        ("mass_spread", mass_spread, 0.9),
        ("k_spread", k_spread, 0.9),
        ("b_spread", b_spread, 0.9),
        ("arm_spread", arm_spread, 0.9),
        ("inertia_product_fraction", inertia_product_fraction, 0.5),
        ("cm_offset_max", cm_offset_max, math.inf),
    ):
        _check_nonnegative(field, v)
        if v > hi:
            raise ConfigError(field, f"must be <= {hi}, got {v}")
    rng = np.random.default_rng(seed)
    n = base.n_rotors

    def spread(width: float, size: int | None = None) -> Any:
        return 1.0 + rng.uniform(-width, width, size)

    mass_factor = float(spread(mass_spread))
    k = tuple(float(x) for x in np.asarray(base.k) * spread(k_spread, n))
    b = tuple(float(x) for x in np.asarray(base.b) * spread(b_spread, n))
    half_spacing = math.pi / n
    pos = []
    for p, f, da in zip(
        base.rotor_positions,
        spread(arm_spread, n),
        rng.uniform(-arm_spread, arm_spread, n) * half_spacing,
        strict=True,
    ):
        r = math.hypot(p[0], p[1]) * float(f)
        a = math.atan2(p[1], p[0]) + float(da)
        pos.append((r * math.cos(a), r * math.sin(a), float(p[2])))
    direction = rng.normal(size=3)
    direction /= max(float(np.linalg.norm(direction)), 1e-12)
    cm = np.asarray(base.cm_offset) + direction * cm_offset_max * float(rng.uniform()) ** (1 / 3)
    inertia = base.inertia_matrix()
    principal = np.diag(inertia) * mass_factor * spread(0.2, 3)
    products = rng.uniform(-1.0, 1.0, 3) * inertia_product_fraction
    new_inertia = np.diag(principal)
    for shrink in (1.0, 0.5, 0.25, 0.0):
        trial = np.diag(principal)
        for (i, j), f in zip(((0, 1), (0, 2), (1, 2)), products, strict=True):
            trial[i, j] = trial[j, i] = f * shrink * math.sqrt(principal[i] * principal[j])
        if float(np.min(np.linalg.eigvalsh(trial))) > 0.05 * float(np.min(principal)):
            new_inertia = trial
            break
    return replace(
        base,
        name=f"{base.name}-random-{seed}",
        description=f"random_vehicle(seed={seed}) from {base.name!r}",
        mass=base.mass * mass_factor,
        inertia=_as_matrix3(new_inertia),
        rotor_positions=tuple(pos),
        k=k,
        b=b,
        cm_offset=(float(cm[0]), float(cm[1]), float(cm[2])),
    ).validate()
