"""An airframe's loop model from a logged flight: what ``companion identify`` does.

The TID needs, per loop, the closed loop that turns an external force into the error the
features see (:mod:`companion.loopmodel`): the plant (K_eq, T_p, τ, T_1, the mass or inertia)
and the controller. A real autopilot's controller is a cascade whose gains are its parameters,
so they are *read*, not fitted (:func:`controller_from_params`, from the PARAM_VALUE messages in
the log); the plant is *fitted*, from the motors to the motion:

    a(t) = Σ_i k_i L(pwm_i)(t) − ẋ(t) / T_1 + c,     L = e^{−τ s} / (T_p s + 1)

with a the vertical acceleration (the IMU's specific force rotated into the world, gravity
removed) for the altitude loop, and the yaw (roll) angular acceleration for the yaw (tilt) loop.
For altitude every motor counts alike (k_i = K_pwm / N on the mean PWM); for yaw and roll each
motor's deviation from the mean has its own k_i, whose signs are the motors' spin (yaw) and
side (roll). T_p and τ are found by a grid and a refinement; k, 1/T_1 and c by least squares.
The fit uses the first repetition of the excitation (or the first half of the airborne time)
and is scored by R² on the second: the held-out part.

K_eq is the acceleration per unit of the *controller's* output. For altitude that output is the
throttle (ArduPilot) or the normalised thrust (PX4), which both autopilots linearise so that
their hover value gives g: K_eq = g / hover thrust (MOT_THST_HOVER, MPC_THR_HOVER). The fit
gives the same in PWM units (K_pwm), so their ratio is the motors' PWM per unit of throttle at
hover, measured. ArduPilot's mixer adds a yaw or roll output to each motor with a factor
normalised to ±0.5, so for those axes K_eq = 0.5 · (PWM per throttle) · Σ k_i² / max |k_i|.

Refused with an :class:`IdentifyError` naming why: a missing stream or parameter, an
excitation too small to identify anything, or a held-out R² below :data:`MIN_R2`.
"""

from __future__ import annotations

from companion.errors import IdentifyError
from companion.identify.controllers import ARDUPILOT_THROTTLE_CUTOFF_HZ, controller_from_params, hover_thrust
from companion.identify.fit import PlantFit, derivative, fit_plant, lag, r2
from companion.identify.flight import AIRBORNE_MIN_M, RATE_HZ, Flight, load_flight
from companion.identify.loops import (
    MIN_ALTITUDE_SPAN_M,
    MIN_R2,
    MIN_YAW_SPAN_RAD,
    MIXER_FIT_HZ,
    Identified,
    LoopResult,
    error_response,
    identify,
    windows,
)

__all__ = [
    "AIRBORNE_MIN_M",
    "ARDUPILOT_THROTTLE_CUTOFF_HZ",
    "MIN_ALTITUDE_SPAN_M",
    "MIN_R2",
    "MIN_YAW_SPAN_RAD",
    "MIXER_FIT_HZ",
    "RATE_HZ",
    "Flight",
    "Identified",
    "IdentifyError",
    "LoopResult",
    "PlantFit",
    "controller_from_params",
    "derivative",
    "error_response",
    "fit_plant",
    "hover_thrust",
    "identify",
    "lag",
    "load_flight",
    "r2",
    "windows",
]
