"""The TID transforms: identity, hand-derived gains, streaming = array, stability."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from scipy import signal

from companion.errors import ProfileError
from companion.profile import Loop, load_profile, parse_profile
from companion.tid import FEATURES, VARIANTS, TidTransform, loop_ratio, realise

AIRFRAMES = Path(__file__).resolve().parent.parent / "airframes"
BASE = load_profile(AIRFRAMES / "qdrone-base.yaml")
HEXA = load_profile(AIRFRAMES / "f550-hexa.yaml")


def _inputs(n: int, k: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.cumsum(rng.normal(size=(n, k)), axis=0) * 0.01


@pytest.mark.parametrize("variant", VARIANTS)
def test_base_into_itself_is_the_identity(variant: str) -> None:
    t = TidTransform(BASE, BASE, variants={f: variant for f in FEATURES})  # type: ignore[misc]
    assert t.is_identity
    for name, spec in FEATURES.items():
        x = _inputs(3000, len(t.inputs(name)))
        if spec.offset:
            x[:, 0] += spec.offset
        assert np.max(np.abs(t.run(name, x) - x[:, 0])) < 1e-9
        # the filter itself, not only the identity shortcut: N = D discretises to y = x (a norm
        # in the vertical realisation filters its vertical component, the second input)
        if t.is_vertical(name):
            y, want = t.filters[name].run(x[:, 1:2]), x[:, 1]
        else:
            y = t.filters[name].run(x - np.array([spec.offset] + [0.0] * (x.shape[1] - 1)))
            want = x[:, 0] - spec.offset
        assert np.max(np.abs(y - want)) < 1e-9


def test_base_into_itself_filter_without_shortcut_is_identity_on_consistent_derivatives() -> None:
    # e, ė, ë of one smooth signal: the realisation with measured derivatives gives back e.
    fs = 1000.0
    t = np.arange(0, 6, 1 / fs)
    e = 0.2 * np.exp(-((t - 3) ** 2) / 0.1)
    de = np.gradient(e, 1 / fs)
    dde = np.gradient(de, 1 / fs)
    for variant in ("eq14", "eq15", "full"):
        h = loop_ratio(BASE.loops.altitude, BASE.loops.altitude, variant)  # type: ignore[arg-type]
        f = realise(h, 3, fs)
        f.identity = False
        y = f.run(np.column_stack([e, de, dde]))
        assert np.sqrt(np.mean((y - e) ** 2)) < 1e-4 * np.max(e)


def test_dc_and_high_frequency_gains_match_hand_derivation() -> None:
    a, b = HEXA.loops.altitude, BASE.loops.altitude
    Kpa, Kpb = a.K_eq * HEXA.mass_kg, b.K_eq * BASE.mass_kg  # K_p = K_eq · m
    dc = (a.K_c * Kpa) / (b.K_c * Kpb)  # static stiffness ratio: e_b/e_a = K_ca K_pa / K_cb K_pb
    assert dc == pytest.approx(2.68917, rel=1e-5)
    h14 = loop_ratio(a, b, "eq14")
    assert h14.dc_gain == pytest.approx(dc, rel=1e-12)
    assert h14.hf_gain == pytest.approx(HEXA.mass_kg / BASE.mass_kg, rel=1e-12)  # m_a / m_b
    h15 = loop_ratio(a, b, "eq15")
    assert h15.dc_gain == pytest.approx(dc, rel=1e-12)
    hf15 = (b.T_p * a.K_d * Kpa + HEXA.mass_kg) / (a.T_p * b.K_d * Kpb + BASE.mass_kg)
    assert h15.hf_gain == pytest.approx(hf15, rel=1e-12)
    h17 = loop_ratio(a, b, "eq17")
    assert h17.dc_gain == pytest.approx(dc, rel=1e-12)
    hf17 = Kpa * (b.T_p * a.K_c + a.K_d) / (Kpb * (a.T_p * b.K_c + b.K_d))
    assert h17.hf_gain == pytest.approx(hf17, rel=1e-12)
    hfull = loop_ratio(a, b, "full", pade_order=2)
    assert hfull.dc_gain == pytest.approx(dc, rel=1e-9)  # drag and delay vanish at s = 0
    assert hfull.hf_gain == pytest.approx(HEXA.mass_kg / BASE.mass_kg, rel=1e-9)
    # the discretised filters keep both gains: DC at z = 1, Nyquist ≈ high frequency
    for h in (h14, h15, h17):
        f = realise(h, 1, 1000.0)
        _, resp = signal.sosfreqz(f.sos[0], worN=[0.0, np.pi])
        assert abs(resp[0]) == pytest.approx(h.dc_gain, rel=1e-9)
        assert abs(resp[1]) == pytest.approx(h.hf_gain, rel=1e-9)


def test_full_variant_approaches_delay_model_as_pade_order_grows() -> None:
    a, b = HEXA.loops.altitude, BASE.loops.altitude
    w = np.array([0.5, 2.0, 8.0])
    exact = []
    for s in 1j * w:
        def z(lp, m, s=s):
            return m * ((s**2 + s / lp.T_1) * (lp.T_p * s + 1) + lp.K_eq * (lp.K_c + lp.K_d * s)
                        * np.exp(-lp.tau * s)) / (lp.T_p * s + 1)
        exact.append(z(a, HEXA.mass_kg) / z(b, BASE.mass_kg))
    err = [np.max(np.abs(loop_ratio(a, b, "full", pade_order=n)(1j * w) - exact)) for n in (1, 2, 4)]
    assert err[2] < err[0] and err[2] < 1e-3


def test_streaming_equals_array_form() -> None:
    every = dict.fromkeys(FEATURES, True)  # the multi-input realisations too
    full = dict.fromkeys(FEATURES, "full")  # a real filter for every feature, no identity
    t1 = TidTransform(HEXA, BASE, variants=full, measured_derivatives=every)  # type: ignore[arg-type]
    t2 = TidTransform(HEXA, BASE, variants=full, measured_derivatives=every)  # type: ignore[arg-type]
    assert not any(f.identity for f in t1.filters.values())
    for name, spec in FEATURES.items():
        x = _inputs(1500, len(t1.inputs(name)), seed=3)
        if spec.offset:
            x[:, 0] += spec.offset
        arr = t1.run(name, x)
        stream = np.array([t2.step(name, list(row)) for row in x])
        assert np.max(np.abs(arr - stream)) < 1e-10 * max(1.0, np.max(np.abs(arr)))


def test_blocks_of_any_length_equal_the_recursion_and_carry_the_state() -> None:
    """The live service pulls 1–64 samples at a time (the block map), a replay thousands (sosfilt):
    the same values as the per-sample recursion, with the state carried across blocks."""
    every = dict.fromkeys(FEATURES, True)
    full = dict.fromkeys(FEATURES, "full")
    rng = np.random.default_rng(7)
    for name, spec in FEATURES.items():
        t1 = TidTransform(HEXA, BASE, variants=full, measured_derivatives=every)  # type: ignore[arg-type]
        t2 = TidTransform(HEXA, BASE, variants=full, measured_derivatives=every)  # type: ignore[arg-type]
        x = _inputs(3000, len(t1.inputs(name)), seed=5)
        if spec.offset:
            x[:, 0] += spec.offset
        t1.restart(name, list(x[0]))
        t2.restart(name, list(x[0]))
        sizes = [1, 2, 10, 50, 63, 64, 65, 500, 1]
        sizes += list(rng.integers(1, 80, size=60))
        cut = np.cumsum(sizes)
        cut = cut[cut < len(x)]
        blocks = np.concatenate([t1.run(name, part) for part in np.split(x, cut)])
        stream = np.array([t2.step(name, list(row)) for row in x])
        assert np.max(np.abs(blocks - stream)) < 1e-10 * max(1.0, np.max(np.abs(stream))), name
        s1, s2 = (np.array([z for st in t.filters[name].state for sec in st for z in sec]) for t in (t1, t2))
        assert np.max(np.abs(s1 - s2)) < 1e-10 * max(1.0, np.max(np.abs(s2))), name


def test_steady_state_reset_starts_without_transient() -> None:
    t = TidTransform(HEXA, BASE, variants={"zacc": "full"}, measured_derivatives={"e_z": True})
    assert not t.filters["zacc"].identity  # the offset path through a real filter
    t.reset({"e_z": [0.1, 0.0, 0.0], "zacc": [-9.5]})
    y = t.run("e_z", np.tile([0.1, 0.0, 0.0], (200, 1)))
    dc = t.ratios["e_z"].dc_gain
    assert np.allclose(y, 0.1 * dc, rtol=1e-9)
    z = t.run("zacc", np.full((200, 1), -9.5))
    assert t.ratios["zacc"].dc_gain > 2.0
    assert np.allclose(z, -9.80665 + (-9.5 + 9.80665) * t.ratios["zacc"].dc_gain, rtol=1e-9)
    # and a level hover at rest stays at −g whatever the gain: the offset is not scaled
    t.reset({"zacc": [-9.80665]})
    assert np.allclose(t.run("zacc", np.full((50, 1), -9.80665)), -9.80665, rtol=1e-12)


def test_a_non_finite_sample_returns_nan_and_the_filter_recovers() -> None:
    t = TidTransform(HEXA, BASE)
    t.reset({"e_z": [0.1]})
    assert math.isclose(t.step("e_z", [0.1]), 0.1 * t.ratios["e_z"].dc_gain, rel_tol=1e-9)
    assert math.isnan(t.step("e_z", [math.nan]))
    after = [t.step("e_z", [0.1]) for _ in range(100)]
    assert all(math.isfinite(v) for v in after)  # not poisoned: restarted at the steady state
    assert math.isclose(after[-1], 0.1 * t.ratios["e_z"].dc_gain, rel_tol=1e-9)


def test_unstable_base_transform_is_a_profile_error() -> None:
    # A base whose loop is stable with drag and delay, but unstable in the no-drag linear model
    # of eq. (14): its K_d is below T_p · K_c, so the eq14 transform into it has a RHP pole.
    text = (AIRFRAMES / "f550-hexa.yaml").read_text().replace("K_d: 7.4476", "K_d: 7.0")
    weak = parse_profile(text, "weak-base.yaml")
    TidTransform(BASE, weak, variants={"e_z": "full"})  # fine with drag
    with pytest.raises(ProfileError) as err:
        TidTransform(BASE, weak, variants={"e_z": "eq14"})
    assert err.value.key == "loops.altitude" and "unstable" in err.value.reason


def _linear_response(loop: Loop, mass: float, force: np.ndarray, t: np.ndarray) -> np.ndarray:
    """e, ė, ë of the paper's linear loop (no drag, no delay) for an external force."""
    from companion.loopmodel import impedance

    z, d = impedance(loop.K_c, loop.K_d, loop.K_eq, loop.T_p, mass)
    # E(s) = −F(s) (T_p s + 1) / Z(s); ė and ë by multiplying the numerator by s, s²
    out = []
    for k in range(3):
        num = np.polymul(-d, [1.0] + [0.0] * k)
        _, y, _ = signal.lsim(signal.lti(num, z), force, t)
        out.append(y)
    return np.column_stack(out)


