"""People touching a payload under a hovering drone: a held-out model, written blind.

This module was written *blind*: from the paper (dynamics-invariant LSTM, §3 "Design of
Training and Inference Domain", the human arm as a spring–damper, eqs. 11–13, and §5, the
experiments), the real-flight README and the product owner's brief ("people, wide": several
families that differ in kind; durations 0.4–4 s; peak forces from a third to three times the
nominal; depths 3–25 cm; sideways parts; a grab that slips; negatives as wide: knocks,
pushes, brushes, collisions), without reading the project's own model of people. It is meant
to be a judge: detectors trained on the project's people are scored on these.

The drone assumed when choosing the ranges
------------------------------------------
A Quanser QDrone (1.0 kg) under a PD altitude loop. The brief says a pull of 5–10 N lasting
about a second draws it down about 10 cm, so its apparent vertical stiffness is K₁ ≈ 45–90 N/m
(the spring ``K_1`` of eq. 12). The *nominal* deliberate pull is taken as 6 N (10 cm at
60 N/m). The payload hangs 0.12 m below the centre of gravity and the person holds the
payload; all forces here act at that point, NED (+z down: a positive z force pulls down).
Checked against a 1 kg mass on 60 N/m, damping ratio 0.7 (vertical): the positives draw it
down 2.5–30 cm (median ≈ 11 cm; hand-in-the-loop people 3–27 cm; the deepest are 18 N force
people) with 2–32 N at the payload (95 % below 24 N; the highest are a re-catch after a slip
or a second pull onto a rebounding drone); knocks 0.4–8 cm, every other negative ≤ 3.5 cm.

Two representations (the interface the project adapts)
-----------------------------------------------------
* **hand in the loop** (paper eq. 13): the hand moves by ``hand_ned`` from where it grabbed
  and the simulator applies ``F = grip·(K (p_h − p) + b (v_h − v))`` against the drone's own
  motion. A person *plans* a hand path from an intended payload depth ``d`` and their feel of
  the drone ``K₁`` ∈ [45, 90] N/m: the arm must stretch by ``F/K`` on top of ``d``, so the
  hand travels ``d (1 + K₁/K)`` vertically. Hand travel is capped at 0.45 m (a forearm and
  shoulder movement); each movement is minimum-jerk at ≤ 1 m/s and ≤ 6 m/s² (a brisk, not a
  ballistic, pull; overlapping sub-movements peak at ≤ 2 m/s). A soft arm therefore cannot
  put much force into a short pull, which is what soft arms do.
* **prescribed force**: the force on the payload point, no feedback from the drone's motion.
  Arrays are cell averages over each sample interval, so an impulse survives any rate.

The *held-still peak* of a hand-in-the-loop person is ``max grip·(K|h| + b|ḣ|)``, the force
the arm would exert on a drone that did not move. It is an upper bound the real drone never
sees: the drone yields, and a quasi-static pull feels ``F ≈ K₁ d`` (1.4–22 N).

Positive families (kind ``sdp``: one deliberate pull; ``cddp``: two deliberate pulls)
------------------------------------------------------------------------------------
They differ in *kind*, i.e. in what the person's body imposes on the payload:

========  ==========================================================================  ===============
family    what the person is                                                          held-still peak
========  ==========================================================================  ===============
force     a force source: a force-time profile, blind to the drone's motion; the      = force,
          force itself is 1.8–18 N                                                     1.8–18 N
arm       an impedance (eq. 13): a soft-to-moderate arm, K 50–450 N/m, b 2–40 N·s/m   3–200 N
          (relaxed to moderately co-contracted), whose equilibrium point follows
          a minimum-jerk path
hand      a motion source: a firm grasp, K 250–1000 N/m, b 8–60 N·s/m, carries the    8–450 N
          payload down a curved path (the sideways part comes late, toward the
          body) in corrective sub-movements; the drone follows the hand
slip      a friction-limited grip (gloves, a wet cup, a child's small hand): an arm,  2–250 N
          K 80–600 N/m, b 2–40 N·s/m, whose grip slips once or twice mid-pull: the
          grip drops to 0.15–0.5 while the hand slides 1–6 cm along the payload in
          30–120 ms (≤ 1.5 m/s), re-catches after 50–150 ms and pulls the slack
          back in 0.15–0.3 s (20 %: two slips)
========  ==========================================================================  ===============

Across families, *who* pulls is drawn from archetypes (a human-factors spread; ranges are
the intended peak force and the length of one deliberate pull):

=========  =========  ========  ==========================================================
archetype  force (N)  pull (s)  why
=========  =========  ========  ==========================================================
adult      4–12       0.6–2.0   the paper's seven people taking a cup: ≈ 6 N, about 1 s
hurried    8–18       0.4–0.9   impatient, strong: up to 3× nominal, short but still a pull
child      2–7        0.4–2.5   weak (a third of nominal), jerky: 1–3 sub-movements, tremor,
                                reaches up at up to 40° from the vertical, soft arm (×0.5–1)
elderly    2–8        1.2–4.0   weak and slow (the real pull "over more than a second"),
                                4–8 Hz tremor of up to 3 mm in the hand / 8 % in the force
gloved     5–15       0.6–2.5   poor tactile feedback: squeezes and pulls harder, damping ×1.3–2
hesitant   2–9        1.0–4.0   slow; 70 %: a tentative pre-tug (10–25 % of the peak,
                                0.15–0.35 s, ending 0.1–0.3 s before the real pull)
=========  =========  ========  ==========================================================

Common to all positives:

* intended peak 1.8–18 N (a third to three times the nominal 6 N); hand-in-the-loop people
  intend a depth of 3–25 cm at their K₁, so their intended peak is K₁·(3…25 cm), also capped
  by the hand travel; force people may draw a soft drone further (18 N on 60 N/m: 30 cm);
* one pull of an ``sdp`` lasts 0.4–4 s, from the start of its rise to the end of its release;
  force rises in ≥ 0.1 s (≤ 300 N/s) and is released in ≥ 0.05 s (≤ 600 N/s); its shape is a
  bell, a plateau (ramp, hold drifting −12…+8 %, release), a snap (hold, then let go in
  0.05–0.12 s) or a surge (fast rise, slow release);
* ``cddp``: two pulls of 0.4–2.5 s each (≤ 1.5 s unless a deep or slipping pull needs room)
  with 0.15–1.2 s between them, during which 0–15 % of the first peak may remain and the
  grip may loosen (40 %, by up to 60 %): a deliberate double tug (60 %: gap 0.15–0.5 s,
  second/first 0.8–1.25) or a second try because the first "did not work" (40 %: gap
  0.4–1.2 s, second/first 1.0–1.6);
* a lead of 0.02–1.2 s from the first touch to the pull (the grasp closes in 0.05–0.3 s, the
  hand settles by ≤ 3 mm; force people touch with 0.1–0.6 N) and a tail of up to 0.8 s after
  it; hand-in-the-loop people let go at the bottom 35 % of the time (the grip fades in
  0.05–0.25 s while the hand is still down), otherwise they let the drone back up, hold for
  up to 0.5 s and let go in 0.05–0.3 s;
* sideways parts: the pull leans 0–40° from the vertical (the lean is 40°·U^1.5: most near
  vertical), any azimuth; force people also sway sideways by up to 6 % at 0.5–2 Hz;
* tremor 4–12 Hz: 0.5–8 % of the force (force people) or 0.1–3 mm of the hand;
* ``pull_only``: half the arm and slip people hook a handle or strap (they can only pull);
  hand people grasp the payload (they can push as well); force people: False (unused).

The contact (first touch to last) of a positive lasts 0.45–7 s.

Negatives (must never release the payload)
------------------------------------------
=========  ============  ======================================================================
kind       family        what and why
=========  ============  ======================================================================
knock      hand_knock    a hand strikes the payload: one half-sine impact of 15–80 ms, 5–40 N,
                         0–30° from straight down, impulse ≤ 1 N·s (≤ 1 m/s to a 1 kg drone:
                         a dip comparable to a weak pull, the hardest negative)
knock      object_knock  a hard object (tool, ball, bag buckle): 10–40 ms, 10–40 N, then 1–2
                         bounces 20–80 ms apart, each carrying 20–50 % of the previous impulse
knock      double_knock  two taps (to get attention, or testing): 15–60 ms, 5–30 N each,
                         0.12–0.4 s apart, start to start (a hard negative for ``cddp``)
push       push_up       a palm lifts the payload (to look at it, to push the drone away):
                         1–10 N upward (≤ 30° off vertical), 0.3–3 s, ramp–hold–release
push       push_side     a hand grabs and moves the payload sideways 3–15 cm (from 25° upward
                         to 10° downward of horizontal), K 100–500 N/m, b 5–20 N·s/m, then
                         lets go or brings it back: 0.3–3.5 s; held-still peak 3–80 N
push       shove         a quick shove: 3–15 N, 0.15–0.5 s, from 30° up to 10° down of horizontal
brush      sleeve        a passer-by's sleeve or arm: ≤ 2.5 N (0.5–2.5 N), 0.15–0.8 s, mostly
                         horizontal, friction of ±30 % vertical, stick-slip ripple 10–40 Hz
brush      bag           a swinging bag or backpack: ≤ 5 N (1–5 N), 0.1–0.5 s, else as a sleeve
collision  pole          drone and a pole or wall meet: a horizontal (±20°) impact of 20–120 ms,
                         3–30 N, impulse ≤ 1.2 N·s; 60 %: then a scrape of 0.2–1.5 s at 0.5–3 N
collision  walker        a person walks into the payload: a soft body contact of 0.1–0.4 s,
                         3–20 N, horizontal ±20°, impulse ≤ 2.5 N·s
steady     steady        a hand steadies the payload for 0.3–3 s: K 100–600 N/m, b 5–30 N·s/m,
                         the hand drifting ≤ 1.5 cm sideways, 1.5 cm up to 1 cm down, tremor
                         0.1–1 mm; held-still peak ≤ 15 N (the drone feels ≤ 1.5 N down)
=========  ============  ======================================================================

A handover pull is a *sustained* downward force (≥ 0.4 s, ≥ 1.8 N, within 40° of the
vertical); a knock is an *impulse* (≤ 80 ms an impact, ≤ 0.5 s of contact in all); pushes are
upward or mostly sideways (horizontal ≥ 5.6× vertical when downward); brushes are light
(≤ 5 N) and mostly sideways; collisions are horizontal; steadying holds the payload still.
The boundaries are close on purpose (a hurried 0.4 s bell vs. an 80 ms knock carrying 1 N·s;
a slip vs. a double pull; a double knock vs. a double pull; a downward-leaning shove vs. a
child's angled pull), but each class stays physically distinct.

All values come from the ``rng`` passed to :func:`draw` (deterministic for a seed).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]

KINDS_POSITIVE = ("sdp", "cddp")  # deliberate single pull; two deliberate pulls in a row
KINDS_NEGATIVE = ("knock", "push", "brush", "collision", "steady")  # must never release the payload

FAMILIES: dict[str, str] = {
    "force": "a force source: a prescribed force-time profile on the payload, blind to the drone's motion",
    "arm": "an impedance (paper eq. 13): a soft-to-moderate spring–damper arm whose equilibrium point moves",
    "hand": "a motion source: a firm grasp carries the payload down a curved path; the drone follows",
    "slip": "a friction-limited grip: an arm whose grip slips mid-pull, re-catches and pulls the slack back",
}

NEGATIVE_FAMILIES: dict[str, tuple[str, ...]] = {
    "knock": ("hand_knock", "object_knock", "double_knock"),
    "push": ("push_up", "push_side", "shove"),
    "brush": ("sleeve", "bag"),
    "collision": ("pole", "walker"),
    "steady": ("steady",),
}

NOMINAL_PULL_N = 6.0  # the nominal deliberate pull: ≈ 10 cm on the 1 kg QDrone
PEAK_FORCE_N = (NOMINAL_PULL_N * 0.3, NOMINAL_PULL_N * 3.0)  # intended peak of any deliberate pull
PULL_S = (0.4, 4.0)  # one deliberate pull of an sdp
CDDP_PULL_S = (0.4, 2.5)  # one pull of a cddp: ≤ 1.5 s unless a deep or slipping pull needs room
CDDP_GAP_S = (0.15, 1.2)  # from the end of the first pull to the start of the second
DEPTH_M = (0.03, 0.25)  # intended payload depth of hand-in-the-loop people
DRONE_FEEL_N_M = (45.0, 90.0)  # a person's feel of the drone's apparent stiffness K₁
ANGLE_MAX_DEG = 40.0  # how far from the vertical a deliberate pull leans
KNOCK_IMPACT_S = (0.01, 0.08)  # one knock impact
KNOCK_PEAK_N = (5.0, 40.0)
KNOCK_IMPULSE_MAX_N_S = 1.0  # one impact
KNOCK_CONTACT_MAX_S = 0.5  # first touch to last, bounces and double taps included

_V_HAND_MAX = 1.0  # m/s, peak hand speed of one deliberate movement (a brisk, not a ballistic, pull)
_TRAVEL_MAX = 0.45  # m, hand travel
_V_SLIDE_MAX = 1.5  # m/s, a grip sliding along the payload
_RFD_MAX = 300.0  # N/s, rate of force development of a pull
_RFD_RELEASE_MAX = 600.0  # N/s, rate of force release
_A_HAND_MAX = 6.0  # m/s², peak hand acceleration of one deliberate movement (reaching: 5–10 m/s²)
_MJ_PEAK = 1.875  # peak speed of a minimum-jerk step of unit size and unit length
_MJ_ACC = 5.774  # peak acceleration of a minimum-jerk step of unit size and unit length


@dataclass(frozen=True)
class BlindInteraction:
    """One person (or thing) touching the payload, sampled at ``rate_hz`` from the first touch."""

    kind: str  # one of KINDS_POSITIVE + KINDS_NEGATIVE
    family: str  # which family drew it (for negatives a descriptive name)
    rate_hz: float
    duration_s: float  # the contact, from the first touch to the last
    pulls: tuple[tuple[float, float], ...]  # (start_s, end_s) of each deliberate pull; () for negatives
    hand_ned: FloatArray | None  # (m, 3) m, NED, relative to the grab
    hand_vel_ned: FloatArray | None  # (m, 3) m/s
    stiffness_n_m: float
    damping_n_s_m: float
    grip: FloatArray | None  # (m,) 0..1
    pull_only: bool  # the arm can pull the payload down but never push it up
    force_ned: FloatArray | None  # (m, 3) N, NED, +z down
    params: dict[str, float | str]  # what was drawn, for the record


@dataclass(frozen=True)
class _Archetype:
    """Who pulls: ranges a human-factors engineer would give for one kind of person."""

    force_n: tuple[float, float]  # intended peak force
    pull_s: tuple[float, float]  # length of one deliberate pull
    tremor_hz: tuple[float, float]
    tremor_frac: tuple[float, float]  # force ripple, fraction of the force
    tremor_mm: tuple[float, float]  # hand tremor amplitude
    angle_max_deg: float  # lean of the pull from the vertical
    k_scale: tuple[float, float]  # arm stiffness relative to a typical adult
    b_scale: tuple[float, float]  # arm damping relative to a typical adult
    subs_p: tuple[float, float, float]  # probability of 1, 2, 3 sub-movements in a rise
    lead_s: tuple[float, float]  # first touch to the start of the pull
    pretug_p: float  # probability of a tentative pre-tug in the lead


ARCHETYPES: dict[str, _Archetype] = {
    "adult": _Archetype((4, 12), (0.6, 2.0), (8, 12), (0.005, 0.03), (0.1, 0.5), 30,
                        (0.8, 1.3), (0.8, 1.3), (0.7, 0.25, 0.05), (0.02, 0.4), 0.05),
    "hurried": _Archetype((8, 18), (0.4, 0.9), (8, 12), (0.005, 0.02), (0.1, 0.4), 35,
                          (1.0, 1.6), (0.8, 1.2), (0.9, 0.1, 0.0), (0.02, 0.2), 0.0),
    "child": _Archetype((2, 7), (0.4, 2.5), (6, 12), (0.02, 0.06), (0.3, 1.5), 40,
                        (0.5, 1.0), (0.6, 1.0), (0.4, 0.4, 0.2), (0.05, 0.6), 0.15),
    "elderly": _Archetype((2, 8), (1.2, 4.0), (4, 8), (0.02, 0.08), (0.5, 3.0), 25,
                          (0.5, 1.0), (0.8, 1.5), (0.4, 0.4, 0.2), (0.2, 1.0), 0.15),
    "gloved": _Archetype((5, 15), (0.6, 2.5), (8, 12), (0.0, 0.02), (0.1, 0.4), 30,
                         (0.9, 1.5), (1.3, 2.0), (0.6, 0.3, 0.1), (0.05, 0.5), 0.05),
    "hesitant": _Archetype((2, 9), (1.0, 4.0), (8, 12), (0.01, 0.04), (0.2, 1.0), 30,
                           (0.5, 1.0), (0.8, 1.2), (0.3, 0.4, 0.3), (0.3, 1.2), 0.7),
}

_SHAPES = ("bell", "plateau", "snap", "surge")


# --------------------------------------------------------------------------- small helpers


def _u(rng: np.random.Generator, lo: float, hi: float) -> float:
    """One uniform draw in [lo, hi]."""
    return float(rng.uniform(lo, hi))


def _pick(rng: np.random.Generator, options: tuple[str, ...]) -> str:
    """One of ``options``, uniformly."""
    return options[int(rng.integers(len(options)))]


def _mj(s: FloatArray) -> FloatArray:
    """Minimum-jerk step 0 → 1 over s ∈ [0, 1] (Flash & Hogan), clipped outside."""
    c = np.clip(s, 0.0, 1.0)
    return np.asarray(c**3 * (10.0 - 15.0 * c + 6.0 * c**2), dtype=np.float64)


def _mj_d(s: FloatArray) -> FloatArray:
    """Derivative of :func:`_mj` with respect to s (zero outside [0, 1])."""
    c = np.clip(s, 0.0, 1.0)
    return np.asarray(30.0 * c**2 * (1.0 - c) ** 2, dtype=np.float64)


def _unit_from_angles(theta: float, phi: float) -> FloatArray:
    """Unit vector ``theta`` from +z (down) at azimuth ``phi``."""
    return np.array([math.sin(theta) * math.cos(phi), math.sin(theta) * math.sin(phi), math.cos(theta)])


def _random_unit(rng: np.random.Generator) -> FloatArray:
    """A direction uniform on the sphere."""
    v = rng.normal(size=3)
    return np.asarray(v / max(float(np.linalg.norm(v)), 1e-12), dtype=np.float64)


def _lean(rng: np.random.Generator, max_deg: float) -> float:
    """A lean from the vertical, in rad: most pulls near vertical, a few far off."""
    return math.radians(max_deg) * math.pow(_u(rng, 0.0, 1.0), 1.5)


@dataclass
class _Path:
    """A smooth signal in R^dim: a sum of minimum-jerk steps plus enveloped sinusoids.

    Position and velocity are exact, so ``hand_vel_ned`` is the derivative of ``hand_ned``.
    """

    dim: int
    steps: list[tuple[float, float, FloatArray]] = field(default_factory=list)
    waves: list[tuple[_Path, FloatArray, float, float]] = field(default_factory=list)

    def step(self, t0: float, length: float, amp: FloatArray | float) -> None:
        """Add a minimum-jerk change of ``amp`` over [t0, t0 + length]."""
        a = np.broadcast_to(np.asarray(amp, dtype=np.float64), (self.dim,)).copy()
        self.steps.append((t0, max(length, 1e-6), a))

    def wave(self, env: _Path, amp: FloatArray | float, omega: float, phase: float) -> None:
        """Add ``env(t)·amp·sin(omega t + phase)`` (``env`` scalar)."""
        a = np.broadcast_to(np.asarray(amp, dtype=np.float64), (self.dim,)).copy()
        self.waves.append((env, a, omega, phase))

    def eval(self, t: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Position (n, dim) and velocity (n, dim) at times ``t``."""
        pos = np.zeros((t.size, self.dim))
        vel = np.zeros((t.size, self.dim))
        for t0, length, a in self.steps:
            s = (t - t0) / length
            pos += _mj(s)[:, None] * a
            vel += (_mj_d(s) / length)[:, None] * a
        for env, a, omega, phase in self.waves:
            e, de = env.eval(t)
            sn, cs = np.sin(omega * t + phase), np.cos(omega * t + phase)
            pos += (e[:, 0] * sn)[:, None] * a
            vel += (de[:, 0] * sn + e[:, 0] * omega * cs)[:, None] * a
        return pos, vel


