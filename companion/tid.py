"""The training and inference domain (TID): each airframe's features mapped into the base's.

Paper §3.2. For the same human force F_h on two airframes, each loop of
:mod:`companion.loopmodel` gives F_h = −E · Z(s) / (T_p s + 1), so the error the *base* (b)
would show for the error measured on the *airframe* (a) is

    E_b(s) / E_a(s) = H(s) = [Z_a(s) (T_pb s + 1)] / [Z_b(s) (T_pa s + 1)]

with Z(s) = M [(s² + s/T_1)(T_p s + 1) + K_eq (K_c + K_d s) e^{−τ s}] and K_p = K_eq · M
(paper: K_eq = K_p / m, so the mass, or inertia, comes from the profile and K_p = K_eq · M).

Variants (all biproper rational functions N(s)/D(s)):

``eq14``  no drag, no delay: the paper's fourth-order transform, eq. (14), exact for that model.
``eq15``  eq. (14) truncated to its s⁰, s¹, s² terms: the paper's second-order transform (15).
``eq17``  truncated to s⁰, s¹: the paper's first-order transform (17), its choice for tilt.
``full``  beyond the paper: drag T_1 and delay τ kept, e^{−τs} as a Padé approximant.
``none``  the identity: the feature is used as measured (where the measurement in docs/tid.md
          shows that no loop ratio predicts it better).

Since H is linear and time invariant, the same H maps the velocity and the acceleration of the
error, so one H per loop serves a position-like feature (e_z, tilt), its rate and its
acceleration (|a|, paper: "the same transformation as of a_z is assumed").

How the numerator is realised (paper: "easy to realise due to the presence of ż and z̈
estimates"). Writing N(s) = Σ n_k s^k, a feature with measured derivatives is transformed as

    H x = [n_0 x + n_1 ẋ_meas + (n_2 + n_3 s + … ) ẍ_meas] / D(s)

using the autopilot's velocity (LOCAL_POSITION_NED) and the IMU's inertial acceleration instead
of differentiating a 50–120 Hz position: every term is then proper and the only filtering is
the denominator's, which smooths the noisy acceleration. A feature without measured
derivatives (tilt, |a|) is filtered directly by N/D. These are the "velocity and acceleration
variants" of the paper: the same H, fed from velocity or acceleration measurements.

Each continuous H is discretised once, by the bilinear transform at the TID rate, into a
direct-form-II-transposed filter with one state shared by its inputs. The streaming form
(:meth:`FeatureFilter.step`) and the array form (:meth:`FeatureFilter.run`) give the same
output. The base transformed into itself has N = D: the filter is then exactly the identity.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal, get_args

import numpy as np
from numpy.typing import NDArray

from companion.errors import ProfileError
from companion.loopmodel import Poly, cancel_s, impedance, tf_mul
from companion.profile import Loop, Profile
from companion.sos import bilinear_zpk, sosfilt_zi, zpk2sos

Variant = Literal["eq14", "eq15", "eq17", "full", "none"]
VARIANTS: tuple[Variant, ...] = get_args(Variant)
LoopName = Literal["altitude", "tilt", "yaw"]
NormRealisation = Literal["vertical", "deviation"]

Array = NDArray[np.float64]


@dataclass(frozen=True)
class TransferFunction:
    """A continuous rational transfer function N(s)/D(s), coefficients highest power first."""

    num: Poly
    den: Poly

    def __call__(self, s: complex | NDArray[np.complexfloating[Any, Any]]) -> NDArray[np.complex128]:
        return np.asarray(np.polyval(self.num, s) / np.polyval(self.den, s), dtype=np.complex128)

    @property
    def dc_gain(self) -> float:
        return float(self.num[-1] / self.den[-1])

    @property
    def hf_gain(self) -> float:
        """Limit of H(s) as s → ∞ (0 when strictly proper)."""
        if len(self.num) < len(self.den):
            return 0.0
        return float(self.num[0] / self.den[0])

    def poles(self) -> NDArray[np.complex128]:
        return np.asarray(np.roots(self.den), dtype=np.complex128)

    def zeros(self) -> NDArray[np.complex128]:
        return np.asarray(np.roots(self.num), dtype=np.complex128)

    def describe(self, var: str = "s") -> str:
        return f"({_poly_str(self.num, var)}) / ({_poly_str(self.den, var)})"


def loop_ratio(air: Loop, base: Loop, variant: Variant, *, pade_order: int = 2) -> TransferFunction:
    """H(s) = E_base / E_air for one loop: see the module docstring."""
    if variant not in VARIANTS:
        raise ValueError(f"unknown TID variant {variant!r}; expected one of {VARIANTS}")
    if variant == "none":
        return TransferFunction(num=np.array([1.0]), den=np.array([1.0]))
    full = variant == "full"

    def imp(loop: Loop) -> tuple[Poly, Poly]:
        return impedance(
            loop.K_c, loop.K_d, loop.K_eq, loop.T_p, loop.inertia,
            T_1=loop.T_1 if full else None, tau=loop.tau if full else 0.0, pade_order=pade_order,
            controller=loop.controller_tf(),
        )

    z_a, d_a = imp(air)
    z_b, d_b = imp(base)
    num, den = _leak(*cancel_s(*tf_mul((z_a, d_a), (d_b, z_b))))
    keep = {"eq14": None, "full": None, "eq15": 3, "eq17": 2, "none": None}[variant]
    if keep is not None:  # truncate to the lowest powers of s
        num, den = num[-keep:], den[-keep:]
    scale = den[0]
    return TransferFunction(num=num / scale, den=den / scale)


def controller_ratio(air: Loop, base: Loop) -> TransferFunction:
    """C_b(s) / C_a(s): the controller outputs for the same error; for two PD loops
    (K_cb + K_db s)/(K_ca + K_da s), biproper because profiles require K_d > 0.

    Cascades (:class:`~companion.loopmodel.Cascade`) are biproper too: each stage's numerator
    and denominator have the same degree except for the derivative and acceleration terms,
    which their filters make proper.
    """
    if air.controller is None and base.controller is None:
        return TransferFunction(num=np.array([base.K_d, base.K_c]) / air.K_d,
                                den=np.array([air.K_d, air.K_c]) / air.K_d)
    (bn, bd), (an, ad) = base.controller_polys(), air.controller_polys()
    num, den = _leak(*cancel_s(*tf_mul((bn, bd), (ad, an))))
    # the paper's PD has an unfiltered derivative, an autopilot's cascade filters its output:
    # their ratio rises without bound; roll it off where the PD's derivative would be filtered
    for _ in range(len(np.trim_zeros(num, "f")) - len(den)):
        den = np.asarray(np.polymul(den, [1.0 / (2.0 * np.pi * ROLL_OFF_HZ), 1.0]), dtype=np.float64)
    return TransferFunction(num=num / den[0], den=den / den[0])


ROLL_OFF_HZ = 50.0
"""Where a controller ratio that would be improper (a PD base over a filtered cascade) is rolled
off, one pole per excess power of s: a derivative filter the paper's PD leaves out."""


