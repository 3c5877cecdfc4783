"""Held-out evaluation suites, run through the streaming path, scored per event.

Every scenario of a suite is simulated with a seed from
:data:`~companion.train.recipes.EVAL_SEED_START` on (never used in training), its MAVLink
messages go through :class:`~companion.pipeline.FeaturePipeline` batch by batch as a live link
would deliver them, and each batch through the numpy :class:`~companion.detector.Detector`.
Beside the model, the baseline a user would try first runs on the same steps: a plain
threshold on e_z (pull down) or |yaw| (twist), held for the same persistence, its threshold the
highest-recall one with no false detection on the training split (recorded in the card).

Suites (positives are the model's own ISP, e.g. ``sdp`` for the SDP model):

============  =========================================================================
base          the base airframe; 1 interaction for 4 non-interactions (paper: 10/40)
wind          5 m/s mean wind with gusts, with and without an interaction (1:1)
moving        the vehicle moving at 10 cm/s (1:1)
cddp-vs-sdp   double pulls and single pulls, for the CDDP model (1:1)
transfer      the hexarotor, 1:1, through the TID and again without it (the same runs)
syt           twists against pushes, brushes, collisions, wind (1:1)
real-syt      the real QDrone flights each model was not trained on (its card says which)
holdout-      people of one family the model was never trained on (``family``; default
family        ``blind``, the judge written blind: :mod:`companion.sim.blind_people`), 1:1
============  =========================================================================

Where the paper's own network is found (:mod:`companion.train.papernet`), SDP suites also run it
on the same TID stream, at 1 kHz as it flew, with its own decision rule: its column stands
beside the model's and the threshold's.
"""

from __future__ import annotations

import functools
import os
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from companion.detector import Detector, Segment, Steps
from companion.errors import ModelError
from companion.messages import Received
from companion.model import Model, load_model
from companion.observer import ForceObserver, SustainedForce
from companion.pipeline import FeaturePipeline
from companion.profile import Profile
from companion.train.data import Interaction, Recording, real_flights
from companion.train.fit import baseline_signal, threshold_fired
from companion.train.recipes import EVAL_SEED_START
from companion.train.scoring import Score, score_recording

__all__ = ["SUITES", "SuiteResult", "evaluate_real", "evaluate_suite", "paper_available", "plan_suite",
           "trained_families"]

SUITES: dict[str, str] = {
    "base": "the base airframe, 1 interaction for 4 non-interactions",
    "wind": "5 m/s mean wind with gusts",
    "moving": "moving at 10 cm/s",
    "cddp-vs-sdp": "double pulls against single pulls (CDDP model)",
    "transfer": "the hexarotor, with and without the TID transform",
    "syt": "twists against pushes, brushes, collisions and wind",
    "real-syt": "the real QDrone flights the model was not trained on",
    "holdout-family": "people of a family the model was not trained on (default: the blind judge)",
}
_BASE_NEG = ("hover", "push", "knock", "collision", "brush", "push+knock", "push+collision+brush")
_SUITE_SEED = {"base": 0, "wind": 10_000, "moving": 20_000, "cddp-vs-sdp": 30_000, "transfer": 40_000,
               "syt": 50_000, "holdout-family": 60_000}


@dataclass(frozen=True, slots=True)
class EvalJob:
    model_path: str
    airframe: Profile
    base: Profile
    scenario: str
    seed: int
    duration_s: float
    wind_m_s: float | None
    transform: bool
    families: tuple[str, ...] = ("classic",)
    paper: bool = False  # also run the paper's network (SDP)


@dataclass
class SuiteResult:
    suite: str
    label: str  # e.g. "with TID"
    model: Score = field(default_factory=Score)
    baseline: Score = field(default_factory=Score)
    scenarios: int = 0
    paper: Score | None = None  # the paper's own network, where it ran
    #: "model" / "threshold": (operating point, score) for each of ROC_P / ROC_E_Z_M (ROC_YAW_RAD)
    roc: dict[str, list[tuple[float, Score]]] = field(default_factory=dict)


#: the blind judge's own touches, negatives of its holdout-family suite beside the base's
_BLIND_NEG = ("blind-knock", "blind-push", "blind-brush", "blind-collision", "blind-steady")
#: the holdout-family suite's scenarios last at least this long (a blind contact can last 7 s)
HOLDOUT_MIN_S = 16.0