def _sample_count(t_end: float, rate_hz: float) -> int:
    """Samples covering [0, t_end): at least one."""
    return max(1, math.ceil(t_end * rate_hz - 1e-9))


def _cell_average(fn: Callable[[FloatArray], FloatArray], m: int, rate_hz: float) -> FloatArray:
    """Average of ``fn`` over each sample interval [k/r, (k+1)/r): impulses survive any rate."""
    sub = max(1, math.ceil(4000.0 / rate_hz))
    t = (np.arange(m * sub, dtype=np.float64) + 0.5) / (sub * rate_hz)
    f = fn(t)
    return np.asarray(f.reshape(m, sub, 3).mean(axis=1), dtype=np.float64)


def _half_sine(t: FloatArray, t0: float, length: float) -> FloatArray:
    """A half-sine pulse of unit peak on [t0, t0 + length]: the shape of an elastic impact."""
    s = (t - t0) / length
    return np.where((s > 0.0) & (s < 1.0), np.sin(np.pi * np.clip(s, 0.0, 1.0)), 0.0)


def _bell(path: _Path, t0: float, length: float, amp: FloatArray | float) -> None:
    """A smooth bump: up over the first half, down over the second."""
    a = np.asarray(amp, dtype=np.float64)
    path.step(t0, length / 2, a)
    path.step(t0 + length / 2, length / 2, -a)