LEAK_RAD_S = 0.2
"""Where a transform's pole at s = 0 goes (rad/s). An airframe whose loop integrates (ArduPilot's
and PX4's cascades carry an I term) has no static error under a constant force, a PD base has
one: their exact ratio grows without bound as s → 0. A pole at −0.2 rad/s instead keeps the gain
within 3 % of the exact one above 0.8 rad/s (the slowest pulls, 4 s) and bounds the DC gain."""


def _leak(num: Poly, den: Poly) -> tuple[Poly, Poly]:
    """Replace each pole at s = 0 of num/den (den's trailing zeros) by one at −LEAK_RAD_S."""
    k = 0
    while k < len(den) - 1 and den[-1 - k] == 0.0:
        k += 1
    if not k:
        return num, den
    den = den[: len(den) - k]
    for _ in range(k):
        den = np.asarray(np.polymul(den, [1.0, LEAK_RAD_S]), dtype=np.float64)
    return num, den


# --------------------------------------------------------------------------------------------
# Features and how each is realised


@dataclass(frozen=True)
class FeatureSpec:
    """Which loop transforms a feature, and the measured derivatives that realise it.

    ``inputs`` names the feature followed by its measured derivatives (order 0, 1, 2).
    ``offset`` is the value at rest (specific force z ≈ −g): the deviation is transformed.
    ``hover_baseline``: the feature's value at rest is not known in advance (‖a‖ is a rectified
    signal whose mean at rest is the airframe's noise and vibration): in the ``deviation``
    realisation the pipeline transforms the deviation from the mean latched at hover and adds
    that mean back, so the transform scales the interaction, not the airframe's noise floor.
    ``vertical``: the feature is the norm of a vector whose vertical component (this signal,
    signed) is what the loop maps; in the ``vertical`` realisation (the default,
    :attr:`TidTransform.norm_realisation`) that component goes through the loop's H and the
    norm is taken again with the horizontal part as measured: ‖a‖ rectifies a_z, and a filter
    of |a_z| is not the |·| of a filtered a_z (their zero crossings and lobes differ).
    """

    loop: LoopName
    inputs: tuple[str, ...]
    offset: float = 0.0
    controller: bool = False  # a controller output: also apply the controller ratio
    hover_baseline: bool = False
    vertical: str = ""


