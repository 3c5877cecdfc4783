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

It also identifies the base's yaw loop from the real flights (:func:`identify_yaw_loop`, the
method of docs/simulator.md, "The base's yaw loop"): the PD gains from the yaw-loop output, the
closed loop's return rate after a twist, and the drag that gives that rate with the profile's
assumed plant gain (:func:`fitted_yaw_loop`).
"""

from __future__ import annotations

import argparse
import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import brentq, minimize_scalar
from scipy.signal import butter, lfilter, sosfiltfilt

from companion.loopmodel import closed_loop_poles
from companion.messages import Attitude, HighresImu, LocalPositionNed, PositionTargetLocalNed, ServoOutputRaw
from companion.profile import Loop, Profile, load_profile
from companion.sim.scenarios import SimResult, simulate

Array = NDArray[np.float64]

__all__ = [
    "ASSUMED_YAW_LOOP",
    "FLIGHTS",
    "Flight",
    "YawIdentification",
    "drag_for_decay",
    "fitted_yaw_loop",
    "from_csv",
    "from_sim",
    "identify_yaw_loop",
    "main",
    "slowest_pole",
    "stats",
]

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
    """Standard deviations over the whole flight and over its hover parts, and twist sizes.

    Per twist: the yaw swing from the yaw at the grab, the peak yaw-loop output (from its hover
    median, up to 0.3 s after the let-go) and the duration; "twist return s" is the snap-back,
    the time from the largest swing until the yaw is back within 1/e of it.
    """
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
    swings, peaks, returns = [], [], []
    for a, b in f.intervals:
        k = (f.t_att >= a) & (f.t_att <= b)
        if np.any(k):
            y = f.att[k, 2]
            swings.append(float(np.max(np.abs(y - y[0]))))
            k3 = (f.t_att >= a) & (f.t_att <= b + 3.0)
            t3, dev = f.t_att[k3], np.abs(f.att[k3, 2] - y[0])
            top = int(np.argmax(np.where(t3 <= b, dev, -1.0)))
            back = np.flatnonzero(dev[top:] < dev[top] / math.e)
            if back.size:
                returns.append(float(t3[top + back[0]] - t3[top]))
        k = (f.t_mot >= a) & (f.t_mot <= b + 0.3)
        if np.any(k):
            base = float(np.median(f.yaw_out[_hover(f, f.t_mot)])) if np.any(_hover(f, f.t_mot)) else 0.0
            peaks.append(float(np.max(np.abs(f.yaw_out[k] - base))))
    out["twist swing"] = float(np.mean(swings)) if swings else float("nan")
    out["twist yaw_out peak"] = float(np.mean(peaks)) if peaks else float("nan")
    out["twist s"] = float(np.mean([b - a for a, b in f.intervals])) if f.intervals else float("nan")
    out["twist return s"] = float(np.mean(returns)) if returns else float("nan")
    return out


# ---------------------------------------------------------------- the base's yaw loop

#: The yaw loop airframes/qdrone-base.yaml shipped before it was identified (all assumed): the
#: "before" of the comparison in docs/simulator.md.
ASSUMED_YAW_LOOP = Loop(K_c=2.0, K_d=0.2, K_eq=20.0, T_p=0.0224, T_1=0.1, tau=0.015, inertia=0.0148,
                        assumed=True)

_LOWPASS_HZ = 5.0  # zero-phase low-pass on yaw and yaw-loop output alike, before differentiating
_EDGE_S = 0.2  # trimmed at both ends of every gap-free piece (the filter's edges)
_DECAY_S = 2.5  # the window after each let-go in which the yaw's return is fitted
_GAP_MARGIN_S = 0.4  # left out before and after each gap and the ends: flight 1 has an unlabelled
#                      touch in the 0.3 s before its gap at 13.7 s


@dataclass(frozen=True, slots=True)
class YawIdentification:
    """What the real flights say about the base's yaw loop (docs/simulator.md, "The base's yaw loop").

    ``K_c``, ``K_d``: the PD ``u = K_c (ψ_ref − ψ) − K_d ψ̇``, fitted to the yaw-loop output over
    whole flights with one reference per flight (``yaw_ref``, rad); ``r2`` pooled, ``r2_flights``
    each flight with the pooled gains, ``rms`` the residual (motor command units). ``decay``: the
    rate (1/s) at which the yaw returns after a twist, one exponential over the ``_DECAY_S`` after
    each let-go (a common rate; ``decay_twists`` each twist alone), which is the closed loop's
    slowest pole. ``free_K_eq``, ``free_inv_T_1``, ``free_r2``: the free-response regression
    ψ̈ = K_eq u(t − τ) − ψ̇ / T_1 (u through the propulsion lag) between interactions, which does
    *not* identify the plant: in closed loop, with disturbance torques the controller cancels, it
    comes out far too low (on simulated flights of a loop with K_eq = 20 it gives about 3).
    """

    K_c: float
    K_d: float
    yaw_ref: tuple[float, ...]
    r2: float
    r2_flights: tuple[float, ...]
    rms: float
    decay: float
    decay_twists: tuple[float, ...]
    free_K_eq: float
    free_inv_T_1: float
    free_r2: float


def identify_yaw_loop(flights: Sequence[Flight], *, T_p: float = 0.0224,
                      tau: float = 0.015) -> YawIdentification:
    """Identify the yaw loop from flights (the real ones: :func:`from_csv`); see the class.

    Every flight enters the PD fit; the twists followed by ``_DECAY_S`` of gap-free hover before
    the next twist enter the decay fit; everything outside the interactions enters the
    free-response regression (``T_p``, ``tau``: the propulsion lag and delay it assumes). Rows
    within ``_GAP_MARGIN_S`` of a gap or an end of the recording are left out of these two.
    """
    pd_x, pd_y, owner, free_x, free_y = [], [], [], [], []
    windows: list[Array] = []
    for j, f in enumerate(flights):
        u_all = np.interp(f.t_att, f.t_mot, f.yaw_out)
        for piece in _pieces(f.t_att):
            t = f.t_att[piece]
            rate = 1.0 / float(np.median(np.diff(t)))
            psi, u = _lowpass(f.att[piece, 2], rate), _lowpass(u_all[piece], rate)
            inner = (t > t[0] + _EDGE_S) & (t < t[-1] - _EDGE_S)
            pd_x.append(np.column_stack([-psi, -np.gradient(psi, 1.0 / rate)])[inner])
            pd_y.append(u[inner])
            owner.append(np.full(int(inner.sum()), j))
            x, y = _free_rows(t, psi, u, rate, f.intervals, T_p, tau)
            free_x.append(x)
            free_y.append(y)
            for _, b in f.intervals:
                nxt = min((a for a, _ in f.intervals if a > b), default=math.inf)
                if t[0] + _EDGE_S <= b and b + _DECAY_S <= min(t[-1] - _GAP_MARGIN_S, nxt):
                    windows.append(psi[(t >= b) & (t <= b + _DECAY_S)])
    if not windows:
        raise ValueError(f"identify_yaw_loop: no twist with {_DECAY_S} s of hover after it")
    x, y, who = np.vstack(pd_x), np.concatenate(pd_y), np.concatenate(owner)
    design = np.column_stack([x, (who[:, None] == np.arange(len(flights))[None, :]).astype(float)])
    theta, *_ = np.linalg.lstsq(design, y, rcond=None)
    res = y - design @ theta
    fx, fy = np.vstack(free_x), np.concatenate(free_y)
    phi, *_ = np.linalg.lstsq(fx, fy, rcond=None)
    return YawIdentification(
        K_c=float(theta[0]), K_d=float(theta[1]),
        yaw_ref=tuple(float(c / theta[0]) for c in theta[2:]),
        r2=_r2(y, res), r2_flights=tuple(_r2(y[who == j], res[who == j]) for j in range(len(flights))),
        rms=float(np.sqrt(np.mean(res**2))),
        decay=_decay(windows), decay_twists=tuple(_decay([w]) for w in windows),
        free_K_eq=float(phi[0]), free_inv_T_1=float(phi[1]), free_r2=_r2(fy, fy - fx @ phi),
    )


def slowest_pole(loop: Loop) -> float:
    """The rate (1/s) of the loop's slowest closed-loop pole: how fast it returns after a twist."""
    poles = closed_loop_poles(loop.K_c, loop.K_d, loop.K_eq, loop.T_p, T_1=loop.T_1, tau=loop.tau)
    return float(-np.max(poles.real))