def _scalar(path: _Path, t: FloatArray) -> FloatArray:
    """A scalar path's value at ``t``."""
    return path.eval(t)[0][:, 0]


# --------------------------------------------------------------------------- pull plans


def _hand_time(travel_m: float) -> float:
    """The shortest minimum-jerk movement of ``travel_m`` within human speed and acceleration."""
    return max(_MJ_PEAK * travel_m / _V_HAND_MAX, math.sqrt(_MJ_ACC * travel_m / _A_HAND_MAX))


@dataclass
class _Plan:
    """The intended force level (N) of a person's deliberate pulls, before any body renders it."""

    level: _Path  # scalar, N
    windows: list[tuple[float, float]]
    peaks: list[float]
    holds: list[tuple[float, float]]  # (start, end) of each pull's hold
    final_fall: tuple[float, float, float]  # (t0, length, change) of the last release
    lead: float
    end: float  # end of the last pull
    params: dict[str, float | str]


def _plan(
    rng: np.random.Generator,
    kind: str,
    arch: _Archetype,
    *,
    gain_m_per_n: float,
    floor_n: float,
    cap_n: float,
    let_go: bool,
    min_lead: float,
    min_hold: tuple[float, float],
) -> _Plan:
    """Draw the timing and force of one (``sdp``) or two (``cddp``) deliberate pulls.

    ``gain_m_per_n`` converts force into hand travel (0 for force people) so that the hand's
    speed stays human; ``floor_n``/``cap_n`` bound the intended peak; ``min_hold`` reserves a
    hold in each pull (for slips).
    """
    params: dict[str, float | str] = {}
    level = _Path(1)
    lead = max(_u(rng, *arch.lead_s), min_lead)
    if rng.random() < arch.pretug_p:
        # a tentative pre-tug: the hesitant person tests the grip before the real pull
        pt_len, pt_gap = _u(rng, 0.15, 0.35), _u(rng, 0.1, 0.3)
        lead = max(lead, pt_len + pt_gap + max(0.02, min_lead))
        params["pretug_frac"] = _u(rng, 0.10, 0.25)
        params["pretug_start_s"] = lead - pt_gap - pt_len
        params["pretug_s"] = pt_len
    if kind == "sdp":
        lengths = [_u(rng, *arch.pull_s)]
        peaks = [_u(rng, *arch.force_n)]
        gap, residual = 0.0, 0.0
    else:
        lo, hi = max(arch.pull_s[0], 0.4), min(arch.pull_s[1], 1.5)
        lengths = [_u(rng, lo, hi), _u(rng, lo, hi)]
        p1 = _u(rng, *arch.force_n)
        if rng.random() < 0.6:
            style, gap, ratio = "double_tug", _u(rng, 0.15, 0.5), _u(rng, 0.8, 1.25)
        else:
            style, gap, ratio = "second_try", _u(rng, 0.4, 1.2), _u(rng, 1.0, 1.6)
        params["cddp_style"] = style
        params["second_over_first"] = ratio
        peaks = [p1, p1 * ratio]
        residual = _u(rng, 0.0, 0.15)
    peaks = [min(max(p, floor_n, PEAK_FORCE_N[0]), cap_n, PEAK_FORCE_N[1]) for p in peaks]
    residual_n = residual * peaks[0]
    windows: list[tuple[float, float]] = []
    holds: list[tuple[float, float]] = []
    final_fall = (0.0, 0.0, 0.0)
    t0 = lead
    n = len(peaks)
    for i, (length, peak) in enumerate(zip(lengths, peaks, strict=True)):
        start_level = residual_n if i == 1 else 0.0
        end_level = residual_n if (n == 2 and i == 0) else 0.0
        last = i == n - 1
        shape = _pick(rng, _SHAPES)
        if shape == "bell":
            r = _u(rng, 0.35, 0.65)
            f = 1.0 - r
        elif shape == "plateau":
            r, f = _u(rng, 0.15, 0.4), _u(rng, 0.15, 0.4)
        elif shape == "snap":
            r, f = _u(rng, 0.3, 0.7), _u(rng, 0.05, 0.12) / length
        else:
            r, f = _u(rng, 0.1, 0.25), _u(rng, 0.4, 0.7)
        rise_n, fall_n = peak - start_level, peak - end_level
        floor_r = max(0.1, _MJ_PEAK * rise_n / _RFD_MAX, _hand_time(gain_m_per_n * rise_n))
        t_rise = max(r * length, floor_r)
        if let_go and last:  # the release is the grip fading, not the hand moving
            t_fall = max(0.05, min(f * length, _u(rng, 0.05, 0.25)))
            floor_f = t_fall
        else:
            floor_f = max(0.05, _MJ_PEAK * fall_n / _RFD_RELEASE_MAX, _hand_time(gain_m_per_n * fall_n))
            t_fall = max(f * length, floor_f)
        if t_rise + t_fall > length - min_hold[i]:  # make room for the hold, down to the floors
            room = max(length - min_hold[i] - floor_r - floor_f, 0.0)
            spare = (t_rise - floor_r) + (t_fall - floor_f)
            scale = min(1.0, room / spare) if spare > 0 else 0.0
            t_rise = floor_r + (t_rise - floor_r) * scale
            t_fall = floor_f + (t_fall - floor_f) * scale
        hold = max(length - t_rise - t_fall, min_hold[i])
        length = t_rise + hold + t_fall
        # the rise in 1–3 overlapping sub-movements (corrective submovements of reaching)
        n_sub = 1 + int(rng.choice(3, p=np.asarray(arch.subs_p) / sum(arch.subs_p)))
        fr = rng.dirichlet(np.full(n_sub, 3.0)) if n_sub > 1 else np.ones(1)
        for j in range(n_sub):
            s0 = t0 + (t_rise * 0.45 * j / (n_sub - 1) if n_sub > 1 else 0.0)
            level.step(s0, t0 + t_rise - s0, float(fr[j]) * rise_n)
        drift = min(_u(rng, -0.12, 0.08) * peak, cap_n - peak, PEAK_FORCE_N[1] - peak) if hold > 0.1 else 0.0
        if drift:
            level.step(t0 + t_rise, hold, drift)
        fall = (t0 + t_rise + hold, t_fall, end_level - (peak + drift))
        level.step(*fall)
        final_fall = fall
        windows.append((t0, t0 + length))
        holds.append((t0 + t_rise, t0 + t_rise + hold))
        params[f"pull{i + 1}_shape"] = shape
        params[f"pull{i + 1}_peak_n"] = max(peak, peak + drift)
        params[f"pull{i + 1}_s"] = length
        t0 = t0 + length + gap
    if "pretug_frac" in params:
        _bell(level, float(params["pretug_start_s"]), float(params["pretug_s"]),
              float(params["pretug_frac"]) * peaks[0])
    if n == 2:
        params["gap_s"] = windows[1][0] - windows[0][1]
        params["gap_residual_n"] = residual_n
    params["lead_s"] = lead
    return _Plan(level, windows, [float(params[f"pull{i + 1}_peak_n"]) for i in range(n)],
                 holds, final_fall, lead, windows[-1][1], params)


