"""Frames and features against hand-computed cases."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from companion.features import JOLT_S, HoverLatch, References, compute, yaw_output
from companion.frames import (
    GRAVITY,
    inertial_acceleration_ned,
    rotation_ned_from_frd,
    tilt,
    vertical_features,
)
from companion.profile import load_profile
from companion.resample import STREAM_FIELDS, AlignedBatch

BASE = load_profile(Path(__file__).resolve().parent.parent / "airframes" / "qdrone-base.yaml")


def batch(n: int = 5, **values: float) -> AlignedBatch:
    fields = {name: np.full(n, 0.0) for s in STREAM_FIELDS for name in STREAM_FIELDS[s]}
    fields["zacc"][:] = -GRAVITY
    for s in ("target",):
        for name in STREAM_FIELDS[s]:
            fields[name][:] = np.nan
    for i in range(1, 17):
        fields[f"servo{i}"][:] = 1500.0
    for k, v in values.items():
        fields[k] = np.full(n, v)
    return AlignedBatch(np.arange(n) * 1000.0, fields, True)


def test_level_hover_has_no_acceleration_and_no_tilt() -> None:
    f = compute(batch(z=-1.5), References(z_ned=-1.5, yaw=0.0, yaw_out=0.0), BASE.motors)
    assert np.allclose(f["acc_norm"], 0.0, atol=1e-12)
    assert np.allclose(f["tilt"], 0.0)
    assert np.allclose(f["e_z"], 0.0)
    assert np.allclose(f["yaw_out"], 0.0)


def test_known_tilt_gives_its_eta() -> None:
    # pitched 10° and yawed 70°: the tilt is 10° whatever the yaw
    assert tilt(0.0, math.radians(10)) == pytest.approx(math.radians(10))
    # roll 20° then pitch 30°: cos η = cos φ cos θ
    eta = tilt(math.radians(20), math.radians(30))
    assert eta == pytest.approx(math.acos(math.cos(math.radians(20)) * math.cos(math.radians(30))))
    # the same η from R's third column as the paper writes it
    r = rotation_ned_from_frd(math.radians(20), math.radians(30), 1.2)
    assert eta == pytest.approx(math.atan2(math.hypot(r[0, 2], r[1, 2]), r[2, 2]))


def test_tilted_hover_at_rest_has_no_acceleration() -> None:
    # at rest while tilted the accelerometer reads gravity rotated into the body
    roll, pitch = math.radians(8), math.radians(-5)
    g_body = rotation_ned_from_frd(roll, pitch, 0.4).T @ np.array([0, 0, -GRAVITY])
    a = inertial_acceleration_ned(*g_body, roll, pitch, 0.4)
    assert np.allclose(a, 0.0, atol=1e-12)
    f = compute(batch(roll=roll, pitch=pitch, yaw=0.4, xacc=g_body[0], yacc=g_body[1],
                      zacc=g_body[2]), References(z_ned=0.0, yaw=0.4, yaw_out=0.0), BASE.motors)
    assert np.allclose(f["acc_norm"], 0.0, atol=1e-12)
    assert np.allclose(f["tilt"], math.acos(math.cos(roll) * math.cos(pitch)))


def test_the_yaw_free_vertical_features_are_the_rotation_matrix_ones() -> None:
    """a_d, ‖a‖ and η from roll and pitch alone (what a pull computes) are the down component
    and the length of a = R f + g and the tilt, for any attitude (yaw included) and force."""
    rng = np.random.default_rng(11)
    n = 2000
    roll, yaw = rng.uniform(-math.pi, math.pi, (2, n))
    pitch = rng.uniform(-math.pi / 2, math.pi / 2, n)
    f = rng.normal(0.0, 15.0, (3, n))
    a = inertial_acceleration_ned(*f, roll, pitch, yaw)
    a_d, norm, eta = vertical_features(*f, roll, pitch)
    assert np.allclose(a_d, a[:, 2], rtol=0, atol=1e-12)
    assert np.allclose(norm, np.linalg.norm(a, axis=1), rtol=0, atol=1e-12)
    assert np.allclose(eta, tilt(roll, pitch), rtol=0, atol=1e-12)


def test_pure_vertical_acceleration_gives_its_norm() -> None:
    # pulled down at 2 m/s² while level: specific force z = a_down − g = 2 − 9.81
    f = compute(batch(zacc=2.0 - GRAVITY, z=-1.2), References(z_ned=-1.5, yaw=0.0, yaw_out=0.0),
                BASE.motors)
    assert np.allclose(f["acc_norm"], 2.0)
    assert np.allclose(f["e_z_acc"], 2.0)  # ë_z = a_down: e_z = z_ref − z (up) grows when pulled
    assert np.allclose(f["e_z"], 0.3)  # 30 cm below the reference (NED z larger)


def test_target_overrides_latched_reference() -> None:
    f = compute(batch(z=-1.0, target_z=-1.2, target_vz=0.1, vz=0.3),
                References(z_ned=-5.0, yaw=0.0, yaw_out=0.0), BASE.motors)
    assert np.allclose(f["e_z"], 0.2)
    assert np.allclose(f["e_z_rate"], 0.2)


def test_a_placeholder_target_far_from_the_vehicle_is_not_the_reference() -> None:
    # ArduCopter after a GUIDED take-off: the target (0, 0, 0) marked valid, the drone hovering 5 m up
    f = compute(batch(z=-4.9, target_z=0.0), References(z_ned=-5.0, yaw=0.0, yaw_out=0.0), BASE.motors)
    assert np.allclose(f["e_z"], 0.1)  # from the latched hover, not −4.9 m
    f = compute(batch(z=-4.9, target_z=-5.1), References(z_ned=-5.0, yaw=0.0, yaw_out=0.0), BASE.motors)
    assert np.allclose(f["e_z"], 0.2)  # a real target nearby still wins


def test_yaw_output_follows_spin_directions() -> None:
    b = batch(servo1=1600.0, servo4=1600.0, servo2=1400.0, servo3=1400.0)
    # QDrone: (m1 + m4) − (m2 + m3) with m = (pwm − 1000)/1000
    assert np.allclose(yaw_output(b, BASE.motors), (0.6 + 0.6) - (0.4 + 0.4))


def test_yaw_is_relative_to_hover_and_wrapped() -> None:
    f = compute(batch(yaw=3.1), References(z_ned=0.0, yaw=-3.1, yaw_out=0.0), BASE.motors)
    assert np.allclose(f["yaw"], 6.2 - 2 * math.pi)


def test_hover_latch_declares_after_settle_time_and_latches_mean_altitude() -> None:
    rate = 1000.0
    latch = HoverLatch(BASE.safety, BASE.motors, rate)
    n = int(BASE.safety.hover_settle_s * rate)
    moving = batch(n=500, vz=1.0, z=-0.5)
    assert latch.update(moving) is None and not latch.hovering
    still = batch(n=n + 300, z=-1.5, yaw=0.25)
    i = latch.update(still)
    assert i == n - 1 + round(JOLT_S * rate) and latch.hovering  # the stop from 1 m/s: a jolt
    assert latch.refs.z_ned == pytest.approx(-1.5) and latch.refs.yaw == pytest.approx(0.25)


def test_a_moved_position_target_is_a_commanded_move_and_a_still_one_is_not() -> None:
    """Hover declared with ArduCopter's (0, 0, 0) placeholder target: the same target after is
    no move, nor a target within 5 cm of it (the service's own hold at the onset); a ground
    station's go-to 1.5 m down is, from its first sample; a target that first comes after the
    declaration is the one compared with from then on."""
    rate = 1000.0
    n = int(BASE.safety.hover_settle_s * rate)
    latch = HoverLatch(BASE.safety, BASE.motors, rate)
    assert latch.commanded(batch(z=-5.0, target_z=-3.5)) is None  # not hovering: nothing to drop
    latch.update(batch(n=n, z=-5.0, target_x=0.0, target_y=0.0, target_z=0.0))
    assert latch.hovering
    assert latch.commanded(batch(n=50, z=-4.9, target_x=0.0, target_y=0.0, target_z=0.0)) is None
    assert latch.commanded(batch(n=50, z=-4.9, target_x=0.03, target_y=-0.04, target_z=0.0)) is None
    go = batch(n=50, z=-5.0, target_x=0.0, target_y=0.0, target_z=0.0)
    go.fields["target_z"][20:] = -3.5
    assert latch.commanded(go) == 20
    late = HoverLatch(BASE.safety, BASE.motors, rate)  # no target stream when hover was declared
    late.update(batch(n=n, z=-5.0))
    assert late.commanded(batch(n=50, z=-5.0)) is None
    assert late.commanded(batch(n=50, z=-5.0, target_x=1.0, target_y=2.0, target_z=-5.0)) is None
    assert late.commanded(batch(n=50, z=-5.0, target_x=1.0, target_y=2.2, target_z=-5.0)) == 0
    late.reset()
    assert not late.hovering and late.commanded(batch(n=50, target_x=9.0, target_y=9.0, target_z=9.0)) is None


def test_hover_is_not_declared_while_the_vehicle_creeps_into_its_target() -> None:
    """Slow and level, but 30 cm under its streamed target (the end of a commanded climb): no
    hover; within 15 cm of it: hover. A placeholder target metres away constrains nothing."""
    rate = 1000.0
    n = int(BASE.safety.hover_settle_s * rate)
    latch = HoverLatch(BASE.safety, BASE.motors, rate)
    latch.update(batch(n=2 * n, z=-4.7, vz=-0.1, target_x=0.0, target_y=0.0, target_z=-5.0))
    assert not latch.hovering
    at = latch.update(batch(n=2 * n, z=-4.9, target_x=0.0, target_y=0.0, target_z=-5.0))
    assert at is not None and latch.refs.z_ned == pytest.approx(-4.9)  # the creep's samples gone
    placeholder = HoverLatch(BASE.safety, BASE.motors, rate)
    assert placeholder.update(batch(n=n, z=-4.7, target_x=0.0, target_y=0.0, target_z=0.0)) == n - 1


def test_a_gps_hover_whose_speed_estimate_wanders_is_a_hover_and_a_slow_flight_is_not() -> None:
    """The speed's mean over the settle time is judged, not each sample: a still vehicle whose
    velocity estimate wanders over the limit in a third of its samples (as PX4 SITL's GPS hover
    does) is hovering; one flying along at 0.4 m/s, under 3x the limit at every sample, is not;
    one knock over 3x the limit starts the settle time again."""
    rate = 100.0
    n = int(BASE.safety.hover_settle_s * rate)
    limit = BASE.safety.max_speed_m_s
    wander = batch(n=n, z=-5.0)
    wander.fields["vx"][:] = np.where(np.arange(n) % 3 == 0, 1.5 * limit, 0.5 * limit)
    latch = HoverLatch(BASE.safety, BASE.motors, rate)
    assert latch.update(wander) == n - 1
    flying = HoverLatch(BASE.safety, BASE.motors, rate)
    assert flying.update(batch(n=3 * n, z=-5.0, vx=0.4)) is None and not flying.hovering
    knocked = HoverLatch(BASE.safety, BASE.motors, rate)
    still = batch(n=n + 100, z=-5.0)
    still.fields["vx"][40] = 3.5 * limit
    assert knocked.update(still) == 40 + round(JOLT_S * rate) + n  # the knock leaves the lag


def test_a_jolt_in_the_velocity_starts_the_settle_time_again_and_a_slow_wander_does_not() -> None:
    """A knock jolts the velocity by more than the speed limit within JOLT_S, though its speed
    stays under 3x the limit and the window's mean under it: the latch starts again once the
    jolt has left the JOLT_S lag. A wander as large, but over seconds, is no jolt."""
    rate = 100.0
    n = int(BASE.safety.hover_settle_s * rate)
    lag = round(JOLT_S * rate)
    limit = BASE.safety.max_speed_m_s
    jolted = batch(n=2 * n, z=-5.0)
    jolted.fields["vx"][40:45] = 1.3 * limit
    latch = HoverLatch(BASE.safety, BASE.motors, rate)
    assert latch.update(jolted) == 44 + lag + n
    wander = batch(n=n, z=-5.0)
    wander.fields["vx"][:] = 1.8 * limit * np.sin(np.linspace(0.0, math.pi, n))
    assert HoverLatch(BASE.safety, BASE.motors, rate).update(wander) is None  # its mean is over
    wander.fields["vx"][:] = 0.6 * limit * np.sin(np.linspace(0.0, 2 * math.pi, n)) ** 2
    assert HoverLatch(BASE.safety, BASE.motors, rate).update(wander) == n - 1
    half = HoverLatch(BASE.safety, BASE.motors, rate)  # the lag is kept from batch to batch
    assert half.update(batch(n=lag, z=-5.0)) is None
    step = batch(n=n, z=-5.0, vx=1.3 * limit)
    assert half.update(step) is None


def test_the_accelerometer_bias_latched_is_not_the_tail_of_a_move() -> None:
    """A window still decelerating at 0.1 m/s² (vz from 0.1 to −0.1 m/s over 2 s, within a cm
    of its height: slow and settled as far as speed and altitude tell) with an accelerometer
    bias of 0.02 m/s²: the reference is the bias, not the 0.12 m/s² the accelerometer reads."""
    rate = 1000.0
    n = int(BASE.safety.hover_settle_s * rate)
    b = batch(n=n, z=-5.0)
    t = np.arange(n) / rate
    decel, bias = -0.1, 0.02
    b.fields["vz"][:] = 0.1 + decel * t
    b.fields["zacc"][:] = -GRAVITY + decel + bias  # level: FRD z is down, a_d = f_z + g
    latch = HoverLatch(BASE.safety, BASE.motors, rate)
    assert latch.update(b) == n - 1
    assert latch.refs.e_z_acc == pytest.approx(bias, abs=1e-3)


def test_a_servo_stream_that_starts_late_still_gives_the_yaw_output_reference() -> None:
    rate = 1000.0
    n = int(BASE.safety.hover_settle_s * rate)
    b = batch(n=n, z=-1.5, servo1=1600.0, servo4=1600.0)  # motors 1 and 4 spin one way
    for i in range(1, 5):
        b.fields[f"servo{i}"][:20] = np.nan  # the first SERVO_OUTPUT_RAW comes 20 ms late
    latch = HoverLatch(BASE.safety, BASE.motors, rate)
    assert latch.update(b) == n - 1
    assert latch.refs.yaw_out == pytest.approx(0.2)
    # no servo stream at all: the reference stays unknown, never absolute
    none = batch(n=n, z=-1.5)
    for i in range(1, 17):
        none.fields[f"servo{i}"][:] = np.nan
    latch = HoverLatch(BASE.safety, BASE.motors, rate)
    latch.update(none)
    assert math.isnan(latch.refs.yaw_out)


def test_any_subset_of_the_features_is_computed_as_the_whole_set_computes_it() -> None:
    """The live path asks only for what its models read: each feature is then the same array,
    to the bit, as when every feature is computed."""
    rng = np.random.default_rng(5)
    b = batch(40)
    for name in b.fields:
        if not name.startswith("target"):
            b.fields[name] = b.fields[name] + rng.normal(0.0, 0.3, 40)
    b.fields["target_z"][::3] = -1.4
    refs = References(z_ned=-1.5, yaw=0.2, yaw_out=0.01, acc_norm=0.1)
    whole = compute(b, refs, BASE.motors)
    names = list(whole)
    for _ in range(30):
        subset = [n for n in names if rng.random() < 0.3]
        got = compute(b, refs, BASE.motors, subset)
        assert list(got) == [n for n in names if n in subset]
        for n in subset:
            assert np.array_equal(got[n], whole[n], equal_nan=True), n
    with pytest.raises(ValueError, match="unknown features \\['ez'\\]"):
        compute(b, refs, BASE.motors, ["e_z", "ez"])
