"""The autopilots' cascade controllers in the loop model, the profile and the TID: each
transfer function against its hand-derived value at s = 0, at high frequency and in between."""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from companion.errors import ProfileError
from companion.loopmodel import Cascade, Pid, impedance
from companion.profile import Loop, load_profile, parse_profile
from companion.tid import FEATURES, LEAK_RAD_S, VARIANTS, TidTransform, controller_ratio, loop_ratio

AIRFRAMES = Path(__file__).resolve().parent.parent / "airframes"
BASE = load_profile(AIRFRAMES / "qdrone-base.yaml")

# ArduCopter's default altitude cascade (PSC_POSZ_P 1, PSC_VELZ_P 5 FLTE 5, PSC_ACCZ_P 0.5 I 1
# FLTE 20, INS_ACCEL_FILTER 20, throttle × 0.001 per cm/s², the 2 Hz throttle filter)
ARDU_Z = Cascade(outer_p=1.0, rate=Pid(P=5.0, error_hz=5.0, d_hz=5.0),
                 accel=Pid(P=0.5, I=1.0, error_hz=20.0), accel_feedback_hz=20.0, scale=0.1,
                 output_hz=2.0)


def _loop(c: Cascade, mass: float, K_eq: float = 25.0, T_p: float = 0.01, T_1: float = 4.0,
          tau: float = 0.005) -> Loop:
    return Loop(K_c=math.nan, K_d=math.nan, K_eq=K_eq, T_p=T_p, T_1=T_1, tau=tau, inertia=mass,
                assumed=False, controller=c)


def _c(c: Cascade, s: complex) -> complex:
    n, d = c.tf()
    return complex(np.polyval(n, s) / np.polyval(d, s))


def test_cascade_without_filters_is_the_hand_written_controller() -> None:
    # C = scale · (Pa + Ia/s) · [Pv (Pz + s) + s²]
    c = Cascade(outer_p=1.5, rate=Pid(P=4.0), accel=Pid(P=0.6, I=1.2), scale=0.1)
    for s in (0.3j, 2.0 + 1.0j, 40.0j):
        want = 0.1 * (0.6 + 1.2 / s) * (4.0 * (1.5 + s) + s**2)
        assert _c(c, s) == pytest.approx(want, rel=1e-12)
    # PX4: no accel stage, a PID on the velocity: C = scale (P + I/s + D s)(Pz + s)
    px4 = Cascade(outer_p=1.0, rate=Pid(P=4.0, I=2.0, D=0.2), scale=0.05)
    s = 1.0 + 3.0j
    assert _c(px4, s) == pytest.approx(0.05 * (4.0 + 2.0 / s + 0.2 * s) * (1.0 + s), rel=1e-12)


def test_filters_targets_and_feed_forward_enter_where_the_autopilot_applies_them() -> None:
    w = 2 * np.pi * np.array([5.0, 20.0, 2.0, 10.0, 30.0])
    lp = [lambda s, wi=wi: wi / (s + wi) for wi in w]
    c = Cascade(outer_p=2.0, rate=Pid(P=3.0, D=0.1, error_hz=5.0, d_hz=20.0, target_hz=2.0, ff=0.4),
                rate_feedback_hz=10.0, scale=1.0, output_hz=30.0)
    s = 1.5 + 4.0j
    r_f = lp[2](s) * 2.0  # the filtered rate target per unit e
    err = r_f + lp[3](s) * s  # target − measured rate (ẋ = −ė)
    want = lp[4](s) * ((3.0 + 0.1 * s * lp[1](s)) * lp[0](s) * err + 0.4 * r_f)
    assert _c(c, s) == pytest.approx(want, rel=1e-12)


def test_a_cascade_of_a_p_and_a_rate_p_is_the_papers_pd() -> None:
    # outer_p = K_c / K_d, rate P = K_d: u = K_d (K_c/K_d e + ė) = K_c e + K_d ė
    pd = BASE.loops.altitude
    c = Cascade(outer_p=pd.K_c / pd.K_d, rate=Pid(P=pd.K_d))
    casc = replace(pd, K_c=math.nan, K_d=math.nan, controller=c)
    for variant in VARIANTS:
        h = loop_ratio(casc, pd, variant)
        assert h.num == pytest.approx(h.den, rel=1e-9), variant  # the identity
    air = load_profile(AIRFRAMES / "f550-hexa.yaml").loops.altitude
    ca = replace(air, K_c=math.nan, K_d=math.nan,
                 controller=Cascade(outer_p=air.K_c / air.K_d, rate=Pid(P=air.K_d)))
    for variant in ("eq14", "full"):
        a, b = loop_ratio(air, pd, variant), loop_ratio(ca, pd, variant)
        for s in (0.1j, 3j, 100j):
            assert complex(b(s)) == pytest.approx(complex(a(s)), rel=1e-9)


