"""DetectionPath: pulling only when a detection could be complete finds the same detections, at
the same steps, as pulling after every message (the service's batching adds no delay)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from companion.interaction import DetectionPath, Finding
from companion.messages import Received
from companion.model import load_model
from companion.profile import load_profile
from companion.resample import stream_sample
from companion.sim import simulate
from companion.tid import FEATURES

ROOT = Path(__file__).resolve().parent.parent
BASE = load_profile(ROOT / "airframes" / "qdrone-base.yaml")
HEXA = load_profile(ROOT / "airframes" / "f550-hexa.yaml")


def _run(models: list[str], scenario: str, seed: int, *,
         batched: bool) -> tuple[list[Finding], int, list[int]]:
    """(findings, pulls, the index of the message after which each finding came)."""
    path = DetectionPath(HEXA, BASE, [load_model(ROOT / "models" / m) for m in models])
    r = simulate(HEXA, scenario, seed, duration_s=16.0, count=2)
    found: list[Finding] = []
    after: list[int] = []
    pulls = 0
    for i, (_, m) in enumerate(r.messages):
        path.push(Received(1, 1, m))
        if not batched or path.pull_due():
            pulls += 1
            got = path.pull()
            found.extend(got)
            after.extend([i] * len(got))
    return found, pulls, after


@pytest.mark.parametrize(("models", "scenario", "seed"), [
    (["sdp"], "sdp", 0), (["cddp"], "cddp", 2), (["sdp", "syt"], "syt", 1)])
def test_pulling_when_due_finds_the_same_detections_as_pulling_on_every_message(
        models: list[str], scenario: str, seed: int) -> None:
    every, n_every, when_every = _run(models, scenario, seed, batched=False)
    due, n_due, when_due = _run(models, scenario, seed, batched=True)
    assert every, "the scenario should be detected"
    assert [(f.isp, f.time_us, f.onset_us) for f in due] == [(f.isp, f.time_us, f.onset_us) for f in every]
    assert when_due == when_every  # each found after the same message: none later
    assert [f.p for f in due] == pytest.approx([f.p for f in every], abs=1e-6)
    assert n_due * 10 < n_every  # and with far fewer pulls


def test_the_path_computes_only_the_features_its_models_read_and_the_same_p() -> None:
    """The live path skips every feature no loaded model reads (CPU and latency); what the
    models read, and so every P, is what the path computing all features gives, to the bit."""
    sdp = load_model(ROOT / "models" / "sdp")
    lean = DetectionPath(HEXA, BASE, [sdp])
    full = DetectionPath(HEXA, BASE, [sdp], extra_features=FEATURES)
    assert lean.features == tuple(f for f in FEATURES if f in sdp.card.features)
    assert full.features == tuple(FEATURES)
    r = simulate(HEXA, "sdp", 0, duration_s=16.0, count=2)
    found: dict[str, list[Finding]] = {"lean": [], "full": []}
    p: dict[str, list[float]] = {"lean": [], "full": []}
    for _, m in r.messages:
        for name, path in (("lean", lean), ("full", full)):
            path.push(Received(1, 1, m))
            found[name].extend(path.pull())
            p[name].extend(path.last_steps["sdp"][1].tolist())
            for b in path.last_batches:
                assert set(b.tid) == set(path.features)
    assert found["lean"], "the scenario should be detected"
    assert found["lean"] == found["full"]
    assert p["lean"] == p["full"] and len(p["lean"]) > 1000


def test_an_unknown_extra_feature_is_named() -> None:
    with pytest.raises(ValueError, match="unknown TID features \\['e_zz'\\]"):
        DetectionPath(HEXA, BASE, [load_model(ROOT / "models" / "sdp")], extra_features=("e_zz",))


@pytest.mark.parametrize("position_jitter_ms", [0, 3])
def test_no_datagram_that_completes_a_pull_arrives_before_the_path_said_it_could(
        position_jitter_ms: int) -> None:
    """The service leaves the socket unread until ``not_due_before()``: over a flight with a
    pull, whose datagrams come with a clock offset and a varying delay (and, second case,
    LOCAL_POSITION_NED stamped up to 3 ms off its 20 ms cadence), the datagram that makes
    each pull due is never read before that time (less the service's 2 ms margin), the wait
    it allows is most of a pull's period, and once a P is above its threshold there is no
    wait at all."""
    import dataclasses

    from companion.messages import LocalPositionNed
    from companion.service import READ_MARGIN_S

    path = DetectionPath(HEXA, BASE, [load_model(ROOT / "models" / "sdp")])
    r = simulate(HEXA, "sdp", 0, duration_s=16.0, count=2)
    rng = np.random.default_rng(3)
    offset = 1234.5  # our clock minus the autopilot's, s
    arrivals = []
    for _, m in r.messages:
        if position_jitter_ms and isinstance(m, LocalPositionNed):
            shift = int(rng.integers(-position_jitter_ms, position_jitter_ms + 1))
            m = dataclasses.replace(m, time_boot_ms=m.time_boot_ms + shift)
        kept = stream_sample(m)
        stamp = kept[1] * 1e-6 if kept is not None else None
        if stamp is None:
            continue
        arrivals.append((stamp + offset + 0.001 + rng.exponential(0.002), m))
    arrivals.sort(key=lambda a: a[0])
    # the service's reads: what has arrived is read at once as a batch; then, while the path
    # says nothing can complete the next pull before t, nothing is read until t - margin
    from companion.link import MAX_DEFER_S, MIN_DEFER_S

    i, n, wakeups, hot, pulls, late = 0, len(arrivals), 0, 0, 0, []
    now = arrivals[0][0]
    while i < n:
        if arrivals[i][0] > now:
            now = arrivals[i][0]  # asleep until the next datagram
        wakeups += 1
        completing = None
        while i < n and arrivals[i][0] <= now:
            at, m = arrivals[i]
            path.push(Received(1, 1, m), now)
            if completing is None and path.pull_due():
                completing = at
            i += 1
        if completing is not None:
            pulls += 1
            late.append(now - completing)
            path.pull()
            hot += path._above()
        bound = path.not_due_before()
        if bound is not None and bound - READ_MARGIN_S - now >= MIN_DEFER_S:
            now = min(bound - READ_MARGIN_S, now + MAX_DEFER_S)  # deferred: read then
    assert pulls > 200
    assert max(late) == 0.0, f"a datagram that completed a pull was read {1e3 * max(late):.1f} ms late"
    assert wakeups < 0.5 * n, (wakeups, n)  # reading each datagram as it comes: n
    assert hot > 0  # the pull's steps were above the threshold at times: no waiting then
