"""Airframe profiles: YAML files in ``airframes/`` loaded into validated, frozen dataclasses.

A profile says what the service needs to know about one airframe: which autopilot flies it,
its mass, the identified parameters of its altitude, tilt and yaw loops (paper Table 4, the
model of :mod:`companion.loopmodel`), the telemetry rates to ask for, how to hold and how to
release, the safety limits of the release gate, and the motors' spin directions (for the
yaw-loop feature). ``airframes/TEMPLATE.yaml`` documents every key.

Loading checks everything: a file that is not UTF-8 text, a duplicated key, an unknown key, a
wrong type, a missing field, a value outside its physical range or a loop whose identified
closed loop is unstable is a :class:`ProfileError` naming the file, the key and what was
expected. Nothing is silently defaulted except the keys the template marks as optional.

The physical ranges (wide: they catch typos and unit slips, not unusual airframes):

* ``mass_kg`` in [0.01, 1000] kg;
* each loop's ``K_c``, ``K_d`` and ``K_eq`` in (0, 1e6]: ``K_d`` must be > 0, the model is a PD
  loop (with K_d = 0 the TID controller ratio is improper);
* ``T_p`` and ``T_1`` in [0.001, 100] s, ``tau`` in [0, 1] s;
* the tilt and yaw loops' ``inertia_kg_m2`` in [1e-6, 100] kg·m²;
* the attitude, local position and high-resolution IMU streams in [10, 2000] Hz (the aligner,
  :mod:`companion.resample`, treats samples more than 0.25 s apart as a gap); the servo output
  and position target streams 0 (off) or in [1, 2000] Hz.

A loop whose closed-loop poles cannot be computed is an error naming the loop.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal, cast

import numpy as np
import yaml

from companion.errors import ProfileError
from companion.loopmodel import Cascade, Pid, Poly, closed_loop_poles

AutopilotKind = Literal["px4", "ardupilot", "auto"]
HoldMethod = Literal["auto", "loiter", "brake", "guided", "reposition", "offboard"]
ReleaseMethod = Literal["gripper", "servo", "dynamixel"]

# Physical ranges, see the module docstring: (low, high, whether low itself is allowed).
MASS_KG = (0.01, 1000.0, True)
GAIN = (0.0, 1e6, False)  # K_c, K_d, K_eq
TIME_CONSTANT_S = (1e-3, 100.0, True)  # T_p, T_1
DELAY_S = (0.0, 1.0, True)  # tau
INERTIA_KG_M2 = (1e-6, 100.0, True)
# The aligner (companion.resample) treats samples more than 0.25 s apart as a gap; 10 Hz leaves
# at least two samples in every such window.
MIN_REQUIRED_STREAM_HZ = 10.0
MIN_OPTIONAL_STREAM_HZ = 1.0
MAX_STREAM_HZ = 2000.0

_HOLD_BY_AUTOPILOT: dict[str, set[str]] = {
    "px4": {"auto", "loiter", "reposition", "offboard"},
    "ardupilot": {"auto", "loiter", "brake", "guided"},
    "auto": {"auto", "loiter"},
}


@dataclass(frozen=True, slots=True)
class Loop:
    """One identified loop (paper eqs. 8–10 and Table 4), see :mod:`companion.loopmodel`.

    ``inertia`` is the mass (kg) for the altitude loop and the moment of inertia (kg·m²) for
    the tilt and yaw loops. ``assumed`` is true where the numbers were chosen, not identified.
    """

    K_c: float
    K_d: float
    K_eq: float
    T_p: float
    T_1: float
    tau: float
    inertia: float
    assumed: bool
    #: the autopilot's own cascade where the profile gives one (then K_c and K_d are NaN: the
    #: loop has no PD gains); None for the paper's PD loop u = K_c e + K_d ė
    controller: Cascade | None = None

    @property
    def K_p(self) -> float:
        """Propulsion gain, force (or torque) per unit of controller output: K_eq · M."""
        return self.K_eq * self.inertia

    @property
    def is_pd(self) -> bool:
        """Whether the controller is the paper's PD (the simulator flies only those)."""
        return self.controller is None

    def controller_tf(self) -> tuple[Poly, Poly] | None:
        """The cascade's C(s) as (numerator, denominator), or None for the PD loop."""
        return None if self.controller is None else self.controller.tf()

    def controller_polys(self) -> tuple[Poly, Poly]:
        """C(s) as (numerator, denominator), the PD loop's K_d s + K_c included."""
        c = self.controller_tf()
        return c if c is not None else (np.array([self.K_d, self.K_c]), np.array([1.0]))