# --------------------------------------------------------------------------- positive families


def _force_person(rng: np.random.Generator, kind: str, rate_hz: float, arch: _Archetype) -> BlindInteraction:
    """A force source: the intended force profile itself, leaning, swaying and trembling."""
    plan = _plan(rng, kind, arch, gain_m_per_n=0.0, floor_n=PEAK_FORCE_N[0], cap_n=PEAK_FORCE_N[1],
                 let_go=False, min_lead=0.02, min_hold=(0.0, 0.0))
    theta, phi = _lean(rng, arch.angle_max_deg), _u(rng, 0.0, 2 * math.pi)
    u = _unit_from_angles(theta, phi)
    trem_a, trem_w = _u(rng, *arch.tremor_frac), 2 * math.pi * _u(rng, *arch.tremor_hz)
    trem_p = _u(rng, 0.0, 2 * math.pi)
    sway_a, sway_w = _u(rng, 0.0, 0.06), 2 * math.pi * _u(rng, 0.5, 2.0)
    sway_p, sway_az = _u(rng, 0.0, 2 * math.pi), _u(rng, 0.0, 2 * math.pi)
    sway_dir = np.array([math.cos(sway_az), math.sin(sway_az), 0.0])
    extra = _Path(3)  # the grasp in the lead and the holding after the pull: small, any direction
    grasp_len = _u(rng, 0.04, max(0.05, plan.lead))
    _bell(extra, 0.0, grasp_len, _random_unit(rng) * _u(rng, 0.1, 0.6))
    tail = _u(rng, 0.0, 0.4)
    if tail > 0.02:
        _bell(extra, plan.end, tail, _random_unit(rng) * _u(rng, 0.0, 0.3))
    t_end = max(plan.end + tail, grasp_len)

    def fn(t: FloatArray) -> FloatArray:
        lv = np.maximum(_scalar(plan.level, t), 0.0)
        mag = lv * (1.0 + trem_a * np.sin(trem_w * t + trem_p))
        f = mag[:, None] * u + (lv * sway_a * np.sin(sway_w * t + sway_p))[:, None] * sway_dir
        return np.asarray(f + extra.eval(t)[0], dtype=np.float64)

    m = _sample_count(t_end, rate_hz)
    force = _cell_average(fn, m, rate_hz)
    target = max(plan.peaks)
    force *= target / max(float(np.max(np.linalg.norm(force, axis=1))), 1e-12)
    params = dict(plan.params)
    params.update(peak_n=target, lean_deg=math.degrees(theta), azimuth_deg=math.degrees(phi),
                  tremor_frac=trem_a, tremor_hz=trem_w / (2 * math.pi), sway_frac=sway_a, tail_s=tail)
    return _finish(kind, "force", rate_hz, m, plan.windows, force=force, params=params)