def test_fourth_order_maps_hexa_e_z_onto_base_for_the_same_force_analytic() -> None:
    fs = 1000.0
    t = np.arange(0, 12, 1 / fs)
    force = 4.0 * np.where((t > 2) & (t < 2.8), np.sin(np.pi * (t - 2) / 0.8) ** 2, 0.0)
    hexa = _linear_response(HEXA.loops.altitude, HEXA.mass_kg, force, t)
    base = _linear_response(BASE.loops.altitude, BASE.mass_kg, force, t)
    h = loop_ratio(HEXA.loops.altitude, BASE.loops.altitude, "eq14")
    for n_inputs in (1, 3):  # directly on e, and realised with the measured ė and ë
        y = realise(h, n_inputs, fs).run(hexa[:, :n_inputs])
        rms = np.sqrt(np.mean((y - base[:, 0]) ** 2)) / np.sqrt(np.mean(base[:, 0] ** 2))
        assert rms < 0.01, (n_inputs, rms)
    # and without the transform the two airframes differ grossly
    raw = np.sqrt(np.mean((hexa[:, 0] - base[:, 0]) ** 2)) / np.sqrt(np.mean(base[:, 0] ** 2))
    assert raw > 0.3


def test_fourth_order_maps_simulated_hexa_e_z_onto_simulated_base() -> None:
    """The simulator in eq. (14)'s model: the same force on both airframes, e_z within 1 %."""
    from companion.sim import simulate

    def pull(t: np.ndarray) -> np.ndarray:  # a person pulling down with 5 N for 0.9 s
        return -5.0 * np.where((t > 3) & (t < 3.9), np.sin(np.pi * (t - 3) / 0.9) ** 2, 0.0)

    runs = {p.name: simulate(p, "hover", 1, duration_s=12.0, linear=True, force_z=pull)
            for p in (BASE, HEXA)}
    base, hexa = runs[BASE.name].truth, runs[HEXA.name].truth
    # e_z = z_ref − z (up); its rate and acceleration from the NED velocity and acceleration
    x = np.column_stack([hexa.e_z, hexa.vel_ned[:, 2], hexa.acc_ned[:, 2]])
    h = loop_ratio(HEXA.loops.altitude, BASE.loops.altitude, "eq14")
    y = realise(h, 3, 1000.0).run(x)
    ref = base.e_z
    assert np.max(ref) > 0.1  # a real pull: 10 cm or more on the base
    rms = np.sqrt(np.mean((y - ref) ** 2)) / np.sqrt(np.mean(ref**2))
    assert rms < 0.01
    raw = np.sqrt(np.mean((hexa.e_z - ref) ** 2)) / np.sqrt(np.mean(ref**2))
    assert raw > 0.3  # without the transform the airframes are far apart


