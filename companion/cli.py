"""The ``companion`` command and its subcommands."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from companion.errors import CompanionError


def _cmd_check(args: argparse.Namespace) -> int:
    from companion.profile import load_profile

    status = 0
    for path in args.profiles:
        try:
            p = load_profile(path)
        except CompanionError as exc:
            print(f"FAIL {exc}")
            status = 1
            continue
        assumed = [n for n in ("altitude", "tilt", "yaw") if getattr(p.loops, n).assumed]
        note = f" (assumed loops: {', '.join(assumed)})" if assumed else ""
        print(f"OK   {path}: {p.name}, {p.autopilot}, {p.mass_kg:g} kg{note}")
    return status


def _cmd_demo(args: argparse.Namespace) -> int:
    print("companion demo: the live service against the simulated autopilot is not built yet.")
    print("What works now: `companion check`, `companion tid`, `companion sim` (see README).")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="companion", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("check", help="validate airframe profiles and print the verdict")
    p.add_argument("profiles", nargs="+", metavar="PROFILE")
    p.set_defaults(func=_cmd_check)

    p = sub.add_parser("demo", help="run the service against the built-in simulated autopilot")
    p.set_defaults(func=_cmd_demo)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args))
    except CompanionError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
