"""The simulator: loop model exactness, stability, scenarios, labels, telemetry, files, CLI."""

from __future__ import annotations

import json
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
from scipy import signal

from companion.cli import main
from companion.errors import DatasetError, ScenarioError
from companion.loopmodel import impedance
from companion.messages import (
    Attitude,
    Heartbeat,
    HighresImu,
    LocalPositionNed,
    PositionTargetLocalNed,
    ServoOutputRaw,
)
from companion.profile import Profile, load_profile
from companion.sim import SCENARIOS, simulate
from companion.sim.dataset import load_messages, read_manifest, write_dataset
from companion.sim.people import BASE_ALTITUDE, BASE_YAW, PeopleConfig
from companion.sim.scenarios import check_options
from companion.sim.tlogfile import side_file, write_tlog
from companion.tlog import read_tlog

AIRFRAMES = Path(__file__).resolve().parent.parent / "airframes"
BASE = load_profile(AIRFRAMES / "qdrone-base.yaml")
HEXA = load_profile(AIRFRAMES / "f550-hexa.yaml")
PROFILES = pytest.mark.parametrize("profile", [BASE, HEXA], ids=lambda p: p.name)


def _pull(t: np.ndarray, start: float = 2.0, length: float = 0.8, peak: float = -3.0) -> np.ndarray:
    """A raised-cosine force (N, up positive): a pull downwards when ``peak`` < 0."""
    x = (t - start) / length
    return np.where((x > 0) & (x < 1), peak * 0.5 * (1 - np.cos(2 * np.pi * x)), 0.0)


def _rel_rms(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.sqrt(np.mean((a - b) ** 2)) / np.sqrt(np.mean(b**2)))


# ---------------------------------------------------------------- dynamics against the loop model


@PROFILES
def test_linear_altitude_matches_lsim_of_the_impedance(profile: Profile) -> None:
    # e_z = −(T_p s + 1)/Z(s) · F for the linear model (no drag, no delay)
    r = simulate(profile, "hover", 0, duration_s=12.0, linear=True, force_z=_pull)
    loop = profile.loops.altitude
    z, den = impedance(loop.K_c, loop.K_d, loop.K_eq, loop.T_p, loop.inertia)
    t = r.truth.t
    _, expected, _ = signal.lsim((-den, z), _pull(t), t)
    assert np.max(np.abs(expected)) > 0.05
    assert _rel_rms(r.truth.e_z, expected) < 1e-5


@PROFILES
def test_full_altitude_matches_the_loop_model_with_drag_and_delay(profile: Profile) -> None:
    r = simulate(profile, "hover", 0, duration_s=12.0, ambient_air=False, force_z=_pull)
    loop = profile.loops.altitude
    z, den = impedance(loop.K_c, loop.K_d, loop.K_eq, loop.T_p, loop.inertia, T_1=loop.T_1,
                       tau=loop.tau, pade_order=8)
    t = r.truth.t
    _, expected, _ = signal.lsim((-den, z), _pull(t), t)
    assert _rel_rms(r.truth.e_z, expected) < 0.01


@PROFILES
def test_hover_is_at_rest_without_disturbances_and_stable_for_60_s(profile: Profile) -> None:
    still = simulate(profile, "hover", 1, duration_s=60.0, ambient_air=False)
    assert np.max(np.abs(still.truth.e_z)) < 1e-9
    assert np.max(still.truth.tilt) < 1e-9
    # an altitude kick dies away
    kicked = simulate(profile, "hover", 1, duration_s=60.0, ambient_air=False,
                      force_z=lambda t: _pull(t, peak=-5.0))
    assert np.max(np.abs(kicked.truth.e_z)) > 0.05
    assert np.max(np.abs(kicked.truth.e_z[kicked.truth.t > 30.0])) < 1e-4
    # ambient air for a minute: bounded, and no slower growth
    air = simulate(profile, "hover", 1, duration_s=60.0)
    tr = air.truth
    first, last = tr.t < 20.0, tr.t > 40.0
    assert np.max(np.abs(tr.e_z)) < 0.02
    assert np.max(np.degrees(tr.tilt)) < 5.0
    assert np.max(np.abs(tr.pos_ned - tr.ref_ned)) < 0.3
    for x in (tr.e_z, tr.euler[:, 0], tr.euler[:, 2]):
        assert np.std(x[last]) < 2.0 * np.std(x[first])


