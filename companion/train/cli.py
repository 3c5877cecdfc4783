"""``companion train`` and ``companion evaluate``.

``companion train --isp sdp --out models/sdp``: simulates the ISP's scenario mix
(:mod:`companion.train.recipes`) on both shipped airframes, each mapped into the base's TID,
adds the real flights for SYT, splits 50/25/25 by whole recording, trains with early stopping,
fits the threshold baseline, scores the test split through the numpy runtime, and writes the
model folder with its card. ``--search`` trains the paper's search space (Table 5) with a short
budget per network and prints the table.

``companion evaluate --model M --suite S``: the held-out suites of
:mod:`companion.train.evaluate`, confusion matrices beside the baseline's.
"""

from __future__ import annotations

import argparse
import datetime
import hashlib
import itertools
import json
import math
import shlex
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

from companion.errors import CompanionError, ModelError

REPO = Path(__file__).resolve().parents[2]
DEFAULT_REAL = REPO.parent / "shared" / "data" / "qdrone-real"


def register(sub: argparse._SubParsersAction[Any]) -> None:
    p = sub.add_parser("train", help="train a detector (needs the 'train' extra: torch)")
    p.add_argument("--isp", required=True, choices=("sdp", "cddp", "syt"))
    p.add_argument("--out", required=True, help="the model folder to write")
    p.add_argument("--seeds", type=int, default=20, help="seeds per scenario and airframe (default 20)")
    p.add_argument("--duration", type=float, default=12.0, help="seconds per scenario (default 12)")
    p.add_argument("--base", default=str(REPO / "airframes" / "qdrone-base.yaml"))
    p.add_argument("--airframe", action="append", default=None,
                   help="airframes to simulate (default: the base and airframes/f550-hexa.yaml)")
    p.add_argument("--real", default=str(DEFAULT_REAL), help="folder of real flights (SYT only)")
    p.add_argument("--exclude-flight", action="append", default=[], help="leave a real flight out")
    p.add_argument("--leave-one-flight-out", action="store_true",
                   help="SYT: train one model per real flight, each without it, into OUT/<flight> "
                        "(the simulated data is shared)")
    p.add_argument("--families", default="own",
                   help="families of people to train on, comma-separated (default: own = every family "
                        "of companion.sim.people but the blind judge; classic = the paper's people)")
    p.add_argument("--exclude-family", action="append", default=[],
                   help="leave a family of people out (for companion evaluate --suite holdout-family)")
    p.add_argument("--features", default=None,
                   help="the network's features, comma-separated (default: the ISP's recipe, "
                        "e.g. e_z,acc_norm,tilt for SDP)")
    p.add_argument("--retune", default=None, metavar="MODEL",
                   help="choose MODEL's decision again on the validation split of these options (the "
                        "network's threshold and persistence, and the observed force's rule) and rewrite "
                        "its card; no training")
    p.add_argument("--lstm", default="200,100", help="LSTM layer sizes (default 200,100)")
    p.add_argument("--dense", type=int, default=50)
    p.add_argument("--dropout", type=float, default=0.2)
    p.add_argument("--optimizer", default="adam", choices=("adam", "rmsprop"))
    p.add_argument("--lr", type=float, default=1e-3, help="learning rate (default 1e-3, ×0.95 per epoch)")
    p.add_argument("--epochs", type=int, default=40)
    p.add_argument("--patience", type=int, default=10)
    p.add_argument("--min-epochs", type=int, default=12)
    p.add_argument("--max-minutes", type=float, default=20.0, help="training budget (default 20)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--gain", type=float, default=1.0,
                   help="augment each training crop by a gain log-uniform in [1/G, G] (default 1: none)")
    p.add_argument("--threads", type=int, default=0, help="torch threads (default: every core)")
    p.add_argument("--jobs", type=int, default=0, help="simulation processes (default: every core)")
    p.add_argument("--search", action="store_true", help="train the paper's search space and print it")
    p.add_argument("--search-minutes", type=float, default=3.0, help="budget per searched network")
    p.add_argument("--search-layers", default="1,2,3", help="LSTM depths to search (Table 5: 1,2,3)")
    p.add_argument("--search-units", default="100,200,300", help="first-layer widths (Table 5: 100,200,300)")
    p.add_argument("--search-optimizers", default="rmsprop,adam")
    p.add_argument("--search-features", default="2,3,4,6", help="feature counts (Table 5: 2,3,4,6)")
    p.add_argument("--cache", default=str(REPO / ".cache" / "recordings"),
                   help="folder of recordings already simulated (default %(default)s)")
    p.add_argument("--no-cache", action="store_true", help="simulate everything again")
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=_cmd_train)

    e = sub.add_parser("evaluate", help="run held-out evaluation suites through the streaming path")
    e.add_argument("--model", required=True, action="append", help="model folder (real-syt: several)")
    e.add_argument("--suite", required=True, action="append",
                   choices=("base", "wind", "moving", "cddp-vs-sdp", "transfer", "syt", "real-syt",
                            "holdout-family"))
    e.add_argument("--family", default="blind",
                   help="holdout-family: the family of people held out (default: blind, the judge written "
                        "blind; the model's card must not list it)")
    e.add_argument("--no-paper", action="store_true", help="leave the paper's own network out")
    e.add_argument("--count", type=int, default=500, help="scenarios per suite (default 500)")
    e.add_argument("--duration", type=float, default=12.0)
    e.add_argument("--base", default=str(REPO / "airframes" / "qdrone-base.yaml"))
    e.add_argument("--test-airframe", default=str(REPO / "airframes" / "f550-hexa.yaml"))
    e.add_argument("--real", default=str(DEFAULT_REAL))
    e.add_argument("--jobs", type=int, default=0)
    e.add_argument("--json", default=None, help="also write the results to this JSON file")
    e.add_argument("--record", action="store_true", help="store the results in the model card")
    e.set_defaults(func=_cmd_evaluate)