def _arm_like(
    rng: np.random.Generator, kind: str, rate_hz: float, arch: _Archetype, family: str
) -> BlindInteraction:
    """Arm, hand and slip people: a hand path and a grip, the arm closing the loop (eq. 13)."""
    k1 = _u(rng, *DRONE_FEEL_N_M)
    if family == "hand":
        k = float(np.clip(_u(rng, 300.0, 800.0) * _u(rng, *arch.k_scale), 250.0, 1000.0))
        b = float(np.clip(_u(rng, 10.0, 35.0) * _u(rng, *arch.b_scale), 8.0, 60.0))
        pull_only = False
    elif family == "arm":
        k = float(np.clip(_u(rng, 80.0, 300.0) * _u(rng, *arch.k_scale), 50.0, 450.0))
        b = float(np.clip(_u(rng, 3.0, 20.0) * _u(rng, *arch.b_scale), 2.0, 40.0))
        pull_only = bool(rng.random() < 0.5)
    else:
        k = float(np.clip(_u(rng, 120.0, 450.0) * _u(rng, *arch.k_scale), 80.0, 600.0))
        b = float(np.clip(_u(rng, 4.0, 25.0) * _u(rng, *arch.b_scale), 2.0, 40.0))
        pull_only = bool(rng.random() < 0.5)
    theta, phi = _lean(rng, arch.angle_max_deg), _u(rng, 0.0, 2 * math.pi)
    gain_z = 1.0 / k1 + 1.0 / k  # vertical hand travel per newton of intended pull
    cap = min(k1 * DEPTH_M[1], _TRAVEL_MAX * math.cos(theta) / gain_z)
    let_go = bool(rng.random() < 0.35)
    t_grasp = _u(rng, 0.05, 0.3)
    # slips: each needs a hold long enough to slip, re-catch and pull the slack back
    slips: list[tuple[int, float, float, float, float, float]] = []
    min_hold = [0.0, 0.0]
    if family == "slip":
        if kind == "sdp":
            hosts = [0, 0] if rng.random() < 0.2 else [0]
        else:
            hosts = [0, 1] if rng.random() < 0.2 else [int(rng.integers(2))]
        for h in hosts:
            slide = _u(rng, 0.01, 0.06)  # how far the hand slides along the payload
            t_slip = max(_u(rng, 0.03, 0.12), _MJ_PEAK * slide / _V_SLIDE_MAX)
            t_regrip, t_comp = _u(rng, 0.05, 0.15), _u(rng, 0.15, 0.3)
            slips.append((h, t_slip, t_regrip, t_comp, slide, _u(rng, 0.15, 0.5)))
            min_hold[h] += t_slip + t_regrip + t_comp + 0.05
    plan = _plan(rng, kind, arch, gain_m_per_n=gain_z / math.cos(theta), floor_n=k1 * DEPTH_M[0],
                 cap_n=cap, let_go=let_go, min_lead=0.5 * t_grasp, min_hold=(min_hold[0], min_hold[1]))
    lat = math.tan(theta) * np.array([math.cos(phi), math.sin(phi), 0.0])
    down = np.array([0.0, 0.0, 1.0])
    hand = _Path(3)
    lag = _u(rng, 0.2, 0.5) if family == "hand" else 0.0  # the lateral part comes late: toward the body
    for t0, length, dlev in plan.level.steps:
        if let_go and (t0, length) == plan.final_fall[:2]:
            continue  # the hand stays down; the grip lets go
        dz = dlev[0] * gain_z
        if lag and dz > 0:
            hand.step(t0, length, dz * down)
            hand.step(t0 + lag * length, (1 - lag) * length, dz * lat)
        else:
            hand.step(t0, length, dz * (down + lat))
    grip = _Path(1)
    grip.step(0.0, t_grasp, 1.0)
    if let_go:
        f0, flen, _ = plan.final_fall
        grip.step(f0, flen, -1.0)
        tail, t_end = 0.0, f0 + flen
    else:
        tail, fade = _u(rng, 0.0, 0.5), _u(rng, 0.05, 0.3)
        grip.step(plan.end + tail, fade, -1.0)
        t_end = plan.end + tail + fade
    if kind == "cddp" and rng.random() < 0.4:  # the grip loosens between the two pulls
        g0, g1 = plan.windows[0][1], plan.windows[1][0]
        loosen = _u(rng, 0.0, 0.6)
        grip.step(g0, 0.4 * (g1 - g0), -loosen)
        grip.step(g0 + 0.5 * (g1 - g0), 0.4 * (g1 - g0), loosen)
    settle = _random_unit(rng) * _u(rng, 0.0, 0.003)
    hand.step(0.5 * t_grasp, max(plan.lead - 0.5 * t_grasp, 0.02), settle)
    free = [h0 for h0, _ in plan.holds]  # the earliest a next slip may start in each pull's hold
    for i, (host, t_slip, t_regrip, t_comp, slide, g_min) in enumerate(slips):
        need = t_slip + t_regrip + t_comp + 0.05
        later = sum(s[1] + s[2] + s[3] + 0.05 for s in slips[i + 1:] if s[0] == host)
        h1 = plan.holds[host][1]
        ts = _u(rng, free[host], max(free[host], h1 - later - need))
        free[host] = ts + need
        h_now = hand.eval(np.array([ts]))[0][0]
        # the hand slides along the payload (≤ 1.5 m/s): the arm's stretch shortens by the slide
        back = h_now * min(slide / max(float(np.linalg.norm(h_now)), 1e-9), 0.7)
        hand.step(ts, t_slip, -back)
        hand.step(ts + t_slip + t_regrip, t_comp, back)  # re-caught, the person pulls the slack back in
        grip.step(ts, 0.7 * t_slip, -(1.0 - g_min))
        grip.step(ts + t_slip, t_regrip, 1.0 - g_min)
    trem_mm = _u(rng, *arch.tremor_mm)
    hand.wave(grip, _random_unit(rng) * trem_mm * 1e-3, 2 * math.pi * _u(rng, *arch.tremor_hz),
              _u(rng, 0.0, 2 * math.pi))
    m = _sample_count(t_end, rate_hz)
    t = np.arange(m, dtype=np.float64) / rate_hz
    pos, vel = hand.eval(t)
    g = np.clip(_scalar(grip, t), 0.0, 1.0)
    params = dict(plan.params)
    params.update(stiffness_n_m=k, damping_n_s_m=b, drone_feel_n_m=k1, lean_deg=math.degrees(theta),
                  azimuth_deg=math.degrees(phi), depth_m=max(plan.peaks) / k1, release="let_go" if let_go
                  else "relax", grasp_s=t_grasp, tail_s=tail, tremor_mm=trem_mm, slips=float(len(slips)),
                  held_still_peak_n=_held_still(pos, vel, g, k, b))
    return _finish(kind, family, rate_hz, m, plan.windows, hand=(pos, vel, g, k, b, pull_only), params=params)


