"""The dynamic matrix A of a multirotor (paper Sec. II, eqs. 1-5).

The controller's input is the normalized ``u_i = c_i**2`` (``c_i`` the per-motor command in
[0, 1] sent in SET_ACTUATOR_CONTROL_TARGET, ``Omega_i = Omega_max * c_i``), so every matrix here
maps ``u`` to ``[z_dd + g, wx_d, wy_d, wz_d]`` and absorbs ``Omega_max**2``
(docs/design.md, Motors and commands).

Frames are the paper's (docs/design.md, Frames): body x forward, y left, z up; rotor positions are
measured from the centre of mass.  The yaw reaction torque of rotor i is ``(-1)**c_i * b *
Omega_i**2`` with ``c_i = 1`` for a counter-clockwise rotor, so a CW rotor pushes yaw positive.

* :func:`nominal_matrix` -- the crude initial estimate ``A_hat_0`` of eq. (4): rotor positions as
  guessed, inertia from point masses ``m / (N + gamma)`` at the rotors, one k and one b.
* :func:`exact_matrix` -- the true ``A = M^-1 A'`` (eqs. 1, 3, 5) for a known geometry with
  per-rotor coefficients and a full, non-diagonal inertia tensor.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from companion.core.config_loader import check_positive
from companion.core.errors import ConfigError

SPINS = ("cw", "ccw")
MIN_ROTOR_SPACING_M = 1e-3

# Plausibility of an estimate: generous enough for any real multirotor from 100 g to 25 kg
# (a 65 mm whoop to a 2 m heavy-lift octocopter); outside them a unit is wrong (mm or cm for
# m, g for kg), not the vehicle.
#: the arm, the largest distance of a rotor from the centre, m
ARM_RANGE = (0.02, 3.0)
#: the estimated mass, kg
MASS_RANGE = (0.05, 100.0)
#: b / k, the yaw drag coefficient over the thrust coefficient, m (about 0.016 on the paper's
#: 10-inch propellers; it grows about with the propeller's diameter)
B_OVER_K_RANGE = (1e-3, 0.2)
#: the largest gamma, the airframe's mass over one rotor unit's
GAMMA_MAX = 100.0


def spin_sign(spin: str) -> float:
    """``(-1)**c``: +1 for a clockwise rotor (c = 0), -1 for counter-clockwise (c = 1)."""
    if spin == "cw":
        return 1.0
    if spin == "ccw":
        return -1.0
    raise ConfigError("spin", f"must be 'cw' or 'ccw', got {spin!r}")


@dataclass(frozen=True)
class RotorEstimate:
    """The crude prior knowledge the paper starts from (Sec. II-C and IV-B).

    ``positions`` are the *estimated* r_i = [r_x, r_y] of each rotor from the *assumed* CM, in
    metres, body FLU; ``gamma`` is the estimated mass ratio of the airframe to one rotor unit.
    """

    positions: tuple[tuple[float, float], ...]
    spins: tuple[str, ...]
    mass: float
    gamma: float
    k: float
    b: float
    omega_max: float

    @property
    def n_rotors(self) -> int:
        return len(self.positions)

    def validate(self, prefix: str = "estimate") -> None:
        check_positive(f"{prefix}.mass", self.mass)
        check_positive(f"{prefix}.gamma", self.gamma)
        check_positive(f"{prefix}.k", self.k)
        check_positive(f"{prefix}.b", self.b)
        check_positive(f"{prefix}.omega_max", self.omega_max)
        check_layout(f"{prefix}.positions", f"{prefix}.spins", self.positions, self.spins)
        check_plausible(self, prefix)


def check_arms(field: str, positions: Sequence[Sequence[float]], scale: float = 1.0) -> None:
    """Refuse rotor positions (m, from the centre, times ``scale``) that no real multirotor has:
    a rotor farther than :data:`ARM_RANGE` [1] from the centre (ConfigError ``field[i]``, i
    from 0 as the array is written), or every rotor nearer than :data:`ARM_RANGE` [0]
    (``field``)."""
    lo, hi = ARM_RANGE
    arms = [math.hypot(float(p[0]), float(p[1])) * scale for p in positions]
    for i, r in enumerate(arms):
        if r > hi:
            raise ConfigError(f"{field}[{i}]", f"motor {i + 1} is {r:.4g} m from the centre, more "
                              f"than {hi:g} m: lengths are in metres")  # fmt: skip
    if arms and max(arms) < lo:
        raise ConfigError(field, f"the largest arm is {max(arms):.3g} m, less than {lo:g} m: "
                          "lengths are in metres")  # fmt: skip


def check_plausible(est: RotorEstimate, prefix: str = "estimate") -> None:
    """Refuse an estimate no real multirotor has (a unit mistake), naming the key: the arms
    (:func:`check_arms`), the mass in :data:`MASS_RANGE`, b / k in :data:`B_OVER_K_RANGE`,
    gamma up to :data:`GAMMA_MAX`.  ``est``'s numbers are taken as finite and positive."""
    check_arms(f"{prefix}.positions", est.positions)
    lo, hi = MASS_RANGE
    if not (lo <= est.mass <= hi):
        raise ConfigError(f"{prefix}.mass", f"{est.mass:g} kg is outside [{lo:g}, {hi:g}] kg: "
                          "the mass is in kilograms")  # fmt: skip
    ratio = est.b / est.k
    lo, hi = B_OVER_K_RANGE
    if not (lo <= ratio <= hi):
        raise ConfigError(f"{prefix}.b", f"b / k = {ratio:.3g} m is outside [{lo:g}, {hi:g}] m: "
                          "b is the yaw drag coefficient, N m / (rad/s)^2, k the thrust "
                          "coefficient, N / (rad/s)^2")  # fmt: skip
    if est.gamma > GAMMA_MAX:
        raise ConfigError(f"{prefix}.gamma", f"{est.gamma:g} is more than {GAMMA_MAX:g}: gamma "
                          "is the airframe's mass over one rotor unit's (motor, propeller, "
                          "ESC)")  # fmt: skip