def test_product_path_maps_a_hexa_pull_onto_the_base_better_than_no_transform() -> None:
    """Simulated MAVLink → aligner → features → default TID: the same person's pull on the
    hexarotor lands on the base's e_z; untransformed it is far off (docs/tid.md, the bench)."""
    from companion.messages import Received
    from companion.pipeline import FeaturePipeline, concat
    from companion.sim import simulate

    ratios = []
    for seed in (20_001, 20_002):
        rb, ra = simulate(BASE, "sdp", seed, duration_s=10.0), simulate(HEXA, "sdp", seed, duration_s=10.0)
        ref = concat(FeaturePipeline(BASE, BASE).run(Received(1, 1, m) for _, m in rb.messages))
        got = concat(FeaturePipeline(HEXA, BASE).run(Received(1, 1, m) for _, m in ra.messages))
        it = rb.interactions[0]
        t_ref = (ref.time_us - rb.boot_offset_us) / 1e6
        t_got = (got.time_us - ra.boot_offset_us) / 1e6
        common, i, j = np.intersect1d(np.round(t_ref, 4), np.round(t_got, 4), return_indices=True)
        w = (common > it.t_start - 0.5) & (common < it.t_end + 1.5)
        base_ez = ref.physical["e_z"][i][w]
        tid_err = np.sqrt(np.mean((got.tid["e_z"][j][w] - base_ez) ** 2))
        raw_err = np.sqrt(np.mean((got.physical["e_z"][j][w] - base_ez) ** 2))
        ratios.append(tid_err / raw_err)
    assert max(ratios) < 0.3, ratios


