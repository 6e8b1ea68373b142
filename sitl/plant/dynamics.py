"""The 6-DoF rigid-body multirotor plant (the truth the controller never sees).

Frames are the paper's (docs/design.md, Frames): world x north, y west, z up, gravity along -z;
body x forward, y left, z up (FLU); the attitude quaternion (w, x, y, z) rotates body to world.  The
state is the true CM position p and velocity v (world), q, the body rates w (FLU) and the rotor
speeds Omega_i (rad/s).

Forces and torques (eqs. 1-2 with per-rotor coefficients, about the true CM):

* thrust ``k_i Omega_i^2`` along body z at ``r_i = rotor_position_i - cm_offset``, giving the
  torque ``r_i x (0, 0, T_i) = (k_i r_iy, -k_i r_ix, 0) Omega_i^2``;
* drag torque ``(-1)^c_i b_i Omega_i^2`` about body z (+1 for a CW rotor, ``spin_sign``);
* gravity ``-m G`` along world z, linear drag ``-linear_drag * v`` (world), angular drag
  ``-angular_drag * w``;
* Euler's equation with the full inertia tensor, ``I w_dot = tau - w x I w`` (Sec. II-C).

Motors follow a first-order lag toward ``omega_max * c`` (c clipped to [0, 1]).  Because c is
piecewise constant, ``Omega_i(t) = T_i + (Omega_i(0) - T_i) e^(-t/tau)`` is integrated exactly,
and the body wrench, being linear in Omega^2, is ``W0 + W1 e + W2 e^2`` in ``e = e^(-t/tau)``: it
is formed once per :meth:`Multirotor.step` call and evaluated at every RK4 stage time, so the
rotor count does not enter the inner loop.  The rigid body is integrated with fixed-step RK4 in
plain Python floats (numpy's per-call overhead would dominate at 13 states), its rotation as the
body angular momentum L = I w (the same ODE; cheaper to evaluate, see ``_make_deriv``).

Aerodynamics beyond that (off unless an :class:`Aerodynamics` is given, so a flight without it
is what it always was): the air moves with a :class:`~sitl.plant.wind.WindField`, the body drag acts
on the airspeed v - w_air instead of v, and each rotor has the in-plane drag of blade flapping
and induced drag, F_i = -``rotor_drag`` Omega_i P (v_b + w x r_i) at its hub (v_b the body
airspeed, P the projection onto the rotor plane, body xy), with its moment r_i x F_i.  Summed
over the rotors this is, with S = sum Omega_i and R = sum Omega_i r_i (both linear in the motor
lag's e, like the wrench): force -c (S P v_b + P (w x R)) and moment -c (R x P v_b + M w), M =
sum Omega_i [[h^2, 0, -x h], [0, h^2, -y h], [-x h, -y h, x^2 + y^2]] for a hub at (x, y, h).
This aerodynamic wrench is evaluated at the start of each physics step and held through its
RK4 stages (first order in the step: its time constants are seconds, the step a millisecond).

Ground contact at z = 0 (the CM's height when resting on the landing gear): the vehicle starts
there, level, motors stopped; while the upward thrust does not exceed the weight it stays put
(v = 0, w = 0, level, yaw kept); an arrival below z = 0 is a touchdown, recorded with its speed,
and marks :attr:`Multirotor.crashed` when faster than ``crash_speed`` or tilted beyond
``crash_tilt``.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace

import numpy as np

from companion.core.constants import G
from companion.core.dynamic_matrix import spin_sign
from sitl.plant.vehicle import VehicleParams
from sitl.plant.wind import WindConfig, WindField

Vec3 = tuple[float, float, float]
Quat = tuple[float, float, float, float]

MIN_PHYSICS_RATE_HZ = 500.0


@dataclass(frozen=True, slots=True)
class PlantState:
    """A snapshot of the plant: time (s), CM position and velocity (world), attitude, rates."""

    t: float
    position: Vec3
    velocity: Vec3
    quaternion: Quat
    rates: Vec3
    motor_speeds: tuple[float, ...]
    on_ground: bool


def quat_from_euler(phi: float, theta: float, psi: float) -> Quat:
    """ZYX Euler angles (R = Rz(psi) Ry(theta) Rx(phi)) to a body -> world quaternion."""
    cr, sr = math.cos(phi / 2), math.sin(phi / 2)
    cp, sp = math.cos(theta / 2), math.sin(theta / 2)
    cy, sy = math.cos(psi / 2), math.sin(psi / 2)
    return (
        cr * cp * cy + sr * sp * sy,
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
    )


def euler_from_quat(q: Sequence[float]) -> Vec3:
    """A body -> world quaternion to ZYX Euler (phi, theta, psi), the paper's angles."""
    w, x, y, z = q
    phi = math.atan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    s = 2.0 * (w * y - z * x)
    theta = math.asin(1.0 if s > 1.0 else -1.0 if s < -1.0 else s)
    psi = math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    return (phi, theta, psi)


