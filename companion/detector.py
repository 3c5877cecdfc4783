"""The streaming detector: TID features → detector steps → LSTM → decision.

Per model (its card says how):

1. **Steps.** The model's features, in the card's order, are taken from each
   :class:`~companion.pipeline.FeatureBatch` and averaged in blocks of ``decimation`` TID samples
   (1 kHz TID → 100 Hz steps for the shipped models: the interactions live below 5 Hz, and a
   block mean is the anti-alias filter). :class:`Steps` does this, and training uses the same
   class, so the network sees the same numbers in training and in service.
2. **Reset.** A telemetry gap (a new segment) or a sample with a missing feature (before hover
   is latched, a stream missing) ends the run: the LSTM state and the block are reset, and the
   detector starts again at the next complete sample. The service also calls :meth:`reset` when
   hover is declared (paper §4).
3. **Network and decision.** Normalised steps go through :class:`~companion.lstm.StreamingLstm`
   in chunks; :class:`~companion.decision.Decision` turns P into detections.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from companion.decision import Decision
from companion.lstm import Runtime, StreamingLstm
from companion.model import Model
from companion.observer import FORCE_FEATURE, ForceObserver, SustainedForce
from companion.pipeline import FeatureBatch

Array = NDArray[np.float64]

__all__ = ["SAME_PULL_S", "Detection", "Detector", "Segment", "Steps", "merge_calls"]


@dataclass(frozen=True, slots=True)
class Segment:
    """Consecutive detector steps; ``start`` true when the state must be reset before them."""

    time_us: Array  # the time of the last TID sample of each block
    x: Array  # (n, features): block means
    start: bool


@dataclass
class Steps:
    """Block means of ``decimation`` consecutive complete TID samples, in segments."""

    features: tuple[str, ...]
    decimation: int
    _acc: Array = field(init=False)
    _count: int = field(default=0, init=False)
    _fresh: bool = field(default=True, init=False)

    def __post_init__(self) -> None:
        if self.decimation < 1:
            raise ValueError(f"decimation={self.decimation}: expected at least 1")
        self._acc = np.zeros(len(self.features))

    def reset(self) -> None:
        self._acc[:] = 0.0
        self._count = 0
        self._fresh = True

    @property
    def needed(self) -> int:
        """TID samples still needed to complete the block in progress (the next step)."""
        return self.decimation - self._count

    def push(self, batch: FeatureBatch) -> list[Segment]:
        return self.push_arrays(batch.time_us, np.column_stack([batch.tid[f] for f in self.features])
                                if len(batch) else np.zeros((0, len(self.features))), batch.segment_start)

    def push_arrays(self, time_us: Array, x: Array, segment_start: bool = False) -> list[Segment]:
        """``x`` (n, features) at the TID rate; returns the completed steps, in segments."""
        if segment_start:
            self.reset()
        out: list[Segment] = []
        n = x.shape[0]
        if n == 0:
            return out
        if np.isfinite(x).all():  # one complete run, the usual case: no run boundaries to find
            seg = self._blocks(time_us, x)
            return out if seg is None else [seg]
        finite = np.all(np.isfinite(x), axis=1)
        edges = np.flatnonzero(np.diff(np.concatenate([[0], finite.astype(np.int8), [0]])))
        for a, b in zip(edges[::2], edges[1::2], strict=True):
            if a > 0:
                self.reset()  # incomplete samples before this run ended the previous one
            seg = self._blocks(time_us[a:b], x[a:b])
            if seg is not None:
                out.append(seg)
        if not finite[-1]:
            self.reset()
        if len(edges) == 0:
            self.reset()
        return out

    def _blocks(self, t: Array, x: Array) -> Segment | None:
        """The blocks ``x`` completes (the one in progress first) as one segment; the rest
        carried. Every block's sum in one ``np.add.reduceat`` (summed in order, as a block
        mean adds its samples)."""
        k, c, n = self.decimation, self._count, x.shape[0]
        m = (c + n) // k  # blocks completed
        if m == 0:
            self._acc += x.sum(axis=0)
            self._count = c + n
            return None
        head = k - c  # samples that complete the block in progress
        starts = np.arange(head % k, n, k)  # where each block (and the tail) starts in x
        if c:
            starts = np.concatenate(([0], starts))
        sums = np.add.reduceat(x, starts, axis=0)
        if c:
            sums[0] += self._acc
        self._count = (c + n) % k
        self._acc = sums[m] if self._count else np.zeros(x.shape[1])
        start, self._fresh = self._fresh, False
        return Segment(t[head - 1:head - 1 + m * k:k], sums[:m] / k, start)


@dataclass(frozen=True, slots=True)
class Detection:
    """The decision fired at ``time_us`` (autopilot time of the last TID sample used)."""

    time_us: float
    p: float
    #: what called it: "network" (P held over the threshold) or "force" (the observed force's rule)
    by: str = "network"


#: one pull, one call: with the force rule, a detection within this long after the last is the
#: same pull
SAME_PULL_S = 2.0


def merge_calls(found: list[Detection], last: tuple[str, float] | None = None
                ) -> tuple[list[Detection], tuple[str, float] | None]:
    """The network's and the force rule's detections in time order, one call per pull: a call
    within :data:`SAME_PULL_S` after the last one kept is dropped (the other half, or the force
    rule again as the force wavers on one pull). ``last`` carries (by, time) of the last call
    kept from one batch to the next."""
    out = []
    for d in sorted(found, key=lambda d: d.time_us):
        if last is not None and d.time_us - last[1] <= SAME_PULL_S * 1e6:
            continue  # this pull is already called
        last = (d.by, d.time_us)
        out.append(d)
    return out, last


class Detector:
    """One model, streaming: :meth:`push` each FeatureBatch, get the detections it completes.

    ``threshold`` and ``persistence_s`` override the card's decision rule; ``network``: what
    runs the network (:class:`~companion.lstm.StreamingLstm`'s ``runtime``).
    """

    def __init__(self, model: Model, *, threshold: float | None = None,
                 persistence_s: float | None = None, network: Runtime = "auto") -> None:
        c = model.card
        self.model = model
        self.steps = Steps(c.tid_inputs, c.decimation)
        self.lstm = StreamingLstm(model.weights, runtime=network)
        self._mean = np.asarray(c.mean)
        self._inv_std = 1.0 / np.asarray(c.std)
        pers = c.persistence_s if persistence_s is None else persistence_s
        self.decision = Decision(c.threshold if threshold is None else threshold,
                                 max(1, round(pers * c.rate_hz)))
        self.last_p = float("nan")
        self.last_time_us = float("nan")
        rule = c.force_rule
        self.force: tuple[ForceObserver, SustainedForce] | None = None
        self._e_z = c.tid_inputs.index("e_z") if "e_z" in c.tid_inputs else -1
        if rule is not None:
            self.force = (ForceObserver(rule.loop, rule.mass_kg, c.rate_hz),
                          SustainedForce(rule.force_n, rule.hold_s, rule.noise_k))
        #: the observer that makes the network's force_z input
        self._force_in: ForceObserver | None = None
        if c.observer is not None:
            self._force_in = ForceObserver(c.observer.loop, c.observer.mass_kg, c.rate_hz)
        #: each network input's column in the steps (the force input's: -1, observed from e_z)
        self._cols = [c.tid_inputs.index(f) if f != FORCE_FEATURE else -1 for f in c.features]
        self._last_by: tuple[str, float] | None = None
        #: set to a list to record (step times, P) of every segment (plots, analysis)
        self.trace: list[tuple[Array, Array]] | None = None

    def reset(self) -> None:
        """Forget everything: LSTM state, the block in progress, a decision run in progress."""
        self.steps.reset()
        self.lstm.reset()
        self.decision.reset()
        self.last_p = float("nan")
        self._last_by = None
        if self.force is not None:
            self.force[0].reset()
            self.force[1].reset()
        if self._force_in is not None:
            self._force_in.reset()

    def push(self, batch: FeatureBatch) -> list[Detection]:
        out: list[Detection] = []
        for seg in self.steps.push(batch):
            out.extend(self._run(seg))
        return out

    def inputs(self, seg: Segment) -> Array:
        """The network's inputs for one segment's steps (columns of the card's
        :attr:`~companion.model.ModelCard.tid_inputs`), in the card's feature order, not yet
        normalised: ``force_z`` observed from the e_z steps, carrying the observer's state."""
        if self._force_in is None:
            return seg.x if self._cols == list(range(seg.x.shape[1])) else seg.x[:, self._cols]
        observer = self._force_in
        if seg.start:
            observer.reset()
        x = np.empty((seg.x.shape[0], len(self._cols)))
        for j, col in enumerate(self._cols):
            x[:, j] = seg.x[:, col] if col >= 0 else observer.run(seg.x[:, self._e_z])
        return x

    def probabilities(self, seg: Segment) -> Array:
        """P for one segment's steps (resetting the state first when the segment starts)."""
        if seg.start:
            self.lstm.reset()
            self.decision.reset()
            if self.force is not None:
                self.force[0].reset()
                self.force[1].reset()
        p: Array = self.lstm.run((self.inputs(seg) - self._mean) * self._inv_std).astype(np.float64)
        return p

    def _run(self, seg: Segment) -> list[Detection]:
        p = self.probabilities(seg)
        if self.trace is not None:
            self.trace.append((seg.time_us, p))
        self.last_p = float(p[-1])
        self.last_time_us = float(seg.time_us[-1])
        found = [Detection(float(seg.time_us[i]), float(p[i])) for i in self.decision.run(p)]
        if self.force is None:
            return found
        observer, rule = self.force
        at = rule.run(seg.time_us, observer.run(seg.x[:, self._e_z]))
        idx = np.searchsorted(seg.time_us, at)
        found += [Detection(float(t), float(p[min(i, len(p) - 1)]), "force")
                  for t, i in zip(at, idx, strict=True)]
        out, self._last_by = merge_calls(found, self._last_by)
        return out
