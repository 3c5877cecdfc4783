"""Rotations and frame conventions.

MAVLink: the world frame is NED (north, east, down), the body frame FRD (forward, right, down),
attitude is ZYX Euler angles (yaw ψ, then pitch θ, then roll φ), and the accelerometer measures
*specific force*, the body-frame value of (a − g): f = Rᵀ (a − g) with R = R_ned←frd, so a level
vehicle at rest reads f ≈ (0, 0, −9.81). The paper's frames have z up: its altitude error e_z = z_ref − z (up)
equals z_ned − z_ref,ned.

Every function here takes scalars or numpy arrays of any matching shape (vectorised over
samples); rotation matrices have shape (..., 3, 3).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

Array = NDArray[np.float64]

GRAVITY = 9.80665  # m/s², standard gravity
G_NED = np.array([0.0, 0.0, GRAVITY])  # gravity as a vector in NED (pointing down)


def rotation_ned_from_frd(roll: ArrayLike, pitch: ArrayLike, yaw: ArrayLike) -> Array:
    """R such that v_ned = R @ v_frd, from ZYX Euler angles (MAVLink ATTITUDE)."""
    phi, theta, psi = (np.asarray(a, dtype=np.float64) for a in (roll, pitch, yaw))
    cf, sf = np.cos(phi), np.sin(phi)
    ct, st = np.cos(theta), np.sin(theta)
    cp, sp = np.cos(psi), np.sin(psi)
    r = np.empty((*np.broadcast(phi, theta, psi).shape, 3, 3))
    r[..., 0, 0] = ct * cp
    r[..., 0, 1] = sf * st * cp - cf * sp
    r[..., 0, 2] = cf * st * cp + sf * sp
    r[..., 1, 0] = ct * sp
    r[..., 1, 1] = sf * st * sp + cf * cp
    r[..., 1, 2] = cf * st * sp - sf * cp
    r[..., 2, 0] = -st
    r[..., 2, 1] = sf * ct
    r[..., 2, 2] = cf * ct
    return r


def tilt(roll: ArrayLike, pitch: ArrayLike) -> Array:
    """Angle between the body z axis and the world z axis (paper Table 3, η), radians.

    η = atan2(√(R13² + R23²), R33) with R = R_ned←frd; the body z axis in the world is R's
    third column, whose components do not depend on yaw.
    """
    phi = np.asarray(roll, dtype=np.float64)
    theta = np.asarray(pitch, dtype=np.float64)
    r13 = np.cos(phi) * np.sin(theta)  # yaw-free part of R13, R23: their squares sum the same
    r23 = np.sin(phi)
    r33 = np.cos(phi) * np.cos(theta)
    return np.asarray(np.arctan2(np.hypot(r13, r23), r33), dtype=np.float64)


def inertial_acceleration_ned(
    xacc: ArrayLike, yacc: ArrayLike, zacc: ArrayLike, roll: ArrayLike, pitch: ArrayLike, yaw: ArrayLike
) -> Array:
    """Inertial acceleration in NED from FRD specific force: a = R f + g. Shape (..., 3)."""
    f = np.stack(np.broadcast_arrays(*(np.asarray(v, dtype=np.float64) for v in (xacc, yacc, zacc))),
                 axis=-1)
    r = rotation_ned_from_frd(roll, pitch, yaw)
    return np.asarray(np.einsum("...ij,...j->...i", r, f) + G_NED, dtype=np.float64)


def down_axis_frd(roll: ArrayLike, pitch: ArrayLike) -> tuple[Array, Array, Array]:
    """The world's down axis in body (FRD) axes: the third row of R = R_ned←frd,
    (R31, R32, R33) = (−sin θ, sin φ cos θ, cos φ cos θ). Yaw does not enter."""
    phi = np.asarray(roll, dtype=np.float64)
    theta = np.asarray(pitch, dtype=np.float64)
    ct = np.cos(theta)
    return -np.sin(theta), np.sin(phi) * ct, np.cos(phi) * ct


def vertical_features(xacc: ArrayLike, yacc: ArrayLike, zacc: ArrayLike, roll: ArrayLike,
                      pitch: ArrayLike) -> tuple[Array, Array, Array]:
    """(a_d, ‖a‖, η) from FRD specific force f and roll and pitch, a = R f + g the inertial
    acceleration in NED (:func:`inertial_acceleration_ned`) and η the tilt (:func:`tilt`),
    without yaw or 3×3 matrices: with r = R's third row (:func:`down_axis_frd`),
    a_d = r · f + g; ‖a‖ = ‖Rᵀ a‖ = ‖f + g rᵀ‖ (a rotation keeps lengths); cos η = R33 and
    sin η = ‖(R31, R32)‖ (a row of R is a unit vector). The same values to rounding, in a
    third of the numpy operations (they are what a live pull spends its time on)."""
    r1, r2, r3 = down_axis_frd(roll, pitch)
    fx, fy, fz = (np.asarray(v, dtype=np.float64) for v in (xacc, yacc, zacc))
    a_d = r1 * fx + r2 * fy + r3 * fz + GRAVITY
    norm = np.hypot(np.hypot(fx + GRAVITY * r1, fy + GRAVITY * r2), fz + GRAVITY * r3)
    eta = np.arctan2(np.hypot(r1, r2), r3)
    return a_d, norm, eta


def wrap_pi(angle: ArrayLike) -> Array:
    """Wrap angles to [−π, π)."""
    a = np.asarray(angle, dtype=np.float64)
    return np.asarray((a + np.pi) % (2.0 * np.pi) - np.pi, dtype=np.float64)
