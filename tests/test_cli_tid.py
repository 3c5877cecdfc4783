"""`companion tid show` and `companion tid apply` as a user runs them."""

from __future__ import annotations

import csv
import math
from pathlib import Path

import numpy as np
import pytest

from companion.cli import main
from companion.messages import Attitude, Heartbeat, HighresImu, LocalPositionNed, ServoOutputRaw
from companion.tlog import TlogWriter

AIRFRAMES = Path(__file__).resolve().parent.parent / "airframes"


def write_log(path: Path, seconds: float = 6.0) -> None:
    """A level hover at 1.5 m with a 10 cm dip at t = 4 s; a GCS heartbeat mixed in."""
    with TlogWriter(path) as w:
        w.write(0, Heartbeat(6, 8, 0, 0, 4), system_id=255, component_id=190)  # a GCS
        w.write(1, Heartbeat(2, 12, 129, 0, 4), system_id=1, component_id=1)
        for k in range(20 * 250, int((20 + seconds) * 250)):
            t = k / 250
            g = math.exp(-((t - 24) ** 2) / 0.02)
            dip = 0.1 * g  # and its consistent velocity and acceleration (NED, down positive)
            vdip = dip * -2 * (t - 24) / 0.02
            adip = 0.1 * g * ((2 * (t - 24) / 0.02) ** 2 - 2 / 0.02)
            us = round(t * 1e6)
            w.write(us, Attitude(round(t * 1000), 0.0, 0.0, 0.3, 0.0, 0.0, 0.0), system_id=1,
                    component_id=1)
            w.write(us + 50, HighresImu(us, 0.0, 0.0, -9.80665 + adip, 0.0, 0.0, 0.0), system_id=1,
                    component_id=1)
            if k % 5 == 0:
                w.write(us + 100, LocalPositionNed(round(t * 1000), 0.0, 0.0, -1.5 + dip, 0.0, 0.0, vdip),
                        system_id=1, component_id=1)
                w.write(us + 150, ServoOutputRaw(us, 0, (1500,) * 4 + (0,) * 12), system_id=1,
                        component_id=1)
            if k % 250 == 0:  # a second vehicle on the same link: must be ignored
                w.write(us + 200, LocalPositionNed(round(t * 1000), 9.0, 9.0, -9.0, 0, 0, 0),
                        system_id=2, component_id=1)


def read_csv(path: Path) -> dict[str, np.ndarray]:
    with path.open() as f:
        rows = list(csv.reader(f))
    cols = rows[0]
    data = np.array([[float(x) for x in r] for r in rows[1:]])
    return {c: data[:, i] for i, c in enumerate(cols)}


