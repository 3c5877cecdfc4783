"""DetectionPath: pulling only when a detection could be complete finds the same detections, at
the same steps, as pulling after every message (the service's batching adds no delay)."""

from __future__ import annotations

from pathlib import Path

import pytest

from companion.interaction import DetectionPath, Finding
from companion.messages import Received
from companion.model import load_model
from companion.profile import load_profile
from companion.sim import simulate

ROOT = Path(__file__).resolve().parent.parent
BASE = load_profile(ROOT / "airframes" / "qdrone-base.yaml")
HEXA = load_profile(ROOT / "airframes" / "f550-hexa.yaml")


def _run(models: list[str], scenario: str, seed: int, *, batched: bool) -> tuple[list[Finding], int]:
    path = DetectionPath(HEXA, BASE, [load_model(ROOT / "models" / m) for m in models])
    r = simulate(HEXA, scenario, seed, duration_s=16.0, count=2)
    found: list[Finding] = []
    pulls = 0
    for _, m in r.messages:
        path.push(Received(1, 1, m))
        if not batched or path.pull_due():
            pulls += 1
            found.extend(path.pull())
    return found, pulls


@pytest.mark.parametrize(("models", "scenario", "seed"), [
    (["sdp"], "sdp", 0), (["cddp"], "cddp", 2), (["sdp", "syt"], "syt", 1)])
def test_pulling_when_due_finds_the_same_detections_as_pulling_on_every_message(
        models: list[str], scenario: str, seed: int) -> None:
    every, n_every = _run(models, scenario, seed, batched=False)
    due, n_due = _run(models, scenario, seed, batched=True)
    assert every, "the scenario should be detected"
    assert [(f.isp, f.time_us, f.onset_us) for f in due] == [(f.isp, f.time_us, f.onset_us) for f in every]
    assert [f.p for f in due] == pytest.approx([f.p for f in every], abs=1e-6)
    assert n_due * 10 < n_every  # and with far fewer pulls
