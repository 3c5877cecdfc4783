"""The aligner: interpolation on the autopilot clock and each defined outcome."""

from __future__ import annotations

import math

import numpy as np

from companion.messages import Attitude, HighresImu, LocalPositionNed, Message, ServoOutputRaw
from companion.resample import AlignedBatch, Aligner, AlignerConfig


def ramp(t_s: float) -> float:
    return 0.1 + 0.5 * t_s


def streams(t0: float = 10.0, t1: float = 12.0, yaw=ramp) -> list[tuple[float, Message]]:
    """ATTITUDE 250 Hz, LOCAL_POSITION_NED 50 Hz, HIGHRES_IMU 250 Hz, servo 50 Hz, linear in t."""
    out: list[tuple[float, Message]] = []
    for k in range(int(t0 * 250), int(t1 * 250)):
        t = k / 250
        out.append((t, Attitude(round(t * 1000), ramp(t), -ramp(t), yaw(t), 0.0, 0.0, 0.0)))
        out.append((t + 0.0001, HighresImu(round(t * 1e6), ramp(t), 0.0, -9.8, 0.0, 0.0, 0.0)))
    for k in range(int(t0 * 50), int(t1 * 50)):
        t = k / 50
        out.append((t + 0.0002, LocalPositionNed(round(t * 1000), 0.0, 0.0, -ramp(t), 0.0, 0.0, 0.5)))
        out.append((t + 0.0003, ServoOutputRaw(round(t * 1e6), 0, (1000 + k % 1000,) + (0,) * 15)))
    out.sort(key=lambda x: x[0])
    return out


def run(msgs: list[Message], config: AlignerConfig | None = None) -> tuple[Aligner, list[AlignedBatch]]:
    a = Aligner(config)
    return a, a.align_all(msgs, every=7)


def joined(batches: list[AlignedBatch], name: str) -> np.ndarray:
    return np.concatenate([b.fields[name] for b in batches])


def test_linear_signals_are_interpolated_exactly_on_the_tid_clock() -> None:
    a, batches = run([m for _, m in streams()])
    t = np.concatenate([b.time_us for b in batches]) / 1e6
    assert np.allclose(np.diff(t), 1e-3)
    assert t[0] >= 10.0 and t[-1] <= 12.0 and len(t) > 1900
    assert np.allclose(joined(batches, "roll"), ramp(t), atol=1e-9)
    assert np.allclose(joined(batches, "z"), -ramp(t), atol=1e-9)
    assert np.allclose(joined(batches, "xacc"), ramp(t), atol=1e-9)
    assert a.stats.duplicate == a.stats.late == a.stats.gaps == 0
    assert batches[0].segment_start and not any(b.segment_start for b in batches[1:])


def test_rate_is_configurable() -> None:
    _, batches = run([m for _, m in streams()], AlignerConfig(rate_hz=200.0))
    t = np.concatenate([b.time_us for b in batches])
    assert np.allclose(np.diff(t), 5000.0)


def test_duplicates_and_reordering_do_not_change_the_output() -> None:
    msgs = [m for _, m in streams()]
    _, ref = run(msgs)
    rng = np.random.default_rng(1)
    noisy = list(msgs)
    for i in rng.choice(len(noisy) - 1, 40, replace=False):
        noisy.insert(int(i), noisy[int(i)])  # duplicates
    att = [i for i, m in enumerate(noisy) if isinstance(m, Attitude)]
    for i, j in zip(att[3::29], att[4::29], strict=False):  # two ATTITUDEs swapped on the link
        noisy[i], noisy[j] = noisy[j], noisy[i]
    a, got = run(noisy)
    assert a.stats.duplicate >= 40
    assert a.stats.reordered > 0
    assert np.allclose(joined(got, "roll"), joined(ref, "roll"))
    assert np.allclose(joined(got, "z"), joined(ref, "z"))


def test_a_gap_in_one_stream_splits_the_segment_and_is_reported() -> None:
    msgs = [m for _, m in streams(10, 14) if not (isinstance(m, LocalPositionNed)
                                               and 11.0 < m.time_boot_ms / 1000 < 11.5)]
    a, batches = run(msgs)
    t = np.concatenate([b.time_us for b in batches]) / 1e6
    assert not np.any((t > 11.0) & (t < 11.48))  # no tick invented inside the gap
    assert a.stats.gaps == 1 and a.events[0].kind == "gap" and a.events[0].stream == "position"
    starts = [b.time_us[0] / 1e6 for b in batches if b.segment_start]
    assert len(starts) == 2 and 11.48 <= starts[1] <= 11.5