def test_tid_apply_writes_physical_and_tid_columns(tmp_path: Path,
                                                   capsys: pytest.CaptureFixture[str]) -> None:
    log = tmp_path / "flight.tlog"
    write_log(log)
    out = tmp_path / "f.csv"
    assert main(["tid", "apply", str(log), "--airframe", str(AIRFRAMES / "f550-hexa.yaml"),
                 "--base", str(AIRFRAMES / "qdrone-base.yaml"), "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "TID samples" in printed and "ignored" in printed
    d = read_csv(out)
    for c in ("time_boot_ms", "e_z", "acc_norm", "tilt", "tid_e_z", "tid_acc_norm", "tid_tilt",
              "roll", "yaw", "zacc", "yaw_out", "tid_yaw_out"):
        assert c in d
    assert np.allclose(np.diff(d["time_boot_ms"]), 1.0)  # 1 kHz
    # hover declared after the 2 s settle time: e_z defined from then on, zero in level hover,
    # and the dip (z_ned 10 cm larger: the drone 10 cm lower, e_z = z_ref − z > 0) shows
    ok = np.isfinite(d["e_z"])
    assert ok.any() and 21_990 <= d["time_boot_ms"][ok][0] <= 22_010
    assert np.nanmax(d["e_z"]) == pytest.approx(0.1, abs=2e-3)
    assert np.nanmedian(np.abs(d["e_z"])) < 1e-6
    # the TID e_z of the hexa is amplified by the static stiffness ratio, ≈ 2.7
    i = np.nanargmax(d["e_z"])
    assert 1.5 < d["tid_e_z"][i] / d["e_z"][i] < 3.0
    assert np.nanmax(np.abs(d["e_z"])) < 0.2  # the other vehicle's position never got in


def test_tid_apply_base_into_itself_is_identity(tmp_path: Path) -> None:
    log = tmp_path / "flight.tlog"
    write_log(log, seconds=4.0)
    out = tmp_path / "f.csv"
    base = str(AIRFRAMES / "qdrone-base.yaml")
    assert main(["tid", "apply", str(log), "--airframe", base, "--base", base, "--out", str(out)]) == 0
    d = read_csv(out)
    for n in ("e_z", "acc_norm", "tilt", "roll", "zacc"):
        ok = np.isfinite(d[n]) & np.isfinite(d[f"tid_{n}"])  # acc_norm's TID waits for hover
        assert ok.sum() > 1500
        assert np.allclose(d[f"tid_{n}"][ok], d[n][ok], atol=1e-9)


def test_tid_show_prints_and_plots(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    png = tmp_path / "bode.png"
    assert main(["tid", "show", "--airframe", str(AIRFRAMES / "f550-hexa.yaml"), "--out", str(png)]) == 0
    out = capsys.readouterr().out
    assert "e_z" in out and "eq15" in out and "DC" in out
    assert png.stat().st_size > 10_000 and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_tid_apply_on_a_non_tlog_fails_cleanly(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "notes.tlog"
    bad.write_text("hello, this is not a telemetry log\n" * 20)
    assert main(["tid", "apply", str(bad), "--airframe", str(AIRFRAMES / "f550-hexa.yaml")]) == 2
    assert "notes.tlog" in capsys.readouterr().err


def test_tid_commands_reject_bad_arguments_with_one_line(tmp_path: Path,
                                                         capsys: pytest.CaptureFixture[str]) -> None:
    hexa = str(AIRFRAMES / "f550-hexa.yaml")
    assert main(["tid", "show", "--airframe", hexa, "--out", str(tmp_path / "x.csv")]) == 2
    assert "expected a .png" in capsys.readouterr().err
    assert main(["tid", "show", "--airframe", hexa, "--out", "/nonexistent/dir/x.png"]) == 2
    assert "cannot write" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exit_:
        main(["tid", "show", "--airframe", hexa, "--rate", "nan"])
    assert exit_.value.code == 2 and "--rate" in capsys.readouterr().err


def test_tid_apply_without_telemetry_names_what_is_missing(tmp_path: Path,
                                                          capsys: pytest.CaptureFixture[str]) -> None:
    log = tmp_path / "heartbeats.tlog"
    with TlogWriter(log) as w:
        for k in range(5):
            w.write(k * 1_000_000, Heartbeat(2, 12, 129, 0, 4), system_id=1, component_id=1)
            w.write(k * 1_000_000 + 10, Attitude(k * 1000, 0, 0, 0, 0, 0, 0), system_id=1,
                    component_id=1)
    assert main(["tid", "apply", str(log), "--airframe", str(AIRFRAMES / "f550-hexa.yaml"),
                 "--out", str(tmp_path / "f.csv")]) == 1
    err = capsys.readouterr().err
    assert "LOCAL_POSITION_NED" in err and "HIGHRES_IMU" in err and "ATTITUDE," not in err.split(":")[2]


def test_demo_takes_a_profile_path(capsys: pytest.CaptureFixture[str]) -> None:
    # the whole demo: the service against the fake autopilot, a pull released, wind and pushes not
    assert main(["demo", "--airframe", str(AIRFRAMES / "qdrone-base.yaml"), "--takeoff", "1"]) == 0
    out = capsys.readouterr().out
    assert "fake px4 autopilot flying a qdrone-base" in out
    assert "ack DO_GRIPPER: ACCEPTED" in out and "held, released (gripper acknowledged)" in out
    assert "--> no release (right)" in out
