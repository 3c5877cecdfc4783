"""How fast the simulator runs: seconds per 20 s scenario at 1 kHz, single thread.

    .venv/bin/python bench/sim_speed.py [--repeat 3] [--airframe airframes/qdrone-base.yaml]

Prints a table: airframe, scenario, seconds per scenario (best of ``--repeat`` seeds; the
whole of :func:`companion.sim.simulate`: vehicle, sensors and messages), messages made, and
the real-time factor (simulated seconds per wall-clock second).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from companion.profile import load_profile
from companion.sim import simulate

ROOT = Path(__file__).resolve().parent.parent
AIRFRAMES = ("airframes/qdrone-base.yaml", "airframes/f550-hexa.yaml")
SCENARIOS = ("hover", "sdp", "cddp", "syt", "push", "brush", "knock", "collision", "wind", "move",
             "sdp+wind", "cddp+move", "push+wind")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--airframe", action="append", default=[], help="profile YAML (repeatable)")
    ap.add_argument("--repeat", type=int, default=3, help="seeds per scenario; the best is shown")
    ap.add_argument("--duration", type=float, default=20.0, help="scenario length, s")
    args = ap.parse_args()
    paths = args.airframe or [str(ROOT / a) for a in AIRFRAMES]
    print(f"{'airframe':12s} {'scenario':11s} {'s/scenario':>10s} {'messages':>9s} {'real-time x':>11s}")
    for path in paths:
        profile = load_profile(path)
        for name in SCENARIOS:
            best, messages = float("inf"), 0
            for seed in range(args.repeat):
                t0 = time.perf_counter()
                result = simulate(profile, name, seed, duration_s=args.duration)
                wall = time.perf_counter() - t0
                if wall < best:
                    best, messages = wall, len(result.messages)
            factor = args.duration / best
            print(f"{profile.name:12s} {name:11s} {best:10.3f} {messages:9d} {factor:11.1f}")


if __name__ == "__main__":
    main()
