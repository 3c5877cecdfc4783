"""Named scenarios, their combinations, labels, and :func:`simulate`, the simulator's front door.

A scenario name is one or more parts joined by ``+``: ``hover``; an interaction (``sdp``,
``cddp``, ``syt``: at most one kind per scenario); disturbances (``wind``, ``push``,
``collision``, ``knock``, ``brush``, ``move``). ``sdp+wind`` is a single pull in wind,
``cddp+move`` a double pull while the reference moves, ``push+knock+brush`` three kinds of
negative. The label is 1 during each deliberate interaction (grab to let go) and its kind is
the scenario's interaction kind (``None`` when there is none).

Randomness: every part draws from its own generator, derived from ``(seed, part name)``, so a
scenario is deterministic for (profile, scenario, seed), and ``sdp`` and ``sdp+wind`` with the
same seed share the person and the pull timing. The person, the event timing and the hover
point do not depend on the airframe.

Timing: the first interaction starts after at least 3 s of hover and the last ends at least 3 s
before the end; interactions are 3 s apart; pushes, knocks, collisions and brushes avoid the
interactions (and each other) by 1 s; wind and motion can overlap anything. Before time 0 the
vehicle flies a warm-up (1 s; 10 s with wind, so that the position hold trims the mean wind
out) that is simulated and left out of the result.
"""

from __future__ import annotations

import math
import numbers
import zlib
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from companion.errors import ScenarioError
from companion.messages import Message
from companion.profile import Profile
from companion.sim.disturbances import DISTURBANCES, Event, Scene, add_disturbance, ambient, free_starts
from companion.sim.dynamics import Contact, Forcing, Truth, VehicleConfig, arm_length, simulate_vehicle
from companion.sim.people import (
    HandProfile,
    InteractionKind,
    PeopleConfig,
    Person,
    draw_person,
    hand_profile,
)
from companion.sim.sensors import SensorConfig, Stream, control_noise, messages_from_streams, telemetry

Array = NDArray[np.float64]

__all__ = [
    "INTERACTIONS",
    "MAX_DURATION_S",
    "MAX_STEPS",
    "MAX_WIND_M_S",
    "MIN_DURATION_S",
    "SCENARIOS",
    "Interaction",
    "SimResult",
    "check_options",
    "parse_scenario",
    "simulate",
]

INTERACTIONS: tuple[InteractionKind, ...] = ("sdp", "cddp", "syt")
SCENARIOS: tuple[tuple[str, str], ...] = (
    ("hover", "still hover (ambient turbulence only)"),
    ("sdp", "single downward pull by a person"),
    ("cddp", "consecutive double downward pull"),
    ("syt", "single yaw twist"),
    ("wind", "mean wind 0.5–5 m/s with gusts"),
    ("push", "random pushes, 1–10 N for 0.05–0.5 s"),
    ("collision", "short sharp hits, 5–20 N for 0.01–0.08 s"),
    ("knock", "short downward knocks on the payload, 4–15 N for 0.05–0.2 s"),
    ("brush", "someone brushing past: sideways force and a yaw torque, 0.5–2 s"),
    ("move", "the position reference moves at 0.1 m/s"),
    ("blind-knock", "a knock of the blind judge (companion.sim.blind_people): hand, object, double"),
    ("blind-push", "a push of the blind judge: a palm lifting, a hand moving it sideways, a shove"),
    ("blind-brush", "a passer-by's sleeve or bag, from the blind judge"),
    ("blind-collision", "a pole or a walker, from the blind judge"),
    ("blind-steady", "a hand steadying the payload without pulling, from the blind judge"),
)
#: the blind judge's touches that must never release (scenario part -> its kind)
TOUCHES: dict[str, str] = {f"blind-{k}": k for k in ("knock", "push", "brush", "collision", "steady")}
_HOVER_BEFORE_S = 3.0
_HOVER_AFTER_S = 3.0
_BETWEEN_S = 3.0
_WARMUP_S = 1.0  # the vehicle settles into the ambient air before time 0
_WIND_WARMUP_S = 10.0  # and the position hold trims out the mean wind
_MOVE_MIN_S = 4.0  # "move" starts the reference moving 1 to 3 s in