def _held_still(pos: FloatArray, vel: FloatArray, g: FloatArray, k: float, b: float) -> float:
    """The peak force the arm would exert on a drone that did not move."""
    f = g * (k * np.linalg.norm(pos, axis=1) + b * np.linalg.norm(vel, axis=1))
    return float(np.max(f)) if f.size else 0.0


# --------------------------------------------------------------------------- negatives


def _knock(rng: np.random.Generator, family: str, rate_hz: float) -> BlindInteraction:
    """Impacts: short half-sine impulses, mostly downward."""
    impacts: list[tuple[float, float, float, FloatArray]] = []  # (t0, length, peak, direction)
    d = _unit_from_angles(math.radians(_u(rng, 0.0, 30.0)), _u(rng, 0.0, 2 * math.pi))

    def impact(t0: float, lo: float, hi: float, peak_lo: float, peak_hi: float) -> float:
        length = _u(rng, lo, hi)
        cap = KNOCK_IMPULSE_MAX_N_S * math.pi / (2 * length)  # impulse of a half-sine: 2/π·peak·length
        impacts.append((t0, length, _u(rng, peak_lo, min(peak_hi, cap)), d))
        return t0 + length

    if family == "hand_knock":
        end = impact(0.0, 0.015, 0.08, 5.0, 40.0)
    elif family == "object_knock":
        end = impact(0.0, 0.01, 0.04, 10.0, 40.0)
        for _ in range(1 + int(rng.integers(2))):  # bounces, each weaker
            _t0, last_len, last_peak, _d = impacts[-1]
            e = _u(rng, 0.2, 0.5)
            length = last_len * _u(rng, 0.8, 1.1)
            start = end + _u(rng, 0.02, 0.08)
            impacts.append((start, length, max(last_peak * last_len * e / length, 0.5), d))
            end = start + length
    else:
        end = impact(0.0, 0.015, 0.06, 5.0, 30.0)
        d = _unit_from_angles(math.radians(_u(rng, 0.0, 30.0)), _u(rng, 0.0, 2 * math.pi))
        t2 = _u(rng, 0.12, 0.4)
        end = impact(t2, 0.015, 0.06, 5.0, 30.0)

    def fn(t: FloatArray) -> FloatArray:
        f = np.zeros((t.size, 3))
        for t0, length, peak, di in impacts:
            f += (peak * _half_sine(t, t0, length))[:, None] * di
        return f

    m = _sample_count(end, rate_hz)
    params: dict[str, float | str] = {
        "impacts": float(len(impacts)),
        "impact_max_s": max(i[1] for i in impacts),
        "peak_n": max(i[2] for i in impacts),
        "impulse_n_s": sum(2 / math.pi * i[1] * i[2] for i in impacts),
        "impulse_max_n_s": max(2 / math.pi * i[1] * i[2] for i in impacts),
    }
    return _finish("knock", family, rate_hz, m, [], force=_cell_average(fn, m, rate_hz), params=params)