def test_the_numpy_filter_design_is_scipys_to_the_bit(monkeypatch: pytest.MonkeyPatch) -> None:
    """companion.sos (so that `companion run` need not import scipy.signal) designs the very
    filters scipy does: random stable poles and zeros, real and in conjugate pairs, orders 1-9,
    and every filter of every airframe's transform."""
    from companion import sos, tid

    rng = np.random.default_rng(20261218)

    def roots(pairs: int, reals: int) -> np.ndarray:  # type: ignore[type-arg]
        c = -np.abs(rng.normal(size=pairs)) * 30 + 1j * rng.normal(size=pairs) * 30
        return np.concatenate([c, c.conj(), -np.abs(rng.normal(size=reals)) * 30]).astype(complex)

    for _ in range(500):
        pairs, reals = int(rng.integers(0, 4)), int(rng.integers(0, 4))
        p = roots(pairs, reals) if pairs + reals else roots(0, 1)
        z = roots(int(rng.integers(0, pairs + 1)), int(rng.integers(0, reals + 1)))
        k = float(rng.normal())
        ours, theirs = sos.bilinear_zpk(z, p, k, 1000.0), signal.bilinear_zpk(z, p, k, fs=1000.0)
        assert all(np.array_equal(a, b) for a, b in zip(ours, theirs, strict=True))
        sections = sos.zpk2sos(*ours)
        assert np.array_equal(sections, signal.zpk2sos(*theirs))
        assert np.array_equal(sos.sosfilt_zi(sections), signal.sosfilt_zi(sections))
    airframes = [load_profile(p) for p in sorted(AIRFRAMES.glob("*.yaml")) if p.name != "TEMPLATE.yaml"]
    ours_built = [TidTransform(air, BASE, 1000.0).filters for air in airframes]
    monkeypatch.setattr(tid, "bilinear_zpk", lambda z, p, k, fs: signal.bilinear_zpk(z, p, k, fs=fs))
    monkeypatch.setattr(tid, "zpk2sos", signal.zpk2sos)
    for air, ours_filters in zip(airframes, ours_built, strict=True):
        for name, theirs_filter in TidTransform(air, BASE, 1000.0).filters.items():
            for a, b in zip(ours_filters[name].sos, theirs_filter.sos, strict=True):
                assert np.array_equal(a, b), f"{air.name} {name}"
