"""The pre-flight check of a configured vehicle: is the layout physically sane?

:func:`check_vehicle` looks at the crude estimate the controller starts from (eq. 4, A_hat_0)
and returns one line per problem, empty when the layout can fly:

* A_hat_0 has full rank 4 (judged row-scaled, so that units do not matter): else some axis
  cannot be controlled at all;
* the yaw row is balanced: as many CW as CCW rotors and a uniform command that gives no net yaw
  torque within :data:`YAW_IMBALANCE_MAX` of the total; else the hover itself needs a yaw torque
  the rotors can hardly give;
* the thrust-to-weight ratio N k Omega_max^2 / (m g) lies in :data:`THRUST_TO_WEIGHT`;
* a level hover is within reach: u = A_hat_0^+ [g, 0, 0, 0] has every rotor in (0, 1).

:func:`layout_lines` describes each motor (position, spin, where it sits) for the operator, and
names the PX4 preset the layout matches, or the preset it matches with every spin mirrored (the
paper's numbering against PX4's, the usual first-flight mistake).

:func:`layout_mismatch` compares the estimate with the autopilot's own layout, PX4's control
allocation parameters ``CA_ROTOR_COUNT`` and ``CA_ROTORn_PX`` / ``_PY`` / ``_KM`` (body FRD,
metres; ``KM > 0`` a counter-clockwise rotor: ``src/modules/control_allocator/module.yaml`` in
PX4-Autopilot), for ``companion identify`` (a ULog's parameters) and for ``companion run``
(:class:`GeometryCheck`: the parameters read from the autopilot before it may arm).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from companion.core.airframes import AIRFRAMES, from_px4_rotors, layout
from companion.core.constants import G
from companion.core.dynamic_matrix import RotorEstimate, nominal_matrix, right_inverse
from companion.core.errors import ConfigError

#: accepted range of N k Omega_max^2 / (m g): below 1.3 little is left for attitude control at
#: hover; above 15 the numbers (k, Omega_max or mass) are more likely wrong than the vehicle
THRUST_TO_WEIGHT = (1.3, 15.0)
#: largest |sum of the yaw row| / sum of its magnitudes (a uniform command's net yaw torque)
YAW_IMBALANCE_MAX = 0.2
#: smallest singular value of row-scaled A_hat_0 over its largest: below, the layout is singular
MIN_RANK_RATIO = 1e-3

AXES = ("thrust", "roll", "pitch", "yaw")
#: largest angle (deg) between a rotor's direction from the centre in the autopilot's layout
#: and in the estimate's: the arm lengths may differ, the place around the frame may not
DIRECTION_TOLERANCE_DEG = 20.0
#: largest factor between a rotor's distance from the centre in the autopilot's layout and in
#: the estimate's: a crude estimate is within it, a length in the wrong unit is not
ARM_TOLERANCE_FACTOR = 2.0


def thrust_to_weight(est: RotorEstimate) -> float:
    """N k Omega_max^2 / (m g) of the estimate (one k for every rotor, eq. 4)."""
    return est.n_rotors * est.k * est.omega_max**2 / (est.mass * G)


def thrust_to_weight_problem(est: RotorEstimate) -> str | None:
    """The line saying the thrust-to-weight ratio is outside :data:`THRUST_TO_WEIGHT`, or
    None when it is inside."""
    ratio = thrust_to_weight(est)
    lo, hi = THRUST_TO_WEIGHT
    if lo <= ratio <= hi:
        return None
    return (f"thrust-to-weight N k omega_max^2 / (m g) = {ratio:.3g} is outside "
            f"[{lo:g}, {hi:g}]: check mass, k and omega_max")  # fmt: skip


def check_vehicle(est: RotorEstimate) -> list[str]:
    """One line per reason the estimate cannot fly (see the module docstring); empty if sane."""
    est.validate()
    a0 = nominal_matrix(est)
    problems: list[str] = []
    scaled = a0 / np.abs(a0).max(axis=1, keepdims=True)
    sv = np.linalg.svd(scaled, compute_uv=False)
    if sv[-1] < MIN_RANK_RATIO * sv[0]:
        _, _, vt = np.linalg.svd(scaled.T)
        weakest = AXES[int(np.argmax(np.abs(vt[-1])))]
        problems.append(f"A_hat_0 is singular (rank < 4, smallest/largest singular value "
                        f"{sv[-1] / sv[0]:.1e}): the {weakest} axis cannot be controlled; "
                        "check positions")  # fmt: skip
    n_cw, n_ccw = est.spins.count("cw"), est.spins.count("ccw")
    yaw = a0[3]
    imbalance = abs(float(yaw.sum())) / float(np.abs(yaw).sum())
    if n_cw != n_ccw or imbalance > YAW_IMBALANCE_MAX:
        problems.append(f"yaw is unbalanced: {n_cw} CW and {n_ccw} CCW rotors, a uniform "
                        f"command gives {100 * imbalance:.0f} % of the yaw authority as net "
                        "torque; check spins")  # fmt: skip
    weak = thrust_to_weight_problem(est)
    if weak is not None:
        problems.append(weak)
    if not problems:
        u = right_inverse(a0) @ np.array([G, 0.0, 0.0, 0.0])
        bad = [i + 1 for i, x in enumerate(u) if not (0.0 < x < 1.0)]
        if bad:
            need = np.round(u, 3).tolist()
            problems.append(f"no level hover: motors {bad} would need u = c^2 outside (0, 1) "
                            f"(u = {need}); check positions and mass")  # fmt: skip
    return problems


def matching_preset(est: RotorEstimate, tol: float = 0.02) -> tuple[str, bool] | None:
    """(name, mirrored) of the airframe preset whose layout the estimate's has, up to the arm
    length (each rotor's direction within ``tol`` rad of the preset's, in order); ``mirrored``
    when every spin is the opposite; None when no preset matches."""
    angles = [math.atan2(y, x) for x, y in est.positions]
    same_places = []
    for name, frame in AIRFRAMES.items():
        if len(frame.rotors) != est.n_rotors:
            continue
        positions, spins = layout(name, 1.0)
        if all(
            abs(math.remainder(a - math.atan2(y, x), math.tau)) < tol
            for a, (x, y) in zip(angles, positions, strict=True)
        ):
            if spins == est.spins:
                return name, False
            same_places.append((name, spins))
    for name, spins in same_places:
        if all(s != t for s, t in zip(spins, est.spins, strict=True)):
            return name, True
    return None


def _where(x: float, y: float) -> str:
    fb = "front" if x > 1e-6 else "rear" if x < -1e-6 else ""
    lr = "left" if y > 1e-6 else "right" if y < -1e-6 else ""
    return "-".join(p for p in (fb, lr) if p) or "centre"


def layout_lines(est: RotorEstimate) -> list[str]:
    """One line per motor (PX4 numbering from 1) and the preset the layout matches."""
    lines = [
        f"motor {i + 1}: {_where(x, y):<11} x {x:+.3f} m, y {y:+.3f} m (FLU), {s.upper()}"
        for i, ((x, y), s) in enumerate(zip(est.positions, est.spins, strict=True))
    ]
    match = matching_preset(est)
    if match is None:
        lines.append("layout: custom (no preset matches)")
    elif not match[1]:
        lines.append(f"layout: {match[0]} ({AIRFRAMES[match[0]].description})")
    else:
        lines.append(f"layout: {match[0]}'s positions with every spin mirrored: if the autopilot "
                     f"is set up as PX4's {match[0]}, the yaw runs away at take-off")  # fmt: skip
    return lines


def _arm_ratio(x: float, y: float, ex: float, ey: float) -> float:
    """The autopilot's distance of a rotor from the centre over the estimate's, >= 1 (either
    way round); 1 when both are at the centre, inf when only one is."""
    r, er = math.hypot(x, y), math.hypot(ex, ey)
    if min(r, er) <= 0.0:
        return 1.0 if r == er else math.inf
    return max(r / er, er / r)


def layout_mismatch(est: RotorEstimate, rows: list[list[float]]) -> list[str]:
    """One line per motor whose PX4 ``[PX, PY, KM]`` row (body FRD, metres; KM > 0 CCW)
    disagrees with the estimate: the count, the spin, the direction of its position (within
    :data:`DIRECTION_TOLERANCE_DEG`), its distance from the centre (within a factor
    :data:`ARM_TOLERANCE_FACTOR`); empty when they agree.  Motors are numbered from 1
    (row 0 is PX4's motor 1)."""
    if len(rows) != est.n_rotors:
        return [f"the autopilot has CA_ROTOR_COUNT {len(rows)}, the estimate {est.n_rotors} rotors"]
    positions, spins = from_px4_rotors(rows)
    out = []
    for i, ((x, y), s, (ex, ey), es) in enumerate(
        zip(positions, spins, est.positions, est.spins, strict=True)
    ):
        if s != es:
            out.append(f"motor {i + 1}: the autopilot says {s.upper()}, the estimate {es.upper()}")
        off = abs(math.remainder(math.atan2(y, x) - math.atan2(ey, ex), math.tau))
        far = _arm_ratio(x, y, ex, ey) > ARM_TOLERANCE_FACTOR
        if off > math.radians(DIRECTION_TOLERANCE_DEG) or far:
            out.append(f"motor {i + 1}: the autopilot has it at ({x:+.3f}, {y:+.3f}) m FLU, the "
                       f"estimate at ({ex:+.3f}, {ey:+.3f}) m")  # fmt: skip
    return out


# -- the autopilot's geometry, read before arming ---------------------------------------------
#: s (service clock) between two requests of a parameter not answered yet
GEOMETRY_RETRY = 0.4
#: requests of each parameter before the autopilot counts as not answering (the last one is
#: given GEOMETRY_RETRY to answer too): 3 x 0.4 s, the sequence's OFFBOARD warm-up
GEOMETRY_TRIES = 3
#: PX4 v1.13's switch between its mixers (0) and control allocation (1); PX4 v1.14 and later
#: have no such parameter (always control allocation)
CTRL_ALLOC = "SYS_CTRL_ALLOC"
COUNT = "CA_ROTOR_COUNT"


def geometry_names(n_rotors: int) -> tuple[str, ...]:
    """The parameters :class:`GeometryCheck` reads for an estimate of ``n_rotors`` rotors."""
    rows = (f"CA_ROTOR{i}_{k}" for i in range(n_rotors) for k in ("PX", "PY", "KM"))
    return (CTRL_ALLOC, COUNT, *rows)


@dataclass(frozen=True)
class GeometryVerdict:
    """The outcome of :class:`GeometryCheck`: ``status`` "match", "mismatch" or "unavailable"
    (no answer, mixer-based, or a backend that cannot read parameters); ``text`` one line for
    the operator; ``refuse``: the sequence must not request OFFBOARD, arm or take off."""

    status: Literal["match", "mismatch", "unavailable"]
    text: str
    refuse: bool


@dataclass
class GeometryCheck:
    """Reads the autopilot's rotor layout and compares it with the estimate (a pure state
    machine: the shell sends what :meth:`requests` returns as PARAM_REQUEST_READ and hands
    each answer to :meth:`on_value`; times are the service clock, s).

    The verdict (:attr:`verdict`, None while it is open) is

    * ``match`` when ``CA_ROTOR_COUNT`` and every ``CA_ROTORn_PX/PY/KM`` agree with the
      estimate (:func:`layout_mismatch`);
    * ``mismatch`` (refuse) on the first disagreement, naming the motor: as soon as the count
      differs, or once every row is in;
    * ``unavailable`` when ``SYS_CTRL_ALLOC`` is 0 (PX4 v1.13 flying its mixer: the ``CA_*``
      values are not what it flies), when some value is not answered after
      :data:`GEOMETRY_TRIES` requests :data:`GEOMETRY_RETRY` s apart (an autopilot without
      control allocation), or when the backend cannot read parameters
      (:meth:`not_available`); it refuses only with ``require`` (``[sequence]
      require_autopilot_geometry``).

    ``SYS_CTRL_ALLOC`` unanswered is no reason to wait: the layout is compared once the others
    are in and its requests are spent (PX4 after v1.13 has no such parameter).
    """

    est: RotorEstimate
    require: bool = False
    retry: float = GEOMETRY_RETRY
    tries: int = GEOMETRY_TRIES
    values: dict[str, float] = field(default_factory=dict)
    verdict: GeometryVerdict | None = None
    _sent: dict[str, tuple[int, float]] = field(default_factory=dict)  # name -> (tries, last t)

    @property
    def names(self) -> tuple[str, ...]:
        return geometry_names(self.est.n_rotors)

    def requests(self, t: float) -> list[str]:
        """The parameters to request now (first call: all; then those unanswered for
        :attr:`retry` s with tries left); settles the verdict once the tries are spent."""
        if self.verdict is not None:
            return []
        due = []
        for name in self.names:
            if name in self.values:
                continue
            n, last = self._sent.get(name, (0, -math.inf))
            if n < self.tries and t - last >= self.retry - 1e-9:
                self._sent[name] = (n + 1, t)
                due.append(name)
        if not due:
            self._settle(t)
        return due

    def on_value(self, name: str, value: float) -> None:
        """A PARAM_VALUE of the autopilot (integers decoded: PX4 sends them bytewise)."""
        if self.verdict is not None or name not in self.names or not math.isfinite(value):
            return
        self.values[name] = float(value)
        count = self.values.get(COUNT)
        if self.values.get(CTRL_ALLOC) == 0.0:
            self._unavailable(f"the autopilot flies its mixer ({CTRL_ALLOC} = 0): its CA_ROTOR* "
                              "values are not its layout")  # fmt: skip
        elif count is not None and int(count) != self.est.n_rotors:
            self._compare([[0.0, 0.0, 1.0]] * max(int(count), 0))
        elif all(n in self.values for n in self.names):
            self._compare(self._rows())

    def not_available(self, why: str) -> None:
        """The backend cannot read the autopilot's parameters (``why``: one line)."""
        if self.verdict is None:
            self._unavailable(why)

    def _rows(self) -> list[list[float]]:
        v = self.values
        return [
            [v[f"CA_ROTOR{i}_{k}"] for k in ("PX", "PY", "KM")] for i in range(self.est.n_rotors)
        ]

    def _settle(self, t: float) -> None:
        """Every request spent: compare what is in, or no answer."""
        if any(t - last < self.retry - 1e-9 for _, last in self._sent.values()):
            return  # the last requests still have their time to be answered
        missing = [n for n in self.names if n != CTRL_ALLOC and n not in self.values]
        if not missing:
            self._compare(self._rows())
        else:
            shown = ", ".join(missing[:3]) + (" ..." if len(missing) > 3 else "")
            self._unavailable(f"no answer for {shown} after {self.tries} requests (an autopilot "
                              "without control allocation?)")  # fmt: skip

    def _compare(self, rows: list[list[float]]) -> None:
        try:
            lines = layout_mismatch(self.est, rows)
        except ConfigError as exc:  # a KM of 0, a non-finite value
            where = exc.field.replace("px4_rotors[", "CA_ROTOR").rstrip("]")
            lines = [f"the autopilot's {where}: {exc.reason}"]
        if not lines:
            text = f"autopilot geometry matches the estimate ({self.est.n_rotors} rotors)"
            self.verdict = GeometryVerdict("match", text, refuse=False)
        else:
            text = "autopilot geometry differs from the estimate: " + "; ".join(lines)
            self.verdict = GeometryVerdict("mismatch", text, refuse=True)

    def _unavailable(self, why: str) -> None:
        then = ("refusing to fly ([sequence] require_autopilot_geometry)" if self.require
                else "flying without the check")  # fmt: skip
        text = f"autopilot geometry not checked: {why}; {then}"
        self.verdict = GeometryVerdict("unavailable", text, refuse=self.require)
