"""The streaming detector: numpy LSTM against torch, chunks against steps, block means, resets."""

from __future__ import annotations

import itertools
from pathlib import Path

import numpy as np
import pytest

from companion.detector import Detector, Steps
from companion.lstm import StreamingLstm
from companion.model import Architecture, ModelCard, save_model, tid_signature
from companion.pipeline import FeatureBatch
from companion.profile import load_profile

torch = pytest.importorskip("torch")

from nets import saturating_net as _net  # noqa: E402
from nets import torch_p as _torch_p  # noqa: E402

from companion.train.net import Net  # noqa: E402  (needs torch)

BASE = load_profile(Path(__file__).resolve().parent.parent / "airframes" / "qdrone-base.yaml")



@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_the_numpy_step_equals_the_torch_whole_sequence_forward_pass(dtype: type) -> None:
    arch = Architecture((200, 100), 50, 0.2)  # the paper's network
    net = _net(3, arch)
    x = np.random.default_rng(1).normal(0.0, 1.5, (600, 3))
    want = _torch_p(net, x)
    lstm = StreamingLstm(net.export(), dtype=dtype)
    got = np.array([lstm.step(row) for row in x])
    assert np.max(np.abs(got - want)) < 1e-5
    assert want.std() > 0.01  # the output moves: the comparison is not between constants


def test_chunks_of_any_size_give_the_same_probabilities_as_single_steps() -> None:
    net = _net(7, Architecture((16, 8), 5, 0.0), seed=3)
    x = np.random.default_rng(2).normal(0.0, 1.0, (257, 7))
    one = StreamingLstm(net.export(), dtype=np.float64)
    steps = np.array([one.step(r) for r in x])
    chunked = StreamingLstm(net.export(), dtype=np.float64)
    cuts = [0, 1, 5, 64, 65, 200, 257]
    got = np.concatenate([chunked.run(x[a:b]) for a, b in itertools.pairwise(cuts)])
    assert np.allclose(got, steps, atol=1e-12)


def test_reset_starts_again_from_zero_state() -> None:
    net = _net(3, Architecture((8,), 4, 0.0))
    lstm = StreamingLstm(net.export(), dtype=np.float64)
    x = np.random.default_rng(4).normal(size=(50, 3))
    first = lstm.run(x)
    second = lstm.run(x)
    assert not np.allclose(first, second)  # the state carried over
    lstm.reset()
    assert np.allclose(lstm.run(x), first)


def test_a_sample_of_the_wrong_width_is_refused() -> None:
    lstm = StreamingLstm(_net(3, Architecture((4,), 2, 0.0)).export())
    with pytest.raises(ValueError, match=r"\(n, 3\)"):
        lstm.run(np.zeros((5, 2)))


def test_steps_are_block_means_however_the_samples_are_batched() -> None:
    rng = np.random.default_rng(5)
    t = np.arange(1000) * 1000.0
    x = rng.normal(size=(1000, 2))
    whole = Steps(("a", "b"), 10).push_arrays(t, x, True)
    assert len(whole) == 1 and whole[0].start
    assert np.allclose(whole[0].x, x.reshape(100, 10, 2).mean(axis=1))
    assert np.array_equal(whole[0].time_us, t[9::10])
    s = Steps(("a", "b"), 10)
    parts = []
    for a, b in ((0, 3), (3, 17), (17, 18), (18, 555), (555, 1000)):
        parts.extend(s.push_arrays(t[a:b], x[a:b], a == 0))
    assert parts[0].start and not any(p.start for p in parts[1:])
    assert np.allclose(np.vstack([p.x for p in parts]), whole[0].x)


def test_a_missing_feature_ends_the_run_and_the_next_run_starts_fresh() -> None:
    t = np.arange(100) * 1000.0
    x = np.ones((100, 1))
    x[33, 0] = np.nan
    segs = Steps(("a",), 10).push_arrays(t, x, True)
    # 0..32: three blocks, the partial fourth dropped; 34..99: six blocks, a new start
    assert [len(s.x) for s in segs] == [3, 6]
    assert segs[0].start and segs[1].start
    assert segs[1].time_us[0] == t[43]


def _model(tmp_path: Path, net: Net, features: tuple[str, ...]):  # type: ignore[no-untyped-def]
    card = ModelCard(isp="sdp", features=features, tid_rate_hz=1000.0, tid_base=BASE.name,
                     tid_hash=tid_signature(BASE, 1000.0), tid_variants={}, rate_hz=100.0,
                     architecture=net.arch, mean=(0.0,) * len(features), std=(1.0,) * len(features),
                     threshold=0.5, persistence_s=0.05, weights_sha256="0" * 64)
    return save_model(tmp_path / "m", card, net.export())


