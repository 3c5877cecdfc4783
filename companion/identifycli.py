"""``companion identify``: a profile from a flight log, or from a flight it flies itself.

``companion identify LOG.tlog --out airframes/NAME.yaml --mass-kg M`` identifies the loops
(:mod:`companion.identify`) and writes a profile that ``companion check`` accepts, each number
with its source and fit quality, and what stayed assumed. ``--connection C`` first flies a small
excitation on a hovering vehicle (:mod:`companion.excite`), records it beside the profile, then
identifies from that recording.
"""

from __future__ import annotations

import argparse
import asyncio
import math
from dataclasses import asdict
from pathlib import Path
from typing import Any

import yaml

from companion.errors import ProfileError
from companion.identify import Identified, IdentifyError, LoopResult, identify, load_flight
from companion.loopmodel import Cascade, Pid
from companion.profile import Loop, default_base_path, load_profile

_ARDUPILOT_SPIN = {(1, 0): (1, 1, -1, -1), (1, 1): (1, 1, -1, -1),  # quad + and X
                   (2, 0): (-1, 1, -1, 1, 1, -1), (2, 1): (-1, 1, -1, 1, 1, -1)}  # hexa + and X
"""ArduPilot's motor spin (ccw +1) by (FRAME_CLASS, FRAME_TYPE), AP_MotorsMatrix's tables: used
when the flight has no yaw excitation to measure it from."""


def _num(x: float) -> float:
    """A float rounded to 6 significant digits for the profile (what the fit can tell)."""
    return float(f"{x:.6g}")


def _pid(p: Pid) -> dict[str, float]:
    return {k: _num(v) for k, v in asdict(p).items() if k == "P" or v}


def _controller(c: Cascade) -> dict[str, Any]:
    out: dict[str, Any] = {"kind": "cascade", "outer_p": _num(c.outer_p), "rate": _pid(c.rate)}
    if c.accel is not None:
        out["accel"] = _pid(c.accel)
        out["accel_feedback_hz"] = _num(c.accel_feedback_hz)
    out.update(rate_feedback_hz=_num(c.rate_feedback_hz), scale=_num(c.scale),
               output_hz=_num(c.output_hz))
    return out


def _loop(name: str, r: LoopResult) -> dict[str, Any]:
    lp: Loop = r.loop
    out: dict[str, Any] = {}
    if lp.controller is None:
        out.update(K_c=_num(lp.K_c), K_d=_num(lp.K_d))
    out.update(K_eq=_num(lp.K_eq), T_p=_num(lp.T_p), T_1=_num(lp.T_1), tau=_num(lp.tau))
    if name != "altitude":
        out["inertia_kg_m2"] = _num(lp.inertia)
    out["assumed"] = lp.assumed
    if lp.controller is not None:
        out["controller"] = _controller(lp.controller)
    rec: dict[str, Any] = {"notes": list(r.notes)}
    if r.fit is not None:
        rec.update(fit_r2=_num(r.fit.r2_fit), holdout_r2=_num(r.fit.r2_holdout),
                   fit_s=_num(r.fit.samples_fit / 400.0), holdout_s=_num(r.fit.samples_holdout / 400.0),
                   windows=r.window)
    if r.params:
        rec["parameters"] = {k: _num(v) for k, v in sorted(r.params.items())}
    out["identified"] = rec
    return out


