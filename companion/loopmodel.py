"""One identified control loop (altitude, tilt or yaw) as polynomials in s.

Each loop of a multirotor is modelled as in paper section 2::

    M ẍ = f − (M / T_1) ẋ + F_ext            rigid body with linear drag, drag time constant T_1
    T_p ḟ + f = K_p u(t − τ)                  propulsion: first order plus delay (eq. 8)
    u = K_c e + K_d ė,   e = x_ref − x        PD controller

``M`` is the loop's inertia (the mass for altitude, a moment of inertia for tilt and yaw) and
``K_p = K_eq · M`` (paper §3.2: K_eq = K_p / m), so ``K_eq`` is the acceleration per unit of
controller output. The response of the error to an external force, with x_ref constant, is

    F_ext(s) = −E(s) · Z(s) / (T_p s + 1)
    Z(s)     = M [ (s² + s / T_1)(T_p s + 1) + K_eq (K_c + K_d s) e^{−τ s} ]

``Z`` is the loop's *impedance polynomial*; the closed loop is stable when ``Z`` has all its
roots in the left half plane. The paper's linear model (eq. 14) is the special case without drag
(1/T_1 → 0) and without delay (τ = 0). The delay is replaced by a Padé approximant
``e^{−τ s} ≈ P(−τ s) / P(τ s)``; every polynomial here is then multiplied through by ``P(τ s)``.

Polynomials are numpy coefficient arrays, highest power first (``numpy.polyval`` order).
"""

from __future__ import annotations

from dataclasses import dataclass
from math import factorial

import numpy as np
from numpy.typing import ArrayLike, NDArray

Poly = NDArray[np.float64]


def pade(tau: float, order: int) -> tuple[Poly, Poly]:
    """Padé approximant of e^{−τ s}: (numerator, denominator), highest power first.

    ``order`` 0 gives (1, 1). The numerator is P(−τ s), the denominator P(τ s), with
    P(x) = Σ_k c_k x^k, c_k = (2n−k)! n! / ((2n)! k! (n−k)!).
    """
    if order < 0:
        raise ValueError("Padé order must be >= 0")
    n = order
    c = np.array(
        [
            factorial(2 * n - k) * factorial(n) / (factorial(2 * n) * factorial(k) * factorial(n - k))
            for k in range(n + 1)
        ]
    )
    den = c * tau ** np.arange(n + 1)  # ascending powers of s
    num = den * (-1.0) ** np.arange(n + 1)
    return num[::-1].astype(np.float64), den[::-1].astype(np.float64)


def impedance(
    K_c: float,
    K_d: float,
    K_eq: float,
    T_p: float,
    inertia: float,
    *,
    T_1: float | None = None,
    tau: float = 0.0,
    pade_order: int = 2,
    controller: tuple[Poly, Poly] | None = None,
) -> tuple[Poly, Poly]:
    """The loop's impedance Z(s) / (T_p s + 1), as (numerator, denominator) polynomials.

    ``T_1=None`` means no drag; ``tau=0`` means no delay. With both, this is the factor the
    paper writes under eq. (13): ((K_c + s K_d) K_p + m s² (T_p s + 1)) / (T_p s + 1).
    Both polynomials carry the Padé denominator P(τ s) when τ > 0.

    ``controller`` (C_n, C_d) replaces the PD K_c + K_d s by any rational C(s) = C_n / C_d
    (a :class:`Cascade`'s): Z = M [(s² + s/T_1)(T_p s + 1) C_d + K_eq C_n e^{−τ s}] / C_d, and the
    denominator carries C_d. Powers of s shared by both (an integrator) are divided out.
    """
    drag = 0.0 if T_1 is None else 1.0 / T_1
    if tau > 0.0 and pade_order > 0:
        pn, pd = pade(tau, pade_order)
    else:
        pn, pd = np.array([1.0]), np.array([1.0])
    cn, cd = controller if controller is not None else (np.array([K_d, K_c]), np.array([1.0]))
    body = np.polymul(np.polymul([1.0, drag, 0.0], [T_p, 1.0]), cd)  # (s² + s/T_1)(T_p s + 1) C_d
    control = K_eq * np.asarray(cn, dtype=np.float64)  # K_eq C_n
    z = inertia * np.polyadd(np.polymul(body, pd), np.polymul(control, pn))
    den = np.polymul(np.polymul([T_p, 1.0], pd), cd)
    return cancel_s(_trim(z), _trim(den))


def closed_loop_poles(
    K_c: float,
    K_d: float,
    K_eq: float,
    T_p: float,
    *,
    T_1: float | None = None,
    tau: float = 0.0,
    pade_order: int = 2,
    controller: tuple[Poly, Poly] | None = None,
) -> NDArray[np.complex128]:
    """Poles of the closed loop (roots of the impedance polynomial)."""
    z, _ = impedance(K_c, K_d, K_eq, T_p, 1.0, T_1=T_1, tau=tau, pade_order=pade_order,
                     controller=controller)
    return np.roots(z).astype(np.complex128)


def _trim(raw: ArrayLike) -> Poly:
    p = np.atleast_1d(np.asarray(raw, dtype=np.float64))
    nz = np.flatnonzero(p != 0.0)
    return p[nz[0] :] if nz.size else np.array([0.0])


# --------------------------------------------------------------------------------------------
# The controllers real autopilots run: a cascade of a P on position (or angle), a PID on its
# rate and, for ArduPilot's altitude, a PID on the acceleration