def test_the_detector_runs_batches_as_they_come_and_resets_on_a_gap(tmp_path: Path) -> None:
    feats = ("e_z", "acc_norm", "tilt")
    net = _net(3, Architecture((8,), 4, 0.0), seed=7)
    model = _model(tmp_path, net, feats)
    rng = np.random.default_rng(8)
    n = 2000
    t = 1e6 + np.arange(n) * 1000.0
    vals = {f: rng.normal(size=n) for f in feats}

    def batch(a: int, b: int, start: bool) -> FeatureBatch:
        return FeatureBatch(t[a:b], {}, {f: v[a:b] for f, v in vals.items()}, start)

    det = Detector(model)
    probs = []
    for a in range(0, n, 37):
        det.push(batch(a, min(n, a + 37), a == 0))
        probs.append(det.last_p)
    # the same steps through torch, whole sequence
    xs = np.column_stack([vals[f] for f in feats]).reshape(200, 10, 3).mean(axis=1)
    want = _torch_p(net, xs)
    assert det.last_p == pytest.approx(float(want[-1]), abs=1e-5)
    # a gap (new segment) resets: the next run equals a fresh detector's
    det.push(batch(0, 1000, True))
    fresh = Detector(model)
    fresh.push(batch(0, 1000, True))
    assert det.last_p == pytest.approx(fresh.last_p, abs=1e-7)


def test_overrides_of_the_decision_rule_take_effect(tmp_path: Path) -> None:
    net = _net(3, Architecture((4,), 2, 0.0))
    model = _model(tmp_path, net, ("e_z", "acc_norm", "tilt"))
    assert Detector(model).decision.persistence == 5  # 50 ms at 100 Hz
    d = Detector(model, threshold=0.9, persistence_s=0.2)
    assert d.decision.threshold == 0.9 and d.decision.persistence == 20


def _force_model(tmp_path: Path, force_n: float = 1.0, hold_s: float = 0.3,  # type: ignore[no-untyped-def]
                 noise_k: float = 0.0):
    from dataclasses import replace

    from companion.model import ForceRule, load_model

    net = _net(3, Architecture((4,), 2, 0.0))
    m = _model(tmp_path, net, ("e_z", "acc_norm", "tilt"))
    rule = ForceRule(force_n=force_n, hold_s=hold_s, loop=BASE.loops.altitude, mass_kg=BASE.mass_kg,
                     noise_k=noise_k)
    # the network never calls anything: P > 0.999999 is out of its reach here
    save_model(m.path, replace(m.card, force_rule=rule, threshold=1 - 1e-6), m.weights)
    return load_model(m.path)


def _e_z_run(e_z: np.ndarray) -> list[FeatureBatch]:
    n = len(e_z)
    t = 1e6 + np.arange(n) * 1000.0
    z = np.zeros(n)
    return [FeatureBatch(t[a:a + 50], {}, {"e_z": e_z[a:a + 50], "acc_norm": z[a:a + 50],
                                           "tilt": z[a:a + 50]}, a == 0) for a in range(0, n, 50)]


def test_the_force_rule_calls_a_sustained_pull_once_and_never_a_knock(tmp_path: Path) -> None:
    model = _force_model(tmp_path)
    assert model.card.force_rule is not None and model.card.force_rule.force_n == 1.0  # read back
    t = np.arange(8000) / 1000.0
    # a 2 N pull held 1.5 s on the base's static stiffness (10.6 N/m): e_z ≈ 19 cm
    pull = 0.19 * np.clip((t - 2.0) / 0.3, 0, 1) * np.clip((3.8 - t) / 0.3, 0, 1)
    det = Detector(model)
    calls = [d for b in _e_z_run(pull) for d in det.push(b)]
    assert [d.by for d in calls] == ["force"]
    assert 2.3e6 <= calls[0].time_us - 1e6 <= 2.9e6  # 0.3 s of force, after the observer's lag
    # a knock's dip: the same depth, over in 0.3 s (the loop's impulse response): no call
    knock = 0.19 * np.exp(-(((t - 2.2) / 0.08) ** 2))
    det = Detector(model)
    assert [d for b in _e_z_run(knock) for d in det.push(b)] == []


def test_the_force_rule_against_the_calm_ignores_a_steady_sag_and_calls_the_pull(tmp_path: Path) -> None:
    model = _force_model(tmp_path, force_n=1.5, noise_k=4.0)
    assert model.card.force_rule is not None and model.card.force_rule.noise_k == 4.0  # read back
    t = np.arange(14000) / 1000.0
    # hovering 15 cm low all along (1.6 N: a payload heavier than the profile), then a 2 N pull
    # held 1.2 s after 9 s: the plain rule would call the sag; this one calls the pull alone
    e_z = 0.15 + 0.19 * np.clip((t - 9.0) / 0.3, 0, 1) * np.clip((10.5 - t) / 0.3, 0, 1)
    det = Detector(model)
    calls = [d for b in _e_z_run(e_z) for d in det.push(b)]
    assert [d.by for d in calls] == ["force"]
    assert 9.3e6 <= calls[0].time_us - 1e6 <= 9.9e6
    plain = Detector(_force_model(tmp_path / "plain", force_n=1.5))
    assert next(d for b in _e_z_run(e_z) for d in plain.push(b)).time_us - 1e6 < 1e6  # the sag, at once