MIN_DURATION_S = 1.0
MAX_DURATION_S = 3600.0
MIN_RATE_HZ = 100.0
MAX_RATE_HZ = 100_000.0
#: duration × rate: the simulation keeps roughly 2.5 kB per step (3.6 M steps: about 9 GB)
MAX_STEPS = 3_600_000
MAX_WIND_M_S = 15.0


@dataclass(frozen=True, slots=True)
class Interaction:
    """A deliberate interaction: who, what, when (s of simulation time).

    ``pulls`` are the (start, end) times of each pull (SDP/CDDP) or of the turn (SYT);
    ``depth_m`` the calibrated hand travel, ``yaw_amplitude_rad`` the hand's yaw turn.
    """

    kind: InteractionKind
    t_start: float
    t_end: float
    pulls: tuple[tuple[float, float], ...]
    person: Person
    depth_m: float
    yaw_amplitude_rad: float

    def event(self) -> Event:
        """The interaction as an :class:`Event` (for the event lists and the side files)."""
        p = self.person
        return Event(self.kind, self.t_start, self.t_end, {
            "depth_m": self.depth_m, "yaw_amplitude_rad": self.yaw_amplitude_rad,
            "stiffness_n_m": p.stiffness, "damping_n_s_m": p.damping,
            "yaw_stiffness_nm_rad": p.yaw_stiffness, "yaw_damping_nms_rad": p.yaw_damping,
            "force_scale": p.force_scale})


@dataclass(frozen=True, slots=True)
class SimResult:
    """One simulated scenario: the truth, what happened, the labels and the telemetry.

    Times in ``truth``, ``events`` and ``interactions`` are seconds from the start of the
    scenario; the autopilot's boot clock reads ``boot_offset_us`` at that start. ``label`` is
    per truth sample (1 during a deliberate interaction of kind ``label_kind``). ``messages``
    are ``(arrival_us, message)`` in arrival order, arrival on the boot clock; ``streams`` the
    same telemetry as arrays (see :mod:`companion.sim.sensors`).
    """

    airframe: str
    scenario: str
    seed: int
    rate_hz: float
    duration_s: float
    linear: bool
    boot_offset_us: int
    truth: Truth
    label: NDArray[np.uint8]
    label_kind: InteractionKind | None
    interactions: tuple[Interaction, ...]
    events: tuple[Event, ...]
    streams: dict[str, Stream]
    messages: list[tuple[int, Message]]

    @property
    def label_intervals(self) -> list[tuple[float, float]]:
        """(start, end) of each labelled interaction, s of simulation time."""
        return [(i.t_start, i.t_end) for i in self.interactions]

    def boot_ms(self, t_s: float) -> int:
        """The autopilot's time_boot_ms at simulation time ``t_s``."""
        return (self.boot_offset_us + round(t_s * 1e6)) // 1000

    def describe(self) -> dict[str, Any]:
        """A JSON-ready summary: scenario, seed, events and labels with times in time_boot_ms.

        Interaction events also carry ``pulls_ms``, the (start, end) of each pull or turn.
        """
        pulls: dict[tuple[str, float], tuple[tuple[float, float], ...]] = {
            (i.kind, i.t_start): i.pulls for i in self.interactions}

        def ev(e: Event) -> dict[str, Any]:
            out: dict[str, Any] = {"kind": e.kind, "start_ms": self.boot_ms(e.t_start),
                                   "end_ms": self.boot_ms(e.t_end),
                                   "params": {k: _json_float(v) for k, v in e.params.items()}}
            if (e.kind, e.t_start) in pulls:
                out["pulls_ms"] = [[self.boot_ms(a), self.boot_ms(b)] for a, b in pulls[(e.kind, e.t_start)]]
            return out

        return {
            "airframe": self.airframe,
            "scenario": self.scenario,
            "seed": self.seed,
            "duration_s": self.duration_s,
            "rate_hz": self.rate_hz,
            "linear": self.linear,
            "boot_offset_us": self.boot_offset_us,
            "label_kind": self.label_kind,
            "labels_ms": [[self.boot_ms(a), self.boot_ms(b)] for a, b in self.label_intervals],
            "events": [ev(e) for e in self.events],
            "messages": {name: len(s) for name, s in self.streams.items()},
        }