# ---------------------------------------------------------------- scenarios, labels, people


@pytest.mark.parametrize("name", [n for n, _ in SCENARIOS])
def test_each_scenario_has_its_events_and_labels(name: str) -> None:
    r = simulate(BASE, name, 2, duration_s=10.0)
    kinds = {e.kind for e in r.events}
    if name == "hover":
        assert kinds == set()
    else:
        assert name in kinds
    if name in ("sdp", "cddp", "syt"):
        assert r.label_kind == name
        assert len(r.interactions) == 1
        it = r.interactions[0]
        assert it.t_start >= 3.0 and it.t_end <= r.duration_s - 3.0
        labelled = r.truth.t[r.label == 1]
        assert labelled[0] == pytest.approx(it.t_start, abs=2e-3)
        assert labelled[-1] == pytest.approx(it.t_end, abs=2e-3)
        assert len(it.pulls) == (2 if name == "cddp" else 1)
    else:
        assert r.label_kind is None and not r.label.any()


def test_combinations_keep_the_person_and_the_timing() -> None:
    alone = simulate(BASE, "cddp", 5, duration_s=12.0)
    windy = simulate(BASE, "cddp+wind", 5, duration_s=12.0)
    moving = simulate(BASE, "cddp+move+push", 5, duration_s=12.0)
    assert windy.interactions == alone.interactions == moving.interactions
    assert {e.kind for e in moving.events} == {"cddp", "move", "push"}
    pull = (alone.interactions[0].t_start, alone.interactions[0].t_end)
    for e in moving.events:
        if e.kind == "push":  # negatives keep clear of the interaction
            assert e.t_end < pull[0] or e.t_start > pull[1]


def test_sdp_on_the_base_pulls_with_the_nominal_force_and_moves_it_10_to_40_cm() -> None:
    nominal = PeopleConfig().pull_force_n
    for seed in range(8):
        r = simulate(BASE, "sdp", seed, duration_s=8.0)
        peak_force = np.max(r.truth.hand_force_ned[:, 2])
        assert 0.9 * nominal <= peak_force <= 1.1 * nominal
        assert 0.1 <= np.max(r.truth.e_z) <= 0.4


def test_the_hand_is_the_same_on_every_airframe() -> None:
    a = simulate(BASE, "sdp", 4, duration_s=8.0).interactions[0]
    b = simulate(HEXA, "sdp", 4, duration_s=8.0).interactions[0]
    assert a == b  # same person, same calibrated depth, same time


def test_syt_swings_the_base_yaw_like_the_real_flights() -> None:
    for seed in range(4):
        r = simulate(BASE, "syt", seed, duration_s=8.0)
        it = r.interactions[0]
        assert 0.8 <= it.t_end - it.t_start <= 1.6
        yaw = r.truth.euler[:, 2] - r.truth.euler[0, 2]
        assert 0.24 <= np.max(np.abs(yaw)) <= 0.42


def test_wind_of_5_m_s_is_no_interaction_and_is_flown_through() -> None:
    r = simulate(BASE, "wind", 6, duration_s=15.0, wind_m_s=5.0)
    assert r.label_kind is None and not r.label.any()
    assert r.events[0].kind == "wind" and r.events[0].params["mean_m_s"] == 5.0
    assert np.max(np.degrees(r.truth.tilt)) < 20.0
    assert np.max(np.abs(r.truth.pos_ned - r.truth.ref_ned)) < 1.0


def test_drawn_winds_reach_a_fresh_breeze_and_8_m_s_is_flown_through() -> None:
    """The negatives' wind goes beyond the suites' 5 m/s (the decision is chosen on them, and a
    threshold chosen where 5 m/s is the strongest wind seen sits on its edge), and the drone
    stays up in it."""
    means = [simulate(BASE, "wind", seed, duration_s=12.0).events[0].params["mean_m_s"] for seed in range(30)]
    assert all(0.5 <= m <= 8.0 for m in means)
    assert max(means) > 6.5 and min(means) < 2.0
    for airframe in (BASE, HEXA):
        r = simulate(airframe, "wind", 6, duration_s=12.0, wind_m_s=8.0)
        assert np.all(np.isfinite(r.truth.pos_ned)) and np.max(np.degrees(r.truth.tilt)) < 25.0


