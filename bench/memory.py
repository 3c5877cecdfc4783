"""Resident memory and start-up time of ``companion run``, against the fake autopilot over UDP.

    .venv/bin/python bench/memory.py [--runs 5] [--live-s 10] [--streams 250/50/250]
        [--airframe airframes/f550-hexa.yaml]

Per run and per model set (``models/sdp``; ``models/sdp`` + ``cddp`` + ``syt``), each with the
networks as the product runs them (``--network auto``: onnxruntime for chunks of 3+ steps) and
in numpy alone (``--network numpy``, rows marked so): the fake
(``companion sim serve``, ``hover``, the airframe copy of bench/latency.py) starts first and
plays its telemetry; then ``companion run`` starts with ``$NOTIFY_SOCKET`` set to a datagram
socket of this script, as systemd's ``Type=notify`` does, and the unit's environment
(``OPENBLAS_NUM_THREADS=1``, ``PYTHONUNBUFFERED=1``, ``PYTHONDONTWRITEBYTECODE=1``).

* **ready**: from just before the process is started to the arrival of its ``READY=1`` (what
  systemd waits for; the service sends it once its configuration and models are loaded, the
  link is open and its tasks are started; the autopilot's heartbeat is not waited for);
* **RSS**: ``VmRSS`` and ``VmHWM`` (the peak) of ``/proc/<pid>/status``, ``--live-s`` after
  READY=1, the telemetry streaming at the airframe's rates all the while.

Then the import-time breakdown (``python -X importtime -c "import companion.service"``, median
of ``--runs`` runs per module, top 10 by cumulative and by own time) and the floors: the RSS of
a bare interpreter, of ``import numpy, scipy, pymavlink``, and of everything ``companion run``
imports before it loads a model (no model, no data).
"""

from __future__ import annotations

import argparse
import itertools
import re
import statistics
import subprocess
import sys
import tempfile
import time
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path

import latency
from latency import (
    ROOT,
    NotifySocket,
    airframe_copy,
    events,
    free_udp_port,
    start_fake,
    start_service,
    state_reached,
    stop,
    wait_for,
)

MODEL_SETS = {"sdp": ("sdp",), "sdp+cddp+syt": ("sdp", "cddp", "syt")}
NETWORKS = {"": "auto", " (numpy)": "numpy"}  # label suffix → companion run --network
STATUS_FIELDS = ("VmRSS", "VmHWM")
FLOOR_SCRIPT = ("import re, sys; s = open('/proc/self/status').read(); "
                "print(*(re.search(k + r':\\s+(\\d+) kB', s).group(1) for k in ('VmRSS', 'VmHWM')))")
FLOORS = {
    "python (bare)": "",
    "import numpy, scipy, pymavlink": "import numpy, scipy, pymavlink",
    "import numpy, scipy.signal": "import numpy, scipy.signal",
    "import pymavlink.dialects.v20.common": "import pymavlink.dialects.v20.common",
    "companion run's imports, no model": "import companion.cli, companion.runcli, companion.service, "
                                         "companion.mqtt, companion.model, safetensors.numpy",
}


@dataclass(frozen=True, slots=True)
class Start:
    ready_s: float
    rss_mb: float
    hwm_mb: float
    state: str  # the service's state when RSS was read


def proc_status_mb(pid: int) -> dict[str, float]:
    text = Path(f"/proc/{pid}/status").read_text()
    out = {}
    for key in STATUS_FIELDS:
        m = re.search(rf"^{key}:\s+(\d+) kB", text, re.M)
        assert m is not None, key
        out[key] = int(m.group(1)) / 1024
    return out


def measure_start(airframe: Path, models: tuple[str, ...], live_s: float, tmp: Path, run: int,
                  label: str) -> Start:
    folder = tmp / f"mem-{label}-{run}"
    folder.mkdir()
    port = free_udp_port()
    notify = NotifySocket(tmp)
    fake = start_fake(port, airframe, "hover", run, live_s + 40, folder)
    service: subprocess.Popen[bytes] | None = None
    try:
        fake_out = folder / f"fake-{run}.out"
        wait_for("the fake's telemetry", lambda: "scenario 'hover'" in fake_out.read_text(), 30, fake)
        t0 = time.monotonic()
        service = start_service(port, airframe, [str(ROOT / "models" / m) for m in models], folder, notify)
        ready = notify.wait_ready(60, service) - t0
        wait_for("the service's state ready", state_reached(folder, "ready"), live_s + 20, service, fake)
        rest = t0 + ready + live_s - time.monotonic()
        if rest > 0:
            time.sleep(rest)
        mem = proc_status_mb(service.pid)
        states = [e["detail"]["to"] for e in events(folder) if e["kind"] == "state"]
    finally:
        if service is not None:
            stop(service)
        stop(fake)
        notify.close()
    return Start(ready, mem["VmRSS"], mem["VmHWM"], states[-1] if states else "none")


