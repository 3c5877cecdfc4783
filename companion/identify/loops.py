"""Each loop identified from a flight, and the error it predicts (see :mod:`companion.identify`)."""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, replace
from itertools import combinations

import numpy as np
from numpy.typing import NDArray
from scipy import signal

from companion.errors import IdentifyError
from companion.frames import GRAVITY
from companion.identify.controllers import ARDUPILOT_THROTTLE_CUTOFF_HZ, controller_from_params, hover_thrust
from companion.identify.fit import PlantFit, derivative, fit_plant, lag, r2
from companion.identify.flight import RATE_HZ, Flight
from companion.loopmodel import Cascade
from companion.profile import Loop
from companion.vehicle import Flavour

Array = NDArray[np.float64]


MIN_R2 = 0.9
"""The held-out R² below which a loop is refused (or, for tilt and yaw, left assumed)."""
MIN_ALTITUDE_SPAN_M = 0.03
"""The least altitude excursion (5th to 95th percentile) that counts as an excitation."""
MIN_YAW_SPAN_RAD = math.radians(3.0)
MIXER_FIT_HZ = 10.0
"""The low-pass on both sides of the motors-per-unit-of-output regression (PID_TUNING's jitter)."""


# ----------------------------------------------------------------------------------------------
# Windows


def windows(flight: Flight, axis: str) -> tuple[NDArray[np.bool_], NDArray[np.bool_], str]:
    """(fit, holdout, how they were chosen) for ``axis``: the excitation's first and second
    repetition where the log carries its segments, else the airborne time's two halves."""
    t_ms = flight.t * 1e3
    segs = [s for s in flight.segments if s.get("axis") == axis]
    air = flight.airborne & _steady(flight)
    if segs:
        reps = sorted({int(str(s.get("repetition", 1))) for s in segs})
        if len(reps) >= 2:
            def mask(rep: int) -> NDArray[np.bool_]:
                m = np.zeros(t_ms.shape, dtype=bool)
                for s in segs:
                    if int(str(s.get("repetition", 1))) == rep:
                        m |= (t_ms >= float(str(s["t_start_ms"]))) & (t_ms < float(str(s["t_end_ms"])))
                return m & air
            return mask(reps[0]), mask(reps[1]), f"excitation repetitions {reps[0]} and {reps[1]}"
    idx = np.flatnonzero(air)
    if idx.size < 2 * RATE_HZ * 5:
        raise IdentifyError(f"{flight.path}: {idx.size / RATE_HZ:.1f} s of steady airborne flight; "
                            f"expected at least 10 s with an excitation")
    mid = idx[idx.size // 2]
    fit = air & (np.arange(air.size) < mid)
    return fit, air & ~fit, "the steady airborne time, first and second half"


def _steady(flight: Flight) -> NDArray[np.bool_]:
    """Away from take-off and landing: 2 s either side of climbing or sinking faster than
    1 m/s (large-signal: the controllers saturate)."""
    fast = np.abs(flight.vz_up) > 1.0
    width = int(2.0 * RATE_HZ)
    near = np.convolve(fast.astype(np.float64), np.ones(2 * width + 1), mode="same") > 0.0
    return np.asarray(~near, dtype=bool)


# --------------------------------------------------------------------------------------------
# Identification


@dataclass(frozen=True)
class LoopResult:
    """One loop as identified: the loop, the fit (None where it stayed assumed), the notes."""

    loop: Loop
    fit: PlantFit | None
    params: dict[str, float]
    notes: tuple[str, ...]
    window: str = ""


@dataclass(frozen=True)
class Identified:
    flavour: Flavour
    mass_kg: float
    loops: dict[str, LoopResult]
    spin: tuple[int, ...] | None
    pwm_per_throttle: float
    flight: Flight


def identify(flight: Flight, *, mass_kg: float, axes: Iterable[str] = ("altitude", "yaw", "tilt"),
             inertia_yaw: float | None = None, inertia_tilt: float | None = None,
             fallback: Mapping[str, Loop] | None = None) -> Identified:
    """Identify the loops of ``axes`` from ``flight``. Altitude is required; a yaw or tilt
    loop that the flight cannot identify (no excitation, a poor fit) is taken from ``fallback``
    (with the autopilot's controller) and marked assumed, with the reason in its notes."""
    axes = tuple(axes)
    results: dict[str, LoopResult] = {}
    alt = _altitude(flight, mass_kg)
    results["altitude"] = alt
    assert alt.fit is not None
    k_pwm = sum(alt.fit.k)
    pwm_per_thr = alt.loop.K_eq / k_pwm
    spin: tuple[int, ...] | None = None
    for name, inertia in (("yaw", inertia_yaw), ("tilt", inertia_tilt)):
        if name in axes:
            try:
                res, s = _attitude_loop(flight, name, alt, pwm_per_thr, inertia)
                if not _stable(res.loop):
                    raise IdentifyError(
                        f"the fitted {name} plant with the autopilot's controller would be an "
                        f"unstable loop, which the vehicle is not: the model is wrong ({res.notes[0]})")
                results[name] = res
                if name == "yaw":
                    spin = s
                continue
            except IdentifyError as exc:
                reason = str(exc)
        else:
            reason = "not asked for (--axes)"
        results[name] = _assumed(flight, name, alt, inertia, fallback, reason)
    return Identified(flight.flavour, mass_kg, results, spin, pwm_per_thr, flight)


def _altitude(flight: Flight, mass_kg: float) -> LoopResult:
    controller, used = controller_from_params(flight.flavour, "altitude", flight.params)
    hover, hover_name, hover_notes = hover_thrust(flight)
    if hover_name in flight.params:
        used[hover_name] = hover
    fit_m, hold_m, how = windows(flight, "altitude")
    for m, part in ((fit_m, "fitting"), (hold_m, "held-out")):
        zs = flight.z_up[m]
        span = float(np.percentile(zs, 95) - np.percentile(zs, 5)) if zs.size else 0.0
        if span < MIN_ALTITUDE_SPAN_M:
            raise IdentifyError(
                f"{flight.path}: the altitude moved {span * 100:.1f} cm in the {part} part "
                f"({how}); expected an excitation of at least {MIN_ALTITUDE_SPAN_M * 100:.0f} cm "
                f"(altitude doublets or steps of ±10 cm)")
    u = np.mean(flight.pwm, axis=1)
    fit = fit_plant(u, flight.a_up, flight.vz_up, fit_m, hold_m)
    if not (fit.k[0] > 0.0 and fit.r2_holdout >= MIN_R2):
        raise IdentifyError(
            f"{flight.path}: the altitude plant fits poorly (held-out R² {fit.r2_holdout:.3f}, "
            f"gain {fit.k[0]:.3g} m/s² per µs); expected R² ≥ {MIN_R2} and a positive gain: "
            f"is the excitation long enough, and are SERVO_OUTPUT_RAW's first {flight.motors} "
            f"outputs the motors?")
    loop = Loop(K_c=math.nan, K_d=math.nan, K_eq=GRAVITY / hover, T_p=fit.T_p,
                T_1=min(max(fit.T_1, 1e-3), 100.0), tau=min(fit.tau, 1.0), inertia=mass_kg,
                assumed=False, controller=controller)
    notes = (f"K_eq = g / hover throttle {hover:.4g} ({hover_name})", *hover_notes,
             "T_p, tau, T_1 fitted from the motors' mean PWM to the "
             "vertical acceleration", f"controller read from {len(used) - 1} parameters",
             f"output filter {ARDUPILOT_THROTTLE_CUTOFF_HZ:g} Hz from ArduCopter's code"
             if flight.flavour == "ardupilot" else "no output filter")
    fit = replace(fit, k=(fit.k[0] / flight.motors,) * flight.motors)  # per motor, for the sum
    return LoopResult(loop, fit, used, notes, how)


def _attitude_loop(flight: Flight, name: str, alt: LoopResult, pwm_per_thr: float,
                   inertia: float | None) -> tuple[LoopResult, tuple[int, ...] | None]:
    if flight.flavour != "ardupilot":
        raise IdentifyError(f"the {name} mixer's scale is modelled for ArduPilot only")
    controller, used = controller_from_params(flight.flavour, name, flight.params)
    assert alt.fit is not None
    angle = flight.yaw if name == "yaw" else flight.roll
    rate = flight.yawspeed if name == "yaw" else flight.rollspeed
    fit_m, hold_m, how = windows(flight, name)
    if name == "yaw":
        for m, part in ((fit_m, "fitting"), (hold_m, "held-out")):
            a = angle[m]
            span = float(np.percentile(a, 95) - np.percentile(a, 5)) if a.size else 0.0
            if span < MIN_YAW_SPAN_RAD:
                raise IdentifyError(f"the yaw moved {math.degrees(span):.1f}° in the {part} part "
                                    f"({how}); expected yaw steps of ±10°")
    dev = flight.pwm - np.mean(flight.pwm, axis=1, keepdims=True)
    accel = derivative(rate)
    spin: tuple[int, ...] | None = None
    gains = _mixer_gains(flight, name, dev)
    if gains is not None:
        # the controller's output, reconstructed from the motors through the gains PID_TUNING
        # measured: the plant is then fitted in the controller's own units, no mixer assumed
        fit = fit_plant(dev @ gains / float(gains @ gains), accel, rate, fit_m, hold_m)
        k_eq = fit.k[0]
        if name == "yaw":
            # the balanced sign pattern nearest the measured gains (half the motors each way):
            # their own signs where they balance, else the larger half +1 (a motor whose gain
            # is near zero in a noisy PID_TUNING must not leave the spin unmeasured)
            order = np.argsort(-gains)
            balanced = np.full(len(gains), -1)
            balanced[order[: len(gains) // 2]] = 1
            spin = tuple(int(v) for v in (np.sign(gains) if int(np.sign(gains).sum()) == 0 else balanced))
        how_k = (f"K_eq fitted on the {name} controller's output (ArduPilot's PID_TUNING: each "
                 f"motor moves {np.mean(np.abs(gains)):.1f} µs per unit of it)")
    elif name == "yaw":
        # the motors' deviations from their mean span roll, pitch and yaw (and sum to zero):
        # the yaw output moves them by ± the same amount, so find the balanced sign pattern
        # that explains the yaw acceleration best, then fit the plant on Σ s_i pwm_i
        pattern = _spin_pattern(dev, accel, rate, fit_m, alt.fit.T_p, alt.fit.tau)
        fit = fit_plant(dev @ pattern, accel, rate, fit_m, hold_m)
        if fit.k[0] < 0.0:
            pattern, fit = -pattern, replace(fit, k=(-fit.k[0],))
        spin = tuple(int(v) for v in pattern)
        # ArduPilot's mixer: each motor's output moves by ±0.5 × the yaw output, so Σ s_i pwm_i
        # moves by 0.5 N (PWM per throttle) per unit of it
        k_eq = 0.5 * pwm_per_thr * flight.motors * fit.k[0]
        how_k = f"K_eq = 0.5 × {flight.motors} motors × PWM per throttle ({pwm_per_thr:.1f}) × the fit's gain"
    else:
        fit = fit_plant(dev, accel, rate, fit_m, hold_m)
        k = np.array(fit.k)
        # ArduPilot's mixer: each motor gets factor_i × output, factors normalised to ±0.5
        k_eq = 0.5 * pwm_per_thr * float(np.sum(k**2) / np.max(np.abs(k)))
        how_k = f"K_eq = 0.5 × PWM per throttle ({pwm_per_thr:.1f}) × Σk²/max|k| (ArduPilot's mixer)"
    if fit.r2_holdout < MIN_R2:
        raise IdentifyError(f"the {name} plant fits poorly (held-out R² {fit.r2_holdout:.3f}, "
                            f"{how}); expected ≥ {MIN_R2}")
    guess = inertia if inertia is not None else _inertia_guess(name, alt.loop.inertia)
    loop = Loop(K_c=math.nan, K_d=math.nan, K_eq=k_eq, T_p=fit.T_p,
                T_1=min(max(fit.T_1, 1e-3), 100.0), tau=min(fit.tau, 1.0), inertia=guess,
                assumed=inertia is None, controller=controller)
    notes = (how_k,
             "T_p, tau, T_1 fitted from the motors' PWM deviations to the "
             f"{'yaw' if name == 'yaw' else 'roll'} acceleration"
             + (f", spin {''.join('+' if v > 0 else '-' for v in spin)} measured" if spin else ""),
             "inertia given" if inertia is not None else
             "inertia assumed: scaled from the base QDrone's by mass^(5/3); give --inertia-"
             f"{name} to replace it")
    return LoopResult(loop, fit, used, notes, how), spin


def _mixer_gains(flight: Flight, name: str, dev: Array) -> Array | None:
    """Each motor's PWM (about the motors' mean) per unit of the controller's output, from
    ArduPilot's PID_TUNING where the log has it for this axis (yaw 3, roll 1), by least squares
    over the airborne time with no motor at its limit; None without it, or where it does not
    explain the motors (R² < 0.9)."""
    raw = flight.pid_out.get(3 if name == "yaw" else 1)
    if raw is None or not flight.airborne.any():
        return None
    # a motor at its limit cannot follow the mixer (a light, powerful airframe hovering at 12 %
    # throttle runs out of yaw at its minimum): only the samples where none is clipped
    pwm = flight.pwm[flight.airborne]
    unclipped = np.all((flight.pwm > pwm.min(axis=0) + 2.0) & (flight.pwm < pwm.max(axis=0) - 2.0), axis=1)
    # both sides low-passed (zero phase): PID_TUNING is sampled at 100 Hz and placed by its arrival,
    # whose jitter is tens of ms, noise in the regressor that would bias the gains low
    sos = signal.butter(2, MIXER_FIT_HZ, fs=RATE_HZ, output="sos")
    dev = np.asarray(signal.sosfiltfilt(sos, dev, axis=0), dtype=np.float64)
    best: tuple[float, Array] | None = None
    # PID_TUNING has no timestamp and its arrival lags by tens of ms: the motors' PWM comes
    # from the same loop iteration, so the shift that explains them best is the alignment
    for shift in range(-int(0.1 * RATE_HZ), int(0.1 * RATE_HZ) + 1, 2):
        shifted = np.roll(raw, shift)
        ok = np.isfinite(shifted) & flight.airborne & unclipped
        u = np.asarray(signal.sosfiltfilt(sos, np.where(np.isfinite(shifted), shifted, 0.0)),
                       dtype=np.float64)
        if shift > 0:
            ok[:shift] = False
        elif shift < 0:
            ok[shift:] = False
        if ok.sum() < RATE_HZ * 10 or float(np.std(u[ok])) == 0.0:
            continue
        x = np.column_stack([u[ok], np.ones(int(ok.sum()))])
        gains = np.asarray(np.linalg.lstsq(x, dev[ok], rcond=None)[0][0], dtype=np.float64)
        fit = r2(u[ok], dev[ok] @ gains / float(gains @ gains))
        if best is None or fit > best[0]:
            best = (fit, gains)
    return best[1] if best is not None and best[0] >= MIN_R2 else None


def _spin_pattern(dev: Array, accel: Array, rate: Array, fit: NDArray[np.bool_], T_p: float,
                  tau: float) -> Array:
    """The balanced ±1 pattern s (as many + as −, s_0 = +1) whose Σ s_i L(pwm_i) explains the
    yaw acceleration best in least squares (with −rate/T_1 and a constant)."""
    n = dev.shape[1]
    if n % 2:
        raise IdentifyError(f"{n} motors: the yaw mixer of an odd motor count (a tricopter's "
                            f"tilting servo) is not modelled")
    lagged = lag(dev, T_p, tau)[fit]
    best: tuple[float, Array] | None = None
    for rest in combinations(range(1, n), n // 2 - 1):
        s = -np.ones(n)
        s[[0, *rest]] = 1.0
        x = np.column_stack([lagged @ s, -rate[fit], np.ones(int(fit.sum()))])
        theta = np.linalg.lstsq(x, accel[fit], rcond=None)[0]
        cost = float(np.sum((accel[fit] - x @ theta) ** 2))
        if best is None or cost < best[0]:
            best = (cost, s)
    assert best is not None
    return best[1]


_BASE_INERTIA = {"yaw": 0.0148, "tilt": 0.0100}  # the QDrone's (airframes/qdrone-base.yaml), 1 kg


def _inertia_guess(name: str, mass_kg: float) -> float:
    """I ∝ m r² with r ∝ m^(1/3): the base's inertia scaled by mass^(5/3)."""
    return float(_BASE_INERTIA[name] * mass_kg ** (5.0 / 3.0))


def _assumed(flight: Flight, name: str, alt: LoopResult, inertia: float | None,
             fallback: Mapping[str, Loop] | None, reason: str) -> LoopResult:
    """A loop the flight did not identify, marked assumed: the autopilot's controller (where its
    parameters are in the log) on an attitude plant with the altitude's propulsion and a typical
    multirotor's K_eq (40 rad/s² per unit), else ``fallback``'s loop (the base's), whichever
    first makes a stable closed loop."""
    try:
        controller: Cascade | None
        controller, used = controller_from_params(flight.flavour, name, flight.params)
    except IdentifyError:
        controller, used = None, {}
    fb = fallback.get(name) if fallback else None
    guess = inertia if inertia is not None else _inertia_guess(name, alt.loop.inertia)
    candidates: list[tuple[Loop, str]] = []
    if controller is not None:
        candidates.append((Loop(K_c=math.nan, K_d=math.nan, K_eq=40.0, T_p=alt.loop.T_p, T_1=0.25,
                                tau=alt.loop.tau, inertia=guess, assumed=True, controller=controller),
                           "the autopilot's controller on an assumed plant"))
    if fb is not None:
        candidates.append((replace(fb, inertia=guess, assumed=True), "the base's loop"))
    for loop, what in candidates:
        if _stable(loop):
            return LoopResult(loop, None, used if loop.controller else {},
                              (f"assumed: {reason}", f"{what}, inertia scaled by mass^(5/3)"))
    raise IdentifyError(f"the {name} loop was not identified ({reason}) and no assumed loop is "
                        f"stable with this autopilot's controller; expected a fallback loop")


def _stable(loop: Loop) -> bool:
    from companion.loopmodel import closed_loop_poles

    with np.errstate(all="ignore"):
        poles = closed_loop_poles(loop.K_c, loop.K_d, loop.K_eq, loop.T_p, T_1=loop.T_1,
                                  tau=loop.tau, controller=loop.controller_tf())
    return bool(poles.size and np.all(np.isfinite(poles)) and np.max(poles.real) < 0.0)


# --------------------------------------------------------------------------------------------
# Prediction (the proof: a shove the fit never saw)


def error_response(loop: Loop, t: Array, accel: Array, *, pade_order: int = 2) -> Array:
    """The error e = x_ref − x the loop model predicts for an external acceleration ``accel``
    (force / mass, or torque / inertia; positive along x) over the uniform times ``t``, from rest:

        E(s) = −A(s) (T_p s + 1) M / Z(s)

    (:func:`companion.loopmodel.impedance`, with drag and the delay as a Padé approximant)."""
    from companion.loopmodel import impedance

    z, d = impedance(loop.K_c, loop.K_d, loop.K_eq, loop.T_p, loop.inertia, T_1=loop.T_1,
                     tau=loop.tau, pade_order=pade_order, controller=loop.controller_tf())
    # E/A = −M d / z, with d = (T_p s + 1)·(Padé, controller denominators)
    num = -loop.inertia * d
    _, e, _ = signal.lsim((num, z), accel, t - t[0])
    return np.asarray(e, dtype=np.float64)