def parse_scenario(name: str) -> tuple[str, ...]:
    """The parts of a scenario name; :class:`ScenarioError` listing the valid names if wrong."""
    valid = [n for n, _ in SCENARIOS]
    parts = tuple(p.strip() for p in name.split("+"))
    for p in parts:
        if p not in valid:
            raise ScenarioError(
                f"unknown scenario part {p!r} in {name!r}; expected one of {', '.join(valid)}, "
                f"or several joined by '+' (e.g. sdp+wind)")
    if len(set(parts)) != len(parts):
        raise ScenarioError(f"scenario {name!r} names a part twice")
    kinds = [p for p in parts if p in INTERACTIONS]
    if len(kinds) > 1:
        raise ScenarioError(f"scenario {name!r} has {len(kinds)} interaction kinds ({', '.join(kinds)}); "
                            "expected at most one (its label kind)")
    return parts


def check_options(
    scenario: str,
    seed: int,
    *,
    duration_s: float = 20.0,
    rate_hz: float = 1000.0,
    count: int = 1,
    wind_m_s: float | None = None,
) -> tuple[str, ...]:
    """Check a scenario and the options of :func:`simulate` before anything is simulated.

    Returns the scenario's parts; raises :class:`ScenarioError` naming the option and what is
    expected: ``duration_s`` from :data:`MIN_DURATION_S` to :data:`MAX_DURATION_S` (4 s at
    least with ``move``), ``rate_hz`` from 100 to 100000 Hz, at most :data:`MAX_STEPS` steps
    (duration × rate), a non-negative integer ``seed``, ``count`` 1 or more for a scenario with
    an interaction (room for them all: 3 s of hover before, after and between) and exactly 1
    without one, ``wind_m_s`` only with ``wind`` and from 0 to :data:`MAX_WIND_M_S`.
    """
    parts = parse_scenario(scenario)
    if not (_is_real(duration_s) and MIN_DURATION_S <= duration_s <= MAX_DURATION_S):
        raise ScenarioError(f"duration_s={duration_s!r}: expected {MIN_DURATION_S:g} to "
                            f"{MAX_DURATION_S:g} seconds")
    if not (_is_real(rate_hz) and MIN_RATE_HZ <= rate_hz <= MAX_RATE_HZ):
        raise ScenarioError(f"rate_hz={rate_hz!r}: expected {MIN_RATE_HZ:g} to {MAX_RATE_HZ:g} Hz")
    steps = round(duration_s * rate_hz)
    if steps > MAX_STEPS:
        raise ScenarioError(
            f"duration_s={duration_s:g} at rate_hz={rate_hz:g} is {steps} steps; expected at most "
            f"{MAX_STEPS} (e.g. {MAX_STEPS / 1000.0:g} s at 1000 Hz): shorten the scenario or lower the rate")
    if not (_is_int(seed) and seed >= 0):
        raise ScenarioError(f"seed={seed!r}: expected a non-negative integer")
    kind = next((p for p in parts if p in INTERACTIONS), None)
    if not _is_int(count):
        raise ScenarioError(f"count={count!r}: expected an integer")
    if kind is None:
        if count != 1:
            raise ScenarioError(f"count={count}: scenario {scenario!r} has no interaction "
                                f"({', '.join(INTERACTIONS)}) to repeat; expected 1")
    elif count < 1:
        raise ScenarioError(f"count={count}: expected at least one interaction")
    else:
        need = _HOVER_BEFORE_S + _HOVER_AFTER_S + _BETWEEN_S * (count - 1)
        if need > duration_s:
            raise ScenarioError(
                f"scenario {scenario!r}: {duration_s:g} s is too short for {count} interaction(s) "
                f"with 3 s of hover before, after and between; expected more than {need:.0f} s")
    if wind_m_s is not None:
        if "wind" not in parts:
            raise ScenarioError(f"wind_m_s={wind_m_s!r}: scenario {scenario!r} has no wind; "
                                "expected a scenario with a 'wind' part (e.g. sdp+wind)")
        if not (_is_real(wind_m_s) and 0.0 <= wind_m_s <= MAX_WIND_M_S):
            raise ScenarioError(f"wind_m_s={wind_m_s!r}: expected a mean wind of 0 to "
                                f"{MAX_WIND_M_S:g} m/s")
    if "move" in parts and duration_s < _MOVE_MIN_S:
        raise ScenarioError(f"scenario {scenario!r}: duration_s={duration_s:g} is too short for "
                            f"'move'; expected at least {_MOVE_MIN_S:g} s")
    return parts


