"""Property-based tests: arbitrary input never crashes the maths, NaN never leaks silently."""

from __future__ import annotations

import itertools
from pathlib import Path

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from companion.features import DERIVATIVES, PHYSICAL, References, compute
from companion.frames import inertial_acceleration_ned, tilt, wrap_pi
from companion.messages import (
    Attitude,
    HighresImu,
    LocalPositionNed,
    Message,
    PositionTargetLocalNed,
    ServoOutputRaw,
)
from companion.pipeline import to_tid
from companion.profile import load_profile
from companion.resample import LIMITS, STREAM_FIELDS, AlignedBatch, Aligner, AlignerConfig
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


# --------------------------------------------------------------------------------------------
# Features and frames: a NaN in is a NaN out, exactly where the output depends on it

REFS = References(z_ned=-1.5, yaw=0.3, yaw_out=0.02, acc_norm=0.2, e_z_acc=0.05)
SERVOS = tuple(f"servo{i + 1}" for i in range(len(HEXA.motors.spin)))
# the aligned fields each feature is computed from (the target's are optional: NaN there means
# "no target" and the hover reference is used, by design)
DEPENDS: dict[str, tuple[str, ...]] = {
    "e_z": ("z",),
    "e_z_rate": ("vz",),
    "e_z_acc": ("xacc", "yacc", "zacc", "roll", "pitch"),  # the vertical: no yaw in it
    "acc_norm": ("xacc", "yacc", "zacc", "roll", "pitch"),  # a turn about the vertical keeps it
    "tilt": ("roll", "pitch"),
    "roll": ("roll",),
    "pitch": ("pitch",),
    "yaw": ("yaw",),
    "roll_rate": ("rollspeed", "pitchspeed", "yawspeed", "roll", "pitch"),
    "pitch_rate": ("pitchspeed", "yawspeed", "roll"),
    "yaw_rate": ("pitchspeed", "yawspeed", "roll", "pitch"),
    "xacc": ("xacc",),
    "yacc": ("yacc",),
    "zacc": ("zacc",),
    "yaw_out": SERVOS,
}
REQUIRED_FIELDS = [n for s in ("attitude", "position", "imu") for n in STREAM_FIELDS[s]]
bad = st.sampled_from([np.nan, np.inf, -np.inf])
finite = st.floats(min_value=-1e3, max_value=1e3, allow_nan=False)


def hover_batch(n: int, rng: np.random.Generator) -> AlignedBatch:
    """``n`` aligned samples of a plausible hover (finite everywhere but the absent target)."""
    f = {name: rng.normal(0.0, 0.05, n) for s in STREAM_FIELDS for name in STREAM_FIELDS[s]}
    f["z"] += -1.5
    f["zacc"] += -9.8
    for name in STREAM_FIELDS["servo"]:
        f[name] = 1500.0 + rng.normal(0.0, 20.0, n)
    for name in STREAM_FIELDS["target"]:
        f[name] = np.full(n, np.nan)
    return AlignedBatch(np.arange(n) * 1000.0, f, True)


@st.composite
def holes(draw: st.DrawFn, names: list[str], n: int) -> list[tuple[str, int, float]]:
    """Where to put a NaN or an infinity: (field, sample, value)."""
    return draw(st.lists(st.tuples(st.sampled_from(names), st.integers(0, n - 1), bad), min_size=1,
                         max_size=12))


@settings(max_examples=150, deadline=None)
@given(st.data(), st.integers(1, 40), st.integers(0, 2**32 - 1))
def test_features_are_nan_exactly_where_an_input_they_depend_on_is(data: st.DataObject, n: int,
                                                                     seed: int) -> None:
    batch = hover_batch(n, np.random.default_rng(seed))
    where = data.draw(holes([*REQUIRED_FIELDS, *SERVOS], n))
    for name, i, v in where:
        batch.fields[name][i] = v
    with np.errstate(invalid="ignore"):  # sin(inf) and the like: NaN, as wanted
        out = compute(batch, REFS, HEXA.motors)
    assert set(out) == set(PHYSICAL) | set(DERIVATIVES)
    for feature, deps in DEPENDS.items():
        hit = np.zeros(n, dtype=bool)
        nan_in = np.zeros(n, dtype=bool)
        for name, i, v in where:
            if name in deps:
                hit[i] = True
                nan_in[i] |= bool(np.isnan(v))
        y = out[feature]
        assert not np.any(np.isfinite(y[hit])), feature  # never a number made up from a NaN or inf
        assert np.all(np.isfinite(y[~hit])), feature  # and nothing leaks to the other samples
        only_nan = nan_in & np.array([all(np.isnan(v) for f, j, v in where if j == k and f in deps)
                                      for k in range(n)])
        assert np.all(np.isnan(y[only_nan])), feature  # a NaN in stays a NaN, not an infinity


