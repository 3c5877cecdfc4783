"""What a user types: `companion run` against `companion sim serve`, each its own process, over a
real UDP port; `companion record` of a live link, replayed; the errors a mistyped option gives."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

from companion.health import check_status

ROOT = Path(__file__).resolve().parent.parent
AIR = str(ROOT / "airframes" / "qdrone-base.yaml")
MODEL = str(ROOT / "models" / "sdp")


def companion(*args: str, **kw: object) -> subprocess.Popen[str]:
    return subprocess.Popen([sys.executable, "-m", "companion.cli", *args], cwd=ROOT, text=True,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, **kw)  # type: ignore[call-overload]


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def events(folder: Path) -> list[dict[str, object]]:
    return [json.loads(line) for line in (folder / "events.jsonl").read_text().splitlines()]


def test_run_against_sim_serve_releases_on_a_pull_and_stops_cleanly_on_sigterm(tmp_path: Path) -> None:
    port = free_udp_port()
    status = tmp_path / "status.json"
    run = companion("run", "--connection", f"udpin:127.0.0.1:{port}", "--airframe", AIR, "--model", MODEL,
                    "--events-dir", str(tmp_path / "events"), "--status-file", str(status))
    time.sleep(1.0)
    serve = companion("sim", "serve", "--airframe", AIR, "--connection", f"udpout:127.0.0.1:{port}",
                      "--scenario", "sdp", "--seed", "1", "--duration", "11", "--takeoff", "0")
    try:
        serve_out, serve_err = serve.communicate(timeout=60)
        healthy, why = check_status(status, max_age_s=5.0)
    finally:
        run.send_signal(signal.SIGTERM)
        run_out, run_err = run.communicate(timeout=20)
    assert serve.returncode == 0, serve_err
    assert run.returncode == 0, run_err
    assert "DO_GRIPPER" in serve_out and "ACCEPTED" in serve_out
    log = events(tmp_path / "events")
    kinds = [e["kind"] for e in log]
    assert kinds[0] == "started" and kinds[-1] == "stopped"
    assert "released" in kinds
    assert "released" in run_out  # the terminal says so too
    assert "Traceback" not in run_err
    assert healthy or "stale" in why  # written every second while it ran
    assert json.loads(status.read_text())["state"] in ("released", "waiting_for_autopilot")


def test_record_a_live_link_then_replay_it(tmp_path: Path) -> None:
    port = free_udp_port()
    out = tmp_path / "flight.tlog"
    rec = companion("record", "--connection", f"udpin:127.0.0.1:{port}", "--out", str(out),
                    "--airframe", AIR, "--duration", "12")
    time.sleep(1.0)
    serve = companion("sim", "serve", "--airframe", AIR, "--connection", f"udpout:127.0.0.1:{port}",
                      "--scenario", "sdp", "--seed", "1", "--duration", "10", "--takeoff", "0")
    serve.communicate(timeout=60)
    rec_out, rec_err = rec.communicate(timeout=30)
    assert rec.returncode == 0, rec_err
    assert json.loads(rec_out.splitlines()[-1])["frames"] > 5000
    replay = subprocess.run([sys.executable, "-m", "companion.cli", "replay", str(out), "--airframe", AIR,
                             "--model", MODEL], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert replay.returncode == 0, replay.stderr
    lines = [json.loads(x) for x in replay.stdout.splitlines()]
    assert [x["isp"] for x in lines if x["event"] == "detection"] == ["sdp"]


def test_record_stops_cleanly_on_sigterm_and_on_ctrl_c_keeping_every_frame(tmp_path: Path) -> None:
    """SIGTERM (kill, systemd) and Ctrl-C both end a recording with its summary and the frames
    written; started as a shell starts a background job (SIGINT ignored), SIGTERM still does."""
    for name, sig, ignore_int in (("term", signal.SIGTERM, True), ("int", signal.SIGINT, False)):
        port = free_udp_port()
        out = tmp_path / f"{name}.tlog"

        def start(ignore: bool = ignore_int) -> None:
            signal.signal(signal.SIGINT, signal.SIG_IGN if ignore else signal.SIG_DFL)

        rec = companion("record", "--connection", f"udpin:127.0.0.1:{port}", "--out", str(out),
                        "--airframe", AIR, preexec_fn=start)
        serve = companion("sim", "serve", "--airframe", AIR, "--connection", f"udpout:127.0.0.1:{port}",
                          "--scenario", "hover", "--seed", "1", "--duration", "4", "--takeoff", "0")
        serve.communicate(timeout=60)
        rec.send_signal(sig)
        rec_out, rec_err = rec.communicate(timeout=20)
        assert rec.returncode == 0, (name, rec_err)
        assert "Traceback" not in rec_err
        frames = json.loads(rec_out.splitlines()[-1])["frames"]
        assert frames > 1000, name
        # every frame the summary counts is in the file: 8 bytes of time, then the frame
        data = out.read_bytes()
        pos, n = 0, 0
        while pos < len(data):
            length = data[pos + 9] + (12 if data[pos + 8] == 0xFD else 8)
            length += 13 if data[pos + 8] == 0xFD and data[pos + 10] & 1 else 0
            pos, n = pos + 8 + length, n + 1
        assert pos == len(data) and n == frames, name


def test_mistakes_give_one_clear_line_and_a_nonzero_exit(tmp_path: Path) -> None:
    cases = [
        (["run", "--connection", "udpin:127.0.0.1:1", "--airframe", AIR], "--model"),
        (["run", "--connection", "udpin:127.0.0.1:1", "--airframe", AIR, "--model", str(tmp_path)],
         "model.json"),
        (["run", "--connection", "bogus", "--airframe", AIR, "--model", MODEL,
          "--events-dir", str(tmp_path / "e")], "connection 'bogus'"),
        (["run", "--connection", "udpin:127.0.0.1:1", "--airframe", AIR, "--model", MODEL,
          "--require-enable", "--events-dir", str(tmp_path / "e")], "--require-enable"),
        (["run", "--connection", "udpin:127.0.0.1:1", "--airframe", str(tmp_path / "none.yaml"),
          "--model", MODEL], "none.yaml"),
        (["run", "--connection", "udpin:127.0.0.1:1", "--airframe", AIR, "--model", MODEL,
          "--events-dir", "/proc/handover/events"], "/proc/handover/events"),
        (["run", "--connection", "udpin:127.0.0.1:1", "--airframe", AIR, "--model", MODEL,
          "--signing-key-file", str(tmp_path / "no.key"), "--events-dir", str(tmp_path / "e")], "no.key"),
        (["demo", "--sitl", "--sitl-launcher", str(tmp_path / "arducopter-sitl")],
         "arducopter-sitl: no such file"),
        (["demo", "--sitl", "--autopilot", "px4"], "ArduCopter SITL only"),
    ]
    env = {k: v for k, v in os.environ.items() if not k.startswith("HANDOVER_")}
    for argv, expected in cases:
        p = subprocess.run([sys.executable, "-m", "companion.cli", *argv], cwd=ROOT, capture_output=True,
                           text=True, timeout=60, env=env)
        assert p.returncode != 0, argv
        assert expected in p.stderr, (argv, p.stderr)
        assert "Traceback" not in p.stderr, p.stderr
    # a bad value from the environment (the systemd env file) is named as such
    run = ["run", "--connection", "udpin:127.0.0.1:1", "--airframe", AIR, "--model", MODEL,
           "--events-dir", str(tmp_path / "e")]
    for var, value in (("HANDOVER_NETWORK", "gpu"), ("HANDOVER_LOG_FORMAT", "xml")):
        p = subprocess.run([sys.executable, "-m", "companion.cli", *run], cwd=ROOT, capture_output=True,
                           text=True, timeout=60, env={**env, var: value})
        assert p.returncode == 2 and f"{var}='{value}'" in p.stderr, p.stderr
        assert "Traceback" not in p.stderr, p.stderr
