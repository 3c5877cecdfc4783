"""Detector model folders: round trip, and every way a folder can be wrong is a ModelError."""

from __future__ import annotations

import json
import pickle
import shutil
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from safetensors import safe_open
from safetensors.numpy import save_file

from companion.errors import ModelError
from companion.lstm import LayerWeights, NetworkWeights
from companion.model import (
    CARD_FILE,
    WEIGHTS_FILE,
    Architecture,
    Model,
    ModelCard,
    load_model,
    save_model,
    tensor_hash,
    tid_signature,
)
from companion.profile import Profile, load_profile

AIRFRAMES = Path(__file__).resolve().parent.parent / "airframes"
BASE = load_profile(AIRFRAMES / "qdrone-base.yaml")
HEXA = load_profile(AIRFRAMES / "f550-hexa.yaml")
FEATS = ("e_z", "acc_norm", "tilt")
ARCH = Architecture(lstm=(8, 4), dense=5, dropout=0.0)


def _tensors(lstm: tuple[int, ...] = ARCH.lstm, dense: int = ARCH.dense, n_in: int = len(FEATS),
             seed: int = 0) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)

    def r(*shape: int) -> np.ndarray:
        return rng.normal(scale=0.3, size=shape).astype(np.float32)

    t: dict[str, np.ndarray] = {}
    for i, h in enumerate(lstm):
        t[f"lstm.{i}.weight_ih"] = r(4 * h, n_in)
        t[f"lstm.{i}.weight_hh"] = r(4 * h, h)
        t[f"lstm.{i}.bias"] = r(4 * h)
        n_in = h
    t["dense.weight"] = r(dense, n_in)
    t["dense.bias"] = r(dense)
    t["out.weight"] = r(1, dense)
    t["out.bias"] = r(1)
    return t


def _network(t: dict[str, np.ndarray]) -> NetworkWeights:
    n = len({k.split(".")[1] for k in t if k.startswith("lstm.")})
    layers = tuple(LayerWeights(t[f"lstm.{i}.weight_ih"], t[f"lstm.{i}.weight_hh"], t[f"lstm.{i}.bias"])
                   for i in range(n))
    return NetworkWeights(layers, t["dense.weight"], t["dense.bias"], t["out.weight"], t["out.bias"])


def _card(**changes: Any) -> ModelCard:
    card = ModelCard(
        isp="sdp", features=FEATS, tid_rate_hz=1000.0, tid_base=BASE.name,
        tid_hash=tid_signature(BASE, 1000.0), tid_variants={}, rate_hz=100.0, architecture=ARCH,
        mean=(0.0, 9.8, 0.01), std=(0.5, 1.2, 0.02), threshold=0.5, persistence_s=0.05,
        weights_sha256="0" * 64, training={"data": "synthetic", "epochs": 1},
        evaluation={"f1": 0.9})
    return replace(card, **changes)


@pytest.fixture
def tensors() -> dict[str, np.ndarray]:
    return _tensors()


@pytest.fixture
def folder(tmp_path: Path, tensors: dict[str, np.ndarray]) -> Path:
    out = tmp_path / "m"
    save_model(out, _card(), _network(tensors))
    return out


def _read_card(folder: Path) -> dict[str, Any]:
    d: dict[str, Any] = json.loads((folder / CARD_FILE).read_text(encoding="utf-8"))
    return d


def _write_card(folder: Path, d: object) -> None:
    (folder / CARD_FILE).write_text(json.dumps(d, indent=1) + "\n", encoding="utf-8")


def _read_weights(w: Path) -> tuple[dict[str, str], dict[str, np.ndarray]]:
    with safe_open(str(w), framework="numpy") as f:
        return f.metadata(), {k: f.get_tensor(k) for k in f.keys()}  # noqa: SIM118 (not a dict)


def _weights_equal(a: NetworkWeights, b: NetworkWeights) -> bool:
    def arrays(w: NetworkWeights) -> list[np.ndarray]:
        out = [x for lw in w.layers for x in (lw.weight_ih, lw.weight_hh, lw.bias)]
        return [*out, w.dense_weight, w.dense_bias, w.out_weight, w.out_bias]

    return len(a.layers) == len(b.layers) and all(
        x.dtype == y.dtype and x.shape == y.shape and np.array_equal(x, y)
        for x, y in zip(arrays(a), arrays(b), strict=True))