def test_two_integrating_cascades_dc_is_the_integral_stiffness_ratio_and_hf_the_mass_ratio() -> None:
    a = _loop(ARDU_Z, 3.0, K_eq=25.15)
    b_c = replace(ARDU_Z, accel=Pid(P=0.3, I=0.6, error_hz=20.0), rate=Pid(P=3.0, error_hz=5.0))
    b = _loop(b_c, 0.8, K_eq=78.0, T_p=0.02)
    h = loop_ratio(a, b, "full")
    # s → 0: C ≈ c_I / s with c_I = scale · I_acc · P_vel · P_pos; Z ≈ M K_eq c_I / s
    ci_a, ci_b = 0.1 * 1.0 * 5.0 * 1.0, 0.1 * 0.6 * 3.0 * 1.0
    assert h.dc_gain == pytest.approx((3.0 * 25.15 * ci_a) / (0.8 * 78.0 * ci_b), rel=1e-9)
    # s → ∞: the masses (Z ~ M T_p s³, over (T_p s + 1))
    assert h.hf_gain == pytest.approx(3.0 / 0.8, rel=1e-9)
    assert all(p.real < 0 for p in h.poles())


def test_a_cascade_airframe_into_itself_is_the_identity() -> None:
    loop = _loop(ARDU_Z, 3.0)
    for variant in VARIANTS:
        h = loop_ratio(loop, loop, variant)
        assert h.num == pytest.approx(h.den, rel=1e-9), variant
    assert controller_ratio(loop, loop).num == pytest.approx(controller_ratio(loop, loop).den)


def test_an_integrating_airframe_on_a_pd_base_keeps_the_exact_gain_where_pulls_are() -> None:
    a, b = _loop(ARDU_Z, 3.0, K_eq=25.15), BASE.loops.altitude
    h = loop_ratio(a, b, "full")
    assert np.isfinite(h.dc_gain) and all(p.real < 0 for p in h.poles())
    assert min(abs(p) for p in h.poles()) == pytest.approx(LEAK_RAD_S, rel=1e-6)

    def exact(s: complex) -> complex:
        za, da = impedance(0, 0, a.K_eq, a.T_p, a.inertia, T_1=a.T_1, tau=a.tau,
                           controller=a.controller_tf())
        zb, db = impedance(b.K_c, b.K_d, b.K_eq, b.T_p, b.inertia, T_1=b.T_1, tau=b.tau)
        return complex(np.polyval(za, s) / np.polyval(da, s) / (np.polyval(zb, s) / np.polyval(db, s)))

    for w in (0.8, 2.0, 10.0, 100.0):
        assert abs(complex(h(1j * w))) == pytest.approx(abs(exact(1j * w)), rel=0.03)
    assert abs(complex(h(0.05j))) < abs(exact(0.05j)) / 3  # bounded below the band


