"""The force observer: newtons from e_z through the loop, checked at s = 0, at high frequency and
against the force a simulation applied."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from companion.observer import ForceObserver, SustainedForce
from companion.profile import load_profile
from companion.sim.scenarios import simulate

ROOT = Path(__file__).resolve().parent.parent
BASE = load_profile(ROOT / "airframes" / "qdrone-base.yaml")


def test_at_s_0_it_is_the_loops_static_stiffness_and_it_rolls_off_above() -> None:
    obs = ForceObserver.for_profile(BASE)
    loop = BASE.loops.altitude
    assert np.isclose(obs.static_n_per_m, loop.K_eq * BASE.mass_kg * loop.K_c)  # 10.6 N/m
    assert np.isclose(abs(obs.response(0.0)), obs.static_n_per_m, rtol=1e-6)
    # at 200 Hz the improper m s² part would be 1.6 MN/m; the roll-off keeps it below 5 % of that
    assert abs(obs.response(200.0)) < 0.05 * abs(np.polyval([BASE.mass_kg, 0, 0], 2j * np.pi * 200.0))
    # a held error: the static force, from the first sample on (the filter starts at rest there)
    f = obs.run(np.full(3000, 0.1))
    assert np.allclose(f, 0.1 * obs.static_n_per_m, rtol=1e-4)


def test_it_gives_back_the_force_a_person_applied_on_the_base() -> None:
    push = lambda t: -2.0 * np.clip((t - 2.0) / 0.3, 0, 1) * np.clip((4.0 - t) / 0.3, 0, 1)  # noqa: E731
    r = simulate(BASE, "hover", 1, duration_s=8.0, ambient_air=False, force_z=push)
    f = ForceObserver.for_profile(BASE).run(r.truth.e_z)
    t = np.arange(len(f)) / 1000.0
    plateau = (t > 2.8) & (t < 3.65)
    assert np.allclose(f[plateau], 2.0, atol=0.1)  # 2 N down, in newtons
    assert np.abs(f[t > 5.5]).max() < 0.1


def test_a_knock_is_a_spike_and_a_pull_a_plateau() -> None:
    obs = ForceObserver.for_profile(BASE)
    knock = simulate(BASE, "knock", 3, duration_s=10.0, ambient_air=False)
    pull = simulate(BASE, "sdp", 3, duration_s=10.0, ambient_air=False)
    t = np.arange(10000) * 1000.0
    rule = SustainedForce(force_n=1.0, hold_s=0.3)
    assert rule.run(t, obs.run(knock.truth.e_z)) == []
    rule.reset()
    obs.reset()
    assert len(rule.run(t, obs.run(pull.truth.e_z))) == 1


def test_gaps_restart_the_observer_and_end_a_sustained_run() -> None:
    obs = ForceObserver.for_profile(BASE)
    e = np.full(2000, 0.2)
    e[1000:1010] = np.nan
    f = obs.run(e)
    assert np.isnan(f[1000:1010]).all() and np.allclose(f[1010:], 0.2 * obs.static_n_per_m, rtol=1e-4)
    rule = SustainedForce(force_n=1.0, hold_s=0.5)
    t = np.arange(2000) * 1000.0
    fired = rule.run(t, f)
    assert fired == [500_000.0, 1_510_000.0]  # the gap ends the first run; the second holds again


def test_against_the_calm_a_steady_offset_is_no_pull_gusts_raise_the_bar_and_a_pull_still_fires() -> None:
    rng = np.random.default_rng(3)
    t_s = np.arange(0.0, 14.0, 0.001)
    t = t_s * 1e6
    held = (t_s > 10.0) & (t_s < 11.0)  # a pull held for a second, after 10 s
    # a steady 2 N (a payload heavier than the profile says): the plain rule fires at once and
    # never sees a 2.5 N pull; against the calm the offset is the level and the pull is found
    steady = 2.0 + 2.5 * held
    assert SustainedForce(1.5, 0.3).run(t, steady) == [300_000.0]
    fired = SustainedForce(1.5, 0.3, noise_k=4.0).run(t, steady)
    assert len(fired) == 1 and 10.3e6 <= fired[0] <= 10.4e6
    # gusts of σ = 1 N changing every 0.5 s: the plain 1.5 N rule fires on them, the bar 4 σ above
    # the calm does not; an 8 N pull stands above it and is found
    gust = np.repeat(rng.normal(0.0, 1.0, len(t_s) // 500 + 1), 500)[: len(t_s)]
    assert len(SustainedForce(1.5, 0.3).run(t, gust)) >= 2
    assert SustainedForce(1.5, 0.3, noise_k=4.0).run(t, gust) == []
    fired = SustainedForce(1.5, 0.3, noise_k=4.0).run(t, gust + 8.0 * held)
    assert len(fired) == 1 and 10.3e6 <= fired[0] <= 10.6e6
    # before the calm spans CALM_MIN_S the rule against it stays silent (the network decides)
    assert SustainedForce(1.5, 0.3, noise_k=4.0).run(t[:2500], np.full(2500, 3.0)) == []
