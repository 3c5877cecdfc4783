"""Detector model folders: the model card (``model.json``) and the weights (safetensors).

A model is a folder::

    models/sdp/
      model.json            the model card: what the model is, how it was made, how it scored
      weights.safetensors   the network's tensors (no pickle: loading executes nothing)

The card says everything the runtime needs to use the weights the way they were trained:
the ISP, the features in order, the TID (rate, base profile name and a hash of every
parameter that defines the transform, see :func:`tid_signature`), the detector's step rate
(the TID samples are averaged in blocks down to it), the normalisation, the decision rule,
the architecture; and how it was made: the training data, the command, the code revision, the
evaluation figures.

Integrity: the card records a hash of the tensors (names, dtypes, shapes, bytes), and the
weights file's metadata records a hash of the card. :func:`load_model` checks both, the
tensor shapes against the architecture and every value for finiteness: a truncated or edited
file, a card from another model, a pickle in place of the weights, are each a
:class:`ModelError` that says which. :meth:`Model.check_tid` refuses a model trained for
another TID base or rate, and :meth:`Model.check_features` one whose features a pipeline does
not provide.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from companion.errors import ModelError
from companion.lstm import LayerWeights, NetworkWeights
from companion.observer import FORCE_FEATURE
from companion.profile import Loop, Profile
from companion.tid import FEATURES, TidTransform, Variant

__all__ = [
    "CARD_FILE",
    "FORMAT",
    "FORMAT_VERSION",
    "ISPS",
    "WEIGHTS_FILE",
    "Architecture",
    "ForceRule",
    "Model",
    "ModelCard",
    "ObserverSpec",
    "load_model",
    "save_model",
    "tensor_hash",
    "tid_signature",
]

FORMAT = "companion-detector"
FORMAT_VERSION = 1
CARD_FILE = "model.json"
WEIGHTS_FILE = "weights.safetensors"
ISPS = ("sdp", "cddp", "syt")
_MAX_CARD_BYTES = 4_000_000
_MAX_UNITS = 4096


@dataclass(frozen=True, slots=True)
class Architecture:
    """LSTM layer sizes, the dense layer's size, dropout (training only)."""

    lstm: tuple[int, ...] = (200, 100)
    dense: int = 50
    dropout: float = 0.2


@dataclass(frozen=True, slots=True)
class ForceRule:
    """The decision's physical half (:mod:`companion.observer`): a pull is also called when the
    force observed through the base's altitude ``loop`` (a PD loop, a vehicle of ``mass_kg``) has
    stayed at or above ``force_n`` newtons downward for ``hold_s``; with ``noise_k`` > 0, above
    the recent calm, and by ``noise_k`` times its spread at least
    (:class:`~companion.observer.SustainedForce`)."""

    force_n: float
    hold_s: float
    loop: Loop
    mass_kg: float
    noise_k: float = 0.0

    def to_json(self) -> dict[str, Any]:
        calm = {"noise_k": self.noise_k} if self.noise_k > 0.0 else {}
        return {"force_n": self.force_n, "hold_s": self.hold_s, **calm, "mass_kg": self.mass_kg,
                "loop": _loop_json(self.loop)}


@dataclass(frozen=True, slots=True)
class ObserverSpec:
    """The force observer a model's ``force_z`` input is made by (:mod:`companion.observer`): the
    base's altitude ``loop`` (a PD loop) and mass, run on the detector's e_z steps."""

    loop: Loop
    mass_kg: float

    def to_json(self) -> dict[str, Any]:
        return {"mass_kg": self.mass_kg, "loop": _loop_json(self.loop)}


def _loop_json(lp: Loop) -> dict[str, float]:
    return {"K_c": lp.K_c, "K_d": lp.K_d, "K_eq": lp.K_eq, "T_p": lp.T_p, "T_1": lp.T_1, "tau": lp.tau}


