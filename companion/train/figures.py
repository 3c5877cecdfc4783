"""The figures of docs/results.md, in the style of the paper's: features, P and the detection
flag over time, for held-out scenarios run through the streaming path.

    python -m companion.train.figures --out docs/img

Each figure: the TID features the paper plots (e_z, ‖a‖, η; for a twist yaw and the yaw-loop
output), the detector's probability and its detection flag (the decision fired), with the
labelled interaction shaded. Seeds are evaluation seeds (never used in training).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from companion.detector import Detector, Segment
from companion.messages import Received
from companion.model import load_model
from companion.pipeline import FeatureBatch, FeaturePipeline, concat
from companion.profile import load_profile
from companion.sim.scenarios import simulate
from companion.train.recipes import EVAL_SEED_START

REPO = Path(__file__).resolve().parents[2]

#: (file stem, model, airframe, scenario, seed offset, wind, title)
FIGURES = (
    ("result-sdp-pull", "sdp", "qdrone-base", "sdp", 7, None, "single down pull, base UAV"),
    ("result-sdp-wind", "sdp", "qdrone-base", "sdp+wind", 11, 5.0, "a pull in 5 m/s wind, base UAV"),
    ("result-sdp-windy-hover", "sdp", "qdrone-base", "wind", 12, 5.0, "windy hover (5 m/s), no interaction"),
    ("result-sdp-push", "sdp", "qdrone-base", "push+knock", 13, None, "pushes and a knock, no interaction"),
    ("result-cddp-double", "cddp", "qdrone-base", "cddp", 21, None, "double pull, CDDP model, base UAV"),
    ("result-cddp-single", "cddp", "qdrone-base", "sdp", 22, None, "single pull, CDDP model: ignored"),
    ("result-cddp-hexa", "cddp", "f550-hexa", "cddp", 23, None, "double pull, hexarotor, via the TID"),
    ("result-syt-twist", "syt", "qdrone-base", "syt", 31, None, "yaw twist, SYT model, base UAV"),
)


def figure(path: Path, model_dir: Path, airframe: str, scenario: str, seed: int, wind: float | None,
           title: str) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    base = load_profile(REPO / "airframes" / "qdrone-base.yaml")
    air = load_profile(REPO / "airframes" / f"{airframe}.yaml")
    model = load_model(model_dir)
    r = simulate(air, scenario, seed, duration_s=12.0, wind_m_s=wind)
    pipe = FeaturePipeline(air, base)
    det = Detector(model)
    det.trace = []
    batches: list[FeatureBatch] = []
    fired: list[float] = []
    for chunk in pipe.stream(Received(1, 1, m) for _, m in r.messages):
        for b in chunk:
            batches.append(b)
            fired.extend(d.time_us for d in det.push(b))
    fb = concat(batches)
    t0 = r.boot_offset_us
    t = (fb.time_us - t0) / 1e6
    rows = [("e_z", "e_z (m)"), ("acc_norm", "‖a‖ (m/s²)"), ("tilt", "η (rad)")]
    if model.card.isp == "syt":
        rows = [("yaw", "ψ − ψ_ref (rad)"), ("yaw_out", "yaw-loop output"), ("tilt", "η (rad)")]
    fig, ax = plt.subplots(len(rows) + 1, 1, figsize=(8, 7), sharex=True)
    for a, (name, label) in zip(ax, rows, strict=False):
        a.plot(t, fb.tid[name], lw=0.8)
        a.set_ylabel(label)
    tp = np.concatenate([s[0] for s in det.trace]) if det.trace else np.zeros(0)
    pp = np.concatenate([s[1] for s in det.trace]) if det.trace else np.zeros(0)
    ax[-1].plot((tp - t0) / 1e6, pp, lw=1.0, label="P")
    flag = np.zeros_like(tp)
    for f in fired:  # the flag is raised from the detection on
        flag[tp >= f] = 1.0
    ax[-1].step((tp - t0) / 1e6, flag, where="post", lw=1.5, label="detection flag")
    ax[-1].axhline(model.card.threshold, color="grey", lw=0.5, ls="--")
    ax[-1].set_ylabel("P, flag")
    ax[-1].set_ylim(-0.05, 1.1)
    ax[-1].legend(loc="upper left", fontsize=8)
    for it in r.interactions:
        for a in ax:
            a.axvspan(it.t_start, it.t_end, color="orange", alpha=0.2, lw=0)
    for e in r.events:
        if e.kind in ("push", "knock", "collision", "brush"):
            for a in ax:
                a.axvspan(e.t_start, e.t_end, color="grey", alpha=0.15, lw=0)
    ax[-1].set_xlabel("time (s); orange: the labelled interaction, grey: a disturbance")
    ax[0].set_title(f"{title} ({model_dir.name} model, seed {seed})")
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)
    return path


def real_figure(path: Path, model_dir: Path, flight: Path) -> Path:
    """A real QDrone flight through a model that never saw it (a leave-one-flight-out model)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from companion.train.data import real_flight

    base = load_profile(REPO / "airframes" / "qdrone-base.yaml")
    model = load_model(model_dir)
    rec = real_flight(flight, base, model.card.decimation)
    det = Detector(model)
    p = det.probabilities(Segment(rec.time_us, rec.features(model.card.tid_inputs).astype(np.float64), True))
    fired = det.decision.run(p)
    t = (rec.time_us - rec.time_us[0]) / 1e6
    fig, ax = plt.subplots(3, 1, figsize=(9, 6), sharex=True)
    ax[0].plot(t, rec.features(("yaw",))[:, 0], lw=0.8)
    ax[0].set_ylabel("ψ − ψ_ref (rad)")
    ax[1].plot(t, rec.features(("yaw_out",))[:, 0], lw=0.8)
    ax[1].set_ylabel("yaw-loop output")
    ax[2].plot(t, p, lw=1.0, label="P")
    ax[2].plot(t[fired], p[fired], "v", color="C1", label="detection")
    ax[2].axhline(model.card.threshold, color="grey", lw=0.5, ls="--")
    ax[2].set_ylabel("P")
    ax[2].set_ylim(-0.05, 1.1)
    ax[2].legend(loc="upper left", fontsize=8)
    t0 = rec.time_us[0]
    for it in rec.interactions:
        for a in ax:
            a.axvspan((it.start_us - t0) / 1e6, (it.end_us - t0) / 1e6, color="orange", alpha=0.2, lw=0)
    ax[2].set_xlabel("time (s); orange: the authors' twist labels")
    ax[0].set_title(f"real flight {flight.stem}, SYT model trained without it ({model_dir.name})")
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)
    return path


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default=str(REPO / "docs" / "img"))
    ap.add_argument("--models", default=str(REPO / "models"))
    args = ap.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    for stem, model, airframe, scenario, k, wind, title in FIGURES:
        mdir = Path(args.models) / model
        if not (mdir / "model.json").exists():
            print(f"skip {stem}: no model at {mdir}")
            continue
        seed = EVAL_SEED_START + 90_000 + k
        print(figure(out / f"{stem}.png", mdir, airframe, scenario, seed, wind, title))
    real = REPO.parent / "shared" / "data" / "qdrone-real"
    for flight in sorted(real.glob("*.csv")):
        mdir = Path(args.models) / "syt-lofo" / flight.stem
        if (mdir / "model.json").exists():
            print(real_figure(out / f"result-real-{flight.stem}.png", mdir, flight))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
