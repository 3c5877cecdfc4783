"""The service against a real autopilot in SITL: pull start → detection → release, the CPU it
uses, the rates it asked for and got (run by hand; prints tables; docs/service.md).

``--autopilot ardupilot`` (default) boots ArduCopter SITL's 3 kg quad to a GUIDED hover at 5 m
(the GCS: :mod:`companion.sim.ardupilot` on SERIAL0) and pulls with SIM_SHOVE_Z (a ramp of
0.4 s each way, ``--peak`` m/s² held for ``--duration`` s: the tests' person), the service on
SERIAL1 with the quad's identified profile; ``--autopilot px4`` takes PX4 SITL's SIH quad to
its AUTO.LOITER hover (:mod:`companion.sim.px4`) and pulls with SIH_MASS (``--extra-kg``), the
service on the onboard link with the base profile (1 kg, PX4). For each pull a fresh
``companion run`` (``tests/sitl/companion_run.py``) with the model; before the first pull its
CPU over ``--hover-s`` of ready hover. Times are on the autopilot's clock: the pull starts at
the PARAM_VALUE echo of its first parameter; the detection and the release (the gripper's
ACCEPTED) are the service's events' ``time_boot_ms``. Between pulls the GCS grabs the payload
again.

    .venv/bin/python bench/service_sitl.py [--autopilot px4] [--pulls 5] [--hover-s 20]
"""

from __future__ import annotations

import argparse
import contextlib
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "tests" / "sitl"))

from companion_run import QUAD, SDP, CompanionRun  # noqa: E402
from test_service_sitl import HEIGHT_M, SERVO_GRAB, servo8  # noqa: E402

from companion.sim import px4  # noqa: E402
from companion.sim.ardupilot import (  # noqa: E402
    COPTER_MODES,
    ArduCopterSitl,
    find_launcher,
    free_instance,
    person_pull,
)

_CLK = os.sysconf("SC_CLK_TCK")


def cpu_s(pid: int) -> float:
    """User + system CPU seconds of a process so far (/proc/PID/stat)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / _CLK


class Ardu:
    """ArduCopter SITL's 3 kg quad, its identified profile, a SIM_SHOVE_Z person."""

    def __init__(self, stack: contextlib.ExitStack, tmp: Path, args: argparse.Namespace) -> None:
        launcher, reason = find_launcher()
        if launcher is None:
            raise SystemExit(reason)
        self.s = stack.enter_context(ArduCopterSitl(launcher, tmp / "sitl", instance=free_instance()))
        self.s.hover(HEIGHT_M)
        self.args, self.airframe = args, QUAD
        self.what = f"{args.peak:g} m/s² ({3 * args.peak:g} N on 3 kg) for {args.duration:g} s"

    def ready(self) -> None:
        s = self.s
        if s.mode != COPTER_MODES["GUIDED"]:
            s.set_mode("GUIDED")
        s.goto_z(HEIGHT_M, timeout_s=60.0)
        if servo8(s) != SERVO_GRAB:
            s.command_long(211, 1, 1)
            s.sleep_sim(1.0)

    def pull(self) -> int:
        return int(self.s.shove(person_pull(self.args.peak, self.args.duration), self.args.duration)[0][0])