def check_layout(
    positions_field: str,
    spins_field: str,
    positions: Sequence[Sequence[float]],
    spins: Sequence[str],
    shown: Sequence[Sequence[float]] | None = None,
) -> None:
    """Refuse a rotor layout the control law cannot work with.

    At least four rotors, finite coordinates, no two rotors at the same place, not all on one
    line (roll and pitch would be uncontrollable), both spin directions present (yaw would be)
    and one spin per rotor.  Motors are named as PX4 numbers them, from 1; ``shown`` are the
    coordinates as the user wrote them (``px4_rotors``' FRD), default ``positions``.
    """
    n = len(positions)
    if n < 4:
        raise ConfigError(positions_field, f"needs at least 4 rotors, got {n}")
    if len(spins) != n:
        raise ConfigError(spins_field, f"has {len(spins)} entries for {n} rotors")
    for i, p in enumerate(positions):
        if len(p) < 2:
            raise ConfigError(f"{positions_field}[{i}]", "must be [x, y] in metres")
        for v in p:
            if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
                raise ConfigError(f"{positions_field}[{i}]", f"must be finite numbers, got {p}")
    for i, s in enumerate(spins):
        if s not in SPINS:
            raise ConfigError(f"{spins_field}[{i}]", f"must be 'cw' or 'ccw', got {s!r}")
    if "cw" not in spins or "ccw" not in spins:
        raise ConfigError(spins_field, "needs both cw and ccw rotors, or yaw is uncontrollable")
    xy = np.array([[float(p[0]), float(p[1])] for p in positions])
    for i in range(n):
        for j in range(i + 1, n):
            if np.hypot(*(xy[i] - xy[j])) < MIN_ROTOR_SPACING_M:
                where = [float(v) for v in (shown[i] if shown is not None else xy[i])[:2]]
                raise ConfigError(
                    positions_field, f"motors {i + 1} and {j + 1} are at the same position {where}"
                )
    centred = xy - xy.mean(axis=0)
    sv = np.linalg.svd(centred, compute_uv=False)
    if sv[-1] < 1e-6 * max(sv[0], 1e-12):
        raise ConfigError(positions_field, "rotors are collinear: roll or pitch is uncontrollable")


