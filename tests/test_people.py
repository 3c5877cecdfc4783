"""People of several families: what each draws on the base and on another airframe, and the
train/evaluate options that keep a family out."""

from __future__ import annotations

import json
import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from companion.cli import main
from companion.errors import ModelError
from companion.profile import load_profile
from companion.sim.people import FAMILIES, OWN_FAMILIES, PeopleConfig, draw_person, hand_profile
from companion.sim.scenarios import simulate

ROOT = Path(__file__).resolve().parent.parent
BASE = load_profile(ROOT / "airframes" / "qdrone-base.yaml")
HEXA = load_profile(ROOT / "airframes" / "f550-hexa.yaml")
WIDE = tuple(f for f in OWN_FAMILIES if f != "classic")


def _pull(family: str, seed: int, kind: str = "sdp", profile: object = BASE) -> object:
    return simulate(profile, kind, seed, duration_s=12.0, people=PeopleConfig(families=(family,)))  # type: ignore[arg-type]


def test_the_classic_family_draws_exactly_the_default_people() -> None:
    a = draw_person(np.random.default_rng(5))
    b = draw_person(np.random.default_rng(5), PeopleConfig(families=("classic",)))
    assert a == b and a.habits is None
    r1 = simulate(BASE, "sdp", 11, duration_s=9.0)
    r2 = simulate(BASE, "sdp", 11, duration_s=9.0, people=PeopleConfig(families=("classic",)))
    assert np.array_equal(r1.truth.e_z, r2.truth.e_z)


@pytest.mark.parametrize("family", WIDE)
def test_each_family_pulls_the_base_down_5_to_25_cm_within_its_force_range(family: str) -> None:
    depths, lengths = [], []
    for seed in range(8):
        r = _pull(family, seed)
        (it,) = r.interactions  # type: ignore[attr-defined]
        lengths.append(it.t_end - it.t_start)
        t = np.arange(len(r.truth.e_z)) / r.rate_hz  # type: ignore[attr-defined]
        inside = (t >= it.t_start) & (t <= it.t_end + 1.0)
        depths.append(float(np.max(r.truth.e_z[inside])))  # type: ignore[attr-defined]
        down = r.truth.hand_force_ned[:, 2]  # type: ignore[attr-defined]
        assert 0.9 <= down.max() <= 3.0 * 7.0 * 1.1 + 1.0  # 1-21 N (the tremor adds up to 8 %)
        assert down.min() >= -1e-6  # a pull never pushes up
    assert min(lengths) >= 0.4 and max(lengths) <= 4.1
    assert max(lengths) / min(lengths) > 1.5, "durations should vary widely"
    assert min(depths) >= 0.04 and max(depths) <= 0.32


def test_slow_pulls_are_drawn_and_are_gentler_than_quick_ones() -> None:
    durations, peaks = [], []
    for seed in range(60):
        p = draw_person(np.random.default_rng(seed), PeopleConfig(families=("trapezoid",)))
        h = hand_profile(p, "sdp", 1000.0, PeopleConfig(families=("trapezoid",)))
        durations.append(h.duration_s)
        peaks.append(float(h.force_ned[:, 2].max()))
    d, f = np.array(durations), np.array(peaks)
    assert (d > 2.0).sum() >= 10 and (d < 1.0).sum() >= 10
    # the base holds 10.6 N/m at DC: a slow pull to the same depth takes less force
    assert np.median(f[d > 2.0]) < np.median(f[d < 1.0])


def test_a_double_pull_lets_up_between_its_two_pulls() -> None:
    for family in WIDE:
        r = _pull(family, 3, "cddp")
        (it,) = r.interactions  # type: ignore[attr-defined]
        assert len(it.pulls) == 2
        (a0, a1), (b0, b1) = it.pulls
        assert a1 < b0 and b1 <= it.t_end
        t = np.arange(len(r.truth.e_z)) / r.rate_hz  # type: ignore[attr-defined]
        down = r.truth.hand_force_ned[:, 2]  # type: ignore[attr-defined]
        gap = down[(t > a1 + 0.01) & (t < b0 - 0.01)]
        first = down[(t >= a0) & (t <= a1)]
        assert gap.max() < 0.35 * first.max() + 0.05, family


def test_force_people_push_the_same_on_every_airframe_and_hand_people_do_not() -> None:
    cfg = PeopleConfig(families=("trapezoid",))
    seed = 4
    rb = simulate(BASE, "sdp", seed, duration_s=10.0, people=cfg)
    rh = simulate(HEXA, "sdp", seed, duration_s=10.0, people=cfg)
    fb, fh = rb.truth.hand_force_ned[:, 2], rh.truth.hand_force_ned[:, 2]
    assert np.allclose(fb.max(), fh.max(), rtol=1e-6)
    cfg = PeopleConfig(families=("hand",))
    rb = simulate(BASE, "sdp", seed, duration_s=10.0, people=cfg)
    rh = simulate(HEXA, "sdp", seed, duration_s=10.0, people=cfg)
    fb, fh = rb.truth.hand_force_ned[:, 2], rh.truth.hand_force_ned[:, 2]
    assert abs(fb.max() - fh.max()) > 0.05 * fb.max()  # the arm feels the airframe


