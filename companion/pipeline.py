"""Telemetry → aligned TID samples → physical features → TID features, for a batch at a time.

This is the front half of the detection path of DESIGN.md: the aligner brings the streams onto
the TID clock (:mod:`companion.resample`), the hover latch provides the references,
:mod:`companion.features` computes the physical features, :mod:`companion.tid` maps them into
the base's domain. Pure: no clock, no I/O, no asyncio. The same object serves a live link and
the replay of a ``.tlog``.
"""

from __future__ import annotations

from collections.abc import Collection, Iterable, Iterator, Mapping
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from companion import features
from companion.features import HoverLatch
from companion.messages import Heartbeat, Received
from companion.profile import Profile
from companion.resample import AlignedBatch, Aligner, AlignerConfig
from companion.tid import FEATURES, TidTransform, Variant

Array = NDArray[np.float64]

MAV_AUTOPILOT_INVALID = 8


@dataclass(frozen=True, slots=True)
class FeatureBatch:
    """Consecutive TID samples: physical features and their TID-domain versions."""

    time_us: Array
    physical: dict[str, Array]
    tid: dict[str, Array]
    segment_start: bool

    def __len__(self) -> int:
        return int(self.time_us.shape[0])


@dataclass
class Binding:
    """The autopilot whose messages are used; every other sender is ignored (and counted)."""

    system_id: int | None = None
    component_id: int | None = None
    ignored: int = 0

    def accepts(self, rx: Received) -> bool:
        if self.system_id is None:
            m = rx.message
            if isinstance(m, Heartbeat) and m.autopilot != MAV_AUTOPILOT_INVALID:
                self.system_id, self.component_id = rx.system_id, rx.component_id
            elif not isinstance(m, Heartbeat):
                # a log that starts without a heartbeat: bind to the first telemetry sender
                self.system_id, self.component_id = rx.system_id, rx.component_id
            else:
                return False
        if (rx.system_id, rx.component_id) == (self.system_id, self.component_id):
            return True
        self.ignored += 1
        return False


@dataclass
class FeaturePipeline:
    airframe: Profile
    base: Profile
    rate_hz: float = 1000.0
    variants: Mapping[str, Variant] = field(default_factory=dict)
    binding: Binding = field(default_factory=Binding)
    #: the TID features to compute (None: every one of :data:`~companion.tid.FEATURES`); the
    #: physical features are then only those they are made from
    tid_features: Collection[str] | None = None

    def __post_init__(self) -> None:
        self.aligner = Aligner(AlignerConfig(rate_hz=self.rate_hz))
        self.transform = TidTransform(self.airframe, self.base, self.rate_hz, self.variants)
        if self.tid_features is not None:
            unknown = sorted(set(self.tid_features) - set(FEATURES))
            if unknown:
                raise ValueError(f"unknown TID features {unknown}; expected names from {sorted(FEATURES)}")
        self._tid_names = tuple(n for n in FEATURES if self.tid_features is None or n in self.tid_features)
        self._physical = None if self.tid_features is None else frozenset(
            k for n in self._tid_names for k in self.transform.inputs(n))
        self.hover = HoverLatch(self.airframe.safety, self.airframe.motors, self.rate_hz)
        self._armed: dict[str, bool] = dict.fromkeys(FEATURES, False)
        self._reboots_seen = 0
        self.commanded_moves = 0  # hover references dropped because the autopilot's target moved

    @property
    def tid_names(self) -> tuple[str, ...]:
        """The TID features computed, in :data:`~companion.tid.FEATURES`' order."""
        return self._tid_names

    def push(self, rx: Received) -> tuple[str, float] | None:
        """One message; (stream, autopilot µs) of the sample the aligner kept, if it kept one."""
        if self.binding.accepts(rx):
            return self.aligner.push(rx.message)
        return None

    def pull(self) -> list[FeatureBatch]:
        out = []
        for batch in self.aligner.pull():
            if batch.segment_start:
                self._armed = dict.fromkeys(FEATURES, False)
                if not self.hover.hovering:
                    self.hover.restart_window()
                if self.aligner.stats.reboots != self._reboots_seen:
                    # a rebooted autopilot: its position and references start again; a gap
                    # alone keeps the latched hover references
                    self._reboots_seen = self.aligner.stats.reboots
                    self.hover.reset()
            moved = self.hover.commanded(batch)
            if moved is not None:
                # a commanded move: the samples before it keep the references, then hover
                # must be declared again once the vehicle has settled where it was sent
                if moved:
                    out.append(self._process(_slice(batch, 0, moved), self.hover.refs))
                    batch = _slice(batch, moved, len(batch))
                self.hover.reset()
                self.commanded_moves += 1
            if not self.hover.hovering:
                before = self.hover.refs
                i = self.hover.update(batch)
                if i is not None:  # samples up to the declaration keep the old references
                    out.append(self._process(_slice(batch, 0, i + 1), before))
                    batch = _slice(batch, i + 1, len(batch))
                    # new references: every TID filter starts again from the hover's value,
                    # not from the state a take-off or a commanded move left in it (its slow
                    # poles would carry a metre's move into the hover for seconds)
                    self._armed = dict.fromkeys(FEATURES, False)
            if len(batch):
                out.append(self._process(batch, self.hover.refs))
        return out

    def run(self, records: Iterable[Received], every: int = 256) -> list[FeatureBatch]:
        """Offline: push everything, pulling as it goes."""
        return [b for batch in self.stream(records, every) for b in batch]

    def stream(self, records: Iterable[Received], every: int = 64) -> Iterator[list[FeatureBatch]]:
        """Push the records, yielding what each ``every`` of them completes (about 20 ms of
        telemetry at a time for the default, as a link delivers it), and what is left at the end."""
        for i, rx in enumerate(records):
            self.push(rx)
            if i % every == every - 1:
                yield self.pull()
        yield self.pull()

    def _process(self, batch: AlignedBatch, refs: features.References) -> FeatureBatch:
        phys = features.compute(batch, refs, self.airframe.motors, self._physical)
        tid = to_tid(self.transform, phys, refs, self._armed, self._tid_names)
        return FeatureBatch(batch.time_us, phys, tid, batch.segment_start)


