"""``companion demo --sitl``: the demo a user runs to see the product on a real autopilot."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def test_the_sitl_demo_releases_to_a_pull_and_not_to_the_wind() -> None:
    p = subprocess.run([sys.executable, "-m", "companion.cli", "demo", "--sitl"], cwd=ROOT,
                       capture_output=True, text=True, timeout=400)
    out = p.stdout + p.stderr
    assert p.returncode == 0, out[-3000:]
    wind, pull = out.split("=== a person pulls")
    assert "--> no release (right)" in wind and "payload released" not in wind
    assert "released; ArduPilot says 'Gripper load released', servo 8 at 1100 µs" in pull, pull
