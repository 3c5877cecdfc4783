"""`companion identify` offline: the plant fit against known plants, the controllers read from
parameters, the predicted error response against hand-derived limits, the refusals, and the
command end to end on a synthetic log (the real proof is tests/sitl/test_identify_sitl.py)."""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from companion.cli import main
from companion.identify import (
    IdentifyError,
    controller_from_params,
    error_response,
    fit_plant,
    identify,
    lag,
    load_flight,
)
from companion.loopmodel import Cascade, Pid
from companion.messages import (
    Attitude,
    Heartbeat,
    HighresImu,
    LocalPositionNed,
    ParamValue,
    PidTuning,
    ServoOutputRaw,
)
from companion.profile import Loop, load_profile
from companion.tlog import TlogWriter

RATE = 400.0
AIRFRAMES = Path(__file__).resolve().parent.parent / "airframes"
ARDU_PARAMS = {
    "PSC_POSZ_P": 1.0, "PSC_VELZ_P": 5.0, "PSC_VELZ_FLTE": 5.0, "PSC_VELZ_FLTD": 5.0,
    "PSC_ACCZ_P": 0.5, "PSC_ACCZ_I": 1.0, "PSC_ACCZ_FLTE": 20.0, "INS_ACCEL_FILTER": 20.0,
    "MOT_THST_HOVER": 0.39, "FRAME_CLASS": 1.0, "FRAME_TYPE": 1.0,
    "ATC_ANG_YAW_P": 4.5, "ATC_RAT_YAW_P": 0.3, "ATC_RAT_YAW_I": 0.02, "ATC_RAT_YAW_FLTE": 2.5,
    "ATC_RAT_YAW_FLTT": 20.0, "ATC_RAT_YAW_FLTD": 20.0, "INS_GYRO_FILTER": 20.0,
    "ATC_ANG_RLL_P": 4.5, "ATC_RAT_RLL_P": 0.135, "ATC_RAT_RLL_I": 0.135, "ATC_RAT_RLL_D": 0.0036,
}