FEATURES: dict[str, FeatureSpec] = {
    # SDP / CDDP (paper Table 3)
    "e_z": FeatureSpec("altitude", ("e_z", "e_z_rate", "e_z_acc")),
    "acc_norm": FeatureSpec("altitude", ("acc_norm",), hover_baseline=True, vertical="e_z_acc"),
    "tilt": FeatureSpec("tilt", ("tilt",)),
    # SYT (paper §3.1)
    "roll": FeatureSpec("tilt", ("roll", "roll_rate")),
    "pitch": FeatureSpec("tilt", ("pitch", "pitch_rate")),
    "yaw": FeatureSpec("yaw", ("yaw", "yaw_rate")),
    "xacc": FeatureSpec("tilt", ("xacc",)),
    "yacc": FeatureSpec("tilt", ("yacc",)),
    "zacc": FeatureSpec("altitude", ("zacc",), offset=-9.80665),
    "yaw_out": FeatureSpec("yaw", ("yaw_out",), controller=True),
}

# Chosen per feature by the measurement in docs/tid.md (`python bench/tid_variants.py`): the
# full loop model where a loop ratio predicts the feature (altitude and yaw responses), none
# where the feature is set by the position hold, which no profile identifies (tilt, horizontal),
# or where the interaction hardly moves it and any gain only scales sensor noise (zacc in SYT).
DEFAULT_VARIANTS: dict[str, Variant] = {
    "e_z": "full",
    "acc_norm": "full",
    "tilt": "none",
    "roll": "none",
    "pitch": "none",
    "yaw": "full",
    "xacc": "none",
    "yacc": "none",
    "zacc": "none",
    "yaw_out": "full",
}

# Realise the numerator from measured derivatives (True) or filter the feature alone (False),
# also chosen by the measurement in docs/tid.md: with calibrated sensor noise, the accelerometer's
# bias and vibration cost more than the 50–120 Hz position's interpolation corners.
DEFAULT_MEASURED_DERIVATIVES: dict[str, bool] = dict.fromkeys(
    ("e_z", "acc_norm", "tilt", "roll", "pitch", "yaw", "xacc", "yacc", "zacc", "yaw_out"), False)


