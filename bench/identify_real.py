"""What the four real QDrone flights can identify with `companion identify`'s plant fit (run by
hand; prints a table for docs/identify.md).

The flights (``../shared/data/qdrone-real``, 1 kHz, hovering, with twists and pushes) carry the
motor commands and the motion, but no excitation flown on purpose: the hover between interactions
is all there is (a person's twist or push is an external torque or force nobody measured, so those
seconds, and one second either side, are left out). Each loop's plant is fitted as identify fits
it (``companion.identify.fit_plant``), on three flights, and scored on the fourth:

* yaw: the yaw acceleration (twice-differentiated yaw, 10 Hz) from (m1 + m4) − (m2 + m3);
* altitude: the vertical inertial acceleration (10 Hz) from the motors' mean, the climb rate from
  e_z (clipped by the recorder at ±0.2 m: those samples are left out too).

    .venv/bin/python bench/identify_real.py [--data ../shared/data/qdrone-real]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
from scipy import signal

import companion.identify as ident
from companion.frames import GRAVITY, down_axis_frd
from companion.profile import default_base_path, load_profile

ROOT = Path(__file__).resolve().parent.parent
RATE = 1000.0


def signals(path: Path, loop: str) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(input, acceleration, rate, usable) of one flight for ``loop``."""
    a = np.genfromtxt(path, delimiter=",", names=True)
    near = np.convolve((a["label"] > 0.5).astype(float), np.ones(int(2 * RATE) + 1), mode="same") > 0
    if loop == "yaw":
        rate = ident.derivative(np.unwrap(a["yaw"]), RATE, 10.0)
        u = (a["motor1"] + a["motor4"]) - (a["motor2"] + a["motor3"])
        return u, ident.derivative(rate, RATE, 10.0), rate, ~near
    r31, r32, r33 = down_axis_frd(a["roll"], a["pitch"])
    up = -(r31 * a["xacc"] + r32 * a["yacc"] + r33 * a["zacc"] + GRAVITY)
    up = signal.sosfiltfilt(signal.butter(2, 10.0, fs=RATE, output="sos"), up)
    u = (a["motor1"] + a["motor2"] + a["motor3"] + a["motor4"]) / 4.0
    climb = -ident.derivative(a["e_z_m"], RATE, 5.0)
    return u, up, climb, ~near & (np.abs(a["e_z_m"]) < 0.19)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--data", default=str(ROOT.parent / "shared" / "data" / "qdrone-real"))
    args = ap.parse_args()
    files = sorted(Path(args.data).glob("syt-flight*.csv"))
    if not files:
        print(f"no flights at {args.data}")
        return 2
    base = load_profile(default_base_path())
    print("| loop | held out | K (per unit of motor command) | T_p s | tau s | T_1 s | fit R² "
          "| held-out R² |")
    print("|---|---|---:|---:|---:|---:|---:|---:|")
    for loop in ("yaw", "altitude"):
        parts = [signals(f, loop) for f in files]
        for k, f in enumerate(files):
            u, acc, rate = (np.concatenate([p[j] for p in parts]) for j in range(3))
            fit_m = np.concatenate([p[3] & (i != k) for i, p in enumerate(parts)])
            hold_m = np.concatenate([p[3] & (i == k) for i, p in enumerate(parts)])
            r = ident.fit_plant(u, acc, rate, fit_m, hold_m, rate_hz=RATE)
            print(f"| {loop} | {f.stem} | {r.k[0]:.3g} | {r.T_p:.4f} | {r.tau:.4f} | {r.T_1:.3g} | "
                  f"{r.r2_fit:.3f} | {r.r2_holdout:.3f} |")
        lp = getattr(base.loops, loop)
        print(f"| {loop} | shipped {base.name} | K_eq {lp.K_eq:g} (per unit of its PD's output) | "
              f"{lp.T_p:g} | {lp.tau:g} | {lp.T_1:g} | | |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
