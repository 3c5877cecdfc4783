"""The ``companion`` command and its subcommands."""

from __future__ import annotations

import argparse
import math
import os
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

# numpy's OpenBLAS starts a thread per core for the LSTM's matrix-vector products; on a 2-core
# companion computer they contend with the link and the autopilot's other work and make it
# slower, not faster (docs/performance.md, "Threads"). One thread unless the user says otherwise;
# set before numpy is imported. torch (training) has its own threads: --threads.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np

from companion.errors import CompanionError

if TYPE_CHECKING:
    from companion.pipeline import FeatureBatch
    from companion.sim.ardupilot import ArduCopterSitl
    from companion.tid import Variant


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


def _default_base() -> str:
    """The shipped base profile (:func:`companion.profile.default_base_path`)."""
    from companion.profile import default_base_path

    return default_base_path()


def _rate(text: str) -> float:
    """argparse type: a positive, finite rate in Hz."""
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a rate in Hz, got {text!r}") from None
    if not (math.isfinite(v) and 10.0 <= v <= 100_000.0):
        raise argparse.ArgumentTypeError(f"expected a rate from 10 to 100000 Hz, got {text}")
    return v


def _variants(items: list[str]) -> dict[str, Variant]:
    from companion.tid import FEATURES, VARIANTS

    out: dict[str, Variant] = {}
    for item in items:
        name, _, v = item.partition("=")
        if name not in FEATURES or v not in VARIANTS:
            raise SystemExit(f"error: --variant {item!r}: expected FEATURE=VARIANT with FEATURE one of "
                             f"{sorted(FEATURES)} and VARIANT one of {list(VARIANTS)}")
        out[name] = v
    return out


def _cmd_tid_show(args: argparse.Namespace) -> int:
    from companion.profile import load_profile
    from companion.tid import FEATURES, VARIANTS, TidTransform, loop_ratio
    from companion.tidplot import bode_plot

    if args.out and Path(args.out).suffix.lower() not in (".png", ".svg", ".pdf"):
        print(f"error: --out {args.out}: expected a .png, .svg or .pdf file", file=sys.stderr)
        return 2
    air, base = load_profile(args.airframe), load_profile(args.base)
    t = TidTransform(air, base, args.rate, _variants(args.variant))
    print(f"TID transform {air.name} -> {base.name} at {args.rate:g} Hz")
    print(f"{'feature':<9} {'loop':<9} {'variant':<7} {'DC gain':>9} {'HF gain':>9}  H(s)")
    for name, spec in FEATURES.items():
        h = t.ratios[name]
        print(f"{name:<9} {spec.loop:<9} {t.variants[name]:<7} {h.dc_gain:>9.4g} {h.hf_gain:>9.4g}  "
              f"{h.describe()}")
    print("\nEvery variant, per loop (E_base / E_airframe):")
    for loop in ("altitude", "tilt", "yaw"):
        for v in VARIANTS:
            h = loop_ratio(getattr(air.loops, loop), getattr(base.loops, loop), v)
            poles = ", ".join(f"{p:.3g}" for p in sorted(h.poles(), key=lambda z: z.real)[-3:])
            print(f"  {loop:<9} {v:<5} DC {h.dc_gain:.4g}  HF {h.hf_gain:.4g}  slowest poles {poles}")
    out = Path(args.out or f"tid-{air.name}-to-{base.name}.png")
    try:
        bode_plot(air, base, out)
    except OSError as exc:
        print(f"error: cannot write {out}: {exc.strerror or exc}", file=sys.stderr)
        return 2
    print(f"\nBode plot written to {out}")
    return 0


