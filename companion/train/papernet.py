"""The paper authors' own SDP (single down pull) network, ported from their MATLAB: a peer to
put beside our detectors in evaluation tables, never shipped.

What runs is what flew on the QDrone (``shared/paper/network/README.md``, ``model_classify.m``,
``lstm_layer.m``, ``R_B2I.m``, ``minmaxscaler.m``):

- two features a 1 kHz sample: ``e_z`` and the horizontal norm ``sqrt(I_x² + I_y²)`` of
  ``I = Rx(roll)·Ry(pitch)·Rz(yaw)·acc``, where ``acc`` is the QDrone's accelerometer, the
  *negated* specific force in FRD (+9.8 on z at rest). That product is not a proper
  body-to-inertial rotation (it would be Rz·Ry·Rx); we keep it, since the weights were
  trained on it. Each feature is min–max scaled to [−1, 1] with ``Scaling.mat``, unclipped;
- a 5-sample buffer of the scaled features. ``"deployed"``: its counter restarts at 2, so the
  first sample ever seen stays in slot 1 and every step averages it with the last four (a
  step every 4 samples, 250 Hz). ``"intended"``: non-overlapping 5-sample means (200 Hz);
- LSTM 200 → LSTM 100 → dense 50 (ReLU) → dense 1 (sigmoid), in float32;
- P > 0.5, held over the 1 kHz samples until the next step, through :class:`PaperFilter`.

The state (h = 0, c uniform in [0, 0.01) from the seed; the README says only "small random")
is set once and kept until :meth:`PaperDetector.reset`. On board it ran from take-off; started
cold at a hover (as evaluation starts it) it is erratic for 1-2 s (its README): ``warm_s``
(:data:`WARM_S` in evaluation) leaves out its firings in that first stretch. A sample with a
NaN or infinite input (no telemetry yet) is skipped: it neither fills the buffer nor counts in
the filter. Feature arithmetic is float64, the network float32.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Final, Literal

import numpy as np
import scipy.io
from numpy.typing import ArrayLike, NDArray

from companion.errors import ModelError

__all__ = [
    "PAPER_NETWORK_DIR",
    "WARM_S",
    "PaperDetector",
    "PaperFilter",
    "PaperLstm",
    "PaperWeights",
    "Variant",
    "detect",
    "paper_features",
]

F32 = NDArray[np.float32]
F64 = NDArray[np.float64]
Variant = Literal["deployed", "intended"]

PAPER_NETWORK_DIR: Final[Path] = Path(
    os.environ.get(
        "COMPANION_PAPER_NETWORK",
        Path(__file__).resolve().parents[2].parent / "shared" / "paper" / "network",
    )
)

MODEL_FILE: Final = "drone_handover_model.mat"
SCALING_FILE: Final = "Scaling.mat"
GATES: Final = ("i", "f", "c", "o")  # Keras order, as stored
SIZES: Final = (2, 200, 100, 50, 1)  # inputs → LSTM → LSTM → dense ReLU → dense sigmoid

THRESHOLD: Final = 0.5
FIRE_AFTER: Final = 50  # fires once more than this many positive samples have accumulated
WARM_S: Final = 2.0
"""The warm-up evaluation gives the network started cold at the hover: its firings in these
first seconds are not detections."""
RELEASE_AFTER: Final = 50  # ... and releases (and forgets them) after this many zeros in a row


@dataclass(frozen=True, slots=True)
class PaperLstm:
    """One LSTM layer, the gates concatenated in Keras order i, f, c, o."""

    W: F32  # (in, 4n)
    U: F32  # (n, 4n)
    b: F32  # (4n,)


@dataclass(frozen=True, slots=True)
class PaperWeights:
    """The authors' weights (float32) and the min/max of the two inputs (``Scaling.mat``)."""

    lstm1: PaperLstm
    lstm2: PaperLstm
    dense1_W: F32  # (100, 50), ReLU
    dense1_b: F32  # (50,)
    dense2_W: F32  # (50, 1), sigmoid
    dense2_b: F32  # (1,)
    e_z_range: tuple[float, float]  # metres
    norm_range: tuple[float, float]  # m/s²

    @classmethod
    def load(cls, folder: str | Path = PAPER_NETWORK_DIR) -> PaperWeights:
        """Read ``drone_handover_model.mat`` and ``Scaling.mat`` from ``folder``.

        Raises :class:`ModelError` naming the file and what is wrong: missing, not a MAT file,
        a variable or field missing, a shape other than 2→200→100→50→1, a non-finite value.
        """
        folder = Path(folder)
        if not folder.is_dir():
            raise ModelError(folder, "no such folder (the paper's network)")
        model_path = folder / MODEL_FILE
        model = _loadmat(model_path)
        n_in, n1, n2, n3, n4 = SIZES
        lstm1 = _lstm(model_path, model, "Layer_01", n_in, n1)
        lstm2 = _lstm(model_path, model, "Layer_03", n1, n2)
        d1 = _struct(model_path, model, "Layer_05")
        d2 = _struct(model_path, model, "Layer_06")
        scaling_path = folder / SCALING_FILE
        scaling = _loadmat(scaling_path)
        return cls(
            lstm1=lstm1,
            lstm2=lstm2,
            dense1_W=_field(model_path, d1, "Layer_05", "W", (n2, n3)),
            dense1_b=_field(model_path, d1, "Layer_05", "b", (1, n3)).ravel(),
            dense2_W=_field(model_path, d2, "Layer_06", "W", (n3, n4)),
            dense2_b=_field(model_path, d2, "Layer_06", "b", (1, n4)).ravel(),
            e_z_range=_range(scaling_path, scaling, "data_Z_params"),
            norm_range=_range(scaling_path, scaling, "data_L2_norm_inertial_params"),
        )


