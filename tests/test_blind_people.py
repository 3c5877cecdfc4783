"""Tests of the blind, held-out model of people (companion/sim/blind_people.py).

What a user of the module relies on: determinism for a seed, shapes and units, exactly one
representation, pulls inside the contact, every family reachable, the ranges the module's
docstring states, short knocks, and clear errors.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from companion.sim import blind_people as bp

RATE = 1000.0
N_EACH = 30  # draws per (kind, family): enough to hit the ranges' corners loosely, and fast

# held-still peak (N) of hand-in-the-loop people, as the module docstring states them
HELD_STILL_N = {"arm": (3.0, 200.0), "hand": (8.0, 450.0), "slip": (2.0, 250.0)}
# peak |F| (N) and contact (s) of force-represented negatives, as the docstring states them
NEG_FORCE_PEAK_N = {
    "hand_knock": (5.0, 40.0), "object_knock": (10.0, 40.0), "double_knock": (5.0, 30.0),
    "push_up": (1.0, 10.0), "shove": (3.0, 15.0), "sleeve": (0.5, 2.5), "bag": (1.0, 5.0),
    "pole": (3.0, 30.0 + 3.0), "walker": (3.0, 20.0),
}
NEG_CONTACT_S = {
    "hand_knock": (0.015, 0.08), "object_knock": (0.01, bp.KNOCK_CONTACT_MAX_S),
    "double_knock": (0.12, bp.KNOCK_CONTACT_MAX_S), "push_up": (0.3, 3.0), "shove": (0.15, 0.5),
    "push_side": (0.3, 3.5), "sleeve": (0.15, 0.8), "bag": (0.1, 0.5), "pole": (0.02, 1.7),
    "walker": (0.1, 0.4), "steady": (0.3, 3.6),
}


def held_still_peak(x: bp.BlindInteraction) -> float:
    """The arm's peak force on a drone that does not move: grip·(K|h| + b|ḣ|)."""
    assert x.hand_ned is not None and x.hand_vel_ned is not None and x.grip is not None
    f = x.grip * (x.stiffness_n_m * np.linalg.norm(x.hand_ned, axis=1)
                  + x.damping_n_s_m * np.linalg.norm(x.hand_vel_ned, axis=1))
    return float(f.max())


def all_pairs() -> list[tuple[str, str]]:
    """Every (kind, family) the module can draw."""
    pairs = [(k, f) for k in bp.KINDS_POSITIVE for f in bp.FAMILIES]
    pairs += [(k, f) for k in bp.KINDS_NEGATIVE for f in bp.NEGATIVE_FAMILIES[k]]
    return pairs


@pytest.fixture(scope="module")
def sample() -> dict[tuple[str, str], list[bp.BlindInteraction]]:
    """N_EACH draws of every (kind, family) at 1 kHz."""
    rng = np.random.default_rng(2024)
    return {(k, f): [bp.draw(rng, k, RATE, family=f) for _ in range(N_EACH)] for k, f in all_pairs()}


def same(a: bp.BlindInteraction, b: bp.BlindInteraction) -> bool:
    """Field-by-field equality, arrays included."""
    for name in ("hand_ned", "hand_vel_ned", "grip", "force_ned"):
        u, v = getattr(a, name), getattr(b, name)
        if (u is None) != (v is None) or (u is not None and not np.array_equal(u, v)):
            return False
    return (a.kind, a.family, a.rate_hz, a.duration_s, a.pulls, a.stiffness_n_m, a.damping_n_s_m,
            a.pull_only, a.params) == (b.kind, b.family, b.rate_hz, b.duration_s, b.pulls,
                                       b.stiffness_n_m, b.damping_n_s_m, b.pull_only, b.params)


@pytest.mark.parametrize("kind", bp.KINDS_POSITIVE + bp.KINDS_NEGATIVE)
def test_deterministic_for_a_seed(kind: str) -> None:
    for seed in (0, 1, 99):
        a = bp.draw(np.random.default_rng(seed), kind, RATE)
        b = bp.draw(np.random.default_rng(seed), kind, RATE)
        assert same(a, b)
    draws = [bp.draw(np.random.default_rng(s), kind, RATE) for s in range(5)]
    assert len({x.duration_s for x in draws}) > 1  # different seeds, different people


def test_the_rate_changes_sampling_not_the_person() -> None:
    for kind, fam in (("knock", "hand_knock"), ("sdp", "force"), ("cddp", "arm")):
        lo = bp.draw(np.random.default_rng(7), kind, 100.0, family=fam)
        hi = bp.draw(np.random.default_rng(7), kind, RATE, family=fam)
        assert lo.params.keys() == hi.params.keys()
        assert all(lo.params[k] == hi.params[k] for k in lo.params if k != "held_still_peak_n")
        np.testing.assert_allclose(np.ravel(lo.pulls), np.ravel(hi.pulls), atol=1e-9)
    # an impulse survives a coarse rate (cell averages)
    for seed in range(5):
        lo = bp.draw(np.random.default_rng(seed), "knock", 100.0, family="hand_knock")
        hi = bp.draw(np.random.default_rng(seed), "knock", RATE, family="hand_knock")
        assert lo.force_ned is not None and hi.force_ned is not None
        np.testing.assert_allclose(lo.force_ned.sum(axis=0) / 100.0, hi.force_ned.sum(axis=0) / RATE,
                                   rtol=1e-3, atol=1e-6)