@dataclass(frozen=True, slots=True)
class ModelCard:
    """Everything ``model.json`` holds (see the module docstring)."""

    isp: str
    features: tuple[str, ...]
    tid_rate_hz: float
    tid_base: str
    tid_hash: str
    tid_variants: dict[str, str]
    rate_hz: float
    architecture: Architecture
    mean: tuple[float, ...]
    std: tuple[float, ...]
    threshold: float
    persistence_s: float
    weights_sha256: str
    training: dict[str, Any] = field(default_factory=dict)
    evaluation: dict[str, Any] = field(default_factory=dict)
    #: the observed force's rule OR'd with the network's decision (None: the network alone)
    force_rule: ForceRule | None = None
    #: what makes the ``force_z`` input (None: the model has none)
    observer: ObserverSpec | None = None

    @property
    def tid_inputs(self) -> tuple[str, ...]:
        """The TID features the detector's steps are made of: the network's own, ``force_z``
        replaced by the e_z it is observed from (and e_z added for the force rule)."""
        names = [f for f in self.features if f != FORCE_FEATURE]
        if (FORCE_FEATURE in self.features or self.force_rule is not None) and "e_z" not in names:
            names.append("e_z")
        return tuple(names)

    @property
    def decimation(self) -> int:
        """TID samples per detector step."""
        return round(self.tid_rate_hz / self.rate_hz)

    @property
    def persistence_steps(self) -> int:
        """The persistence time in detector steps (at least one)."""
        return max(1, round(self.persistence_s * self.rate_hz))

    def to_json(self) -> dict[str, Any]:
        d = asdict(self)
        decision: dict[str, Any] = {"threshold": self.threshold, "persistence_s": self.persistence_s}
        if self.force_rule is not None:
            decision["force"] = self.force_rule.to_json()
        arch = d.pop("architecture")
        arch["lstm"] = list(arch["lstm"])
        extra = {} if self.observer is None else {"observer": self.observer.to_json()}
        return {
            "format": FORMAT,
            "version": FORMAT_VERSION,
            "isp": self.isp,
            "features": list(self.features),
            "tid": {"rate_hz": self.tid_rate_hz, "base": self.tid_base, "hash": self.tid_hash,
                    "variants": dict(self.tid_variants)},
            "rate_hz": self.rate_hz,
            "architecture": arch,
            "normalisation": {"mean": list(self.mean), "std": list(self.std)},
            "decision": decision,
            "weights": {"file": WEIGHTS_FILE, "sha256": self.weights_sha256},
            "training": self.training,
            "evaluation": self.evaluation,
            **extra,
        }


@dataclass(frozen=True, slots=True)
class Model:
    """A loaded, checked model: its card and its weights (float32, as stored)."""

    path: str
    card: ModelCard
    weights: NetworkWeights

    def check_tid(self, base: Profile, rate_hz: float | None = None,
                  variants: Mapping[str, Variant] | None = None) -> None:
        """:class:`ModelError` unless the model was trained in the TID that ``base`` (at
        ``rate_hz``, with ``variants``; default: the card's) defines."""
        c = self.card
        rate = c.tid_rate_hz if rate_hz is None else rate_hz
        if not math.isclose(rate, c.tid_rate_hz):
            raise ModelError(self.path, f"trained at a TID rate of {c.tid_rate_hz:g} Hz; "
                                        f"the pipeline runs at {rate:g} Hz")
        v = dict(c.tid_variants) if variants is None else dict(variants)
        got = tid_signature(base, rate, v)  # type: ignore[arg-type]
        if got != c.tid_hash:
            why = (f"base profile {base.name!r} ({base.path}) is not the {c.tid_base!r} it was "
                   "trained for" if base.name != c.tid_base else
                   f"base profile {base.name!r} ({base.path}) has other loop, motor or TID "
                   "parameters than the ones it was trained with")
            raise ModelError(self.path, f"trained for another TID: {why} (TID hash {got[:12]}…, "
                                        f"card says {c.tid_hash[:12]}…)")

    def check_features(self, available: set[str] | frozenset[str] | Mapping[str, Any]) -> None:
        """:class:`ModelError` naming the features the model needs that are not available."""
        missing = [f for f in self.card.tid_inputs if f not in available]
        if missing:
            raise ModelError(self.path, f"needs feature(s) {', '.join(missing)} that the pipeline "
                                        f"does not provide (it has {', '.join(sorted(available))})")


