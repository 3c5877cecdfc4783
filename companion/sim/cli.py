"""``companion sim``: simulate a scenario into a tlog, or many into a training dataset.

::

    companion sim --airframe airframes/qdrone-base.yaml --scenario sdp --seed 3 --out x.tlog
    companion sim dataset --airframe airframes/qdrone-base.yaml --scenarios sdp,push,wind \\
        --seeds 0:100 --out data/sdp-base
    companion sim list
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from companion.errors import ScenarioError, TlogError

__all__ = ["MAX_SEEDS", "check_out_file", "parse_seeds", "register"]

MAX_SEEDS = 100_000


def register(subparsers: argparse._SubParsersAction[Any]) -> None:
    """Add the ``sim`` command (with its ``dataset`` and ``list`` subcommands)."""
    p = subparsers.add_parser(
        "sim", help="simulate scenarios: a tlog (default), a training dataset, the scenario list",
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    _common(p, required=False)
    p.add_argument("--scenario", help="scenario name, parts joined by '+' (see `companion sim list`)")
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument("--out", help="the .tlog to write; its side file is <out>.json")
    p.add_argument("--count", type=int, default=1, help="interactions in the scenario (default 1)")
    p.add_argument("--wind", type=float, default=None, metavar="M_S",
                   help="mean wind speed for scenarios with wind (default: random 0.5–5 m/s)")
    p.set_defaults(func=_cmd_tlog, sim_parser=p)
    sub = p.add_subparsers(dest="sim_command", metavar="{dataset,list}")

    d = sub.add_parser("dataset", help="simulate scenarios × seeds into a dataset folder")
    _common(d, required=True)
    d.add_argument("--scenarios", required=True, help="comma-separated scenario names")
    d.add_argument("--seeds", required=True, help="seeds: A:B (A to B−1), or a comma list")
    d.add_argument("--out", required=True, help="the dataset folder (created; must be new or empty)")
    d.add_argument("--jobs", type=int, default=1, help="processes to use (default 1)")
    d.add_argument("--overwrite", action="store_true", help="write into an existing folder")
    d.set_defaults(func=_cmd_dataset)

    s = sub.add_parser("list", help="print the scenario names")
    s.set_defaults(func=_cmd_list)


def parse_seeds(text: str) -> list[int]:
    """``"0:100"`` → 0..99, ``"3"`` → [3], ``"1,4,9"`` → [1, 4, 9].

    :class:`ScenarioError` for anything else: not integers, a negative seed, an empty range
    (``5:2``), a seed given twice, more than :data:`MAX_SEEDS` seeds.
    """
    what = f"--seeds {text!r}"
    try:
        if ":" in text:
            a, b = text.split(":", 1)
            lo, hi = int(a), int(b)
            if lo < 0:
                raise ScenarioError(f"{what}: expected non-negative seeds")
            if hi <= lo:
                raise ScenarioError(f"{what}: A:B means A to B−1; expected A < B")
            if hi - lo > MAX_SEEDS:
                raise ScenarioError(f"{what}: {hi - lo} seeds; expected at most {MAX_SEEDS}")
            return list(range(lo, hi))
        seeds = [int(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise ScenarioError(f"{what}: expected A:B or a comma-separated list of integers") from None
    if not seeds:
        raise ScenarioError(f"{what}: expected at least one seed")
    if min(seeds) < 0:
        raise ScenarioError(f"{what}: expected non-negative seeds")
    if len(seeds) > MAX_SEEDS:
        raise ScenarioError(f"{what}: {len(seeds)} seeds; expected at most {MAX_SEEDS}")
    seen: set[int] = set()
    for x in seeds:
        if x in seen:
            raise ScenarioError(f"{what}: seed {x} is given twice; expected each seed once")
        seen.add(x)
    return seeds


def check_out_file(path: str) -> None:
    """Refuse, before anything is simulated, a ``--out`` log that could not be written:
    a folder, a missing or non-folder parent, a side file path that is a folder."""
    p = Path(path)
    if p.is_dir():
        raise TlogError(p, "is a folder; expected the path of a .tlog file to write")
    parent = p.parent
    if not parent.exists():
        raise TlogError(p, f"the folder {str(parent)!r} does not exist")
    if not parent.is_dir():
        raise TlogError(p, f"{str(parent)!r} is not a folder")
    from companion.sim.tlogfile import side_file

    side = side_file(p)
    if side.is_dir():
        raise TlogError(side, "is a folder; expected the path of the side file to write")


def _common(p: argparse.ArgumentParser, *, required: bool) -> None:
    p.add_argument("--airframe", required=required, metavar="PROFILE", help="airframe profile YAML")
    p.add_argument("--duration", type=float, default=20.0, help="seconds per scenario (default 20)")
    p.add_argument("--rate", type=float, default=1000.0, help="simulation rate, Hz (default 1000)")


def _cmd_tlog(args: argparse.Namespace) -> int:
    from companion.profile import load_profile
    from companion.sim.scenarios import simulate
    from companion.sim.tlogfile import write_tlog

    missing = [f"--{k}" for k in ("airframe", "scenario", "out") if getattr(args, k) is None]
    if missing:
        args.sim_parser.error(f"the following arguments are required: {', '.join(missing)}")
    check_out_file(args.out)
    profile = load_profile(args.airframe)
    result = simulate(profile, args.scenario, args.seed, duration_s=args.duration, rate_hz=args.rate,
                      count=args.count, wind_m_s=args.wind)
    side = write_tlog(result, args.out)
    labels = ", ".join(f"{a:.2f}–{b:.2f} s" for a, b in result.label_intervals) or "none"
    print(f"{args.out}: {profile.name}, {args.scenario}, seed {args.seed}, {result.duration_s:g} s, "
          f"{len(result.messages)} messages, {len(result.events)} events, labels ({result.label_kind}): "
          f"{labels}; side file {side}")
    return 0


def _cmd_dataset(args: argparse.Namespace) -> int:
    from companion.profile import load_profile
    from companion.sim.dataset import write_dataset

    scenarios = [s.strip() for s in args.scenarios.split(",") if s.strip()]
    if not scenarios:
        raise ScenarioError(f"--scenarios {args.scenarios!r}: expected at least one scenario name")
    seeds = parse_seeds(args.seeds)
    profile = load_profile(args.airframe)
    total = len(scenarios) * len(seeds)
    step = max(1, total // 20)

    def progress(done: int, n: int) -> None:
        if done % step == 0 or done == n:
            print(f"  {done}/{n}", file=sys.stderr)

    manifest = write_dataset(args.out, profile, scenarios, seeds, duration_s=args.duration,
                             rate_hz=args.rate, jobs=args.jobs, overwrite=args.overwrite,
                             progress=progress)
    labelled = sum(1 for e in manifest.entries if e.labels_ms)
    print(f"{args.out}: {len(manifest.entries)} scenarios ({labelled} with labels) on {profile.name}")
    return 0


def _cmd_list(args: argparse.Namespace) -> int:
    from companion.sim.scenarios import SCENARIOS

    for name, what in SCENARIOS:
        print(f"{name:10s} {what}")
    print("combine parts with '+', e.g. sdp+wind, cddp+move, push+wind (one interaction kind at most)")
    return 0