@pytest.mark.parametrize("rate", [50.0, 120.0, 333.3, 1000.0, 2000])
def test_shapes_units_and_one_representation(rate: float) -> None:
    rng = np.random.default_rng(5)
    for kind, fam in all_pairs():
        x = bp.draw(rng, kind, rate, family=fam)
        m = round(x.duration_s * x.rate_hz)
        assert x.rate_hz == float(rate) and m >= 1 and x.kind == kind and x.family == fam
        hand = x.hand_ned is not None
        assert hand == (x.hand_vel_ned is not None) == (x.grip is not None)
        assert hand != (x.force_ned is not None), "exactly one representation"
        if hand:
            assert x.hand_ned is not None and x.hand_vel_ned is not None and x.grip is not None
            assert x.hand_ned.shape == (m, 3) and x.hand_vel_ned.shape == (m, 3) and x.grip.shape == (m,)
            assert x.hand_ned.dtype == np.float64 and x.grip.dtype == np.float64
            assert np.all(np.isfinite(x.hand_ned)) and np.all(np.isfinite(x.hand_vel_ned))
            assert np.all((x.grip >= 0.0) & (x.grip <= 1.0))
            assert x.stiffness_n_m > 0 and x.damping_n_s_m > 0
            # the hand starts where it grabbed, with no grip yet: no force at the first touch
            assert x.grip[0] < 1e-9 and np.linalg.norm(x.hand_ned[0]) < 1e-3
        else:
            assert x.force_ned is not None
            assert x.force_ned.shape == (m, 3) and x.force_ned.dtype == np.float64
            assert np.all(np.isfinite(x.force_ned))
        assert all(isinstance(v, float | str) for v in x.params.values())


def test_hand_velocity_is_the_derivative_of_the_hand(
    sample: dict[tuple[str, str], list[bp.BlindInteraction]],
) -> None:
    for (_kind, _fam), draws in sample.items():
        for x in draws[:5]:
            if x.hand_ned is None or x.hand_vel_ned is None:
                continue
            num = np.gradient(x.hand_ned, 1.0 / RATE, axis=0)
            # m and m/s: a millimetre-scale path whose velocity is consistent with it
            assert np.max(np.abs(num[1:-1] - x.hand_vel_ned[1:-1])) < 0.02


def test_pulls_inside_the_contact(sample: dict[tuple[str, str], list[bp.BlindInteraction]]) -> None:
    for (kind, _fam), draws in sample.items():
        for x in draws:
            if kind in bp.KINDS_NEGATIVE:
                assert x.pulls == ()
                continue
            assert len(x.pulls) == (1 if kind == "sdp" else 2)
            for a, b in x.pulls:
                assert 0.0 < a < b <= x.duration_s + 1e-12
                lo, hi = bp.PULL_S if kind == "sdp" else bp.CDDP_PULL_S
                assert lo - 1e-9 <= b - a <= hi + 1e-9
            if kind == "cddp":
                gap = x.pulls[1][0] - x.pulls[0][1]
                assert bp.CDDP_GAP_S[0] - 1e-9 <= gap <= bp.CDDP_GAP_S[1] + 1e-9
            assert 0.45 <= x.duration_s <= 7.0


def test_every_family_and_archetype_reachable() -> None:
    rng = np.random.default_rng(3)
    for kind in bp.KINDS_POSITIVE:
        draws = [bp.draw(rng, kind, 200.0) for _ in range(150)]
        assert {x.family for x in draws} == set(bp.FAMILIES)
        assert {x.params["archetype"] for x in draws} == set(bp.ARCHETYPES)
    for kind in bp.KINDS_NEGATIVE:
        draws = [bp.draw(rng, kind, 200.0) for _ in range(60)]
        assert {x.family for x in draws} == set(bp.NEGATIVE_FAMILIES[kind])
    assert len(bp.FAMILIES) >= 4 and all(isinstance(v, str) and v for v in bp.FAMILIES.values())