def plan_suite(suite: str, isp: str, count: int,
               family: str = "blind") -> list[tuple[str, int, float | None, str]]:
    """(scenario, seed, wind, airframe key) for every run of a suite; airframe key "base" or "test"."""
    if suite not in _SUITE_SEED:
        raise ValueError(f"unknown suite {suite!r}; expected one of {', '.join(SUITES)}")
    seed0 = EVAL_SEED_START + _SUITE_SEED[suite]
    if suite == "cddp-vs-sdp" and isp != "cddp":
        raise ModelError("(suite)", f"the cddp-vs-sdp suite is for a CDDP model; this model detects {isp}")
    if suite == "base":
        n_pos = count // 5
        pos, neg = [isp], list(_BASE_NEG)
    elif suite == "wind":
        n_pos = count // 2
        pos, neg = [f"{isp}+wind"], ["wind", "wind+push", "wind+knock", "wind+brush"]
    elif suite == "moving":
        n_pos = count // 2
        pos, neg = [f"{isp}+move"], ["move", "move+push", "move+knock"]
    elif suite == "cddp-vs-sdp":
        n_pos = count // 2
        pos, neg = ["cddp"], ["sdp"]
    elif suite == "holdout-family":
        n_pos = count // 2
        pos = [isp]
        neg = [*_BASE_NEG, "wind", "wind+knock", *(["sdp"] if isp == "cddp" else []),
               *(_BLIND_NEG if family == "blind" else ())]
    elif suite == "transfer":
        n_pos = count // 2
        pos, neg = [isp], list(_BASE_NEG)
    else:  # syt
        n_pos = count // 2
        pos, neg = [f"{isp}", f"{isp}+wind"], ["brush", "push", "collision", "wind+brush", "push+knock"]
    wind = 5.0 if suite == "wind" else None
    key = "test" if suite == "transfer" else "base"
    runs = []
    for k in range(count):
        names = pos if k < n_pos else neg
        j = k if k < n_pos else k - n_pos
        s = names[j % len(names)]
        runs.append((s, seed0 + k, wind if "wind" in s else None, key))
    return runs


@functools.lru_cache(maxsize=4)
def _model(path: str) -> Model:
    return load_model(path)


def _baseline_of(model: Model) -> tuple[str, float] | None:
    b = model.card.evaluation.get("baseline")
    if not isinstance(b, dict) or "feature" not in b or "threshold" not in b:
        return None
    return str(b["feature"]), float(b["threshold"])


@functools.lru_cache(maxsize=1)
def _paper() -> Any:
    from companion.train import papernet

    return papernet.PaperWeights.load(papernet.PAPER_NETWORK_DIR)


def paper_available() -> str | None:
    """None where the paper's network can run here, else why not (one line)."""
    try:
        _paper()
    except (ImportError, ModelError) as exc:
        return str(exc)
    return None


#: the operating points of the ROC reported beside each suite's own decision: the model's P
#: thresholds and the plain threshold's (m of e_z; rad of |yaw| for twists), each held for the
#: model's persistence
ROC_P: tuple[float, ...] = (0.5, 0.7, 0.8, 0.9, 0.95, 0.98, 0.99)
ROC_E_Z_M: tuple[float, ...] = (0.02, 0.03, 0.05, 0.08, 0.12, 0.16)
ROC_YAW_RAD: tuple[float, ...] = (0.05, 0.1, 0.15, 0.2, 0.3)
#: the observed force's rule (:mod:`companion.observer`, SDP/CDDP): newtons, each held for
#: every one of ROC_HOLD_S
ROC_FORCE_N: tuple[float, ...] = (0.5, 0.75, 1.0, 1.5, 2.0, 3.0, 4.0)
ROC_HOLD_S: tuple[float, ...] = (0.3, 0.6)
#: ... and against the recent calm (``noise_k`` of :class:`~companion.observer.SustainedForce`),
#: each held for every one of ROC_HOLD_S
ROC_CALM_K = 4.0


def _observer_rocs() -> dict[str, tuple[float, float]]:
    """The ROC rows of the observed force: label → (hold s, the calm's multiple)."""
    rows = {f"observer {h:g} s": (h, 0.0) for h in ROC_HOLD_S}
    rows.update({f"observer {h:g} s, {ROC_CALM_K:g}× the calm": (h, ROC_CALM_K) for h in ROC_HOLD_S})
    return rows

JobResult = tuple[str, tuple[Interaction, ...], list[float], list[float], list[float] | None,
                  dict[str, list[list[float]]]]


