"""The decision rule (paper §4): P > threshold, held for the persistence time, is a detection.

Streaming: :meth:`Decision.run` takes the probabilities of consecutive detector steps and
returns the indices at which a detection fires: the step at which P has been above the
threshold for ``persistence`` steps in a row. A run of high P fires once; P must fall to or
below the threshold before it can fire again. :meth:`reset` forgets a run in progress (the
detector's state was reset, or the telemetry has a gap).
"""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

__all__ = ["Decision"]


@dataclass
class Decision:
    """``threshold`` in (0, 1); ``persistence`` in steps, at least 1."""

    threshold: float = 0.5
    persistence: int = 1
    _run: int = field(default=0, init=False)

    def __post_init__(self) -> None:
        if not (isinstance(self.threshold, numbers.Real) and not isinstance(self.threshold, bool)
                and math.isfinite(self.threshold) and 0.0 < self.threshold < 1.0):
            raise ValueError(f"threshold={self.threshold!r}: expected a probability strictly between 0 and 1")
        if (isinstance(self.persistence, bool) or not isinstance(self.persistence, numbers.Integral)
                or self.persistence < 1):
            raise ValueError(f"persistence={self.persistence!r}: expected a whole number of steps, "
                             "at least 1")
        self.persistence = int(self.persistence)

    def reset(self) -> None:
        self._run = 0

    def run(self, p: NDArray[np.floating]) -> list[int]:
        """Indices into ``p`` where a detection fires (NaN counts as below the threshold)."""
        fired: list[int] = []
        above = np.asarray(p, dtype=np.float64) > self.threshold
        n = self._run
        for k, a in enumerate(above.tolist()):
            if a:
                n += 1
                if n == self.persistence:
                    fired.append(k)
            else:
                n = 0
        self._run = n
        return fired