def profile_document(result: Identified, *, name: str, log: str, spin: tuple[int, ...]) -> str:
    """The profile's YAML text: the identified loops, and the service's sections set for the
    autopilot (what to ask for, how to hold and release, the gate) for the user to review."""
    f = result.flight
    ardu = result.flavour == "ardupilot"
    params = f.params
    assumed = [f"{n}: {r.notes[0]}" for n, r in result.loops.items() if r.fit is None]
    if result.loops["yaw"].fit is None or result.spin is None:
        assumed.append("motors.spin: from the frame's motor table, not measured (no yaw excitation)")
    doc: dict[str, Any] = {
        "name": name,
        "description": f"identified by companion identify from {Path(log).name} "
                       f"({result.flavour}, {f.motors} motors)",
        "autopilot": result.flavour,
        "mass_kg": _num(result.mass_kg),
        "loops": {n: _loop(n, result.loops[n]) for n in ("altitude", "tilt", "yaw")},
        "streams": {"attitude_hz": 250, "local_position_ned_hz": 100, "highres_imu_hz": 250,
                    "servo_output_raw_hz": 50, "position_target_local_ned_hz": 50},
        "hold": {"method": "guided" if ardu else "loiter", "time_s": 3.0},
        "release": {"method": "gripper", "gripper_instance": 1},
        "safety": {"min_height_m": 1.0, "max_speed_m_s": 0.3, "max_tilt_deg": 15,
                   "hover_settle_s": 2.0,
                   "allowed_modes": (["GUIDED", "LOITER", "POSHOLD", "BRAKE", "AUTO"] if ardu
                                     else ["POSCTL", "OFFBOARD", "AUTO.LOITER", "AUTO.MISSION"])},
        "motors": {"spin": ["ccw" if s > 0 else "cw" for s in spin],
                   "pwm_min": int(params.get("MOT_PWM_MIN", 1000) or 1000),
                   "pwm_max": int(params.get("MOT_PWM_MAX", 2000) or 2000)},
        "identification": {
            "tool": "companion identify", "log": Path(log).name,
            "rates_delivered_hz": {k: _num(v) for k, v in f.rates_hz.items()},
            "pwm_per_unit_throttle": _num(result.pwm_per_throttle),
            "assumed": assumed,
        },
    }
    head = ("# Made by `companion identify` from a flight log: the loops' plants fitted from the "
            "motors to the\n# motion, their controllers read from the autopilot's parameters "
            "(each loop's 'identified'\n# record says what came from where and how well it "
            "predicts a held-out part of the flight).\n# Review the service's sections (streams, "
            "hold, release, safety) for your vehicle.\n")
    return head + yaml.safe_dump(doc, sort_keys=False, default_flow_style=None, width=100,
                                 allow_unicode=True)


def _spin(result: Identified) -> tuple[int, ...]:
    if result.spin is not None:
        return result.spin
    p = result.flight.params
    key = (int(p.get("FRAME_CLASS", -1)), int(p.get("FRAME_TYPE", -1)))
    if result.flavour == "ardupilot" and key in _ARDUPILOT_SPIN:
        return _ARDUPILOT_SPIN[key]
    raise IdentifyError(
        "the motors' spin directions were not measured (the flight has no yaw excitation) and "
        "the frame is not in the built-in table; expected yaw steps in the flight, or --spin "
        "ccw,cw,... in SERVO_OUTPUT_RAW order")


def identify_to_profile(log: str | Path, out: str | Path, *, mass_kg: float, name: str,
                        axes: tuple[str, ...], motors: int | None = None,
                        inertia_yaw: float | None = None, inertia_tilt: float | None = None,
                        spin: tuple[int, ...] | None = None, autopilot: str | None = None) -> Identified:
    """Identify ``log`` and write the profile at ``out``; the written file is checked as
    ``companion check`` does. Returns what was identified."""
    flight = load_flight(log, motors=motors)
    if autopilot is not None and autopilot != flight.flavour:
        raise IdentifyError(f"--autopilot {autopilot}: the log's autopilot says it is "
                            f"{flight.flavour}; expected the same")
    base = load_profile(default_base_path())
    result = identify(flight, mass_kg=mass_kg, axes=axes, inertia_yaw=inertia_yaw,
                      inertia_tilt=inertia_tilt, fallback={"yaw": base.loops.yaw, "tilt": base.loops.tilt})
    chosen = spin if spin is not None else _spin(result)
    if len(chosen) != flight.motors:
        raise IdentifyError(f"--spin gives {len(chosen)} motors; the flight has {flight.motors}")
    text = profile_document(result, name=name, log=str(log), spin=chosen)
    path = Path(out)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text, encoding="utf-8")
    try:
        load_profile(tmp)  # what `companion check` does: a profile it refuses is not written
    except ProfileError as exc:
        tmp.unlink()
        raise IdentifyError(f"the identified profile is not one `companion check` accepts: "
                            f"{exc.key}: {exc.reason}") from None
    tmp.replace(path)
    return result


