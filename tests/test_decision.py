"""The decision rule: P above the threshold for `persistence` steps in a row fires, once per run."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from companion.decision import Decision


def _p(*values: float) -> np.ndarray:
    return np.array(values, dtype=np.float64)


def test_fires_at_the_step_where_p_has_been_above_for_persistence_steps() -> None:
    d = Decision(0.5, 3)
    #          0    1    2    3    4    5    6
    p = _p(0.1, 0.9, 0.9, 0.9, 0.9, 0.9, 0.1)
    assert d.run(p) == [3]


def test_persistence_one_fires_at_the_first_step_above() -> None:
    assert Decision(0.5, 1).run(_p(0.2, 0.3, 0.6, 0.7)) == [2]


def test_a_run_shorter_than_the_persistence_does_not_fire() -> None:
    assert Decision(0.5, 3).run(_p(0.9, 0.9, 0.1, 0.9, 0.9, 0.1, 0.9)) == []


def test_a_long_run_fires_once() -> None:
    assert Decision(0.5, 2).run(np.full(1000, 0.99)) == [1]


def test_fires_again_after_p_drops_to_or_below_the_threshold() -> None:
    d = Decision(0.5, 2)
    #          0    1    2    3    4    5    6    7    8
    p = _p(0.9, 0.9, 0.9, 0.4, 0.9, 0.9, 0.5, 0.9, 0.9)
    assert d.run(p) == [1, 5, 8]


def test_exactly_the_threshold_is_not_above() -> None:
    d = Decision(0.5, 1)
    assert d.run(_p(0.5, 0.5, 0.5)) == []
    assert d.run(_p(math.nextafter(0.5, 1.0))) == [0]


def test_nan_counts_as_below_the_threshold() -> None:
    d = Decision(0.5, 2)
    assert d.run(_p(np.nan, np.nan)) == []
    # a NaN breaks a run: it starts over after it
    assert d.run(_p(0.9, np.nan, 0.9, 0.9)) == [3]


def test_float32_probabilities_are_accepted() -> None:
    assert Decision(0.5, 2).run(np.array([0.1, 0.8, 0.8], np.float32)) == [2]


def test_empty_input_fires_nothing_and_keeps_the_run() -> None:
    d = Decision(0.5, 2)
    assert d.run(_p(0.9)) == []
    assert d.run(_p()) == []
    assert d.run(_p(0.9)) == [0]


def test_a_run_split_between_two_calls_fires_once_at_the_right_index() -> None:
    d = Decision(0.5, 4)
    assert d.run(_p(0.1, 0.9, 0.9)) == []
    # the run began at step 1 of the first call: its 4th step is index 1 of the second
    assert d.run(_p(0.9, 0.9, 0.9, 0.9)) == [1]
    assert d.run(_p(0.9, 0.9)) == []


def test_a_run_that_already_fired_does_not_fire_again_in_the_next_call() -> None:
    d = Decision(0.5, 2)
    assert d.run(_p(0.9, 0.9)) == [1]
    assert d.run(_p(0.9, 0.9, 0.9)) == []
    assert d.run(_p(0.1, 0.9, 0.9)) == [2]


def test_reset_forgets_a_run_in_progress() -> None:
    d = Decision(0.5, 3)
    assert d.run(_p(0.9, 0.9)) == []
    d.reset()
    assert d.run(_p(0.9, 0.9)) == []
    assert d.run(_p(0.9)) == [0]


def test_reset_rearms_after_a_detection() -> None:
    d = Decision(0.5, 1)
    assert d.run(_p(0.9)) == [0]
    d.reset()
    assert d.run(_p(0.9)) == [0]


def test_defaults_are_a_half_and_one_step() -> None:
    d = Decision()
    assert (d.threshold, d.persistence) == (0.5, 1)


@pytest.mark.parametrize("threshold", [0.0, 1.0, -0.1, 1.5, math.nan, math.inf])
def test_threshold_outside_zero_to_one_is_refused(threshold: float) -> None:
    with pytest.raises(ValueError, match="threshold"):
        Decision(threshold, 1)


@pytest.mark.parametrize("persistence", [0, -1, 1.5, 2.0, True, False])
def test_persistence_that_is_not_a_whole_number_of_steps_is_refused(persistence: object) -> None:
    with pytest.raises(ValueError, match="persistence"):
        Decision(0.5, persistence)  # type: ignore[arg-type]


def _reference(p: np.ndarray, threshold: float, persistence: int) -> list[int]:
    """The rule spelt out: fire at k when P[k-persistence+1 .. k] are all above and P[k-persistence]
    is not (or does not exist)."""
    above = [bool(x > threshold) for x in p]  # NaN > t is False
    out = []
    for k in range(persistence - 1, len(p)):
        window = above[k - persistence + 1:k + 1]
        before = above[k - persistence] if k >= persistence else False
        if all(window) and not before:
            out.append(k)
    return out


def _in_chunks(d: Decision, p: np.ndarray, cuts: list[int]) -> list[int]:
    bounds = [0, *sorted(cuts), len(p)]
    fired: list[int] = []
    for a, b in itertools.pairwise(bounds):
        fired += [a + k for k in d.run(p[a:b])]
    return fired


def test_one_call_matches_the_rule_on_random_sequences() -> None:
    rng = np.random.default_rng(7)
    for _ in range(200):
        n = int(rng.integers(0, 60))
        p = rng.choice([0.1, 0.5, 0.9, np.nan], size=n, p=[0.3, 0.1, 0.5, 0.1])
        persistence = int(rng.integers(1, 6))
        assert Decision(0.5, persistence).run(p) == _reference(p, 0.5, persistence)


@settings(max_examples=200, deadline=None)
@given(
    p=st.lists(st.one_of(st.floats(0.0, 1.0), st.just(math.nan), st.sampled_from([0.3, 0.3 + 1e-12])),
               max_size=80),
    threshold=st.sampled_from([0.3, 0.5, 0.9]),
    persistence=st.integers(1, 8),
    cuts=st.lists(st.integers(0, 80), max_size=10),
)
def test_chunking_does_not_change_where_it_fires(p: list[float], threshold: float, persistence: int,
                                                 cuts: list[int]) -> None:
    arr = np.array(p, dtype=np.float64)
    cuts = [min(c, len(arr)) for c in cuts]
    whole = Decision(threshold, persistence).run(arr)
    assert _in_chunks(Decision(threshold, persistence), arr, cuts) == whole
    assert whole == _reference(arr, threshold, persistence)


def test_one_sample_at_a_time_matches_one_call() -> None:
    rng = np.random.default_rng(3)
    p = np.where(rng.random(2000) < 0.7, 0.9, 0.2)
    whole = Decision(0.5, 4).run(p)
    assert whole  # the sequence does fire
    assert _in_chunks(Decision(0.5, 4), p, list(range(1, len(p)))) == whole
