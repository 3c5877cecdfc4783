"""The controllers the autopilots run, read from their parameters (see :mod:`companion.identify`)."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import numpy as np
from numpy.typing import NDArray

from companion.errors import IdentifyError
from companion.frames import GRAVITY
from companion.identify.flight import Flight
from companion.loopmodel import Cascade, Pid
from companion.vehicle import Flavour

Array = NDArray[np.float64]


ARDUPILOT_THROTTLE_CUTOFF_HZ = 2.0
"""ArduCopter's POSCONTROL_THROTTLE_CUTOFF_FREQ_HZ: the motors' filter on the altitude
controller's throttle, a constant of its code, not a parameter (AC_PosControl.cpp)."""


# The controllers, from the parameters


def _param(params: Mapping[str, float], names: str | Sequence[str], used: dict[str, float],
           missing: list[str], default: float | None = None) -> float:
    for n in (names,) if isinstance(names, str) else names:
        if n in params:
            used[n] = params[n]
            return params[n]
    if default is not None:
        return default
    missing.append(names if isinstance(names, str) else names[0])
    return math.nan


def controller_from_params(flavour: Flavour, loop: str, params: Mapping[str, float]
                           ) -> tuple[Cascade, dict[str, float]]:
    """The autopilot's cascade for ``loop`` (altitude, yaw, tilt) from its parameters, with the
    parameters read. Raises :class:`IdentifyError` naming every parameter that is missing."""
    used: dict[str, float] = {}
    missing: list[str] = []

    def g(names: str | Sequence[str], default: float | None = None) -> float:
        return _param(params, names, used, missing, default)

    if flavour == "ardupilot" and loop == "altitude":
        c = Cascade(
            outer_p=g("PSC_POSZ_P"),
            rate=Pid(P=g("PSC_VELZ_P"), I=g("PSC_VELZ_I", 0.0), D=g("PSC_VELZ_D", 0.0),
                     error_hz=g("PSC_VELZ_FLTE", 0.0), d_hz=g("PSC_VELZ_FLTD", 0.0),
                     ff=g("PSC_VELZ_FF", 0.0)),
            accel=Pid(P=g("PSC_ACCZ_P"), I=g("PSC_ACCZ_I", 0.0), D=g("PSC_ACCZ_D", 0.0),
                      error_hz=g("PSC_ACCZ_FLTE", 0.0), d_hz=g("PSC_ACCZ_FLTD", 0.0),
                      target_hz=g("PSC_ACCZ_FLTT", 0.0), ff=g("PSC_ACCZ_FF", 0.0)),
            accel_feedback_hz=g("INS_ACCEL_FILTER", 0.0),
            scale=0.1,  # throttle = 0.001 × PID(cm/s²): 0.1 per m/s²
            output_hz=ARDUPILOT_THROTTLE_CUTOFF_HZ,
        )
    elif flavour == "ardupilot" and loop in ("yaw", "tilt"):
        ax = "YAW" if loop == "yaw" else "RLL"
        c = Cascade(
            outer_p=g(f"ATC_ANG_{ax}_P"),
            rate=Pid(P=g(f"ATC_RAT_{ax}_P"), I=g(f"ATC_RAT_{ax}_I", 0.0), D=g(f"ATC_RAT_{ax}_D", 0.0),
                     error_hz=g(f"ATC_RAT_{ax}_FLTE", 0.0), d_hz=g(f"ATC_RAT_{ax}_FLTD", 0.0),
                     target_hz=g(f"ATC_RAT_{ax}_FLTT", 0.0), ff=g(f"ATC_RAT_{ax}_FF", 0.0)),
            rate_feedback_hz=g("INS_GYRO_FILTER", 0.0),
            scale=1.0, output_hz=0.0,
        )
    elif flavour == "px4" and loop == "altitude":
        hover = g("MPC_THR_HOVER")
        c = Cascade(
            outer_p=g("MPC_Z_P"),
            rate=Pid(P=g("MPC_Z_VEL_P_ACC"), I=g("MPC_Z_VEL_I_ACC", 0.0),
                     D=g("MPC_Z_VEL_D_ACC", 0.0), d_hz=g("MPC_VELD_LP", 0.0)),
            scale=hover / GRAVITY,  # thrust = acceleration × hover thrust / g
            output_hz=0.0,
        )
    elif flavour == "px4" and loop in ("yaw", "tilt"):
        ax = "YAW" if loop == "yaw" else "ROLL"
        k = g(f"MC_{ax}RATE_K", 1.0)
        c = Cascade(
            outer_p=g(f"MC_{ax}_P"),
            rate=Pid(P=k * g(f"MC_{ax}RATE_P"), I=k * g(f"MC_{ax}RATE_I", 0.0),
                     D=k * g(f"MC_{ax}RATE_D", 0.0), d_hz=g("IMU_DGYRO_CUTOFF", 0.0),
                     ff=g(f"MC_{ax}RATE_FF", 0.0)),
            rate_feedback_hz=g("IMU_GYRO_CUTOFF", 0.0),
            scale=1.0, output_hz=0.0,
        )
    else:
        raise IdentifyError(f"no controller model for the {loop} loop of {flavour}")
    if missing:
        raise IdentifyError(
            f"the log's parameters lack {', '.join(sorted(set(missing)))}: expected the {flavour} "
            f"{loop} controller's gains (is this a multicopter on {flavour}?)")
    return c, used


