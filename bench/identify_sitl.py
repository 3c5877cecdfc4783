"""`companion identify` on ArduCopter SITL, frame by frame, and the TID between them (run by hand;
prints the tables of docs/identify.md).

Each frame boots in its own SITL instance (side by side), hovers, and the product flies its
excitation over the companion port and identifies it (``companion.excite``, ``companion
identify``); then SITL shoves it (``SIM_SHOVE_Z``, a raised cosine of force / mass over 1.5 s)
and twists it (``SIM_TWIST_Z``). Reported:

1. per frame and loop: K_eq, T_p, τ, T_1, the fit's R² and the held-out repetition's;
2. per shove and twist: R² of the loop model's predicted error against what SITL flew;
3. per pair (frame → quad, the same force): e_z, ‖a‖ and tilt of the frame raw, and through
   each TID variant, against the quad's own, as relative RMS;
4. the shipped SDP model on every shove, with the identified profile (the TID) and with the
   base's profile (no TID: the frame taken for the QDrone), and the plain 3 cm threshold on e_z.

    .venv/bin/python bench/identify_sitl.py [--frames quad,hexa,freestyle,callisto] [--out DIR]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "tests" / "sitl"))

import identify_proof as proof  # noqa: E402
from conftest import find_launcher  # noqa: E402

from companion.profile import default_base_path  # noqa: E402
from companion.sim.ardupilot import ArduCopterSitl  # noqa: E402

FORCES = {"quad": (9.0, 4.8, 15.0), "hexa": (9.0,), "freestyle": (4.8,), "callisto": (15.0,)}


def replay(tlog: Path, airframe: str) -> list[dict[str, object]]:
    out = subprocess.run([sys.executable, "-m", "companion.cli", "replay", str(tlog), "--airframe",
                          airframe, "--model", str(ROOT / "models" / "sdp")],
                         capture_output=True, text=True, timeout=300, check=True)
    return [e for e in (json.loads(x) for x in out.stdout.splitlines() if x.startswith("{"))
            if e["event"] == "detection"]


def threshold(shove: proof.Shove, metres: float = 0.03) -> bool:
    """The baseline a user tries first: e_z beyond 3 cm during the shove or the second after."""
    t, z = proof._altitude(shove.tlog)
    t0, t1 = shove.truth[0][0] / 1e3, shove.truth[-1][0] / 1e3
    ref = z[(t > t0 - 2.0) & (t < t0)].mean()
    inside = (t >= t0) & (t <= t1 + 1.0)
    return bool(((ref - z[inside]) > metres).any())


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--frames", default="quad,hexa,freestyle,callisto")
    ap.add_argument("--out", default="/tmp/identify-sitl")
    ap.add_argument("--first-instance", type=int, default=10)
    args = ap.parse_args()
    launcher, reason = find_launcher()
    if launcher is None:
        print(reason)
        return 2
    keys = args.frames.split(",")
    out = Path(args.out)
    runs: dict[str, proof.FrameRun] = {}
    t_start = time.monotonic()

    def fly(i: int, key: str) -> None:
        spec = proof.FRAMES[key]
        with ArduCopterSitl(launcher, out / key / "sitl", frame=spec.frame,
                            instance=args.first_instance + i, defaults=spec.defaults) as sitl:
            runs[key] = proof.fly_frame(sitl, spec, out / key, FORCES[key])

    threads = [threading.Thread(target=fly, args=(i, k)) for i, k in enumerate(keys)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    print(f"{len(runs)} frames flown in {time.monotonic() - t_start:.0f} s wall\n")

    print("| frame | mass kg | loop | K_eq | T_p s | tau s | T_1 s | fit R² | held-out R² |")
    print("|---|---:|---|---:|---:|---:|---:|---:|---:|")
    for key, run in runs.items():
        if run.aborted:
            print(f"| {key} | aborted: {run.aborted} |")
            continue
        p = run.profile
        for loop in ("altitude", "yaw", "tilt"):
            lp = getattr(p.loops, loop)
            rec = proof.identified(run, loop)
            fit, hold = rec.get("fit_r2", "-"), rec.get("holdout_r2", "-")
            print(f"| {key} | {p.mass_kg:g} | {loop} | {lp.K_eq:.4g} | {lp.T_p:.4f} | {lp.tau:.4f} | "
                  f"{lp.T_1:.3g} | {fit} | {hold} |")

    print("\n| frame | disturbance | predicted-error R² |")
    print("|---|---|---:|")
    for key, run in runs.items():
        if run.aborted:
            continue
        for s in run.shoves:
            r2, *_ = proof.shove_prediction(run.profile, s)
            print(f"| {key} | shove {s.force_n:g} N ({s.force_n / run.spec.mass_kg:.2f} m/s²) | {r2:.4f} |")
        for tw in run.twists:
            r2, *_ = proof.twist_prediction(run.profile, tw)
            print(f"| {key} | twist {tw.peak_rad_s2:g} rad/s² | {r2:.4f} |")

    if "quad" in runs:
        print("\n| frame → quad | force N | variant | e_z | ‖a‖ | tilt |")
        print("|---|---:|---|---:|---:|---:|")
        for key, run in runs.items():
            if key == "quad" or run.aborted:
                continue
            force = run.shoves[0].force_n
            for variant, row in proof.transfer(run, runs["quad"], force).items():
                print(f"| {key} | {force:g} | {variant} | {row['e_z'] * 100:.1f} % | "
                      f"{row['acc_norm'] * 100:.1f} % | {row['tilt'] * 100:.1f} % |")

    base = default_base_path()
    print("\n| frame | shove | SDP, identified profile (TID) | SDP, base profile (no TID) | e_z > 3 cm |")
    print("|---|---|---|---|---|")
    for key, run in runs.items():
        if run.aborted:
            continue
        for s in run.shoves:
            window = (s.truth[0][0], s.truth[-1][0] + 1000)

            def verdict(found: list[dict[str, object]], window: tuple[int, int] = window) -> str:
                inside = [e for e in found if window[0] <= int(str(e["time_boot_ms"])) <= window[1]]
                if not found:
                    return "not found"
                lat = (int(str(inside[0]["time_boot_ms"])) - window[0]) / 1e3 if inside else None
                return (f"found, {lat:.2f} s after the start" if lat is not None else "") + \
                    (f" ({len(found) - len(inside)} outside)" if len(found) > len(inside) else "")

            print(f"| {key} | {s.force_n:g} N | {verdict(replay(s.tlog, str(run.profile_path)))} | "
                  f"{verdict(replay(s.tlog, base))} | {'yes' if threshold(s) else 'no'} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