def _is_real(x: object) -> bool:
    """A finite real number (not a bool)."""
    return isinstance(x, numbers.Real) and not isinstance(x, bool) and math.isfinite(x)


def _is_int(x: object) -> bool:
    """An integer (Python or NumPy, not a bool)."""
    return isinstance(x, numbers.Integral) and not isinstance(x, bool)


def simulate(
    profile: Profile,
    scenario: str,
    seed: int,
    *,
    duration_s: float = 20.0,
    rate_hz: float = 1000.0,
    linear: bool = False,
    force_z: ArrayLike | Callable[[Array], ArrayLike] | None = None,
    count: int = 1,
    wind_m_s: float | None = None,
    ambient_air: bool = True,
    base: Profile | None = None,
    vehicle: VehicleConfig | None = None,
    sensors: SensorConfig | None = None,
    people: PeopleConfig | None = None,
) -> SimResult:
    """Simulate ``scenario`` on ``profile`` for ``duration_s`` at ``rate_hz``.

    ``linear``: the paper's linear altitude model (see :mod:`companion.sim.dynamics`); no
    ambient turbulence and no drag there. ``force_z``: a prescribed external vertical force,
    N, positive **up** (paper frame), as an array of one value per step or a function of the
    step times (s); it acts with no arm feedback, on top of the scenario. ``count``: number of
    interactions (for scenarios with one). ``wind_m_s``: the mean wind instead of a random one.
    ``ambient_air=False`` turns the still-air turbulence off. ``base``: the profile the people
    are calibrated on (default: the built-in copy of the base's loops).
    """
    parts = check_options(scenario, seed, duration_s=duration_s, rate_hz=rate_hz, count=count,
                          wind_m_s=wind_m_s)
    vcfg = vehicle if vehicle is not None else VehicleConfig()
    pcfg = people if people is not None else PeopleConfig()
    if base is not None:
        pcfg = replace(pcfg, base_altitude=base.loops.altitude, base_yaw=base.loops.yaw)

    n = round(duration_s * rate_hz)
    warm_s = 0.0 if linear else (_WIND_WARMUP_S if "wind" in parts else _WARMUP_S)
    warm = round(warm_s * rate_hz)
    hover_rng = _rng(seed, "hover")
    hover_ned = (float(hover_rng.uniform(-1.0, 1.0)), float(hover_rng.uniform(-1.0, 1.0)),
                 -(vcfg.hover_height_m + float(hover_rng.uniform(-0.3, 0.3))))
    yaw0 = float(hover_rng.uniform(-math.pi, math.pi))
    scene = Scene(n, rate_hz, mass=profile.mass_kg, arm_m=arm_length(profile, vcfg),
                  payload_m=vcfg.payload_offset_m, tilt_inertia=profile.loops.tilt.inertia,
                  yaw_inertia=profile.loops.yaw.inertia, hover_ned=hover_ned, yaw=yaw0,
                  warmup=warm)

    kind = next((p for p in parts if p in INTERACTIONS), None)
    interactions: list[Interaction] = []
    contacts = []
    contacts_unlabelled: list[Contact] = []
    busy: list[tuple[float, float]] = []
    if kind is not None:
        hands = _hands(kind, count, seed, rate_hz, pcfg)
        starts = _place(_rng(seed, "timing"), [h.duration_s for h in hands], duration_s, scenario)
        for hand, start in zip(hands, starts, strict=True):
            k0 = round(start * rate_hz)
            t0 = k0 / rate_hz
            contacts.append(hand.contact(warm + k0))
            interactions.append(Interaction(
                kind=kind, t_start=t0, t_end=t0 + hand.duration_s,
                pulls=tuple((t0 + a, t0 + b) for a, b in hand.pulls), person=hand.person,
                depth_m=hand.depth_m, yaw_amplitude_rad=hand.yaw_amplitude_rad))
            busy.append((t0, t0 + hand.duration_s))
    for part in parts:
        if part in TOUCHES:
            touch = _touch(part, _rng(seed, f"touch:{part}"), rate_hz, duration_s, busy)
            if touch is not None:
                event, c = touch
                contacts_unlabelled.append(replace(c, k0=c.k0 + warm, k1=c.k1 + warm))
                scene.events.append(event)
    if ambient_air and not linear:
        ambient(scene, _rng(seed, "ambient"))
    for part in parts:
        if part in DISTURBANCES:
            add_disturbance(scene, part, _rng(seed, f"disturbance:{part}"), busy, wind_m_s=wind_m_s)
    if force_z is not None:
        scene.force_ned[warm:, 2] -= _prescribed(force_z, scene.t[warm:])

    scfg = sensors if sensors is not None else SensorConfig()
    u_noise = control_noise(_rng(seed, "control noise"), warm + n, rate_hz, scfg) if ambient_air else None
    trim_rng = _rng(seed, "trim")
    n_m = len(profile.motors.spin)
    trim = trim_rng.normal(0.0, 0.04, n_m)
    trim -= trim.mean()
    forcing = Forcing(force_ned=scene.force_ned, torque_frd=scene.torque_frd, wind_ned=scene.wind_ned,
                      ref_ned=scene.ref_ned, ref_vel_ned=scene.ref_vel_ned, yaw_ref=yaw0,
                      contacts=(*contacts, *contacts_unlabelled), u_noise=u_noise)
    truth = simulate_vehicle(profile, forcing, rate_hz=rate_hz, linear=linear, config=vcfg,
                             motor_trim=trim, discard=warm)
    if not all(np.all(np.isfinite(x)) for x in (truth.pos_ned, truth.vel_ned, truth.euler, truth.u,
                                                  truth.motors)):
        raise ScenarioError(f"scenario {scenario!r}, seed {seed}: the simulated vehicle diverged "
                            "(non-finite state); expected milder options")

    label = np.zeros(n, dtype=np.uint8)
    for c in contacts:
        label[c.k0 - warm:c.k1 - warm] = 1
    boot_rng = _rng(seed, "boot")
    boot_offset_us = round(float(boot_rng.uniform(*scfg.boot_offset_s)) * 1e6)
    streams = telemetry(profile, truth, _rng(seed, "sensors"), boot_offset_us, scfg,
                        hover_throttle=vcfg.hover_throttle)
    events = sorted([*scene.events, *(i.event() for i in interactions)], key=lambda e: (e.t_start, e.kind))
    return SimResult(
        airframe=profile.name, scenario=scenario, seed=seed, rate_hz=rate_hz,
        duration_s=n / rate_hz, linear=linear, boot_offset_us=boot_offset_us, truth=truth,
        label=label, label_kind=kind, interactions=tuple(interactions), events=tuple(events),
        streams=streams, messages=messages_from_streams(streams),
    )