def _excitation(n: int, seed: int, amp: float) -> np.ndarray:
    """PWM around hover as a controller makes it: random steps and noise through the 2 Hz and
    20 Hz filters an autopilot's output passes (its motor commands are smooth, and the 100 Hz
    SERVO_OUTPUT_RAW samples them without aliasing)."""
    rng = np.random.default_rng(seed)
    steps = np.repeat(rng.choice([-1.0, 0.0, 1.0], size=n // 200 + 1), 200)[:n]
    raw = amp * steps + rng.normal(0.0, 0.5 * amp, n)
    return lag(lag(raw, 1.0 / (2 * np.pi * 2.0), 0.0), 1.0 / (2 * np.pi * 20.0), 0.0)


def test_the_fit_finds_a_known_plant_from_noisy_data() -> None:
    n = int(60 * RATE)
    u = 1550.0 + _excitation(n, 1, 20.0)
    k, tp, tau, inv_t1 = 0.034, 0.03, 0.012, 0.25
    v = np.zeros(n)
    a_true = np.zeros(n)
    drive = k * (lag(u, tp, tau) - 1550.0)
    for i in range(1, n):  # the drag acts on the velocity the acceleration makes
        a_true[i] = drive[i] - inv_t1 * v[i - 1]
        v[i] = v[i - 1] + a_true[i] / RATE
    a = a_true + np.random.default_rng(2).normal(0.0, 0.05, n)
    half = np.arange(n) < n // 2
    fit = fit_plant(u, a, v, half, ~half)
    assert fit.T_p == pytest.approx(tp, rel=0.05)
    assert fit.tau == pytest.approx(tau, abs=0.0015)
    assert fit.k[0] == pytest.approx(k, rel=0.01)
    assert fit.inv_T_1 == pytest.approx(inv_t1, rel=0.05)
    assert fit.r2_holdout > 0.98


def test_controllers_are_read_from_the_parameters_that_name_them() -> None:
    c, used = controller_from_params("ardupilot", "altitude", ARDU_PARAMS)
    assert c == Cascade(outer_p=1.0, rate=Pid(P=5.0, error_hz=5.0, d_hz=5.0),
                        accel=Pid(P=0.5, I=1.0, error_hz=20.0), accel_feedback_hz=20.0,
                        scale=0.1, output_hz=2.0)
    assert used["PSC_ACCZ_I"] == 1.0
    y, _ = controller_from_params("ardupilot", "yaw", ARDU_PARAMS)
    assert y.outer_p == 4.5 and y.rate.error_hz == 2.5
    assert abs(y.rate.P - 0.3) < 1e-9
    px4 = {"MPC_Z_P": 1.0, "MPC_Z_VEL_P_ACC": 4.0, "MPC_Z_VEL_I_ACC": 2.0, "MPC_Z_VEL_D_ACC": 0.0,
           "MPC_THR_HOVER": 0.5}
    p, _ = controller_from_params("px4", "altitude", px4)
    assert p.scale == pytest.approx(0.5 / 9.80665) and p.accel is None
    with pytest.raises(IdentifyError, match="PSC_ACCZ_P, PSC_POSZ_P"):
        lacking = {k: v for k, v in ARDU_PARAMS.items() if k not in ("PSC_POSZ_P", "PSC_ACCZ_P")}
        controller_from_params("ardupilot", "altitude", lacking)


def test_predicted_error_response_settles_where_the_loop_says() -> None:
    t = np.arange(0.0, 30.0, 1.0 / RATE)
    step = np.where(t > 1.0, -2.0, 0.0)  # 2 m/s² downward, held
    pd = load_profile(AIRFRAMES / "qdrone-base.yaml").loops.altitude
    e = error_response(pd, t, step)
    # PD: static error = −A / (K_eq K_c) (x up, e = x_ref − x: pushed down, e > 0)
    assert e[-1] == pytest.approx(2.0 / (pd.K_eq * pd.K_c), rel=1e-3)
    casc = Loop(K_c=math.nan, K_d=math.nan, K_eq=25.15, T_p=0.0076, T_1=3.95, tau=0.0064,
                inertia=3.0, assumed=False,
                controller=controller_from_params("ardupilot", "altitude", ARDU_PARAMS)[0])
    ec = error_response(casc, t, step)
    assert ec.max() > 0.05 and abs(ec[-1]) < 1e-3 * ec.max()  # the integrator takes it back to 0


YAW_SPIN = np.array([1.0, -1.0, 1.0, -1.0])  # not ArduPilot's quad table: it must be measured
YAW_K_EQ = 6.0  # rad/s² per unit of the yaw controller's output


def _write_flight(path: Path, *, params: dict[str, float] | None, motors_move: bool = True,
                  servo: bool = True, seconds: float = 60.0, yaw_pid_lag_s: float | None = None) -> None:
    """A hover at 5 m whose four motors drive a known plant (K 0.0338 m/s² per µs of the mean
    PWM, T_p 12 ms, τ 8 ms, T_1 4 s), streams at ArduPilot's rates. With ``yaw_pid_lag_s``, a
    yaw controller's output u moves the motors by ±391 µs per unit (:data:`YAW_SPIN`) and the
    yaw by ψ̈ = K_eq L(u) − ψ̇/0.5 (T_p 10 ms, τ 5 ms), and PID_TUNING reports u, logged that
    late (it carries no timestamp)."""
    n = int(seconds * RATE)
    t = np.arange(n) / RATE + 10.0
    u = 1590.0 + (_excitation(n, 3, 15.0) if motors_move else np.zeros(n))
    u_yaw = _excitation(n, 8, 0.05) if yaw_pid_lag_s is not None else np.zeros(n)
    drive_yaw = YAW_K_EQ * lag(u_yaw, 0.010, 0.005)
    rate = np.zeros(n)
    yaw = np.zeros(n)
    for i in range(1, n):
        rate[i] = rate[i - 1] + (drive_yaw[i] - rate[i - 1] / 0.5) / RATE
        yaw[i] = yaw[i - 1] + rate[i] / RATE
    drive = 0.0338 * (lag(u, 0.012, 0.008) - 1590.0)
    v = np.zeros(n)
    a = np.zeros(n)
    z = np.zeros(n)
    for i in range(1, n):
        a[i] = drive[i] - 0.25 * v[i - 1]
        v[i] = v[i - 1] + a[i] / RATE
        z[i] = z[i - 1] + v[i] / RATE
    z += 5.0
    with TlogWriter(path) as w:
        w.write(0, Heartbeat(2, 3, 129, 4, 4), system_id=1, component_id=1)
        for j, (name, value) in enumerate(sorted((params or {}).items())):
            w.write(1, ParamValue(name, value, 9, len(params or {}), j), system_id=1, component_id=1)
        for i in range(0, n, 2):  # 200 Hz attitude and IMU, 100 Hz position and servo
            ms, us = int(t[i] * 1e3), int(t[i] * 1e6)
            w.write(us, Attitude(ms, 0.0, 0.0, 0.1 + yaw[i], 0.0, 0.0, rate[i]), system_id=1, component_id=1)
            if yaw_pid_lag_s is not None:
                late = us + int(yaw_pid_lag_s * 1e6)
                w.write(late, PidTuning(3, 0.0, 0.0, 0.0, float(u_yaw[i]), 0.0, 0.0), system_id=1,
                        component_id=1)
            w.write(us, HighresImu(us, 0.0, 0.0, -(a[i] + 9.80665), 0.0, 0.0, 0.0),
                    system_id=1, component_id=1)
            if i % 4 == 0:
                w.write(us, LocalPositionNed(ms, 0.0, 0.0, -z[i], 0.0, 0.0, -v[i]),
                        system_id=1, component_id=1)
                if servo:
                    pwm = [round(float(u[i] + 391.0 * sp * u_yaw[i])) for sp in YAW_SPIN]
                    w.write(us, ServoOutputRaw(us, 0, (*pwm, 1900)), system_id=1, component_id=1)


def test_identify_writes_a_profile_that_check_accepts_with_every_source(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    log = tmp_path / "flight.tlog"
    _write_flight(log, params=ARDU_PARAMS)
    out = tmp_path / "mine.yaml"
    assert main(["identify", str(log), "--out", str(out), "--mass-kg", "2.5", "--axes", "altitude"]) == 0
    printed = capsys.readouterr().out
    assert "altitude" in printed and "identified" in printed
    p = load_profile(out)
    alt = p.loops.altitude
    assert p.autopilot == "ardupilot" and p.mass_kg == 2.5 and not alt.assumed
    assert alt.K_eq == pytest.approx(9.80665 / 0.39, rel=1e-5)
    # the lag and the delay trade off at a controller's bandwidth: their sum is what is seen
    assert alt.T_p + alt.tau == pytest.approx(0.020, abs=0.0015)
    assert alt.T_p == pytest.approx(0.012, rel=0.25)
    assert abs(alt.T_1 - 4.0) < 0.4
    assert alt.controller is not None and alt.controller.accel is not None
    assert p.loops.yaw.assumed and p.loops.tilt.assumed
    assert p.motors.spin == (1, 1, -1, -1)  # ArduPilot's quad X table: nothing measured it
    text = out.read_text()
    assert "holdout_r2" in text and "MOT_THST_HOVER" in text and "not measured" in text
    assert main(["check", str(out)]) == 0


@pytest.mark.parametrize(("kind", "match"), [
    ("no-params", "no PARAM_VALUE"),
    ("no-servo", "SERVO_OUTPUT_RAW"),
    ("no-excitation", "altitude moved"),
    ("missing-gain", "PSC_VELZ_P"),
])
def test_identify_refuses_naming_why_and_writes_nothing(tmp_path: Path, kind: str, match: str,
                                                        capsys: pytest.CaptureFixture[str]) -> None:
    params = None if kind == "no-params" else dict(ARDU_PARAMS)
    if kind == "missing-gain":
        assert params is not None
        del params["PSC_VELZ_P"]
    log = tmp_path / "flight.tlog"
    _write_flight(log, params=params, servo=kind != "no-servo", motors_move=kind != "no-excitation",
                  seconds=30.0)
    out = tmp_path / "mine.yaml"
    assert main(["identify", str(log), "--out", str(out), "--mass-kg", "2.5"]) == 2
    assert match in capsys.readouterr().err
    assert not out.exists() and not (tmp_path / "mine.yaml.tmp").exists()


def test_a_poor_fit_is_refused_not_written(tmp_path: Path) -> None:
    log = tmp_path / "flight.tlog"
    _write_flight(log, params=ARDU_PARAMS, seconds=30.0)
    flight = load_flight(log)
    flight.a_up = flight.a_up + np.random.default_rng(0).normal(0.0, 3.0, flight.a_up.shape)
    with pytest.raises(IdentifyError, match="fits poorly"):
        identify(flight, mass_kg=2.0, axes=("altitude",))
    with pytest.raises(IdentifyError, match="moved"):
        identify(replace(flight, z_up=np.full_like(flight.z_up, 5.0)), mass_kg=2.0)


def test_the_yaw_loop_is_fitted_on_pid_tunings_output_aligned_to_the_motors(tmp_path: Path) -> None:
    log = tmp_path / "flight.tlog"
    _write_flight(log, params=ARDU_PARAMS, yaw_pid_lag_s=0.03)
    flight = load_flight(log)
    assert 3 in flight.pid_out
    result = identify(flight, mass_kg=2.5, axes=("altitude", "yaw"))
    yaw = result.loops["yaw"]
    assert yaw.fit is not None and yaw.fit.r2_holdout > 0.95, yaw.notes
    assert "PID_TUNING" in yaw.notes[0]
    assert yaw.loop.K_eq == pytest.approx(YAW_K_EQ, rel=0.05)  # no mixer assumed
    assert yaw.loop.T_p + yaw.loop.tau == pytest.approx(0.015, abs=0.003)
    assert abs(yaw.loop.T_1 - 0.5) < 0.05
    assert result.spin == tuple(int(v) for v in YAW_SPIN)  # measured, not the frame's table


# --------------------------------------------------------------------------------------------
# Real ArduPilot output, offline: a flight recorded from ArduCopter SITL (bench/identify_sitl.py)

DATA = Path(__file__).resolve().parent / "data"


def _shove_truth(path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(t s, z up) of the autopilot, and the SIM_SHOVE_Z it was set to over time, from a GCS-side
    recording: each PARAM_VALUE echo stamped with the autopilot's latest time_boot_ms, as the
    harness that set them stamped them."""
    from companion.tlog import read_tlog

    now, shove_t, shove_v, pos = 0, [], [], []
    duration = 0.0
    for rec in read_tlog(path):
        m = rec.received.message
        if isinstance(m, Attitude):
            now = m.time_boot_ms
        elif isinstance(m, LocalPositionNed) and rec.received.component_id == 1:
            pos.append((m.time_boot_ms / 1e3, -m.z))
        elif isinstance(m, ParamValue) and m.param_id == "SIM_SHOVE_Z":
            shove_t.append(now / 1e3)
            shove_v.append(m.param_value)
        elif isinstance(m, ParamValue) and m.param_id == "SIM_SHOVE_TIME" and m.param_value > 0:
            duration = m.param_value / 1e3
            start = now / 1e3
    p = np.array(sorted(set(pos)))
    t, v = np.array(shove_t), np.array(shove_v)
    keep = (t >= start) & (t < start + duration)
    return p[:, 0], p[:, 1], np.concatenate([[start], t[keep], [start + duration]]), \
        np.concatenate([[v[keep][0] if keep.any() else 0.0], v[keep], [0.0]])


def test_a_real_arducopter_flight_is_identified_and_predicts_a_shove_it_never_saw() -> None:
    flight = load_flight(DATA / "arducopter-sitl-quad-excitation.tlog")
    assert flight.flavour == "ardupilot" and flight.motors == 4 and flight.segments
    result = identify(flight, mass_kg=3.0)
    alt, yaw = result.loops["altitude"], result.loops["yaw"]
    assert alt.fit is not None and alt.fit.r2_holdout > 0.99
    assert yaw.fit is not None and yaw.fit.r2_holdout > 0.99 and "PID_TUNING" in yaw.notes[0]
    assert result.spin == (1, 1, -1, -1)  # ArduPilot's quad +: measured
    shipped = load_profile(AIRFRAMES / "arducopter-sitl-quad.yaml")  # what identify wrote from it
    assert alt.loop.K_eq == pytest.approx(shipped.loops.altitude.K_eq, rel=1e-4)
    assert alt.loop.T_p == pytest.approx(shipped.loops.altitude.T_p, rel=1e-3)
    # SITL's 15 N shove on the 3 kg quad, which no fit saw: the loop model's predicted e_z
    t_pos, z, times, values = _shove_truth(DATA / "arducopter-sitl-quad-shove-15n.tlog")
    assert 4.5 < values.max() < 5.5  # 15 N / 3 kg, a raised cosine's peak
    grid = np.arange(times[0] - 2.0, times[-1] + 4.0, 1.0 / RATE)
    idx = np.searchsorted(times, grid, side="right") - 1
    accel_down = np.where((idx >= 0) & (grid < times[-1]), values[np.clip(idx, 0, None)], 0.0)
    e_meas = float(np.mean(z[(t_pos > times[0] - 2.0) & (t_pos < times[0])])) - np.interp(grid, t_pos, z)
    e_pred = error_response(alt.loop, grid, -accel_down)
    r2 = 1.0 - np.sum((e_meas - e_pred) ** 2) / np.sum((e_meas - e_meas.mean()) ** 2)
    assert e_meas.max() > 0.1 and r2 > 0.95, r2