def test_a_knock_strikes_down_briefly_and_a_push_never_presses_the_payload_down() -> None:
    """Negatives are what a person never means as a handover: a knock strikes down and is gone
    within 0.2 s, and a push points at most 20° below the horizontal (a downward press of a
    third of a second is a hurried pull). Checked on the force actually applied, over many draws."""
    knocks = pushes = 0
    for seed in range(30):
        r = simulate(BASE, "push+knock", seed, duration_s=12.0, ambient_air=False)
        for e in r.events:
            k = (r.truth.t >= e.t_start) & (r.truth.t < e.t_end)
            f = r.truth.force_ned[k]
            if e.kind == "knock":
                knocks += 1
                assert e.t_end - e.t_start <= 0.2 + 1e-9
                assert np.all(f[:, 2] >= -1e-9)  # NED: down
            elif e.kind == "push":
                pushes += 1
                down = f[:, 2] / np.maximum(np.linalg.norm(f, axis=1), 1e-12)
                assert np.max(down) <= np.sin(np.radians(20.0)) + 1e-9
    assert knocks >= 30 and pushes >= 30


def test_move_moves_the_reference_at_10_cm_per_s() -> None:
    r = simulate(BASE, "move", 3, duration_s=12.0)
    speed = np.linalg.norm(r.truth.ref_vel_ned, axis=1)
    assert np.max(speed) == pytest.approx(0.1, rel=1e-6)
    assert not r.label.any()


def test_unknown_or_contradictory_scenarios_are_refused() -> None:
    with pytest.raises(ScenarioError, match="expected one of hover, sdp, cddp, syt"):
        simulate(BASE, "sdp+gale", 0)
    with pytest.raises(ScenarioError, match="at most one"):
        simulate(BASE, "sdp+syt", 0)
    with pytest.raises(ScenarioError, match="too short"):
        simulate(BASE, "cddp", 0, duration_s=5.0)


def test_same_seed_same_messages_other_seed_other_messages() -> None:
    a = simulate(HEXA, "sdp+wind", 7, duration_s=9.0)
    b = simulate(HEXA, "sdp+wind", 7, duration_s=9.0)
    c = simulate(HEXA, "sdp+wind", 8, duration_s=9.0)
    assert a.messages == b.messages
    assert a.messages != c.messages


def test_people_are_calibrated_on_the_shipped_base_profile() -> None:
    assert BASE.loops.altitude == BASE_ALTITUDE
    assert BASE.loops.yaw == BASE_YAW


# ---------------------------------------------------------------- telemetry


@PROFILES
def test_message_rates_timestamps_and_arrival(profile: Profile) -> None:
    duration = 10.0
    r = simulate(profile, "hover", 3, duration_s=duration)
    counts = Counter(type(m) for _, m in r.messages)
    s = profile.streams
    for cls, rate in ((Attitude, s.attitude_hz), (LocalPositionNed, s.local_position_ned_hz),
                      (HighresImu, s.highres_imu_hz), (ServoOutputRaw, s.servo_output_raw_hz),
                      (PositionTargetLocalNed, s.position_target_local_ned_hz), (Heartbeat, 1.0)):
        assert counts[cls] == pytest.approx(rate * duration, rel=0.05)
    arrival = np.array([t for t, _ in r.messages])
    assert np.all(np.diff(arrival) >= 0)
    imu = [(t, m) for t, m in r.messages if isinstance(m, HighresImu)]
    stamps = np.array([m.time_usec for _, m in imu])
    assert np.all(np.abs(np.diff(stamps) - 1e6 / s.highres_imu_hz) <= 1)
    assert all(t > m.time_usec for t, m in imu)  # arrives after it was sampled
    att = [m for _, m in r.messages if isinstance(m, Attitude)]
    assert att[0].time_boot_ms >= 20_000  # the autopilot booted well before
    hb = next(m for _, m in r.messages if isinstance(m, Heartbeat))
    assert hb.type == (2 if len(profile.motors.spin) == 4 else 13)
    assert hb.autopilot == (12 if profile.autopilot == "px4" else 3)
    assert hb.base_mode & 128  # armed


def test_imu_reads_gravity_at_hover_and_noise_like_the_real_qdrone() -> None:
    r = simulate(BASE, "hover", 0, duration_s=10.0)
    acc = np.array([(m.xacc, m.yacc, m.zacc) for _, m in r.messages if isinstance(m, HighresImu)])
    assert np.mean(acc, axis=0) == pytest.approx([0.0, 0.0, -9.81], abs=0.2)
    std = np.std(acc, axis=0)
    assert 0.07 < std[0] < 0.3 and 0.07 < std[1] < 0.3 and 0.6 < std[2] < 0.85


