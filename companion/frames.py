"""The one place where MAVLink's NED / FRD meets the controller's frame (DESIGN.md).

The controller uses the paper's frames: world x north, y west, z up (NED turned 180 deg about
north) and body x forward, y left, z up (FRD turned 180 deg about x).  Under that rotation x, roll
and the roll rate p keep their sign; y, z, pitch, yaw, q and r flip.  For ZYX Euler angles this is
exact, not a small-angle approximation: Rx(pi) Rz(psi) Ry(theta) Rx(phi) Rx(pi) =
Rz(-psi) Ry(-theta) Rx(phi).

Every conversion is its own inverse; the paired names exist so call sites say which way they go.
"""

from __future__ import annotations

import math

Vec3 = tuple[float, float, float]
Quat = tuple[float, float, float, float]


def _flip_yz(v: Vec3) -> Vec3:
    return (float(v[0]), -float(v[1]), -float(v[2]))


def ned_to_ctrl(v: Vec3) -> Vec3:
    """A world position or velocity: NED -> (north, west, up)."""
    return _flip_yz(v)


def ctrl_to_ned(v: Vec3) -> Vec3:
    """A world position or velocity: (north, west, up) -> NED."""
    return _flip_yz(v)


def frd_to_flu(v: Vec3) -> Vec3:
    """A body vector (rates, accelerations): FRD -> FLU."""
    return _flip_yz(v)


def flu_to_frd(v: Vec3) -> Vec3:
    """A body vector: FLU -> FRD."""
    return _flip_yz(v)


def ned_euler_to_ctrl(roll: float, pitch: float, yaw: float) -> Vec3:
    """ATTITUDE (roll, pitch, yaw) of FRD in NED -> the controller's (phi, theta, psi)."""
    return (float(roll), -float(pitch), -float(yaw))


def ctrl_euler_to_ned(phi: float, theta: float, psi: float) -> Vec3:
    """The controller's (phi, theta, psi) -> MAVLink (roll, pitch, yaw)."""
    return (float(phi), -float(theta), -float(psi))


def ned_quat_to_ctrl(q: Quat) -> Quat:
    """ATTITUDE_QUATERNION (w, x, y, z), FRD -> NED, to the FLU -> (north, west, up) rotation."""
    return (float(q[0]), float(q[1]), -float(q[2]), -float(q[3]))


def ctrl_quat_to_ned(q: Quat) -> Quat:
    """The controller's attitude quaternion to MAVLink's FRD -> NED quaternion."""
    return (float(q[0]), float(q[1]), -float(q[2]), -float(q[3]))


def wrap_pi(angle: float) -> float:
    """An angle wrapped into [-pi, pi)."""
    return (angle + math.pi) % (2.0 * math.pi) - math.pi