def nominal_matrix(est: RotorEstimate) -> np.ndarray:
    """Eq. (4): the initial estimate A_hat_0 (4 x N) from crude knowledge, in units of u = c**2.

    Row 0: k/m; row 1: (N+gamma) k r_y / (m sum r_y^2); row 2: -(N+gamma) k r_x / (m sum r_x^2);
    row 3: (N+gamma) (-1)^c b / (m sum(r_x^2 + r_y^2)); all times Omega_max**2.
    """
    est.validate()
    n = est.n_rotors
    rx = np.array([p[0] for p in est.positions], dtype=float)
    ry = np.array([p[1] for p in est.positions], dtype=float)
    sign = np.array([spin_sign(s) for s in est.spins])
    scale = (n + est.gamma) / est.mass
    sum_x2 = float(rx @ rx)
    sum_y2 = float(ry @ ry)
    a = np.empty((4, n))
    a[0] = est.k / est.mass
    a[1] = scale * est.k * ry / sum_y2
    a[2] = -scale * est.k * rx / sum_x2
    a[3] = scale * sign * est.b / (sum_x2 + sum_y2)
    return a * est.omega_max**2


def nominal_inertia(est: RotorEstimate) -> np.ndarray:
    """The diagonal inertia guess behind eq. (4): I' = m/(N+gamma) sum r_i^2 (Sec. II-C)."""
    n = est.n_rotors
    rx = np.array([p[0] for p in est.positions], dtype=float)
    ry = np.array([p[1] for p in est.positions], dtype=float)
    mi = est.mass / (n + est.gamma)
    ixx = mi * float(ry @ ry)
    iyy = mi * float(rx @ rx)
    return np.diag([ixx, iyy, ixx + iyy])


def exact_matrix(
    positions_from_cm: np.ndarray,
    spins: Sequence[str],
    k: Sequence[float],
    b: Sequence[float],
    mass: float,
    inertia: np.ndarray,
    omega_max: float,
) -> np.ndarray:
    """The true A = M^-1 A' (eqs. 1, 3, 5) for a known geometry, in units of u = c**2.

    ``positions_from_cm`` is N x 2 or N x 3 (rotor hubs from the true CM, body FLU; the z
    coordinate does not enter, since every thrust is along body z); ``k`` and ``b`` are per-rotor
    thrust and drag coefficients (N / (rad/s)^2 and N m / (rad/s)^2); ``inertia`` is the full
    3 x 3 tensor about the CM, products of inertia included.  This is the hover linearization
    of the plant in :mod:`sitl.plant.dynamics` (checked against its finite-difference Jacobian).
    """
    pos = np.asarray(positions_from_cm, dtype=float)
    kk = np.asarray(k, dtype=float)
    bb = np.asarray(b, dtype=float)
    sign = np.array([spin_sign(s) for s in spins])
    torques = np.vstack([kk * pos[:, 1], -kk * pos[:, 0], sign * bb])  # A' rows 1-3, per Omega^2
    a = np.empty((4, len(kk)))
    a[0] = kk / mass
    a[1:] = np.linalg.solve(np.asarray(inertia, dtype=float), torques)
    return a * omega_max**2


def right_inverse(a: np.ndarray) -> np.ndarray:
    """A^-1 for N = 4, A^T (A A^T)^-1 for N > 4 (eq. 6 and the remark after its proof)."""
    if a.shape[1] == 4:
        return np.linalg.inv(a)
    return a.T @ np.linalg.inv(a @ a.T)
