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
from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import NDArray

from companion.profile import Loop
from companion.sim.dynamics import Contact, discretise

Array = NDArray[np.float64]
InteractionKind = Literal["sdp", "cddp", "syt"]

__all__ = [
    "BASE_ALTITUDE",
    "BASE_YAW",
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

_CAL_RATE_HZ = 1000.0  # calibration rate: a person does not depend on the simulation rate
_GRIP_RAMP_S = 0.03


@dataclass(frozen=True, slots=True)
class PeopleConfig:
    """Nominal forces and the base loops the people are calibrated on.

    ``pull_force_n``: nominal peak pull force on the base (N); with the drawn people (pulls of
    0.5–1.2 s) it gives base e_z excursions of 0.1–0.4 m (see docs/simulator.md).
    ``stiffness_n_m``/``damping_n_s_m``: the range of arm stiffness K_2 and damping b_2.
    ``model``: ``"force"`` (the same force on every airframe) or ``"hand"`` (the same hand
    motion), see the module docstring.
    """

    model: Literal["force", "hand"] = "force"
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
    )


def hand_profile(person: Person, kind: InteractionKind, rate_hz: float,
                 config: PeopleConfig | None = None) -> HandProfile:
    """The person's hand for one interaction, calibrated on the base, sampled at ``rate_hz``."""
    cfg = config if config is not None else PeopleConfig()
    if kind == "syt":
        return _twist(person, rate_hz, cfg)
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
                 pull_only: bool = False) -> Array:
    """One loop alone (full model: drag and delay) held by the arm; the arm force or the state.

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
    out = []
    for k in range(len(h_l)):
        hist.append(-kc * x - kd * v)
        j = pad + k - d_i
        ud = hist[j] + d_f * (hist[j - 1] - hist[j])
        force = g_l[k] * (stiffness * (h_l[k] - x) + damping * (hr_l[k] - v))
        if pull_only and force > 0.0:
            force = 0.0  # x is up here: a pull is a negative force
        out.append(force if output == "force" else x)
        x, v, f = (
            p00 * x + p01 * v + p02 * f + gu0 * ud + gf0 * force,
            p10 * x + p11 * v + p12 * f + gu1 * ud + gf1 * force,
            p20 * x + p21 * v + p22 * f + gu2 * ud + gf2 * force,
        )
    return np.asarray(out, dtype=np.float64)
