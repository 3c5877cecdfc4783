"""One vehicle's detection path: telemetry in, interactions found out.

:class:`DetectionPath` joins the :class:`~companion.pipeline.FeaturePipeline` (align → features
→ TID) to one :class:`~companion.detector.Detector` per model (steps → LSTM → decision), resets
every detector's state when hover is declared (paper §4), and reports each detection as a
:class:`Finding` with the time its run of high probability began (where the interaction
started: the service holds the vehicle at the position it had then). The live service and
``companion replay`` both use it, so a log replays exactly as it was flown. Pure: no clock, no
I/O.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from companion.detector import Detector
from companion.errors import ModelError
from companion.lstm import Runtime
from companion.messages import Received
from companion.model import Model
from companion.pipeline import FeatureBatch, FeaturePipeline
from companion.profile import Profile
from companion.resample import REQUIRED
from companion.tid import FEATURES

__all__ = ["DetectionPath", "Finding"]

Array = NDArray[np.float64]

ONSET_P = 0.5
"""The probability above which a run counts as the start of an interaction (for the onset)."""


@dataclass(frozen=True, slots=True)
class Finding:
    """A detection: which ISP, when (autopilot µs of the last TID sample used), P, and the
    autopilot time at which P last rose above :data:`ONSET_P` before it."""

    isp: str
    time_us: float
    p: float
    onset_us: float

    @property
    def time_boot_ms(self) -> int:
        return int(self.time_us // 1000)


class _Tracked:
    def __init__(self, model: Model, network: Runtime) -> None:
        self.detector = Detector(model, network=network)
        self.detector.trace = []
        self.run_start_us = math.nan
        self.pulled: list[tuple[Array, Array]] = []  # (step times, P) since the last pull began

    def push(self, batch: FeatureBatch) -> list[Finding]:
        det = self.detector
        found = det.push(batch)
        out: list[Finding] = []
        trace, det.trace = det.trace or [], []
        times = np.concatenate([t for t, _ in trace]) if trace else np.zeros(0)
        probs = np.concatenate([p for _, p in trace]) if trace else np.zeros(0)
        if len(times):
            self.pulled.append((times, probs))
        k = 0
        for d in found:
            # the onset: the first step of the run of P > ONSET_P that ends in this detection
            while k < len(times) and times[k] <= d.time_us:
                self._step(float(times[k]), float(probs[k]))
                k += 1
            onset = self.run_start_us if math.isfinite(self.run_start_us) else d.time_us
            rule = det.model.card.force_rule
            if d.by == "force" and rule is not None:
                onset = d.time_us - rule.hold_s * 1e6  # the force has been held since then
            out.append(Finding(det.model.card.isp, d.time_us, d.p, onset))
        for i in range(k, len(times)):
            self._step(float(times[i]), float(probs[i]))
        return out

    def _step(self, t: float, p: float) -> None:
        if p > ONSET_P:
            if not math.isfinite(self.run_start_us):
                self.run_start_us = t
        else:
            self.run_start_us = math.nan

    def reset(self) -> None:
        self.detector.reset()
        self.run_start_us = math.nan


class _Arrivals:
    """Per required stream, the least (read time − stamp) of its samples over the last one to
    two windows: a sample stamped t is not read before t + that (the transport's least delay
    and the offset between the autopilot's clock and ours; the windows let it follow a
    drifting clock)."""

    WINDOW_S = 1.0

    def __init__(self) -> None:
        self._now: dict[str, float] = {}
        self._before: dict[str, float] = {}
        self._since: float | None = None

    def note(self, stream: str, stamp_us: float, arrived: float) -> None:
        if self._since is None:
            self._since = arrived
        elif arrived - self._since >= self.WINDOW_S:
            self._before, self._now, self._since = self._now, {}, arrived
        d = arrived - stamp_us * 1e-6
        held = self._now.get(stream)
        if held is None or d < held:
            self._now[stream] = d

    def least(self, stream: str) -> float | None:
        a, b = self._now.get(stream), self._before.get(stream)
        if a is None or b is None:
            return a if b is None else b
        return min(a, b)


class DetectionPath:
    """Telemetry → findings, for one airframe and one or more models (one per ISP).

    Every model must have been trained in the TID that ``base`` defines, at the same TID rate,
    with the same transform variants (:class:`ModelError` otherwise). ``network``: what runs the
    networks (``"auto"``: onnxruntime for long chunks where installed; ``"numpy"``).
    """

    def __init__(self, airframe: Profile, base: Profile, models: Sequence[Model], *,
                 extra_features: Iterable[str] = (), network: Runtime = "auto") -> None:
        if not models:
            raise ValueError("DetectionPath needs at least one model")
        first = models[0].card
        for m in models:
            m.check_tid(base)
            m.check_features(FEATURES)
            if not math.isclose(m.card.tid_rate_hz, first.tid_rate_hz) or \
                    m.card.tid_variants != first.tid_variants:
                raise ModelError(m.path, f"TID rate {m.card.tid_rate_hz:g} Hz / variants "
                                         f"{m.card.tid_variants} differ from {models[0].path}'s; "
                                         "models run together must share one TID")
        isps = [m.card.isp for m in models]
        if len(set(isps)) != len(isps):
            raise ModelError(models[-1].path, f"two models for the same ISP ({', '.join(isps)}); "
                                              "expected one per ISP")
        self.airframe, self.base, self.models = airframe, base, tuple(models)
        # only the TID features the models read (and ``extra_features``, e.g. for a plot):
        # every other feature's arithmetic and filter would be computed for nothing
        wanted = {f for m in models for f in m.card.tid_inputs} | set(extra_features)
        self.pipeline = FeaturePipeline(airframe, base, first.tid_rate_hz,
                                        dict(first.tid_variants),  # type: ignore[arg-type]
                                        tid_features=wanted)
        self.features = self.pipeline.tid_names
        self._tracked = [_Tracked(m, network) for m in models]
        self._arrivals = _Arrivals()
        self._reset_for: int | None = None
        self._due_cache: tuple[bool, int] | None = None  # see _due
        self.samples = 0  # TID samples processed
        #: the feature batches the last :meth:`pull` processed (read-only; for plots, analysis)
        self.last_batches: list[FeatureBatch] = []

    @property
    def hovering(self) -> bool:
        """Whether the hover latch has declared hover (the references are known)."""
        return self.pipeline.hover.hovering

    @property
    def declared_at_us(self) -> int | None:
        """Autopilot time at which hover was last declared."""
        d = self.pipeline.hover.declared_at_us
        return None if d is None else int(d)

    @property
    def last_p(self) -> dict[str, float]:
        """The last probability of each model, by ISP (NaN before its first step)."""
        return {t.detector.model.card.isp: t.detector.last_p for t in self._tracked}

    @property
    def runtimes(self) -> dict[str, str]:
        """What runs each model's network, by ISP, in words (:attr:`StreamingLstm.runtime`)."""
        return {t.detector.model.card.isp: t.detector.lstm.runtime for t in self._tracked}

    @property
    def last_steps(self) -> dict[str, tuple[Array, Array]]:
        """Each model's detector steps of the last :meth:`pull`, by ISP: (autopilot µs, P)."""
        def cat(parts: list[Array]) -> Array:
            return np.concatenate(parts) if parts else np.zeros(0)

        return {t.detector.model.card.isp: (cat([a for a, _ in t.pulled]), cat([p for _, p in t.pulled]))
                for t in self._tracked}

    def push(self, rx: Received, arrived: float | None = None) -> None:
        """One message off the link (or a log): only the bound autopilot's are used.
        ``arrived``: when it was read, in any clock of seconds (the service's loop time), for
        :meth:`not_due_before`."""
        kept = self.pipeline.push(rx)
        if kept is not None and arrived is not None and kept[0] in REQUIRED:
            self._arrivals.note(kept[0], kept[1], arrived)

    def pull_due(self) -> bool:
        """Whether a :meth:`pull` now could complete a detection, no later than pulling on
        every datagram would.

        A detection needs P above the threshold for ``persistence`` steps in a row. While no
        model's last P is above its threshold, a run that fires must start in the steps not
        processed yet, so they can wait until ``persistence`` of them are complete (one
        pull per 50 ms for the shipped models); once a P is above, every step is pulled as soon
        as it is complete. The aligner, features and TID then run on blocks instead of on each
        datagram, and no detection comes any later.
        """
        return self.pipeline.aligner.ready_ticks() >= self._due()[1]

    def _due(self) -> tuple[bool, int]:
        """(:meth:`_above`, :meth:`_need` of it): they change only when the detectors step or
        reset, so they are worked out once after that, not for every message."""
        due = self._due_cache
        if due is None:
            above = self._above()
            due = self._due_cache = (above, self._need(above))
        return due

    def _above(self) -> bool:
        """Whether a model's last P is above its threshold (every step is then pulled)."""
        return any(t.detector.last_p > t.detector.decision.threshold for t in self._tracked)

    def _need(self, above: bool) -> int:
        """Ticks that must be ready before a pull (see :meth:`pull_due`)."""
        batch = 1 if above else min(t.detector.decision.persistence for t in self._tracked)
        return min(t.detector.steps.needed + (batch - 1) * t.detector.steps.decimation
                   for t in self._tracked)

    def not_due_before(self) -> float | None:
        """The earliest time (the clock of :meth:`push`'s ``arrived``) at which a message
        could arrive that makes :meth:`pull_due` true; None where that is now, or not known.

        While no P is above its threshold, the next pull waits for the tick ``need`` ticks
        ahead: every required stream must bring a sample stamped at or after it. A sample
        stamped t cannot be read before t plus the least delay from stamp to read seen on
        its stream lately (:class:`_Arrivals`: the autopilot's clock offset included), so
        until the latest of those the link need not be read for the detection's sake (the
        service then lets the socket fill: one wake-up per pull instead of one per datagram).
        """
        above, need = self._due()
        if above:
            return None  # every step is pulled as it completes
        aligner = self.pipeline.aligner
        t_need = aligner.tick_time_us(need)
        if t_need is None:
            return None
        latest: float | None = None
        for s in REQUIRED:
            if aligner.newest_us(s) >= t_need:
                continue
            least = self._arrivals.least(s)
            if least is None:
                return None
            at = t_need * 1e-6 + least
            latest = at if latest is None else max(latest, at)
        return latest

    def pull(self) -> list[Finding]:
        """Process what the pushed messages completed; the detections, in time order."""
        out: list[Finding] = []
        self._due_cache = None
        self.last_batches = self.pipeline.pull()
        for t in self._tracked:
            t.pulled = []
        for batch in self.last_batches:
            declared = self.pipeline.hover.declared_at_us
            if declared is not None and declared != self._reset_for and len(batch) \
                    and batch.time_us[0] > declared:
                self._reset_for = int(declared)
                for t in self._tracked:
                    t.reset()  # paper §4: the state is reset when hover is declared
            self.samples += len(batch)
            for t in self._tracked:
                out.extend(t.push(batch))
        out.sort(key=lambda f: f.time_us)
        return out

    def reset(self) -> None:
        """Forget every detector's state."""
        self._due_cache = None
        for t in self._tracked:
            t.reset()

    def relatch(self) -> None:
        """A new payload: forget the hover references (the mass changed) and every detector's
        state; hover is declared again once the vehicle has settled."""
        self.pipeline.hover.reset()
        self._reset_for = None
        self.reset()