def run_job(job: EvalJob) -> JobResult:
    """One scenario through the streaming path: (name, interactions, model, baseline and paper
    network detection times, µs; the paper's None where it did not run)."""
    from companion.sim.people import PeopleConfig
    from companion.sim.scenarios import simulate

    model = _model(job.model_path)
    r = simulate(job.airframe, job.scenario, job.seed, duration_s=job.duration_s, wind_m_s=job.wind_m_s,
                 people=PeopleConfig(families=job.families))
    pipe = FeaturePipeline(job.airframe, job.base if job.transform else job.airframe)
    det = Detector(model)
    b = _baseline_of(model)
    bsteps = Steps(("yaw",) if b is not None and b[0] == "|yaw|" else ("e_z",), model.card.decimation)
    is_yaw = b is not None and b[0] == "|yaw|"
    runs: list[tuple[list[np.ndarray[Any, Any]], list[np.ndarray[Any, Any]]]] = []
    fired: list[float] = []
    paper: Any = None
    paper_fired: list[float] | None = None
    if job.paper:
        from companion.train.papernet import WARM_S, PaperDetector

        paper, paper_fired = PaperDetector(_paper(), warm_s=WARM_S), []
    det.trace = []
    observer = None if is_yaw else ForceObserver.for_profile(job.base)
    forces: list[tuple[np.ndarray[Any, Any], np.ndarray[Any, Any]]] = []
    for batches in pipe.stream(Received(1, 1, m) for _, m in r.messages):
        for batch in batches:
            fired.extend(d.time_us for d in det.push(batch))
            if observer is not None:
                forces.append((batch.time_us, observer.run(batch.tid["e_z"])))
            if paper is not None and paper_fired is not None:
                v = batch.tid
                got, _ = paper.push(batch.time_us, v["e_z"], v["xacc"], v["yacc"], v["zacc"], v["roll"],
                                    v["pitch"], v["yaw"])
                paper_fired.extend(float(t) for t in got)
            for seg in bsteps.push(batch):
                if seg.start or not runs:  # the baseline's rule restarts with the detector's
                    runs.append(([], []))
                runs[-1][0].append(seg.time_us)
                runs[-1][1].append(np.abs(seg.x[:, 0]) if is_yaw else seg.x[:, 0])
    base_fired: list[float] = []
    if b is not None:
        for ts, xs in runs:
            t, x = np.concatenate(ts), np.concatenate(xs)
            base_fired.extend(t[threshold_fired(x, b[1], model.card.persistence_steps)].tolist())
    roc: dict[str, list[list[float]]] = {"model": [], "threshold": []}
    if det.trace:
        t_p = np.concatenate([t for t, _ in det.trace])
        p = np.concatenate([q for _, q in det.trace])
        roc["model"] = [t_p[threshold_fired(p, thr, model.card.persistence_steps)].tolist() for thr in ROC_P]
    if runs:
        for thr in (ROC_YAW_RAD if is_yaw else ROC_E_Z_M):
            at: list[float] = []
            for ts, xs in runs:
                t, x = np.concatenate(ts), np.concatenate(xs)
                at.extend(t[threshold_fired(x, thr, model.card.persistence_steps)].tolist())
            roc["threshold"].append(at)
    if forces:
        t_f = np.concatenate([t for t, _ in forces])
        f_n = np.concatenate([f for _, f in forces])
        for label, (hold, k) in _observer_rocs().items():
            roc[label] = [SustainedForce(fn, hold, k).run(t_f, f_n) for fn in ROC_FORCE_N]
    d = r.describe()
    inter = tuple(Interaction(e["kind"], e["start_ms"] * 1000.0, e["end_ms"] * 1000.0,
                              tuple((a * 1000.0, c * 1000.0) for a, c in e["pulls_ms"]))
                  for e in d["events"] if "pulls_ms" in e)
    name = f"{job.airframe.name}/{job.scenario}/s{job.seed}"
    return name, inter, fired, base_fired, paper_fired, roc


def trained_families(model: Model) -> tuple[str, ...]:
    """The families of people a model was trained on (its card; before families: classic)."""
    people = model.card.training.get("people")
    if isinstance(people, dict) and isinstance(people.get("families"), list):
        return tuple(str(f) for f in people["families"])
    return ("classic",)