@dataclass(frozen=True, slots=True)
class Loops:
    altitude: Loop
    tilt: Loop
    yaw: Loop


@dataclass(frozen=True, slots=True)
class Streams:
    """Message rates to request from the autopilot, in Hz (0 disables a stream)."""

    attitude_hz: float
    local_position_ned_hz: float
    highres_imu_hz: float
    servo_output_raw_hz: float
    position_target_local_ned_hz: float


@dataclass(frozen=True, slots=True)
class Hold:
    method: HoldMethod
    time_s: float


@dataclass(frozen=True, slots=True)
class Release:
    """How the payload is let go: the autopilot's gripper, a servo output, or a Dynamixel."""

    method: ReleaseMethod
    gripper_instance: int = 1
    servo: int = 0
    pwm_closed: int = 0
    pwm_open: int = 0
    port: str = ""
    baud: int = 0
    dynamixel_id: int = 0
    position_closed: int = 0
    position_open: int = 0


@dataclass(frozen=True, slots=True)
class Safety:
    min_height_m: float
    max_speed_m_s: float
    max_tilt_deg: float
    hover_settle_s: float
    allowed_modes: tuple[str, ...]


@dataclass(frozen=True, slots=True)
class Motors:
    """Spin of each motor output, in SERVO_OUTPUT_RAW channel order.

    ``spin[i]`` is +1 for a propeller turning counter-clockwise seen from above (its reaction
    torque yaws the body clockwise, positive yaw in NED) and −1 for clockwise.
    """

    spin: tuple[int, ...]
    pwm_min: int
    pwm_max: int


@dataclass(frozen=True, slots=True)
class Profile:
    name: str
    path: str
    description: str
    autopilot: AutopilotKind
    mass_kg: float
    loops: Loops
    streams: Streams
    hold: Hold
    release: Release
    safety: Safety
    motors: Motors


# --------------------------------------------------------------------------------------------
# Loading


def default_base_path() -> str:
    """The shipped base profile: ./airframes/qdrone-base.yaml, else the one beside the package."""
    local = Path("airframes/qdrone-base.yaml")
    if local.exists():
        return str(local)
    return str(Path(__file__).resolve().parent.parent / "airframes" / "qdrone-base.yaml")