def _loadmat(path: Path) -> dict[str, object]:
    if not path.is_file():
        raise ModelError(path, "missing")
    try:
        return dict(scipy.io.loadmat(path))
    except Exception as exc:  # scipy raises a dozen types on a corrupt file
        raise ModelError(path, f"not a readable MAT file ({type(exc).__name__}: {exc})") from exc


def _struct(path: Path, mat: dict[str, object], name: str) -> np.void:
    value = mat.get(name)
    if not isinstance(value, np.ndarray) or value.dtype.names is None or value.shape != (1, 1):
        raise ModelError(path, f"no 1×1 struct {name}")
    return value[0, 0]  # type: ignore[no-any-return]


def _field(path: Path, struct: np.void, name: str, key: str, shape: tuple[int, int]) -> F32:
    names = struct.dtype.names or ()
    if key not in names:
        raise ModelError(path, f"{name} has no field {key}")
    value = struct[key]
    if not isinstance(value, np.ndarray) or value.dtype.kind != "f" or value.shape != shape:
        got = value.shape if isinstance(value, np.ndarray) else type(value).__name__
        raise ModelError(path, f"{name}.{key} is {got}, expected a {shape[0]}×{shape[1]} float array")
    if not np.isfinite(value).all():
        raise ModelError(path, f"{name}.{key} holds a non-finite value")
    return np.ascontiguousarray(value, dtype=np.float32)


def _lstm(path: Path, mat: dict[str, object], name: str, n_in: int, n: int) -> PaperLstm:
    s = _struct(path, mat, name)
    W = np.concatenate([_field(path, s, name, f"W_{g}", (n_in, n)) for g in GATES], axis=1)
    U = np.concatenate([_field(path, s, name, f"U_{g}", (n, n)) for g in GATES], axis=1)
    b = np.concatenate([_field(path, s, name, f"b_{g}", (1, n)).ravel() for g in GATES])
    return PaperLstm(W=W, U=U, b=b)


def _range(path: Path, mat: dict[str, object], name: str) -> tuple[float, float]:
    value = mat.get(name)
    if not isinstance(value, np.ndarray) or value.dtype.kind != "f" or value.size != 2:
        raise ModelError(path, f"no [min, max] pair {name}")
    lo, hi = (float(v) for v in value.ravel())
    if not (np.isfinite(lo) and np.isfinite(hi) and lo < hi):
        raise ModelError(path, f"{name} is [{lo}, {hi}], expected finite min < max")
    return lo, hi