# --------------------------------------------------------------------------------------------
# Round trip


def test_saved_model_loads_back_with_the_same_card_and_exact_weights(
        folder: Path, tensors: dict[str, np.ndarray]) -> None:
    assert sorted(p.name for p in folder.iterdir()) == sorted([CARD_FILE, WEIGHTS_FILE])
    assert (CARD_FILE, WEIGHTS_FILE) == ("model.json", "weights.safetensors")
    m = load_model(folder)
    assert isinstance(m, Model)
    assert m.card == _card(weights_sha256=tensor_hash(tensors))
    assert m.card.persistence_steps == 5 and m.card.decimation == 10
    assert m.weights.layers[0].weight_ih.dtype == np.float32
    assert _weights_equal(m.weights, _network(tensors))


def test_save_model_returns_the_model_it_wrote(tmp_path: Path, tensors: dict[str, np.ndarray]) -> None:
    saved = save_model(tmp_path / "m", _card(), _network(tensors))
    loaded = load_model(tmp_path / "m")
    assert saved.card == loaded.card
    assert _weights_equal(saved.weights, loaded.weights)


def test_loading_twice_gives_equal_weights(folder: Path) -> None:
    a, b = load_model(folder), load_model(folder)
    assert a.card == b.card
    assert _weights_equal(a.weights, b.weights)


def test_saving_again_over_a_model_replaces_it(tmp_path: Path) -> None:
    out = tmp_path / "m"
    save_model(out, _card(), _network(_tensors(seed=1)))
    save_model(out, _card(threshold=0.7), _network(_tensors(seed=2)))
    m = load_model(out)
    assert m.card.threshold == 0.7
    assert _weights_equal(m.weights, _network(_tensors(seed=2)))
    assert sorted(p.name for p in out.iterdir()) == sorted([CARD_FILE, WEIGHTS_FILE])


# --------------------------------------------------------------------------------------------
# The weights file


@pytest.mark.parametrize("keep", [0.0, 0.001, 0.5, 0.999], ids=["empty", "8-bytes", "half", "one-short"])
def test_truncated_weights_file_is_a_model_error(folder: Path, keep: float) -> None:
    w = folder / WEIGHTS_FILE
    data = w.read_bytes()
    n = max(int(len(data) * keep), 8) if keep else 0
    assert n < len(data)
    w.write_bytes(data[:n])
    with pytest.raises(ModelError, match="not a readable safetensors file"):
        load_model(folder)


class _Payload:
    """Unpickling this touches ``path``: the proof that a pickle would run code."""

    def __init__(self, path: Path) -> None:
        self.path = path

    def __reduce__(self) -> tuple[Any, tuple[Any, ...]]:
        return (Path.touch, (self.path,))


def test_pickle_in_place_of_the_weights_is_a_model_error(folder: Path) -> None:
    (folder / WEIGHTS_FILE).write_bytes(pickle.dumps({"a": 1}))
    with pytest.raises(ModelError, match="not a readable safetensors file"):
        load_model(folder)


@pytest.mark.parametrize("protocol", [0, 2, pickle.HIGHEST_PROTOCOL])
def test_malicious_pickle_in_place_of_the_weights_runs_nothing(folder: Path, tmp_path: Path,
                                                               protocol: int) -> None:
    # the payload is live: unpickling it elsewhere does create its file
    control = tmp_path / "CONTROL"
    pickle.loads(pickle.dumps(_Payload(control), protocol=protocol))
    assert control.exists()

    sentinel = tmp_path / "SENTINEL"
    (folder / WEIGHTS_FILE).write_bytes(pickle.dumps(_Payload(sentinel), protocol=protocol))
    with pytest.raises(ModelError, match="not a readable safetensors file"):
        load_model(folder)
    assert not sentinel.exists()