@dataclass(frozen=True, slots=True)
class Pid:
    """One PID stage of a cascade, as ArduPilot's AC_PID and PX4's PID blocks compute it.

    With the stage's target r and measurement y::

        r_f = F_t(s) r                                  target low-passed at ``target_hz`` (FLTT)
        out = (P + I/s + D s F_d(s)) F_e(s) (r_f − y) + ff r_f

    the error low-passed at ``error_hz`` (FLTE), the derivative again at ``d_hz`` (FLTD); 0 Hz
    is no filter. ``ff`` is the stage's feed-forward of its own target (ATC_RAT_*_FF).
    """

    P: float
    I: float = 0.0  # noqa: E741 (the autopilots' own name)
    D: float = 0.0
    error_hz: float = 0.0
    d_hz: float = 0.0
    target_hz: float = 0.0
    ff: float = 0.0

    def tf(self) -> tuple[Poly, Poly]:
        """(numerator, denominator) from the (filtered) error to the output, feed-forward aside."""
        out: tuple[Poly, Poly] = (np.array([self.P]), np.array([1.0]))
        if self.I:
            out = tf_add(out, (np.array([self.I]), np.array([1.0, 0.0])))
        if self.D:
            out = tf_add(out, tf_mul((np.array([self.D, 0.0]), np.array([1.0])), low_pass(self.d_hz)))
        return tf_mul(out, low_pass(self.error_hz))

    def stage(self, target: tuple[Poly, Poly], measured: tuple[Poly, Poly]) -> tuple[Poly, Poly]:
        """The output's transfer function from e, given the target's and the *negated*
        measurement's (−y) transfer functions from e."""
        r_f = tf_mul(low_pass(self.target_hz), target)
        out = tf_mul(self.tf(), tf_add(r_f, measured))
        if self.ff:
            out = tf_add(out, tf_mul((np.array([self.ff]), np.array([1.0])), r_f))
        return out


@dataclass(frozen=True, slots=True)
class Cascade:
    """The loop controller of a real autopilot, from the error e = x_ref − x to its output u.

    ::

        rate target   r* = outer_p · e                         (position or angle P, 1/s)
        rate stage    y = rate(r*, F_r(s) ẋ)                    (a :class:`Pid`; ẋ low-passed
                                                                  at rate_feedback_hz)
        accel stage   u0 = accel(y, F_a(s) ẍ)                   (optional, ẍ low-passed at
                                                                  accel_feedback_hz); else u0 = y
        output        u = scale · F_o(s) · u0                   (low-passed at output_hz)

    With x_ref held (a hover), ẋ = −ė and ẍ = −ë, so u = C(s) e; without filters or feed-
    forward C = scale · accel · [rate · (outer_p + s) + s²] (or scale · rate · (outer_p + s)
    without the accel stage).

    ArduPilot's altitude: PSC_POSZ_P, PSC_VELZ_*, PSC_ACCZ_* in cm, the output in throttle
    (× 0.001, so ``scale`` = 0.1 for metres), then the motors' 2 Hz throttle filter. PX4's
    altitude: MPC_Z_P, MPC_Z_VEL_*_ACC giving an acceleration, thrust = acceleration ×
    hover thrust / g. Yaw on either: the angle P, then the rate PID.
    """

    outer_p: float
    rate: Pid
    accel: Pid | None = None
    rate_feedback_hz: float = 0.0
    accel_feedback_hz: float = 0.0
    scale: float = 1.0
    output_hz: float = 0.0

    def tf(self) -> tuple[Poly, Poly]:
        """(numerator, denominator) of C(s), u = C(s) e, highest power first."""
        one = np.array([1.0])
        c = self.rate.stage((np.array([self.outer_p]), one),
                            tf_mul((np.array([1.0, 0.0]), one), low_pass(self.rate_feedback_hz)))
        if self.accel is not None:
            acc_fb = tf_mul((np.array([1.0, 0.0, 0.0]), one), low_pass(self.accel_feedback_hz))
            c = self.accel.stage(c, acc_fb)
        c = tf_mul(c, low_pass(self.output_hz))
        return _trim(self.scale * c[0]), _trim(c[1])


def low_pass(hz: float) -> tuple[Poly, Poly]:
    """A first-order low-pass ω/(s + ω) at ``hz`` (ω = 2π hz); ``hz`` 0 is no filter (1)."""
    if hz <= 0.0:
        return np.array([1.0]), np.array([1.0])
    w = 2.0 * np.pi * hz
    return np.array([w]), np.array([1.0, w])


def tf_mul(a: tuple[Poly, Poly], b: tuple[Poly, Poly]) -> tuple[Poly, Poly]:
    """The product of two rational functions (numerator, denominator)."""
    return _f64(np.polymul(a[0], b[0])), _f64(np.polymul(a[1], b[1]))


def tf_add(a: tuple[Poly, Poly], b: tuple[Poly, Poly]) -> tuple[Poly, Poly]:
    """The sum of two rational functions, over the common denominator (the product when the
    denominators differ)."""
    if a[1].shape == b[1].shape and np.array_equal(a[1], b[1]):
        return _f64(np.polyadd(a[0], b[0])), a[1]
    return (_f64(np.polyadd(np.polymul(a[0], b[1]), np.polymul(b[0], a[1]))),
            _f64(np.polymul(a[1], b[1])))


def _f64(p: ArrayLike) -> Poly:
    return np.asarray(p, dtype=np.float64)


def cancel_s(num: Poly, den: Poly) -> tuple[Poly, Poly]:
    """Divide out the powers of s that both polynomials share (trailing zero coefficients):
    an integrator in a controller puts s in both the impedance and its denominator."""
    k = 0
    while k < len(num) - 1 and k < len(den) - 1 and num[-1 - k] == 0.0 and den[-1 - k] == 0.0:
        k += 1
    return (num[: len(num) - k], den[: len(den) - k]) if k else (num, den)
