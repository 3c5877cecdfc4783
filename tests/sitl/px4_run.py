"""What the PX4 SITL modules share: one PX4 per module, hovering in AUTO.LOITER, and a person
who pulls again until the service acts.

SIH's hover drifts, and the shipped SDP with the base profile misses some first pulls after
take-off (``test_service_px4.py``'s module doc), so a test that needs the service to act on
*a* pull, whichever, uses :func:`pull_until`.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Mapping
from typing import Any

import pytest
from companion_run import ROOT

from companion.sim.px4 import Px4Sitl, find_launcher

BASE = ROOT / "airframes" / "qdrone-base.yaml"  # a 1 kg PX4 quad, as SIH's
PULLS = 4
PULL_KG = 0.5  # SIH_MASS added: about 5 N down
PULL_S = 1.5


def hovering_px4(tmp_path_factory: pytest.TempPathFactory, name: str,
                 params: Mapping[str, float] | None = None) -> Iterator[Px4Sitl]:
    """For a module fixture: PX4 SITL started with ``params`` from boot, taken off to its
    AUTO.LOITER hover; skipped with one line where no PX4 SITL is found."""
    launcher, reason = find_launcher()
    if launcher is None:
        pytest.skip(reason)
    with Px4Sitl(launcher, tmp_path_factory.mktemp(name), params=params) as p:
        p.hover()
        yield p


def pull_until(px4: Px4Sitl, acted: Callable[[], Any], after_s: float) -> None:
    """Pull (:data:`PULL_KG` for :data:`PULL_S`), wait ``after_s`` of PX4's time, and again, up
    to :data:`PULLS` times, until ``acted()`` is true."""
    for _ in range(PULLS):
        px4.pull(PULL_KG, hold_s=PULL_S)
        px4.sleep_sim(after_s)
        if acted():
            return
