"""``companion sim``: simulate a scenario into a tlog, or many into a training dataset.

::

    companion sim --airframe airframes/qdrone-base.yaml --scenario sdp --seed 3 --out x.tlog
    companion sim dataset --airframe airframes/qdrone-base.yaml --scenarios sdp,push,wind \\
        --seeds 0:100 --out data/sdp-base
    companion sim list
    companion sim serve --airframe airframes/f550-hexa.yaml --connection tcpin:0.0.0.0:5760 \\
        --scenario sdp --seed 3 --duration 60 --takeoff 5 [--loss 0.1 --deny 211 ...]
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import math
import signal
import sys
from pathlib import Path
from typing import Any

from companion.errors import ScenarioError, TlogError

__all__ = ["MAX_SEEDS", "check_out_file", "parse_command_ids", "parse_seeds", "register"]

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
    sub = p.add_subparsers(dest="sim_command", metavar="{dataset,list,serve}")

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

    _register_serve(sub)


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


# ---------------------------------------------------------------------------------------------
# companion sim serve
# ---------------------------------------------------------------------------------------------

_SERVE_HELP = """\
Serve the simulator live as a fake PX4 or ArduPilot autopilot, for tests, demos and users without
a drone. It streams the scenario in real time at the rates asked for with SET_MESSAGE_INTERVAL,
answers mode changes, DO_REPOSITION, DO_GRIPPER and DO_SET_SERVO with COMMAND_ACK as the real
autopilot does, and can inject link faults. One line per command received, per ACK sent and per
scripted event (with its time_boot_ms). The telemetry is scripted: a hold changes the reported
mode, not the motion. Ctrl-C stops it.