def _cmd_tid_apply(args: argparse.Namespace) -> int:
    from companion.pipeline import FeaturePipeline, concat
    from companion.profile import load_profile
    from companion.tlog import read_tlog

    air, base = load_profile(args.airframe), load_profile(args.base)
    pipe = FeaturePipeline(air, base, args.rate, _variants(args.variant))
    reader = read_tlog(args.log)
    batches = pipe.run(r.received for r in reader)
    fb = concat(batches)
    out = Path(args.out or Path(args.log).with_suffix(".tid.csv"))
    write_feature_csv(out, fb)
    st = pipe.aligner.stats
    print(f"{args.log}: {reader.stats.records} records, {len(fb)} TID samples at {args.rate:g} Hz "
          f"-> {out}")
    print(f"  aligner: duplicates {st.duplicate}, reordered {st.reordered}, late {st.late}, "
          f"gaps {st.gaps}, reboots {st.reboots}; other senders ignored {pipe.binding.ignored}")
    for e in pipe.aligner.events:
        if e.kind == "clock":
            print(f"  {e.detail}")
    if len(fb) == 0:
        missing = [name for stream, name in (("attitude", "ATTITUDE"),
                                             ("position", "LOCAL_POSITION_NED"),
                                             ("imu", "HIGHRES_IMU"))
                   if st.accepted[stream] == 0]
        why = (f"the log has no {', '.join(missing)} from the autopilot" if missing
               else "the streams never overlapped on the autopilot's clock")
        print(f"error: {args.log}: no TID sample: {why}; expected ATTITUDE, "
              f"LOCAL_POSITION_NED and HIGHRES_IMU", file=sys.stderr)
        return 1
    has_target = st.accepted["target"] > 0
    if pipe.hover.declared_at_us is None:
        print("  hover was never declared (speed, tilt limits of the profile): yaw and yaw_out "
              "are empty" + ("" if has_target else ", and so is e_z (no POSITION_TARGET_LOCAL_NED "
                                                    "either: no altitude reference)"))
    return 0


def write_feature_csv(path: Path, fb: FeatureBatch) -> None:
    """One row per TID sample: time_boot_ms, the physical features, then the TID ones."""
    from companion.features import PHYSICAL

    cols = ["time_boot_ms", *PHYSICAL, *(f"tid_{n}" for n in PHYSICAL)]
    data = np.column_stack([fb.time_us / 1000.0, *(fb.physical[n] for n in PHYSICAL),
                            *(fb.tid[n] for n in PHYSICAL)]) if len(fb) else np.zeros((0, len(cols)))
    try:
        np.savetxt(path, data, delimiter=",", header=",".join(cols), comments="", fmt="%.9g")
    except OSError as exc:
        raise SystemExit(f"error: cannot write {path}: {exc.strerror or exc}") from None


def _cmd_demo(args: argparse.Namespace) -> int:
    """The service against the built-in fake autopilot: a pull is released, wind and pushes are not."""
    import asyncio

    if args.sitl:
        return _demo_sitl(args)
    return asyncio.run(_demo(args))


SITL_AIRFRAME = "arducopter-sitl-quad"
"""The profile ``companion demo --sitl`` flies: SITL's 3 kg quad, made by ``companion identify``."""


def _demo_sitl(args: argparse.Namespace) -> int:
    """The same demo on a real ArduCopter (SITL: ArduPilot's own controllers, EKF and physics):
    the service on the autopilot's companion port, this process as the ground station on
    another, 5 m/s of turbulent wind (not released), then a person's pull (released)."""
    import tempfile

    from companion.sim.ardupilot import ArduCopterSitl, SitlError, find_launcher, free_instance

    if args.autopilot != "ardupilot":
        print(f"error: companion demo --sitl flies ArduCopter SITL only; --autopilot {args.autopilot} "
              "is not built yet", file=sys.stderr)
        return 2
    launcher, reason = (Path(args.sitl_launcher), "") if args.sitl_launcher else find_launcher()
    if launcher is None or not launcher.is_file():
        print(f"error: {reason or f'{launcher}: no such file'}", file=sys.stderr)
        return 2
    with tempfile.TemporaryDirectory(prefix="handover-demo-sitl-") as tmp:
        print(f"handover-companion demo on a real ArduCopter (SITL: {launcher}): booting, arming and "
              "taking off to 5 m in GUIDED (about a minute)...", flush=True)
        try:
            with ArduCopterSitl(launcher, Path(tmp) / "sitl", frame="+", instance=free_instance()) as sitl:
                took = sitl.hover(5.0)
                print(f"hovering after {took:.0f} s. The service connects to {sitl.companion_connection}; "
                      f"this demo is the ground station on port {sitl.gcs_port}.", flush=True)
                import asyncio

                return asyncio.run(_demo_sitl_flight(sitl, Path(tmp)))
        except SitlError as exc:
            print(f"error: SITL: {exc}", file=sys.stderr)
            return 1


