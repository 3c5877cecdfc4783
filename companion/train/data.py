"""Training and evaluation data: scenarios (simulated or real) as detector steps with targets.

A :class:`Recording` is one whole scenario or flight, already through the product's front half
(simulated MAVLink messages → :class:`~companion.pipeline.FeaturePipeline` → TID, or a real
flight's CSV → the same features → TID) and through :class:`~companion.detector.Steps`: every
TID feature at the detector's step rate, the autopilot time of each step, and the labelled
interactions. Targets and scoring are functions of a recording and an ISP, so one set of
recordings serves every feature subset and every ISP.

Splits are by whole recording (:func:`split`): a scenario or flight is in one of train,
validation or test, never cut between them.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from companion.detector import Steps
from companion.errors import DatasetError
from companion.features import References, compute
from companion.messages import Received
from companion.observer import FORCE_FEATURE, ForceObserver
from companion.pipeline import FeaturePipeline, concat, to_tid
from companion.profile import Profile
from companion.resample import AlignedBatch
from companion.tid import FEATURES, TidTransform

Array = NDArray[np.float64]

__all__ = [
    "ALL_FEATURES",
    "Interaction",
    "Recording",
    "real_flight",
    "real_flights",
    "simulate_recordings",
    "split",
    "targets",
]

ALL_FEATURES: tuple[str, ...] = (*FEATURES, FORCE_FEATURE)
"""Every TID feature, and the force observed from the e_z steps (:data:`~companion.observer.FORCE_FEATURE`,
through the base's altitude loop: what the detector computes for a model with that input)."""


@dataclass(frozen=True, slots=True)
class Interaction:
    """A labelled deliberate interaction, autopilot time in µs; ``pulls`` each pull or turn."""

    kind: str
    start_us: float
    end_us: float
    pulls: tuple[tuple[float, float], ...]


@dataclass(frozen=True, slots=True)
class Recording:
    """One scenario or flight at the detector's step rate (all TID features, in ALL_FEATURES order)."""

    name: str  # e.g. "f550-hexa/sdp+wind/s00012" or "real/syt-flight2"
    airframe: str
    source: str  # "sim" | "real"
    scenario: str
    seed: int
    time_us: Array  # (n,)
    x: Array  # (n, len(ALL_FEATURES)) float32
    interactions: tuple[Interaction, ...]
    disturbances: tuple[str, ...]

    def features(self, names: Sequence[str]) -> Array:
        idx = [ALL_FEATURES.index(f) for f in names]
        out: Array = self.x[:, idx]
        return out


def _steps_of(time_us: Array, tid: dict[str, Array], decimation: int, base: Profile) -> tuple[Array, Array]:
    """The longest complete run of detector steps (the detector restarts at every gap), with the
    force observed from its e_z steps by the base's altitude loop, from rest at its first step."""
    names = tuple(FEATURES)
    x = np.column_stack([tid[f] for f in names])
    segs = Steps(names, decimation).push_arrays(time_us, x, True)
    runs: list[tuple[Array, Array]] = []
    for s in segs:
        if s.start or not runs:
            runs.append((s.time_us, s.x))
        else:
            t0, x0 = runs[-1]
            runs[-1] = (np.concatenate([t0, s.time_us]), np.vstack([x0, s.x]))
    if not runs:
        return np.zeros(0), np.zeros((0, len(ALL_FEATURES)), np.float32)
    t, xs = max(runs, key=lambda r: len(r[0]))
    force = ForceObserver.for_profile(base, 1000.0 / decimation).run(xs[:, names.index("e_z")])
    return t, np.column_stack([xs, force]).astype(np.float32)


# --------------------------------------------------------------------------------------------
# Simulated scenarios


@dataclass(frozen=True, slots=True)
class SimJob:
    airframe: Profile
    base: Profile
    scenario: str
    seed: int
    duration_s: float
    decimation: int
    transform: bool = True  # False: the airframe's own features (no TID), for the transfer suite
    people: str = "force"
    families: tuple[str, ...] = ("classic",)  # the families of people (companion.sim.people)


def simulate_one(job: SimJob) -> Recording:
    from dataclasses import replace as dc_replace

    from companion.sim.people import PeopleConfig
    from companion.sim.scenarios import simulate

    people = dc_replace(PeopleConfig(), model=job.people, families=job.families)  # type: ignore[arg-type]
    r = simulate(job.airframe, job.scenario, job.seed, duration_s=job.duration_s, people=people)
    base = job.base if job.transform else job.airframe
    pipe = FeaturePipeline(job.airframe, base)
    fb = concat(pipe.run(Received(1, 1, m) for _, m in r.messages))
    t, x = _steps_of(fb.time_us, fb.tid, job.decimation, base)
    d = r.describe()
    inter = tuple(
        Interaction(e["kind"], e["start_ms"] * 1000.0, e["end_ms"] * 1000.0,
                    tuple((a * 1000.0, b * 1000.0) for a, b in e["pulls_ms"]))
        for e in d["events"] if "pulls_ms" in e)
    dist = tuple(e["kind"] for e in d["events"] if "pulls_ms" not in e)
    tag = "" if job.transform else "(no TID)"
    return Recording(f"{job.airframe.name}{tag}/{job.scenario}/s{job.seed:05d}", job.airframe.name, "sim",
                     job.scenario, job.seed, t, x, inter, dist)


def simulate_recordings(jobs: Sequence[SimJob], *, workers: int | None = None,
                        progress: Callable[[int, int], None] | None = None,
                        cache: str | Path | None = None) -> list[Recording]:
    """Simulate and process every job (in ``workers`` processes); results in job order.

    ``cache``: a folder of recordings already made, keyed by everything that defines one (the
    profiles' bytes, the job, and the source of the simulator and the feature path), so a
    change to any of them simulates again.
    """
    n = len(jobs)
    workers = workers if workers is not None else min(os.cpu_count() or 1, 8)
    out: list[Recording | None] = [None] * n
    keys = [_cache_key(j) for j in jobs] if cache is not None else []
    todo = list(range(n))
    if cache is not None:
        todo = []
        for i, k in enumerate(keys):
            rec = _cache_read(Path(cache) / f"{k}.npz")
            if rec is None:
                todo.append(i)
            else:
                out[i] = rec
    done = n - len(todo)

    def finish(i: int, rec: Recording) -> None:
        nonlocal done
        out[i] = rec
        if cache is not None:
            _cache_write(Path(cache) / f"{keys[i]}.npz", rec)
        done += 1
        if progress:
            progress(done, n)

    if workers <= 1 or len(todo) <= 1:
        for i in todo:
            finish(i, simulate_one(jobs[i]))
    else:
        with ProcessPoolExecutor(max_workers=workers) as pool:
            made = pool.map(simulate_one, [jobs[i] for i in todo], chunksize=4)
            for i, rec in zip(todo, made, strict=True):
                finish(i, rec)
    if progress and not todo:
        progress(n, n)
    return [r for r in out if r is not None]


_SOURCE_HASH: list[str] = []


#: the modules a recording is made by (the simulator, the feature path, the detector's steps)
_MAKERS = ("sim/*.py", "pipeline.py", "features.py", "tid.py", "resample.py", "frames.py", "profile.py",
           "messages.py", "loopmodel.py", "detector.py", "observer.py", "sos.py", "train/data.py")


def _source_hash() -> str:
    """sha256 of the package source that makes a recording (:data:`_MAKERS`)."""
    if not _SOURCE_HASH:
        root = Path(__file__).resolve().parents[1]
        h = hashlib.sha256()
        for p in sorted({p for pattern in _MAKERS for p in root.glob(pattern)}):
            h.update(p.relative_to(root).as_posix().encode())
            h.update(p.read_bytes())
        _SOURCE_HASH.append(h.hexdigest())
    return _SOURCE_HASH[0]


def _cache_key(j: SimJob) -> str:
    h = hashlib.sha256(_source_hash().encode())
    for prof in (j.airframe, j.base):
        try:
            h.update(Path(prof.path).read_bytes())
        except OSError:
            h.update(repr(prof).encode())
    key: list[Any] = [j.scenario, j.seed, j.duration_s, j.decimation, j.transform, j.people]
    if j.families != ("classic",):
        key.append(list(j.families))
    h.update(json.dumps(key).encode())
    return h.hexdigest()[:32]


def _cache_write(path: Path, rec: Recording) -> None:
    meta = {"name": rec.name, "airframe": rec.airframe, "source": rec.source, "scenario": rec.scenario,
            "seed": rec.seed, "disturbances": list(rec.disturbances),
            "interactions": [[i.kind, i.start_us, i.end_us, [list(p) for p in i.pulls]]
                             for i in rec.interactions]}
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(".tmp.npz")
        np.savez(tmp, time_us=rec.time_us, x=rec.x, meta=np.asarray(json.dumps(meta)))
        os.replace(tmp, path)
    except OSError:
        pass  # a cache that cannot be written only costs time


def _cache_read(path: Path) -> Recording | None:
    if not path.is_file():
        return None
    try:
        with np.load(path, allow_pickle=False) as z:
            meta = json.loads(str(z["meta"]))
            t, x = z["time_us"], z["x"]
        inter = tuple(Interaction(k, float(a), float(b), tuple((float(p), float(q)) for p, q in pulls))
                      for k, a, b, pulls in meta["interactions"])
        return Recording(meta["name"], meta["airframe"], meta["source"], meta["scenario"], int(meta["seed"]),
                         t, x, inter, tuple(meta["disturbances"]))
    except (OSError, ValueError, KeyError, TypeError):
        return None  # unreadable: simulate again


# --------------------------------------------------------------------------------------------
# Real flights (the paper's QDrone, ../shared/data/qdrone-real)

_REAL_COLUMNS = ("t_s", "e_z_m", "xacc", "yacc", "zacc", "roll", "pitch", "yaw",
                 "motor1", "motor2", "motor3", "motor4", "label")


def real_flight(path: str | Path, base: Profile, decimation: int) -> Recording:
    """A real flight of the base airframe, one row a TID sample, through the same features.

    The CSV (format in ../shared/data/qdrone-real/README.md) carries e_z, the body specific
    force, Euler angles and normalised motor commands: they become an aligned batch with
    the altitude reference at e_z = 0, the motors as PWM on the profile's range, body rates from
    the Euler angles. The hover references (yaw, yaw output, ‖a‖) are the means of the first
    ``hover_settle_s`` (the flights start hovering, the take-off cut off). The flight is the
    base's own, so its TID transform is the identity; it is applied all the same.
    """
    p = Path(path)
    try:
        d = np.genfromtxt(p, delimiter=",", names=True)
    except (OSError, ValueError) as exc:
        raise DatasetError(p, f"cannot read the flight CSV: {exc}") from None
    names = d.dtype.names or ()
    missing = [c for c in _REAL_COLUMNS if c not in names]
    if missing:
        raise DatasetError(p, f"missing column(s) {', '.join(missing)}; expected {', '.join(_REAL_COLUMNS)}")
    t = np.asarray(d["t_s"], dtype=np.float64)
    if len(t) < 10 or not np.all(np.diff(t) > 0):
        raise DatasetError(p, "t_s must increase from row to row (one row a sample)")
    rate = 1.0 / float(np.median(np.diff(t)))
    if abs(rate - 1000.0) > 10.0:
        raise DatasetError(p, f"rows at {rate:.1f} Hz; expected the 1 kHz TID rate")
    mot = base.motors
    span = mot.pwm_max - mot.pwm_min
    roll, pitch, yaw = (np.asarray(d[k], np.float64) for k in ("roll", "pitch", "yaw"))
    dt = np.gradient(t)
    fields = {
        "roll": roll, "pitch": pitch, "yaw": yaw,
        "rollspeed": np.gradient(roll) / dt, "pitchspeed": np.gradient(pitch) / dt,
        "yawspeed": np.gradient(np.unwrap(yaw)) / dt,
        "xacc": np.asarray(d["xacc"], np.float64), "yacc": np.asarray(d["yacc"], np.float64),
        "zacc": np.asarray(d["zacc"], np.float64),
        "z": np.asarray(d["e_z_m"], np.float64), "vz": np.gradient(np.asarray(d["e_z_m"], np.float64)) / dt,
        "vx": np.zeros_like(t), "vy": np.zeros_like(t),
        "target_z": np.zeros_like(t), "target_vz": np.zeros_like(t),
    }
    for i in range(len(mot.spin)):
        fields[f"servo{i + 1}"] = mot.pwm_min + span * np.asarray(d[f"motor{i + 1}"], np.float64)
    time_us = np.round(t * 1e6)
    batch = AlignedBatch(time_us, fields, True)
    w = max(1, round(base.safety.hover_settle_s * 1000.0))
    zero = compute(batch, References(z_ned=0.0, yaw=0.0, yaw_out=0.0, acc_norm=0.0), mot)
    refs = References(z_ned=0.0, yaw=float(np.mean(np.unwrap(yaw[:w]))),
                      yaw_out=float(np.mean(zero["yaw_out"][:w])),
                      acc_norm=float(np.mean(zero["acc_norm"][:w])),
                      e_z_acc=float(np.mean(zero["e_z_acc"][:w])))
    phys = compute(batch, refs, mot)
    tid = to_tid(TidTransform(base, base, 1000.0), phys, refs, {})
    steps_t, steps_x = _steps_of(time_us, tid, decimation, base)
    label = np.asarray(d["label"]) > 0.5
    edges = np.flatnonzero(np.diff(np.concatenate([[False], label, [False]]).astype(np.int8)))
    inter = tuple(Interaction("syt", float(time_us[a]), float(time_us[min(b, len(t) - 1)]),
                              ((float(time_us[a]), float(time_us[min(b, len(t) - 1)])),))
                  for a, b in zip(edges[::2], edges[1::2], strict=True))
    return Recording(f"real/{p.stem}", base.name, "real", p.stem, 0, steps_t, steps_x, inter, ())


def real_flights(folder: str | Path, base: Profile, decimation: int,
                 exclude: Sequence[str] = ()) -> list[Recording]:
    """Every ``*.csv`` flight of ``folder`` (sorted), leaving out the names in ``exclude``."""
    f = Path(folder)
    if not f.is_dir():
        raise DatasetError(f, "no such folder of real flights")
    files = sorted(f.glob("*.csv"))
    unknown = sorted(set(exclude) - {p.stem for p in files})
    if unknown:
        raise DatasetError(f, f"cannot exclude {', '.join(unknown)}: no such flight "
                              f"(have {', '.join(p.stem for p in files)})")
    return [real_flight(p, base, decimation) for p in files if p.stem not in exclude]


# --------------------------------------------------------------------------------------------
# Targets and splits


def onset_us(inter: Interaction, isp: str, delay_s: float) -> float:
    """When the ISP is complete enough to call: the first pull (SDP), the second (CDDP), the
    turn (SYT), plus ``delay_s``."""
    k = 1 if isp == "cddp" and len(inter.pulls) > 1 else 0
    return inter.pulls[k][0] + delay_s * 1e6 if inter.pulls else inter.start_us + delay_s * 1e6


def evidence_us(rec: Recording, inter: Interaction, isp: str, delay_s: float) -> float:
    """When the ISP can be told from the telemetry: :func:`onset_us`, or for a pull (SDP, CDDP)
    the moment its e_z has come half-way to its peak in the pull, whichever is later.

    A slow pull (a 4 s ramp) shows nothing 0.3 s in: a target of 1 there teaches the network
    that the hover is a pull. The pull's peak is taken from the recording's own e_z (TID
    domain) inside the pull; a pull with no rise in e_z keeps the plain onset."""
    t0 = onset_us(inter, isp, delay_s)
    if isp not in ("sdp", "cddp") or not inter.pulls:
        return t0
    a, b = inter.pulls[1 if isp == "cddp" and len(inter.pulls) > 1 else 0]
    inside = (rec.time_us >= a) & (rec.time_us <= b)
    if not inside.any():
        return t0
    e_z = rec.x[inside, ALL_FEATURES.index("e_z")].astype(np.float64)
    before = rec.x[(rec.time_us < a) & (rec.time_us >= a - 1e6), ALL_FEATURES.index("e_z")]
    rise = e_z - (float(np.median(before)) if len(before) else 0.0)
    peak = float(np.max(rise))
    if not np.isfinite(peak) or peak <= 0.0:
        return t0
    half = rec.time_us[inside][int(np.argmax(rise >= 0.5 * peak))]
    return max(t0, float(half))


def targets(rec: Recording, isp: str, delay_s: float) -> NDArray[np.float32]:
    """1 from the evidence of each interaction of kind ``isp`` (:func:`evidence_us`) to its
    end, else 0."""
    y = np.zeros(len(rec.time_us), np.float32)
    for it in rec.interactions:
        if it.kind == isp:
            y[(rec.time_us >= evidence_us(rec, it, isp, delay_s)) & (rec.time_us <= it.end_us)] = 1.0
    return y


def split(recs: Sequence[Recording], fractions: tuple[float, float, float] = (0.5, 0.25, 0.25),
          salt: str = "") -> tuple[list[Recording], list[Recording], list[Recording]]:
    """Whole recordings into train / validation / test, by a hash of the name: deterministic,
    stratified per (airframe, scenario) so every kind of scenario is on every side."""
    groups: dict[tuple[str, str], list[Recording]] = {}
    for r in recs:
        groups.setdefault((r.airframe, r.scenario), []).append(r)
    out: tuple[list[Recording], list[Recording], list[Recording]] = ([], [], [])
    for key in sorted(groups):
        g = sorted(groups[key], key=lambda r: hashlib.sha256((salt + r.name).encode()).hexdigest())
        n = len(g)
        n_train = max(1, math.floor(n * fractions[0] + 0.5)) if n else 0
        n_val = math.floor(n * fractions[1] + 0.5) if n > 2 else (1 if n == 2 else 0)
        out[0].extend(g[:n_train])
        out[1].extend(g[n_train:n_train + n_val])
        out[2].extend(g[n_train + n_val:])
    return out
