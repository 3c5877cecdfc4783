"""Leave one family of people out: train a detector without each family, score it on that family
(run by hand, idle machine; prints the table of docs/results.md and writes each run's JSON).

For every family of :data:`companion.sim.people.OWN_FAMILIES` it runs, as a user would::

    companion train --isp ISP --exclude-family F --out OUT/F --seeds S --max-minutes M --threads 1
    companion evaluate --model OUT/F --suite holdout-family --family F --count N --json OUT/F.json

and then the blind judge (``--family blind``) on ``--model`` (the shipped model: it never saw that
family). Each row: found / pulls, false detections, negatives that fired, latency, by length, beside
the plain e_z threshold and the paper's network on the same scenarios.

    .venv/bin/python bench/holdout_families.py [--isp sdp] [--out /tmp/lofo] [--seeds 20]
        [--max-minutes 6] [--count 200] [--families trapezoid,slip] [--model models/sdp]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path
from typing import Any

from companion.sim.people import OWN_FAMILIES

ROOT = Path(__file__).resolve().parent.parent


def _run(args: list[str]) -> None:
    print("$ companion " + " ".join(args), file=sys.stderr, flush=True)
    subprocess.run([sys.executable, "-m", "companion.cli", *args], check=True, cwd=ROOT)


def _row(family: str, model: str, got: dict[str, Any]) -> str:
    def cell(s: dict[str, Any] | None) -> str:
        if not s:
            return "-"
        lat = f", {s['latency_p50_s']:.2f} / {s['latency_p95_s']:.2f} s" if s.get("latency_p50_s") else ""
        return (f"{s['detected']}/{s['interactions']}, {s['false_detections']} false "
                f"({s['negatives'] - s['negatives_clear']}/{s['negatives']} negatives){lat}")

    def lengths(s: dict[str, Any]) -> str:
        return " ".join(f"{k[3:]} {d}/{n}" for k, (d, n) in sorted(s.get("by_length", {}).items()))

    m = got["model"]
    return (f"| {family} | {model} | {cell(m)} | {lengths(m)} | {cell(got.get('baseline'))} "
            f"| {cell(got.get('paper_network'))} |")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--isp", default="sdp", choices=("sdp", "cddp"))
    ap.add_argument("--out", default="/tmp/lofo")
    ap.add_argument("--seeds", type=int, default=20)
    ap.add_argument("--max-minutes", type=float, default=6.0)
    ap.add_argument("--count", type=int, default=200)
    ap.add_argument("--families", default=",".join(OWN_FAMILIES))
    ap.add_argument("--model", default=None, help="the shipped model, scored on the blind judge")
    ap.add_argument("--skip-train", action="store_true", help="score models already in OUT")
    a = ap.parse_args()
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    for family in [f.strip() for f in a.families.split(",") if f.strip()]:
        model = out / family
        if not a.skip_train:
            _run(["train", "--isp", a.isp, "--exclude-family", family, "--out", str(model), "--seeds",
                  str(a.seeds), "--max-minutes", str(a.max_minutes), "--threads", "1", "--quiet"])
        res = out / f"{family}.json"
        _run(["evaluate", "--model", str(model), "--suite", "holdout-family", "--family", family,
              "--count", str(a.count), "--json", str(res)])
        got = json.loads(res.read_text())["holdout-family"][f"family {family}"]
        rows.append(_row(family, f"without {family}", got))
    if a.model:
        res = out / "blind.json"
        _run(["evaluate", "--model", a.model, "--suite", "holdout-family", "--family", "blind",
              "--count", str(a.count), "--json", str(res)])
        got = json.loads(res.read_text())["holdout-family"]["family blind"]
        rows.append(_row("blind", Path(a.model).name, got))
    print(f"\n| held-out family | model | {a.isp.upper()}: found, false (negatives fired), latency p50 / p95 "
          "| by length | e_z threshold (card) | paper's network |")
    print("|---|---|---|---|---|---|")
    for r in rows:
        print(r)
    return 0


if __name__ == "__main__":
    sys.exit(main())