class FeatureFilter:
    """y = Σ_j H_j(z) x_j: one feature's discretised TID transform, streaming or array.

    Each input's H_j = N_j / D is a cascade of second-order sections (direct form II
    transposed biquads): well conditioned at a 1 kHz TID rate, where the coefficients of one
    fourth- or eighth-order polynomial in z would not be.
    """

    def __init__(self, sos: Sequence[Array], *, identity: bool = False) -> None:
        self.sos = [np.asarray(s, dtype=np.float64).reshape(-1, 6) for s in sos]
        self.identity = identity
        self._coef = [[tuple(float(c) for c in sec) for sec in s] for s in self.sos]
        self._map: _BlockMap | None = None
        self._lists: list[list[list[float]]] = []
        self._vec: Array | None = None  # the state as the block map left it (the lists stale)
        self.reset()

    @property
    def state(self) -> list[list[list[float]]]:
        """The biquad states, input by input, section by section: [z1, z2] each."""
        if self._vec is not None:
            vec, self._vec = self._vec, None
            k = 0
            for st in self._lists:
                for sec in st:
                    sec[0], sec[1] = float(vec[k]), float(vec[k + 1])
                    k += 2
        return self._lists

    @property
    def n_inputs(self) -> int:
        return len(self.sos)

    def reset(self, x0: Sequence[float] | None = None) -> None:
        """Zero state, or the steady state for inputs held constant at ``x0``."""
        self._vec = None
        self._lists = []
        for j, s in enumerate(self.sos):
            x = 0.0 if x0 is None else float(x0[j])
            zi = sosfilt_zi(s) * x if x != 0.0 else np.zeros((s.shape[0], 2))
            self._lists.append([[float(a), float(b)] for a, b in zi])

    def step(self, x: Sequence[float]) -> float:
        """One sample in (the feature and its measured derivatives), one sample out."""
        y = 0.0
        for coef, st, v in zip(self._coef, self.state, x, strict=True):
            for (b0, b1, b2, _a0, a1, a2), z in zip(coef, st, strict=True):
                out = b0 * v + z[0]
                z[0] = b1 * v - a1 * out + z[1]
                z[1] = b2 * v - a2 * out
                v = out
            y += v
        return y

    def _state_vector(self) -> Array:
        """The biquad states stacked, input by input, section by section, two each (not to
        be written to: it may be the filter's own)."""
        if self._vec is not None:
            return self._vec
        return np.array([z for st in self._lists for sec in st for z in sec], dtype=np.float64)

    def _set_state_vector(self, vec: Array) -> None:
        """Take ``vec`` (as :meth:`_state_vector` stacks it, and not written to after) as the
        state: kept as it is, put back in the lists only when :attr:`state` is read."""
        self._vec = np.asarray(vec, dtype=np.float64)

    def run(self, x: Array) -> Array:
        """Array form: ``x`` has shape (n_samples, n_inputs); the state carries over.

        Blocks of up to :data:`BLOCK` samples (what the live service pulls: 10–50 at a time)
        run as one linear map of the state and the inputs (:class:`_BlockMap`): a few small
        matrix products instead of one ``scipy.signal.sosfilt`` call per input, which costs
        40 µs of argument checking whatever the length. Longer blocks (a log replayed) run
        :data:`BLOCK` samples at a time. The recursion's values to rounding (~1e-13 relative).
        """
        x = np.asarray(x, dtype=np.float64)
        if x.ndim != 2 or x.shape[1] != self.n_inputs:
            raise ValueError(f"expected shape (n, {self.n_inputs}), got {x.shape}")
        n = x.shape[0]
        if n == 0:
            return np.zeros(0)
        if not self.sos:
            return np.zeros(n)
        if self._map is None:
            self._map = _BlockMap(self)
        s = self._state_vector()
        if n <= BLOCK:
            y, s = self._map.run(s, x)
        else:
            y = np.empty(n)
            for i in range(0, n, BLOCK):
                y[i:i + BLOCK], s = self._map.run(s, x[i:i + BLOCK])
        self._set_state_vector(s)
        return y


BLOCK = 64
"""The longest block :meth:`FeatureFilter.run` maps in one step (longer ones: in pieces)."""