def load_profile(path: str | Path) -> Profile:
    """Read and validate one airframe profile; raise :class:`ProfileError` on any fault."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as exc:
        raise ProfileError(p, "(file)", f"cannot read: {exc.strerror or exc}") from None
    except UnicodeDecodeError as exc:
        bad = exc.object[exc.start]
        line = exc.object[: exc.start].count(b"\n") + 1
        raise ProfileError(
            p, "(file)",
            f"not UTF-8 text (byte 0x{bad:02x} on line {line}); expected a YAML text file saved as"
            f" UTF-8",
        ) from None
    return parse_profile(text, p)


def parse_profile(text: str, path: str | Path = "<string>") -> Profile:
    """Validate profile YAML text; ``path`` only names the source in errors."""
    try:
        raw = yaml.load(text, Loader=_Loader)  # _Loader is a SafeLoader
    except _DuplicateKeyError as exc:
        raise ProfileError(
            path, exc.key,
            f"duplicate key (again on line {exc.line}); expected each key once: YAML would"
            f" silently keep only the last value",
        ) from None
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f"line {mark.line + 1}" if mark is not None else "(file)"
        problem = str(getattr(exc, "problem", None) or exc)
        if "'\\t'" in problem:
            problem += " (YAML indents with spaces, never with tabs)"
        elif "constructor for the tag" in problem:
            problem += " (a profile is plain data: tags such as !!python/object are refused, never run)"
        raise ProfileError(path, where, f"not valid YAML: {problem}") from None
    except RecursionError:
        raise ProfileError(path, "(file)", "not valid YAML: nested too deeply") from None
    if raw is None:
        raise ProfileError(path, "(file)", "empty (no YAML in it); expected an airframe profile, see "
                                           "airframes/TEMPLATE.yaml")
    r = _Reader(path)
    top = r.mapping(raw, "")
    r.keys(
        top,
        "",
        required={"name", "autopilot", "mass_kg", "loops", "streams", "hold", "release",
                  "safety", "motors"},
        optional={"description", "identification"},
    )
    if "identification" in top:
        _plain_data(r, r.mapping(top["identification"], "identification"), "identification")
    mass = r.in_range(top, "mass_kg", "", MASS_KG, "kg")
    autopilot = r.choice(top, "autopilot", ("px4", "ardupilot", "auto"))
    loops_raw = r.mapping(top["loops"], "loops")
    r.keys(loops_raw, "loops", required={"altitude", "tilt", "yaw"})
    loops = Loops(
        altitude=_loop(r, loops_raw["altitude"], "loops.altitude", mass=mass),
        tilt=_loop(r, loops_raw["tilt"], "loops.tilt", mass=None),
        yaw=_loop(r, loops_raw["yaw"], "loops.yaw", mass=None),
    )
    return Profile(
        name=r.string(top, "name"),
        path=str(path),
        description=r.string(top, "description") if "description" in top else "",
        autopilot=cast(AutopilotKind, autopilot),
        mass_kg=mass,
        loops=loops,
        streams=_streams(r, top["streams"]),
        hold=_hold(r, top["hold"], autopilot),
        release=_release(r, top["release"]),
        safety=_safety(r, top["safety"]),
        motors=_motors(r, top["motors"]),
    )


def _loop(r: _Reader, raw: object, key: str, *, mass: float | None) -> Loop:
    m = r.mapping(raw, key)
    cascade = "controller" in m
    names = {"K_eq", "T_p", "T_1", "tau", "assumed"} | ({"controller"} if cascade else {"K_c", "K_d"})
    if mass is None:
        names.add("inertia_kg_m2")
    r.keys(m, key, required=names, optional={"identified"})
    if "identified" in m:
        _plain_data(r, m["identified"], f"{key}.identified")
    controller = _cascade(r, m["controller"], f"{key}.controller") if cascade else None
    loop = Loop(
        K_c=math.nan if cascade else r.in_range(m, "K_c", key, GAIN),
        K_d=math.nan if cascade else r.in_range(
            m, "K_d", key, GAIN,
            note="the model is a PD loop: K_d = 0 makes the TID controller ratio improper"),
        K_eq=r.in_range(m, "K_eq", key, GAIN),
        T_p=r.in_range(m, "T_p", key, TIME_CONSTANT_S, "s"),
        T_1=r.in_range(m, "T_1", key, TIME_CONSTANT_S, "s"),
        tau=r.in_range(m, "tau", key, DELAY_S, "s"),
        inertia=mass if mass is not None else r.in_range(m, "inertia_kg_m2", key, INERTIA_KG_M2,
                                                          "kg·m²"),
        assumed=r.boolean(m, "assumed", key),
        controller=controller,
    )
    try:
        with np.errstate(all="ignore"):
            poles = closed_loop_poles(loop.K_c, loop.K_d, loop.K_eq, loop.T_p, T_1=loop.T_1,
                                      tau=loop.tau, controller=loop.controller_tf())
        ok = poles.size > 0 and bool(np.all(np.isfinite(poles)))
    except (ArithmeticError, ValueError, np.linalg.LinAlgError):
        ok = False
    if not ok:
        raise ProfileError(
            r.path, key,
            "the closed-loop poles of this loop cannot be computed (the numbers overflow or"
            " vanish); expected loop parameters of ordinary magnitudes: check K_c, K_d, K_eq, T_p,"
            " T_1, tau",
        )
    worst = float(np.max(poles.real))
    if worst >= 0.0:
        raise ProfileError(
            r.path, key,
            f"the identified loop with this {'cascade' if cascade else 'PD'} controller is unstable"
            f" (closed-loop pole with real"
            f" part {worst:+.3g} 1/s); expected parameters that fly: check K_c, K_d, K_eq, T_p,"
            f" T_1, tau",
        )
    return loop


CONTROLLER_GAIN = (0.0, 1e6, True)  # a cascade's P, I, D: 0 switches a term off
FILTER_HZ = (0.0, 1e4, True)  # a filter's cut-off: 0 is no filter


def _pid(r: _Reader, raw: object, key: str) -> Pid:
    m = r.mapping(raw, key)
    r.keys(m, key, required={"P"}, optional={"I", "D", "error_hz", "d_hz", "target_hz", "ff"})

    def opt(name: str, bounds: tuple[float, float, bool], unit: str = "") -> float:
        return r.in_range(m, name, key, bounds, unit) if name in m else 0.0

    return Pid(P=r.in_range(m, "P", key, GAIN), I=opt("I", CONTROLLER_GAIN),
               D=opt("D", CONTROLLER_GAIN), error_hz=opt("error_hz", FILTER_HZ, "Hz"),
               d_hz=opt("d_hz", FILTER_HZ, "Hz"), target_hz=opt("target_hz", FILTER_HZ, "Hz"),
               ff=opt("ff", CONTROLLER_GAIN))


def _cascade(r: _Reader, raw: object, key: str) -> Cascade:
    m = r.mapping(raw, key)
    r.keys(m, key, required={"kind", "outer_p", "rate", "rate_feedback_hz", "scale", "output_hz"},
           optional={"accel", "accel_feedback_hz"})
    r.choice(m, "kind", ("cascade",), key)
    if "accel_feedback_hz" in m and "accel" not in m:
        raise ProfileError(r.path, f"{key}.accel_feedback_hz",
                           "an acceleration feedback filter without an accel stage; expected both or"
                           " neither")
    return Cascade(
        outer_p=r.in_range(m, "outer_p", key, GAIN, "1/s"),
        rate=_pid(r, m["rate"], f"{key}.rate"),
        accel=_pid(r, m["accel"], f"{key}.accel") if "accel" in m else None,
        rate_feedback_hz=r.in_range(m, "rate_feedback_hz", key, FILTER_HZ, "Hz"),
        accel_feedback_hz=(r.in_range(m, "accel_feedback_hz", key, FILTER_HZ, "Hz")
                           if "accel_feedback_hz" in m else 0.0),
        scale=r.in_range(m, "scale", key, GAIN),
        output_hz=r.in_range(m, "output_hz", key, FILTER_HZ, "Hz"),
    )


def _plain_data(r: _Reader, raw: object, key: str, depth: int = 0) -> None:
    """A provenance record (what identified a number, how well): strings, numbers, booleans,
    and lists or mappings of them, a few levels deep; nothing else."""
    if depth > 4:
        raise ProfileError(r.path, key, "nested too deeply; expected a flat record of the identification")
    if isinstance(raw, dict):
        for k, v in raw.items():
            _plain_data(r, v, f"{key}.{k}", depth + 1)
    elif isinstance(raw, list):
        for i, v in enumerate(raw):
            _plain_data(r, v, f"{key}[{i}]", depth + 1)
    elif raw is not None and not isinstance(raw, str | int | float | bool):
        raise ProfileError(r.path, key, f"expected text, a number or true/false, got {type(raw).__name__}")


def _streams(r: _Reader, raw: object) -> Streams:
    m = r.mapping(raw, "streams")
    fields = ("attitude_hz", "local_position_ned_hz", "highres_imu_hz", "servo_output_raw_hz",
              "position_target_local_ned_hz")
    r.keys(m, "streams", required=set(fields))
    rates = {f: r.non_negative(m, f, "streams") for f in fields}
    for f, hz in rates.items():
        if f in ("attitude_hz", "local_position_ned_hz", "highres_imu_hz"):
            if not MIN_REQUIRED_STREAM_HZ <= hz <= MAX_STREAM_HZ:
                raise ProfileError(
                    r.path, f"streams.{f}",
                    f"expected a rate in [{MIN_REQUIRED_STREAM_HZ:g}, {MAX_STREAM_HZ:g}] Hz, got"
                    f" {hz:g}: the detector needs this stream, and the aligner treats samples more"
                    f" than 0.25 s apart as a gap",
                )
        elif hz != 0.0 and not MIN_OPTIONAL_STREAM_HZ <= hz <= MAX_STREAM_HZ:
            raise ProfileError(
                r.path, f"streams.{f}",
                f"expected 0 (off) or a rate in [{MIN_OPTIONAL_STREAM_HZ:g}, {MAX_STREAM_HZ:g}] Hz,"
                f" got {hz:g}",
            )
    return Streams(**rates)


def _hold(r: _Reader, raw: object, autopilot: str) -> Hold:
    m = r.mapping(raw, "hold")
    r.keys(m, "hold", required={"method", "time_s"})
    method = r.choice(m, "method", ("auto", "loiter", "brake", "guided", "reposition", "offboard"),
                      "hold")
    if method not in _HOLD_BY_AUTOPILOT[autopilot]:
        raise ProfileError(
            r.path, "hold.method",
            f"{method!r} is not a hold method for autopilot {autopilot!r}; expected one of "
            f"{sorted(_HOLD_BY_AUTOPILOT[autopilot])}",
        )
    return Hold(method=cast(HoldMethod, method), time_s=r.positive(m, "time_s", "hold"))


def _release(r: _Reader, raw: object) -> Release:
    m = r.mapping(raw, "release")
    if "method" not in m:
        raise ProfileError(r.path, "release.method", "missing; expected gripper, servo or dynamixel")
    method = r.choice(m, "method", ("gripper", "servo", "dynamixel"), "release")
    if method == "gripper":
        r.keys(m, "release", required={"method", "gripper_instance"})
        return Release(method="gripper", gripper_instance=r.integer(m, "gripper_instance",
                                                                    "release", lo=1, hi=255))
    if method == "servo":
        r.keys(m, "release", required={"method", "servo", "pwm_closed", "pwm_open"})
        rel = Release(
            method="servo",
            servo=r.integer(m, "servo", "release", lo=1, hi=16),
            pwm_closed=r.integer(m, "pwm_closed", "release", lo=500, hi=2500),
            pwm_open=r.integer(m, "pwm_open", "release", lo=500, hi=2500),
        )
        if rel.pwm_open == rel.pwm_closed:
            raise ProfileError(r.path, "release.pwm_open", "expected a PWM different from pwm_closed")
        return rel
    r.keys(m, "release", required={"method", "port", "baud", "dynamixel_id", "position_closed",
                                   "position_open"})
    return Release(
        method="dynamixel",
        port=r.string(m, "port", "release"),
        baud=r.integer(m, "baud", "release", lo=9600, hi=4_500_000),
        dynamixel_id=r.integer(m, "dynamixel_id", "release", lo=0, hi=252),
        position_closed=r.integer(m, "position_closed", "release", lo=0, hi=4095),
        position_open=r.integer(m, "position_open", "release", lo=0, hi=4095),
    )


def _safety(r: _Reader, raw: object) -> Safety:
    m = r.mapping(raw, "safety")
    r.keys(m, "safety", required={"min_height_m", "max_speed_m_s", "max_tilt_deg",
                                  "hover_settle_s", "allowed_modes"})
    modes = m["allowed_modes"]
    if not isinstance(modes, list) or not modes or not all(isinstance(x, str) for x in modes):
        raise ProfileError(r.path, "safety.allowed_modes",
                           "expected a non-empty list of flight mode names")
    tilt = r.positive(m, "max_tilt_deg", "safety")
    if tilt >= 90.0:
        raise ProfileError(r.path, "safety.max_tilt_deg", "expected less than 90 degrees")
    return Safety(
        min_height_m=r.positive(m, "min_height_m", "safety"),
        max_speed_m_s=r.positive(m, "max_speed_m_s", "safety"),
        max_tilt_deg=tilt,
        hover_settle_s=r.non_negative(m, "hover_settle_s", "safety"),
        allowed_modes=tuple(x.upper() for x in modes),
    )


def _motors(r: _Reader, raw: object) -> Motors:
    m = r.mapping(raw, "motors")
    r.keys(m, "motors", required={"spin", "pwm_min", "pwm_max"})
    spin = m["spin"]
    if (
        not isinstance(spin, list)
        or not 3 <= len(spin) <= 16
        or not all(s in ("cw", "ccw") for s in spin)
    ):
        raise ProfileError(r.path, "motors.spin",
                           "expected a list of 3 to 16 entries, each 'cw' or 'ccw', one per motor "
                           "output in SERVO_OUTPUT_RAW order")
    signs = tuple(1 if s == "ccw" else -1 for s in spin)
    if sum(signs) != 0:
        raise ProfileError(r.path, "motors.spin",
                           "expected as many 'cw' as 'ccw' motors (a multirotor's yaw balance)")
    lo = r.integer(m, "pwm_min", "motors", lo=500, hi=2500)
    hi = r.integer(m, "pwm_max", "motors", lo=500, hi=2500)
    if hi <= lo:
        raise ProfileError(r.path, "motors.pwm_max", "expected more than pwm_min")
    return Motors(spin=signs, pwm_min=lo, pwm_max=hi)


class _Reader:
    """Typed access to the parsed YAML that names the file and key in every error."""

    def __init__(self, path: str | Path) -> None:
        self.path = path

    def _key(self, section: str, key: str) -> str:
        return f"{section}.{key}" if section else key

    def mapping(self, raw: object, key: str) -> Mapping[str, Any]:
        if not isinstance(raw, dict):
            raise ProfileError(self.path, key or "(top level)",
                               f"expected a mapping of keys, got {type(raw).__name__}")
        return cast(Mapping[str, Any], raw)

    def keys(self, m: Mapping[str, Any], section: str, *, required: set[str],
             optional: set[str] = frozenset()) -> None:  # type: ignore[assignment]
        for k in m:
            if k not in required and k not in optional:
                raise ProfileError(self.path, self._key(section, str(k)),
                                   f"unknown key; expected one of {sorted(required | optional)}")
        for k in sorted(required):
            if k not in m:
                raise ProfileError(self.path, self._key(section, k), "missing")

    def number(self, m: Mapping[str, Any], key: str, section: str = "") -> float:
        v = m[key]
        if isinstance(v, str):
            raise ProfileError(self.path, self._key(section, key),
                               f"expected a number, got {_describe_string(v)}")
        if isinstance(v, bool) or not isinstance(v, int | float):
            raise ProfileError(self.path, self._key(section, key),
                               f"expected a number, got {v!r}")
        try:
            x = float(v)
        except OverflowError:
            raise ProfileError(
                self.path, self._key(section, key),
                f"expected a finite number, got an integer of {len(str(abs(v)))} digits",
            ) from None
        if not math.isfinite(x):
            raise ProfileError(self.path, self._key(section, key), f"expected a finite number, got {v}")
        return x

    def in_range(self, m: Mapping[str, Any], key: str, section: str,
                 bounds: tuple[float, float, bool], unit: str = "", *, note: str = "") -> float:
        """A number in [lo, hi] (or (lo, hi] when ``bounds[2]`` is false)."""
        lo, hi, lo_closed = bounds
        v = self.number(m, key, section)
        if (v >= lo if lo_closed else v > lo) and v <= hi:
            return v
        interval = f"{'[' if lo_closed else '('}{lo:g}, {hi:g}]" + (f" {unit}" if unit else "")
        raise ProfileError(self.path, self._key(section, key),
                           f"expected a value in {interval}, got {v:g}" + (f" ({note})" if note else ""))

    def positive(self, m: Mapping[str, Any], key: str, section: str = "") -> float:
        v = self.number(m, key, section)
        if v <= 0.0:
            raise ProfileError(self.path, self._key(section, key), f"expected a value > 0, got {v:g}")
        return v

    def non_negative(self, m: Mapping[str, Any], key: str, section: str = "") -> float:
        v = self.number(m, key, section)
        if v < 0.0:
            raise ProfileError(self.path, self._key(section, key), f"expected a value >= 0, got {v:g}")
        return v

    def integer(self, m: Mapping[str, Any], key: str, section: str, *, lo: int, hi: int) -> int:
        v = m[key]
        if isinstance(v, bool) or not isinstance(v, int):
            raise ProfileError(self.path, self._key(section, key), f"expected an integer, got {v!r}")
        if not lo <= v <= hi:
            raise ProfileError(self.path, self._key(section, key),
                               f"expected an integer in [{lo}, {hi}], got {v}")
        return v

    def boolean(self, m: Mapping[str, Any], key: str, section: str = "") -> bool:
        v = m[key]
        if not isinstance(v, bool):
            raise ProfileError(self.path, self._key(section, key), f"expected true or false, got {v!r}")
        return v

    def string(self, m: Mapping[str, Any], key: str, section: str = "") -> str:
        v = m[key]
        if not isinstance(v, str) or not v.strip():
            raise ProfileError(self.path, self._key(section, key), f"expected a non-empty string, got {v!r}")
        return v

    def choice(self, m: Mapping[str, Any], key: str, options: tuple[str, ...],
               section: str = "") -> str:
        v = m[key]
        if v not in options:
            raise ProfileError(self.path, self._key(section, key),
                               f"expected one of {list(options)}, got {v!r}")
        return cast(str, v)


def _describe_string(v: str) -> str:
    """``v`` for a "got ..." message; says so when the string reads as a number."""
    try:
        float(v)
    except ValueError:
        return repr(v)
    if _yaml_number(v):
        return f"the string {v!r} (it is quoted: write it without quotes)"
    fixed = _yaml_float_spelling(v)
    if fixed is None:
        return f"the string {v!r} (YAML reads {v.strip()} as text)"
    return f"the string {v!r} (YAML reads {v.strip()} as text: write {fixed})"


def _yaml_number(text: str) -> bool:
    """Whether ``text``, written as a plain YAML scalar, loads as a number."""
    try:
        x = yaml.safe_load(text)
    except yaml.YAMLError:
        return False
    return isinstance(x, int | float) and not isinstance(x, bool)


def _yaml_float_spelling(text: str) -> str | None:
    """A spelling of the float in ``text`` that YAML 1.1 reads as a number (5e-1 → 5.0e-1)."""
    for candidate in (text.strip(), repr(float(text))):
        mantissa, e, exponent = candidate.replace("E", "e").partition("e")
        if "." not in mantissa:
            mantissa += ".0"
        if e and exponent[:1] not in ("+", "-"):
            exponent = "+" + exponent
        fixed = mantissa + e + exponent
        if _yaml_number(fixed) and math.isfinite(float(fixed.replace("_", ""))):
            return fixed
    return None


class _DuplicateKeyError(Exception):
    def __init__(self, key: str, line: int) -> None:
        super().__init__(key)
        self.key = key
        self.line = line


class _Loader(yaml.SafeLoader):
    """A SafeLoader whose mappings reject a key given twice, naming its dotted path."""

    _paths: dict[int, str]

    def construct_document(self, node: yaml.Node) -> Any:
        self._paths = {}
        self._index(node, "", set())
        return super().construct_document(node)

    def _index(self, node: yaml.Node, path: str, seen: set[int]) -> None:
        if id(node) in seen:  # an alias: indexed where its anchor is
            return
        seen.add(id(node))
        if isinstance(node, yaml.MappingNode):
            self._paths[id(node)] = path
            for k, v in node.value:
                name = str(k.value) if isinstance(k, yaml.ScalarNode) else "?"
                self._index(v, f"{path}.{name}" if path else name, seen)
        elif isinstance(node, yaml.SequenceNode):
            for i, v in enumerate(node.value):
                self._index(v, f"{path}[{i}]", seen)

    def construct_mapping(self, node: yaml.MappingNode, deep: bool = False) -> dict[Any, Any]:
        # before SafeLoader flattens merge keys (<<), which a later key may override
        seen: set[Any] = set()
        for k, _ in node.value:
            if k.tag == "tag:yaml.org,2002:merge":
                continue
            key = self.construct_object(k, deep=True)
            try:
                duplicate = key in seen
            except TypeError:  # unhashable: SafeLoader reports it
                continue
            if duplicate:
                path = self._paths.get(id(node), "")
                raise _DuplicateKeyError(f"{path}.{key}" if path else str(key),
                                         k.start_mark.line + 1)
            seen.add(key)
        return super().construct_mapping(node, deep=deep)