def to_tid(transform: TidTransform, phys: Mapping[str, Array], refs: features.References,
           armed: dict[str, bool], names: Iterable[str] | None = None) -> dict[str, Array]:
    """Every feature (or those ``names``) through its TID filter, carrying the filters' state
    from call to call.

    ``armed[name]`` is true while the feature's filter runs on from the previous call; a run of
    finite samples that starts after NaNs (or with the filter not armed) restarts it at that
    run's first value. Hover-baseline features are transformed about their latched mean.
    """
    tid: dict[str, Array] = {}
    for name in FEATURES if names is None else names:
        baseline = transform.uses_hover_baseline(name)
        vertical = transform.is_vertical(name)
        # the deviation from the hover mean (NaN, so no TID value, until hover is latched); a
        # norm's vertical component about its own hover mean in the vertical realisation
        base = (getattr(refs, FEATURES[name].vertical if vertical else name) if baseline else 0.0)
        if transform.filters[name].identity:
            # no filter state: the value where every input is finite, the same as below
            cols = [phys[k] for k in transform.inputs(name)]
            ok = np.isfinite(cols[0])
            for c in cols[1:]:
                ok &= np.isfinite(c)
            x0 = (cols[0] - base) + base if baseline else cols[0]
            tid[name] = np.where(ok, x0, np.nan)
            if len(ok):
                armed[name] = bool(ok[-1])
            continue
        x = np.column_stack([phys[k] for k in transform.inputs(name)])  # a new array
        if baseline:
            x[:, 1 if vertical else 0] -= base
        mean, back = (base, 0.0) if vertical else (0.0, base)
        if x.shape[0] and np.isfinite(x).all():  # one finite run, the usual case: no boundaries
            if not armed.get(name, False):
                transform.restart(name, list(x[0]))
            armed[name] = True
            tid[name] = transform.run(name, x, mean) + back
            continue
        finite = np.all(np.isfinite(x), axis=1)
        y = np.full(x.shape[0], np.nan)
        # contiguous finite runs; a run that starts after NaNs restarts the filter
        edges = np.flatnonzero(np.diff(np.concatenate([[0], finite.astype(np.int8), [0]])))
        for a, b in zip(edges[::2], edges[1::2], strict=True):
            if a > 0 or not armed.get(name, False):
                transform.restart(name, list(x[a]))
            y[a:b] = transform.run(name, x[a:b], mean) + back
            armed[name] = True
        if x.shape[0] and not finite[-1]:
            armed[name] = False
        tid[name] = y
    return tid


def _slice(batch: AlignedBatch, a: int, b: int) -> AlignedBatch:
    return AlignedBatch(batch.time_us[a:b], {k: v[a:b] for k, v in batch.fields.items()},
                        batch.segment_start and a == 0)


def concat(batches: list[FeatureBatch]) -> FeatureBatch:
    """Join batches (for offline analysis and CSV output)."""
    if not batches:
        empty = np.zeros(0)
        return FeatureBatch(empty, {}, {}, True)
    return FeatureBatch(
        np.concatenate([b.time_us for b in batches]),
        {k: np.concatenate([b.physical[k] for b in batches]) for k in batches[0].physical},
        {k: np.concatenate([b.tid[k] for b in batches]) for k in batches[0].tid},
        batches[0].segment_start,
    )