class _BlockMap:
    """A filter's cascade over ``n ≤ BLOCK`` samples as one linear map: with s the stacked
    biquad states (two per section, input by input) and u_j the inputs,

        y = O_n s + Σ_j H_j,n u_j,    s' = A^n s + Σ_j R_j,n u_j,

    where O_n's rows are C A^t, H_j,n is the lower-triangular Toeplitz matrix of input j's
    impulse response and R_j,n's columns are A^(n−1−i) B_j. (A, B, C, D) come from running one
    step of the recursion from each unit state and each unit input; every n's matrices are
    slices of the ones for BLOCK, built once.
    """

    def __init__(self, f: FeatureFilter) -> None:
        saved = f._state_vector()
        k, m = saved.shape[0], f.n_inputs
        a, b = np.zeros((k, k)), np.zeros((k, m))
        c, d = np.zeros(k), np.zeros(m)

        def one_step(state: Array, u: list[float]) -> tuple[float, Array]:
            f._set_state_vector(state)
            y = f.step(u)
            return y, f._state_vector()

        try:
            for i in range(k):
                c[i], a[:, i] = one_step(np.eye(k)[i], [0.0] * m)
            for j in range(m):
                d[j], b[:, j] = one_step(np.zeros(k), [float(q == j) for q in range(m)])
        finally:
            f._set_state_vector(saved)
        n = BLOCK
        powers = [np.eye(k)]
        for _ in range(n):
            powers.append(a @ powers[-1])
        self.obs = np.stack([c @ powers[t] for t in range(n)])  # (n, k): C A^t
        ab = np.stack([powers[t] @ b for t in range(n)])  # (n, k, m): A^t B
        h = np.concatenate([d[None, :], np.einsum("k,tkm->tm", c, ab[:-1])])  # (n, m)
        lag = np.subtract.outer(np.arange(n), np.arange(n))
        self.toeplitz = np.where((lag >= 0)[:, :, None], h[np.clip(lag, 0, None)], 0.0)  # (n, n, m)
        self.powers = powers
        self.ab = ab

    def run(self, s: Array, u: Array) -> tuple[Array, Array]:
        """(outputs, next state) for the ``1 ≤ n ≤ BLOCK`` input rows ``u`` from state ``s``."""
        n = u.shape[0]
        y = self.obs[:n] @ s
        s_next = self.powers[n] @ s
        for j in range(u.shape[1]):
            y += self.toeplitz[:n, :n, j] @ u[:, j]
            s_next += self.ab[n - 1::-1, :, j].T @ u[:, j]
        return y, s_next


def realise(h: TransferFunction, n_inputs: int, rate_hz: float) -> FeatureFilter:
    """Discretise H for a feature given with ``n_inputs − 1`` measured derivatives.

    Input j < last carries the numerator term n_j s^j as n_j · (j-th derivative); the last
    input carries the rest of the numerator, n_j s^(j−last) for j ≥ last (module docstring).
    Bilinear transform of each part, pole for pole and zero for zero.
    """
    num = h.num[::-1]  # ascending powers of s
    order = len(h.den) - 1
    if len(num) - 1 > order:
        raise ValueError("improper transfer function")
    last = n_inputs - 1
    poles = h.poles()
    sos: list[Array] = []
    for j in range(n_inputs):
        part = (num[j : j + 1] if j < last else num[last:])[::-1]  # highest power first
        part = np.trim_zeros(part, "f")
        if part.size == 0:
            sos.append(np.array([[0.0, 0.0, 0.0, 1.0, 0.0, 0.0]]))
            continue
        zeros = np.roots(part) if part.size > 1 else np.array([])
        gain = float(part[0] / h.den[0])
        zd, pd, kd = bilinear_zpk(zeros, poles, gain, fs=rate_hz)
        sos.append(zpk2sos(zd, pd, kd) if order else np.array([[kd, 0, 0, 1.0, 0, 0]]))
    identity = len(h.num) == len(h.den) and bool(np.allclose(h.num, h.den, rtol=1e-12, atol=0.0))
    return FeatureFilter(sos, identity=identity)


# --------------------------------------------------------------------------------------------
# A whole airframe → base transform