def test_motors_carry_the_yaw_loop_output() -> None:
    r = simulate(BASE, "syt", 1, duration_s=8.0)
    m = BASE.motors
    servo = [(msg.time_usec, msg.servo) for _, msg in r.messages if isinstance(msg, ServoOutputRaw)]
    t_s = (np.array([t for t, _ in servo]) - r.boot_offset_us) / 1e6
    pwm = np.array([p[: len(m.spin)] for _, p in servo], dtype=float)
    yaw_out = ((pwm - m.pwm_min) / (m.pwm_max - m.pwm_min)) @ np.array(m.spin, dtype=float)
    u_yaw = np.interp(t_s, r.truth.t, r.truth.u[:, 3])
    offset = np.median(yaw_out - u_yaw)  # the motors' hover trim
    assert np.max(np.abs(yaw_out - offset - u_yaw)) < 0.01
    assert np.max(np.abs(u_yaw)) > 0.4


# ---------------------------------------------------------------- files and the command line


def test_tlog_round_trip(tmp_path: Path) -> None:
    r = simulate(HEXA, "cddp+push", 2, duration_s=10.0)
    log = tmp_path / "run.tlog"
    side = write_tlog(r, log)
    records = list(read_tlog(log))
    assert Counter(type(x.received.message) for x in records) == Counter(type(m) for _, m in r.messages)
    assert {(x.received.system_id, x.received.component_id) for x in records} == {(1, 1)}
    assert [(x.t_us, x.received.message) for x in records] == r.messages  # float32 on both sides
    meta = json.loads(side.read_text())
    assert meta["scenario"] == "cddp+push" and meta["seed"] == 2 and meta["airframe"] == HEXA.name
    assert meta["labels_ms"] == [[r.boot_ms(a), r.boot_ms(b)] for a, b in r.label_intervals]
    assert {e["kind"] for e in meta["events"]} == {"cddp", "push"}


def test_dataset_write_and_read(tmp_path: Path) -> None:
    out = tmp_path / "ds"
    manifest = write_dataset(out, BASE, ["sdp", "knock+wind"], [0, 1], duration_s=8.0)
    assert manifest == read_manifest(out)
    assert [(e.scenario, e.seed) for e in manifest.entries] == [
        ("sdp", 0), ("sdp", 1), ("knock+wind", 0), ("knock+wind", 1)]
    first = manifest.entries[0]
    assert first.label_kind == "sdp" and len(first.labels_ms) == 1
    assert manifest.entries[2].label_kind is None and manifest.entries[2].labels_ms == ()
    assert load_messages(out, first) == simulate(BASE, "sdp", 0, duration_s=8.0).messages
    with np.load(out / first.file) as z:
        assert z["attitude/roll"].dtype == np.float32
        assert list(z["labels/start_ms"]) == [first.labels_ms[0][0]]