def _rng(seed: int, part: str) -> np.random.Generator:
    """The generator of one part of a scenario: a function of (seed, part name) only."""
    return np.random.default_rng(np.random.SeedSequence([seed, zlib.crc32(part.encode())]))


def _hands(kind: InteractionKind, count: int, seed: int, rate_hz: float,
           cfg: PeopleConfig) -> list[HandProfile]:
    """One person; each repeat keeps the arm and redraws the timing and size habits."""
    rng = _rng(seed, "person")
    person = draw_person(rng, cfg)
    people = [person]
    for _ in range(count - 1):
        again = draw_person(rng, cfg)
        habits = person.habits
        if habits is not None:  # the same family and arm; the timing and size habits redrawn
            redrawn = again.habits if again.habits is not None else habits
            habits = replace(redrawn, family=habits.family, stiffness=habits.stiffness,
                             damping=habits.damping)
        people.append(replace(again, stiffness=person.stiffness, damping=person.damping,
                              yaw_stiffness=person.yaw_stiffness, yaw_damping=person.yaw_damping,
                              force_scale=person.force_scale, shape=person.shape, habits=habits))
    return [hand_profile(p, kind, rate_hz, cfg) for p in people]


def _touch(part: str, rng: np.random.Generator, rate_hz: float, duration_s: float,
           busy: list[tuple[float, float]]) -> tuple[Event, Contact] | None:
    """One of the blind judge's touches placed where nothing else is (None: no room)."""
    from companion.sim import blind_people

    b = blind_people.draw(np.random.default_rng(int(rng.integers(2**62))), TOUCHES[part], rate_hz)
    placed = free_starts(rng, 1, (b.duration_s, b.duration_s), (_HOVER_BEFORE_S, duration_s - 1.0), busy)
    if not placed:
        return None
    start, _ = placed[0]
    k0 = round(start * rate_hz)
    m = round(b.duration_s * rate_hz)
    zeros = np.zeros(m)
    if b.force_ned is not None:
        c = Contact(k0=k0, k1=k0 + m, stiffness=0.0, damping=0.0, yaw_stiffness=0.0, yaw_damping=0.0,
                    hand_ned=np.zeros((m, 3)), hand_vel_ned=np.zeros((m, 3)), hand_yaw=zeros,
                    hand_yaw_rate=zeros.copy(), grip=np.ones(m),
                    force_ned=np.asarray(b.force_ned, np.float64)[:m], torque_yaw=zeros.copy())
    else:
        assert b.hand_ned is not None and b.hand_vel_ned is not None and b.grip is not None
        c = Contact(k0=k0, k1=k0 + m, stiffness=b.stiffness_n_m, damping=b.damping_n_s_m,
                    yaw_stiffness=0.0, yaw_damping=0.0, hand_ned=np.asarray(b.hand_ned, np.float64)[:m],
                    hand_vel_ned=np.asarray(b.hand_vel_ned, np.float64)[:m], hand_yaw=zeros,
                    hand_yaw_rate=zeros.copy(), grip=np.asarray(b.grip, np.float64)[:m],
                    pull_only=b.pull_only)
    params = {k: float(v) for k, v in b.params.items() if isinstance(v, int | float)}
    return Event(part, start, start + m / rate_hz, params), c


