"""`companion replay` as a user runs it: simulated flights in, one JSON line per event out."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

from companion.cli import main
from companion.interaction import DetectionPath, Finding
from companion.messages import HighresImu, Message
from companion.model import load_model
from companion.profile import load_profile
from companion.sim import simulate
from companion.sim.tlogfile import write_tlog
from companion.tlog import TlogWriter, read_tlog

ROOT = Path(__file__).resolve().parent.parent
F550 = str(ROOT / "airframes" / "f550-hexa.yaml")
BASE = str(ROOT / "airframes" / "qdrone-base.yaml")
SDP = str(ROOT / "models" / "sdp")
SYT = str(ROOT / "models" / "syt")


def run_cli(*args: str) -> subprocess.CompletedProcess[str]:
    """``companion ...`` in a fresh process, as from a shell."""
    return subprocess.run([sys.executable, "-m", "companion.cli", *args], capture_output=True,
                          text=True, cwd=ROOT, timeout=120)


def events(stdout: str) -> list[dict[str, Any]]:
    """Every stdout line parsed as JSON (each must be one object)."""
    out = [json.loads(line) for line in stdout.splitlines()]
    assert all(isinstance(e, dict) and "event" in e for e in out)
    return out


def replay(capsys: pytest.CaptureFixture[str], log: Path, *models: str,
           extra: tuple[str, ...] = ()) -> tuple[list[dict[str, Any]], str]:
    """``companion replay`` in this process: (events, stderr)."""
    argv = ["replay", str(log), "--airframe", F550, "--base", BASE, *extra]
    for m in models:
        argv += ["--model", m]
    assert main(argv) == 0
    got = capsys.readouterr()
    return events(got.out), got.err


def simulated(folder: Path, scenario: str, seed: int, duration: float, count: int = 1) -> Path:
    out = folder / f"{scenario}-{seed}.tlog"
    write_tlog(simulate(load_profile(F550), scenario, seed, duration_s=duration, count=count), out)
    return out


def labels(log: Path) -> list[tuple[int, int]]:
    data = json.loads(log.with_name(log.name + ".json").read_text())
    return [(a, b) for a, b in data["labels_ms"]]


@pytest.fixture(scope="module")
def two_pulls(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """30 s of hover on the F550 with two downward pulls."""
    return simulated(tmp_path_factory.mktemp("replay"), "sdp", 3, 30.0, count=2)


@pytest.fixture(scope="module")
def twist(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return simulated(tmp_path_factory.mktemp("replay"), "syt", 1, 15.0)


def test_replay_reports_every_pull_of_a_flight_within_its_label(two_pulls: Path) -> None:
    done = run_cli("replay", str(two_pulls), "--airframe", F550, "--model", SDP)
    assert done.returncode == 0, done.stderr
    got = events(done.stdout)
    kinds = [e["event"] for e in got]
    assert kinds[0] == "hover" and kinds[-1] == "summary"
    found = [e for e in got if e["event"] == "detection"]
    assert len(found) == 2
    for e, (start, end) in zip(found, labels(two_pulls), strict=True):
        assert e["isp"] == "sdp" and 0.95 <= e["p"] <= 1.0
        assert start <= e["time_boot_ms"] <= start + 1000, (e, start, end)
        assert e["onset_ms"] <= e["time_boot_ms"]
    times = [e["time_boot_ms"] for e in got[:-1]]
    assert times == sorted(times)  # in log order
    s = got[-1]
    assert s["detections"] == {"sdp": 2} and s["hover"] is True
    assert s["records"] > 10_000 and s["tid_samples"] > 25_000
    assert s["duration_s"] == pytest.approx(30.0, abs=0.1) and s["speed"] > 1


def test_replay_finds_what_the_live_path_finds_fed_a_few_messages_at_a_time(
        two_pulls: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = DetectionPath(load_profile(F550), load_profile(BASE), [load_model(SDP)])
    live: list[Finding] = []
    steps: dict[float, float] = {}

    def pull() -> None:
        live.extend(path.pull())
        t, p = path.last_steps["sdp"]
        steps.update(zip(t.tolist(), p.tolist(), strict=True))

    for i, rec in enumerate(read_tlog(two_pulls)):
        path.push(rec.received)
        if i % 7 == 6:
            pull()
    pull()
    assert len(steps) > 2000  # every 100 Hz step after hover, and P at each detection
    assert [steps[f.time_us] for f in live] == [f.p for f in live]
    got, _ = replay(capsys, two_pulls, SDP)
    found = [e for e in got if e["event"] == "detection"]
    assert [(e["isp"], e["time_boot_ms"], e["onset_ms"]) for e in found] == \
        [(f.isp, f.time_boot_ms, int(f.onset_us // 1000)) for f in live]
    assert [e["p"] for e in found] == pytest.approx([f.p for f in live], abs=1e-4)


@pytest.mark.parametrize("scenario", ["hover", "push"])
def test_no_detection_without_an_interaction(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                             scenario: str) -> None:
    got, _ = replay(capsys, simulated(tmp_path, scenario, 1, 12.0), SDP)
    assert [e for e in got if e["event"] == "detection"] == []
    assert got[-1]["event"] == "summary" and got[-1]["detections"] == {"sdp": 0}
    assert got[-1]["hover"] is True


def test_a_twist_is_found_by_the_syt_model_and_each_detection_names_its_isp(
        twist: Path, capsys: pytest.CaptureFixture[str]) -> None:
    (start, _end), = labels(twist)
    alone, _ = replay(capsys, twist, SYT)
    found = [e for e in alone if e["event"] == "detection"]
    assert found and all(e["isp"] == "syt" for e in found)
    assert start <= found[0]["time_boot_ms"] <= start + 1000
    both, _ = replay(capsys, twist, SDP, SYT)
    found_both = [e for e in both if e["event"] == "detection"]
    assert [(e["isp"], e["time_boot_ms"]) for e in found_both] == \
        [(e["isp"], e["time_boot_ms"]) for e in found]
    assert both[-1]["detections"] == {"sdp": 0, "syt": len(found)}


def test_plot_draws_a_png(twist: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "replay.png"
    got, err = replay(capsys, twist, SDP, SYT, extra=("--plot", str(out)))
    assert got[-1]["event"] == "summary"
    data = out.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 20_000
    assert str(out) in err


def test_a_threshold_above_every_p_silences_the_detector(two_pulls: Path,
                                                         capsys: pytest.CaptureFixture[str]) -> None:
    got, _ = replay(capsys, two_pulls, SDP, extra=("--threshold", "0.9999"))
    assert got[-1]["detections"] == {"sdp": 0}


def _corrupt_model(tmp: Path) -> str:
    m = tmp / "sdp"
    shutil.copytree(SDP, m)
    w = m / "weights.safetensors"
    w.write_bytes(w.read_bytes()[:1000])
    return str(m)


@pytest.mark.parametrize("case", ["missing log", "not a tlog", "corrupt model", "no airframe",
                                  "plot suffix"])
def test_bad_inputs_fail_with_one_error_line(tmp_path: Path, two_pulls: Path, case: str) -> None:
    log, air, model, extra = str(two_pulls), F550, SDP, []
    if case == "missing log":
        log = str(tmp_path / "nowhere.tlog")
    elif case == "not a tlog":
        (tmp_path / "notes.tlog").write_text("these are not MAVLink frames\n" * 50)
        log = str(tmp_path / "notes.tlog")
    elif case == "corrupt model":
        model = _corrupt_model(tmp_path)
    elif case == "no airframe":
        air = str(tmp_path / "no-such-airframe.yaml")
    else:
        extra = ["--plot", str(tmp_path / "out.txt")]
    done = run_cli("replay", log, "--airframe", air, "--model", model, *extra)
    assert done.returncode != 0
    assert done.stderr.startswith("error: ") and "Traceback" not in done.stderr
    assert done.stdout == ""


def _write_without(result_messages: list[tuple[int, Message]], path: Path,
                   drop: type[Message] | None = None, hole: tuple[int, int] | None = None) -> None:
    with TlogWriter(path) as w:
        for t_us, m in result_messages:
            if drop is not None and isinstance(m, drop):
                continue
            if hole is not None and hole[0] <= t_us < hole[1]:
                continue
            w.write(t_us, m, system_id=1, component_id=1)


def test_a_log_without_highres_imu_says_so_and_finds_nothing(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    r = simulate(load_profile(F550), "sdp", 2, duration_s=8.0)
    log = tmp_path / "no-imu.tlog"
    _write_without(r.messages, log, drop=HighresImu)
    got, err = replay(capsys, log, SDP)
    assert [e["event"] for e in got] == ["summary"]
    assert got[-1]["detections"] == {"sdp": 0} and got[-1]["tid_samples"] == 0
    assert "HIGHRES_IMU" in err


def test_a_telemetry_gap_is_reported_and_replay_goes_on(tmp_path: Path,
                                                        capsys: pytest.CaptureFixture[str]) -> None:
    r = simulate(load_profile(F550), "sdp", 2, duration_s=12.0)
    it = r.interactions[0]
    cut = r.boot_offset_us + int(it.t_start * 1e6) - 2_500_000  # 1 s of silence before the pull
    log = tmp_path / "gap.tlog"
    _write_without(r.messages, log, hole=(cut, cut + 1_000_000))
    got, _ = replay(capsys, log, SDP)
    gaps = [e for e in got if e["event"] == "gap"]
    assert gaps and all(e["time_boot_ms"] * 1000 <= cut + 1_000_000 for e in gaps)
    assert got[-1]["aligner"]["gaps"] == len(gaps)
    assert got[-1]["detections"] == {"sdp": 1}


def test_a_plot_of_one_model_gets_the_plotted_features_the_model_does_not_read(
        twist: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """SDP reads no yaw; the plot draws it: the CLI's path computes it for the plot, and a
    path built without it refuses to keep a trace, naming what is missing."""
    out = tmp_path / "sdp.png"
    got, _ = replay(capsys, twist, SDP, extra=("--plot", str(out)))
    assert got[-1]["event"] == "summary" and out.read_bytes()[:4] == b"\x89PNG"
    from companion.replay import replay as run_replay
    path = DetectionPath(load_profile(F550), load_profile(BASE), [load_model(SDP)])
    with pytest.raises(ValueError, match="keep_trace needs the features \\['yaw'\\]"):
        run_replay(path, read_tlog(twist), keep_trace=True)