def test_positive_ranges(sample: dict[tuple[str, str], list[bp.BlindInteraction]]) -> None:
    cos_lean = math.cos(math.radians(bp.ANGLE_MAX_DEG + 5.0))  # sway and tremor on top of the lean
    for kind in bp.KINDS_POSITIVE:
        for fam in bp.FAMILIES:
            for x in sample[(kind, fam)]:
                if fam == "force":
                    assert x.force_ned is not None
                    n = np.linalg.norm(x.force_ned, axis=1)
                    assert bp.PEAK_FORCE_N[0] - 1e-6 <= n.max() <= bp.PEAK_FORCE_N[1] + 1e-6
                    k = int(n.argmax())
                    assert x.force_ned[k, 2] >= cos_lean * n[k]  # a downward pull
                    for a, b in x.pulls:  # sustained: above half its peak for ≥ 0.15 s
                        seg = n[int(a * RATE):int(b * RATE)]
                        assert np.count_nonzero(seg > 0.5 * seg.max()) / RATE >= 0.15
                else:
                    assert x.hand_ned is not None and x.hand_vel_ned is not None
                    lo, hi = HELD_STILL_N[fam]
                    assert lo <= held_still_peak(x) <= hi
                    assert bp.DEPTH_M[0] - 1e-9 <= float(x.params["depth_m"]) <= bp.DEPTH_M[1] + 1e-9
                    h = np.linalg.norm(x.hand_ned, axis=1)
                    assert h.max() <= 0.47  # hand travel
                    assert np.linalg.norm(x.hand_vel_ned, axis=1).max() <= 2.5  # human hand speed
                    k = int(h.argmax())
                    assert x.hand_ned[k, 2] >= cos_lean * h[k]  # the hand goes down
                    if fam == "hand":
                        assert not x.pull_only  # a firm grasp can push as well
                assert float(x.params["lean_deg"]) <= bp.ANGLE_MAX_DEG + 1e-9


def test_negative_ranges(sample: dict[tuple[str, str], list[bp.BlindInteraction]]) -> None:
    for kind in bp.KINDS_NEGATIVE:
        for fam in bp.NEGATIVE_FAMILIES[kind]:
            lo_s, hi_s = NEG_CONTACT_S[fam]
            for x in sample[(kind, fam)]:
                assert lo_s - 0.002 <= x.duration_s <= hi_s + 0.002, (fam, x.duration_s)
                if x.force_ned is not None:
                    n = np.linalg.norm(x.force_ned, axis=1)
                    lo, hi = NEG_FORCE_PEAK_N[fam]
                    assert 0.9 * lo <= n.max() <= hi + 1e-6, (fam, n.max())
                    if fam == "push_up":
                        assert np.all(x.force_ned[:, 2] <= 1e-9)  # up, never down
                    if fam in ("shove", "sleeve", "bag", "pole", "walker"):
                        horiz = np.linalg.norm(x.force_ned[:, :2], axis=1)
                        assert np.all(x.force_ned[:, 2] <= horiz + 1e-9)  # mostly sideways
                else:
                    peak = held_still_peak(x)
                    assert peak <= (15.0 if fam == "steady" else 80.0)
                    if fam == "steady":
                        assert x.hand_ned is not None and np.max(x.hand_ned[:, 2]) <= 0.011


def test_knocks_are_short_hard_and_downward(
    sample: dict[tuple[str, str], list[bp.BlindInteraction]],
) -> None:
    for fam in bp.NEGATIVE_FAMILIES["knock"]:
        for x in sample[("knock", fam)]:
            assert x.force_ned is not None
            assert x.duration_s <= bp.KNOCK_CONTACT_MAX_S + 1e-9
            assert float(x.params["impact_max_s"]) <= bp.KNOCK_IMPACT_S[1] + 1e-9
            assert float(x.params["impulse_max_n_s"]) <= bp.KNOCK_IMPULSE_MAX_N_S + 1e-9
            n = np.linalg.norm(x.force_ned, axis=1)
            assert n.max() <= bp.KNOCK_PEAK_N[1] + 1e-6
            assert n.sum() / RATE <= 2.0 * bp.KNOCK_IMPULSE_MAX_N_S  # all impacts together
            # never sustained: no run above half the peak longer than 60 ms
            above = np.concatenate([[0], (n > 0.5 * n.max()).astype(int), [0]])
            edges = np.flatnonzero(np.diff(above))
            assert np.max(edges[1::2] - edges[::2]) / RATE <= 0.06
            k = int(n.argmax())
            assert x.force_ned[k, 2] >= math.cos(math.radians(31.0)) * n[k]  # downward


def test_errors_name_the_bad_argument() -> None:
    rng = np.random.default_rng(0)
    with pytest.raises(ValueError, match="kind"):
        bp.draw(rng, "wave", RATE)
    with pytest.raises(ValueError, match="family"):
        bp.draw(rng, "sdp", RATE, family="robot")
    with pytest.raises(ValueError, match="family"):
        bp.draw(rng, "sdp", RATE, family="hand_knock")  # a negative's family for a positive
    with pytest.raises(ValueError, match="family"):
        bp.draw(rng, "knock", RATE, family="force")
    for bad in (0.0, -1.0, math.nan, math.inf, "fast"):
        with pytest.raises(ValueError, match="rate_hz"):
            bp.draw(rng, "sdp", bad)  # type: ignore[arg-type]