def test_an_outage_is_reported_once_however_often_the_aligner_is_pulled() -> None:
    """The live service pulls after any datagram: a pull that comes back from an IMU outage
    before the slower position stream has caught up must not report the same gap again."""
    msgs = [m for _, m in streams(10, 14) if not (isinstance(m, HighresImu)
                                               and 11.0 < m.time_usec / 1e6 < 11.5)]
    for every in (1, 3, 7):
        a = Aligner()
        a.align_all(msgs, every=every)
        gaps = [e for e in a.events if e.kind == "gap"]
        assert a.stats.gaps == 1 and len(gaps) == 1 and gaps[0].stream == "imu", every


def test_a_stopped_stream_holds_the_clock() -> None:
    msgs = [m for _, m in streams(10, 12) if not (isinstance(m, HighresImu) and m.time_usec > 11e6)]
    _, batches = run(msgs)
    t = np.concatenate([b.time_us for b in batches]) / 1e6
    assert t[-1] <= 11.0 + 1e-9  # nothing past the last IMU sample is made up


def test_reboot_restarts_on_the_new_clock() -> None:
    before = [m for _, m in streams(30, 31)]
    after = [m for _, m in streams(0.5, 2.0)]
    a, batches = run(before + after)
    assert a.stats.reboots == 1 and any(e.kind == "reboot" for e in a.events)
    t = np.concatenate([b.time_us for b in batches]) / 1e6
    assert t.max() <= 31 and np.any(t < 2.0)
    post = [b for b in batches if b.time_us[0] < 5e6]
    assert post[0].segment_start
    assert np.allclose(joined(post, "roll"), ramp(np.concatenate([b.time_us for b in post]) / 1e6))


def test_a_single_corrupt_old_timestamp_is_not_a_reboot() -> None:
    msgs = [m for _, m in streams(20, 22)]
    msgs.insert(300, Attitude(1000, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0))
    a, batches = run(msgs)
    assert a.stats.reboots == 0
    t = np.concatenate([b.time_us for b in batches]) / 1e6
    assert np.allclose(joined(batches, "roll"), ramp(t))


def test_yaw_is_interpolated_across_the_wrap() -> None:
    def yaw(t: float) -> float:
        return (math.pi - 0.01 + 0.2 * (t - 10) + math.pi) % (2 * math.pi) - math.pi

    _, batches = run([m for _, m in streams(10, 11, yaw=yaw)])
    t = np.concatenate([b.time_us for b in batches]) / 1e6
    got = joined(batches, "yaw")
    want = np.array([yaw(x) for x in t])
    assert np.max(np.abs((got - want + math.pi) % (2 * math.pi) - math.pi)) < 1e-9


def test_optional_stream_is_held_and_goes_stale() -> None:
    msgs = [m for _, m in streams(10, 13) if not (isinstance(m, ServoOutputRaw)
                                               and m.time_usec > 11e6)]
    _, batches = run(msgs)
    t = np.concatenate([b.time_us for b in batches]) / 1e6
    s = joined(batches, "servo1")
    assert np.all(np.isfinite(s[t < 12.0]))
    assert np.all(np.isnan(s[t > 12.01]))


def test_non_finite_samples_are_dropped_and_counted() -> None:
    msgs = [m for _, m in streams(10, 11)]
    msgs.insert(100, Attitude(10_401, math.nan, 0.0, 0.0, 0.0, 0.0, 0.0))
    a, batches = run(msgs)
    assert a.stats.non_finite == 1
    assert all(np.all(np.isfinite(b.fields["roll"])) for b in batches)


def test_servo_time_usec_wrap_is_unwrapped() -> None:
    t0 = (2**32 - 500_000) / 1e6  # half a second before SERVO_OUTPUT_RAW's 32-bit clock wraps
    msgs = []
    for _, m in streams(t0, t0 + 1.5):
        if isinstance(m, ServoOutputRaw):
            m = ServoOutputRaw(m.time_usec % 2**32, 0, m.servo)
        msgs.append(m)
    a, batches = run(msgs)
    t = np.concatenate([b.time_us for b in batches]) / 1e6
    s = joined(batches, "servo1")
    assert a.stats.late == 0 and np.all(np.isfinite(s[t > t0 + 0.05]))


def test_a_reordered_sample_into_a_full_buffer_is_kept_without_crashing() -> None:
    a = Aligner(AlignerConfig(buffer=16))
    for k in range(40):  # attitude only: the clock cannot advance, the buffer fills
        a.push(Attitude(10_000 + 4 * k, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0))
    a.push(Attitude(10_000 + 4 * 40 + 4, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0))
    a.push(Attitude(10_000 + 4 * 40, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0))  # swapped on the link
    assert a.stats.reordered == 1 and a.stats.overflow > 0


