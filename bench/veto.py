"""What vetoes a pull: each model's P over held-out pulls, and again with a feature clipped to
the hover's (run by hand; prints a table).

For each pull of a family (default: the blind judge, ``companion.sim.blind_people``) the peak
e_z and observed force, and each model's highest P inside the pull (to 0.5 s after it), as it
ran and with the tilt clipped to :data:`HOVER_TILT_RAD`, ‖a‖ to :data:`HOVER_ACC_M_S2`, or
both. A pull a model misses at face value and finds clipped is vetoed by that feature: the
networks learnt that only negatives tilt or jolt the drone (docs/results.md, "What was tried
next").

    .venv/bin/python bench/veto.py --model models/sdp [--model DIR ...] [--family blind]
        [--seeds 160000:160050]

The seeds default to the holdout-family suite's positives (``companion evaluate --suite
holdout-family``: seeds from 160 000, the first half of the count pulls).
"""

from __future__ import annotations

import argparse
from concurrent.futures import ProcessPoolExecutor
from dataclasses import replace
from pathlib import Path

import numpy as np

from companion.detector import Detector
from companion.messages import Received
from companion.model import load_model
from companion.observer import ForceObserver
from companion.pipeline import FeatureBatch, FeaturePipeline
from companion.profile import load_profile
from companion.sim.people import PeopleConfig
from companion.sim.scenarios import simulate

ROOT = Path(__file__).resolve().parent.parent
HOVER_TILT_RAD = 0.015  # a hover's tilt on the base (its sway, TID domain)
HOVER_ACC_M_S2 = 1.0  # a hover's ‖a‖ on the base (vibration and sway)
CLIPS = ("as flown", "tilt clipped", "|a| clipped", "both")


def _clip(b: FeatureBatch, how: str) -> FeatureBatch:
    tid = dict(b.tid)
    if how in ("tilt clipped", "both") and "tilt" in tid:
        tid["tilt"] = np.minimum(tid["tilt"], HOVER_TILT_RAD)
    if how in ("|a| clipped", "both") and "acc_norm" in tid:
        tid["acc_norm"] = np.minimum(tid["acc_norm"], HOVER_ACC_M_S2)
    return replace(b, tid=tid)


def one(args: tuple[str, int, tuple[str, ...]]) -> tuple[int, float, float, float, list[list[float]]]:
    family, seed, models = args
    base = load_profile(ROOT / "airframes" / "qdrone-base.yaml")
    r = simulate(base, "sdp", seed, duration_s=16.0, people=PeopleConfig(families=(family,)))
    batches = [b for bs in FeaturePipeline(base, base).stream(Received(1, 1, m) for _, m in r.messages)
               for b in bs]
    ev = next(e for e in r.describe()["events"] if "pulls_ms" in e)
    a, b = ev["start_ms"] * 1e3, ev["end_ms"] * 1e3 + 5e5
    observer = ForceObserver.for_profile(base)
    t = np.concatenate([x.time_us for x in batches])
    e_z = np.concatenate([x.tid["e_z"] for x in batches])
    force = observer.run(e_z)
    inside = (t >= a) & (t <= b)
    peaks: list[list[float]] = []
    for path in models:
        row = []
        for how in CLIPS:
            det = Detector(load_model(path))
            det.trace = []
            for x in batches:
                det.push(_clip(x, how))
            tp = np.concatenate([q for q, _ in det.trace])
            p = np.concatenate([q for _, q in det.trace])
            w = (tp >= a) & (tp <= b)
            row.append(float(p[w].max()) if w.any() else float("nan"))
        peaks.append(row)
    return seed, (ev["end_ms"] - ev["start_ms"]) / 1e3, float(np.nanmax(e_z[inside])), \
        float(np.nanmax(force[inside])), peaks


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--model", action="append", required=True)
    ap.add_argument("--family", default="blind")
    ap.add_argument("--seeds", default="160000:160050", help="A:B, the seeds of the pulls")
    ap.add_argument("--jobs", type=int, default=2)
    a = ap.parse_args()
    lo, hi = (int(v) for v in a.seeds.split(":"))
    jobs = [(a.family, s, tuple(a.model)) for s in range(lo, hi)]
    with ProcessPoolExecutor(a.jobs) as pool:
        rows = sorted(pool.map(one, jobs), key=lambda r: r[2])
    names = [Path(m).name for m in a.model]
    head = " | ".join(f"{n}: {c}" for n in names for c in CLIPS)
    print(f"| seed | pull s | peak e_z cm | peak force N | {head} |")
    print("|" + "---|" * (4 + len(names) * len(CLIPS)))
    for seed, dur, ez, f, peaks in rows:
        cells = " | ".join(f"{p:.2f}" for row in peaks for p in row)
        print(f"| {seed} | {dur:.2f} | {100 * ez:.1f} | {f:.2f} | {cells} |")
    print("\nfound at P > 0.9 (pulls of", len(rows), "):")
    for i, n in enumerate(names):
        found = [sum(r[4][i][k] > 0.9 for r in rows) for k in range(len(CLIPS))]
        print(f"  {n}: " + ", ".join(f"{c} {k}" for c, k in zip(CLIPS, found, strict=True)))


if __name__ == "__main__":
    main()