def test_changed_tensor_bytes_in_a_valid_file_are_a_model_error(folder: Path) -> None:
    w = folder / WEIGHTS_FILE
    meta, t = _read_weights(w)
    t["dense.bias"] = t["dense.bias"].copy()
    t["dense.bias"][0] = np.nextafter(t["dense.bias"][0], np.float32(np.inf))
    save_file(t, str(w), metadata=meta)
    with pytest.raises(ModelError, match="weights were changed"):
        load_model(folder)


def test_weights_without_the_format_metadata_are_a_model_error(folder: Path) -> None:
    w = folder / WEIGHTS_FILE
    _, t = _read_weights(w)
    save_file(t, str(w))
    with pytest.raises(ModelError, match="metadata format None"):
        load_model(folder)


def test_tensor_of_the_wrong_shape_is_a_model_error(tmp_path: Path) -> None:
    # the card says LSTM (8, 4); the weights are an (8, 3) network
    with pytest.raises(ModelError, match=r"tensor lstm\.1\.weight_ih has shape \(12, 8\).*needs \(16, 8\)"):
        save_model(tmp_path / "m", _card(), _network(_tensors(lstm=(8, 3))))


def test_missing_layer_is_a_model_error(tmp_path: Path) -> None:
    # the card says two LSTM layers; the weights have one
    with pytest.raises(ModelError, match=r"do not match the card's architecture: missing \['lstm\.1\."):
        save_model(tmp_path / "m", _card(), _network(_tensors(lstm=(8,), dense=5)))


def test_weights_for_another_feature_count_are_a_model_error(tmp_path: Path) -> None:
    with pytest.raises(ModelError, match=r"lstm\.0\.weight_ih has shape \(32, 2\)"):
        save_model(tmp_path / "m", _card(), _network(_tensors(n_in=2)))


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_weight_is_a_model_error(tmp_path: Path, bad: float) -> None:
    t = _tensors()
    t["lstm.1.weight_hh"][3, 2] = bad
    with pytest.raises(ModelError, match=r"tensor lstm\.1\.weight_hh has non-finite values"):
        save_model(tmp_path / "m", _card(), _network(t))


# --------------------------------------------------------------------------------------------
# The card


def test_edited_card_is_a_model_error(folder: Path) -> None:
    d = _read_card(folder)
    assert d["decision"]["threshold"] == 0.5
    d["decision"]["threshold"] = 0.4
    _write_card(folder, d)
    with pytest.raises(ModelError, match="edited") as e:
        load_model(folder)
    assert e.value.path.endswith(CARD_FILE)


def test_card_reformatted_but_unchanged_still_loads(folder: Path) -> None:
    # the card's hash is over its content, not its layout
    (folder / CARD_FILE).write_text(json.dumps(_read_card(folder)), encoding="utf-8")
    assert load_model(folder).card.threshold == 0.5


def test_card_of_another_model_is_a_model_error(tmp_path: Path) -> None:
    a = save_model(tmp_path / "a", _card(), _network(_tensors(seed=1)))
    save_model(tmp_path / "b", _card(), _network(_tensors(seed=2)))
    shutil.copy(Path(a.path) / CARD_FILE, tmp_path / "b" / CARD_FILE)
    with pytest.raises(ModelError, match="belongs to another model"):
        load_model(tmp_path / "b")


@pytest.mark.parametrize("text", [b"", b"{not json", b"\xff\xfe{}", b"{\"format\": "])
def test_card_that_is_not_json_is_a_model_error(folder: Path, text: bytes) -> None:
    (folder / CARD_FILE).write_bytes(text)
    with pytest.raises(ModelError, match="not valid UTF-8 JSON"):
        load_model(folder)


def test_card_that_is_not_an_object_is_a_model_error(folder: Path) -> None:
    _write_card(folder, [1, 2, 3])
    with pytest.raises(ModelError, match=r"\(card\): expected an object, got list"):
        load_model(folder)


def test_card_with_an_unknown_key_is_a_model_error(folder: Path) -> None:
    d = _read_card(folder)
    d["colour"] = "red"
    _write_card(folder, d)
    with pytest.raises(ModelError, match=r"unknown key\(s\) \['colour'\]"):
        load_model(folder)


