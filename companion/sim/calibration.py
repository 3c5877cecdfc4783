"""Simulated telemetry against the real QDrone flights: the statistics and the figure of
docs/simulator.md.

    python -m companion.sim.calibration --real /work/shared/data/qdrone-real \\
        --airframe airframes/qdrone-base.yaml --out docs/img/sim-vs-real.png

prints the Markdown table of standard deviations (each real flight and its matched simulated
scenario) and writes the side-by-side plot of ``syt-flight1`` and a simulated SYT scenario.

Both sides go through the same reduction: e_z = z_ref − z (z up), the body specific force as
HIGHRES_IMU gives it, ATTITUDE's roll, pitch and yaw, and the yaw-loop output read from the
motors, Σ spin_i · command_i. "Hover" statistics leave out the take-off settling (first 3 s),
the last second (landing) and each interaction with the 2.5 s after it.
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from companion.messages import Attitude, HighresImu, LocalPositionNed, PositionTargetLocalNed, ServoOutputRaw
from companion.profile import Loop, Profile, load_profile
from companion.sim.scenarios import SimResult, simulate

Array = NDArray[np.float64]

__all__ = ["FLIGHTS", "Flight", "fitted_yaw_loop", "from_csv", "from_sim", "main", "stats"]

# real flight → (matched scenario, seconds, interactions)
FLIGHTS: tuple[tuple[str, str, float, int], ...] = (
    ("syt-flight1", "syt", 24.4, 4),
    ("syt-flight2", "syt", 13.0, 2),
    ("syt-flight3", "syt", 26.5, 5),
    ("syt-flight4", "push", 35.8, 1),
)


@dataclass(frozen=True, slots=True)
class Flight:
    """One flight reduced to the compared signals, each on its own time base (s)."""

    name: str
    t_ez: Array
    e_z: Array
    t_imu: Array
    acc: Array  # (m, 3) FRD specific force
    t_att: Array
    att: Array  # (m, 3) roll, pitch, yaw
    t_mot: Array
    yaw_out: Array
    motors: Array  # (m, n) 0..1
    intervals: tuple[tuple[float, float], ...]


def from_csv(path: str | Path) -> Flight:
    """A real flight from the CSV of /work/shared/data/qdrone-real (one row a millisecond)."""
    d = np.genfromtxt(path, delimiter=",", names=True)
    t = np.asarray(d["t_s"], dtype=np.float64)
    motors = np.stack([d[f"motor{i}"] for i in range(1, 5)], axis=1)
    label = np.asarray(d["label"]) > 0.5
    edges = np.flatnonzero(np.diff(label.astype(int)))
    starts = [t[i + 1] for i in edges if not label[i]]
    ends = [t[i + 1] for i in edges if label[i]]
    acc = np.stack([d["xacc"], d["yacc"], d["zacc"]], axis=1)
    att = np.stack([d["roll"], d["pitch"], d["yaw"]], axis=1)
    return Flight(Path(path).stem, t, np.asarray(d["e_z_m"]), t, acc, t, att, t,
                  (motors[:, 0] + motors[:, 3]) - (motors[:, 1] + motors[:, 2]), motors,
                  tuple(zip(starts, ends, strict=False)))


def from_sim(result: SimResult, profile: Profile) -> Flight:
    """A simulated scenario reduced from its messages, as the service would see them."""
    boot = result.boot_offset_us
    att = [m for _, m in result.messages if isinstance(m, Attitude)]
    pos = [m for _, m in result.messages if isinstance(m, LocalPositionNed)]
    tgt = [m for _, m in result.messages if isinstance(m, PositionTargetLocalNed)]
    imu = [m for _, m in result.messages if isinstance(m, HighresImu)]
    srv = [m for _, m in result.messages if isinstance(m, ServoOutputRaw)]
    t_pos = (np.array([m.time_boot_ms for m in pos]) * 1000.0 - boot) / 1e6
    t_tgt = (np.array([m.time_boot_ms for m in tgt]) * 1000.0 - boot) / 1e6
    z_ref = np.interp(t_pos, t_tgt, np.array([m.z for m in tgt]))
    mot = profile.motors
    n = len(mot.spin)
    pwm = np.array([m.servo[:n] for m in srv], dtype=np.float64)
    motors = (pwm - mot.pwm_min) / (mot.pwm_max - mot.pwm_min)
    return Flight(
        name=f"sim {result.scenario} seed {result.seed}",
        t_ez=t_pos, e_z=np.array([m.z for m in pos]) - z_ref,
        t_imu=(np.array([m.time_usec for m in imu]) - boot) / 1e6,
        acc=np.array([(m.xacc, m.yacc, m.zacc) for m in imu]),
        t_att=(np.array([m.time_boot_ms for m in att]) * 1000.0 - boot) / 1e6,
        att=np.unwrap(np.array([(m.roll, m.pitch, m.yaw) for m in att]), axis=0),
        t_mot=(np.array([m.time_usec for m in srv]) - boot) / 1e6,
        yaw_out=motors @ np.asarray(mot.spin, dtype=np.float64), motors=motors,
        intervals=tuple(result.label_intervals),
    )


def _hover(f: Flight, t: Array) -> NDArray[np.bool_]:
    keep: NDArray[np.bool_] = (t > 3.0) & (t < t[-1] - 1.0)
    for a, b in f.intervals:
        keep &= (t < a) | (t > b + 2.5)
    return keep


def stats(f: Flight) -> dict[str, float]:
    """Standard deviations over the whole flight and over its hover parts, and twist sizes."""
    h_ez, h_imu, h_att, h_mot = (_hover(f, t) for t in (f.t_ez, f.t_imu, f.t_att, f.t_mot))
    out = {
        "e_z": float(np.std(f.e_z)), "e_z hover": float(np.std(f.e_z[h_ez])),
        "xacc": float(np.std(f.acc[h_imu, 0])), "yacc": float(np.std(f.acc[h_imu, 1])),
        "zacc": float(np.std(f.acc[h_imu, 2])),
        "roll": float(np.std(f.att[:, 0])), "pitch": float(np.std(f.att[:, 1])),
        "roll hover": float(np.std(f.att[h_att, 0])), "pitch hover": float(np.std(f.att[h_att, 1])),
        "motor hover": float(np.mean(np.std(f.motors[h_mot], axis=0))),
        "yaw_out hover": float(np.std(f.yaw_out[h_mot])),
    }
    swings, peaks = [], []
    for a, b in f.intervals:
        k = (f.t_att >= a) & (f.t_att <= b)
        if np.any(k):
            y = f.att[k, 2]
            swings.append(float(np.max(np.abs(y - y[0]))))
        k = (f.t_mot >= a) & (f.t_mot <= b + 0.3)
        if np.any(k):
            base = float(np.median(f.yaw_out[_hover(f, f.t_mot)])) if np.any(_hover(f, f.t_mot)) else 0.0
            peaks.append(float(np.max(np.abs(f.yaw_out[k] - base))))
    out["twist swing"] = float(np.mean(swings)) if swings else float("nan")
    out["twist yaw_out peak"] = float(np.mean(peaks)) if peaks else float("nan")
    out["twist s"] = float(np.mean([b - a for a, b in f.intervals])) if f.intervals else float("nan")
    return out


def fitted_yaw_loop(profile: Profile) -> Profile:
    """The profile with a yaw loop fitted to the real flights' yaw output (K_d/K_c ≈ 0.7).

    A least-squares fit of the motors' yaw output against yaw and yaw rate over syt-flight1..3
    gives about 1.25 per rad and 0.85 per rad/s; K_eq, T_p, T_1, τ are kept.
    """
    y = profile.loops.yaw
    fitted = Loop(K_c=1.25, K_d=0.85, K_eq=y.K_eq, T_p=y.T_p, T_1=y.T_1, tau=y.tau,
                  inertia=y.inertia, assumed=True)
    return replace(profile, loops=replace(profile.loops, yaw=fitted))


def _gaps(t: Array, *ys: Array) -> tuple[Array, ...]:
    """Insert NaN where the recording has a gap (over 3 sample periods), so plots do not bridge it."""
    dt = np.diff(t)
    cut = np.flatnonzero(dt > 3.0 * float(np.median(dt))) + 1
    return tuple(np.insert(np.asarray(y, dtype=np.float64), cut, np.nan, axis=0) for y in (t, *ys))


def _plot(columns: list[Flight], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(5, len(columns), figsize=(6.5 * len(columns), 13), sharex="col",
                           sharey="row", squeeze=False)
    for j, f in enumerate(columns):
        a = ax[:, j]
        a[0].plot(*_gaps(f.t_ez, f.e_z), lw=0.8)
        a[0].set_title(f.name)
        t_imu, acc = _gaps(f.t_imu, f.acc)
        for i, (name, c) in enumerate((("xacc", "C0"), ("yacc", "C1"))):
            a[1].plot(t_imu, acc[:, i], lw=0.3, color=c, label=name)
        a[2].plot(t_imu, acc[:, 2], lw=0.3, color="C2", label="zacc")
        t_att, att = _gaps(f.t_att, f.att - np.array([0.0, 0.0, float(np.median(f.att[:, 2]))]))
        for i, name in enumerate(("roll", "pitch", "yaw − median")):
            a[3].plot(t_att, att[:, i], lw=0.8, label=name)
        a[4].plot(*_gaps(f.t_mot, f.yaw_out - float(np.median(f.yaw_out))), lw=0.6, color="C3")
        for row in a:
            for s, e in f.intervals:
                row.axvspan(s, e, color="0.85", zorder=0)
            row.grid(True, lw=0.3)
        a[4].set_xlabel("t (s)")
    labels = ("e_z (m)", "xacc, yacc (m/s²)", "zacc (m/s²)", "attitude (rad)",
              "yaw-loop output\nΣ spin·motor")
    for i, lab in enumerate(labels):
        ax[i, 0].set_ylabel(lab)
    ax[0, 0].set_ylim(-0.05, 0.11)
    ax[1, 0].legend(loc="upper right", fontsize=8)
    ax[3, 0].legend(loc="upper right", fontsize=8)
    fig.suptitle("Real QDrone twist flight (left) against simulated SYT scenarios; grey: labelled twists")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=80)
    plt.close(fig)


def main(argv: list[str] | None = None) -> None:
    """Print the table and write the figure (see the module docstring)."""
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--real", default="/work/shared/data/qdrone-real")
    ap.add_argument("--airframe", default="airframes/qdrone-base.yaml")
    ap.add_argument("--out", default="docs/img/sim-vs-real.png")
    ap.add_argument("--seed", type=int, default=1)
    args = ap.parse_args(argv)
    profile = load_profile(args.airframe)
    keys = ("e_z", "e_z hover", "xacc", "yacc", "zacc", "roll", "pitch", "roll hover", "pitch hover",
            "motor hover", "yaw_out hover", "twist swing", "twist yaw_out peak", "twist s")
    print("| flight | " + " | ".join(keys) + " |")
    print("|---|" + "---|" * len(keys))
    sims: dict[str, Flight] = {}
    for name, scenario, seconds, count in FLIGHTS:
        real = from_csv(Path(args.real) / f"{name}.csv")
        sim_result = simulate(profile, scenario, args.seed, duration_s=seconds,
                              count=count if scenario == "syt" else 1)
        sim = from_sim(sim_result, profile)
        sims[name] = sim
        for label, f in ((f"real {name}", real), (f"sim {scenario}×{count} {seconds:g} s", sim)):
            s = stats(f)
            print(f"| {label} | " + " | ".join(f"{s[k]:.3g}" for k in keys) + " |")
    fitted = fitted_yaw_loop(profile)
    alt = from_sim(simulate(fitted, "syt", args.seed, duration_s=24.4, count=4), fitted)
    s = stats(alt)
    print("| sim syt×4, yaw loop fitted | " + " | ".join(f"{s[k]:.3g}" for k in keys) + " |")
    real1 = from_csv(Path(args.real) / "syt-flight1.csv")
    shipped = replace(sims["syt-flight1"], name=f"sim syt×4 seed {args.seed}, {profile.name} as shipped")
    alt = replace(alt, name=f"sim syt×4 seed {args.seed}, yaw loop fitted to the real flights")
    _plot([replace(real1, name="real syt-flight1"), shipped, alt], Path(args.out))


if __name__ == "__main__":
    main()
