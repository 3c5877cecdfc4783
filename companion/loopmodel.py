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
) -> tuple[Poly, Poly]:
    """The loop's impedance Z(s) / (T_p s + 1), as (numerator, denominator) polynomials.

    ``T_1=None`` means no drag; ``tau=0`` means no delay. With both, this is the factor the
    paper writes under eq. (13): ((K_c + s K_d) K_p + m s² (T_p s + 1)) / (T_p s + 1).
    Both polynomials carry the Padé denominator P(τ s) when τ > 0.
    """
    drag = 0.0 if T_1 is None else 1.0 / T_1
    if tau > 0.0 and pade_order > 0:
        pn, pd = pade(tau, pade_order)
    else:
        pn, pd = np.array([1.0]), np.array([1.0])
    body = np.polymul([1.0, drag, 0.0], [T_p, 1.0])  # (s² + s/T_1)(T_p s + 1)
    control = K_eq * np.array([K_d, K_c])  # K_eq (K_d s + K_c)
    z = inertia * np.polyadd(np.polymul(body, pd), np.polymul(control, pn))
    den = np.polymul([T_p, 1.0], pd)
    return _trim(z), _trim(den)


def closed_loop_poles(
    K_c: float,
    K_d: float,
    K_eq: float,
    T_p: float,
    *,
    T_1: float | None = None,
    tau: float = 0.0,
    pade_order: int = 2,
) -> NDArray[np.complex128]:
    """Poles of the closed loop (roots of the impedance polynomial)."""
    z, _ = impedance(K_c, K_d, K_eq, T_p, 1.0, T_1=T_1, tau=tau, pade_order=pade_order)
    return np.roots(z).astype(np.complex128)


def _trim(raw: ArrayLike) -> Poly:
    p = np.atleast_1d(np.asarray(raw, dtype=np.float64))
    nz = np.flatnonzero(p != 0.0)
    return p[nz[0] :] if nz.size else np.array([0.0])