def evaluate_suite(model_path: str, suite: str, *, base: Profile, test: Profile, count: int = 500,
                   duration_s: float = 12.0, workers: int | None = None,
                   progress: Callable[[int, int], None] | None = None, family: str = "blind",
                   paper: bool = True) -> list[SuiteResult]:
    """Run one simulated suite; the transfer suite gives two results (with and without TID).

    ``family``: the held-out family of the holdout-family suite (the model must not have been
    trained on it); ``paper``: also run the paper's network where it is found (SDP)."""
    from companion.sim.people import FAMILIES

    model = _model(model_path)
    model.check_tid(base)
    isp = model.card.isp
    runs = plan_suite(suite, isp, count, family)
    _check_unseen(model, [seed for _, seed, _, _ in runs])
    families = trained_families(model)
    if suite == "holdout-family":
        if family not in FAMILIES:
            raise ValueError(f"unknown family {family!r}; expected one of {', '.join(FAMILIES)}")
        if family in families:
            raise ModelError(model.path, f"the model was trained on the {family!r} family "
                                         f"({', '.join(families)}): it cannot be held out")
        families = (family,)
        duration_s = max(duration_s, HOLDOUT_MIN_S)
    with_paper = paper and isp == "sdp" and paper_available() is None
    variants = [True, False] if suite == "transfer" else [True]
    jobs = [EvalJob(model_path, test if key == "test" else base, base, s, seed, duration_s, wind, tr,
                    families, with_paper)
            for tr in variants for s, seed, wind, key in runs]
    workers = workers if workers is not None else min(os.cpu_count() or 1, 8)
    label = f"family {family}" if suite == "holdout-family" else None
    results = {tr: SuiteResult(suite, label or ("with TID" if tr else "without TID"),
                               paper=Score() if with_paper else None) for tr in variants}
    grace = float(model.card.training.get("config", {}).get("grace_s", 0.5))
    outs: list[JobResult] = []
    if workers <= 1:
        for i, j in enumerate(jobs):
            outs.append(run_job(j))
            if progress:
                progress(i + 1, len(jobs))
    else:
        with ProcessPoolExecutor(max_workers=workers) as pool:
            for i, o in enumerate(pool.map(run_job, jobs, chunksize=4)):
                outs.append(o)
                if progress:
                    progress(i + 1, len(jobs))
    points: dict[str, tuple[float, ...]] = {"model": ROC_P,
                                            "threshold": ROC_YAW_RAD if isp == "syt" else ROC_E_Z_M}
    if isp != "syt":
        points.update({label: ROC_FORCE_N for label in _observer_rocs()})
    for res in results.values():
        res.roc = {k: [(v, Score()) for v in vs] for k, vs in points.items()}
    for j, (name, inter, fired, bfired, pfired, roc) in zip(jobs, outs, strict=True):
        res = results[j.transform]
        res.scenarios += 1
        for k, per_point in roc.items():
            for (_, sc), f in zip(res.roc[k], per_point, strict=False):
                sc.add(score_recording(name, inter, f, isp, grace))
        res.model.add(score_recording(name, inter, fired, isp, grace))
        res.baseline.add(score_recording(name, inter, bfired, isp, grace))
        if res.paper is not None and pfired is not None:
            res.paper.add(score_recording(name, inter, pfired, isp, grace))
    return [results[tr] for tr in variants]


def _check_unseen(model: Model, seeds: Sequence[int]) -> None:
    used = model.card.training.get("seeds")
    if isinstance(used, list) and len(used) == 2:
        lo, hi = int(used[0]), int(used[1])
        clash = [s for s in seeds if lo <= s < hi]
        if clash:
            raise ModelError(model.path, f"the suite's seeds {clash[0]}… were used in training "
                                         f"({lo} to {hi})")


def evaluate_real(model_paths: Sequence[str], folder: str | Path, base: Profile) -> list[SuiteResult]:
    """Each model on the real flights its card says it was not trained on (leave-one-flight-out
    when the models are the four trained each without one flight)."""
    out = []
    for mp in model_paths:
        model = _model(mp)
        model.check_tid(base)
        held = model.card.training.get("excluded_flights") or []
        if not held:
            raise ModelError(mp, "the card lists no excluded real flight: every flight was seen in training, "
                                 "so none can test it (train with --exclude-flight)")
        all_names = {p.stem for p in Path(folder).glob("*.csv")}
        recs = real_flights(folder, base, model.card.decimation, exclude=sorted(all_names - set(held)))
        res = SuiteResult("real-syt", f"{Path(mp).name}: {', '.join(held)}")
        grace = float(model.card.training.get("config", {}).get("grace_s", 0.5))
        b = _baseline_of(model)
        for rec in recs:
            fired = _detect_recording(model, rec)
            res.scenarios += 1
            res.model.add(score_recording(rec.name, rec.interactions, fired, model.card.isp, grace))
            if b is not None:
                _, sig = baseline_signal(rec, model.card.isp)
                bf = rec.time_us[threshold_fired(sig, b[1], model.card.persistence_steps)]
                res.baseline.add(score_recording(rec.name, rec.interactions, bf, model.card.isp, grace))
        out.append(res)
    return out


def _detect_recording(model: Model, rec: Recording) -> list[float]:
    det = Detector(model)
    p = det.probabilities(Segment(rec.time_us, rec.features(model.card.tid_inputs).astype(np.float64), True))
    return [float(rec.time_us[i]) for i in det.decision.run(p)]

