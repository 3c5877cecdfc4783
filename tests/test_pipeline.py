"""The feature pipeline over a link's worth of messages: binding, hover latch, gaps, reboots."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from companion.messages import Attitude, Heartbeat, HighresImu, LocalPositionNed, Received
from companion.pipeline import FeaturePipeline, concat
from companion.profile import load_profile
from companion.tid import TidTransform

BASE = load_profile(Path(__file__).resolve().parent.parent / "airframes" / "qdrone-base.yaml")


def hover(t0: float, t1: float, z: float = -1.5, sysid: int = 1) -> list[Received]:
    out = []
    for k in range(round(t0 * 250), round(t1 * 250)):
        t = k / 250
        out.append(Received(sysid, 1, Attitude(round(t * 1000), 0.0, 0.0, 0.2, 0.0, 0.0, 0.0)))
        out.append(Received(sysid, 1, HighresImu(round(t * 1e6), 0.0, 0.0, -9.80665, 0, 0, 0)))
        if k % 5 == 0:
            out.append(Received(sysid, 1, LocalPositionNed(round(t * 1000), 0.0, 0.0, z, 0, 0, 0)))
    return out


def run(records: list[Received]) -> tuple[FeaturePipeline, np.ndarray, np.ndarray]:
    p = FeaturePipeline(BASE, BASE)
    fb = concat(p.run(records))
    return p, fb.time_us / 1e6, fb.physical["e_z"]


def test_hover_latch_survives_a_gap_but_not_a_reboot() -> None:
    hb = [Received(1, 1, Heartbeat(2, 12, 129, 0, 4))]
    # a gap, a reboot, then another gap on the new clock
    recs = hb + hover(10, 14) + hover(14.5, 17) + hover(1.0, 5.0, z=-3.0) + hover(5.5, 7.0, z=-3.0)
    p, t, ez = run(recs)
    assert p.aligner.stats.gaps >= 2 and p.aligner.stats.reboots == 1
    before_gap = (t > 12.1) & (t < 14)
    after_gap = (t > 14.5) & (t < 17)
    assert np.all(np.isfinite(ez[before_gap])) and np.allclose(ez[before_gap], 0.0)
    assert np.all(np.isfinite(ez[after_gap]))  # the latched reference is kept across a gap
    rebooted = t < 5.0
    assert np.all(np.isfinite(ez[(t > 5.5) & (t < 7.0)]))  # a gap after the reboot keeps it too
    # after the reboot the old reference (−1.5 m) must not be used against the new −3 m hover
    assert np.all(np.isnan(ez[rebooted & (t < 2.9)]))
    assert np.allclose(ez[rebooted & (t > 3.1)], 0.0)


def test_only_the_bound_autopilot_is_used() -> None:
    hb = [Received(255, 190, Heartbeat(6, 8, 0, 0, 4)), Received(1, 1, Heartbeat(2, 12, 129, 0, 4))]
    spoof = hover(10, 14, z=-9.0, sysid=7)
    recs = hb + [r for pair in zip(hover(10, 14), spoof, strict=False) for r in pair]
    p, _, ez = run(recs)
    assert p.binding.system_id == 1 and p.binding.ignored == len(spoof)
    assert np.nanmax(np.abs(ez)) < 1e-9 and math.isclose(p.hover.refs.z_ned, -1.5)


def test_hover_needs_the_settle_time_without_a_gap_in_it() -> None:
    hb = [Received(1, 1, Heartbeat(2, 12, 129, 0, 4))]
    # 1.5 s of hover, a 0.5 s outage, then hover again: the 2 s settle time restarts after it
    p, _, _ = run(hb + hover(10, 11.5) + hover(12.0, 16))
    assert p.hover.declared_at_us is not None
    assert p.hover.declared_at_us / 1e6 >= 12.0 + BASE.safety.hover_settle_s - 0.01


def test_yaw_out_reference_stays_unknown_without_servo_outputs() -> None:
    p, _, _ = run([Received(1, 1, Heartbeat(2, 12, 129, 0, 4)), *hover(10, 13)])
    assert p.hover.hovering and math.isnan(p.hover.refs.yaw_out)


@pytest.mark.parametrize(("realisation", "within"), [("deviation", 0.15), ("vertical", 0.5)])
def test_acc_norm_noise_floor_is_not_scaled_by_the_transform(realisation: str, within: float) -> None:
    # the deviation realisation keeps the hover mean of ‖a‖ exactly; the vertical one leaves the
    # vertical component above VIBRATION_HZ as measured and maps the band below it: this white
    # noise has a sixth of its power there, so its floor moves a third, never by the DC gain
    hexa = load_profile(Path(__file__).resolve().parent.parent / "airframes" / "f550-hexa.yaml")
    rng = np.random.default_rng(0)
    recs = [Received(1, 1, Heartbeat(2, 3, 129, 0, 4))]
    for r in hover(10, 16):
        m = r.message
        if isinstance(m, HighresImu):  # vibration: the rectified ‖a‖ has a non-zero mean at rest
            m = HighresImu(m.time_usec, *(rng.normal(0, 0.3, 2)), -9.80665 + rng.normal(0, 0.7),
                           0.0, 0.0, 0.0)
        recs.append(Received(1, 1, m))
    p = FeaturePipeline(hexa, BASE)
    p.transform = TidTransform(hexa, BASE, norm_realisation=realisation)  # type: ignore[arg-type]
    fb = concat(p.run(recs))
    ok = np.isfinite(fb.tid["acc_norm"])
    assert ok.sum() > 2000 and p.transform.ratios["acc_norm"].dc_gain > 2.5
    floor, tid_floor = np.median(fb.physical["acc_norm"][ok]), np.median(fb.tid["acc_norm"][ok])
    assert floor > 0.3 and abs(tid_floor - floor) < within * floor  # not 2.7 × the floor


def test_a_vertical_pulls_acc_norm_maps_as_the_error_it_comes_from() -> None:
    """Purely vertical motion: ‖a‖ = |ë|. The TID is linear, so the mapped ‖a‖ must be the
    magnitude of the mapped error's second derivative (in the band below VIBRATION_HZ); the
    deviation realisation, which filters the rectified |ë|, is not."""
    hexa = load_profile(Path(__file__).resolve().parent.parent / "airframes" / "f550-hexa.yaml")
    fs = 1000.0
    t = np.arange(0.0, 6.0, 1.0 / fs)
    e = 0.1 * np.exp(-(((t - 2.5) / 0.4) ** 2))  # a pull of ~1 s
    acc = np.gradient(np.gradient(e, 1.0 / fs), 1.0 / fs)
    errors = {}
    for realisation in ("vertical", "deviation"):
        tr = TidTransform(hexa, BASE, norm_realisation=realisation)  # type: ignore[arg-type]
        tr.restart("e_z", [0.0])
        want = np.abs(np.gradient(np.gradient(tr.run("e_z", e[:, None]), 1.0 / fs), 1.0 / fs))
        tr.restart("acc_norm", [0.0, 0.0])
        vertical = tr.is_vertical("acc_norm")
        cols = np.column_stack([np.abs(acc), acc]) if vertical else np.abs(acc)[:, None]
        got = tr.run("acc_norm", cols)
        inside = (t > 1.0) & (t < 4.5)
        rms = np.sqrt(np.mean((got - want)[inside] ** 2)) / np.sqrt(np.mean(want[inside] ** 2))
        errors[realisation] = float(rms)
    assert errors["vertical"] < 0.05 and errors["vertical"] < errors["deviation"] / 2, errors