@dataclass
class TidTransform:
    """Maps one airframe's physical features into the base's domain, feature by feature."""

    airframe: Profile
    base: Profile
    rate_hz: float = 1000.0
    variants: Mapping[str, Variant] = field(default_factory=dict)
    pade_order: int = 2
    measured_derivatives: Mapping[str, bool] = field(default_factory=dict)
    #: how a norm (‖a‖) is mapped: ``vertical`` (its signed vertical component through H, the
    #: norm taken again) or ``deviation`` (the norm's deviation from its hover mean through H);
    #: see :class:`FeatureSpec` and docs/tid.md
    norm_realisation: NormRealisation = "vertical"

    def __post_init__(self) -> None:
        if self.norm_realisation not in get_args(NormRealisation):
            raise ValueError(f"norm_realisation={self.norm_realisation!r}: expected one of "
                             f"{get_args(NormRealisation)}")
        measured = dict(DEFAULT_MEASURED_DERIVATIVES)
        for k, m in self.measured_derivatives.items():
            if k not in FEATURES:
                raise ValueError(f"unknown feature {k!r}; expected one of {sorted(FEATURES)}")
            measured[k] = bool(m)
        self.measured_derivatives = measured
        chosen = dict(DEFAULT_VARIANTS)
        for k, v in self.variants.items():
            if k not in FEATURES:
                raise ValueError(f"unknown feature {k!r}; expected one of {sorted(FEATURES)}")
            if v not in VARIANTS:
                raise ValueError(f"unknown TID variant {v!r} for {k}; expected one of {VARIANTS}")
            chosen[k] = v
        self.variants = chosen
        if not (math.isfinite(self.rate_hz) and self.rate_hz > 0.0):
            raise ValueError(f"TID rate must be a positive number of Hz, got {self.rate_hz}")
        self._restart: dict[str, bool] = {}
        self.ratios: dict[str, TransferFunction] = {}
        self.filters: dict[str, FeatureFilter] = {}
        for name in FEATURES:
            h = self.ratio(name)
            if self.is_vertical(name):
                h = vibration_split(h)
            self.ratios[name] = h
            n = 1 if self.is_vertical(name) else len(self.inputs(name))
            self.filters[name] = realise(h, n, self.rate_hz)

    def ratio(self, feature: str) -> TransferFunction:
        """The continuous transfer function applied to ``feature``, stability checked."""
        spec = FEATURES[feature]
        variant = self.variants[feature]
        air: Loop = getattr(self.airframe.loops, spec.loop)
        base: Loop = getattr(self.base.loops, spec.loop)
        h = loop_ratio(air, base, variant, pade_order=self.pade_order)
        if spec.controller and variant != "none":
            c = controller_ratio(air, base)
            h = TransferFunction(np.asarray(np.polymul(h.num, c.num), dtype=np.float64),
                                 np.asarray(np.polymul(h.den, c.den), dtype=np.float64))
        worst = float(np.max(h.poles().real)) if len(h.den) > 1 else -np.inf
        if worst >= 0.0:
            raise ProfileError(
                self.base.path, f"loops.{spec.loop}",
                f"the {variant} TID transform of {feature} from {self.airframe.name} would be "
                f"unstable (pole with real part {worst:+.3g} 1/s); expected a base loop that is "
                f"stable in the {variant} model",
            )
        return h

    def inputs(self, feature: str) -> tuple[str, ...]:
        """The physical signals the feature's transform takes: itself, then measured
        derivatives, or (a norm in the vertical realisation) its signed vertical component."""
        spec = FEATURES[feature]
        if self.is_vertical(feature):
            return (spec.inputs[0], spec.vertical)
        return spec.inputs if self.measured_derivatives[feature] else spec.inputs[:1]

    def is_vertical(self, feature: str) -> bool:
        """Whether ``feature`` is a norm mapped through its vertical component."""
        return bool(FEATURES[feature].vertical) and self.norm_realisation == "vertical"

    def uses_hover_baseline(self, feature: str) -> bool:
        """Whether the pipeline transforms ``feature`` about its latched hover mean (in the
        vertical realisation, its vertical component about that component's mean)."""
        return FEATURES[feature].hover_baseline

    @property
    def is_identity(self) -> bool:
        return all(f.identity for f in self.filters.values())

    def reset(self, initial: Mapping[str, Sequence[float]] | None = None) -> None:
        """Restart every filter, at rest or at the steady state of ``initial`` inputs."""
        for name in self.filters:
            self.restart(name, None if initial is None else initial.get(name))

    def restart(self, feature: str, x0: Sequence[float] | None = None) -> None:
        """Restart one feature's filter at rest, or at the steady state of the feature held at
        ``x0[0]`` (its derivatives at zero, whatever ``x0`` says of them)."""
        f = self.filters[feature]
        self._restart[feature] = False
        if x0 is None:
            f.reset()
            return
        if self.is_vertical(feature):  # the filter takes the vertical component, x0[1]
            f.reset([float(x0[1]) if len(x0) > 1 else 0.0])
            return
        f.reset([x0[0] - FEATURES[feature].offset, *([0.0] * (f.n_inputs - 1))])

    def step(self, feature: str, x: Sequence[float], vertical_mean: float = 0.0) -> float:
        """Transform one sample of one feature; ``x`` is the feature then its derivatives (a
        norm in the vertical realisation: the norm, then its vertical component's deviation
        from ``vertical_mean``, its hover mean, which passes unscaled: a sensor's bias is no
        force).

        A non-finite input returns NaN and restarts the filter, which then starts again at the
        steady state of the next finite sample: one bad sample never poisons what follows.
        """
        spec = FEATURES[feature]
        f = self.filters[feature]
        if not all(math.isfinite(v) for v in x):
            self._restart[feature] = True
            return math.nan
        if self._restart.get(feature, False):
            self.restart(feature, x)
        if f.identity:
            return float(x[0])
        if self.is_vertical(feature):
            v = x[1] + vertical_mean
            mapped = f.step([x[1]]) + vertical_mean
            return math.sqrt(max(x[0] * x[0] - v * v, 0.0) + mapped * mapped)
        if spec.offset:
            x = [x[0] - spec.offset, *x[1:]]
        return f.step(x) + spec.offset

    def run(self, feature: str, x: Array, vertical_mean: float = 0.0) -> Array:
        """Array form of :meth:`step`: ``x`` has shape (n, inputs)."""
        spec = FEATURES[feature]
        f = self.filters[feature]
        x = np.asarray(x, dtype=np.float64)
        if f.identity:
            return np.array(x[:, 0], dtype=np.float64)
        if self.is_vertical(feature):
            v = x[:, 1] + vertical_mean
            mapped = f.run(x[:, 1:2]) + vertical_mean
            return np.asarray(np.sqrt(np.maximum(x[:, 0] ** 2 - v * v, 0.0) + mapped * mapped),
                              dtype=np.float64)
        if spec.offset:
            x = x.copy()
            x[:, 0] -= spec.offset
        return f.run(x) + spec.offset