def import_times(runs: int) -> tuple[list[tuple[str, int, float, float]], float]:
    """(module, depth, own ms, cumulative ms) medians, and the median total."""
    own: dict[tuple[str, int], list[float]] = defaultdict(list)
    cum: dict[tuple[str, int], list[float]] = defaultdict(list)
    totals = []
    for _ in range(runs):
        p = subprocess.run([sys.executable, "-X", "importtime", "-c", "import companion.service"], cwd=ROOT,
                           capture_output=True, text=True, check=True)
        for line in p.stderr.splitlines():
            m = re.match(r"import time:\s+(\d+) \|\s+(\d+) \|( *)(\S+)", line)
            if m is None:
                continue
            key = (m.group(4), len(m.group(3)) // 2)
            own[key].append(int(m.group(1)) / 1000)
            cum[key].append(int(m.group(2)) / 1000)
            if m.group(4) == "companion.service":
                totals.append(int(m.group(2)) / 1000)
    rows = [(name, depth, statistics.median(own[(name, depth)]), statistics.median(cum[(name, depth)]))
            for name, depth in own]
    return rows, statistics.median(totals)


def floors(runs: int) -> list[tuple[str, float, float]]:
    out = []
    for label, code in FLOORS.items():
        rss, hwm = [], []
        for _ in range(runs):
            p = subprocess.run([sys.executable, "-c", f"{code}\n{FLOOR_SCRIPT}"], cwd=ROOT,
                               capture_output=True, text=True, check=True)
            a, b = p.stdout.split()
            rss.append(int(a) / 1024)
            hwm.append(int(b) / 1024)
        out.append((label, statistics.median(rss), statistics.median(hwm)))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--airframe", default=str(ROOT / "airframes" / "f550-hexa.yaml"))
    ap.add_argument("--streams", default="250/50/250", help="ATTITUDE/LOCAL_POSITION_NED/HIGHRES_IMU Hz")
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--live-s", type=float, default=10.0, help="seconds after READY=1 before RSS is read")
    args = ap.parse_args()
    print(f"load before: {Path('/proc/loadavg').read_text().split()[:3]}", flush=True)
    results: dict[str, list[Start]] = {label + n: [] for label in MODEL_SETS for n in NETWORKS}
    with tempfile.TemporaryDirectory(prefix="bench-memory-") as d:
        tmp = Path(d)
        airframe = airframe_copy(Path(args.airframe), [float(x) for x in args.streams.split("/")], tmp)
        for run in range(1, args.runs + 1):
            for (label, models), (suffix, network) in itertools.product(MODEL_SETS.items(),
                                                                          NETWORKS.items()):
                latency.SERVICE_ARGS[:] = ["--network", network]
                s = measure_start(airframe, models, args.live_s, tmp, run, label + network)
                label += suffix
                results[label].append(s)
                print(f"  run {run} {label}: ready {s.ready_s:.2f} s, RSS {s.rss_mb:.1f} MB, "
                      f"HWM {s.hwm_mb:.1f} MB ({s.state})", flush=True)
    imports, total = import_times(args.runs)
    base = floors(args.runs)
    print(f"load after: {Path('/proc/loadavg').read_text().split()[:3]}")

    print(f"\n`companion run` ({Path(args.airframe).name}, streams {args.streams} Hz), "
          f"{args.runs} runs, medians (min-max)")
    print(f"{'models':22s} {'READY=1 s':>18s} {'VmRSS MB':>20s} {'VmHWM MB':>20s}  state at read")
    for label, starts in results.items():
        def cell(xs: list[float], fmt: str) -> str:
            return f"{statistics.median(xs):{fmt}} ({min(xs):{fmt}}-{max(xs):{fmt}})"

        print(f"{label:22s} {cell([s.ready_s for s in starts], '.2f'):>18s} "
              f"{cell([s.rss_mb for s in starts], '.1f'):>20s} {cell([s.hwm_mb for s in starts], '.1f'):>20s}"
              f"  {', '.join(sorted({s.state for s in starts}))}")

    print(f"\nRSS floors, medians of {args.runs}")
    print(f"{'process':36s} {'VmRSS MB':>9s} {'VmHWM MB':>9s}")
    for label, rss, hwm in base:
        print(f"{label:36s} {rss:9.1f} {hwm:9.1f}")

    print(f"\n`import companion.service`: {total:.0f} ms (median of {args.runs}); top 10 by cumulative ms")
    print(f"{'module':58s} {'own ms':>7s} {'cum ms':>7s}")
    for name, depth, o, c in sorted(imports, key=lambda r: -r[3])[:10]:
        print(f"{'  ' * depth + name:58s} {o:7.1f} {c:7.1f}")
    print("top 10 by own ms")
    for name, _, o, c in sorted(imports, key=lambda r: -r[2])[:10]:
        print(f"{name:58s} {o:7.1f} {c:7.1f}")


if __name__ == "__main__":
    main()