def tid_signature(base: Profile, rate_hz: float, variants: Mapping[str, Variant] | None = None) -> str:
    """sha256 of everything that defines the TID: the base's loops, mass and motors, the rate,
    the variant of every feature (defaults filled in) and the derivative choice."""
    t = TidTransform(base, base, rate_hz, dict(variants or {}))
    loops: dict[str, dict[str, object]] = {
        n: {k: float(getattr(getattr(base.loops, n), k))
            for k in ("K_c", "K_d", "K_eq", "T_p", "T_1", "tau", "inertia")}
        for n in ("altitude", "tilt", "yaw")}
    for n, d in loops.items():  # a cascade base (PD bases keep the signatures they had)
        c = getattr(base.loops, n).controller
        if c is not None:
            d["controller"] = asdict(c)
    m = base.motors
    text = json.dumps({
        "loops": loops, "mass_kg": float(base.mass_kg),
        "motors": {"spin": list(m.spin), "pwm_min": float(m.pwm_min), "pwm_max": float(m.pwm_max)},
        "rate_hz": float(rate_hz), "variants": dict(sorted(t.variants.items())),
        "measured_derivatives": dict(sorted(t.measured_derivatives.items())),
        "pade_order": t.pade_order,
    }, sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()


def tensor_hash(tensors: Mapping[str, NDArray[Any]]) -> str:
    """sha256 over the tensors' names, dtypes, shapes and bytes, in name order."""
    h = hashlib.sha256()
    for name in sorted(tensors):
        a = np.ascontiguousarray(tensors[name])
        h.update(f"{name}|{a.dtype.str}|{a.shape}|".encode())
        h.update(a.tobytes())
    return h.hexdigest()


def _card_hash(card_json: Mapping[str, Any]) -> str:
    return hashlib.sha256(json.dumps(card_json, sort_keys=True).encode()).hexdigest()


def weights_to_tensors(w: NetworkWeights) -> dict[str, NDArray[np.float32]]:
    out: dict[str, NDArray[np.float32]] = {}
    for i, lw in enumerate(w.layers):
        out[f"lstm.{i}.weight_ih"] = np.asarray(lw.weight_ih, np.float32)
        out[f"lstm.{i}.weight_hh"] = np.asarray(lw.weight_hh, np.float32)
        out[f"lstm.{i}.bias"] = np.asarray(lw.bias, np.float32)
    out["dense.weight"] = np.asarray(w.dense_weight, np.float32)
    out["dense.bias"] = np.asarray(w.dense_bias, np.float32)
    out["out.weight"] = np.asarray(w.out_weight, np.float32)
    out["out.bias"] = np.asarray(w.out_bias, np.float32)
    return out


def save_model(folder: str | Path, card: ModelCard, weights: NetworkWeights) -> Model:
    """Write a model folder and load it back, checked.

    The card and the tensors are checked before anything is written; each file is written
    beside its final name and renamed over it (the weights first: a crash between the two
    renames leaves a folder that :func:`load_model` refuses as mismatched, never a mixed model
    that loads)."""
    from safetensors.numpy import save_file

    out = Path(folder)
    tensors = weights_to_tensors(weights)
    card = _replace_hash(card, tensor_hash(tensors))
    card_json = card.to_json()
    # check both before anything on disk is touched: a bad model never replaces a good one
    _network(out / WEIGHTS_FILE, _parse_card(out / CARD_FILE, json.loads(json.dumps(card_json))), tensors)
    try:
        out.mkdir(parents=True, exist_ok=True)
        tmp_w, tmp_c = out / (WEIGHTS_FILE + ".tmp"), out / (CARD_FILE + ".tmp")
        save_file(tensors, str(tmp_w), metadata={"format": FORMAT, "card_sha256": _card_hash(card_json)})
        tmp_c.write_text(json.dumps(card_json, indent=1) + "\n", encoding="utf-8")
        os.replace(tmp_w, out / WEIGHTS_FILE)
        os.replace(tmp_c, out / CARD_FILE)
    except OSError as exc:
        raise ModelError(out, f"cannot write the model: {exc.strerror or exc}") from exc
    return load_model(out)


def _replace_hash(card: ModelCard, h: str) -> ModelCard:
    from dataclasses import replace

    return replace(card, weights_sha256=h)


def load_model(folder: str | Path) -> Model:
    """Read and check a model folder; :class:`ModelError` saying what is wrong."""
    from safetensors import SafetensorError, safe_open

    path = Path(folder)
    if not path.is_dir():
        raise ModelError(path, "no such model folder" if not path.exists()
                         else "is a file; expected a model folder holding model.json and weights.safetensors")
    card_path = path / CARD_FILE
    try:
        raw_bytes = card_path.read_bytes()
    except OSError as exc:
        raise ModelError(card_path, f"cannot read the model card: {exc.strerror or exc}") from None
    if len(raw_bytes) > _MAX_CARD_BYTES:
        raise ModelError(card_path, f"{len(raw_bytes)} bytes; a model card is at most {_MAX_CARD_BYTES}")
    try:
        raw = json.loads(raw_bytes.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ModelError(card_path, f"not valid UTF-8 JSON: {exc}") from None
    except RecursionError:
        raise ModelError(card_path, "nested too deeply to be a model card") from None
    card = _parse_card(card_path, raw)

    w_path = path / WEIGHTS_FILE
    if not w_path.is_file():
        raise ModelError(w_path, "missing: the model folder has no weights file")
    try:
        with safe_open(str(w_path), framework="numpy") as f:
            meta = f.metadata() or {}
            tensors = {k: f.get_tensor(k) for k in f.keys()}  # noqa: SIM118 (a safetensors handle, not a dict)
    except (SafetensorError, OSError, ValueError, RuntimeError) as exc:
        raise ModelError(w_path, f"not a readable safetensors file (truncated, corrupt, or another "
                                 f"format such as a pickle): {exc}") from None
    if meta.get("format") != FORMAT:
        raise ModelError(w_path, f"metadata format {meta.get('format')!r}; expected {FORMAT!r}")
    if meta.get("card_sha256") != _card_hash(raw):
        raise ModelError(card_path, "the model card was edited or belongs to another model (its hash "
                                    "does not match the one recorded in weights.safetensors)")
    if tensor_hash(tensors) != card.weights_sha256:
        raise ModelError(w_path, "the weights were changed after the card was written (tensor hash "
                                 "does not match weights.sha256 in model.json)")
    weights = _network(w_path, card, tensors)
    return Model(str(path), card, weights)


def _network(path: Path, card: ModelCard, t: Mapping[str, NDArray[Any]]) -> NetworkWeights:
    arch = card.architecture
    expect: dict[str, tuple[int, ...]] = {}
    n_in = len(card.features)
    for i, h in enumerate(arch.lstm):
        expect[f"lstm.{i}.weight_ih"] = (4 * h, n_in)
        expect[f"lstm.{i}.weight_hh"] = (4 * h, h)
        expect[f"lstm.{i}.bias"] = (4 * h,)
        n_in = h
    expect["dense.weight"] = (arch.dense, n_in)
    expect["dense.bias"] = (arch.dense,)
    expect["out.weight"] = (1, arch.dense)
    expect["out.bias"] = (1,)
    extra = sorted(set(t) - set(expect))
    missing = sorted(set(expect) - set(t))
    if extra or missing:
        raise ModelError(path, f"tensors do not match the card's architecture: missing {missing}, "
                               f"unexpected {extra}")
    for name, shape in expect.items():
        a = t[name]
        if tuple(a.shape) != shape:
            raise ModelError(path, f"tensor {name} has shape {tuple(a.shape)}; the card's architecture "
                                   f"needs {shape}")
        if a.dtype != np.float32:
            raise ModelError(path, f"tensor {name} is {a.dtype}; expected float32")
        if not np.all(np.isfinite(a)):
            raise ModelError(path, f"tensor {name} has non-finite values")
    layers = tuple(LayerWeights(t[f"lstm.{i}.weight_ih"], t[f"lstm.{i}.weight_hh"], t[f"lstm.{i}.bias"])
                   for i in range(len(arch.lstm)))
    return NetworkWeights(layers, t["dense.weight"], t["dense.bias"], t["out.weight"], t["out.bias"])


# --------------------------------------------------------------------------------------------
# The card, strictly


class _Card:
    def __init__(self, path: Path) -> None:
        self.path = path

    def fail(self, key: str, reason: str) -> ModelError:
        return ModelError(self.path, f"{key}: {reason}")

    def obj(self, v: object, key: str, keys: set[str], optional: set[str] = frozenset()) -> dict[str, Any]:  # type: ignore[assignment]
        if not isinstance(v, dict):
            raise self.fail(key, f"expected an object, got {type(v).__name__}")
        unknown = sorted(set(v) - keys - optional)
        if unknown:
            raise self.fail(key, f"unknown key(s) {unknown}; expected {sorted(keys | optional)}")
        missing = sorted(keys - set(v))
        if missing:
            raise self.fail(key, f"missing key(s) {missing}")
        return v

    def num(self, v: object, key: str, lo: float, hi: float) -> float:
        if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
            raise self.fail(key, f"expected a finite number, got {v!r}")
        if not lo <= v <= hi:
            raise self.fail(key, f"{v!r} is out of range; expected {lo:g} to {hi:g}")
        return float(v)

    def int_(self, v: object, key: str, lo: int, hi: int) -> int:
        if isinstance(v, bool) or not isinstance(v, int) or not lo <= v <= hi:
            raise self.fail(key, f"expected a whole number from {lo} to {hi}, got {v!r}")
        return v

    def text(self, v: object, key: str) -> str:
        if not isinstance(v, str) or not v:
            raise self.fail(key, f"expected a non-empty string, got {v!r}")
        return v

    def hexhash(self, v: object, key: str) -> str:
        s = self.text(v, key)
        if len(s) != 64 or any(ch not in "0123456789abcdef" for ch in s):
            raise self.fail(key, "expected a sha256 hex digest (64 lowercase hex digits)")
        return s


def _parse_card(path: Path, raw: object) -> ModelCard:
    r = _Card(path)
    top = r.obj(raw, "(card)", {"format", "version", "isp", "features", "tid", "rate_hz", "architecture",
                                "normalisation", "decision", "weights", "training", "evaluation"},
                {"observer"})
    if top["format"] != FORMAT:
        raise r.fail("format", f"{top['format']!r}; expected {FORMAT!r}")
    if top["version"] != FORMAT_VERSION:
        raise r.fail("version", f"{top['version']!r}; this code reads version {FORMAT_VERSION}")
    isp = r.text(top["isp"], "isp")
    if isp not in ISPS:
        raise r.fail("isp", f"{isp!r}; expected one of {', '.join(ISPS)}")
    feats = top["features"]
    if not isinstance(feats, list) or not feats or not all(isinstance(f, str) for f in feats):
        raise r.fail("features", f"expected a non-empty list of feature names, got {feats!r}")
    for f in feats:
        if f not in FEATURES and f != FORCE_FEATURE:
            raise r.fail("features", f"unknown feature {f!r}; expected names from "
                                     f"{sorted([*FEATURES, FORCE_FEATURE])}")
    observer = None
    if FORCE_FEATURE in feats:
        if "observer" not in top:
            raise r.fail("observer", f"the {FORCE_FEATURE} input needs the observer that makes it: "
                                     "missing key 'observer' (mass_kg, loop)")
        ob = r.obj(top["observer"], "observer", {"mass_kg", "loop"})
        observer = ObserverSpec(loop=_parse_loop(r, ob["loop"], "observer.loop"),
                                mass_kg=r.num(ob["mass_kg"], "observer.mass_kg", 0.01, 1000.0))
    elif "observer" in top:
        raise r.fail("observer", f"an observer, but no {FORCE_FEATURE} among the features")
    if len(set(feats)) != len(feats):
        raise r.fail("features", "a feature is listed twice")
    tid = r.obj(top["tid"], "tid", {"rate_hz", "base", "hash", "variants"})
    tid_rate = r.num(tid["rate_hz"], "tid.rate_hz", 10.0, 100_000.0)
    variants = tid["variants"]
    if not isinstance(variants, dict) or not all(isinstance(k, str) and isinstance(v, str)
                                                 for k, v in variants.items()):
        raise r.fail("tid.variants", "expected an object of feature name → variant name")
    rate = r.num(top["rate_hz"], "rate_hz", 1.0, tid_rate)
    if abs(tid_rate / rate - round(tid_rate / rate)) > 1e-9:
        raise r.fail("rate_hz", f"{rate:g} Hz does not divide the TID rate {tid_rate:g} Hz")
    a = r.obj(top["architecture"], "architecture", {"lstm", "dense", "dropout"})
    lstm = a["lstm"]
    if not isinstance(lstm, list) or not 1 <= len(lstm) <= 8:
        raise r.fail("architecture.lstm", f"expected a list of 1 to 8 layer sizes, got {lstm!r}")
    sizes = tuple(r.int_(h, "architecture.lstm", 1, _MAX_UNITS) for h in lstm)
    arch = Architecture(sizes, r.int_(a["dense"], "architecture.dense", 1, _MAX_UNITS),
                        r.num(a["dropout"], "architecture.dropout", 0.0, 0.95))
    norm = r.obj(top["normalisation"], "normalisation", {"mean", "std"})
    mean = _vector(r, norm["mean"], "normalisation.mean", len(feats))
    std = _vector(r, norm["std"], "normalisation.std", len(feats))
    if any(s <= 0.0 for s in std):
        raise r.fail("normalisation.std", "expected positive values")
    dec = r.obj(top["decision"], "decision", {"threshold", "persistence_s"}, {"force"})
    threshold = r.num(dec["threshold"], "decision.threshold", 1e-6, 1.0 - 1e-6)
    persistence = r.num(dec["persistence_s"], "decision.persistence_s", 0.0, 10.0)
    force_rule = None
    if "force" in dec:
        if "e_z" not in feats:
            raise r.fail("decision.force", "the observed force's rule reads e_z, which this model's "
                                           "features do not include")
        fr = r.obj(dec["force"], "decision.force", {"force_n", "hold_s", "mass_kg", "loop"}, {"noise_k"})
        loop = _parse_loop(r, fr["loop"], "decision.force.loop")
        noise_k = r.num(fr["noise_k"], "decision.force.noise_k", 0.1, 100.0) if "noise_k" in fr else 0.0
        force_rule = ForceRule(force_n=r.num(fr["force_n"], "decision.force.force_n", 0.01, 1000.0),
                               hold_s=r.num(fr["hold_s"], "decision.force.hold_s", 0.01, 10.0), loop=loop,
                               mass_kg=r.num(fr["mass_kg"], "decision.force.mass_kg", 0.01, 1000.0),
                               noise_k=noise_k)
    w = r.obj(top["weights"], "weights", {"file", "sha256"})
    if w["file"] != WEIGHTS_FILE:
        raise r.fail("weights.file", f"{w['file']!r}; expected {WEIGHTS_FILE!r}")
    for k in ("training", "evaluation"):
        if not isinstance(top[k], dict):
            raise r.fail(k, "expected an object")
    return ModelCard(
        isp=isp, features=tuple(feats), tid_rate_hz=tid_rate, tid_base=r.text(tid["base"], "tid.base"),
        tid_hash=r.hexhash(tid["hash"], "tid.hash"), tid_variants=dict(variants), rate_hz=rate,
        architecture=arch, mean=mean, std=std, threshold=threshold, persistence_s=persistence,
        weights_sha256=r.hexhash(w["sha256"], "weights.sha256"), training=top["training"],
        evaluation=top["evaluation"], force_rule=force_rule, observer=observer)


def _parse_loop(r: _Card, v: object, key: str) -> Loop:
    lp = r.obj(v, key, {"K_c", "K_d", "K_eq", "T_p", "T_1", "tau"})
    return Loop(K_c=r.num(lp["K_c"], f"{key}.K_c", 1e-9, 1e9), K_d=r.num(lp["K_d"], f"{key}.K_d", 0.0, 1e9),
                K_eq=r.num(lp["K_eq"], f"{key}.K_eq", 1e-9, 1e9),
                T_p=r.num(lp["T_p"], f"{key}.T_p", 0.0, 10.0), T_1=r.num(lp["T_1"], f"{key}.T_1", 1e-6, 1e6),
                tau=r.num(lp["tau"], f"{key}.tau", 0.0, 1.0), inertia=1.0, assumed=False)


def _vector(r: _Card, v: object, key: str, n: int) -> tuple[float, ...]:
    if not isinstance(v, list) or len(v) != n:
        raise r.fail(key, f"expected a list of {n} numbers (one per feature), got {v!r}")
    return tuple(r.num(x, key, -1e9, 1e9) for x in v)
