"""The pull force, observed: newtons from the altitude error, the same quantity on every airframe.

A person's force and the error it causes are tied by the altitude loop (paper §3, eq. 13):
``F(s) = Z(s) / (T_p s + 1) · e_z(s)`` (:func:`~companion.loopmodel.impedance`; F downward
positive, e_z positive below the target). On the TID's e_z — the base's response to the same
force — the base's loop gives that force back in newtons, whichever airframe flew it. The
inverse is improper (``m s²``: a force shows first in the acceleration), so it is rolled off by a
third-order low-pass at :data:`CUTOFF_HZ`; at s = 0 it is the loop's static stiffness
``K_eq·M·K_c`` (10.6 N/m on the base), at high frequency the low-pass's roll-off.

Why: e_z is the force smeared by the loop. A knock of 10 N for 50 ms and a pull of 2 N for
0.3 s both dip the base by 5 cm; in the observed force one is a tall spike and the other a
plateau. :class:`SustainedForce` is the physical rule "a pull is at least ``force_n``
downward for at least ``hold_s``".
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from companion.loopmodel import impedance
from companion.profile import Loop, Profile
from companion.sos import bilinear_zpk, sosfilt_zi, zpk2sos

Array = NDArray[np.float64]

__all__ = ["CUTOFF_HZ", "FORCE_FEATURE", "ForceObserver", "SustainedForce"]

FORCE_FEATURE = "force_z"
"""The observed force as a network input: the observer run on the detector's e_z steps (the
TID's e_z block means), restarted with them at every new segment."""

CUTOFF_HZ = 4.0
"""The observer's roll-off (third order): above the loops' bandwidth, below the rotor noise."""


class ForceObserver:
    """The external vertical force (N, down positive) from e_z through one altitude ``loop`` of a
    vehicle of ``mass_kg``, streaming at ``rate_hz`` (the TID's 1 kHz or the detector's steps).

    NaN samples give NaN and restart the filter at the next finite sample (a gap in telemetry).
    :meth:`for_profile` takes the loop and mass of a profile (the base, for TID e_z).
    """

    def __init__(self, loop: Loop, mass_kg: float, rate_hz: float = 1000.0,
                 cutoff_hz: float = CUTOFF_HZ) -> None:
        if not (math.isfinite(rate_hz) and rate_hz > 2.0 * cutoff_hz > 0.0):
            raise ValueError(f"rate_hz={rate_hz!r}: expected more than twice the cut-off {cutoff_hz:g} Hz")
        controller = loop.controller_polys() if not loop.is_pd else None
        num, den = impedance(loop.K_c, loop.K_d, loop.K_eq, loop.T_p, mass_kg, T_1=loop.T_1, tau=loop.tau,
                             controller=controller)
        w = 2.0 * math.pi * cutoff_hz
        roll = np.polymul(np.polymul([1.0 / w, 1.0], [1.0 / w, 1.0]), [1.0 / w, 1.0])
        full = np.polymul(den, roll)
        self.rate_hz = rate_hz
        self.static_n_per_m = float(np.polyval(num, 0.0) / np.polyval(den, 0.0))
        # designed as the TID's filters are (companion.sos: scipy.signal's arithmetic without
        # its import, which the service's start-up cannot afford), run as second-order sections
        z, p, k = bilinear_zpk(np.roots(num), np.roots(full), float(num[0] / full[0]), rate_hz)
        self.sos = zpk2sos(z, p, k)
        self._zi1 = sosfilt_zi(self.sos)
        self._zi: Array | None = None

    @classmethod
    def for_profile(cls, profile: Profile, rate_hz: float = 1000.0) -> ForceObserver:
        return cls(profile.loops.altitude, profile.mass_kg, rate_hz)

    def reset(self) -> None:
        self._zi = None

    def response(self, f_hz: float) -> complex:
        """The digital filter's gain at ``f_hz`` (N/m)."""
        zz = np.exp(2j * math.pi * f_hz / self.rate_hz)
        h = complex(1.0)
        for b0, b1, b2, a0, a1, a2 in self.sos:
            h *= (b0 + b1 / zz + b2 / zz**2) / (a0 + a1 / zz + a2 / zz**2)
        return h

    def run(self, e_z: Array) -> Array:
        """F for each sample of ``e_z`` (m), continuing from the previous call."""
        e = np.asarray(e_z, dtype=np.float64)
        out = np.full(e.shape, np.nan)
        finite = np.isfinite(e)
        edges = np.flatnonzero(np.diff(np.concatenate([[0], finite.astype(np.int8), [0]])))
        for k, (a, b) in enumerate(zip(edges[::2], edges[1::2], strict=True)):
            if self._zi is None or k > 0 or a > 0:
                # start at rest at the run's first value: its static force, no transient
                self._zi = self._zi1 * e[a]
            out[a:b] = self._filter(e[a:b])
        if len(e) and not finite[-1]:
            self._zi = None
        return out

    def _filter(self, x: Array) -> Array:
        """scipy.signal.sosfilt's recursion (transposed direct form II), carrying the state."""
        assert self._zi is not None
        zi = [list(r) for r in self._zi.tolist()]
        secs = [tuple(r) for r in self.sos.tolist()]
        y = x.tolist()
        for n, v in enumerate(y):
            for i, (b0, b1, b2, _, a1, a2) in enumerate(secs):
                z = zi[i]
                out = b0 * v + z[0]
                z[0] = b1 * v - a1 * out + z[1]
                z[1] = b2 * v - a2 * out
                v = out
            y[n] = v
        self._zi = np.asarray(zi)
        return np.asarray(y)