def hover_thrust(flight: Flight) -> tuple[float, str, list[str]]:
    """The hover throttle / thrust (0–1) the altitude controller's output reaches at hover, its
    source and notes.

    ArduPilot: ``MOT_THST_HOVER`` as last logged when the autopilot learns it in flight
    (MOT_HOVER_LEARN ≠ 0, its default); with learning off the parameter may be stale, so the
    throttle is worked out from the motors' hover PWM through ArduPilot's own thrust curve
    (MOT_PWM_MIN/MAX, MOT_SPIN_MIN/MAX, MOT_THST_EXPO; battery and air-density compensation
    left out). PX4: ``MPC_THR_HOVER``.
    """
    params = flight.params
    name = "MOT_THST_HOVER" if flight.flavour == "ardupilot" else "MPC_THR_HOVER"
    v = params.get(name)
    notes: list[str] = []
    curve = _ardupilot_curve_hover(flight) if flight.flavour == "ardupilot" else None
    if curve is not None:
        notes.append(f"the motors' hover PWM through ArduPilot's thrust curve gives {curve:.3f}")
    if flight.flavour == "ardupilot" and params.get("MOT_HOVER_LEARN", 2.0) == 0.0 and curve is not None:
        notes.append(f"MOT_HOVER_LEARN is 0: {name} = {v} is not learned in flight, the thrust "
                     f"curve's value is used")
        return curve, "the hover PWM through the thrust curve", notes
    if v is None or not 0.05 <= v <= 0.95:
        raise IdentifyError(f"the log's parameters give {name} = {v}; expected the hover thrust "
                            f"between 0.05 and 0.95 (K_eq = g / hover thrust)")
    if curve is not None and abs(curve - v) > 0.15 * v:
        notes.append(f"{name} {v:.3f} and the thrust curve's {curve:.3f} differ by more than 15 %: "
                     f"check MOT_THST_EXPO and MOT_SPIN_*")
    return float(v), name, notes


def _ardupilot_curve_hover(flight: Flight) -> float | None:
    """ArduPilot's throttle at hover from the motors' median airborne PWM (AP_MotorsMulticopter:
    pwm = min + (max − min)(spin_min + (spin_max − spin_min) a), thrust = (1 − expo) a + expo a²)."""
    p = flight.params
    try:
        lo = p.get("MOT_PWM_MIN") or 1000.0
        hi = p.get("MOT_PWM_MAX") or 2000.0
        s0, s1, expo = p["MOT_SPIN_MIN"], p["MOT_SPIN_MAX"], p["MOT_THST_EXPO"]
    except KeyError:
        return None
    if not flight.airborne.any() or hi <= lo or s1 <= s0:
        return None
    pwm = float(np.median(np.mean(flight.pwm[flight.airborne], axis=1)))
    act = ((pwm - lo) / (hi - lo) - s0) / (s1 - s0)
    if not 0.0 < act < 1.0:
        return None
    return float((1.0 - expo) * act + expo * act * act)


# --------------------------------------------------------------------------------------------
# Fitting the plant