VIBRATION_HZ = 20.0
"""Above this a norm's vertical component is left as measured (vertical realisation): a pull,
a knock and a twist live below it, an airframe's vibration (motors, propellers) above, and
vibration is no response to a force, so no loop ratio should scale it."""


def vibration_split(h: TransferFunction, hz: float = VIBRATION_HZ) -> TransferFunction:
    """G = H L + (1 − L), L = ω / (s + ω): H below ``hz``, the identity above; G(0) = H(0),
    G(∞) = 1, and H = 1 gives G = 1 exactly."""
    w = 2.0 * np.pi * hz
    num = np.polyadd(np.polymul(h.num, [w]), np.polymul(h.den, [1.0, 0.0]))
    den = np.polymul(h.den, [1.0, w])
    scale = den[0]
    return TransferFunction(num=np.asarray(num / scale, dtype=np.float64),
                            den=np.asarray(den / scale, dtype=np.float64))


def _poly_str(p: Poly, var: str) -> str:
    n = len(p) - 1
    terms = []
    for i, c in enumerate(p):
        k = n - i
        if c == 0.0:
            continue
        t = f"{c:.6g}" + (f"·{var}" if k == 1 else f"·{var}^{k}" if k > 1 else "")
        terms.append(t)
    return " + ".join(terms).replace("+ -", "− ") or "0"
