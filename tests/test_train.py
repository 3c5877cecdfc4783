"""Training and evaluation: targets, splits, scoring, the baseline, and the commands end to end."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from companion.cli import main
from companion.errors import ModelError
from companion.model import load_model
from companion.profile import load_profile
from companion.train.data import ALL_FEATURES, Interaction, Recording, real_flights, split, targets
from companion.train.fit import threshold_fired
from companion.train.scoring import score_recording

ROOT = Path(__file__).resolve().parent.parent
BASE = load_profile(ROOT / "airframes" / "qdrone-base.yaml")
REAL = ROOT.parent / "shared" / "data" / "qdrone-real"


def _rec(name: str, scenario: str, inter: tuple[Interaction, ...] = (), n: int = 1000,
         airframe: str = "a", x: np.ndarray | None = None) -> Recording:
    t = np.arange(n) * 10_000.0
    return Recording(name, airframe, "sim", scenario, 0, t,
                     np.zeros((n, len(ALL_FEATURES)), np.float32) if x is None else x, inter, ())


PULL = Interaction("sdp", 3e6, 4e6, ((3e6, 3.8e6),))
DOUBLE = Interaction("cddp", 3e6, 6e6, ((3e6, 3.8e6), (4.5e6, 5.3e6)))


def test_targets_start_when_the_profile_is_complete_and_end_at_the_let_go() -> None:
    y = targets(_rec("r", "sdp", (PULL,)), "sdp", 0.2)
    t = np.arange(1000) * 0.01
    assert np.all(y[(t >= 3.2) & (t <= 4.0)] == 1.0)
    assert np.all(y[(t < 3.2) | (t > 4.0)] == 0.0)
    # the double pull's target waits for the second pull
    y2 = targets(_rec("r", "cddp", (DOUBLE,)), "cddp", 0.2)
    assert y2[int(4.6 / 0.01)] == 0.0 and y2[int(4.8 / 0.01)] == 1.0
    # another ISP's interaction is a negative
    assert not targets(_rec("r", "sdp", (PULL,)), "cddp", 0.2).any()


def test_a_slow_pulls_target_waits_for_its_e_z_to_come_half_way() -> None:
    t = np.arange(1000) * 0.01
    x = np.zeros((1000, len(ALL_FEATURES)), np.float32)
    ramp = np.clip((t - 3.0) / 3.0, 0.0, 1.0) * (t <= 6.0)  # a 3 s ramp to 12 cm, let go at 6 s
    x[:, ALL_FEATURES.index("e_z")] = 0.12 * ramp
    slow = Interaction("sdp", 3e6, 6.2e6, ((3e6, 6e6),))
    y = targets(_rec("r", "sdp", (slow,), x=x), "sdp", 0.3)
    first = t[np.argmax(y > 0)]
    assert 4.45 <= first <= 4.55  # half of the peak, 1.5 s in; not 0.3 s in
    assert y[(t > 4.6) & (t <= 6.2)].all() and not y[t > 6.25].any()


def test_the_split_keeps_each_recording_on_one_side_and_every_scenario_on_every_side() -> None:
    kinds = {(a, s) for a in ("x", "y") for s in ("sdp", "push")}
    recs = [_rec(f"{a}/{s}/s{i}", s, airframe=a) for a, s in sorted(kinds) for i in range(20)]
    tr, va, te = split(recs)
    names = [set(r.name for r in part) for part in (tr, va, te)]
    assert not (names[0] & names[1]) and not (names[0] & names[2]) and not (names[1] & names[2])
    assert sum(len(n) for n in names) == len(recs)
    assert (len(tr), len(va), len(te)) == (40, 20, 20)
    for part in (tr, va, te):
        assert {(r.airframe, r.scenario) for r in part} == kinds
    assert split(recs) == (tr, va, te)  # deterministic


def test_scoring_follows_the_papers_protocol() -> None:
    s = score_recording("r", (PULL,), [3.5e6, 4.3e6, 9e6], "sdp", grace_s=0.5)
    assert (s.interactions, s.detected, s.false_detections) == (1, 1, 1)  # 4.3 s is inside the grace
    assert s.latencies_s == [pytest.approx(0.5)]
    miss = score_recording("r", (PULL,), [], "sdp")
    assert miss.detected == 0 and miss.missed == ["r"]
    neg = score_recording("n", (), [1e6], "sdp")
    assert (neg.negatives, neg.negatives_clear, neg.false_detections) == (1, 0, 1)
    # for the double-pull model a single pull is a negative
    single = score_recording("s", (PULL,), [3.5e6], "cddp")
    assert single.negatives == 1 and single.false_detections == 1


def test_the_threshold_rule_needs_the_persistence_and_fires_once_per_run() -> None:
    v = np.array([0, 1, 1, 0, 1, 1, 1, 1, 0, 1, 1, 1], dtype=float)
    assert threshold_fired(v, 0.5, 3).tolist() == [6, 11]
    assert threshold_fired(v, 0.5, 1).tolist() == [1, 4, 9]


def _synthetic(n_rec: int, rng: np.random.Generator) -> list[Recording]:
    """Pulls are a smooth 0.8 s bump on e_z; negatives a 0.1 s knock of the same height."""
    recs = []
    t = np.arange(800) * 10_000.0
    for i in range(n_rec):
        x = rng.normal(0.0, 0.02, (800, len(ALL_FEATURES))).astype(np.float32)
        k = int(rng.integers(200, 500))
        if i % 2 == 0:
            x[k:k + 80, 0] += np.sin(np.linspace(0, np.pi, 80)).astype(np.float32)
            inter: tuple[Interaction, ...] = (Interaction("sdp", t[k], t[k + 80], ((t[k], t[k + 80]),)),)
        else:
            x[k:k + 10, 0] += 1.0
            inter = ()
        recs.append(Recording(f"syn/{i}", "syn", "sim", "sdp" if inter else "knock", i, t, x, inter, ()))
    return recs


def test_a_tiny_network_learns_pulls_from_knocks_that_a_threshold_cannot_tell_apart() -> None:
    pytest.importorskip("torch")
    from companion.model import Architecture
    from companion.train.fit import TrainConfig, fit, fit_baseline

    rng = np.random.default_rng(0)
    train, val = _synthetic(40, rng), _synthetic(20, rng)
    cfg = TrainConfig(isp="sdp", features=("e_z",), architecture=Architecture((12,), 6, 0.0), lr=1e-2,
                      batch=8, window_s=8.0, max_epochs=25, patience=25, onset_s=0.3, threads=1)
    r = fit(cfg, train, val, quiet=True)
    assert r.validation.detected == r.validation.interactions == 10
    assert r.validation.false_detections == 0
    # the plain threshold cannot: the knocks are as high as the pulls, and its persistence is 50 ms
    _, thr = fit_baseline("sdp", train, 5)
    assert thr > 0.9  # any threshold low enough to catch a pull also fires on a knock


def test_train_then_evaluate_end_to_end(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    pytest.importorskip("torch")
    out = tmp_path / "sdp"
    code = main(["train", "--isp", "sdp", "--out", str(out), "--seeds", "2", "--duration", "9",
                 "--lstm", "8", "--dense", "4", "--epochs", "1", "--quiet", "--jobs", "1", "--no-cache",
                 "--airframe", str(ROOT / "airframes" / "qdrone-base.yaml")])
    assert code == 0
    m = load_model(out)
    c = m.card
    assert c.isp == "sdp" and c.features == ("e_z", "acc_norm", "tilt")
    assert c.tid_base == "qdrone-base" and c.rate_hz == 100.0 and c.tid_rate_hz == 1000.0
    assert c.training["seeds"] == [0, 2] and c.training["command"].startswith("companion train")
    assert c.training["recordings"]["train"] > 0 and len(c.training["code_revision"]) >= 7
    assert c.evaluation["baseline"]["feature"] == "e_z"
    m.check_tid(BASE)
    capsys.readouterr()
    res = tmp_path / "r.json"
    code = main(["evaluate", "--model", str(out), "--suite", "base", "--count", "5", "--jobs", "1",
                 "--json", str(res), "--record"])
    assert code == 0
    printed = capsys.readouterr().out
    assert "actual true (interactions)" in printed and "baseline" in printed
    got = json.loads(res.read_text())["base"]["with TID"]
    assert got["scenarios"] == 5 and got["model"]["interactions"] == 1 and got["model"]["negatives"] == 4
    assert load_model(out).card.evaluation["suites"]["base"]["with TID"]["scenarios"] == 5

    # the decision chosen again on a validation split (here of two families), weights untouched
    again = tmp_path / "again"
    shutil.copytree(out, again)
    code = main(["train", "--isp", "sdp", "--out", str(again), "--retune", str(again), "--seeds", "2",
                 "--duration", "9", "--families", "classic,trapezoid", "--quiet", "--jobs", "1", "--no-cache",
                 "--airframe", str(ROOT / "airframes" / "qdrone-base.yaml")])
    assert code == 0
    before, after = load_model(out), load_model(again)
    w0, w1 = before.weights, after.weights
    assert all(np.array_equal(a.weight_hh, b.weight_hh) for a, b in zip(w0.layers, w1.layers, strict=True))
    assert np.array_equal(w0.out_weight, w1.out_weight) and np.array_equal(w0.dense_weight, w1.dense_weight)
    retuned = after.card.training["retuned"]
    assert retuned["validation_families"] == ["classic", "trapezoid"]
    assert retuned["before"] == {"threshold": c.threshold, "persistence_s": c.persistence_s,
                                 "force": c.force_rule.to_json() if c.force_rule else None}
    assert retuned["decision"].startswith(f"P > {after.card.threshold:g} for {after.card.persistence_s:g} s")
    assert after.card.training["command"] == c.training["command"]  # how the weights were made stays
    assert main(["train", "--isp", "syt", "--out", str(again), "--retune", str(again), "--seeds", "2",
                 "--duration", "12", "--jobs", "1", "--no-cache",
                 "--airframe", str(ROOT / "airframes" / "qdrone-base.yaml")]) == 2
    err = capsys.readouterr().err
    assert "detects sdp, not syt" in err and "simulat" not in err  # refused before simulating


def test_evaluate_refuses_a_suite_for_another_isp_and_a_bad_model(tmp_path: Path,
                                                                  capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "m"
    bad.mkdir()
    (bad / "model.json").write_text("{}")
    assert main(["evaluate", "--model", str(bad), "--suite", "base"]) == 1
    assert "model" in capsys.readouterr().err


def test_evaluation_seeds_are_never_training_seeds() -> None:
    from companion.train.evaluate import plan_suite
    from companion.train.recipes import EVAL_SEED_START

    for suite in ("base", "wind", "moving", "transfer", "syt"):
        seeds = [s for _, s, _, _ in plan_suite(suite, "sdp", 500)]
        assert min(seeds) >= EVAL_SEED_START and len(set(seeds)) == 500
    with pytest.raises(ModelError, match="CDDP"):
        plan_suite("cddp-vs-sdp", "sdp", 10)


def test_the_real_flights_load_with_their_twists() -> None:
    if not REAL.is_dir():
        pytest.skip(f"the real QDrone flights are not at {REAL}")
    recs = real_flights(REAL, BASE, 10)
    assert [r.name for r in recs] == [f"real/syt-flight{i}" for i in (1, 2, 3, 4)]
    assert [len(r.interactions) for r in recs] == [4, 3, 5, 0]
    for r in recs:
        assert np.all(np.isfinite(r.x)) and len(r.time_us) > 1000
        yaw = r.features(("yaw",))[:, 0]
        for it in r.interactions:  # a twist turns the drone by 0.2–0.5 rad
            inside = (r.time_us >= it.start_us) & (r.time_us <= it.end_us)
            assert 0.15 < np.max(np.abs(yaw[inside])) < 0.6
    assert len(real_flights(REAL, BASE, 10, exclude=["syt-flight2"])) == 3


def test_leave_one_flight_out_trains_four_models_and_scores_each_on_its_flight(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    pytest.importorskip("torch")
    if not REAL.is_dir():
        pytest.skip(f"the real QDrone flights are not at {REAL}")
    out = tmp_path / "lofo"
    code = main(["train", "--isp", "syt", "--out", str(out), "--seeds", "1", "--duration", "9",
                 "--lstm", "4", "--dense", "2", "--epochs", "1", "--quiet", "--jobs", "1", "--no-cache",
                 "--airframe", str(ROOT / "airframes" / "qdrone-base.yaml"), "--real", str(REAL),
                 "--leave-one-flight-out"])
    assert code == 0
    folders = sorted(p.name for p in out.iterdir())
    assert folders == [f"syt-flight{i}" for i in (1, 2, 3, 4)]
    for f in folders:
        card = load_model(out / f).card
        assert card.training["excluded_flights"] == [f]
        assert f"real/{f}" not in card.training["real_flights"] and len(card.training["real_flights"]) == 3
    capsys.readouterr()
    res = tmp_path / "real.json"
    code = main(["evaluate", "--suite", "real-syt", "--real", str(REAL), "--json", str(res),
                 *[a for f in folders for a in ("--model", str(out / f))]])
    assert code == 0
    got = json.loads(res.read_text())["real-syt"]
    assert [r["scenarios"] for r in got["runs"]] == [1, 1, 1, 1]
    assert got["total"]["model"]["interactions"] == 12  # 4 + 3 + 5 twists, flight 4 has none
    assert got["total"]["model"]["negatives"] == 1
    # a model folder that is not there is a clear error, not a traceback
    assert main(["evaluate", "--suite", "real-syt", "--real", str(REAL), "--model",
                 str(tmp_path / "sdp-missing")]) == 1


def test_the_recording_cache_gives_back_what_was_simulated(tmp_path: Path) -> None:
    from companion.train.data import SimJob, simulate_recordings

    jobs = [SimJob(BASE, BASE, "sdp", 3, 8.0, 10), SimJob(BASE, BASE, "push", 4, 8.0, 10)]
    first = simulate_recordings(jobs, workers=1, cache=tmp_path)
    assert len(list(tmp_path.glob("*.npz"))) == 2
    again = simulate_recordings(jobs, workers=1, cache=tmp_path)
    for a, b in zip(first, again, strict=True):
        assert a.name == b.name and a.interactions == b.interactions
        assert np.array_equal(a.x, b.x) and np.array_equal(a.time_us, b.time_us)
    # a corrupt entry is simulated again, not trusted
    victim = sorted(tmp_path.glob("*.npz"))[0]
    victim.write_bytes(b"not a cache entry")
    third = simulate_recordings(jobs, workers=1, cache=tmp_path)
    assert [np.array_equal(a.x, b.x) for a, b in zip(first, third, strict=True)] == [True, True]


def test_a_wide_gain_spreads_the_crops_log_uniformly_and_the_default_keeps_ten_percent() -> None:
    from companion.train.fit import TrainConfig, _batch

    crops = [(np.full((20, 2), 100.0, np.float32), np.zeros(20, np.float32))] * 400
    rng = np.random.default_rng(0)
    feats = ("e_z", "tilt")
    narrow = _batch(crops, 2, TrainConfig(isp="sdp", features=feats), rng)[0][:, 0, 0] / 100.0
    wide = _batch(crops, 2, TrainConfig(isp="sdp", features=feats, gain=3.0), rng)[0][:, 0, 0] / 100.0
    assert narrow.min() >= 0.9 - 1e-3 and narrow.max() <= 1.1 + 1e-3
    assert wide.min() < 0.45 and wide.max() > 2.2
    assert wide.min() >= 0.9 / 3 - 1e-3 and wide.max() <= 1.1 * 3 + 1e-3
    # log-uniform: as many crops made gentler as made stronger
    assert abs(np.mean(np.log(wide))) < 0.15


def test_validation_chooses_the_force_rule_against_the_calm_when_the_air_is_gusty() -> None:
    """Pulls in still air and gusts without pulls, a network that never fires: the plain force
    rules that find the pulls fire on the gusts, the rule against the calm does not; the decision
    chosen on validation is the one a user would want, and says so."""
    torch = pytest.importorskip("torch")
    from types import SimpleNamespace

    from companion.model import Architecture
    from companion.observer import ForceObserver
    from companion.train.cli import _decision_text, _tune_threshold
    from companion.train.net import Net

    net = Net(3, Architecture((4,), 2, 0.0))
    with torch.no_grad():
        net.out.bias.fill_(-30.0)  # P ≈ 0 whatever comes in
    feats = ("e_z", "acc_norm", "tilt")
    result = SimpleNamespace(weights=net.export(), mean=np.zeros(3), std=np.ones(3))
    cfg = SimpleNamespace(features=feats, rate_hz=100.0, isp="sdp", grace_s=0.5)
    stiff = ForceObserver.for_profile(BASE).static_n_per_m  # N per m of e_z, held
    n, col = 1400, ALL_FEATURES.index("e_z")
    t_s = np.arange(n) / 100.0
    rng = np.random.default_rng(5)
    val = []
    for k in range(6):
        x = np.zeros((n, len(ALL_FEATURES)), np.float32)
        x[:, col] = 3.5 / stiff * ((t_s > 9.0) & (t_s < 9.8))  # 3.5 N held 0.8 s, in still air
        val.append(_rec(f"pull{k}", "sdp", (Interaction("sdp", 9e6, 9.8e6, ((9e6, 9.8e6),)),), n, x=x))
        x = np.zeros((n, len(ALL_FEATURES)), np.float32)
        x[:, col] = np.repeat(rng.normal(0.0, 1.5, n // 100), 100) / stiff  # gusts: σ 1.5 N, 1 s each
        val.append(_rec(f"gust{k}", "wind", (), n, x=x))
    thr, pers, rule, table = _tune_threshold(cfg, result, val, BASE)
    assert rule is not None and rule[2] > 0.0, rule  # against the calm
    text = _decision_text(thr, pers, rule, table)
    assert "6/6 found, 0 false" in text and "the calm" in text
    plain = [r for r in table if r.get("force_n") is not None and "noise_k" not in r and r["detected"] == 6]
    assert plain and all(r["false"] > 0 for r in plain)  # each plain rule that finds them all pays
