"""The service against a real ArduCopter SITL: pull start → detection → release, the CPU it
uses, the rates it asked for and got (run by hand; prints tables; docs/service.md).

Boots ArduCopter SITL's 3 kg quad to a GUIDED hover at 5 m (the GCS: ``tests/sitl/ardupilot.py``
on SERIAL0), and for each pull starts ``companion run`` on SERIAL1 with the quad's identified
profile and the model (``tests/sitl/companion_run.py``), waits until it is ready, measures its
CPU over ``--hover-s`` of hover (the first run only), and pulls (SIM_SHOVE_Z: a ramp of 0.4 s
each way, ``--peak`` m/s² held for ``--duration`` s; the same person as the tests'). Times are
on the autopilot's clock: the pull starts at the PARAM_VALUE echo of SIM_SHOVE_TIME; the
detection and the release are the service's events' ``time_boot_ms``; the onset is the one
the detection names. Between pulls the GCS grabs the payload again and the service is started
afresh.

    .venv/bin/python bench/service_sitl.py [--pulls 5] [--peak 4] [--duration 1.5] [--hover-s 20]
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "tests" / "sitl"))

from companion_run import SDP, CompanionRun  # noqa: E402
from conftest import MAX_INSTANCES, find_launcher  # noqa: E402
from test_service_sitl import HEIGHT_M, SERVO_GRAB, servo8  # noqa: E402

from companion.sim.ardupilot import (  # noqa: E402
    COPTER_MODES,
    ArduCopterSitl,
    person_pull,
)

_CLK = os.sysconf("SC_CLK_TCK")


def cpu_s(pid: int) -> float:
    """User + system CPU seconds of a process so far (/proc/PID/stat)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / _CLK


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--pulls", type=int, default=5)
    ap.add_argument("--peak", type=float, default=4.0, help="SIM_SHOVE_Z at the hold, m/s² (default 4: 12 N)")
    ap.add_argument("--duration", type=float, default=1.5)
    ap.add_argument("--hover-s", type=float, default=20.0, help="hover over which the CPU is measured")
    ap.add_argument("--model", type=Path, default=SDP)
    args = ap.parse_args(argv)
    launcher, reason = find_launcher()
    if launcher is None:
        print(reason)
        return 2
    instance = next(n for n in range(MAX_INSTANCES) if ArduCopterSitl.ports_free(n))
    rows = []
    with tempfile.TemporaryDirectory() as tmp, \
            ArduCopterSitl(launcher, Path(tmp) / "sitl", instance=instance) as s:
        s.hover(HEIGHT_M)
        for k in range(args.pulls):
            if s.mode != COPTER_MODES["GUIDED"]:
                s.set_mode("GUIDED")
            s.goto_z(HEIGHT_M, timeout_s=60.0)
            if servo8(s) != SERVO_GRAB:
                s.command_long(211, 1, 1)
                s.sleep_sim(1.0)
            with CompanionRun(s.companion_connection, Path(tmp) / f"run{k}", models=(args.model,)) as run:
                run.wait_state("ready", timeout_s=60.0)
                if k == 0:
                    s.sleep_sim(2.0)
                    c0, t0, b0 = cpu_s(run.process.pid), time.monotonic(), s.time_boot_ms
                    s.sleep_sim(args.hover_s)
                    c1, t1, b1 = cpu_s(run.process.pid), time.monotonic(), s.time_boot_ms
                    streams = run.status().get("streams", {})
                    print(f"service CPU in a ready hover: {100 * (c1 - c0) / (t1 - t0):.1f} % of one core "
                          f"over {t1 - t0:.0f} s wall ({(b1 - b0) / 1e3:.0f} s of autopilot time)")
                    print("\n| stream | asked Hz | delivered Hz (autopilot clock) | needed Hz |")
                    print("|---|---:|---:|---:|")
                    for name, st in sorted(streams.items()):
                        need = st.get("needed_hz") or "-"
                        print(f"| {name} | {st.get('asked_hz')} | {st.get('rate_hz')} | {need} |")
                truth = s.shove(person_pull(args.peak, args.duration), args.duration)
                start = truth[0][0]
                try:
                    rel = run.wait_event("released", 10.0)
                except AssertionError:
                    rows.append((k, None, None, None))
                    continue
                det = next(e for e in run.events("detection") if e["detail"].get("acted"))
                onset = int(rel["detail"]["onset_ms"])
                rows.append((k, det["time_boot_ms"] - start, rel["time_boot_ms"] - start, onset - start))
    print(f"\n{args.pulls} pulls of {args.peak:g} m/s² ({3 * args.peak:g} N on 3 kg) for "
          f"{args.duration:g} s, model {args.model.name}\n")
    print("| pull | start → detection ms | start → release ms | onset − start ms |\n|---|---:|---:|---:|")
    for k, d, r, o in rows:
        print(f"| {k} | {d if d is not None else 'missed'} | {r if r is not None else '-'} | "
              f"{o if o is not None else '-'} |")
    found = [r for r in rows if r[2] is not None]
    if found:
        rel_ms = [r[2] for r in found]
        print(f"\nreleased {len(found)}/{len(rows)}; start → release median "
              f"{statistics.median(rel_ms):.0f} ms, max {max(rel_ms)} ms")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
