"""What the PX4 SITL modules share: one PX4 per module, hovering in AUTO.LOITER, the profile
the service runs with there, and a person who pulls again until the service acts.

The profile is the base's (a 1 kg PX4 quad, as SIH's; no PX4 SITL profile has been identified:
docs/identify.md) with the hover speed limit of a GPS quad (:data:`SIH_MAX_SPEED_M_S`), not
the motion-captured QDrone's 0.3 m/s.

SIH's hover drifts, and the shipped SDP with the base profile misses some first pulls after
take-off (``test_service_px4.py``'s module doc), so a test that needs the service to act on
*a* pull, whichever, uses :func:`pull_until`.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Mapping
from pathlib import Path
from typing import Any

import pytest
import yaml
from companion_run import ROOT

from companion.sim.px4 import Px4Sitl, find_launcher

BASE = ROOT / "airframes" / "qdrone-base.yaml"  # a 1 kg PX4 quad, as SIH's
PULLS = 4
PULL_KG = 0.5  # SIH_MASS added: about 5 N down
PULL_S = 1.5
SIH_MAX_SPEED_M_S = 1.0
"""The gate's hover speed limit on SIH: EKF2's velocity estimate of the still SIH quad in
AUTO.LOITER wandered to a 2 s mean of 0.75 m/s in one 60 s hover (median 0.38 m/s, 67 % of
the samples over the base's 0.3; another flight: median 0.17), while its position moved about
0.25 m/s at most. With the base's 0.3 the service once stayed in ``hover_settling`` for the
whole minute a test waited."""


READY_S = 90.0
"""How long a fresh service may take to be ready in SIH's hover: 10–31 s measured (the latch's
stationarity, :data:`companion.features.SETTLED_Z_M`, waits for a window in which the altitude
estimate's wander pauses)."""


def sih_airframe(folder: Path, hold: str | None = None) -> Path:
    """The base profile with :data:`SIH_MAX_SPEED_M_S` (and the ``hold`` method, where given),
    written in ``folder``."""
    data = yaml.safe_load(BASE.read_text())
    data["safety"]["max_speed_m_s"] = SIH_MAX_SPEED_M_S
    if hold is not None:
        data["hold"]["method"] = hold
    data["description"] += f"; hover speed limit {SIH_MAX_SPEED_M_S:g} m/s for SIH's GPS hover"
    out = folder / "qdrone-base-sih.yaml"
    out.write_text(yaml.safe_dump(data, sort_keys=False))
    return out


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


def pull_until(px4: Px4Sitl, acted: Callable[[], Any], after_s: float,
               ready: Callable[[], Any] | None = None) -> None:
    """Pull (:data:`PULL_KG` for :data:`PULL_S`), wait ``after_s`` of PX4's time, and again, up
    to :data:`PULLS` times, until ``acted()`` is true. ``ready`` (the service's wait for its
    ready state) runs before each pull: a person pulls a drone the service has found hovering.
    (A fresh-clone CI on a loaded machine pulled through a 30 s settle after PX4's loiter target
    moved once, each pull starting the settle time again, and the test ran out of pulls.)"""
    for _ in range(PULLS):
        if ready is not None:
            ready()
        px4.pull(PULL_KG, hold_s=PULL_S)
        px4.sleep_sim(after_s)
        if acted():
            return