def _profile_force(
    rng: np.random.Generator, kind: str, family: str, rate_hz: float, length: float, peak: float,
    direction: FloatArray, *, rise: float, fall: float, ripple: tuple[float, float] = (0.0, 0.0),
    ripple_hz: tuple[float, float] = (10.0, 40.0), extra: _Path | None = None, t_end: float | None = None,
    params: dict[str, float | str] | None = None,
) -> BlindInteraction:
    """A ramp–hold–release force of ``peak`` along ``direction``, with an optional friction ripple."""
    env = _Path(1)
    t_r, t_f = max(rise * length, 0.02), max(fall * length, 0.02)
    env.step(0.0, t_r, 1.0)
    env.step(max(length - t_f, t_r), t_f, -1.0)
    rip_a, rip_w, rip_p = _u(rng, *ripple), 2 * math.pi * _u(rng, *ripple_hz), _u(rng, 0.0, 2 * math.pi)

    def fn(t: FloatArray) -> FloatArray:
        e = np.maximum(_scalar(env, t), 0.0) * (1.0 + rip_a * np.sin(rip_w * t + rip_p))
        f = (peak * e)[:, None] * direction
        return np.asarray(f + extra.eval(t)[0] if extra is not None else f, dtype=np.float64)

    end = max(length, t_end or 0.0)
    m = _sample_count(end, rate_hz)
    force = _cell_average(fn, m, rate_hz)
    force *= peak / max(float(np.max(np.linalg.norm(force, axis=1))), 1e-12)  # the crest is the peak
    p = dict(params or {})
    p.update(peak_n=peak, contact_s=end, ripple_frac=rip_a)
    return _finish(kind, family, rate_hz, m, [], force=force, params=p)


def _push(rng: np.random.Generator, family: str, rate_hz: float) -> BlindInteraction:
    """Pushes: up, sideways, or a quick shove; never a sustained downward pull."""
    if family == "push_up":
        tilt, az = math.radians(_u(rng, 0.0, 30.0)), _u(rng, 0.0, 2 * math.pi)
        d = np.array([math.sin(tilt) * math.cos(az), math.sin(tilt) * math.sin(az), -math.cos(tilt)])
        return _profile_force(rng, "push", family, rate_hz, _u(rng, 0.3, 3.0), _u(rng, 1.0, 10.0), d,
                              rise=_u(rng, 0.1, 0.4), fall=_u(rng, 0.1, 0.4), ripple=(0.0, 0.04),
                              ripple_hz=(6.0, 12.0), params={"tilt_from_up_deg": math.degrees(tilt)})
    if family == "shove":
        el, az = math.radians(_u(rng, -30.0, 10.0)), _u(rng, 0.0, 2 * math.pi)
        d = np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])
        r = _u(rng, 0.3, 0.6)
        return _profile_force(rng, "push", family, rate_hz, _u(rng, 0.15, 0.5), _u(rng, 3.0, 15.0), d,
                              rise=r, fall=1.0 - r, params={"elevation_down_deg": math.degrees(el)})
    # push_side: a hand grabs the payload and moves it sideways
    k, b = _u(rng, 100.0, 500.0), _u(rng, 5.0, 20.0)
    reach, el, az = _u(rng, 0.03, 0.15), math.radians(_u(rng, -25.0, 10.0)), _u(rng, 0.0, 2 * math.pi)
    move = np.array([math.cos(az), math.sin(az), math.tan(el)]) * reach
    t_grasp = _u(rng, 0.05, 0.2)
    t_move = max(_u(rng, 0.15, 0.8), _MJ_PEAK * float(np.linalg.norm(move)) / _V_HAND_MAX)
    hold = _u(rng, 0.0, 1.5)
    hand, grip = _Path(3), _Path(1)
    grip.step(0.0, t_grasp, 1.0)
    t0 = 0.6 * t_grasp
    hand.step(t0, t_move, move)
    t1 = t0 + t_move + hold
    if rng.random() < 0.5:
        fade = _u(rng, 0.05, 0.2)
        grip.step(t1, fade, -1.0)
        t_end, release = t1 + fade, "let_go"
    else:
        t_ret = max(_u(rng, 0.15, 0.8), _MJ_PEAK * float(np.linalg.norm(move)) / _V_HAND_MAX)
        fade = _u(rng, 0.05, 0.2)
        hand.step(t1, t_ret, -move)
        grip.step(t1 + t_ret, fade, -1.0)
        t_end, release = t1 + t_ret + fade, "return"
    hand.wave(grip, _random_unit(rng) * _u(rng, 0.1, 0.5) * 1e-3, 2 * math.pi * _u(rng, 8.0, 12.0),
              _u(rng, 0.0, 2 * math.pi))
    return _hand_negative("push", family, rate_hz, hand, grip, t_end, k, b, False,
                          {"reach_m": reach, "elevation_down_deg": math.degrees(el), "release": release})


def _hand_negative(
    kind: str, family: str, rate_hz: float, hand: _Path, grip: _Path, t_end: float, k: float, b: float,
    pull_only: bool, params: dict[str, float | str],
) -> BlindInteraction:
    """Sample a hand-in-the-loop negative."""
    m = _sample_count(t_end, rate_hz)
    t = np.arange(m, dtype=np.float64) / rate_hz
    pos, vel = hand.eval(t)
    g = np.clip(_scalar(grip, t), 0.0, 1.0)
    p = dict(params)
    p.update(stiffness_n_m=k, damping_n_s_m=b, contact_s=m / rate_hz,
             held_still_peak_n=_held_still(pos, vel, g, k, b))
    return _finish(kind, family, rate_hz, m, [], hand=(pos, vel, g, k, b, pull_only), params=p)


def _brush(rng: np.random.Generator, family: str, rate_hz: float) -> BlindInteraction:
    """A glancing, mostly horizontal contact with friction and stick-slip."""
    az = _u(rng, 0.0, 2 * math.pi)
    vert = _u(rng, -0.3, 0.3)
    d = np.array([math.cos(az), math.sin(az), vert])
    if family == "sleeve":
        length, peak = _u(rng, 0.15, 0.8), _u(rng, 0.5, 2.5)
    else:
        length, peak = _u(rng, 0.1, 0.5), _u(rng, 1.0, 5.0)
    r = _u(rng, 0.3, 0.7)
    return _profile_force(rng, "brush", family, rate_hz, length, peak, d / float(np.linalg.norm(d)),
                          rise=r, fall=1.0 - r, ripple=(0.1, 0.4), ripple_hz=(10.0, 40.0),
                          params={"vertical_over_horizontal": vert})