class Px4:
    """PX4 SITL's SIH quad (1 kg), the base profile, a SIH_MASS person."""

    def __init__(self, stack: contextlib.ExitStack, tmp: Path, args: argparse.Namespace) -> None:
        launcher, reason = px4.find_launcher()
        if launcher is None:
            raise SystemExit(reason)
        self.s = stack.enter_context(px4.Px4Sitl(launcher, tmp / "px4"))
        self.s.hover()
        self.s.sleep_sim(args.settle_s)
        self.args, self.airframe = args, ROOT / "airframes" / "qdrone-base.yaml"
        self.what = f"SIH_MASS + {args.extra_kg:g} kg (about {9.81 * args.extra_kg:.1f} N) held 1.2 s"

    def ready(self) -> None:
        self.s.command_long(211, 1, 1)

    def pull(self) -> int:
        return self.s.pull(self.args.extra_kg)[0][0]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--autopilot", choices=("ardupilot", "px4"), default="ardupilot")
    ap.add_argument("--pulls", type=int, default=5)
    ap.add_argument("--peak", type=float, default=4.0, help="SIM_SHOVE_Z at the hold, m/s² (default 4: 12 N)")
    ap.add_argument("--duration", type=float, default=1.5)
    ap.add_argument("--extra-kg", type=float, default=0.4, help="PX4: the pull as SIH_MASS added (kg)")
    ap.add_argument("--hover-s", type=float, default=20.0, help="hover over which the CPU is measured")
    ap.add_argument("--settle-s", type=float, default=20.0,
                    help="PX4: hover this long after the take-off before the first service starts")
    ap.add_argument("--model", type=Path, default=SDP)
    args = ap.parse_args(argv)
    rows = []
    with tempfile.TemporaryDirectory() as tmp, contextlib.ExitStack() as stack:
        ap_ = (Ardu if args.autopilot == "ardupilot" else Px4)(stack, Path(tmp), args)
        s = ap_.s
        for k in range(args.pulls):
            ap_.ready()
            with CompanionRun(s.companion_connection, Path(tmp) / f"run{k}", airframe=ap_.airframe,
                              models=(args.model,)) as run:
                run.wait_state("ready", timeout_s=60.0)
                if k == 0:
                    s.sleep_sim(2.0)
                    c0, t0, b0 = cpu_s(run.process.pid), time.monotonic(), s.time_boot_ms
                    s.sleep_sim(args.hover_s)
                    c1, t1, b1 = cpu_s(run.process.pid), time.monotonic(), s.time_boot_ms
                    streams = run.status().get("streams", {})
                    cpu = 100 * (c1 - c0) / (t1 - t0)
                    print(f"{args.autopilot}: service CPU in a ready hover: {cpu:.1f} % of one core over "
                          f"{t1 - t0:.0f} s wall ({(b1 - b0) / 1e3:.0f} s of autopilot time)")
                    print("\n| stream | asked Hz | delivered Hz (autopilot clock) | needed Hz |")
                    print("|---|---:|---:|---:|")
                    for name, st in sorted(streams.items()):
                        need = st.get("needed_hz") or "-"
                        print(f"| {name} | {st.get('asked_hz')} | {st.get('rate_hz')} | {need} |")
                start = ap_.pull()
                try:
                    rel = run.wait_event("released", 15.0)
                except AssertionError:
                    rows.append((k, None, None, None))
                    said = [(e["kind"], e["time_boot_ms"], e["detail"]) for e in run.events()
                            if e["kind"] in ("detection", "gate", "state")][-6:]
                    print(f"pull {k} (start {start}) not released: {said}")
                    continue
                det = next(e for e in run.events("detection") if e["detail"].get("acted"))
                onset = int(rel["detail"]["onset_ms"])
                rows.append((k, det["time_boot_ms"] - start, rel["time_boot_ms"] - start, onset - start))
    print(f"\n{args.autopilot}: {args.pulls} pulls of {ap_.what}, model {args.model.name}\n")
    print("| pull | start → detection ms | start → release ACCEPTED ms | onset − start ms |")
    print("|---|---:|---:|---:|")
    for k, d, r, o in rows:
        print(f"| {k} | {d if d is not None else 'missed'} | {r if r is not None else '-'} | "
              f"{o if o is not None else '-'} |")
    found = [r for r in rows if r[2] is not None]
    if found:
        det_ms = [r[1] for r in found]
        rel_ms = [r[2] for r in found]
        print(f"\nreleased {len(found)}/{len(rows)}; start → detection median "
              f"{statistics.median(det_ms):.0f} ms; start → release median "
              f"{statistics.median(rel_ms):.0f} ms, max {max(rel_ms)} ms")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