def paper_features(
    e_z: ArrayLike, xacc: ArrayLike, yacc: ArrayLike, zacc: ArrayLike,
    roll: ArrayLike, pitch: ArrayLike, yaw: ArrayLike,
) -> tuple[F64, F64]:
    """The two unscaled inputs (``e_z``, ``sqrt(I_x² + I_y²)``) from our conventions.

    ``xacc..zacc`` are HIGHRES_IMU's specific force in FRD; the paper's ``acc`` is its
    negation. ``I = Rx(roll)·Ry(pitch)·Rz(yaw)·acc`` exactly as ``R_B2I.m``.
    """
    ax, ay, az = (-np.asarray(a, dtype=np.float64) for a in (xacc, yacc, zacc))
    r, p, y = (np.asarray(a, dtype=np.float64) for a in (roll, pitch, yaw))
    cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    ux, uy = cy * ax - sy * ay, sy * ax + cy * ay  # Rz(yaw)
    vx, vz = cp * ux + sp * az, -sp * ux + cp * az  # Ry(pitch)
    wy = cr * uy - sr * vz  # Rx(roll); I_x = vx
    return np.asarray(e_z, dtype=np.float64), np.sqrt(vx**2 + wy**2)


class PaperFilter:
    """The on-board 1 kHz decision filter over the held P > 0.5 flag.

    Positive samples accumulate; a run of 50 zeros forgets them (and releases a firing). It
    fires once the count passes 50, and stays fired (silent) until that run of 50 zeros.
    """

    def __init__(self) -> None:
        self.positives = 0
        self.zeros = 0
        self.active = False

    def update(self, positive: bool) -> bool:
        """Take one 1 kHz sample; True on the sample at which it fires."""
        if positive:
            self.zeros = 0
            self.positives += 1
        else:
            self.zeros += 1
            if self.zeros >= RELEASE_AFTER:
                self.positives = 0
                self.active = False
        if not self.active and self.positives > FIRE_AFTER:
            self.active = True
            return True
        return False


class _Layer:
    """One LSTM layer's preallocated step: ``xh = [x, h]``, one product, in-place gates.

    Gates are reordered to i, f, o, c and the σ rows halved, so one ``tanh`` over z gives every
    gate (σ(z) = (1 + tanh(z/2)) / 2; halving is exact).
    """

    def __init__(self, w: PaperLstm) -> None:
        n_in, n4 = w.W.shape
        n = n4 // 4
        order = np.r_[0 : 2 * n, 3 * n : 4 * n, 2 * n : 3 * n]  # i, f, o, c
        half = np.r_[np.full(3 * n, 0.5), np.ones(n)].astype(np.float32)
        self.WU: F32 = np.ascontiguousarray(np.vstack([w.W, w.U])[:, order] * half)
        self.b: F32 = np.ascontiguousarray(w.b[order] * half)
        self.n_in, self.n = n_in, n
        self.xh: F32 = np.zeros(n_in + n, np.float32)
        self.z: F32 = np.zeros(4 * n, np.float32)
        self.c: F32 = np.zeros(n, np.float32)
        self.tc: F32 = np.zeros(n, np.float32)
        self.x, self.h = self.xh[:n_in], self.xh[n_in:]
        self.sig, self.i, self.f = self.z[: 3 * n], self.z[:n], self.z[n : 2 * n]
        self.o, self.g = self.z[2 * n : 3 * n], self.z[3 * n :]

    def step(self) -> None:
        """Advance one step from ``self.x``; the new h is in ``self.h`` (lstm_layer.m)."""
        z, c = self.z, self.c
        np.dot(self.xh, self.WU, out=z)
        z += self.b
        np.tanh(z, out=z)
        self.sig *= 0.5
        self.sig += 0.5
        c *= self.f
        self.g *= self.i
        c += self.g
        np.tanh(c, out=self.tc)
        np.multiply(self.o, self.tc, out=self.h)