def _collision(rng: np.random.Generator, family: str, rate_hz: float) -> BlindInteraction:
    """A stiff (pole) or soft (walker) horizontal impact, perhaps followed by a scrape."""
    el, az = math.radians(_u(rng, -20.0, 20.0)), _u(rng, 0.0, 2 * math.pi)
    d = np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])
    if family == "pole":
        length = _u(rng, 0.02, 0.12)
        peak = _u(rng, 3.0, min(30.0, 1.2 * math.pi / (2 * length)))
        extra = _Path(3)
        t_end = length
        scrape = 0.0
        if rng.random() < 0.6:
            start, scrape = length + _u(rng, 0.0, 0.05), _u(rng, 0.2, 1.5)
            level = _u(rng, 0.5, 3.0)
            sd = np.array([d[0], d[1], 0.0]) + np.array([0.0, 0.0, _u(rng, -0.3, 0.3)])
            extra.step(start, 0.3 * scrape, sd * level)
            extra.step(start + 0.7 * scrape, 0.3 * scrape, -sd * level)
            extra.wave(_bell_path(start, scrape), sd * level * _u(rng, 0.1, 0.3),
                       2 * math.pi * _u(rng, 10.0, 40.0), _u(rng, 0.0, 2 * math.pi))
            t_end = start + scrape

        def fn(t: FloatArray) -> FloatArray:
            return np.asarray((peak * _half_sine(t, 0.0, length))[:, None] * d + extra.eval(t)[0],
                              dtype=np.float64)

        m = _sample_count(t_end, rate_hz)
        params: dict[str, float | str] = {"peak_n": peak, "impact_s": length, "scrape_s": scrape,
                                          "impulse_n_s": 2 / math.pi * peak * length,
                                          "elevation_down_deg": math.degrees(el)}
        force = _cell_average(fn, m, rate_hz)
        return _finish("collision", family, rate_hz, m, [], force=force, params=params)
    length = _u(rng, 0.1, 0.4)
    peak = _u(rng, 3.0, min(20.0, 2.5 * math.pi / (2 * length)))
    r = _u(rng, 0.3, 0.6)
    return _profile_force(rng, "collision", family, rate_hz, length, peak, d, rise=r, fall=1.0 - r,
                          params={"elevation_down_deg": math.degrees(el), "impact_s": length})


def _bell_path(t0: float, length: float) -> _Path:
    """A scalar envelope that rises and falls over [t0, t0 + length]."""
    p = _Path(1)
    _bell(p, t0, length, 1.0)
    return p


def _steady(rng: np.random.Generator, family: str, rate_hz: float) -> BlindInteraction:
    """A hand that holds the payload still for a moment, drifting a little."""
    k, b = _u(rng, 100.0, 600.0), _u(rng, 5.0, 30.0)
    t_in, hold, t_out = _u(rng, 0.05, 0.3), _u(rng, 0.3, 3.0), _u(rng, 0.05, 0.3)
    hand, grip = _Path(3), _Path(1)
    grip.step(0.0, t_in, 1.0)
    grip.step(t_in + hold, t_out, -1.0)
    az, lateral = _u(rng, 0.0, 2 * math.pi), _u(rng, 0.0, 0.015)
    drift = np.array([lateral * math.cos(az), lateral * math.sin(az), _u(rng, -0.015, 0.01)])
    hand.step(0.5 * t_in, 0.5 * t_in + hold, drift)
    hand.wave(grip, _random_unit(rng) * _u(rng, 0.1, 1.0) * 1e-3, 2 * math.pi * _u(rng, 6.0, 12.0),
              _u(rng, 0.0, 2 * math.pi))
    return _hand_negative("steady", family, rate_hz, hand, grip, t_in + hold + t_out, k, b,
                          bool(rng.random() < 0.5), {"hold_s": hold, "drift_down_m": float(drift[2])})


# --------------------------------------------------------------------------- assembly


def _finish(
    kind: str, family: str, rate_hz: float, m: int, windows: list[tuple[float, float]], *,
    force: FloatArray | None = None,
    hand: tuple[FloatArray, FloatArray, FloatArray, float, float, bool] | None = None,
    params: dict[str, float | str],
) -> BlindInteraction:
    """Build the record; ``duration_s`` is m samples so that m = round(duration_s · rate_hz)."""
    duration = m / rate_hz
    pulls = tuple((float(a), float(min(b, duration))) for a, b in windows)
    if hand is not None:
        pos, vel, g, k, b, pull_only = hand
        return BlindInteraction(kind, family, rate_hz, duration, pulls, pos, vel, k, b, g, pull_only,
                                None, params)
    assert force is not None
    return BlindInteraction(kind, family, rate_hz, duration, pulls, None, None, 0.0, 0.0, None, False,
                            force, params)


def draw(
    rng: np.random.Generator, kind: str, rate_hz: float, *, family: str | None = None
) -> BlindInteraction:
    """Draw one interaction of ``kind`` sampled at ``rate_hz`` (family at random when None).

    For positives ``family`` is one of :data:`FAMILIES`; for negatives one of
    ``NEGATIVE_FAMILIES[kind]``. Raises ValueError naming ``kind``, ``family`` or ``rate_hz``.
    """
    if kind not in KINDS_POSITIVE + KINDS_NEGATIVE:
        raise ValueError(f"kind {kind!r} is not one of {KINDS_POSITIVE + KINDS_NEGATIVE}")
    try:
        rate = float(rate_hz)
    except (TypeError, ValueError):
        rate = math.nan
    if not (math.isfinite(rate) and rate > 0):
        raise ValueError(f"rate_hz must be a positive finite number, got {rate_hz!r}")
    names = tuple(FAMILIES) if kind in KINDS_POSITIVE else NEGATIVE_FAMILIES[kind]
    if family is not None and family not in names:
        raise ValueError(f"family {family!r} is not one of {names} for kind {kind!r}")
    fam = family if family is not None else _pick(rng, names)
    if kind in KINDS_POSITIVE:
        arch_name = _pick(rng, tuple(ARCHETYPES))
        arch = ARCHETYPES[arch_name]
        if fam == "force":
            out = _force_person(rng, kind, rate, arch)
        else:
            out = _arm_like(rng, kind, rate, arch, fam)
        out.params["archetype"] = arch_name
        return out
    if kind == "knock":
        return _knock(rng, fam, rate)
    if kind == "push":
        return _push(rng, fam, rate)
    if kind == "brush":
        return _brush(rng, fam, rate)
    if kind == "collision":
        return _collision(rng, fam, rate)
    return _steady(rng, fam, rate)