def rotate(q: Sequence[float], v: Sequence[float]) -> Vec3:
    """R(q) v: a body vector expressed in the world frame."""
    w, x, y, z = q
    vx, vy, vz = v
    return (
        (1 - 2 * (y * y + z * z)) * vx + 2 * (x * y - w * z) * vy + 2 * (x * z + w * y) * vz,
        2 * (x * y + w * z) * vx + (1 - 2 * (x * x + z * z)) * vy + 2 * (y * z - w * x) * vz,
        2 * (x * z - w * y) * vx + 2 * (y * z + w * x) * vy + (1 - 2 * (x * x + y * y)) * vz,
    )


@dataclass(frozen=True)
class Aerodynamics:
    """What the plant models beyond eqs. (1)-(2) (module docstring): rotor drag (the vehicle's
    ``rotor_drag`` coefficient) and a wind (None: still air)."""

    rotor_drag: bool = True
    wind: WindConfig | None = None


class Multirotor:
    """The plant: ``step(c, duration)`` advances the true state under per-motor commands c."""

    def __init__(
        self,
        params: VehicleParams,
        rate_hz: float = 1000.0,
        *,
        crash_speed: float = 2.0,
        crash_tilt: float = math.radians(60.0),
        aero: Aerodynamics | None = None,
    ) -> None:
        params.validate()
        self.aero = aero
        self.wind = WindField(aero.wind) if aero is not None and aero.wind is not None else None
        if not math.isfinite(rate_hz) or rate_hz < MIN_PHYSICS_RATE_HZ:
            raise ValueError(f"physics rate must be >= {MIN_PHYSICS_RATE_HZ} Hz, got {rate_hz}")
        self.rate_hz = float(rate_hz)
        self.dt = 1.0 / self.rate_hz
        self.crash_speed = float(crash_speed)
        self.crash_cos_tilt = math.cos(crash_tilt)
        self.n_rotors = params.n_rotors
        self._base_k = tuple(float(k) for k in params.k)
        self._base_b = tuple(float(b) for b in params.b)
        self._load(params)
        self.reset()

    def _load(self, params: VehicleParams) -> None:
        """Take the vehicle constants from ``params`` (at construction or after a plant change)."""
        params.validate()
        if params.n_rotors != self.n_rotors:
            raise ValueError(f"rotor count cannot change ({self.n_rotors} -> {params.n_rotors})")
        self.params = params
        m = params.mass
        self._m = m
        self._inv_m = 1.0 / m
        self._weight = m * G
        self._lin = params.linear_drag / m
        self._ang = params.angular_drag
        inertia = params.inertia_matrix()
        self._I = tuple(float(x) for x in inertia.ravel())
        self._Iinv = tuple(float(x) for x in np.linalg.inv(inertia).ravel())

        r = params.positions_from_cm()
        self._kf = tuple(float(k) for k in params.k)
        self._kx = tuple(float(k * ri[1]) for k, ri in zip(params.k, r, strict=True))
        self._ky = tuple(float(-k * ri[0]) for k, ri in zip(params.k, r, strict=True))
        self._kb = tuple(
            spin_sign(s) * float(b) for s, b in zip(params.spins, params.b, strict=True)
        )
        self._mixing = tuple(zip(self._kf, self._kx, self._ky, self._kb, strict=True))
        self._omega_max = float(params.omega_max)
        self._centre_from_cm = tuple(-float(o) for o in params.cm_offset)
        tau = float(params.motor_tau)
        self._tau = tau
        self._e_half = math.exp(-0.5 * self.dt / tau) if tau > 0 else 0.0
        self._e_full = self._e_half * self._e_half
        self._deriv = self._make_deriv()
        c = params.rotor_drag if self.aero is not None and self.aero.rotor_drag else 0.0
        self._rotor_drag = float(c)
        # per rotor: c r_i and c K(r_i) (the hub-velocity moment, module docstring)
        self._drag_arms = tuple(
            (c * x, c * y, c * h, c * h * h, -c * x * h, -c * y * h, c * (x * x + y * y))
            for x, y, h in r.tolist()
        )

    # ---------------------------------------------------------------------------------------
    # plant changes in flight (campaign scenarios: payload, motor degradation)

    def set_rotor_thrust_scale(self, i: int, factor: float) -> None:
        """Rotor ``i`` now produces ``factor`` times its original thrust and drag torque.

        A weakened motor or a chipped propeller at the same command: both ``k_i`` and ``b_i``
        (thrust and reaction torque scale with the same Omega^2) become ``factor`` times their
        values at construction.  ``factor`` must be > 0 (VehicleParams needs k, b > 0).
        """
        if not 0 <= i < self.n_rotors:
            raise ValueError(f"rotor index {i} out of range for {self.n_rotors} rotors")
        if not (math.isfinite(factor) and factor > 0.0):
            raise ValueError(f"thrust scale must be a finite number > 0, got {factor}")
        k = list(self.params.k)
        b = list(self.params.b)
        k[i] = self._base_k[i] * factor
        b[i] = self._base_b[i] * factor
        self._load(replace(self.params, k=tuple(k), b=tuple(b)))

    def add_payload(self, mass: float, offset: Sequence[float]) -> None:
        """Attach a point mass ``mass`` (kg) at ``offset`` (m, body FLU from the frame centre).

        The new CM is the mass-weighted mean of the old CM and the payload; the inertia about it
        follows from the parallel-axis theorem (the lever arms r_i of eqs. 1-2 change with the
        CM).  The state keeps the body's motion: the CM position and velocity jump to those of
        the new CM (p += R d, v += R (w x d) with d the CM shift); rates and attitude are kept.
        """
        if not (math.isfinite(mass) and mass > 0.0):
            raise ValueError(f"payload mass must be a finite number > 0, got {mass}")
        r = np.asarray(_finite_list("offset", offset, 3))
        par = self.params
        m0 = par.mass
        cm0 = np.asarray(par.cm_offset, dtype=float)
        m1 = m0 + mass
        cm1 = (m0 * cm0 + mass * r) / m1
        inertia = (
            par.inertia_matrix() + m0 * _parallel_axis(cm0 - cm1) + mass * _parallel_axis(r - cm1)
        )
        d = tuple(float(x) for x in cm1 - cm0)
        dp = rotate(self._q, d)
        w = self._w
        wxd = (w[1] * d[2] - w[2] * d[1], w[2] * d[0] - w[0] * d[2], w[0] * d[1] - w[1] * d[0])
        dv = rotate(self._q, wxd)
        self._load(
            replace(
                par,
                mass=m1,
                cm_offset=(float(cm1[0]), float(cm1[1]), float(cm1[2])),
                inertia=tuple(tuple(float(x) for x in row) for row in inertia),
            )
        )
        if not self.on_ground:
            self._p = [self._p[j] + dp[j] for j in range(3)]
            self._v = [self._v[j] + dv[j] for j in range(3)]

    # ---------------------------------------------------------------------------------------
    # state

    def reset(self, yaw: float = 0.0, x: float = 0.0, y: float = 0.0) -> None:
        """On the ground at (x, y, 0), level with heading ``yaw``, motors stopped, t = 0."""
        self._t0 = 0.0
        self._steps = 0
        self._p = [float(x), float(y), 0.0]
        self._v = [0.0, 0.0, 0.0]
        self._q = [math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)]
        self._w = [0.0, 0.0, 0.0]
        self._omega = [0.0] * self.n_rotors
        self._target = [0.0] * self.n_rotors
        self.on_ground = True
        self.crashed = False
        self.touchdowns = 0
        self.max_touchdown_speed = 0.0

    def set_state(
        self,
        *,
        position: Sequence[float] | None = None,
        velocity: Sequence[float] | None = None,
        quaternion: Sequence[float] | None = None,
        euler: Sequence[float] | None = None,
        rates: Sequence[float] | None = None,
        motor_speeds: Sequence[float] | None = None,
        t: float | None = None,
    ) -> None:
        """Overwrite parts of the state (for tests and scenarios, e.g. start hovering in the air).

        ``euler`` (ZYX phi, theta, psi) is an alternative to ``quaternion``; ``motor_speeds`` also
        sets the motor targets so the rotors stay at that speed until the next :meth:`step`.  The
        vehicle is airborne afterwards if its CM is above z = 0.
        """
        if position is not None:
            self._p = _finite_list("position", position, 3)
        if velocity is not None:
            self._v = _finite_list("velocity", velocity, 3)
        if euler is not None:
            self._q = list(quat_from_euler(*_finite_list("euler", euler, 3)))
        if quaternion is not None:
            q = _finite_list("quaternion", quaternion, 4)
            norm = math.sqrt(sum(c * c for c in q))
            if norm < 1e-9:
                raise ValueError("quaternion must be non-zero")
            self._q = [c / norm for c in q]
        if rates is not None:
            self._w = _finite_list("rates", rates, 3)
        if motor_speeds is not None:
            om = _finite_list("motor_speeds", motor_speeds, self.n_rotors)
            self._omega = [min(max(o, 0.0), self._omega_max) for o in om]
            self._target = list(self._omega)
        if t is not None:
            self._t0 = float(t)
            self._steps = 0
        if self._p[2] < 0.0:
            raise ValueError("position z must be >= 0 (the ground)")
        self.on_ground = self._p[2] == 0.0 and all(v == 0.0 for v in self._v)

    def hover(self, z: float = 1.0, x: float = 0.0, y: float = 0.0, yaw: float = 0.0) -> None:
        """Start in the air at rest, level, rotors at the true hover speeds."""
        self.set_state(
            position=(x, y, z),
            velocity=(0.0, 0.0, 0.0),
            euler=(0.0, 0.0, yaw),
            rates=(0.0, 0.0, 0.0),
            motor_speeds=self.params.hover_omega().tolist(),
        )

    @property
    def t(self) -> float:
        """Simulation time, s (an integer count of physics steps, so it does not drift)."""
        return self._t0 + self._steps * self.dt

    @property
    def state(self) -> PlantState:
        """A frozen snapshot of the current state."""
        return PlantState(
            t=self.t,
            position=(self._p[0], self._p[1], self._p[2]),
            velocity=(self._v[0], self._v[1], self._v[2]),
            quaternion=(self._q[0], self._q[1], self._q[2], self._q[3]),
            rates=(self._w[0], self._w[1], self._w[2]),
            motor_speeds=tuple(self._omega),
            on_ground=self.on_ground,
        )

    @property
    def position(self) -> Vec3:
        return (self._p[0], self._p[1], self._p[2])

    @property
    def velocity(self) -> Vec3:
        return (self._v[0], self._v[1], self._v[2])

    @property
    def quaternion(self) -> Quat:
        return (self._q[0], self._q[1], self._q[2], self._q[3])

    @property
    def rates(self) -> Vec3:
        """Body rates (wx, wy, wz), FLU, rad/s."""
        return (self._w[0], self._w[1], self._w[2])

    @property
    def motor_speeds(self) -> tuple[float, ...]:
        return tuple(self._omega)

    def euler(self) -> Vec3:
        """(phi, theta, psi), ZYX, in the paper's frames."""
        return euler_from_quat(self._q)

    def frame_position(self) -> Vec3:
        """World position of the geometric centre (Pixhawk / mocap body origin), not the CM."""
        dx, dy, dz = rotate(self._q, self._centre_from_cm)
        return (self._p[0] + dx, self._p[1] + dy, self._p[2] + dz)

    # ---------------------------------------------------------------------------------------
    # physics

    def _wrench(self, omega: Sequence[float]) -> tuple[float, float, float, float]:
        f = tx = ty = tz = 0.0
        for o, kf, kx, ky, kb in zip(omega, self._kf, self._kx, self._ky, self._kb, strict=True):
            o2 = o * o
            f += kf * o2
            tx += kx * o2
            ty += ky * o2
            tz += kb * o2
        return f, tx, ty, tz

    def _make_deriv(self) -> Callable[..., tuple[float, ...]]:
        """(v_dot, 2 q_dot, L_dot) for the angular momentum L = I w (body), a body thrust f
        along z and body torque (tx, ty, tz): Euler's equation as L_dot = tau - ang w - w x L
        with w = I^-1 L.

        Integrating L instead of w is the same ODE under a constant linear change of variables,
        which RK4 commutes with (equal up to rounding), and it saves the products I w and
        I^-1 (...) of every evaluation but one (w = I^-1 L).  The quaternion part is returned
        doubled (without q_dot = 1/2 q (0, w)'s factor 1/2): :meth:`step` folds the 1/2 into
        its stage factors, which is exact (a power of two).  A closure over the vehicle
        constants (plain floats): attribute look-ups and numpy calls would cost more than the
        arithmetic itself.
        """
        two_inv_m = 2.0 * self._inv_m
        lin = self._lin
        ang = self._ang
        g = G
        j00, j01, j02, j10, j11, j12, j20, j21, j22 = self._Iinv

        def deriv(
            vx: float,
            vy: float,
            vz: float,
            qw: float,
            qx: float,
            qy: float,
            qz: float,
            lx: float,
            ly: float,
            lz: float,
            f: float,
            tx: float,
            ty: float,
            tz: float,
        ) -> tuple[float, ...]:
            a = f * two_inv_m
            wx = j00 * lx + j01 * ly + j02 * lz
            wy = j10 * lx + j11 * ly + j12 * lz
            wz = j20 * lx + j21 * ly + j22 * lz
            return (
                a * (qx * qz + qw * qy) - lin * vx,
                a * (qy * qz - qw * qx) - lin * vy,
                a * (0.5 - qx * qx - qy * qy) - g - lin * vz,
                -(qx * wx + qy * wy + qz * wz),
                qw * wx + qy * wz - qz * wy,
                qw * wy - qx * wz + qz * wx,
                qw * wz + qx * wy - qy * wx,
                tx - ang * wx - (wy * lz - wz * ly),
                ty - ang * wy - (wz * lx - wx * lz),
                tz - ang * wz - (wx * ly - wy * lx),
            )

        return deriv

    def _momentum(self, w: Sequence[float]) -> Vec3:
        """L = I w."""
        i00, i01, i02, i10, i11, i12, i20, i21, i22 = self._I
        wx, wy, wz = w
        return (
            i00 * wx + i01 * wy + i02 * wz,
            i10 * wx + i11 * wy + i12 * wz,
            i20 * wx + i21 * wy + i22 * wz,
        )

    def _rates(self, lx: float, ly: float, lz: float) -> list[float]:
        """w = I^-1 L."""
        j00, j01, j02, j10, j11, j12, j20, j21, j22 = self._Iinv
        return [
            j00 * lx + j01 * ly + j02 * lz,
            j10 * lx + j11 * ly + j12 * lz,
            j20 * lx + j21 * ly + j22 * lz,
        ]

    def accelerations(self, motor_speeds: Sequence[float] | None = None) -> tuple[float, ...]:
        """[z_dd + g, wx_dot, wy_dot, wz_dot] at the current state for the given rotor speeds.

        The left side of eq. (5), from the full nonlinear model (drag, gyroscopic term and all),
        ignoring ground contact.  ``motor_speeds`` defaults to the current ones.
        """
        om = self._omega if motor_speeds is None else [float(o) for o in motor_speeds]
        if len(om) != self.n_rotors:
            raise ValueError(f"need {self.n_rotors} motor speeds, got {len(om)}")
        v, q = self._v, self._q
        d = self._deriv(v[0], v[1], v[2], q[0], q[1], q[2], q[3], *self._momentum(self._w),
                        *self._wrench(om))  # fmt: skip
        return (d[2] + G, *self._rates(d[7], d[8], d[9]))  # w_dot = I^-1 L_dot

    def step(self, c: Sequence[float], duration: float) -> None:
        """Hold the motor commands ``c`` (each clipped to [0, 1]) for ``duration`` seconds.

        ``duration`` must be a whole number of physics steps (within 1e-6 of a step; float
        rounding such as 0.02 / 0.001 is absorbed).  Commands must be finite.
        """
        n = self.n_rotors
        if len(c) != n:
            raise ValueError(f"need {n} motor commands, got {len(c)}")
        target = []
        wmax = self._omega_max
        for ci in c:
            ci = float(ci)
            if not math.isfinite(ci):
                raise ValueError(f"motor commands must be finite, got {list(c)}")
            target.append(wmax * (0.0 if ci < 0.0 else 1.0 if ci > 1.0 else ci))
        steps_f = duration * self.rate_hz
        steps = round(steps_f)
        if steps < 0 or abs(steps_f - steps) > 1e-6:
            raise ValueError(
                f"duration {duration} s is not a whole number of {self.dt:g} s physics steps"
            )
        self._target = target
        if steps == 0:
            return

        # Motor speeds: Omega_i(e) = T_i + D_i e with e = exp(-t/tau) from the call's start, so
        # the wrench is W0 + W1 e + W2 e^2 (linear in Omega^2).
        d, (f0, x0, y0, z0, f1, x1, y1, z1, f2, x2, y2, z2) = self._wrench_polynomial(target)
        eh, ef = self._e_half, self._e_full
        e = 1.0

        px, py, pz = self._p
        vx, vy, vz = self._v
        qw, qx, qy, qz = self._q
        lx, ly, lz = self._momentum(self._w)  # integrated as L = I w (see _make_deriv)
        h = self.dt
        h2 = 0.5 * h
        h6 = h / 6.0
        h4, h12 = 0.5 * h2, 0.5 * h6  # the quaternion's stage factors (deriv gives 2 q_dot)
        two_inv_m = 2.0 * self._inv_m  # deriv's constants (_make_deriv)
        lin, ang, g = self._lin, self._ang, G
        j00, j01, j02, j10, j11, j12, j20, j21, j22 = self._Iinv
        weight = self._weight
        on_ground = self.on_ground
        aero = self.aero is not None
        if aero:
            drag_poly = self._drag_polynomial(target, d)
            t_start = self.t
        # the wrench at the end of a substep is the wrench at the start of the next one
        fc = f0 + (f1 + f2 * e) * e
        txc = x0 + (x1 + x2 * e) * e
        tyc = y0 + (y1 + y2 * e) * e
        tzc = z0 + (z1 + z2 * e) * e

        for step_i in range(steps):
            # the wrench at the stage times 0, h/2 and h of this substep
            fa, txa, tya, tza = fc, txc, tyc, tzc
            e_start = e
            em = e * eh
            e = ee = e * ef
            fc = f0 + (f1 + f2 * ee) * ee
            txc = x0 + (x1 + x2 * ee) * ee
            tyc = y0 + (y1 + y2 * ee) * ee
            tzc = z0 + (z1 + z2 * ee) * ee
            lifting = on_ground
            if on_ground:
                # Resting on the ground (level, by construction): stay put unless thrust lifts.
                if fc <= weight:
                    continue
                on_ground = False
            if aero:  # held through the step (module docstring)
                ga = self._aero_accel(
                    t_start + step_i * h, e_start, drag_poly, vx, vy, vz, qw, qx, qy, qz,
                    lx, ly, lz,
                )  # fmt: skip
            fb = f0 + (f1 + f2 * em) * em
            txb = x0 + (x1 + x2 * em) * em
            tyb = y0 + (y1 + y2 * em) * em
            tzb = z0 + (z1 + z2 * em) * em

            # RK4 of _make_deriv's deriv, written out stage by stage (the same operations in the
            # same order, so the same bits as four calls of it, which cost a fifth of the step)
            ac = fa * two_inv_m
            wx = j00 * lx + j01 * ly + j02 * lz
            wy = j10 * lx + j11 * ly + j12 * lz
            wz = j20 * lx + j21 * ly + j22 * lz
            a1x = ac * (qx * qz + qw * qy) - lin * vx
            a1y = ac * (qy * qz - qw * qx) - lin * vy
            a1z = ac * (0.5 - qx * qx - qy * qy) - g - lin * vz
            d1w = -(qx * wx + qy * wy + qz * wz)
            d1x = qw * wx + qy * wz - qz * wy
            d1y = qw * wy - qx * wz + qz * wx
            d1z = qw * wz + qx * wy - qy * wx
            b1x = txa - ang * wx - (wy * lz - wz * ly)
            b1y = tya - ang * wy - (wz * lx - wx * lz)
            b1z = tza - ang * wz - (wx * ly - wy * lx)
            v2x = vx + h2 * a1x
            v2y = vy + h2 * a1y
            v2z = vz + h2 * a1z
            q2w = qw + h4 * d1w
            q2x = qx + h4 * d1x
            q2y = qy + h4 * d1y
            q2z = qz + h4 * d1z
            l2x = lx + h2 * b1x
            l2y = ly + h2 * b1y
            l2z = lz + h2 * b1z
            ac = fb * two_inv_m
            wx = j00 * l2x + j01 * l2y + j02 * l2z
            wy = j10 * l2x + j11 * l2y + j12 * l2z
            wz = j20 * l2x + j21 * l2y + j22 * l2z
            a2x = ac * (q2x * q2z + q2w * q2y) - lin * v2x
            a2y = ac * (q2y * q2z - q2w * q2x) - lin * v2y
            a2z = ac * (0.5 - q2x * q2x - q2y * q2y) - g - lin * v2z
            d2w = -(q2x * wx + q2y * wy + q2z * wz)
            d2x = q2w * wx + q2y * wz - q2z * wy
            d2y = q2w * wy - q2x * wz + q2z * wx
            d2z = q2w * wz + q2x * wy - q2y * wx
            b2x = txb - ang * wx - (wy * l2z - wz * l2y)
            b2y = tyb - ang * wy - (wz * l2x - wx * l2z)
            b2z = tzb - ang * wz - (wx * l2y - wy * l2x)
            v3x = vx + h2 * a2x
            v3y = vy + h2 * a2y
            v3z = vz + h2 * a2z
            q3w = qw + h4 * d2w
            q3x = qx + h4 * d2x
            q3y = qy + h4 * d2y
            q3z = qz + h4 * d2z
            l3x = lx + h2 * b2x
            l3y = ly + h2 * b2y
            l3z = lz + h2 * b2z
            ac = fb * two_inv_m
            wx = j00 * l3x + j01 * l3y + j02 * l3z
            wy = j10 * l3x + j11 * l3y + j12 * l3z
            wz = j20 * l3x + j21 * l3y + j22 * l3z
            a3x = ac * (q3x * q3z + q3w * q3y) - lin * v3x
            a3y = ac * (q3y * q3z - q3w * q3x) - lin * v3y
            a3z = ac * (0.5 - q3x * q3x - q3y * q3y) - g - lin * v3z
            d3w = -(q3x * wx + q3y * wy + q3z * wz)
            d3x = q3w * wx + q3y * wz - q3z * wy
            d3y = q3w * wy - q3x * wz + q3z * wx
            d3z = q3w * wz + q3x * wy - q3y * wx
            b3x = txb - ang * wx - (wy * l3z - wz * l3y)
            b3y = tyb - ang * wy - (wz * l3x - wx * l3z)
            b3z = tzb - ang * wz - (wx * l3y - wy * l3x)
            v4x = vx + h * a3x
            v4y = vy + h * a3y
            v4z = vz + h * a3z
            q4w = qw + h2 * d3w
            q4x = qx + h2 * d3x
            q4y = qy + h2 * d3y
            q4z = qz + h2 * d3z
            l4x = lx + h * b3x
            l4y = ly + h * b3y
            l4z = lz + h * b3z
            ac = fc * two_inv_m
            wx = j00 * l4x + j01 * l4y + j02 * l4z
            wy = j10 * l4x + j11 * l4y + j12 * l4z
            wz = j20 * l4x + j21 * l4y + j22 * l4z
            a4x = ac * (q4x * q4z + q4w * q4y) - lin * v4x
            a4y = ac * (q4y * q4z - q4w * q4x) - lin * v4y
            a4z = ac * (0.5 - q4x * q4x - q4y * q4y) - g - lin * v4z
            d4w = -(q4x * wx + q4y * wy + q4z * wz)
            d4x = q4w * wx + q4y * wz - q4z * wy
            d4y = q4w * wy - q4x * wz + q4z * wx
            d4z = q4w * wz + q4x * wy - q4y * wx
            b4x = txc - ang * wx - (wy * l4z - wz * l4y)
            b4y = tyc - ang * wy - (wz * l4x - wx * l4z)
            b4z = tzc - ang * wz - (wx * l4y - wy * l4x)
            px += h6 * (vx + 2.0 * (v2x + v3x) + v4x)
            py += h6 * (vy + 2.0 * (v2y + v3y) + v4y)
            pz += h6 * (vz + 2.0 * (v2z + v3z) + v4z)
            vx += h6 * (a1x + 2.0 * (a2x + a3x) + a4x)
            vy += h6 * (a1y + 2.0 * (a2y + a3y) + a4y)
            vz += h6 * (a1z + 2.0 * (a2z + a3z) + a4z)
            qw += h12 * (d1w + 2.0 * (d2w + d3w) + d4w)
            qx += h12 * (d1x + 2.0 * (d2x + d3x) + d4x)
            qy += h12 * (d1y + 2.0 * (d2y + d3y) + d4y)
            qz += h12 * (d1z + 2.0 * (d2z + d3z) + d4z)
            lx += h6 * (b1x + 2.0 * (b2x + b3x) + b4x)
            ly += h6 * (b1y + 2.0 * (b2y + b3y) + b4y)
            lz += h6 * (b1z + 2.0 * (b2z + b3z) + b4z)
            if aero:
                gx, gy, gz, gtx, gty, gtz = ga
                hh = 0.5 * h * h
                px += hh * gx
                py += hh * gy
                pz += hh * gz
                vx += h * gx
                vy += h * gy
                vz += h * gz
                lx += h * gtx
                ly += h * gty
                lz += h * gtz
            inv = 1.0 / math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
            qw *= inv
            qx *= inv
            qy *= inv
            qz *= inv

            if pz < 0.0:
                # Touchdown: record the impact (unless the thrust just failed to lift off within
                # this substep), then rest level on the ground keeping yaw.
                if not lifting:
                    speed = math.sqrt(vx * vx + vy * vy + vz * vz)
                    cos_tilt = 1.0 - 2.0 * (qx * qx + qy * qy)
                    self.touchdowns += 1
                    if speed > self.max_touchdown_speed:
                        self.max_touchdown_speed = speed
                    if speed > self.crash_speed or cos_tilt < self.crash_cos_tilt:
                        self.crashed = True
                psi = math.atan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz))
                qw, qx, qy, qz = math.cos(0.5 * psi), 0.0, 0.0, math.sin(0.5 * psi)
                pz = 0.0
                vx = vy = vz = lx = ly = lz = 0.0
                on_ground = True

        self._steps += steps
        self._p = [px, py, pz]
        self._v = [vx, vy, vz]
        self._q = [qw, qx, qy, qz]
        self._w = self._rates(lx, ly, lz)
        self._omega = [t + di * e for t, di in zip(target, d, strict=True)]
        self.on_ground = on_ground

    def _drag_polynomial(self, target: list[float], d: list[float]) -> tuple[float, ...]:
        """The rotor-drag sums (module docstring) as P0 + P1 e over this call's motor lag:
        c S, c R (3), c M (6 entries: 00, 02, 11, 12, 22 and 01 = 0), constant then linear."""
        sums = [0.0] * 16
        for t, di, (cx, cy, ch, chh, cxh, cyh, cxy) in zip(target, d, self._drag_arms, strict=True):
            for base, w in ((0, t), (8, di)):
                sums[base] += w
                sums[base + 1] += w * cx
                sums[base + 2] += w * cy
                sums[base + 3] += w * ch
                sums[base + 4] += w * chh
                sums[base + 5] += w * cxh
                sums[base + 6] += w * cyh
                sums[base + 7] += w * cxy
        c = self._rotor_drag
        sums[0] *= c
        sums[8] *= c
        return tuple(sums)

    def _aero_accel(self, t, e, poly, vx, vy, vz, qw, qx, qy, qz, lx, ly, lz):
        """World acceleration and body moment of the aerodynamics beyond eqs. (1)-(2) at the
        state given (module docstring): (ax, ay, az, tx, ty, tz)."""
        if self.wind is not None:
            wx, wy, wz = self.wind.velocity(t)
        else:
            wx = wy = wz = 0.0
        s = poly[0] + poly[8] * e
        rx = poly[1] + poly[9] * e
        ry = poly[2] + poly[10] * e
        rz = poly[3] + poly[11] * e
        m00 = poly[4] + poly[12] * e  # = m11
        m02 = poly[5] + poly[13] * e
        m12 = poly[6] + poly[14] * e
        m22 = poly[7] + poly[15] * e
        ux, uy, uz = vx - wx, vy - wy, vz - wz  # airspeed, world
        r00 = 1.0 - 2.0 * (qy * qy + qz * qz)
        r01 = 2.0 * (qx * qy - qw * qz)
        r10 = 2.0 * (qx * qy + qw * qz)
        r11 = 1.0 - 2.0 * (qx * qx + qz * qz)
        r20 = 2.0 * (qx * qz - qw * qy)
        r21 = 2.0 * (qy * qz + qw * qx)
        bx = r00 * ux + r10 * uy + r20 * uz  # body airspeed, in the rotor plane
        by = r01 * ux + r11 * uy + r21 * uz
        ox, oy, oz = self._rates(lx, ly, lz)
        fx = -(s * bx + oy * rz - oz * ry)  # body force: -c (S P v_b + P (w x R))
        fy = -(s * by + oz * rx - ox * rz)
        im = self._inv_m
        lin = self._lin  # the body drag on the airspeed: -lin (v - w) = -lin v + lin w
        return (
            (r00 * fx + r01 * fy) * im + lin * wx,
            (r10 * fx + r11 * fy) * im + lin * wy,
            (r20 * fx + r21 * fy) * im + lin * wz,
            rz * by - (m00 * ox + m02 * oz),  # -c (R x P v_b + M w)
            -rz * bx - (m00 * oy + m12 * oz),
            -(rx * by - ry * bx) - (m02 * ox + m12 * oy + m22 * oz),
        )

    def _wrench_polynomial(self, target: list[float]) -> tuple[list[float], tuple[float, ...]]:
        """D = Omega(0) - T and (W0, W1, W2), 4 values each: the wrench of Omega_i = T_i + D_i e
        is W0 + W1 e + W2 e^2.

        W0 = M T^2, W1 = M (2 T D), W2 = M D^2 with M the rotor mixing (k_i, k_i r_iy, -k_i r_ix,
        spin_i b_i) -- one pass over the rotors.
        """
        f0 = x0 = y0 = z0 = f1 = x1 = y1 = z1 = f2 = x2 = y2 = z2 = 0.0
        d = []
        for t, o, (kf, kx, ky, kb) in zip(target, self._omega, self._mixing, strict=True):
            di = o - t
            d.append(di)
            t2 = t * t
            td = 2.0 * t * di
            d2 = di * di
            f0 += kf * t2
            x0 += kx * t2
            y0 += ky * t2
            z0 += kb * t2
            f1 += kf * td
            x1 += kx * td
            y1 += ky * td
            z1 += kb * td
            f2 += kf * d2
            x2 += kx * d2
            y2 += ky * d2
            z2 += kb * d2
        return d, (f0, x0, y0, z0, f1, x1, y1, z1, f2, x2, y2, z2)


def _parallel_axis(d: np.ndarray) -> np.ndarray:
    """|d|^2 E - d d^T: the inertia of a unit point mass at d (parallel-axis theorem)."""
    return float(d @ d) * np.eye(3) - np.outer(d, d)


def _finite_list(name: str, values: Sequence[float], n: int) -> list[float]:
    out = [float(x) for x in values]
    if len(out) != n:
        raise ValueError(f"{name} needs {n} values, got {len(out)}")
    if not all(math.isfinite(x) for x in out):
        raise ValueError(f"{name} must be finite, got {out}")
    return out