def _summary(result: Identified, out: str) -> str:
    rows = [f"wrote {out} ({result.flavour}, {result.flight.motors} motors, {result.mass_kg:g} kg)",
            f"{'loop':9} {'K_eq':>9} {'T_p s':>8} {'tau s':>7} {'T_1 s':>7} {'fit R²':>7} "
            f"{'held-out R²':>11}  source"]
    for n in ("altitude", "yaw", "tilt"):
        r = result.loops[n]
        lp = r.loop
        fit = (f"{r.fit.r2_fit:7.4f} {r.fit.r2_holdout:11.4f}" if r.fit is not None
               else f"{'-':>7} {'-':>11}")
        src = "identified" if r.fit is not None else r.notes[0]
        rows.append(f"{n:9} {lp.K_eq:9.4g} {lp.T_p:8.4f} {lp.tau:7.4f} {lp.T_1:7.3g} {fit}  {src}")
    return "\n".join(rows)


def _cmd_identify(args: argparse.Namespace) -> int:
    axes = tuple(a.strip() for a in args.axes.split(",") if a.strip())
    bad = [a for a in axes if a not in ("altitude", "yaw", "tilt")]
    if bad or "altitude" not in axes:
        raise SystemExit(f"error: --axes {args.axes!r}: expected altitude and any of yaw, tilt")
    if not (math.isfinite(args.mass_kg) and 0.01 <= args.mass_kg <= 1000.0):
        raise SystemExit(f"error: --mass-kg {args.mass_kg}: expected the vehicle's measured mass, "
                         f"0.01 to 1000 kg")
    spin = None
    if args.spin:
        words = [w.strip() for w in args.spin.split(",")]
        if any(w not in ("cw", "ccw") for w in words):
            raise SystemExit(f"error: --spin {args.spin!r}: expected ccw/cw per motor, comma-separated")
        spin = tuple(1 if w == "ccw" else -1 for w in words)
    out = Path(args.out)
    name = args.name or out.stem
    log = args.log
    if args.connection:
        from companion.excite import fly_excitation

        if log is not None:
            raise SystemExit("error: give a LOG or --connection, not both")
        log = str(out.with_suffix(".tlog"))
        report = asyncio.run(fly_excitation(
            args.connection, Path(log), axes=tuple(a for a in axes if a != "tilt"),
            on_event=lambda text: print(text, flush=True)))
        if report.aborted:
            print(f"excitation aborted: {report.aborted}; the recording is kept at {log}")
            return 1
    elif log is None:
        raise SystemExit("error: give a LOG.tlog to identify from, or --connection to fly one")
    result = identify_to_profile(log, out, mass_kg=args.mass_kg, name=name, axes=axes,
                                 motors=args.motors, inertia_yaw=args.inertia_yaw,
                                 inertia_tilt=args.inertia_tilt, spin=spin, autopilot=args.autopilot)
    print(_summary(result, str(out)))
    return 0


def register(sub: Any) -> None:
    p = sub.add_parser("identify", help="an airframe profile from a flight: fit the loops, read "
                                        "the controllers")
    p.add_argument("log", nargs="?", metavar="LOG.tlog", help="a logged flight with an excitation")
    p.add_argument("--connection", help="fly the excitation on a hovering vehicle over this link "
                                        "(e.g. tcp:127.0.0.1:5762) and identify from it")
    p.add_argument("--out", required=True, help="the profile to write (YAML)")
    p.add_argument("--mass-kg", type=float, required=True,
                   help="the vehicle's mass with its payload, weighed (the flight cannot tell it)")
    p.add_argument("--name", help="the profile's name (default: the file's stem)")
    p.add_argument("--autopilot", choices=("ardupilot", "px4"),
                   help="the autopilot, checked against the log's HEARTBEAT")
    p.add_argument("--axes", default="altitude,yaw,tilt",
                   help="loops to identify; altitude is required (default %(default)s)")
    p.add_argument("--motors", type=int, help="number of motor outputs (default: from the frame)")
    p.add_argument("--spin", help="motor spin in SERVO_OUTPUT_RAW order, e.g. ccw,ccw,cw,cw "
                                  "(default: measured from the yaw excitation)")
    p.add_argument("--inertia-yaw", type=float, help="yaw moment of inertia, kg·m² (else assumed)")
    p.add_argument("--inertia-tilt", type=float, help="roll moment of inertia, kg·m² (else assumed)")
    p.set_defaults(func=_cmd_identify)
