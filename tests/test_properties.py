"""Property-based tests: arbitrary input never crashes the maths, NaN never leaks silently."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from companion.messages import Attitude, HighresImu, LocalPositionNed, Message
from companion.profile import load_profile
from companion.resample import Aligner, AlignerConfig
from companion.tid import FEATURES, TidTransform

AIRFRAMES = Path(__file__).resolve().parent.parent / "airframes"
BASE = load_profile(AIRFRAMES / "qdrone-base.yaml")
HEXA = load_profile(AIRFRAMES / "f550-hexa.yaml")
TRANSFORM = TidTransform(HEXA, BASE)

stamp = st.integers(min_value=0, max_value=4_000_000)
value = st.floats(allow_nan=True, allow_infinity=True, width=32)


@st.composite
def message(draw: st.DrawFn) -> Message:
    kind = draw(st.sampled_from(["att", "pos", "imu"]))
    t = draw(stamp)
    v = [draw(value) for _ in range(6)]
    if kind == "att":
        return Attitude(t, *v)
    if kind == "pos":
        return LocalPositionNed(t, *v)
    return HighresImu(t * 1000, *v)


@settings(max_examples=150, deadline=None)
@given(st.lists(message(), max_size=300), st.integers(min_value=1, max_value=50),
       st.sampled_from([8, 64, 4096]))
def test_aligner_never_crashes_and_emits_only_finite_increasing_ticks(
    msgs: list[Message], every: int, buffer: int
) -> None:
    a = Aligner(AlignerConfig(buffer=buffer))  # small buffers: full-buffer paths too
    batches = a.align_all(msgs, every=every)
    times = np.concatenate([b.time_us for b in batches]) if batches else np.zeros(0)
    if a.stats.reboots == 0:
        assert np.all(np.diff(times) > 0)
    for b in batches:
        for name in ("roll", "pitch", "yaw", "z", "vz", "xacc", "zacc"):
            assert np.all(np.isfinite(b.fields[name])), name


@settings(max_examples=60, deadline=None)
@given(st.sampled_from(sorted(FEATURES)), st.integers(min_value=0, max_value=99),
       st.integers(min_value=1, max_value=200))
def test_a_non_finite_input_shows_in_the_output_and_never_silently_vanishes(
    feature: str, where: int, n: int
) -> None:
    k = len(TRANSFORM.inputs(feature))
    x = np.zeros((100 + n, k))
    x[where, 0] = np.nan
    TRANSFORM.reset()
    y = np.array([TRANSFORM.step(feature, list(row)) for row in x])
    assert np.isnan(y[where])  # the NaN is visible where it entered, not replaced by a number
    assert np.all(np.isfinite(y[where + 1 :]))  # and does not poison what follows