#: the calm the :class:`SustainedForce` rule measures a pull against, when ``noise_k`` > 0: the
#: force's median and spread over the CALM_WINDOW_S before the last CALM_GUARD_S (so a pull has
#: been held, and called, before it enters its own calm), sampled every CALM_STEP_S
CALM_WINDOW_S = 5.0
CALM_GUARD_S = 1.0
CALM_STEP_S = 0.02
#: the calm's statistics are recomputed this often, and used once they span this much
CALM_UPDATE_S = 0.1
CALM_MIN_S = 2.0


@dataclass
class SustainedForce:
    """Fires when the observed force has stayed at or above ``force_n`` for ``hold_s`` (once per
    run above); streaming over arrays of (time µs, force N).

    With ``noise_k`` > 0 the rule is measured against the recent calm instead of zero: the force
    must stand ``max(force_n, noise_k · spread)`` above the calm's median, its spread being half
    the 16th–84th percentile range (σ for Gaussian noise) over :data:`CALM_WINDOW_S` ending
    :data:`CALM_GUARD_S` ago. In still air that is the plain rule less any steady offset (a
    payload heavier than the profile's mass); in gusty wind the bar rises with the force the
    wind itself makes, a constant false-alarm rate rather than a constant force. A knock inside
    the calm moves percentiles little. Until the calm spans :data:`CALM_MIN_S` (the first
    seconds of a segment) the rule does not fire: it cannot yet tell a pull from the air, and
    the network decides alone. A NaN ends a run and is left out of the calm.
    """

    force_n: float
    hold_s: float
    noise_k: float = 0.0
    _since_us: float | None = field(default=None, init=False)
    _fired: bool = field(default=False, init=False)
    _calm: deque[tuple[float, float]] = field(default_factory=deque, init=False)
    _next_sample_us: float = field(default=-math.inf, init=False)
    _next_update_us: float = field(default=-math.inf, init=False)
    _level: float = field(default=0.0, init=False)
    _bar: float = field(default=0.0, init=False)

    def __post_init__(self) -> None:
        self.reset()

    def reset(self) -> None:
        self._since_us, self._fired = None, False
        self._calm.clear()
        self._next_sample_us = self._next_update_us = -math.inf
        self._level, self._bar = 0.0, math.inf if self.noise_k > 0.0 else self.force_n

    def run(self, time_us: Array, force: Array) -> list[float]:
        out: list[float] = []
        need = self.hold_s * 1e6
        adaptive = self.noise_k > 0.0
        for t, f in zip(np.asarray(time_us).tolist(), np.asarray(force).tolist(), strict=True):
            if adaptive:
                self._track(t, f)
            if f - self._level >= self._bar:  # NaN compares false: a gap ends a run
                if self._since_us is None:
                    self._since_us = t
                if not self._fired and t - self._since_us >= need:
                    out.append(t)
                    self._fired = True
            else:
                self._since_us, self._fired = None, False
        return out

    def _track(self, t: float, f: float) -> None:
        """Keep the calm's samples and, every :data:`CALM_UPDATE_S`, its level and the bar."""
        calm = self._calm
        if t >= self._next_sample_us and math.isfinite(f):
            calm.append((t, f))
            self._next_sample_us = t + CALM_STEP_S * 1e6
        if t < self._next_update_us:
            return
        self._next_update_us = t + CALM_UPDATE_S * 1e6
        while calm and calm[0][0] < t - (CALM_WINDOW_S + CALM_GUARD_S) * 1e6:
            calm.popleft()
        end = t - CALM_GUARD_S * 1e6
        window = [v for s, v in calm if s <= end]
        if not window or end - calm[0][0] < CALM_MIN_S * 1e6:
            self._level, self._bar = 0.0, math.inf
            return
        lo, mid, hi = np.percentile(window, (16.0, 50.0, 84.0))
        self._level = float(mid)
        self._bar = max(self.force_n, self.noise_k * 0.5 * float(hi - lo))