def _place(rng: np.random.Generator, lengths: list[float], duration: float, scenario: str) -> list[float]:
    need = _HOVER_BEFORE_S + _HOVER_AFTER_S + sum(lengths) + _BETWEEN_S * (len(lengths) - 1)
    slack = duration - need
    if slack < 0.0:
        raise ScenarioError(
            f"scenario {scenario!r}: {duration:g} s is too short for {len(lengths)} interaction(s) "
            f"of {sum(lengths):.2f} s with 3 s of hover before, after and between; expected at "
            f"least {math.ceil(need)} s")
    share = rng.dirichlet(np.ones(len(lengths) + 1)) * slack
    starts = []
    t = _HOVER_BEFORE_S
    for i, length in enumerate(lengths):
        t += float(share[i])
        starts.append(t)
        t += length + _BETWEEN_S
    return starts


def _prescribed(force: ArrayLike | Callable[[Array], ArrayLike], t: Array) -> Array:
    values = force(t) if callable(force) else force
    arr = np.asarray(values, dtype=np.float64)
    if arr.shape != t.shape:
        raise ScenarioError(f"force_z has shape {arr.shape}; expected one value per step, {t.shape}")
    if not np.all(np.isfinite(arr)):
        raise ScenarioError("force_z has non-finite values")
    return arr


def _json_float(v: float) -> float | None:
    return float(v) if math.isfinite(v) else None