def test_a_cascade_profile_loads_checks_and_transforms(tmp_path: Path) -> None:
    text = (AIRFRAMES / "qdrone-base.yaml").read_text()
    alt = ("  altitude:\n    K_eq: 25.15\n    T_p: 0.0076\n    T_1: 3.95\n    tau: 0.0064\n"
           "    assumed: false\n    identified: {r2_holdout: 0.9997, source: test}\n"
           "    controller:\n      kind: cascade\n      outer_p: 1.0\n"
           "      rate: {P: 5.0, error_hz: 5.0, d_hz: 5.0}\n"
           "      accel: {P: 0.5, I: 1.0, error_hz: 20.0}\n"
           "      rate_feedback_hz: 0.0\n      accel_feedback_hz: 20.0\n      scale: 0.1\n"
           "      output_hz: 2.0\n")
    start = text.index("  altitude:")
    end = text.index("  tilt:")
    cascade = text[:start] + alt + text[end:]
    p = parse_profile(cascade)
    assert p.loops.altitude.controller == ARDU_Z
    assert math.isnan(p.loops.altitude.K_c) and not p.loops.altitude.is_pd
    t = TidTransform(p, BASE)
    assert not t.is_identity and np.isfinite(t.ratios["e_z"].dc_gain)
    assert TidTransform(p, p).is_identity
    for old, new, key, reason in (
        ("kind: cascade", "kind: pid", "loops.altitude.controller.kind", "expected one of"),
        ("      scale: 0.1\n", "", "loops.altitude.controller.scale", "missing"),
        ("rate: {P: 5.0,", "rate: {P: 5.0, Q: 1.0,", "loops.altitude.controller.rate.Q", "unknown key"),
        ("      accel: {P: 0.5, I: 1.0, error_hz: 20.0}\n", "",
         "loops.altitude.controller.accel_feedback_hz", "without an accel stage"),
        ("outer_p: 1.0", "outer_p: -1.0", "loops.altitude.controller.outer_p", "expected a value"),
        ("K_eq: 25.15", "K_eq: 25.15\n    K_c: 3.0", "loops.altitude.K_c", "unknown key"),
        ("identified: {r2_holdout: 0.9997, source: test}",
         "identified: {when: 2026-12-21}", "loops.altitude.identified.when", "expected text"),
        # P on acceleration much too high for the loop: unstable, named
        ("accel: {P: 0.5,", "accel: {P: 500.0,", "loops.altitude", "unstable"),
    ):
        assert old in cascade, old
        with pytest.raises(ProfileError) as e:
            parse_profile(cascade.replace(old, new, 1))
        assert e.value.key == key and reason in e.value.reason, (key, e.value)
    assert FEATURES["e_z"].loop == "altitude"


def test_the_simulator_refuses_a_cascade_profile_with_a_clear_error() -> None:
    from companion.sim.scenarios import simulate

    casc = replace(BASE, loops=replace(BASE.loops, altitude=_loop(ARDU_Z, 1.0)))
    with pytest.raises(ValueError, match="PD loops"):
        simulate(casc, "sdp", 0, duration_s=8.0)


def test_a_pd_base_over_a_filtered_cascade_controller_ratio_is_rolled_off_not_improper() -> None:
    from companion.tid import ROLL_OFF_HZ

    yaw = Cascade(outer_p=4.5, rate=Pid(P=0.3, I=0.02, error_hz=2.5, d_hz=20.0, target_hz=20.0),
                  rate_feedback_hz=20.0)
    air = Loop(K_c=math.nan, K_d=math.nan, K_eq=13.0, T_p=0.012, T_1=0.5, tau=0.001, inertia=0.09,
               assumed=True, controller=yaw)
    base = BASE.loops.yaw
    h = controller_ratio(air, base)
    assert len(h.num) <= len(h.den) and all(p.real < 0 for p in h.poles())
    # where both filters are far above: C_b / C_a as written, within the roll-off's few percent
    s = 0.5j
    want = (base.K_c + base.K_d * s) / _c(yaw, s)
    assert complex(h(s)) == pytest.approx(want, rel=0.02)
    # bounded above the roll-off: it levels off at its high-frequency gain
    assert math.isfinite(h.hf_gain) and h.hf_gain > 0.0
    assert abs(complex(h(2j * np.pi * 40 * ROLL_OFF_HZ))) == pytest.approx(h.hf_gain, rel=0.05)
    casc = replace(BASE, loops=replace(BASE.loops, yaw=air))
    TidTransform(casc, BASE)  # every feature realisable, yaw_out included


@pytest.mark.parametrize("path", sorted(AIRFRAMES.glob("arducopter-sitl-*.yaml")), ids=lambda p: p.stem)
def test_the_identified_sitl_profiles_map_onto_themselves_exactly_and_onto_the_base(path: Path) -> None:
    p = load_profile(path)  # made by `companion identify` (docs/identify.md)
    alt = p.loops.altitude
    assert alt.controller is not None and not alt.assumed and alt.controller.accel is not None
    assert TidTransform(p, p).is_identity
    t = TidTransform(p, BASE)
    h = t.ratios["e_z"]
    assert all(q.real < 0 for q in h.poles())
    assert h.hf_gain == pytest.approx(p.mass_kg / BASE.mass_kg, rel=1e-6)  # the masses, at s → ∞
