"""Compare the TID transform variants on simulated interactions (run by hand; prints a table).

For each seed, the same person performs the same interaction (same hand profile, same time) on
the base and on another airframe. The base's own features are the reference: a perfect
transform maps the airframe's features onto them. Reported per feature and variant: the RMS
error over the interaction window (0.5 s before to 1.5 s after), relative to the RMS of the
base's feature deviation there, as the median over seeds; "none" is the untransformed feature.
The whole product path is used: simulated MAVLink messages → aligner → features → TID.

    .venv/bin/python bench/tid_variants.py --seeds 40 [--clean] [--plot docs/img/tid-pull.png]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

from companion.messages import Received
from companion.pipeline import FeatureBatch, FeaturePipeline, concat
from companion.profile import Profile, load_profile
from companion.sim import simulate
from companion.sim.people import PeopleConfig
from companion.sim.sensors import SensorConfig
from companion.tid import FEATURES, VARIANTS

ROOT = Path(__file__).resolve().parent.parent
CLEAN = SensorConfig(acc_noise=(0.0, 0.0, 0.0), acc_bias=0.0, vib=(0.0, 0.0, 0.0), gyro_noise=0.0,
                     gyro_bias=0.0, gyro_vib=0.0, attitude_noise=0.0, rate_noise=0.0,
                     position_noise_m=0.0, velocity_noise_m_s=0.0, control_noise=(0.0,) * 4)
# the scenario whose detector uses each feature: the default is chosen there
SCENARIO_FEATURES = {
    "sdp": ("e_z", "acc_norm", "tilt"),
    "syt": ("yaw", "roll", "pitch", "xacc", "yacc", "zacc", "yaw_out"),
}
ALL_FEATURES = tuple(n for names in SCENARIO_FEATURES.values() for n in names)


def run(profile: Profile, base: Profile, result_messages: list[tuple[int, object]],
        variant: str | None, measured: bool = False) -> FeatureBatch:
    variants = {} if variant is None else dict.fromkeys(FEATURES, variant)
    pipe = FeaturePipeline(profile, base, 1000.0, variants)  # type: ignore[arg-type]
    if measured:  # the numerator realised from the measured derivatives
        from companion.tid import TidTransform

        pipe.transform = TidTransform(profile, base, 1000.0, pipe.transform.variants,
                                      measured_derivatives=dict.fromkeys(FEATURES, True))
    return concat(pipe.run(Received(1, 1, m) for _, m in result_messages))  # type: ignore[arg-type]


def window_error(ref: FeatureBatch, got: FeatureBatch, name: str, t0: float, t1: float,
                 use_tid: bool) -> float:
    common, ia, ib = np.intersect1d(ref.time_us, got.time_us, return_indices=True)
    r = ref.physical[name][ia]
    g = (got.tid if use_tid else got.physical)[name][ib]
    inside = (common >= t0) & (common <= t1) & np.isfinite(r) & np.isfinite(g)
    before = (common < t0) & (common > t0 - 2e6) & np.isfinite(r)
    if inside.sum() < 100:
        return float("nan")
    level = np.median(r[before]) if before.any() else 0.0
    dev = np.sqrt(np.mean((r[inside] - level) ** 2))
    return float(np.sqrt(np.mean((g[inside] - r[inside]) ** 2)) / dev)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--airframe", default=str(ROOT / "airframes" / "f550-hexa.yaml"))
    ap.add_argument("--base", default=str(ROOT / "airframes" / "qdrone-base.yaml"))
    ap.add_argument("--seeds", type=int, default=30)
    ap.add_argument("--first-seed", type=int, default=10_000)
    ap.add_argument("--clean", action="store_true", help="noise-free sensors (dynamics only)")
    ap.add_argument("--plot", help="PNG: features of one SDP before/after the transform vs base")
    ap.add_argument("--measured", action="store_true",
                    help="realise the numerators from the measured derivatives (velocity, acceleration)")
    ap.add_argument("--human", choices=("force", "hand"), default="force",
                    help="people: the same force on every airframe (the paper's assumption) or "
                         "the same hand motion")
    args = ap.parse_args(argv)
    air, base = load_profile(args.airframe), load_profile(args.base)
    sensors = CLEAN if args.clean else None
    people = PeopleConfig(model=args.human)
    started = time.perf_counter()
    errors: dict[tuple[str, str, str], list[float]] = {}
    for scenario in SCENARIO_FEATURES:
        for seed in range(args.first_seed, args.first_seed + args.seeds):
            rb = simulate(base, scenario, seed, sensors=sensors, people=people)
            ra = simulate(air, scenario, seed, sensors=sensors, people=people)
            ref = run(base, base, rb.messages, None)
            it = rb.interactions[0]
            t0 = rb.boot_offset_us + (it.t_start - 0.5) * 1e6
            t1 = rb.boot_offset_us + (it.t_end + 1.5) * 1e6
            shift = rb.boot_offset_us - ra.boot_offset_us
            for v in (None, *(x for x in VARIANTS if x != "none")):
                got = run(air, base, ra.messages, v, args.measured)
                got = FeatureBatch(got.time_us + shift, got.physical, got.tid, got.segment_start)
                for name in ALL_FEATURES:
                    key = (scenario, name, "none" if v is None else v)
                    errors.setdefault(key, []).append(
                        window_error(ref, got, name, t0, t1, use_tid=v is not None))
    cols = ("none", *(x for x in VARIANTS if x != "none"))
    print(f"TID variants, {air.name} -> {base.name}, {args.seeds} seeds per scenario, "
          f"{'clean' if args.clean else 'noisy'} sensors, human model '{args.human}', numerators "
          f"{'from measured derivatives' if args.measured else 'filtering the feature alone'}"
          f" ({time.perf_counter() - started:.0f} s)")
    print("relative RMS error over the interaction window, median over seeds (lower is better)\n")
    for scenario, used in SCENARIO_FEATURES.items():
        print(f"{scenario}: features of the {scenario.upper()} detector first, the others for reference")
        print(f"| feature | {' | '.join(cols)} | best |")
        print("|---|" + "---|" * (len(cols) + 1))
        for name in (*used, *(n for n in ALL_FEATURES if n not in used)):
            med = [float(np.nanmedian(errors[(scenario, name, c)])) for c in cols]
            best = cols[int(np.nanargmin(med))]
            mark = "**" if name in used else ""
            print(f"| {mark}{name}{mark} | " + " | ".join(f"{m:.3f}" for m in med) + f" | {best} |")
        print()
    if args.plot:
        plot(air, base, args.plot, sensors, people)
    return 0


def plot(air: Profile, base: Profile, out: str, sensors: SensorConfig | None,
         people: PeopleConfig) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    seed = 7
    rb = simulate(base, "sdp", seed, sensors=sensors, people=people)
    ra = simulate(air, "sdp", seed, sensors=sensors, people=people)
    ref = run(base, base, rb.messages, None)
    fig, axes = plt.subplots(3, 1, figsize=(11, 9), sharex=True)
    it = rb.interactions[0]
    for ax, name, unit in zip(axes, ("e_z", "acc_norm", "tilt"), ("m", "m/s²", "rad"), strict=True):
        tb = (ref.time_us - rb.boot_offset_us) / 1e6
        ax.plot(tb, ref.physical[name], "k", lw=1.6, label=f"{base.name} (base)")
        for v, style in ((None, "C3"), ("eq15", "C0"), ("eq17", "C1"), ("full", "C2")):
            got = run(air, base, ra.messages, v)
            ta = (got.time_us - ra.boot_offset_us) / 1e6
            y = got.physical[name] if v is None else got.tid[name]
            ax.plot(ta, y, style, lw=1.0, alpha=0.85,
                    label=f"{air.name} {'untransformed' if v is None else 'TID ' + v}")
        ax.set_ylabel(f"{name} ({unit})")
        ax.axvspan(it.t_start, it.t_end, color="0.9")
        ax.grid(alpha=0.3)
    axes[0].legend(loc="upper right", fontsize=8)
    axes[0].set_title(f"The same single down pull on {base.name} and {air.name}: features before and "
                      "after the TID transform")
    axes[-1].set_xlabel("time (s)")
    axes[-1].set_xlim(it.t_start - 1.0, it.t_end + 3.0)
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)
    print(f"plot written to {out}")


if __name__ == "__main__":
    sys.exit(main())