def test_a_repeated_person_keeps_the_family() -> None:
    r = simulate(BASE, "sdp", 2, duration_s=40.0, count=3, people=PeopleConfig(families=WIDE))
    fams = {it.person.habits.family for it in r.interactions}
    assert len(fams) == 1


def test_unknown_families_are_refused_by_name() -> None:
    with pytest.raises(ValueError, match="nobody"):
        simulate(BASE, "sdp", 1, duration_s=9.0, people=PeopleConfig(families=("trapezoid", "nobody")))
    assert set(OWN_FAMILIES) | {"blind"} == set(FAMILIES)


def test_train_refuses_the_blind_judge_and_an_empty_family_list(capsys: pytest.CaptureFixture[str],
                                                                tmp_path: Path) -> None:
    pytest.importorskip("torch")
    args = ["train", "--isp", "sdp", "--out", str(tmp_path / "m"), "--seeds", "1", "--quiet"]
    assert main([*args, "--families", "blind"]) == 2
    assert "held-out judge" in capsys.readouterr().err
    assert main([*args, "--families", "hand", "--exclude-family", "hand"]) == 2
    assert "leaves no family" in capsys.readouterr().err
    assert main([*args, "--families", "hnad"]) == 2
    assert "hnad" in capsys.readouterr().err


def test_a_model_trained_without_a_family_is_scored_on_it_and_not_on_its_own(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    pytest.importorskip("torch")
    out = tmp_path / "sdp"
    code = main(["train", "--isp", "sdp", "--out", str(out), "--seeds", "1", "--duration", "12",
                 "--lstm", "8", "--dense", "4", "--epochs", "1", "--quiet", "--jobs", "1", "--no-cache",
                 "--airframe", str(ROOT / "airframes" / "qdrone-base.yaml"), "--exclude-family", "slip"])
    assert code == 0
    card = json.loads((out / "model.json").read_text())
    assert card["training"]["people"]["excluded_families"] == ["slip"]
    trained = card["training"]["people"]["families"]
    assert "slip" not in trained and "hand" in trained
    capsys.readouterr()
    res = tmp_path / "r.json"
    assert main(["evaluate", "--model", str(out), "--suite", "holdout-family", "--family", "slip",
                 "--count", "4", "--jobs", "1", "--json", str(res), "--no-paper"]) == 0
    got = json.loads(res.read_text())["holdout-family"]["family slip"]
    assert got["model"]["interactions"] == 2 and got["model"]["negatives"] == 2
    assert sum(n for _, n in got["model"]["by_length"].values()) == 2
    assert main(["evaluate", "--model", str(out), "--suite", "holdout-family", "--family", "hand",
                 "--count", "4", "--jobs", "1"]) == 1
    assert "trained on the 'hand' family" in capsys.readouterr().err


def test_an_old_card_counts_as_trained_on_the_classic_family() -> None:
    from companion.model import load_model
    from companion.train.evaluate import trained_families

    m = load_model(ROOT / "models" / "cddp")
    assert trained_families(replace(m, card=replace(m.card, training={}))) == ("classic",)
    with pytest.raises(ModelError, match="classic"):
        from companion.train.evaluate import evaluate_suite

        evaluate_suite(str(ROOT / "models" / "cddp"), "holdout-family", base=BASE, test=HEXA, count=2,
                       family="classic", workers=1)


def test_the_blind_judges_touches_are_simulated_unlabelled_and_its_pulls_labelled() -> None:
    for part in ("blind-knock", "blind-push", "blind-brush", "blind-collision", "blind-steady"):
        r = simulate(BASE, part, 7, duration_s=12.0)
        assert not r.label.any() and not r.interactions
        (ev,) = [e for e in r.events if e.kind == part]
        assert 3.0 <= ev.t_start < ev.t_end <= 12.0
        assert np.abs(r.truth.hand_force_ned).max() > 0.1  # it touched the drone
    r = _pull("blind", 5)
    (it,) = r.interactions  # type: ignore[attr-defined]
    assert r.label.any() and it.person.habits.family == "blind"  # type: ignore[attr-defined]
    assert r.truth.e_z.max() > 0.02  # type: ignore[attr-defined]


@pytest.mark.parametrize("family", ["trapezoid", "hand"])
def test_people_pull_at_up_to_45_degrees_from_the_vertical_and_tilt_the_drone(family: str) -> None:
    angles = []
    for seed in range(40):
        p = draw_person(np.random.default_rng(seed), PeopleConfig(families=(family,)))
        h = hand_profile(p, "sdp", 1000.0, PeopleConfig(families=(family,)))
        k = int(np.argmax(h.force_ned[:, 2]))
        fn, fe, fd = h.force_ned[k]
        angles.append(math.degrees(math.atan2(math.hypot(fn, fe), fd)))
    a = np.array(angles)
    assert a.max() <= 45.0 + 1e-6 and a.max() > 35.0 and a.min() < 10.0
    # a pull at a steep angle tilts the drone as it holds its position against the sideways part
    steep = int(np.argmax(a))
    r = _pull(family, steep)
    euler = r.truth.euler  # type: ignore[attr-defined]
    assert np.max(np.abs(euler[:, 0]) + np.abs(euler[:, 1])) > 0.08  # a hover: 0.03
