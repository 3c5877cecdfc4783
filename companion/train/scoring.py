"""Event-level scoring, the paper's protocol (§5.3).

Per recording, given the times at which the detector fired:

* an interaction of the model's ISP is **detected** when at least one detection falls between
  its start (the grab) and its end (the let-go) plus ``grace_s`` (the drone is still springing
  back from the person's hand); the **latency** is from the start to the first such detection;
* every other detection is a **false detection**: in a recording without the ISP (wind, a push,
  a single pull for the double-pull model), or outside every interaction;
* a recording without the ISP is a **negative**; it is *clear* when nothing fired in it.

The confusion matrix is the paper's: actual-true rows count interactions (found or missed),
actual-false rows count negative recordings (clear or with a detection).
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field

import numpy as np

from companion.train.data import Interaction

__all__ = ["LENGTHS", "Score", "length_class", "score_recording"]

DEFAULT_GRACE_S = 0.5

#: interaction lengths reported apart (s): a slow pull must be found as reliably as a quick one
LENGTHS: tuple[tuple[str, float, float], ...] = (
    ("a: < 1 s", 0.0, 1.0), ("b: 1-2 s", 1.0, 2.0), ("c: >= 2 s", 2.0, float("inf")))


def length_class(seconds: float) -> str:
    """The :data:`LENGTHS` class of an interaction that lasted ``seconds``."""
    return next(name for name, lo, hi in LENGTHS if lo <= seconds < hi)


@dataclass
class Score:
    interactions: int = 0
    detected: int = 0
    false_detections: int = 0
    negatives: int = 0
    negatives_clear: int = 0
    false_in_positives: int = 0  # false detections in recordings that have an interaction
    latencies_s: list[float] = field(default_factory=list)
    missed: list[str] = field(default_factory=list)
    false: list[str] = field(default_factory=list)
    #: [found, interactions] by how long the interaction lasted (:data:`LENGTHS`)
    by_length: dict[str, list[int]] = field(default_factory=dict)

    def add(self, other: Score) -> Score:
        self.interactions += other.interactions
        self.detected += other.detected
        self.false_detections += other.false_detections
        self.negatives += other.negatives
        self.negatives_clear += other.negatives_clear
        self.false_in_positives += other.false_in_positives
        self.latencies_s.extend(other.latencies_s)
        self.missed.extend(other.missed)
        self.false.extend(other.false)
        for k, (d, n) in other.by_length.items():
            mine = self.by_length.setdefault(k, [0, 0])
            mine[0] += d
            mine[1] += n
        return self

    @property
    def recall(self) -> float:
        return self.detected / self.interactions if self.interactions else float("nan")

    def latency(self, q: float) -> float:
        return float(np.quantile(self.latencies_s, q)) if self.latencies_s else float("nan")

    def summary(self) -> dict[str, float | int]:
        return {
            "interactions": self.interactions, "detected": self.detected,
            "recall": round(self.recall, 4) if self.interactions else None,  # type: ignore[dict-item]
            "false_detections": self.false_detections, "negatives": self.negatives,
            "negatives_clear": self.negatives_clear, "false_in_positives": self.false_in_positives,
            "latency_p50_s": round(self.latency(0.5), 3) if self.latencies_s else None,  # type: ignore[dict-item]
            "latency_p95_s": round(self.latency(0.95), 3) if self.latencies_s else None,  # type: ignore[dict-item]
            "by_length": {k: list(v) for k, v in sorted(self.by_length.items())},  # type: ignore[dict-item]
        }


def score_recording(name: str, interactions: Sequence[Interaction], fired_us: Iterable[float], isp: str,
                    grace_s: float = DEFAULT_GRACE_S) -> Score:
    mine = [i for i in interactions if i.kind == isp]
    fired = sorted(float(t) for t in fired_us)
    s = Score()
    used = [False] * len(fired)
    for it in mine:
        hits = [k for k, t in enumerate(fired) if it.start_us <= t <= it.end_us + grace_s * 1e6]
        s.interactions += 1
        bucket = s.by_length.setdefault(length_class((it.end_us - it.start_us) / 1e6), [0, 0])
        bucket[1] += 1
        bucket[0] += int(bool(hits))
        if hits:
            s.detected += 1
            s.latencies_s.append((fired[hits[0]] - it.start_us) / 1e6)
            for k in hits:
                used[k] = True
        else:
            s.missed.append(name)
    n_false = used.count(False)
    s.false_detections = n_false
    if n_false:
        s.false.append(name)
    if mine:
        s.false_in_positives = n_false
    else:
        s.negatives = 1
        s.negatives_clear = int(n_false == 0)
    return s