async def _demo_sitl_flight(sitl: ArduCopterSitl, folder: Path) -> int:
    import asyncio
    import contextlib

    from companion.model import load_model
    from companion.profile import load_profile
    from companion.service import Service, ServiceConfig
    from companion.sim.ardupilot import person_pull

    base = load_profile(_default_base())
    air = load_profile(Path(_default_base()).with_name(SITL_AIRFRAME + ".yaml"))
    model = load_model(Path(_default_base()).parent.parent / "models" / "sdp")
    show = frozenset({"state", "detection", "gate", "command", "ack", "released", "error", "autopilot"})
    cfg = ServiceConfig(connection=sitl.companion_connection, airframe=air, base=base, models=(model,),
                        events_dir=folder / "events", echo="text", echo_kinds=show)
    service = Service(cfg)
    task = asyncio.create_task(service.run(), name="service")
    try:
        async with asyncio.timeout(60):
            while service.state != "ready":
                await asyncio.sleep(0.1)
        print("\n=== wind at 5 m/s, turbulent, for 15 s ===", flush=True)
        await asyncio.to_thread(sitl.wind, 5.0, 45.0, 1.0)
        await asyncio.to_thread(sitl.sleep_sim, 15.0)
        await asyncio.to_thread(sitl.wind, 0.0)
        wind_released = "released" in service.history
        print("--> FALSE RELEASE" if wind_released else "--> no release (right)", flush=True)
        await asyncio.to_thread(sitl.sleep_sim, 3.0)
        print("\n=== a person pulls the payload down: 12 N for 1.5 s ===", flush=True)
        truth = await asyncio.to_thread(sitl.shove, person_pull(4.0, 1.5), 1.5)
        start_ms = truth[0][0]
        with contextlib.suppress(TimeoutError):
            async with asyncio.timeout(10):
                while not service.handovers:
                    await asyncio.sleep(0.1)
        said = [t for t in sitl.statustexts if "Gripper" in t]
        released = [f for f in service.findings if "released" in service.history]
        if released:
            f = released[0]
            m = sitl.latest("SERVO_OUTPUT_RAW")
            print(f"--> detected {(f.time_boot_ms - start_ms) / 1000:.2f} s after the pull began, held, "
                  "released" + (f"; ArduPilot says {said[-1]!r}" if said else "")
                  + (f", servo 8 at {m.servo8_raw} µs" if m is not None else ""))
        else:
            print(f"--> NOT released (states: {' → '.join(service.history)})")
        return 0 if released and not wind_released else 1
    except TimeoutError:
        print(f"--> the service did not become ready (states: {' → '.join(service.history)})")
        return 1
    finally:
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await task