def test_card_with_an_unknown_nested_key_is_a_model_error(folder: Path) -> None:
    d = _read_card(folder)
    d["decision"]["hysteresis"] = 0.1
    _write_card(folder, d)
    with pytest.raises(ModelError, match=r"decision: unknown key\(s\) \['hysteresis'\]"):
        load_model(folder)


@pytest.mark.parametrize(("section", "key"), [(None, "evaluation"), (None, "tid"), ("tid", "hash"),
                                              ("normalisation", "std")])
def test_card_missing_a_key_is_a_model_error(folder: Path, section: str | None, key: str) -> None:
    d = _read_card(folder)
    del (d if section is None else d[section])[key]
    _write_card(folder, d)
    with pytest.raises(ModelError, match=rf"missing key\(s\) \['{key}'\]"):
        load_model(folder)


def test_card_naming_a_feature_that_does_not_exist_is_a_model_error(folder: Path) -> None:
    d = _read_card(folder)
    d["features"] = ["e_z", "acc_norm", "altitude"]
    _write_card(folder, d)
    with pytest.raises(ModelError, match="unknown feature 'altitude'"):
        load_model(folder)


def test_card_listing_a_feature_twice_is_a_model_error(folder: Path) -> None:
    d = _read_card(folder)
    d["features"] = ["e_z", "acc_norm", "e_z"]
    _write_card(folder, d)
    with pytest.raises(ModelError, match="listed twice"):
        load_model(folder)


@pytest.mark.parametrize("key", ["mean", "std"])
def test_normalisation_of_the_wrong_length_is_a_model_error(folder: Path, key: str) -> None:
    d = _read_card(folder)
    d["normalisation"][key] = d["normalisation"][key][:2]
    _write_card(folder, d)
    with pytest.raises(ModelError, match=rf"normalisation\.{key}: expected a list of 3 numbers"):
        load_model(folder)


@pytest.mark.parametrize("value", [-0.5, 0.0])
def test_non_positive_std_is_a_model_error(folder: Path, value: float) -> None:
    d = _read_card(folder)
    d["normalisation"]["std"][1] = value
    _write_card(folder, d)
    with pytest.raises(ModelError, match=r"normalisation\.std: expected positive values"):
        load_model(folder)


@pytest.mark.parametrize(("section", "key", "value", "phrase"), [
    ("decision", "threshold", 1.0, r"decision\.threshold: 1\.0 is out of range"),
    ("decision", "threshold", True, r"decision\.threshold: expected a finite number"),
    ("decision", "persistence_s", "0.05", r"decision\.persistence_s: expected a finite number"),
    (None, "rate_hz", 300.0, r"rate_hz: 300 Hz does not divide the TID rate 1000 Hz"),
    (None, "isp", "xyz", r"isp: 'xyz'; expected one of sdp, cddp, syt"),
    (None, "version", 2, r"version: 2; this code reads version 1"),
    ("tid", "hash", "abc", r"tid\.hash: expected a sha256 hex digest"),
])
def test_card_value_out_of_range_is_a_model_error(folder: Path, section: str | None, key: str,
                                                  value: object, phrase: str) -> None:
    d = _read_card(folder)
    (d if section is None else d[section])[key] = value
    _write_card(folder, d)
    with pytest.raises(ModelError, match=phrase):
        load_model(folder)


def test_nan_in_the_card_is_a_model_error(folder: Path) -> None:
    # Python's json reads NaN; the card must not
    text = (folder / CARD_FILE).read_text(encoding="utf-8")
    (folder / CARD_FILE).write_text(text.replace('"threshold": 0.5', '"threshold": NaN'), encoding="utf-8")
    with pytest.raises(ModelError, match=r"decision\.threshold: expected a finite number, got nan"):
        load_model(folder)


# --------------------------------------------------------------------------------------------
# The folder


def test_missing_model_folder_is_a_model_error(tmp_path: Path) -> None:
    with pytest.raises(ModelError, match="no such model folder"):
        load_model(tmp_path / "nowhere")


def test_file_instead_of_a_folder_is_a_model_error(folder: Path) -> None:
    with pytest.raises(ModelError, match="is a file; expected a model folder"):
        load_model(folder / WEIGHTS_FILE)


