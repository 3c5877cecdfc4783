"""People: the human arm as a spring–damper, and the three interaction profiles (ISPs).

The arm (paper §3, eqs. 11–13) joins the hand to the payload point of the drone (below its
centre of gravity): ``F_h = K_2 (x_h − x) + b_2 (ẋ_h − ẋ)`` while the hand holds it, plus, for a
twist, a rotational spring–damper ``τ = K_ψ (ψ_h − ψ) + b_ψ (ψ̇_h − ψ̇)``. The hand follows a
motion profile:

* **SDP** — grab, one smooth downward pull of the hand (raised cosine or minimum jerk, down and
  back, 0.5–1.2 s), let go;
* **CDDP** — two such pulls with the hand held 0.25–0.8 s between them;
* **SYT** — grab, after 0.1–0.3 s turn the hand in yaw (0.25–0.5 s, minimum jerk) so that the
  base drone's yaw swings 0.26–0.40 rad, then loosen the grip and let go; the whole contact
  lasts 0.8–1.6 s, as in the real flights (a quick turn, then a slow return). The hand also
  lifts by a centimetre or two (the real flights show the drone rising 1–2 cm during a twist)
  and wobbles sideways by 0.5–2 cm, which tilts the drone a little.

Each :class:`Person` is drawn from a seeded generator: arm stiffness and damping, durations,
gaps, a small sideways part of the pull, and a force scale within ±8 % (paper §3: peak forces
within 10 % between people). The pull depth of the hand is chosen so that the peak pull force
on the **base** airframe is the nominal force times that scale; the yaw amplitude so that the
base's yaw swing is the person's target swing.

**Families.** The people above are the ``classic`` family, the one the paper describes (an arm
pulling with a smooth bump). ``PeopleConfig.families`` draws each person from several families
that differ in kind (docs/simulator.md says why each exists):

* ``trapezoid`` — a force that ramps, holds and releases (someone waiting for the gripper);
* ``fast-slow`` — a quick firm tug, then a slow let-up (the real QDrone pull came back slowly);
* ``hesitant`` — a tentative partial pull, a pause, then the real one;
* ``slip`` — a grab whose grip slips part-way and takes hold again (gloves, a wet payload);
* ``hand`` — the hand's motion prescribed and the arm (stiff or soft, gloved) in the loop,
  so the force depends on the airframe;
* ``blind`` — :mod:`companion.sim.blind_people`, written without reading this module: a
  held-out judge, never for training.

Outside ``classic``, a pull lasts 0.4–4 s (CDDP: 0.4–2 s each), draws the base down 5–25 cm
(log-uniform; the force that takes is kept within a seventh to three times the nominal force),
is pulled at 0–45° from the vertical (:data:`MAX_PULL_ANGLE`: a sideways part of up to 100 %,
someone standing beside the drone rather than under it) and has a physiological tremor of
6–11 Hz. (Shallower than 5 cm
a pull is inside the real hover's own e_z spread, σ 2 cm: no detector can call it without
calling the hover.)

Two models of how the person behaves on another airframe (``PeopleConfig.model``):

* ``"force"`` (default) — the paper's assumption (§3, eq. 12): the person's *force* profile
  does not depend on the airframe. The force and twist torque the person's arm produces on the
  base (computed with the base's loops, as for the calibration) are applied unchanged, at the
  payload point, to whatever airframe is simulated. On the base itself this is the arm's force
  on a hovering base, without the hover's small motions fed back.
* ``"hand"`` — the person's *hand motion* does not depend on the airframe: the spring–damper
  arm stays in the loop, so a stiffer airframe feels a larger force. A stress test of the TID,
  whose derivation assumes equal forces.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Literal

import numpy as np
from numpy.typing import NDArray

from companion.profile import Loop
from companion.sim.dynamics import Contact, discretise

Array = NDArray[np.float64]

MAX_PULL_ANGLE = math.radians(45.0)
"""Outside ``classic``, a pull's angle from the vertical is drawn uniformly up to this: a person
beside the drone, reaching up and across, pulls at up to 45°. (At the 35 % it was, about 19°,
every network trained on these people learnt to veto a pull that tilts the drone: the blind
judge's pulls that tilted the base 5-13° were missed at P 0.01 to 0.47, and the same networks
gave most of them P 0.7 to 0.99 with the tilt and ‖a‖ clipped to the hover's: bench/veto.py.)"""

InteractionKind = Literal["sdp", "cddp", "syt"]

__all__ = [
    "BASE_ALTITUDE",
    "BASE_YAW",
    "FAMILIES",
    "MAX_PULL_ANGLE",
    "OWN_FAMILIES",
    "Habits",
    "HandProfile",
    "InteractionKind",
    "PeopleConfig",
    "Person",
    "draw_person",
    "hand_profile",
]

# The base airframe's altitude and yaw loops (airframes/qdrone-base.yaml; a test keeps them
# equal): people are calibrated on it whichever airframe is simulated.
BASE_ALTITUDE = Loop(K_c=75.0, K_d=13.0, K_eq=0.1415, T_p=0.0224, T_1=0.2776, tau=0.0656,
                     inertia=1.0, assumed=False)
BASE_YAW = Loop(K_c=1.32, K_d=0.98, K_eq=20.0, T_p=0.0224, T_1=1.7, tau=0.015, inertia=0.0148,
                assumed=True)

#: the families of people (see the module docstring), by name
FAMILIES: dict[str, str] = {
    "classic": "an arm pulling with a smooth 0.5-1.2 s bump (the paper's people)",
    "trapezoid": "a force that ramps, holds and releases",
    "fast-slow": "a quick firm tug, then a slow let-up",
    "hesitant": "a tentative partial pull, a pause, then the real one",
    "slip": "a grip that slips part-way and takes hold again",
    "hand": "the hand's motion prescribed, a stiff or soft arm in the loop",
    "blind": "companion.sim.blind_people, written blind from the paper (a held-out judge)",
}
#: the families this module writes (every one but the blind judge)
OWN_FAMILIES: tuple[str, ...] = tuple(f for f in FAMILIES if f != "blind")

_CAL_RATE_HZ = 1000.0  # calibration rate: a person does not depend on the simulation rate
_GRIP_RAMP_S = 0.03


@dataclass(frozen=True, slots=True)
class PeopleConfig:
    """Nominal forces and the base loops the people are calibrated on.

    ``pull_force_n``: nominal peak pull force on the base (N); with the drawn people (pulls of
    0.5–1.2 s) it gives base e_z excursions of 0.1–0.4 m (see docs/simulator.md).
    ``stiffness_n_m``/``damping_n_s_m``: the range of arm stiffness K_2 and damping b_2.
    ``model``: ``"force"`` (the same force on every airframe) or ``"hand"`` (the same hand
    motion), see the module docstring. ``families``: the families people are drawn from (each
    equally likely); ``("classic",)`` draws exactly the people of earlier versions.
    """

    model: Literal["force", "hand"] = "force"
    families: tuple[str, ...] = ("classic",)
    pull_force_n: float = 7.0
    stiffness_n_m: tuple[float, float] = (20.0, 60.0)
    damping_n_s_m: tuple[float, float] = (2.0, 6.0)
    base_altitude: Loop = BASE_ALTITUDE
    base_yaw: Loop = BASE_YAW


@dataclass(frozen=True, slots=True)
class Person:
    """One person's arm and habits."""

    stiffness: float  # K_2, N/m
    damping: float  # b_2, N·s/m
    yaw_stiffness: float  # K_ψ, N·m/rad
    yaw_damping: float  # b_ψ, N·m·s/rad
    force_scale: float  # peak pull force on the base / nominal
    shape: Literal["raised-cosine", "minimum-jerk"]
    pull_s: float
    hold_s: float  # hand held after the (last) pull before letting go
    gap_s: float  # CDDP: between the two pulls
    second_scale: float  # CDDP: depth of the second pull / the first
    second_duration_scale: float
    lateral: float  # sideways part of the pull (fraction of the depth)
    lateral_azimuth: float  # its direction, rad from north
    twist_s: float  # grab to let go
    twist_settle_s: float  # grab to the start of the turn
    twist_turn_s: float  # the turn itself; the rest of twist_s the grip eases off
    twist_target_rad: float  # yaw swing on the base
    twist_sign: float  # +1 clockwise from above (NED yaw up), −1
    twist_lift_m: float  # the hand's upward drift during a twist
    twist_wobble_m: float  # sideways hand motion during the turn (tilts the drone a little)
    twist_wobble_azimuth: float
    habits: Habits | None = None  # a non-classic family's pull (None: classic)


@dataclass(frozen=True, slots=True)
class Habits:
    """How a person of a non-classic family pulls (SDP, CDDP); times in s, fractions 0..1."""

    family: str
    duration_s: float  # one pull (CDDP: the first)
    depth_m: float  # the base's e_z excursion it aims at
    rise: float  # fraction of the pull spent pressing in
    fall: float  # fraction spent letting go
    stage: float  # hesitant: the first stage's level; slip: the level the grip slips to
    stage_at: float  # hesitant: the first stage's length; slip: when it slips (fractions)
    tremor: float  # relative amplitude of the hand's tremor
    tremor_hz: float
    tremor_phase: float
    lateral: float  # sideways part (fraction of the downward force)
    lateral_azimuth: float
    gap_s: float  # CDDP: let-up between the pulls
    second_scale: float  # CDDP: the second pull's force / the first's
    second_duration_scale: float
    stiffness: float  # the hand family's arm, N/m
    damping: float  # N·s/m
    seed: int  # the blind family: the seed of its own generator


@dataclass(frozen=True, slots=True)
class HandProfile:
    """A hand motion ready to be placed in time (see :meth:`contact`).

    ``depth_m`` is the calibrated pull depth (SDP/CDDP) and ``yaw_amplitude_rad`` the hand's
    yaw turn (SYT); ``pulls`` the (start, end) of each pull relative to the grab (s).
    """

    kind: InteractionKind
    person: Person
    duration_s: float
    depth_m: float
    yaw_amplitude_rad: float
    pulls: tuple[tuple[float, float], ...]
    hand_ned: Array  # (m, 3) displacement from the grab point
    hand_vel_ned: Array
    hand_yaw: Array
    hand_yaw_rate: Array
    grip: Array
    force_ned: Array  # (m, 3) the arm's force on the base (N, NED): used by the "force" model
    torque_yaw: Array  # (m,) the arm's yaw torque on the base (N·m)
    model: Literal["force", "hand"] = "force"

    def contact(self, k0: int) -> Contact:
        """The arm as a :class:`Contact` starting at sample ``k0``."""
        m = self.grip.shape[0]
        yaw_k = self.person.yaw_stiffness if self.kind == "syt" else 0.0
        yaw_b = self.person.yaw_damping if self.kind == "syt" else 0.0
        return Contact(
            k0=k0, k1=k0 + m, stiffness=self.person.stiffness, damping=self.person.damping,
            yaw_stiffness=yaw_k, yaw_damping=yaw_b, hand_ned=self.hand_ned,
            hand_vel_ned=self.hand_vel_ned, hand_yaw=self.hand_yaw,
            hand_yaw_rate=self.hand_yaw_rate, grip=self.grip, pull_only=self.kind != "syt",
            force_ned=self.force_ned if self.model == "force" else None,
            torque_yaw=self.torque_yaw if self.model == "force" else None,
        )


def draw_person(rng: np.random.Generator, config: PeopleConfig | None = None) -> Person:
    """Draw one person (every field from ``rng``, in a fixed order)."""
    cfg = config if config is not None else PeopleConfig()
    u = rng.uniform
    return Person(
        stiffness=float(u(*cfg.stiffness_n_m)),
        damping=float(u(*cfg.damping_n_s_m)),
        yaw_stiffness=float(u(0.4, 1.2)),
        yaw_damping=float(u(0.01, 0.04)),
        force_scale=float(u(0.92, 1.08)),
        shape="raised-cosine" if rng.random() < 0.5 else "minimum-jerk",
        pull_s=float(u(0.5, 1.2)),
        hold_s=float(u(0.0, 0.15)),
        gap_s=float(u(0.25, 0.8)),
        second_scale=float(u(0.85, 1.1)),
        second_duration_scale=float(u(0.85, 1.15)),
        lateral=float(u(0.0, 0.15)),
        lateral_azimuth=float(u(-math.pi, math.pi)),
        twist_s=float(u(0.8, 1.6)),
        twist_settle_s=float(u(0.1, 0.3)),
        twist_turn_s=float(u(0.25, 0.5)),
        twist_target_rad=float(u(0.26, 0.40)),
        twist_sign=1.0 if rng.random() < 0.6 else -1.0,
        twist_lift_m=float(u(-0.005, 0.025)),
        twist_wobble_m=float(u(0.005, 0.02)),
        twist_wobble_azimuth=float(u(-math.pi, math.pi)),
        habits=_draw_habits(rng, cfg.families),
    )


def _draw_habits(rng: np.random.Generator, families: tuple[str, ...]) -> Habits | None:
    """A non-classic family's habits, drawn after the classic fields (so that ``("classic",)``
    draws exactly what it always drew, and nothing more)."""
    if tuple(families) == ("classic",):
        return None
    unknown = [f for f in families if f not in FAMILIES]
    if unknown or not families:
        raise ValueError(f"unknown people families {unknown}; expected names from {list(FAMILIES)}")
    family = str(families[int(rng.integers(len(families)))])
    if family == "classic":
        return None
    u = rng.uniform

    def log_u(a: float, b: float) -> float:
        return float(math.exp(u(math.log(a), math.log(b))))

    return Habits(
        family=family, duration_s=log_u(0.4, 4.0), depth_m=log_u(0.05, 0.25),
        rise=float(u(0.1, 0.4)), fall=float(u(0.1, 0.45)), stage=float(u(0.15, 0.6)),
        stage_at=float(u(0.2, 0.55)), tremor=float(u(0.0, 0.08)), tremor_hz=float(u(6.0, 11.0)),
        tremor_phase=float(u(0.0, 2.0 * math.pi)), lateral=math.tan(float(u(0.0, MAX_PULL_ANGLE))),
        lateral_azimuth=float(u(-math.pi, math.pi)), gap_s=float(u(0.2, 1.2)),
        second_scale=float(u(0.6, 1.3)), second_duration_scale=float(u(0.6, 1.5)),
        stiffness=log_u(15.0, 150.0), damping=float(u(1.0, 10.0)),
        seed=int(rng.integers(2**62)),
    )


def hand_profile(person: Person, kind: InteractionKind, rate_hz: float,
                 config: PeopleConfig | None = None) -> HandProfile:
    """The person's hand for one interaction, calibrated on the base, sampled at ``rate_hz``."""
    cfg = config if config is not None else PeopleConfig()
    if kind == "syt":
        return _twist(person, rate_hz, cfg)
    if person.habits is not None:
        if person.habits.family == "blind":
            return _blind(person, kind, rate_hz)
        return _wide(person, person.habits, kind, rate_hz, cfg)
    pulls = [(0.0, person.pull_s, 1.0)]
    if kind == "cddp":
        start = person.pull_s + person.gap_s
        pulls.append((start, start + person.pull_s * person.second_duration_scale, person.second_scale))
    duration = pulls[-1][1] + person.hold_s + _GRIP_RAMP_S

    def down(rate: float) -> tuple[Array, Array, Array]:
        t = np.arange(round(duration * rate)) / rate
        s = np.zeros_like(t)
        ds = np.zeros_like(t)
        for a, b, scale in pulls:
            x, dx = _bump(person.shape, (t - a) / (b - a))
            s += scale * x
            ds += scale * dx / (b - a)
        return t, s, ds

    # depth from the base: the force is linear in the depth, so one run at depth 1 m suffices
    t_c, s_c, ds_c = down(_CAL_RATE_HZ)
    grip_c = _grip(t_c, duration)
    force = _arm_on_loop(cfg.base_altitude, _CAL_RATE_HZ, -s_c, -ds_c, grip_c,
                         person.stiffness, person.damping, pull_only=True)
    depth = cfg.pull_force_n * person.force_scale / float(np.max(-force))

    t, s, ds = down(rate_hz)
    side_n, side_e = math.cos(person.lateral_azimuth), math.sin(person.lateral_azimuth)
    lat = person.lateral * depth
    hand = np.stack([lat * side_n * s, lat * side_e * s, depth * s], axis=1)
    vel = np.stack([lat * side_n * ds, lat * side_e * ds, depth * ds], axis=1)
    zeros = np.zeros_like(t)
    grip = _grip(t, duration)
    # the force on the base: up-positive on the loop, along the (slightly slanted) pull line
    down_n = -_arm_on_loop(cfg.base_altitude, rate_hz, -depth * s, -depth * ds, grip,
                           person.stiffness, person.damping, pull_only=True)
    force = np.stack([person.lateral * side_n * down_n, person.lateral * side_e * down_n, down_n],
                     axis=1)
    return HandProfile(
        kind=kind, person=person, duration_s=duration, depth_m=depth, yaw_amplitude_rad=0.0,
        pulls=tuple((a, b) for a, b, _ in pulls), hand_ned=hand, hand_vel_ned=vel,
        hand_yaw=zeros, hand_yaw_rate=zeros.copy(), grip=grip, force_ned=force,
        torque_yaw=zeros.copy(), model=cfg.model,
    )


def _twist(person: Person, rate_hz: float, cfg: PeopleConfig) -> HandProfile:
    settle, turn_s = person.twist_settle_s, person.twist_turn_s
    duration = max(person.twist_s, settle + turn_s + 0.15)
    release = duration - settle - turn_s

    def turn(rate: float) -> tuple[Array, Array, Array, Array]:
        t = np.arange(round(duration * rate)) / rate
        x, dx = _ramp((t - settle) / turn_s)
        grip = np.clip((duration - t) / release, 0.0, 1.0)  # eases off after the turn
        grip = np.minimum(grip, np.clip(t / _GRIP_RAMP_S, 0.0, 1.0))
        return t, x, dx / turn_s, grip

    _, x_c, dx_c, grip_c = turn(_CAL_RATE_HZ)
    swing = _arm_on_loop(cfg.base_yaw, _CAL_RATE_HZ, x_c, dx_c, grip_c,
                         person.yaw_stiffness, person.yaw_damping, output="x")
    amplitude = person.twist_target_rad / float(np.max(np.abs(swing)))

    t, x, dx, grip = turn(rate_hz)
    sign = person.twist_sign
    lift = person.twist_lift_m
    w, dw = _bump("raised-cosine", (t - settle) / turn_s)
    wobble = person.twist_wobble_m
    wn, we = wobble * math.cos(person.twist_wobble_azimuth), wobble * math.sin(person.twist_wobble_azimuth)
    hand = np.stack([wn * w, we * w, -lift * x], axis=1)
    vel = np.stack([wn * dw / turn_s, we * dw / turn_s, -lift * dx], axis=1)
    hand_yaw, hand_yaw_rate = sign * amplitude * x, sign * amplitude * dx
    # the force and torque on the base: the lift through the altitude loop, the wobble against
    # a drone that barely follows it sideways, the twist through the yaw loop
    up = _arm_on_loop(cfg.base_altitude, rate_hz, lift * x, lift * dx, grip,
                      person.stiffness, person.damping)
    force = np.stack([grip * person.stiffness * hand[:, 0], grip * person.stiffness * hand[:, 1],
                      -up], axis=1)
    torque = _arm_on_loop(cfg.base_yaw, rate_hz, hand_yaw, hand_yaw_rate, grip,
                          person.yaw_stiffness, person.yaw_damping)
    return HandProfile(
        kind="syt", person=person, duration_s=duration, depth_m=0.0,
        yaw_amplitude_rad=sign * amplitude, pulls=((settle, settle + turn_s),), hand_ned=hand,
        hand_vel_ned=vel, hand_yaw=hand_yaw, hand_yaw_rate=hand_yaw_rate, grip=grip,
        force_ned=force, torque_yaw=torque, model=cfg.model,
    )

# ----------------------------------------------------------------------------- wide families


def _windows(h: Habits, kind: InteractionKind) -> list[tuple[float, float, float]]:
    """(start, end, scale) of each pull, s from the grab."""
    if kind == "sdp":
        return [(0.0, h.duration_s, 1.0)]
    first = min(h.duration_s, 2.0)
    second = float(np.clip(first * h.second_duration_scale, 0.4, 2.0))
    start = first + h.gap_s
    return [(0.0, first, 1.0), (start, start + second, h.second_scale)]


def _shape(h: Habits, t: Array, length: float) -> Array:
    """One pull's force (or hand depth) on ``t`` ∈ [0, length] s, peak 1, zero outside."""
    x = t / length
    rise, fall = h.rise, h.fall
    up, _ = _ramp(x / rise)
    down, _ = _ramp((1.0 - x) / fall)
    g = np.minimum(up, down)  # a smooth trapezoid
    if h.family == "fast-slow":
        quick = 0.3 * rise  # 3-12 % of the pull pressing in, the rest letting up
        up, _ = _ramp(x / quick)
        down, _ = _ramp((1.0 - x) / (1.0 - quick))
        g = np.minimum(up, down)
    elif h.family == "hesitant":
        a = h.stage_at  # a first, partial stage, then the real pull
        first, _ = _ramp(x / (0.4 * a))
        second, _ = _ramp((x - a) / max(rise * (1.0 - a), 0.05))
        g = np.minimum(h.stage * first + (1.0 - h.stage) * second, down)
    elif h.family == "slip":
        at = h.stage_at  # the grip slips to h.stage within 40 ms, takes hold 0.1-0.4 s later
        slip_s = 0.04 / length
        regrab = (0.1 + 0.3 * h.rise) / length
        dip, _ = _ramp((x - at) / slip_s)
        back, _ = _ramp((x - at - slip_s - 0.5 * regrab) / regrab)
        g = g * (1.0 - (1.0 - h.stage) * dip * (1.0 - back))
    inside = (x >= 0.0) & (x <= 1.0)
    return np.where(inside, g, 0.0)


def _profile(h: Habits, kind: InteractionKind, rate_hz: float) -> tuple[Array, Array, float, Array]:
    """(t, unit force or hand depth, duration, its rate) of a wide family's interaction."""
    windows = _windows(h, kind)
    duration = windows[-1][1] + _GRIP_RAMP_S
    t = np.arange(round(duration * rate_hz)) / rate_hz
    g = np.zeros_like(t)
    for a, b, scale in windows:
        g += scale * _shape(h, t - a, b - a)
    g *= 1.0 + h.tremor * np.sin(2.0 * np.pi * h.tremor_hz * t + h.tremor_phase)
    return t, g, duration, np.gradient(g, 1.0 / rate_hz) if len(g) > 1 else np.zeros_like(g)


def _wide(person: Person, h: Habits, kind: InteractionKind, rate_hz: float,
          cfg: PeopleConfig) -> HandProfile:
    """A non-classic family's pull, sized on the base: the base's e_z peaks at ``h.depth_m``
    unless that takes a force outside a seventh to three times the nominal force (1-21 N: the
    base holds 10.6 N/m at DC, so a slow pull to 10 cm, as the real QDrone's, is about 1 N)."""
    lo, hi = cfg.pull_force_n / 7.0, 3.0 * cfg.pull_force_n
    _, g_c, duration, dg_c = _profile(h, kind, _CAL_RATE_HZ)
    t, g, _, dg = _profile(h, kind, rate_hz)
    ones = np.ones_like(g_c)
    loop = cfg.base_altitude
    if h.family == "hand":
        # the hand at unit depth through the arm on the base: e_z and the force are linear in it
        k, b = h.stiffness, h.damping
        x1 = _arm_on_loop(loop, _CAL_RATE_HZ, -g_c, -dg_c, ones, k, b, output="x", pull_only=True)
        f1 = _arm_on_loop(loop, _CAL_RATE_HZ, -g_c, -dg_c, ones, k, b, pull_only=True)
        depth = h.depth_m / max(float(np.max(-x1)), 1e-9)
        depth = float(np.clip(depth, lo / float(np.max(-f1)), hi / float(np.max(-f1))))
        grip = np.clip(np.minimum(t / _GRIP_RAMP_S, (duration - t) / _GRIP_RAMP_S), 0.0, 1.0)
        down = -_arm_on_loop(loop, rate_hz, -depth * g, -depth * dg, grip, k, b, pull_only=True)
        stiffness, damping, model = k, b, "hand"
        hand_depth = depth
    else:
        x1 = _arm_on_loop(loop, _CAL_RATE_HZ, 0.0 * g_c, 0.0 * g_c, ones, 0.0, 0.0, output="x",
                          external=-g_c)
        peak = float(np.clip(h.depth_m / max(float(np.max(-x1)), 1e-9), lo, hi))
        down = peak * g
        grip = np.ones_like(g)
        stiffness, damping, model = person.stiffness, person.damping, "force"
        hand_depth = 0.0
    az = h.lateral_azimuth
    side = np.stack([h.lateral * math.cos(az) * g, h.lateral * math.sin(az) * g, g], axis=1)
    force = np.stack([h.lateral * math.cos(az) * down, h.lateral * math.sin(az) * down, down], axis=1)
    zeros = np.zeros_like(t)
    return HandProfile(
        kind=kind, person=replace(person, stiffness=stiffness, damping=damping),
        duration_s=duration, depth_m=h.depth_m, yaw_amplitude_rad=0.0,
        pulls=tuple((a, b) for a, b, _ in _windows(h, kind)),
        hand_ned=hand_depth * side, hand_vel_ned=hand_depth * np.gradient(side, 1.0 / rate_hz, axis=0),
        hand_yaw=zeros, hand_yaw_rate=zeros.copy(), grip=grip, force_ned=force,
        torque_yaw=zeros.copy(), model=model,  # type: ignore[arg-type]
    )


def _blind(person: Person, kind: InteractionKind, rate_hz: float) -> HandProfile:
    """The blind judge's person (:mod:`companion.sim.blind_people`) as a hand profile."""
    from companion.sim import blind_people

    assert person.habits is not None
    b = blind_people.draw(np.random.default_rng(person.habits.seed), kind, rate_hz)
    m = round(b.duration_s * rate_hz)
    zeros = np.zeros(m)
    if b.force_ned is not None:
        force = np.asarray(b.force_ned, dtype=np.float64)[:m]
        hand, vel, grip, model = np.zeros((m, 3)), np.zeros((m, 3)), np.ones(m), "force"
    else:
        assert b.hand_ned is not None and b.hand_vel_ned is not None and b.grip is not None
        hand = np.asarray(b.hand_ned, dtype=np.float64)[:m]
        vel = np.asarray(b.hand_vel_ned, dtype=np.float64)[:m]
        grip, force, model = np.asarray(b.grip, dtype=np.float64)[:m], np.zeros((m, 3)), "hand"
    return HandProfile(
        kind=kind, person=replace(person, stiffness=b.stiffness_n_m, damping=b.damping_n_s_m),
        duration_s=m / rate_hz, depth_m=float(np.max(hand[:, 2], initial=0.0)),
        yaw_amplitude_rad=0.0, pulls=tuple(b.pulls), hand_ned=hand, hand_vel_ned=vel,
        hand_yaw=zeros, hand_yaw_rate=zeros.copy(), grip=grip, force_ned=force,
        torque_yaw=zeros.copy(), model=model,  # type: ignore[arg-type]
    )


def _ramp(x: Array) -> tuple[Array, Array]:
    """Minimum-jerk ramp 0 → 1 on x ∈ [0, 1] (held outside) and its derivative in x."""
    c = np.clip(x, 0.0, 1.0)
    inside = (x > 0.0) & (x < 1.0)
    return 10 * c**3 - 15 * c**4 + 6 * c**5, np.where(inside, 30 * c**2 - 60 * c**3 + 30 * c**4, 0.0)


def _bump(shape: str, x: Array) -> tuple[Array, Array]:
    """A smooth 0 → 1 → 0 bump on x ∈ [0, 1] (zero outside) and its derivative in x."""
    inside = (x > 0.0) & (x < 1.0)
    if shape == "raised-cosine":
        s = 0.5 * (1.0 - np.cos(2.0 * np.pi * x))
        ds = np.pi * np.sin(2.0 * np.pi * x)
        return np.where(inside, s, 0.0), np.where(inside, ds, 0.0)
    up, dup = _ramp(2.0 * x)
    dn, ddn = _ramp(2.0 - 2.0 * x)
    first = x < 0.5
    s = np.where(first, up, dn)
    ds = np.where(first, 2.0 * dup, -2.0 * ddn)
    return np.where(inside, s, 0.0), np.where(inside, ds, 0.0)


def _grip(t: Array, duration: float) -> Array:
    """Grip 0 → 1 over the first 30 ms and back to 0 over the last 30 ms."""
    return np.clip(np.minimum(t / _GRIP_RAMP_S, (duration - t) / _GRIP_RAMP_S), 0.0, 1.0)


def _arm_on_loop(loop: Loop, rate_hz: float, hand: Array, hand_rate: Array, grip: Array,
                 stiffness: float, damping: float, *, output: str = "force",
                 pull_only: bool = False, external: Array | None = None) -> Array:
    """One loop alone (full model: drag and delay) held by the arm, plus an ``external`` force
    (up positive) if given; the arm force or the state.

    The same discretisation and controller timing as :func:`~companion.sim.dynamics.
    simulate_vehicle`, on one axis, starting at rest with the hand at the drone.
    """
    c = discretise(loop, 1.0 / rate_hz)
    (p00, p01, p02), (p10, p11, p12), (p20, p21, p22) = c.phi
    gu0, gu1, gu2 = c.g_u
    gf0, gf1, gf2 = c.g_f
    d_i = int(c.delay_samples)
    d_f = c.delay_samples - d_i
    pad = d_i + 2
    hist = [0.0] * pad
    kc, kd = loop.K_c, loop.K_d
    x = v = f = 0.0
    h_l, hr_l, g_l = hand.tolist(), hand_rate.tolist(), grip.tolist()
    e_l = external.tolist() if external is not None else None
    out = []
    for k in range(len(h_l)):
        hist.append(-kc * x - kd * v)
        j = pad + k - d_i
        ud = hist[j] + d_f * (hist[j - 1] - hist[j])
        force = g_l[k] * (stiffness * (h_l[k] - x) + damping * (hr_l[k] - v))
        if pull_only and force > 0.0:
            force = 0.0  # x is up here: a pull is a negative force
        if e_l is not None:
            force += e_l[k]  # a prescribed force (up positive) besides the arm's
        out.append(force if output == "force" else x)
        x, v, f = (
            p00 * x + p01 * v + p02 * f + gu0 * ud + gf0 * force,
            p10 * x + p11 * v + p12 * f + gu1 * ud + gf1 * force,
            p20 * x + p21 * v + p22 * f + gu2 * ud + gf2 * force,
        )
    return np.asarray(out, dtype=np.float64)