def test_servo_clock_already_wrapped_when_the_link_starts() -> None:
    t0 = (2**32 + 600e6) / 1e6  # joined 10 minutes after SERVO_OUTPUT_RAW's clock wrapped
    msgs = []
    for _, m in streams(t0, t0 + 1.0):
        if isinstance(m, ServoOutputRaw):
            m = ServoOutputRaw(m.time_usec % 2**32, 0, m.servo)
        msgs.append(m)
    _, batches = run(msgs)
    assert np.mean(np.isfinite(joined(batches, "servo1"))) > 0.95


def test_a_long_outage_is_skipped_without_building_its_ticks() -> None:
    import tracemalloc

    a = Aligner()
    for m in [m for _, m in streams(10, 11)]:
        a.push(m)
    first = a.pull()
    tracemalloc.start()
    for m in [m for _, m in streams(3610, 3611)]:  # an hour later, same boot clock
        a.push(m)
    after = a.pull()
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    assert peak < 50e6  # an hour of 1 kHz ticks × 30 fields would be ~1.4 GB
    assert first and after and after[0].segment_start
    assert a.stats.gaps == 1  # one outage, one report, whichever streams saw it
    t = np.concatenate([b.time_us for b in after]) / 1e6
    assert t.min() >= 3610 - 1e-6


def test_streams_on_different_clocks_are_reported_not_silently_empty() -> None:
    epoch = 1_700_000_000_000_000
    msgs = []
    for _, m in streams(10, 11):
        if isinstance(m, HighresImu):  # HIGHRES_IMU stamped in UNIX time, the others since boot
            m = HighresImu(epoch + m.time_usec, m.xacc, m.yacc, m.zacc, m.xgyro, m.ygyro, m.zgyro)
        msgs.append(m)
    a, batches = run(msgs)
    assert batches == [] and a.stats.clock_mismatch == 1
    assert any(e.kind == "clock" and "disagree" in e.detail for e in a.events)


def test_the_unwrap_is_numpys_to_the_bit_and_the_usable_ticks_follow_the_gap_rule() -> None:
    """The aligner's own unwrap (a tenth of np.unwrap's cost on a pull's short columns) gives
    np.unwrap's values exactly, across ±π and on it; a tick is usable at a sample, or between
    two samples at most max_gap apart, and the shortcut for a stream without a gap (None: every
    tick) says so only where it is true."""
    from companion.resample import _np_interp, _unwrap, _usable

    rng = np.random.default_rng(7)
    shortcuts = 0
    for trial in range(300):
        n = int(rng.integers(1, 40))
        longest = 3000.0 if trial % 3 else 2000.0  # a third of the streams without a gap
        xp = np.cumsum(rng.uniform(1.0, longest, n)) + rng.uniform(0, 1e9)
        fp = rng.normal(0.0, 3.0, (n, 6))
        fp[:, 0] = np.cumsum(rng.normal(0.0, 2.5, n))  # big steps: many wraps
        if trial % 5 == 0 and n > 1:
            fp[1, 1] = fp[0, 1] + np.pi  # a step of exactly π, both ways
            fp[1, 2] = fp[0, 2] - np.pi
        lo_x = xp[0] - 500 if trial % 2 else xp[0]  # half the trials start at the oldest sample
        x = np.sort(np.concatenate([rng.uniform(lo_x, xp[-1] + 500, 30), xp[rng.integers(0, n, 5)]]))
        assert np.array_equal(_unwrap(fp[:, :3]), np.unwrap(fp[:, :3], axis=0)), trial
        assert np.array_equal(_np_interp(x, xp, fp[:, 1]), np.interp(x, xp, fp[:, 1])), trial
        left = np.searchsorted(xp, x, side="left")
        hi, lo = np.minimum(left, n - 1), np.maximum(left - 1, 0)
        want = (xp[hi] == x) | ((left > 0) & (xp[hi] - xp[lo] <= 2000.0))
        inside = x <= xp[-1]  # the aligner never asks beyond the newest sample
        gap_free = n == 1 or bool(np.diff(xp).max() <= 2000.0)
        for free in {False, gap_free}:
            ok = _usable(x, xp, 2000.0, free)
            if ok is None:
                shortcuts += 1
                assert free and want[inside].all(), trial
            else:
                assert np.array_equal(ok[inside], want[inside]), trial
    assert shortcuts > 10  # the shortcut was taken, and checked