def test_features_without_references_are_nan_never_zero() -> None:
    out = compute(hover_batch(10, np.random.default_rng(0)), References(), HEXA.motors)
    for feature in ("e_z", "yaw", "yaw_out"):  # measured from the hover references
        assert np.all(np.isnan(out[feature])), feature
    assert np.all(np.isfinite(out["tilt"])) and np.all(np.isfinite(out["acc_norm"]))


@settings(max_examples=150, deadline=None)
@given(st.lists(st.tuples(finite, finite, finite, finite, finite, finite), min_size=1, max_size=20),
       st.lists(st.tuples(st.integers(0, 19), st.integers(0, 5), bad), max_size=8))
def test_frames_give_a_non_finite_value_exactly_where_an_input_is(
        rows: list[tuple[float, ...]], where: list[tuple[int, int, float]]) -> None:
    x = np.array(rows, dtype=np.float64)  # columns: xacc, yacc, zacc, roll, pitch, yaw
    for i, j, v in where:
        if i < len(x):
            x[i, j] = v
    ok = np.all(np.isfinite(x), axis=1)
    with np.errstate(invalid="ignore"):
        a = inertial_acceleration_ned(*x.T)
        eta = tilt(x[:, 3], x[:, 4])
        w = wrap_pi(x[:, 5])
    assert np.array_equal(np.all(np.isfinite(a), axis=1), ok)
    assert np.array_equal(np.isfinite(eta), np.all(np.isfinite(x[:, 3:5]), axis=1))
    assert np.array_equal(np.isfinite(w), np.isfinite(x[:, 5]))
    assert np.all(np.isnan(w[np.isnan(x[:, 5])]))
    assert np.all((w[np.isfinite(w)] >= -np.pi) & (w[np.isfinite(w)] < np.pi))


# --------------------------------------------------------------------------------------------
# The pipeline's TID step: a NaN shows where it entered, and the filter starts afresh after it

TID_INPUTS = sorted({k for name in FEATURES for k in TRANSFORM.inputs(name)})


@settings(max_examples=60, deadline=None)
@given(st.integers(2, 300), st.integers(0, 2**32 - 1),
       st.lists(st.tuples(st.sampled_from(TID_INPUTS), st.integers(0, 299), bad), max_size=10),
       st.lists(st.integers(1, 299), max_size=4))
def test_to_tid_gives_nan_where_an_input_is_not_finite_and_restarts_cleanly_after(
        n: int, seed: int, where: list[tuple[str, int, float]], cuts: list[int]) -> None:
    rng = np.random.default_rng(seed)
    phys = {k: rng.normal(0.0, 0.3, n) for k in TID_INPUTS}
    bad_at = {k: np.zeros(n, dtype=bool) for k in TID_INPUTS}
    for k, i, v in where:
        if i < n:
            phys[k][i] = v
            bad_at[k][i] = True
    # all at once, and in chunks (a link delivers a few samples at a time): the same
    TRANSFORM.reset()
    whole = to_tid(TRANSFORM, phys, REFS, {})
    TRANSFORM.reset()
    armed: dict[str, bool] = {}
    edges = [0, *sorted({c for c in cuts if c < n}), n]
    parts = [to_tid(TRANSFORM, {k: v[a:b] for k, v in phys.items()}, REFS, armed)
             for a, b in itertools.pairwise(edges)]
    for name in FEATURES:
        y = whole[name]
        hole = np.any([bad_at[k] for k in TRANSFORM.inputs(name)], axis=0)
        assert np.all(np.isnan(y[hole])), name  # NaN where it entered, never a number
        assert np.all(np.isfinite(y[~hole])), name  # every other sample has its value
        chunked = np.concatenate([p[name] for p in parts])
        assert np.allclose(chunked, y, rtol=1e-9, atol=1e-12, equal_nan=True), name
        if hole.any() and not hole[-1]:
            # after the last bad sample the filter starts again as if the stream began there
            a = int(np.flatnonzero(hole)[-1]) + 1
            TRANSFORM.reset()
            fresh = to_tid(TRANSFORM, {k: v[a:] for k, v in phys.items()}, REFS, {})[name]
            assert np.allclose(y[a:], fresh, rtol=1e-9, atol=1e-12), name