def test_missing_weights_file_is_a_model_error(folder: Path) -> None:
    (folder / WEIGHTS_FILE).unlink()
    with pytest.raises(ModelError, match="has no weights file"):
        load_model(folder)


def test_missing_card_is_a_model_error(folder: Path) -> None:
    (folder / CARD_FILE).unlink()
    with pytest.raises(ModelError, match="cannot read the model card"):
        load_model(folder)


# --------------------------------------------------------------------------------------------
# check_tid, check_features


def _profile_with(tmp_path: Path, old: str, new: str) -> Profile:
    text = (AIRFRAMES / "qdrone-base.yaml").read_text(encoding="utf-8")
    assert old in text
    p = tmp_path / "qdrone-base.yaml"
    p.write_text(text.replace(old, new, 1), encoding="utf-8")
    return load_profile(p)


def test_check_tid_passes_for_the_base_it_was_trained_with(folder: Path) -> None:
    m = load_model(folder)
    m.check_tid(BASE)
    m.check_tid(BASE, 1000.0)
    m.check_tid(load_profile(AIRFRAMES / "qdrone-base.yaml"), 1000.0, {})


def test_check_tid_refuses_another_base_naming_it(folder: Path) -> None:
    with pytest.raises(ModelError, match=r"base profile 'f550-hexa' .* is not the 'qdrone-base'"):
        load_model(folder).check_tid(HEXA)


def test_check_tid_refuses_another_tid_rate(folder: Path) -> None:
    with pytest.raises(ModelError, match="trained at a TID rate of 1000 Hz; the pipeline runs at 500 Hz"):
        load_model(folder).check_tid(BASE, 500.0)


@pytest.mark.parametrize(("old", "new"), [
    ("K_c: 75.0,", "K_c: 75.001,"),
    ("mass_kg: 1.0", "mass_kg: 1.01"),
    ("spin: [ccw, cw, cw, ccw]", "spin: [cw, ccw, ccw, cw]"),
])
def test_check_tid_refuses_a_base_of_the_same_name_with_other_parameters(
        folder: Path, tmp_path: Path, old: str, new: str) -> None:
    changed = _profile_with(tmp_path, old, new)
    assert changed.name == BASE.name
    with pytest.raises(ModelError, match=r"'qdrone-base' .* has other loop, motor or TID parameters"):
        load_model(folder).check_tid(changed)


def test_check_tid_ignores_what_does_not_define_the_transform(folder: Path, tmp_path: Path) -> None:
    # the hold time is not part of the TID
    load_model(folder).check_tid(_profile_with(tmp_path, "time_s: 3.0", "time_s: 5.0"))


def test_check_tid_refuses_other_feature_variants(folder: Path) -> None:
    from companion.tid import VARIANTS, TidTransform

    default = TidTransform(BASE, BASE, 1000.0, {}).variants["e_z"]
    other = next(v for v in VARIANTS if v != default)
    with pytest.raises(ModelError, match="other loop, motor or TID parameters"):
        load_model(folder).check_tid(BASE, 1000.0, {"e_z": other})


def test_check_features_passes_when_all_are_available(folder: Path) -> None:
    m = load_model(folder)
    m.check_features({"e_z", "acc_norm", "tilt", "yaw"})
    m.check_features({"e_z": 0, "acc_norm": 1, "tilt": 2})


def test_check_features_names_the_missing_feature(folder: Path) -> None:
    with pytest.raises(ModelError, match=r"needs feature\(s\) acc_norm that the pipeline does not provide"):
        load_model(folder).check_features({"e_z", "tilt", "yaw"})


def test_deeply_nested_card_is_a_model_error(folder: Path) -> None:
    (folder / CARD_FILE).write_text("[" * 200_000, encoding="utf-8")
    with pytest.raises(ModelError, match="nested too deeply"):
        load_model(folder)


def test_saving_a_bad_model_over_a_good_one_leaves_the_good_one(folder: Path) -> None:
    good = load_model(folder)
    w = good.weights
    bad = type(w)(w.layers, np.full_like(w.dense_weight, np.nan), w.dense_bias, w.out_weight, w.out_bias)
    with pytest.raises(ModelError, match="non-finite"):
        save_model(folder, good.card, bad)
    assert load_model(folder).card == good.card
