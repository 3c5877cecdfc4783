"""Disturbances: everything that moves the drone that is *not* a deliberate interaction.

Each generator draws its events from its own seeded generator and adds prescribed forces
(NED, at the centre of gravity), torques (FRD body), air velocity or a moving position
reference into a :class:`Scene` on the simulation grid. The negatives the detector must ignore:

* ``ambient`` — always on outside the linear model: indoor air and rotor-wash turbulence
  (low-passed random forces and torques) and a slow drift of the hover, sized so that a still
  hover has the spread of the real QDrone flights (docs/simulator.md);
* ``wind`` — mean 0.5–5 m/s from a random direction, with Dryden-like gusts (first-order
  filtered noise, longitudinal, lateral and vertical) acting through rotor drag and quadratic
  body drag (both in :mod:`companion.sim.dynamics`);
* ``push`` — 1–10 N for 0.05–0.5 s at a random point of the frame, from any direction but
  never more than :data:`PUSH_DOWN_MAX_DEG` below the horizontal: a hand pushing the drone
  away or up. A hand pressing the payload *down* for a third of a second is the handover's
  own gesture, a hurried pull, and no detector can (or should) call it a negative;
* ``collision`` — short and sharp, 0.01–0.08 s, 5–20 N, random direction, at a propeller tip;
* ``knock`` — short downward knock on the payload, 4–15 N for :data:`KNOCK_S` (0.05–0.2 s):
  the hard negative that looks like a pull;
* ``brush`` — someone brushing past: 0.5–2 N sideways for 0.5–2 s plus a 0.02–0.08 N·m yaw
  torque;
* ``move`` — slow commanded motion: the position reference moves at 0.1 m/s in a random
  direction (up to 30° from horizontal) for 5–15 s.

Pulses are half sines (push, collision, knock) or raised cosines (brush). Forces applied away
from the centre of gravity give a torque ``r × F`` evaluated at the hover attitude.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray
from scipy.signal import lfilter

Array = NDArray[np.float64]

__all__ = [
    "DISTURBANCES",
    "KNOCK_S",
    "PUSH_DOWN_MAX_DEG",
    "AmbientConfig",
    "Event",
    "Scene",
    "add_disturbance",
    "ambient",
    "free_starts",
]

DISTURBANCES = ("wind", "push", "collision", "knock", "brush", "move")

KNOCK_S = (0.05, 0.2)
"""A knock's contact (s): a hand, a tool or a bag strikes the payload and is gone. Narrowed to
0.02-0.1 s for a day (2026-12-22), networks trained on it fired on every knock of the ArduCopter
SITL recordings (30-46 N on the 3 kg quad for 0.1-0.15 s, dips of 9-20 cm: bench/sitl_people.py).
The shipped SDP, trained at 0.05-0.2 s, fires on none of them (a second training at that range
fired on two: docs/results.md)."""

PUSH_DOWN_MAX_DEG = 20.0
"""How far below the horizontal a push may point. Until 2026-12-22 pushes came from anywhere on
the sphere, so a negative could be a 10 N downward half sine of 0.5 s: a pull by any other name,
labelled a negative."""


@dataclass(frozen=True, slots=True)
class Event:
    """Something that happened in a scenario: ``kind``, when (s of simulation time), and how.

    ``params`` holds the event's numbers (N, N·m, m/s, rad, s) by name.
    """

    kind: str
    t_start: float
    t_end: float
    params: dict[str, float] = field(default_factory=dict)


@dataclass(frozen=True, slots=True)
class AmbientConfig:
    """Turbulence of a still hover (standard deviations and correlation times).

    Defaults are calibrated against the real QDrone hovers (docs/simulator.md) and scaled by
    mass (forces) and by the tilt and yaw inertias (torques) on other airframes.
    """

    force_n_per_kg: float = 0.02
    force_corr_s: float = 0.3
    torque_per_inertia: float = 0.6  # rad/s² (torque / moment of inertia)
    torque_corr_s: float = 0.08
    drift_n_per_kg: float = 0.008  # slow vertical force: battery sag, ground effect, airflow
    drift_corr_s: float = 4.0


class Scene:
    """The prescribed inputs of one scenario on the simulation grid, built up by generators.

    A working object of :func:`companion.sim.scenarios.simulate`: arrays of ``warmup + n``
    samples at ``rate_hz`` (the first ``warmup`` let the vehicle settle before the scenario's
    time 0; ``t`` is negative there), the hover point, the heading and the events so far.
    Event times are scenario times (0 at sample ``warmup``).
    """

    def __init__(self, n: int, rate_hz: float, *, mass: float, arm_m: float, payload_m: float,
                 tilt_inertia: float, yaw_inertia: float, hover_ned: tuple[float, float, float],
                 yaw: float, warmup: int = 0) -> None:
        self.n = n
        self.warmup = warmup
        self.rate_hz = rate_hz
        n = warmup + n
        self.t = (np.arange(n) - warmup) / rate_hz
        self.mass = mass
        self.arm_m = arm_m
        self.payload_m = payload_m
        self.tilt_inertia = tilt_inertia
        self.yaw_inertia = yaw_inertia
        self.yaw = yaw
        self.force_ned = np.zeros((n, 3))
        self.torque_frd = np.zeros((n, 3))
        self.wind_ned = np.zeros((n, 3))
        self.ref_ned = np.tile(np.asarray(hover_ned, dtype=np.float64), (n, 1))
        self.ref_vel_ned = np.zeros((n, 3))
        self.events: list[Event] = []

    @property
    def duration_s(self) -> float:
        return self.n / self.rate_hz

    def index(self, t_s: float) -> int:
        """The array index of scenario time ``t_s``."""
        return self.warmup + round(t_s * self.rate_hz)

    def apply(self, force_ned: Array, at_frd: tuple[float, float, float], k0: int, k1: int,
              extra_torque: Array | None = None) -> None:
        """Add ``force_ned`` (shape (k1 − k0, 3)) applied at body point ``at_frd`` (m) over
        array indices [k0, k1)."""
        k1 = min(k1, self.t.shape[0])
        if k1 <= k0:
            return
        f = force_ned[: k1 - k0]
        self.force_ned[k0:k1] += f
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        fb = np.stack([c * f[:, 0] + s * f[:, 1], -s * f[:, 0] + c * f[:, 1], f[:, 2]], axis=1)
        self.torque_frd[k0:k1] += np.cross(np.asarray(at_frd), fb)
        if extra_torque is not None:
            self.torque_frd[k0:k1] += extra_torque[: k1 - k0]


def ambient(scene: Scene, rng: np.random.Generator, config: AmbientConfig | None = None) -> None:
    """Add the still-air turbulence and the slow hover drift (no event is recorded)."""
    cfg = config if config is not None else AmbientConfig()
    n, fs = scene.t.shape[0], scene.rate_hz
    scene.force_ned += _ou(rng, (n, 3), cfg.force_n_per_kg * scene.mass, cfg.force_corr_s, fs)
    scene.force_ned[:, 2] += _ou(rng, (n,), cfg.drift_n_per_kg * scene.mass, cfg.drift_corr_s, fs)
    tq = _ou(rng, (n, 3), cfg.torque_per_inertia, cfg.torque_corr_s, fs)
    tq[:, :2] *= scene.tilt_inertia
    tq[:, 2] *= scene.yaw_inertia * 0.5
    scene.torque_frd += tq


def free_starts(rng: np.random.Generator, count: int, length_s: tuple[float, float],
                span: tuple[float, float], busy: list[tuple[float, float]],
                gap_s: float = 1.0) -> list[tuple[float, float]]:
    """Up to ``count`` (start, length) pairs inside ``span`` that overlap nothing in ``busy``
    (kept ``gap_s`` apart); the busy list is extended with what is placed."""
    placed: list[tuple[float, float]] = []
    for _ in range(count):
        for _attempt in range(50):
            length = float(rng.uniform(*length_s))
            lo, hi = span[0], span[1] - length
            if hi <= lo:
                break
            start = float(rng.uniform(lo, hi))
            if all(start + length + gap_s <= a or start >= b + gap_s for a, b in busy):
                busy.append((start, start + length))
                placed.append((start, length))
                break
    return sorted(placed)


def add_disturbance(scene: Scene, kind: str, rng: np.random.Generator,
                    busy: list[tuple[float, float]], *, wind_m_s: float | None = None) -> None:
    """Add one kind of disturbance (a name from :data:`DISTURBANCES`) to ``scene``."""
    if kind == "wind":
        _wind(scene, rng, wind_m_s)
    elif kind == "move":
        _move(scene, rng)
    elif kind == "push":
        _pulses(scene, rng, busy, kind, (0.05, 0.5), (1.0, 10.0))
    elif kind == "collision":
        _pulses(scene, rng, busy, kind, (0.01, 0.08), (5.0, 20.0))
    elif kind == "knock":
        _pulses(scene, rng, busy, kind, KNOCK_S, (4.0, 15.0))
    elif kind == "brush":
        _brush(scene, rng, busy)
    else:  # pragma: no cover - scenarios checks the names first
        raise ValueError(kind)


def _count(scene: Scene, rng: np.random.Generator, per_s: float) -> int:
    return max(1, int(scene.duration_s * per_s) + int(rng.integers(0, 2)))


def _span(scene: Scene) -> tuple[float, float]:
    return (min(1.5, 0.2 * scene.duration_s), scene.duration_s - min(1.5, 0.1 * scene.duration_s))


def _unit_sphere(rng: np.random.Generator) -> Array:
    v = rng.normal(size=3)
    return np.asarray(v / np.linalg.norm(v), dtype=np.float64)


def _pulses(scene: Scene, rng: np.random.Generator, busy: list[tuple[float, float]], kind: str,
            length_s: tuple[float, float], force_n: tuple[float, float]) -> None:
    for start, length in free_starts(rng, _count(scene, rng, 1.0 / 7.0), length_s, _span(scene), busy):
        peak = float(rng.uniform(*force_n))
        if kind == "knock":
            tilt = math.radians(float(rng.uniform(0.0, 20.0)))
            az = float(rng.uniform(-math.pi, math.pi))
            direction = np.array([math.sin(tilt) * math.cos(az), math.sin(tilt) * math.sin(az),
                                  math.cos(tilt)])
            at = (0.0, 0.0, scene.payload_m)
        else:
            direction = _unit_sphere(rng)
            if kind == "push" and direction[2] > math.sin(math.radians(PUSH_DOWN_MAX_DEG)):
                direction[2] = -direction[2]  # NED: a downward push mirrored upward
            a = float(rng.uniform(-math.pi, math.pi))
            r = scene.arm_m * (1.0 if kind == "collision" else float(rng.uniform(0.3, 1.0)))
            at = (r * math.cos(a), r * math.sin(a), float(rng.uniform(-0.03, 0.03)))
        k0, k1 = scene.index(start), scene.index(start + length)
        x = (scene.t[k0:k1] - start) / length
        shape = np.sin(np.pi * np.clip(x, 0.0, 1.0))
        scene.apply(peak * shape[:, None] * direction[None, :], at, k0, k1)
        scene.events.append(Event(kind, start, start + length, {
            "peak_n": peak, "dir_n": float(direction[0]), "dir_e": float(direction[1]),
            "dir_d": float(direction[2]), "at_x_m": at[0], "at_y_m": at[1], "at_z_m": at[2]}))


def _brush(scene: Scene, rng: np.random.Generator, busy: list[tuple[float, float]]) -> None:
    for start, length in free_starts(rng, _count(scene, rng, 1.0 / 10.0), (0.5, 2.0), _span(scene), busy):
        peak = float(rng.uniform(0.5, 2.0))
        torque = float(rng.uniform(0.02, 0.08)) * (1.0 if rng.random() < 0.5 else -1.0)
        az = float(rng.uniform(-math.pi, math.pi))
        direction = np.array([math.cos(az), math.sin(az), 0.0])
        side = az - scene.yaw + math.pi  # the side of the body the passer-by touches
        at = (scene.arm_m * math.cos(side), scene.arm_m * math.sin(side), 0.0)
        k0, k1 = scene.index(start), scene.index(start + length)
        x = (scene.t[k0:k1] - start) / length
        shape = 0.5 * (1.0 - np.cos(2.0 * np.pi * np.clip(x, 0.0, 1.0)))
        extra = np.zeros((k1 - k0, 3))
        extra[:, 2] = torque * shape
        scene.apply(peak * shape[:, None] * direction[None, :], at, k0, k1, extra_torque=extra)
        scene.events.append(Event("brush", start, start + length, {
            "peak_n": peak, "yaw_torque_nm": torque, "azimuth_rad": az}))


#: the mean wind drawn when a scenario does not set one (m/s): from a breath to a fresh breeze, as
#: far as a small multirotor is flown near people; the gusts grow with it (σ = 0.1 + 0.15 U)
WIND_MEAN_M_S = (0.5, 8.0)


def _wind(scene: Scene, rng: np.random.Generator, mean_m_s: float | None) -> None:
    """Mean wind plus Dryden-like gusts, ramped in from still air over the first 2 s of the
    warm-up (the scenario should give the position hold a few seconds to trim it out)."""
    fs, n = scene.rate_hz, scene.t.shape[0]
    mean = float(rng.uniform(*WIND_MEAN_M_S)) if mean_m_s is None else float(mean_m_s)
    az = float(rng.uniform(-math.pi, math.pi))
    sigma = 0.1 + 0.15 * mean
    length_m = float(rng.uniform(5.0, 15.0))
    corr = length_m / max(mean, 1.0)
    gust = np.stack([_ou(rng, (n,), sigma, corr, fs), _ou(rng, (n,), 0.8 * sigma, corr * 0.5, fs),
                     _ou(rng, (n,), 0.15 * sigma, corr * 0.3, fs)], axis=1)
    c, s = math.cos(az), math.sin(az)
    along = mean + gust[:, 0]
    ramp = np.clip((scene.t - scene.t[0]) / 2.0, 0.0, 1.0)
    ramp = ramp * ramp * (3.0 - 2.0 * ramp)
    scene.wind_ned[:, 0] += ramp * (c * along - s * gust[:, 1])
    scene.wind_ned[:, 1] += ramp * (s * along + c * gust[:, 1])
    scene.wind_ned[:, 2] += ramp * gust[:, 2]
    scene.events.append(Event("wind", 0.0, scene.duration_s, {
        "mean_m_s": mean, "from_azimuth_rad": az, "gust_sigma_m_s": sigma, "length_m": length_m}))


def _move(scene: Scene, rng: np.random.Generator, speed: float = 0.1) -> None:
    """The reference moves at ``speed`` for 5–15 s (smooth start and stop, 1 s each)."""
    fs = scene.rate_hz
    start = float(rng.uniform(1.0, min(3.0, 0.25 * scene.duration_s)))
    length = min(float(rng.uniform(5.0, 15.0)), scene.duration_s - start - 0.5)
    az = float(rng.uniform(-math.pi, math.pi))
    el = math.radians(float(rng.uniform(-30.0, 30.0)))
    direction = np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), -math.sin(el)])
    ramp = min(1.0, 0.5 * length)
    t = scene.t - start
    up = np.clip(t / ramp, 0.0, 1.0)
    down = np.clip((length - t) / ramp, 0.0, 1.0)
    v = speed * np.minimum(up * up * (3 - 2 * up), down * down * (3 - 2 * down))
    dist = np.cumsum(v) / fs
    scene.ref_vel_ned += v[:, None] * direction[None, :]
    scene.ref_ned += dist[:, None] * direction[None, :]
    scene.events.append(Event("move", start, start + length, {
        "speed_m_s": speed, "dir_n": float(direction[0]), "dir_e": float(direction[1]),
        "dir_d": float(direction[2])}))


def _ou(rng: np.random.Generator, shape: tuple[int, ...], sigma: float, corr_s: float,
        fs: float) -> Array:
    """Ornstein–Uhlenbeck noise (first-order low-passed white noise), stationary from sample 0."""
    a = math.exp(-1.0 / (corr_s * fs))
    w = rng.normal(size=shape) * sigma * math.sqrt(1.0 - a * a)
    w[0] = w[0] / math.sqrt(1.0 - a * a)  # start in the stationary distribution
    return np.asarray(lfilter([1.0], [1.0, -a], w, axis=0), dtype=np.float64)