class PaperDetector:
    """The paper's SDP network as a streaming detector over 1 kHz samples (see module doc)."""

    def __init__(self, weights: PaperWeights, variant: Variant = "deployed", seed: int = 0,
                 warm_s: float = 0.0) -> None:
        if variant not in ("deployed", "intended"):
            raise ValueError(f"variant {variant!r}: expected 'deployed' or 'intended'")
        if not (math.isfinite(warm_s) and warm_s >= 0.0):
            raise ValueError(f"warm_s={warm_s!r}: expected a duration of zero or more seconds")
        self.weights, self.variant, self.seed = weights, variant, seed
        #: firings in the first ``warm_s`` after the first usable sample since a reset are not
        #: reported (:data:`WARM_S`: from a cold state the network is erratic at first)
        self.warm_s = warm_s
        self._l1, self._l2 = _Layer(weights.lstm1), _Layer(weights.lstm2)
        self._d1: F32 = np.zeros(weights.dense1_W.shape[1], np.float32)
        self._d2: F32 = np.zeros(1, np.float32)
        self._restart = 1 if variant == "deployed" else 0  # MATLAB's counter restarts at 2
        self.filter = PaperFilter()
        self.reset()

    def reset(self) -> None:
        """Back to the start state: h = 0, c from the seed, empty buffer, idle filter."""
        rng = np.random.default_rng(self.seed)
        for layer in (self._l1, self._l2):
            layer.xh[:] = 0.0
            layer.c[:] = rng.uniform(0.0, 0.01, layer.n).astype(np.float32)
        self._slots = [[0.0] * 5, [0.0] * 5]  # scaled e_z, scaled norm
        self._count = 0
        self._p = 0.0  # the held P of the last step (none yet: not positive)
        self.filter = PaperFilter()
        self._t0: float | None = None  # the first usable sample's time since the reset

    def step(self, e_z_scaled: float, norm_scaled: float) -> float:
        """One network step on one (scaled) input pair; returns P (model_classify.m)."""
        l1, l2, w = self._l1, self._l2, self.weights
        l1.x[0], l1.x[1] = e_z_scaled, norm_scaled
        l1.step()
        l2.x[:] = l1.h
        l2.step()
        d1, d2 = self._d1, self._d2
        np.dot(l2.h, w.dense1_W, out=d1)
        d1 += w.dense1_b
        np.maximum(d1, 0.0, out=d1)
        np.dot(d1, w.dense2_W, out=d2)
        d2 += w.dense2_b
        np.tanh(d2 * 0.5, out=d2)  # σ(x) = (1 + tanh(x/2)) / 2, no overflow
        return float(d2[0] * 0.5 + 0.5)

    def push(
        self, time_us: ArrayLike, e_z: ArrayLike, xacc: ArrayLike, yacc: ArrayLike, zacc: ArrayLike,
        roll: ArrayLike, pitch: ArrayLike, yaw: ArrayLike,
    ) -> tuple[list[int], F32]:
        """Feed 1 kHz samples (1-D, one length); returns the ``time_us`` of each firing and
        the P of each network step taken. Any chunking of a recording gives the same result."""
        t = np.asarray(time_us)
        cols = [np.asarray(a) for a in (e_z, xacc, yacc, zacc, roll, pitch, yaw)]
        if t.ndim != 1 or any(a.shape != t.shape for a in cols):
            raise ValueError(f"inputs must be 1-D arrays of one length; got {[a.shape for a in (t, *cols)]}")
        ez, norm = paper_features(*cols)
        (ez_lo, ez_hi), (n_lo, n_hi) = self.weights.e_z_range, self.weights.norm_range
        ez = (ez - ez_lo) / (ez_hi - ez_lo) * 2.0 - 1.0  # minmaxscaler(x, params, -1, 1)
        norm = (norm - n_lo) / (n_hi - n_lo) * 2.0 - 1.0
        keep = np.isfinite(ez) & np.isfinite(norm)
        if self._t0 is None and keep.any():
            self._t0 = float(t[keep][0])
        quiet_until = -math.inf if self._t0 is None else self._t0 + self.warm_s * 1e6
        fired: list[int] = []
        probs: list[float] = []
        s0, s1 = self._slots
        count, p, update = self._count, self._p, self.filter.update
        for ti, a, b in zip(t[keep].tolist(), ez[keep].tolist(), norm[keep].tolist(), strict=True):
            s0[count], s1[count] = a, b
            count += 1
            if count == 5:
                p = self.step((s0[0] + s0[1] + s0[2] + s0[3] + s0[4]) / 5.0,
                              (s1[0] + s1[1] + s1[2] + s1[3] + s1[4]) / 5.0)
                probs.append(p)
                count = self._restart
            if update(p > THRESHOLD) and ti >= quiet_until:
                fired.append(int(ti))
        self._count, self._p = count, p
        return fired, np.asarray(probs, dtype=np.float32)


def detect(
    weights: PaperWeights, time_us: ArrayLike, e_z: ArrayLike, xacc: ArrayLike, yacc: ArrayLike,
    zacc: ArrayLike, roll: ArrayLike, pitch: ArrayLike, yaw: ArrayLike,
    variant: Variant = "deployed", seed: int = 0,
) -> tuple[list[int], F32]:
    """Run a fresh :class:`PaperDetector` over a whole recording: (firing times, P per step)."""
    return PaperDetector(weights, variant, seed).push(time_us, e_z, xacc, yacc, zacc, roll, pitch, yaw)