def drag_for_decay(loop: Loop, decay: float) -> float:
    """The drag time constant T_1 (s) that gives ``loop`` (its other parameters kept) a slowest
    closed-loop pole at ``decay`` (1/s); a ValueError if no drag does."""
    def miss(inv_t1: float) -> float:
        return slowest_pole(replace(loop, T_1=1.0 / inv_t1)) - decay

    lo, hi = 1e-6, 100.0
    if miss(lo) * miss(hi) > 0.0:
        raise ValueError(f"no drag gives a slowest pole at {decay:.3g}/s with K_c={loop.K_c:.3g}, "
                         f"K_d={loop.K_d:.3g}, K_eq={loop.K_eq:.3g}")
    return 1.0 / float(brentq(miss, lo, hi, xtol=1e-9))


def fitted_yaw_loop(profile: Profile, ident: YawIdentification) -> Loop:
    """The profile's yaw loop with the identified PD and the drag that matches the identified
    return rate; K_eq, T_p, τ and the inertia are the profile's (the flights cannot tell them)."""
    y = profile.loops.yaw
    pd = replace(y, K_c=ident.K_c, K_d=ident.K_d, assumed=True)
    return replace(pd, T_1=drag_for_decay(pd, ident.decay))


def _free_rows(t: Array, psi: Array, u: Array, rate: float, intervals: Sequence[tuple[float, float]],
               T_p: float, tau: float) -> tuple[Array, Array]:
    """Regressors [u through the propulsion lag, τ back; −ψ̇] and ψ̈ outside the interactions,
    band-passed 0.2–5 Hz so that the slowly wandering torque balance of the hover drops out."""
    bp = butter(2, (0.2, _LOWPASS_HZ), btype="bandpass", fs=rate, output="sos")
    psi_b, u_b = sosfiltfilt(bp, psi - psi.mean()), sosfiltfilt(bp, u - u.mean())
    dpsi = np.gradient(psi_b, 1.0 / rate)
    lag = math.exp(-1.0 / (rate * T_p))
    u_lag = lfilter([1.0 - lag], [1.0, -lag], u_b)
    shift = round(tau * rate)
    quiet = (t > t[0] + _GAP_MARGIN_S) & (t < t[-1] - _GAP_MARGIN_S)
    for a, b in intervals:
        quiet &= (t < a) | (t > b)
    quiet[:shift] = False
    k = np.flatnonzero(quiet)
    return np.column_stack([u_lag[k - shift], -dpsi[k]]), np.gradient(dpsi, 1.0 / rate)[k]