# --------------------------------------------------------------------------------------------
# The aligner under arbitrary clocks: backwards, duplicated, jumping, zero, wrapping

U32, U64 = 2**32 - 1, 2**64 - 1
special = st.sampled_from([np.nan, np.inf, -np.inf, 0.0, -0.0, 1e6, -1e30, 3.4e38])


@st.composite
def clocked_messages(draw: st.DrawFn) -> list[Message]:
    """Telemetry on a clock that mostly ticks forward and sometimes misbehaves: stands still
    (duplicates), goes back a little (reordered) or a lot, jumps ahead, reads 0 or 2³²−1 ms;
    HIGHRES_IMU's 64-bit time_usec 0, 2³²−1 or 2⁶⁴−1; SERVO_OUTPUT_RAW's 32-bit one wrapping;
    now and then a NaN, an infinity or a huge value in a field."""
    t_ms = draw(st.sampled_from([0, 1000, 4_294_000, draw(st.integers(0, U32))]))
    out: list[Message] = []
    for _ in range(draw(st.integers(0, 300))):
        step = draw(st.integers(0, 99))
        if step < 86:
            t_ms += draw(st.integers(1, 12))
        elif step < 88:
            pass  # the same time again
        elif step < 91:
            t_ms -= draw(st.integers(1, 30))  # a little back: reordered or late
        elif step < 93:
            t_ms -= draw(st.integers(1000, 10**7))  # far back: a reboot, or one bad stamp
        elif step < 95:
            t_ms += draw(st.integers(250, 10**8))  # far ahead: a gap
        elif step < 96:
            t_ms = 0
        elif step < 97:
            t_ms = U32
        else:
            t_ms = draw(st.integers(0, U32))
        t_ms = min(U32, max(0, t_ms))
        v = [draw(st.floats(min_value=-20.0, max_value=20.0)) for _ in range(6)]
        if draw(st.integers(0, 14)) == 0:
            v[draw(st.integers(0, 5))] = draw(special)
        kind = draw(st.sampled_from(["att", "pos", "imu", "servo", "target"]))
        if kind == "att":
            out.append(Attitude(t_ms, *v))
        elif kind == "pos":
            out.append(LocalPositionNed(t_ms, *v))
        elif kind == "imu":
            odd = draw(st.integers(0, 29))
            usec = {0: 0, 1: U32, 2: U64}.get(odd, t_ms * 1000 + draw(st.integers(0, 999)))
            out.append(HighresImu(usec, *v))
        elif kind == "servo":  # a 32-bit time_usec: wraps every 71.6 minutes
            out.append(ServoOutputRaw((t_ms * 1000 + draw(st.integers(-5, 5))) % 2**32, 0, (1500,) * 16))
        else:
            out.append(PositionTargetLocalNed(t_ms, 1, draw(st.sampled_from([0, 0b111, 0xFFFF])), *v))
    return out


@settings(max_examples=150, deadline=None)
@given(clocked_messages(), st.integers(1, 40))
def test_aligner_survives_any_clock_and_emits_finite_increasing_times_per_segment(
        msgs: list[Message], every: int) -> None:
    a = Aligner()
    batches: list = []
    for i, m in enumerate(msgs):
        a.push(m)
        assert a.ready_ticks() >= 0
        if i % every == every - 1:
            batches.extend(a.pull())
    batches.extend(a.pull())
    last = -np.inf
    for b in batches:
        t = b.time_us
        assert len(t) and np.all(np.isfinite(t))
        assert np.all(np.diff(t) > 0)
        if not b.segment_start:
            assert t[0] > last  # a segment goes on forward; only a new one may start earlier
        last = float(t[-1])
        for name in REQUIRED_FIELDS:
            assert np.all(np.isfinite(b.fields[name])), name
        for limits in LIMITS.values():  # a value no sensor gives never comes out
            for name, bound in limits.items():
                assert not np.any(np.abs(b.fields[name]) > bound), name
    st_ = a.stats
    assert st_.ticks == sum(len(b) for b in batches)