async def _demo(args: argparse.Namespace) -> int:
    import asyncio
    import contextlib
    import tempfile

    from companion.link import Link
    from companion.model import load_model
    from companion.profile import load_profile
    from companion.service import Service, ServiceConfig
    from companion.sim.serve import FakeAutopilot, ServeConfig
    from companion.transport import open_transport

    base = load_profile(_default_base())
    name = args.airframe
    path = Path(name) if name.endswith((".yaml", ".yml")) or "/" in name else \
        Path(_default_base()).with_name(name + ".yaml")
    air = load_profile(path)
    model_dir = Path(_default_base()).parent.parent / "models" / "sdp"
    model = load_model(model_dir)
    events_root = Path(tempfile.mkdtemp(prefix="handover-demo-"))
    print(f"handover-companion demo: the service (model {model_dir.name}) against the built-in fake "
          f"{air.autopilot} autopilot flying a {air.name}, over UDP on 127.0.0.1.\n"
          f"Release: {air.release.method}; hold: {air.hold.method}. Events are logged in {events_root}.")
    show = {"state", "detection", "gate", "command", "ack", "released", "error", "autopilot"}
    outcome = {}
    for scenario, seed, what in ((args.scenario, args.seed, "a person pulls the payload down"),
                                 ("wind+push", args.seed, "wind at 5 m/s with gusts, and pushes")):
        print(f"\n=== {what} ({scenario}) ===", flush=True)
        listen = await open_transport("udpin:127.0.0.1:0")
        port = listen.local_address[1]  # type: ignore[attr-defined]
        out = await open_transport(f"udpout:127.0.0.1:{port}")
        fake = FakeAutopilot(ServeConfig(profile=air, scenario=scenario, seed=seed, duration_s=14.0,
                                         wind_m_s=5.0 if "wind" in scenario else None,
                                         takeoff_s=args.takeoff, ground_s=1.0), out)
        cfg = ServiceConfig(connection=f"udpin:127.0.0.1:{port}", airframe=air, base=base, models=(model,),
                            events_dir=events_root / scenario.replace("+", "-"), echo="text",
                            echo_kinds=frozenset(show))
        service = Service(cfg, link=Link(cfg.link_config(), listen))
        svc = asyncio.create_task(service.run(), name="service")
        fly = asyncio.create_task(fake.run(), name="fake autopilot")
        while not fly.done():
            await asyncio.sleep(0.1)
            while not fake.journal.empty():
                rec = fake.journal.get_nowait()
                if rec.kind in ("ack", "scenario", "event") and "SET_MESSAGE_INTERVAL" not in rec.text:
                    print(f"           autopilot  t={rec.time_boot_ms / 1000:.3f}s {rec.text}", flush=True)
            if service.handovers:
                await asyncio.sleep(0.3)
                break
        for task in (fly, svc):
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await task
        await out.close()
        await listen.close()
        outcome[scenario] = service
        script = fake.script
        if scenario == args.scenario:
            pull = script.interactions[0] if script is not None and script.interactions else None
            f = service.findings[0] if service.findings else None
            if pull is not None and f is not None and "released" in service.history:
                print(f"--> detected {(f.time_boot_ms - pull.boot_ms) / 1000:.2f} s after the pull began, "
                      f"held, released ({air.release.method} acknowledged)")
            else:
                print(f"--> NOT released (states: {' → '.join(service.history)})")
        else:
            print("--> no release (right)" if "released" not in service.history else "--> FALSE RELEASE")
    ok = "released" in outcome[args.scenario].history and "released" not in outcome["wind+push"].history
    return 0 if ok else 1


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="companion", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("check", help="validate airframe profiles and print the verdict")
    p.add_argument("profiles", nargs="+", metavar="PROFILE")
    p.set_defaults(func=_cmd_check)

    tid = sub.add_parser("tid", help="the TID transform: show it, apply it to a log")
    tsub = tid.add_subparsers(dest="tid_command", required=True)
    for name, helptext in (("show", "print each transfer function and write a Bode plot"),
                           ("apply", "write physical and TID features of a .tlog to CSV")):
        p = tsub.add_parser(name, help=helptext)
        if name == "apply":
            p.add_argument("log", metavar="LOG.tlog")
        p.add_argument("--airframe", required=True, help="airframe profile (YAML)")
        p.add_argument("--base", default=_default_base(), help="base profile (default: %(default)s)")
        p.add_argument("--rate", type=_rate, default=1000.0, help="TID rate in Hz (default 1000)")
        p.add_argument("--variant", action="append", default=[], metavar="FEATURE=VARIANT",
                       help="override a feature's transform variant (eq14, eq15, eq17, full, none)")
        p.add_argument("--out", help="output file (PNG for show, CSV for apply)")
        p.set_defaults(func=_cmd_tid_show if name == "show" else _cmd_tid_apply)

    from companion.sim.cli import register as register_sim
    register_sim(sub)

    from companion.train.cli import register as register_train
    register_train(sub)

    from companion.runcli import register as register_run
    register_run(sub)

    from companion.health import register as register_health
    register_health(sub)

    from companion.replay import register as register_replay
    register_replay(sub)

    from companion.identifycli import register as register_identify
    register_identify(sub)

    p = sub.add_parser("demo", help="run the service against the built-in simulated autopilot")
    p.add_argument("--airframe", default="f550-hexa",
                   help="a shipped airframe's name or a profile path (default %(default)s)")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--scenario", default="sdp", help="the interaction to fly (default sdp)")
    p.add_argument("--takeoff", type=float, default=3.0, help="seconds of climb before the hover (default 3)")
    p.add_argument("--sitl", action="store_true",
                   help="fly a real ArduCopter SITL instead ($ARDUPILOT_SITL, or ../shared/sitl beside this "
                        "checkout): the same demo on ArduPilot's own controllers and physics")
    p.add_argument("--sitl-launcher", metavar="PATH", help="the SITL launcher to run (with --sitl)")
    p.add_argument("--autopilot", choices=("ardupilot", "px4"), default="ardupilot",
                   help="with --sitl: which autopilot (px4 is not built yet)")
    p.set_defaults(func=_cmd_demo)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    words = list(sys.argv[1:] if argv is None else argv)
    args = build_parser().parse_args(words)
    args.argv = words  # what was asked, for the records (a model card's training command)
    try:
        return int(args.func(args))
    except CompanionError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