def test_cli_writes_a_tlog_and_its_side_file(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    log = tmp_path / "x.tlog"
    code = main(["sim", "--airframe", str(AIRFRAMES / "qdrone-base.yaml"), "--scenario", "sdp",
                 "--seed", "3", "--out", str(log), "--duration", "8"])
    assert code == 0
    assert log.stat().st_size > 0
    meta = json.loads(side_file(log).read_text())
    assert meta["label_kind"] == "sdp" and len(meta["labels_ms"]) == 1
    assert "x.tlog" in capsys.readouterr().out
    assert main(["sim", "--airframe", str(AIRFRAMES / "qdrone-base.yaml"), "--scenario", "gust",
                 "--out", str(tmp_path / "y.tlog")]) == 2


def test_cli_dataset(tmp_path: Path) -> None:
    out = tmp_path / "d"
    code = main(["sim", "dataset", "--airframe", str(AIRFRAMES / "f550-hexa.yaml"), "--scenarios",
                 "hover,brush", "--seeds", "0:2", "--out", str(out), "--duration", "5"])
    assert code == 0
    assert len(read_manifest(out).entries) == 4


# ---------------------------------------------------------------- bad input: one line, no traceback

HEXA_YAML = str(AIRFRAMES / "f550-hexa.yaml")


def _one_error_line(code: int, capsys: pytest.CaptureFixture[str], *needles: str,
                    only: bool = True) -> str:
    """A non-zero exit and ``error: ...`` as the (only, or last) line of stderr, naming ``needles``."""
    err = capsys.readouterr().err
    assert code != 0
    assert "Traceback" not in err
    lines = err.strip().splitlines()
    if only:
        assert len(lines) == 1, err
    assert lines[-1].startswith("error: "), err
    for needle in needles:
        assert needle in lines[-1], err
    return lines[-1]


@pytest.mark.parametrize(("extra", "needles"), [
    (["--scenario", "sdp+wind", "--wind", "nan"], ["wind_m_s=nan", "0 to 15 m/s"]),
    (["--scenario", "sdp+wind", "--wind", "1e6"], ["wind_m_s=1000000.0", "0 to 15 m/s"]),
    (["--scenario", "sdp+wind", "--wind", "-5"], ["wind_m_s=-5.0", "0 to 15 m/s"]),
    (["--scenario", "wind", "--wind", "inf"], ["wind_m_s=inf"]),
    (["--scenario", "sdp", "--wind", "3"], ["no wind", "sdp+wind"]),
    (["--scenario", "hover", "--duration", "1e7"], ["duration_s=10000000.0", "1 to 3600 seconds"]),
    (["--scenario", "hover", "--duration", "nan"], ["duration_s=nan"]),
    (["--scenario", "hover", "--duration", "0.0001"], ["duration_s=0.0001"]),
    (["--scenario", "hover", "--duration", "-1"], ["duration_s=-1.0"]),
    (["--scenario", "move", "--duration", "3"], ["'move'", "at least 4 s"]),
    (["--scenario", "hover", "--rate", "0"], ["rate_hz=0.0", "100 to 100000 Hz"]),
    (["--scenario", "hover", "--rate", "1e9"], ["rate_hz=1000000000.0"]),
    (["--scenario", "hover", "--duration", "100", "--rate", "100000"], ["10000000 steps", "at most 3600000"]),
    (["--scenario", "sdp", "--count", "0"], ["count=0"]),
    (["--scenario", "sdp", "--count", "100000000"], ["too short for 100000000 interaction(s)"]),
    (["--scenario", "hover", "--count", "5"], ["count=5", "no interaction"]),
    (["--scenario", "hover", "--seed", "-1"], ["seed=-1", "non-negative"]),
    (["--scenario", "hover+gust"], ["unknown scenario part 'gust'"]),
    (["--scenario", "hover", "--airframe", "/nonexistent/airframe.yaml"], ["/nonexistent/airframe.yaml"]),
], ids=lambda x: "_".join(x) if isinstance(x, list) else None)
def test_cli_sim_refuses_bad_options_in_one_line(extra: list[str], needles: list[str], tmp_path: Path,
                                                 capsys: pytest.CaptureFixture[str]) -> None:
    log = tmp_path / "x.tlog"
    code = main(["sim", "--airframe", HEXA_YAML, "--out", str(log), *extra])
    _one_error_line(code, capsys, *needles)
    assert not log.exists()


@pytest.mark.parametrize(("wind", "message"), [
    (float("nan"), "wind_m_s=nan"), (1e6, "0 to 15 m/s"), (-5.0, "0 to 15 m/s"),
    (15.01, "0 to 15 m/s"), (float("inf"), "wind_m_s=inf")])
def test_simulate_refuses_a_wind_that_is_not_0_to_15_m_s(wind: float, message: str) -> None:
    with pytest.raises(ScenarioError, match=message):
        simulate(HEXA, "sdp+wind", 1, wind_m_s=wind)


def test_simulate_caps_duration_and_steps_and_accepts_the_limits() -> None:
    with pytest.raises(ScenarioError, match="1 to 3600 seconds"):
        simulate(HEXA, "hover", 0, duration_s=1e7)
    with pytest.raises(ScenarioError, match="at most 3600000"):
        simulate(HEXA, "hover", 0, duration_s=3600.0, rate_hz=2000.0)
    with pytest.raises(ScenarioError, match="non-negative integer"):
        simulate(HEXA, "hover", 1.5, duration_s=2.0)  # type: ignore[arg-type]
    assert check_options("sdp+wind", 0, duration_s=3600.0, rate_hz=1000.0, wind_m_s=15.0) == ("sdp", "wind")
    calm = simulate(HEXA, "wind", 0, duration_s=1.0, wind_m_s=0.0)
    gale = simulate(HEXA, "wind", 0, duration_s=1.0, wind_m_s=15.0)
    assert calm.events[0].params["mean_m_s"] == 0.0 and gale.events[0].params["mean_m_s"] == 15.0


@pytest.mark.parametrize(("where", "needles"), [
    ("missing/x.tlog", ["does not exist"]),
    (".", ["is a folder"]),
    ("file.tlog/x.tlog", ["is not a folder"]),
])
def test_cli_sim_refuses_an_out_it_cannot_write_before_simulating(
        where: str, needles: list[str], tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    (tmp_path / "file.tlog").write_bytes(b"keep")
    code = main(["sim", "--airframe", HEXA_YAML, "--scenario", "hover", "--out", str(tmp_path / where)])
    _one_error_line(code, capsys, *needles)
    assert (tmp_path / "file.tlog").read_bytes() == b"keep"


@pytest.mark.parametrize("argv", [
    ["--seed", "abc"], ["--count", "1.5"], ["--rate", "fast"], ["--duration", ""], ["--wind", "x"]])
def test_cli_sim_type_errors_are_argparse_errors(argv: list[str], tmp_path: Path,
                                                 capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        main(["sim", "--airframe", HEXA_YAML, "--scenario", "hover", "--out", str(tmp_path / "x.tlog"),
              *argv])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err and "error: argument" in err.strip().splitlines()[-1]


def _dataset(out: Path, *extra: str, seeds: str = "0:2") -> int:
    return main(["sim", "dataset", "--airframe", HEXA_YAML, "--scenarios", "hover", f"--seeds={seeds}",
                 "--out", str(out), "--duration", "1", *extra])


@pytest.mark.parametrize(("seeds", "needles"), [
    ("5:2", ["'5:2'", "expected A < B"]),
    ("abc", ["'abc'", "A:B or a comma-separated list"]),
    ("-3:2", ["non-negative"]),
    ("1,-2", ["non-negative"]),
    ("0:1000000000", ["at most 100000"]),
    ("1,4,1", ["seed 1 is given twice"]),
    (" , ", ["at least one seed"]),
    ("0:", ["A:B or a comma-separated list"]),
])
def test_cli_dataset_refuses_bad_seeds(seeds: str, needles: list[str], tmp_path: Path,
                                       capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "ds"
    _one_error_line(_dataset(out, seeds=seeds), capsys, "--seeds", *needles)
    assert not out.exists()


@pytest.mark.parametrize(("extra", "needles"), [
    (["--jobs", "0"], ["jobs=0", "1 to 256"]),
    (["--jobs", "100000"], ["jobs=100000"]),
    (["--duration", "-2"], ["duration_s=-2.0"]),
    (["--duration", "1e7"], ["1 to 3600 seconds"]),
    (["--rate", "1e7"], ["rate_hz=10000000.0"]),
    (["--scenarios", ","], ["--scenarios ','", "at least one scenario"]),
    (["--scenarios", "hover,hover"], ["given twice"]),
    (["--scenarios", "hover,gust"], ["unknown scenario part 'gust'"]),
    (["--scenarios", "move"], ["at least 4 s"]),
])
def test_cli_dataset_refuses_bad_options_before_creating_the_folder(
        extra: list[str], needles: list[str], tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "ds"
    _one_error_line(_dataset(out, *extra), capsys, *needles)
    assert not out.exists()


def test_cli_dataset_refuses_an_out_that_is_a_file_or_under_one(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    existing = tmp_path / "existing_file.tlog"
    existing.write_bytes(b"keep")
    _one_error_line(_dataset(existing), capsys, str(existing), "is not a folder")
    _one_error_line(_dataset(existing / "sub"), capsys, "cannot create")
    assert existing.read_bytes() == b"keep"
    with pytest.raises(DatasetError, match="is not a folder"):
        write_dataset(existing, HEXA, ["hover"], [0], duration_s=1.0)


@pytest.mark.parametrize("jobs", ["1", "2"])
def test_cli_dataset_reports_a_file_it_cannot_write_from_any_process(
        jobs: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "ds"
    (out / "hover-s00001.npz").mkdir(parents=True)  # a folder where the scenario file goes
    code = _dataset(out, "--overwrite", "--jobs", jobs, seeds="0:3")
    _one_error_line(code, capsys, "hover-s00001.npz", "cannot write", only=False)