connections: udpout:HOST:PORT (like PX4 SITL; the companion listens with udpin:0.0.0.0:PORT),
udpin:HOST:PORT, tcpin:HOST:PORT (like ArduPilot SITL on 5760), tcp:HOST:PORT, serial:DEV:BAUD.
"""


def _register_serve(sub: argparse._SubParsersAction[Any]) -> None:
    s = sub.add_parser("serve", help="serve the simulator live as a fake autopilot over UDP, TCP or serial",
                       description=_SERVE_HELP, formatter_class=argparse.RawDescriptionHelpFormatter)
    s.add_argument("--airframe", required=True, metavar="PROFILE", help="airframe profile YAML")
    s.add_argument("--connection", default="udpout:127.0.0.1:14540",
                   help="where to serve (default udpout:127.0.0.1:14540)")
    s.add_argument("--scenario", default="sdp", help="scenario name, parts joined by '+' (default sdp)")
    s.add_argument("--seed", type=int, default=0, help="random seed (default 0; with --loop, +1 per flight)")
    s.add_argument("--duration", type=_number("--duration", 1.0, 3600.0), default=60.0, metavar="S",
                   help="seconds of scenario (default 60)")
    s.add_argument("--rate", type=float, default=1000.0, help="simulation rate, Hz (default 1000)")
    s.add_argument("--count", type=int, default=1, help="interactions in the scenario (default 1)")
    s.add_argument("--wind", type=float, default=None, metavar="M_S",
                   help="mean wind for scenarios with wind")
    s.add_argument("--flavour", choices=("px4", "ardupilot"), default=None,
                   help="autopilot to pretend to be (default: the profile's)")
    s.add_argument("--mode", default=None,
                   help="the flight mode it hovers in (default: the profile's first allowed hover mode)")
    s.add_argument("--takeoff", type=_number("--takeoff", 0.0, 120.0), default=5.0, metavar="S",
                   help="seconds of climb before the scenario, after 1 s disarmed on the ground "
                        "(default 5; 0: start hovering)")
    s.add_argument("--loop", action="store_true", help="fly the scenario again with the next seed, for ever")
    s.add_argument("--speed", type=_number("--speed", 0.01, 100.0), default=1.0,
                   help="boot-clock seconds per real second (default 1)")
    s.add_argument("--system-id", type=_integer("--system-id", 1, 255), default=1, help="our system id (1)")
    s.add_argument("--boot-ms", type=_integer("--boot-ms", 0, 2**31 - 1), default=0,
                   help="the boot clock at start, ms (default 0)")
    f = s.add_argument_group("link faults (probabilities per packet, 0 to 1)")
    for name, what in (("loss", "lose packets"), ("duplicate", "send packets twice"),
                       ("reorder", "send a packet after the next one"), ("corrupt", "change a byte"),
                       ("garbage", "put random bytes before a packet"),
                       ("spike", "delay a packet by --spike-ms more")):
        f.add_argument(f"--{name}", type=_number(f"--{name}", 0.0, 1.0), default=0.0, metavar="P", help=what)
    f.add_argument("--burst", type=_burst, default=0.0, metavar="N",
                   help="mean length of a loss burst, packets (default 0: independent losses)")
    f.add_argument("--delay-ms", type=_number("--delay-ms", 0.0, 10_000.0), default=0.0, metavar="MS",
                   help="delay every packet")
    f.add_argument("--spike-ms", type=_number("--spike-ms", 0.0, 10_000.0), default=0.0, metavar="MS",
                   help="the extra delay of a spike")
    f.add_argument("--faults-in", action="store_true", help="also lose, duplicate, corrupt what is received")
    f.add_argument("--fault-seed", type=_integer("--fault-seed", 0, 2**32 - 1), default=0,
                   help="random seed of the faults")
    c = s.add_argument_group("command answers (COMMAND ids or names, comma-separated, repeatable)")
    for option, what in (("deny", "answer DENIED"), ("fail", "answer FAILED"),
                         ("reject", "answer TEMPORARILY_REJECTED"), ("unsupported", "answer UNSUPPORTED"),
                         ("in-progress", "answer IN_PROGRESS for ever"), ("ignore", "never answer")):
        c.add_argument(f"--{option}", action="append", default=[], metavar="CMD", help=what)
    c.add_argument("--from-retry", action="append", default=[], metavar="CMD=N",
                   help="answer CMD only from the Nth retry (confirmation >= N)")
    c.add_argument("--gripper-fails", action="store_true", help="DO_GRIPPER answers FAILED")
    c.add_argument("--signing-key-file", metavar="FILE",
                   help="MAVLink 2 signing key (64 hex digits or a passphrase): sign everything sent, "
                        "drop unsigned packets")
    c.add_argument("--gripper-s", type=_number("--gripper-s", 0.0, 60.0), default=0.5, metavar="S",
                   help="PX4: seconds from DO_GRIPPER's IN_PROGRESS to its ACCEPTED (default 0.5)")
    s.set_defaults(func=_cmd_serve)


def parse_command_ids(option: str, text: str) -> list[int]:
    """``"211,DO_SET_SERVO"`` → [211, 183]: MAV_CMD ids or the names the fake knows.

    :class:`ScenarioError` naming ``option`` for anything else.
    """
    from companion.sim.serve import COMMAND_NAMES

    by_name = {name: cmd for cmd, name in COMMAND_NAMES.items()}
    out = []
    for word in (w.strip() for w in text.split(",")):
        if not word:
            continue
        name = word.upper().removeprefix("MAV_CMD_")
        if name in by_name:
            out.append(by_name[name])
            continue
        try:
            cmd = int(word)
        except ValueError:
            raise ScenarioError(f"{option} {text!r}: {word!r} is not a command id; expected MAV_CMD ids "
                                f"(e.g. 211) or names ({', '.join(sorted(by_name))})") from None
        if not 0 <= cmd <= 65535:
            raise ScenarioError(f"{option} {text!r}: command {cmd} outside 0..65535")
        out.append(cmd)
    if not out:
        raise ScenarioError(f"{option} {text!r}: expected at least one command id")
    return out


def _number(option: str, lo: float, hi: float) -> Any:
    def parse(text: str) -> float:
        try:
            v = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a number from {lo:g} to {hi:g}, "
                                             f"got {text!r}") from None
        if not (math.isfinite(v) and lo <= v <= hi):
            raise argparse.ArgumentTypeError(f"expected a number from {lo:g} to {hi:g}, got {text}")
        return v

    parse.__name__ = option
    return parse


def _integer(option: str, lo: int, hi: int) -> Any:
    def parse(text: str) -> int:
        try:
            v = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer from {lo} to {hi}, got {text!r}") from None
        if not lo <= v <= hi:
            raise argparse.ArgumentTypeError(f"expected an integer from {lo} to {hi}, got {text}")
        return v

    parse.__name__ = option
    return parse


def _burst(text: str) -> float:
    v = _number("--burst", 0.0, 1000.0)(text)
    if 0.0 < v < 1.0:
        raise argparse.ArgumentTypeError(f"expected 0 or a mean burst length of at least 1 packet, "
                                         f"got {text}")
    return float(v)


def _policies(args: argparse.Namespace) -> dict[int, Any]:
    from companion.sim.serve import CommandPolicy

    answers: dict[int, tuple[str, str]] = {}
    for option, answer in (("deny", "deny"), ("fail", "fail"), ("reject", "temporarily_rejected"),
                           ("unsupported", "unsupported"), ("in_progress", "in_progress"),
                           ("ignore", "ignore")):
        flag = "--" + option.replace("_", "-")
        for text in getattr(args, option):
            for cmd in parse_command_ids(flag, text):
                if cmd in answers and answers[cmd][0] != flag:
                    raise ScenarioError(f"{flag} {cmd}: command {cmd} is already given to {answers[cmd][0]}; "
                                        "expected one answer per command")
                answers[cmd] = (flag, answer)
    retries: dict[int, int] = {}
    for text in args.from_retry:
        cmds, sep, n = text.rpartition("=")
        try:
            count = int(n)
        except ValueError:
            count = -1
        if not sep or not 0 <= count <= 255:
            raise ScenarioError(f"--from-retry {text!r}: expected CMD=N with N a confirmation number "
                                "from 0 to 255 (e.g. 211=2)")
        for cmd in parse_command_ids("--from-retry", cmds):
            retries[cmd] = count
    return {cmd: CommandPolicy(answers[cmd][1] if cmd in answers else "accept",  # type: ignore[arg-type]
                               retries.get(cmd, 0))
            for cmd in sorted(set(answers) | set(retries))}


def _signing_key(path: str | None) -> bytes | None:
    if path is None:
        return None
    from companion.link import load_signing_key

    return load_signing_key(path)


def _cmd_serve(args: argparse.Namespace) -> int:
    from companion.profile import load_profile
    from companion.sim.faults import Faults
    from companion.sim.serve import ServeConfig
    from companion.transport import parse_connection

    parse_connection(args.connection)  # a bad --connection fails before anything is simulated
    faults = Faults(loss=args.loss, burst=args.burst, duplicate=args.duplicate, reorder=args.reorder,
                    corrupt=args.corrupt, garbage=args.garbage, delay_ms=args.delay_ms, spike=args.spike,
                    spike_ms=args.spike_ms, incoming=args.faults_in, seed=args.fault_seed)
    config = ServeConfig(profile=load_profile(args.airframe), scenario=args.scenario, seed=args.seed,
                         duration_s=args.duration, rate_hz=args.rate, count=args.count, wind_m_s=args.wind,
                         flavour=args.flavour, mode=args.mode, takeoff_s=args.takeoff, loop=args.loop,
                         speed=args.speed, gripper_s=args.gripper_s,
                         boot_ms=args.boot_ms, system_id=args.system_id, faults=faults,
                         policies=_policies(args), gripper_fails=args.gripper_fails,
                         signing_key=_signing_key(args.signing_key_file))
    try:
        return asyncio.run(_serve(config, args.connection))
    except (KeyboardInterrupt, asyncio.CancelledError):
        print("stopped", flush=True)
        return 0


async def _serve(config: Any, connection: str) -> int:
    from companion.sim.serve import FakeAutopilot
    from companion.transport import open_transport

    main = asyncio.current_task()
    if main is not None:
        with contextlib.suppress(NotImplementedError, RuntimeError):  # no signals off the main thread
            asyncio.get_running_loop().add_signal_handler(signal.SIGTERM, main.cancel)
    transport = await open_transport(connection)
    fake = FakeAutopilot(config, transport)
    p = config.profile
    extras = [f"take-off {config.takeoff_s:g} s" if config.takeoff_s else "starts hovering"]
    if config.loop:
        extras.append("loop")
    if config.speed != 1.0:
        extras.append(f"speed x{config.speed:g}")
    if config.faults.active:
        extras.append(f"faults: {config.faults.describe()}")
    if config.policies:
        extras.append("policies " + ", ".join(f"{c}: {pol.answer}" + (f" from retry {pol.from_retry}"
                                                                      if pol.from_retry else "")
                                              for c, pol in config.policies.items()))
    print(f"fake {fake.flavour} autopilot ({p.name}, system {config.system_id}) on {connection}: "
          f"scenario {config.scenario!r} seed {config.seed}, {config.duration_s:g} s; {'; '.join(extras)}",
          flush=True)
    try:
        async with asyncio.TaskGroup() as tg:
            printer = tg.create_task(_print_journal(fake), name="serve-print")
            await fake.run()
            printer.cancel()
    finally:
        while not fake.journal.empty():
            _print_record(fake.journal.get_nowait())
        await transport.close()
        print(f"done: {len(fake.commands)} commands received, {len(fake.acks_sent)} acks sent; "
              f"link faults: {fake.fault_stats.summary()}", flush=True)
    return 0


async def _print_journal(fake: Any) -> None:
    while True:
        _print_record(await fake.journal.get())


def _print_record(rec: Any) -> None:
    print(f"{rec.time_boot_ms:>10d} ms  {rec.text}", flush=True)