def _progress(label: str, quiet: bool) -> Any:
    t0 = time.monotonic()

    def cb(done: int, n: int) -> None:
        if quiet:
            return
        if sys.stderr.isatty():
            bar = "#" * round(20 * done / n) + "." * (20 - round(20 * done / n))
            sys.stderr.write(f"\r{label} [{bar}] {done}/{n} ({time.monotonic() - t0:.0f} s)")
            if done == n:
                sys.stderr.write("\n")
        elif done == n or done % max(1, n // 10) == 0:
            sys.stderr.write(f"{label} {done}/{n} ({time.monotonic() - t0:.0f} s)\n")
        sys.stderr.flush()
    return cb


def _revision() -> str:
    try:
        rev = subprocess.run(["git", "-C", str(REPO), "rev-parse", "HEAD"], capture_output=True, text=True,
                             check=True, timeout=10).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(REPO), "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, timeout=10).stdout.strip()
        return rev + ("+dirty" if dirty else "")
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def _sha(path: str) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def _families(spec: str, exclude: list[str]) -> tuple[str, ...]:
    """The families of people to train on: ``own``, ``classic`` or a comma-separated list, less
    ``exclude``; the blind judge never (it is only for scoring)."""
    from companion.sim.people import FAMILIES, OWN_FAMILIES

    names = list(OWN_FAMILIES) if spec == "own" else [f.strip() for f in spec.split(",") if f.strip()]
    unknown = [f for f in [*names, *exclude] if f not in FAMILIES]
    if unknown:
        raise ValueError(f"unknown families of people {unknown}; expected names from {list(FAMILIES)}")
    if "blind" in names:
        raise ValueError("the blind family is a held-out judge (companion.sim.blind_people): "
                         "it is never trained on")
    kept = tuple(f for f in names if f not in exclude)
    if not kept:
        raise ValueError(f"--families {spec!r} less --exclude-family {exclude} leaves no family")
    return kept


def _cmd_train(args: argparse.Namespace) -> int:
    try:
        import torch  # noqa: F401
    except ImportError:
        print("error: training needs torch: pip install -e '.[train]'", file=sys.stderr)
        return 2
    from companion.model import Architecture
    from companion.observer import FORCE_FEATURE
    from companion.profile import load_profile
    from companion.train import recipes
    from companion.train.data import ALL_FEATURES, SimJob, real_flights, simulate_recordings, split
    from companion.train.fit import TrainConfig

    t0 = time.monotonic()
    try:
        sizes = tuple(int(x) for x in args.lstm.split(","))
    except ValueError:
        print(f"error: --lstm {args.lstm!r}: expected sizes such as 200,100", file=sys.stderr)
        return 2
    if not 1 <= args.seeds <= 10_000 or not 1.0 <= args.duration <= 600.0:
        print("error: --seeds 1 to 10000 and --duration 1 to 600 s", file=sys.stderr)
        return 2
    try:
        base = load_profile(args.base)
        paths = args.airframe or [args.base, str(REPO / "airframes" / "f550-hexa.yaml")]
        frames = [load_profile(a) for a in paths]
        arch = Architecture(sizes, args.dense, args.dropout)
        feats = recipes.FEATURES[args.isp] if not args.features else tuple(
            f.strip() for f in args.features.split(",") if f.strip())
        bad = [f for f in feats if f not in ALL_FEATURES]
        if bad or not feats:
            print(f"error: --features {args.features!r}: expected names from {', '.join(ALL_FEATURES)}",
                  file=sys.stderr)
            return 2
        if FORCE_FEATURE in feats and not base.loops.altitude.is_pd:
            print(f"error: --features {FORCE_FEATURE}: the base {base.name!r} has no PD altitude loop "
                  "for the observer (a model card carries a PD loop)", file=sys.stderr)
            return 2
        cfg = TrainConfig(isp=args.isp, features=feats, architecture=arch,
                          optimizer=args.optimizer, max_epochs=args.epochs, patience=args.patience,
                          min_epochs=min(args.min_epochs, args.epochs), lr=args.lr, lr_decay=0.95,
                          threads=max(0, args.threads),
                          max_minutes=args.max_minutes, seed=args.seed, gain=args.gain)
        if not (math.isfinite(cfg.gain) and cfg.gain >= 1.0):
            print(f"error: --gain {args.gain!r}: expected 1 or more", file=sys.stderr)
            return 2
        retuned = None
        if args.retune:  # refused before anything is simulated; validated at the model's own rate
            from companion.model import load_model

            retuned = load_model(args.retune)
            retuned.check_tid(base)
            card = retuned.card
            if card.isp != cfg.isp:
                print(f"error: {args.retune} detects {card.isp}, not {cfg.isp}", file=sys.stderr)
                return 2
            cfg = replace(cfg, features=card.features, rate_hz=card.rate_hz)
        decimation = round(1000.0 / cfg.rate_hz)
        families = _families(args.families, args.exclude_family)
        pos, neg = recipes.scenarios(args.isp)
        seeds = range(args.seeds)
        jobs = [SimJob(a, base, s, seed, args.duration, decimation, families=families)
                for a in frames for s in (*pos, *neg) for seed in seeds]
        if not args.quiet:
            print(f"simulating {len(jobs)} scenarios ({len(pos)} with {args.isp}, {len(neg)} without, "
                  f"{args.seeds} seeds, {len(frames)} airframes, {args.duration:g} s each)", file=sys.stderr)
        cache = None if args.no_cache else args.cache
        recs = simulate_recordings(jobs, workers=args.jobs or None, cache=cache,
                                   progress=_progress("simulate", args.quiet))
        real: list[Any] = []
        real_dir = Path(args.real)
        if args.isp == "syt":
            if real_dir.is_dir():
                real = real_flights(real_dir, base, decimation, exclude=args.exclude_flight)
            elif args.exclude_flight:
                print(f"error: --exclude-flight given but no real flights at {real_dir}", file=sys.stderr)
                return 2
            if not args.quiet:
                names = ", ".join(r.name for r in real) or "none"
                print(f"real flights: {names} (all in the training split)",
                      file=sys.stderr)
        train, val, test = split(recs)
        if args.leave_one_flight_out:
            if args.isp != "syt" or not real:
                print("error: --leave-one-flight-out needs --isp syt and real flights", file=sys.stderr)
                return 2
            for held in real:
                flight = held.name.split("/")[-1]
                sub_args = argparse.Namespace(**{**vars(args), "out": str(Path(args.out) / flight),
                                                 "exclude_flight": [*args.exclude_flight, flight]})
                kept = [r for r in real if r is not held]
                code = _train_and_save(sub_args, cfg, base, frames, pos, neg, [*train, *kept], val, test,
                                       kept, time.monotonic())
                if code:
                    return code
            return 0
        train = [*train, *real]
        if retuned is not None:
            return _retune(args, cfg, base, val, retuned)
        if args.search:
            return _search(args, cfg, train, val, test)
        return _train_and_save(args, cfg, base, frames, pos, neg, train, val, test, real, t0)
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except CompanionError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1


def _train_and_save(args: argparse.Namespace, cfg: Any, base: Any, frames: list[Any], pos: Any, neg: Any,
                    train: list[Any], val: list[Any], test: list[Any], real: list[Any], t0: float) -> int:
    from companion.model import ModelCard, ObserverSpec, save_model, tid_signature
    from companion.observer import FORCE_FEATURE
    from companion.train.fit import fit, fit_baseline
    from companion.train.recipes import EVAL_SEED_START

    result = fit(cfg, train, val, quiet=args.quiet)
    threshold, persistence_s, rule, table = _tune_threshold(cfg, result, val, base)
    if not args.quiet:
        print(f"decision on validation: {_decision_text(threshold, persistence_s, rule, table)}",
              file=sys.stderr)
    cfg = replace(cfg, threshold=threshold, persistence_s=persistence_s)
    persistence = max(1, round(cfg.persistence_s * cfg.rate_hz))
    b_feature, b_threshold = fit_baseline(cfg.isp, train, persistence, cfg.grace_s)
    card = ModelCard(
        force_rule=_force_rule(rule, base),
        observer=ObserverSpec(base.loops.altitude, base.mass_kg) if FORCE_FEATURE in cfg.features else None,
        isp=cfg.isp, features=cfg.features, tid_rate_hz=1000.0, tid_base=base.name,
        tid_hash=tid_signature(base, 1000.0), tid_variants={}, rate_hz=cfg.rate_hz,
        architecture=cfg.architecture, mean=tuple(float(v) for v in result.mean),
        std=tuple(float(v) for v in result.std), threshold=cfg.threshold, persistence_s=cfg.persistence_s,
        weights_sha256="0" * 64,
        training={
            "command": "companion " + " ".join(shlex.quote(w) for w in getattr(args, "argv", sys.argv[1:])),
            "code_revision": _revision(),
            "date": datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%dT%H:%M:%SZ"),
            "seconds": None,
            "airframes": [{"name": a.name, "path": str(Path(a.path).name), "sha256": _sha(a.path)}
                          for a in frames],
            "base": {"name": base.name, "sha256": _sha(base.path)},
            "scenarios": {"positives": list(pos), "negatives": list(neg)},
            "people": {"families": list(_families(args.families, args.exclude_family)),
                       "excluded_families": list(args.exclude_family)},
            "seeds": [0, args.seeds], "eval_seeds_from": EVAL_SEED_START, "duration_s": args.duration,
            "real_flights": [r.name for r in real], "excluded_flights": list(args.exclude_flight),
            "recordings": {"train": len(train), "validation": len(val), "test": len(test)},
            "split": "50/25/25 by whole recording (hash of the name, per airframe and scenario); "
                     "real flights all in train",
            "config": cfg.to_json(), "epochs": result.epochs, "best_epoch": result.best_epoch,
            "train_seconds": round(result.seconds, 1), "history": result.history,
        },
        evaluation={"validation": result.validation.summary(),
                    "threshold_on_validation": table,
                    "baseline": {"feature": b_feature, "threshold": b_threshold,
                                 "rule": f"{b_feature} > threshold for the persistence time; threshold: the "
                                         "highest recall with no false detection on the training split"}},
    )
    out = Path(args.out)
    model = save_model(out, card, result.weights)
    test_scores = _score_test(model, test, b_feature, b_threshold)
    seconds = round(time.monotonic() - t0, 1)
    training = dict(card.training, seconds=seconds)
    evaluation = dict(card.evaluation, test_split=test_scores)
    model = save_model(out, replace(card, training=training, evaluation=evaluation), result.weights)
    print(json.dumps({"model": str(out), "seconds": seconds, "best_epoch": result.best_epoch,
                      "test_split": test_scores}, indent=1))
    return 0


#: the persistence times (s) the decision is chosen among on validation, beside the threshold:
#: a knock is short, a pull is not
PERSISTENCES_S = (0.05, 0.1, 0.2)
#: the multiple of the calm's spread a force rule may also ask for
#: (:class:`~companion.observer.SustainedForce`)
CALM_K = 4.0
#: the observed force's rules (N, s held, the calm's multiple: 0 for none) the decision may add
#: to the network's, on validation; None: the network alone
FORCE_RULES: tuple[tuple[float, float, float] | None, ...] = (
    None, *((f, h, k) for k in (0.0, CALM_K) for h in (0.2, 0.3, 0.4, 0.6, 1.0)
            for f in (0.75, 1.0, 1.5, 2.0, 3.0)))


def _tune_threshold(cfg: Any, result: Any, val: list[Any], base: Any = None
                    ) -> tuple[float, float, tuple[float, float, float] | None, list[dict[str, Any]]]:
    """The decision rule from the validation split (families used in training only): the best
    ``detected − FALSE_COST × false`` over :data:`THRESHOLDS` × :data:`PERSISTENCES_S` and, for
    a pull detector given the ``base`` profile, each of :data:`FORCE_RULES` OR'd with the
    network (one call per pull, :func:`~companion.detector.merge_calls`). Ties keep the lower
    threshold, the shorter persistence, the network alone, then the first of :data:`FORCE_RULES`
    (the plain rule before the calm's, the shorter hold, the lower force)."""

    from companion.decision import Decision
    from companion.detector import Detection, merge_calls
    from companion.lstm import StreamingLstm
    from companion.observer import ForceObserver, SustainedForce
    from companion.train.fit import FALSE_COST, THRESHOLDS
    from companion.train.scoring import Score, score_recording

    lstm = StreamingLstm(result.weights)
    probs = []
    for rec in val:
        lstm.reset()
        probs.append(lstm.run((rec.features(cfg.features) - result.mean) / result.std))
    rules = [r for r in FORCE_RULES if r is None or (base is not None and "e_z" in cfg.features
                                                       and cfg.isp in ("sdp", "cddp"))]
    force_at: dict[tuple[float, float, float], list[list[float]]] = {}
    if len(rules) > 1:
        loop, mass = base.loops.altitude, base.mass_kg
        forces = [ForceObserver(loop, mass, cfg.rate_hz).run(rec.features(("e_z",))[:, 0]) for rec in val]
        for r in rules:
            if r is not None:
                force_at[r] = [SustainedForce(*r).run(rec.time_us, f)
                               for rec, f in zip(val, forces, strict=True)]
    table: list[dict[str, Any]] = []
    best: tuple[float, float, tuple[float, float, float] | None] = (THRESHOLDS[0], PERSISTENCES_S[0], None)
    best_key = -float("inf")
    for pers_s in PERSISTENCES_S:
        persistence = max(1, round(pers_s * cfg.rate_hz))
        for thr in THRESHOLDS:
            net = [rec.time_us[Decision(thr, persistence).run(p)].tolist()
                   for rec, p in zip(val, probs, strict=True)]
            for r in rules:
                s = Score()
                for k, rec in enumerate(val):
                    calls = [Detection(t, 1.0) for t in net[k]]
                    if r is not None:
                        calls += [Detection(t, 1.0, "force") for t in force_at[r][k]]
                    kept, _ = merge_calls(calls)
                    s.add(score_recording(rec.name, rec.interactions, [d.time_us for d in kept], cfg.isp,
                                          cfg.grace_s))
                row = {"threshold": thr, "persistence_s": pers_s, "detected": s.detected,
                       "interactions": s.interactions, "false": s.false_detections}
                if r is not None:
                    row["force_n"], row["hold_s"] = r[0], r[1]
                    if r[2] > 0.0:
                        row["noise_k"] = r[2]
                table.append(row)
                key = s.detected - FALSE_COST * s.false_detections
                if key > best_key:
                    best, best_key = (thr, pers_s, r), key
    return best[0], best[1], best[2], table


def _retune(args: argparse.Namespace, cfg: Any, base: Any, val: list[Any], model: Any) -> int:
    """Choose an existing model's decision again on this validation split (its card's families and
    seeds should be these: the card records both)."""
    from types import SimpleNamespace

    import numpy as np

    from companion.model import save_model

    card = model.card
    result = SimpleNamespace(weights=model.weights, mean=np.asarray(card.mean), std=np.asarray(card.std))
    threshold, persistence_s, rule, table = _tune_threshold(cfg, result, val, base)
    text = _decision_text(threshold, persistence_s, rule, table)
    print(f"decision on validation: {text}", file=sys.stderr)
    training = dict(card.training, retuned={
        "command": "companion " + " ".join(shlex.quote(w) for w in getattr(args, "argv", sys.argv[1:])),
        "code_revision": _revision(),
        "date": datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%dT%H:%M:%SZ"),
        "validation_recordings": len(val),
        "validation_families": list(_families(args.families, args.exclude_family)), "decision": text,
        "before": {"threshold": card.threshold, "persistence_s": card.persistence_s,
                   "force": card.force_rule.to_json() if card.force_rule else None}})
    evaluation = dict(card.evaluation, threshold_on_validation=table)
    save_model(model.path, replace(card, threshold=threshold, persistence_s=persistence_s,
                                   force_rule=_force_rule(rule, base), training=training,
                                   evaluation=evaluation), model.weights)
    return 0


def _force_rule(rule: tuple[float, float, float] | None, base: Any) -> Any:
    from companion.model import ForceRule

    if rule is None:
        return None
    return ForceRule(force_n=rule[0], hold_s=rule[1], loop=base.loops.altitude, mass_kg=base.mass_kg,
                     noise_k=rule[2])


def _decision_text(threshold: float, persistence_s: float, rule: tuple[float, float, float] | None,
                   table: list[dict[str, Any]]) -> str:
    key = (rule[0], rule[1], rule[2]) if rule else (None, None, 0.0)
    row = next(r for r in table if r["threshold"] == threshold and r["persistence_s"] == persistence_s
               and (r.get("force_n"), r.get("hold_s"), r.get("noise_k", 0.0)) == key)
    calm = f" ({rule[2]:g} × the calm's spread above its level at least)" if rule and rule[2] > 0.0 else ""
    force = f" or a force of {rule[0]:g} N held {rule[1]:g} s{calm}" if rule else ""
    return (f"P > {threshold:g} for {persistence_s:g} s{force}: {row['detected']}/{row['interactions']} "
            f"found, {row['false']} false ({len(table)} rules tried)")


def _score_test(model: Any, test: list[Any], b_feature: str, b_threshold: float) -> dict[str, Any]:
    import numpy as np

    from companion.train.evaluate import _detect_recording
    from companion.train.fit import baseline_signal, threshold_fired
    from companion.train.scoring import Score, score_recording

    isp = model.card.isp
    grace = float(model.card.training["config"]["grace_s"])
    m, b = Score(), Score()
    right = b_right = 0
    for rec in test:
        s = score_recording(rec.name, rec.interactions, _detect_recording(model, rec), isp, grace)
        _, sig = baseline_signal(rec, isp)
        b_fired = rec.time_us[threshold_fired(sig, b_threshold, model.card.persistence_steps)]
        sb = score_recording(rec.name, rec.interactions, b_fired, isp, grace)
        m.add(s)
        b.add(sb)
        right += int(s.detected == s.interactions and s.false_detections == 0)
        b_right += int(sb.detected == sb.interactions and sb.false_detections == 0)
    n = max(1, len(test))
    return {"recordings": len(test), "sequence_accuracy": round(right / n, 4), "model": m.summary(),
            "baseline": dict(b.summary(), sequence_accuracy=round(b_right / n, 4),
                             feature=b_feature, threshold=float(np.round(b_threshold, 5)))}


def _search(args: argparse.Namespace, cfg: Any, train: list[Any], val: list[Any], test: list[Any]) -> int:
    """The paper's Table 5: layers {1,2,3} × units {100,200,300} × {rmsprop, adam} × features
    {2,3,4,6}, each trained for ``--search-minutes``, ranked on validation then scored on test."""
    from companion.model import Architecture
    from companion.train.fit import fit
    from companion.train.recipes import FEATURE_LADDER

    rows = []
    try:
        space = (tuple(int(v) for v in args.search_layers.split(",")),
                 tuple(int(v) for v in args.search_units.split(",")),
                 tuple(v.strip() for v in args.search_optimizers.split(",")),
                 tuple(int(v) for v in args.search_features.split(",")))
    except ValueError:
        print("error: --search-layers/units/features take comma-separated whole numbers", file=sys.stderr)
        return 2
    bad = [n for n in space[3] if n not in FEATURE_LADDER[cfg.isp]] + [o for o in space[2]
                                                                        if o not in ("adam", "rmsprop")]
    if bad:
        print(f"error: not in the search space: {bad} (features {sorted(FEATURE_LADDER[cfg.isp])}, "
              "optimizers adam, rmsprop)", file=sys.stderr)
        return 2
    for layers, units, opt, nf in itertools.product(*space):
        sizes = tuple(max(25, units // (2 ** i)) for i in range(layers))  # 200 → 200, 100 (the paper's)
        c = replace(cfg, architecture=Architecture(sizes, 50, cfg.architecture.dropout), optimizer=opt,
                    features=FEATURE_LADDER[cfg.isp][nf], max_minutes=args.search_minutes,
                    max_epochs=args.epochs)
        r = fit(c, train, val, quiet=True)
        v = r.validation
        rows.append((sizes, opt, nf, v.detected, v.interactions, v.false_detections, r.best_epoch, r.seconds))
        print(f"{'×'.join(map(str, sizes)):>12} {opt:>8} {nf} features: validation found {v.detected}/"
              f"{v.interactions}, false {v.false_detections} (epoch {r.best_epoch}, {r.seconds:.0f} s)",
              flush=True)
    rows.sort(key=lambda t: (-(t[3] - 3 * t[5]), t[7]))
    print("\n| LSTM | optimizer | features | validation found | false | best epoch | s |")
    print("|---|---|---|---|---|---|---|")
    for sizes, opt, nf, d, n, f, e, s in rows:
        print(f"| {'×'.join(map(str, sizes))} | {opt} | {nf} | {d}/{n} | {f} | {e} | {s:.0f} |")
    return 0


def _cmd_evaluate(args: argparse.Namespace) -> int:
    from companion.model import load_model, save_model
    from companion.profile import load_profile
    from companion.train.evaluate import evaluate_real, evaluate_suite

    try:
        base = load_profile(args.base)
        test = load_profile(args.test_airframe)
        models = [load_model(m) for m in args.model]
        all_results: dict[str, Any] = {}
        for suite in args.suite:
            if suite == "real-syt":
                results = evaluate_real(args.model, args.real, base)
                total = _total(results)
                for r in results:
                    _print(r)
                if len(results) > 1:
                    _print(total)
                all_results[suite] = {"runs": [_as_json(r) for r in results], "total": _as_json(total)}
                continue
            if len(models) != 1:
                print(f"error: suite {suite} takes one --model", file=sys.stderr)
                return 2
            results = evaluate_suite(args.model[0], suite, base=base, test=test, count=args.count,
                                     duration_s=args.duration, workers=args.jobs or None,
                                     progress=_progress(suite, False), family=args.family,
                                     paper=not args.no_paper)
            for r in results:
                _print(r)
            all_results[suite] = {r.label: _as_json(r) for r in results}
        if args.json:
            Path(args.json).write_text(json.dumps(all_results, indent=1) + "\n", encoding="utf-8")
        if args.record:
            for m in models:
                ev = dict(m.card.evaluation)
                suites = ev.setdefault("suites", {})
                for name, res in all_results.items():
                    # merged per label: each held-out family (or airframe variant) keeps its own
                    merged = suites.get(name) if isinstance(suites.get(name), dict) else {}
                    suites[name] = {**merged, **res}
                save_model(m.path, replace(m.card, evaluation=ev), m.weights)
        return 0
    except (CompanionError, ValueError) as exc:
        if isinstance(exc, ValueError) and not isinstance(exc, ModelError):
            print(f"error: {exc}", file=sys.stderr)
            return 2
        print(f"error: {exc}", file=sys.stderr)
        return 1


def _total(results: list[Any]) -> Any:
    from companion.train.evaluate import SuiteResult

    t = SuiteResult(results[0].suite, "all flights")
    for r in results:
        t.model.add(r.model)
        t.baseline.add(r.baseline)
        t.scenarios += r.scenarios
    return t


def _as_json(r: Any) -> dict[str, Any]:
    out = {"scenarios": r.scenarios, "model": r.model.summary(), "baseline": r.baseline.summary(),
           "missed": r.model.missed[:20], "false": r.model.false[:20]}
    if getattr(r, "paper", None) is not None:
        out["paper_network"] = r.paper.summary()
    if getattr(r, "roc", None):
        out["roc"] = {k: [{"at": v, "detected": sc.detected, "interactions": sc.interactions,
                           "false_detections": sc.false_detections, "negatives": sc.negatives,
                           "negatives_fired": sc.negatives - sc.negatives_clear} for v, sc in pts]
                      for k, pts in r.roc.items()}
    return out


def _print(r: Any) -> None:
    m, b = r.model, r.baseline

    def lat(s: Any) -> str:
        return f"{s.latency(0.5):.2f} / {s.latency(0.95):.2f} s" if s.latencies_s else "-"

    print(f"\n## {r.suite} ({r.label}): {r.scenarios} scenarios")
    print("|  | LSTM: predicted false | LSTM: predicted true | baseline: predicted false "
          "| baseline: predicted true |")
    print("|---|---|---|---|---|")
    print(f"| actual false (negatives) | {m.negatives_clear} | {m.negatives - m.negatives_clear} | "
          f"{b.negatives_clear} | {b.negatives - b.negatives_clear} |")
    print(f"| actual true (interactions) | {m.interactions - m.detected} | {m.detected} | "
          f"{b.interactions - b.detected} | {b.detected} |")
    rec = f"{100 * m.recall:.1f}%" if m.interactions else "-"
    brec = f"{100 * b.recall:.1f}%" if b.interactions else "-"
    print(f"\nLSTM: {rec} of interactions detected, {m.false_detections} false detections "
          f"({m.false_in_positives} of them beside an interaction), latency p50/p95 {lat(m)}")
    print(f"baseline: {brec} detected, {b.false_detections} false detections, latency p50/p95 {lat(b)}")
    p = getattr(r, "paper", None)
    if p is not None:
        prec = f"{100 * p.recall:.1f}%" if p.interactions else "-"
        print(f"paper's network: {prec} detected, {p.false_detections} false detections "
              f"({p.negatives - p.negatives_clear} of {p.negatives} negatives fired), "
              f"latency p50/p95 {lat(p)}")
    if m.by_length:
        cols = [(k, m.by_length[k], b.by_length.get(k, [0, 0]),
                 p.by_length.get(k, [0, 0]) if p is not None else None) for k in sorted(m.by_length)]
        print("by length: " + "; ".join(
            f"{k[3:]}: LSTM {d[0]}/{d[1]}, baseline {e[0]}/{e[1]}" + (f", paper {q[0]}/{q[1]}" if q else "")
            for k, d, e, q in cols))
    for k, pts in (getattr(r, "roc", None) or {}).items():
        if pts and pts[0][1].interactions + pts[0][1].negatives:
            unit = ("P >" if k == "model" else "F >= (N)" if k.startswith("observer")
                    else "e_z > (m)" if r.suite != "syt" else "|yaw| > (rad)")
            print(f"ROC {k} ({unit}: found/interactions, false detections per 100 negatives): " + "; ".join(
                f"{v:g}: {sc.detected}/{sc.interactions}, "
                f"{100.0 * sc.false_detections / max(sc.negatives, 1):.0f}" for v, sc in pts))
    if m.missed:
        print(f"missed: {', '.join(m.missed[:8])}{' …' if len(m.missed) > 8 else ''}")
    if m.false:
        print(f"false: {', '.join(m.false[:8])}{' …' if len(m.false) > 8 else ''}")