def _pieces(t: Array) -> list[slice]:
    """The gap-free runs of a time base (a gap: over 1.5 sample periods), each at least 1 s."""
    dt = float(np.median(np.diff(t)))
    cuts = [0, *(np.flatnonzero(np.diff(t) > 1.5 * dt) + 1).tolist(), len(t)]
    return [slice(a, b) for a, b in itertools.pairwise(cuts) if t[b - 1] - t[a] >= 1.0]


def _lowpass(x: Array, rate: float) -> Array:
    sos = butter(2, _LOWPASS_HZ, fs=rate, output="sos")
    return np.asarray(sosfiltfilt(sos, x), dtype=np.float64)


def _r2(y: Array, res: Array) -> float:
    return float(1.0 - np.sum(res**2) / np.sum((y - np.mean(y)) ** 2))


def _decay(windows: Sequence[Array]) -> float:
    """One rate λ (1/s) for all windows, each ≈ c + A e^{−λ t} with its own c and A, t from 0 to
    ``_DECAY_S`` over the window's samples."""
    def sse(lam: float) -> float:
        total = 0.0
        for w in windows:
            t = np.linspace(0.0, _DECAY_S, len(w))
            basis = np.column_stack([np.ones_like(t), np.exp(-lam * t)])
            coef, *_ = np.linalg.lstsq(basis, w, rcond=None)
            total += float(np.sum((w - basis @ coef) ** 2))
        return total

    return float(minimize_scalar(sse, bounds=(0.05, 20.0), method="bounded", options={"xatol": 1e-5}).x)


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
    """Print the identification and the table, write the figure (see the module docstring)."""
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--real", default="/work/shared/data/qdrone-real")
    ap.add_argument("--airframe", default="airframes/qdrone-base.yaml")
    ap.add_argument("--out", default="docs/img/sim-vs-real.png")
    ap.add_argument("--seed", type=int, default=1)
    args = ap.parse_args(argv)
    profile = load_profile(args.airframe)
    reals = {name: from_csv(Path(args.real) / f"{name}.csv") for name, *_ in FLIGHTS}
    yaw = profile.loops.yaw
    ident = identify_yaw_loop(list(reals.values()), T_p=yaw.T_p, tau=yaw.tau)
    fitted = fitted_yaw_loop(profile, ident)
    print(f"yaw PD from the motors: K_c {ident.K_c:.3f}, K_d {ident.K_d:.3f}, R² {ident.r2:.3f} (per flight "
          + ", ".join(f"{r:.3f}" for r in ident.r2_flights) + f"), rms {ident.rms:.4f}, ψ_ref "
          + ", ".join(f"{r:+.3f}" for r in ident.yaw_ref) + " rad")
    print(f"return after a twist: {ident.decay:.3f}/s (each: "
          + ", ".join(f"{d:.2f}" for d in ident.decay_twists) + ")")
    print(f"free-response regression (τ {yaw.tau:g} s): K_eq {ident.free_K_eq:.3g}, 1/T_1 "
          f"{ident.free_inv_T_1:.3g}, R² {ident.free_r2:.3f}")
    print(f"with K_eq {yaw.K_eq:g}: T_1 {fitted.T_1:.3f} s gives the return rate; {profile.name} has K_c "
          f"{yaw.K_c:g}, K_d {yaw.K_d:g}, T_1 {yaw.T_1:g}: slowest pole {slowest_pole(yaw):.3f}/s")
    print()
    keys = ("e_z", "e_z hover", "xacc", "yacc", "zacc", "roll", "pitch", "roll hover", "pitch hover",
            "motor hover", "yaw_out hover", "twist swing", "twist yaw_out peak", "twist s", "twist return s")
    print("| flight | " + " | ".join(keys) + " |")
    print("|---|" + "---|" * len(keys))
    sims: dict[str, Flight] = {}
    for name, scenario, seconds, count in FLIGHTS:
        sim_result = simulate(profile, scenario, args.seed, duration_s=seconds,
                              count=count if scenario == "syt" else 1)
        sim = from_sim(sim_result, profile)
        sims[name] = sim
        for label, f in ((f"real {name}", reals[name]), (f"sim {scenario}×{count} {seconds:g} s", sim)):
            s = stats(f)
            print(f"| {label} | " + " | ".join(f"{s[k]:.3g}" for k in keys) + " |")
    # before: the assumed loop, with the people calibrated on it as they were then
    before = replace(profile, loops=replace(profile.loops, yaw=ASSUMED_YAW_LOOP))
    old = from_sim(simulate(before, "syt", args.seed, duration_s=24.4, count=4, base=before), before)
    s = stats(old)
    print("| sim syt×4 24.4 s, yaw loop before identification | "
          + " | ".join(f"{s[k]:.3g}" for k in keys) + " |")
    shipped = replace(sims["syt-flight1"], name=f"sim syt×4 seed {args.seed}, {profile.name} as shipped")
    old = replace(old, name=f"sim syt×4 seed {args.seed}, the assumed yaw loop (before)")
    _plot([replace(reals["syt-flight1"], name="real syt-flight1"), shipped, old], Path(args.out))


if __name__ == "__main__":
    main()
