"""The plant fitted from the motors to the motion (see :mod:`companion.identify`)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy import optimize, signal

from companion.identify.flight import RATE_HZ

Array = NDArray[np.float64]



@dataclass(frozen=True)
class PlantFit:
    """a = Σ k_i L(u_i) − rate / T_1 + c, L = e^{−τ s}/(T_p s + 1), and how well it predicts."""

    k: tuple[float, ...]
    inv_T_1: float
    c: float
    T_p: float
    tau: float
    r2_fit: float
    r2_holdout: float
    samples_fit: int
    samples_holdout: int

    @property
    def T_1(self) -> float:
        """The drag time constant (s); capped at 100 s where the fit finds no drag."""
        return 100.0 if self.inv_T_1 <= 0.01 else 1.0 / self.inv_T_1


def lag(u: Array, T_p: float, tau: float, rate_hz: float = RATE_HZ) -> Array:
    """u (one column per input, or one input) through e^{−τ s}/(T_p s + 1): the exact
    first-order response of held samples, then a delay by linear interpolation; at rest at u[0]
    before the start."""
    a = math.exp(-1.0 / (rate_hz * T_p))
    y = np.asarray(signal.lfilter([1.0 - a], [1.0, -a], u - u[0], axis=0) + u[0], dtype=np.float64)
    shift = tau * rate_hz
    if shift <= 0.0:
        return y
    k, frac = int(shift), shift - int(shift)
    # y(t − shift) = (1 − frac) y[i − k] + frac y[i − k − 1], y[j < 0] = y[0]
    pad = np.concatenate([np.repeat(y[:1], k + 1, axis=0), y])
    n = y.shape[0]
    return np.asarray((1.0 - frac) * pad[1:n + 1] + frac * pad[:n], dtype=np.float64)


def r2(y: Array, yhat: Array) -> float:
    ss = float(np.sum((y - np.mean(y)) ** 2))
    return 1.0 - float(np.sum((y - yhat) ** 2)) / ss if ss > 0.0 else -math.inf


def fit_plant(u: Array, accel: Array, rate: Array, fit: NDArray[np.bool_],
              holdout: NDArray[np.bool_], *, rate_hz: float = RATE_HZ) -> PlantFit:
    """Fit ``accel = Σ k_i L(u_i) − rate / T_1 + c`` on ``fit``, score it on ``holdout``.

    ``u`` has one column per input. A grid over T_p (2 ms–0.5 s) and τ (0–0.15 s), then a
    Nelder–Mead refinement of both; least squares for the rest at each point.
    """
    u2 = u.reshape(len(u), -1)

    def solve(tp: float, tau: float) -> tuple[float, Array]:
        x = np.column_stack([lag(u2, tp, tau, rate_hz), -rate, np.ones_like(rate)])
        theta = np.asarray(np.linalg.lstsq(x[fit], accel[fit], rcond=None)[0], dtype=np.float64)
        resid = accel[fit] - x[fit] @ theta
        return float(resid @ resid), theta

    best = (math.inf, 0.02, 0.0)
    for tau in np.arange(0.0, 0.1501, 0.01):
        for tp in np.geomspace(0.002, 0.5, 18):
            c, _ = solve(float(tp), float(tau))
            if c < best[0]:
                best = (c, float(tp), float(tau))

    def cost(p: Array) -> float:
        tp, tau = math.exp(p[0]), max(float(p[1]), 0.0)
        return solve(tp, tau)[0]

    res = optimize.minimize(cost, np.array([math.log(best[1]), best[2]]), method="Nelder-Mead",
                            options={"xatol": 1e-4, "fatol": 1e-9, "maxiter": 200})
    tp, tau = math.exp(float(res.x[0])), max(float(res.x[1]), 0.0)
    _, theta = solve(tp, tau)
    x = np.column_stack([lag(u2, tp, tau, rate_hz), -rate, np.ones_like(rate)])
    pred = x @ theta
    n = u2.shape[1]
    return PlantFit(k=tuple(float(v) for v in theta[:n]), inv_T_1=float(theta[n]),
                    c=float(theta[n + 1]), T_p=tp, tau=tau,
                    r2_fit=r2(accel[fit], pred[fit]), r2_holdout=r2(accel[holdout], pred[holdout]),
                    samples_fit=int(fit.sum()), samples_holdout=int(holdout.sum()))


def derivative(x: Array, rate_hz: float = RATE_HZ, cutoff_hz: float = 20.0) -> Array:
    """dx/dt, zero-phase low-passed at ``cutoff_hz`` (an angular acceleration from rates)."""
    sos = signal.butter(2, cutoff_hz, fs=rate_hz, output="sos")
    return np.asarray(np.gradient(signal.sosfiltfilt(sos, x), 1.0 / rate_hz), dtype=np.float64)


# --------------------------------------------------------------------------------------------