def test_one_pull_is_called_once_by_either_half() -> None:
    from companion.detector import Detection, merge_calls

    calls = [Detection(1.0e6, 0.99), Detection(1.4e6, 0.3, "force"), Detection(5.0e6, 0.2, "force")]
    kept, last = merge_calls(calls)
    assert [(d.time_us, d.by) for d in kept] == [(1.0e6, "network"), (5.0e6, "force")]
    # carried over to the next batch: the network's call 1 s after the force's is the same pull
    kept, _ = merge_calls([Detection(6.0e6, 0.99)], last)
    assert kept == []


def test_a_malformed_force_rule_is_refused_by_name(tmp_path: Path) -> None:
    import json

    from companion.errors import ModelError
    from companion.model import load_model

    model = _force_model(tmp_path)
    card_file = Path(model.path) / "model.json"
    card = json.loads(card_file.read_text())
    card["decision"]["force"]["hold_s"] = -1
    card_file.write_text(json.dumps(card))
    with pytest.raises(ModelError, match=r"decision\.force\.hold_s"):
        load_model(model.path)
    card["decision"]["force"]["hold_s"] = 0.3
    card["decision"]["force"]["noise_k"] = "4"
    card_file.write_text(json.dumps(card))
    with pytest.raises(ModelError, match=r"decision\.force\.noise_k"):
        load_model(model.path)
    del card["decision"]["force"]["noise_k"]
    del card["decision"]["force"]["loop"]["K_c"]
    card_file.write_text(json.dumps(card))
    with pytest.raises(ModelError, match="K_c"):
        load_model(model.path)


def _force_input_model(tmp_path: Path):  # type: ignore[no-untyped-def]
    from dataclasses import replace

    from companion.model import ObserverSpec, load_model

    # acc_norm is known from the hover on, as the recording's steps are: the two start together
    feats = ("e_z", "acc_norm", "force_z")
    net = _net(3, Architecture((8,), 4, 0.0), seed=11)
    m = _model(tmp_path, net, ("e_z", "acc_norm", "tilt"))
    card = replace(m.card, features=feats, mean=(0.01, 0.6, 0.1), std=(0.05, 0.8, 0.5),
                   observer=ObserverSpec(BASE.loops.altitude, BASE.mass_kg))
    save_model(m.path, card, m.weights)
    return load_model(m.path), net


def test_the_force_input_is_observed_the_same_in_training_and_in_service(tmp_path: Path) -> None:
    from companion.messages import Received
    from companion.pipeline import FeaturePipeline
    from companion.sim.scenarios import simulate
    from companion.train.data import SimJob, simulate_one

    model, net = _force_input_model(tmp_path)
    assert model.card.tid_inputs == ("e_z", "acc_norm")  # the force comes from e_z, not the TID
    rec = simulate_one(SimJob(BASE, BASE, "sdp", 3, 8.0, 10))
    force = rec.features(("force_z",))[:, 0]
    # a person's pull of 1-3 N shows in newtons (the hover itself: a few hundredths)
    assert force.max() > 0.8 and np.median(np.abs(force[:100])) < 0.1
    # the service: the same scenario's messages through the pipeline and the streaming detector
    r = simulate(BASE, "sdp", 3, duration_s=8.0)
    det = Detector(model)
    det.trace = []
    for batches in FeaturePipeline(BASE, BASE).stream(Received(1, 1, m) for _, m in r.messages):
        for b in batches:
            det.push(b)
    t = np.concatenate([tt for tt, _ in det.trace])
    p = np.concatenate([pp for _, pp in det.trace])
    # training: the recording's columns, normalised as the card says, through torch
    x = (rec.features(model.card.features) - np.asarray(model.card.mean)) / np.asarray(model.card.std)
    want = _torch_p(net, x)
    common, i, j = np.intersect1d(t, rec.time_us, return_indices=True)
    assert len(common) > 0.9 * len(rec.time_us)
    assert np.max(np.abs(p[i] - want[j])) < 1e-4
    assert want.std() > 0.01


def test_a_force_input_without_its_observer_is_refused_by_name(tmp_path: Path) -> None:
    import json

    from companion.errors import ModelError
    from companion.model import load_model

    model, _ = _force_input_model(tmp_path)
    card_file = Path(model.path) / "model.json"
    card = json.loads(card_file.read_text())
    del card["observer"]["loop"]["T_p"]
    card_file.write_text(json.dumps(card))
    with pytest.raises(ModelError, match=r"observer\.loop"):
        load_model(model.path)
    del card["observer"]
    card_file.write_text(json.dumps(card))
    with pytest.raises(ModelError, match="observer"):
        load_model(model.path)
