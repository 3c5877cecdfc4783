"""PX4 and ArduPilot: their flight modes, and the commands that hold and release.

Both autopilots put the flight mode in HEARTBEAT.custom_mode, and both change it on
``MAV_CMD_DO_SET_MODE`` (176) with ``param1 = MAV_MODE_FLAG_CUSTOM_MODE_ENABLED``, but they
number their modes differently:

- **PX4**: ``custom_mode = main_mode << 16 | sub_mode << 24`` (``px4_custom_mode.h``);
  DO_SET_MODE takes the main mode in ``param2`` and the sub mode in ``param3``. Names here are
  PX4's own (``POSCTL``, ``OFFBOARD``, ``AUTO.LOITER``, ``AUTO.MISSION``...).
- **ArduPilot** (Copter): ``custom_mode`` is the mode number (``GUIDED`` = 4, ``LOITER`` = 5,
  ``BRAKE`` = 17...); DO_SET_MODE takes it in ``param2``.

Pure tables and functions; the service (:mod:`companion.service`) and the fake autopilot
(:mod:`companion.sim.serve`) both use them, so they cannot disagree on a number.
"""

from __future__ import annotations

from typing import Literal

from companion.messages import (
    MAV_AUTOPILOT_ARDUPILOTMEGA,
    MAV_AUTOPILOT_PX4,
    MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
    MAV_MODE_FLAG_SAFETY_ARMED,
    Heartbeat,
)

__all__ = [
    "ARDUPILOT_MODES",
    "PX4_MODES",
    "Flavour",
    "custom_mode",
    "flavour_of",
    "is_armed",
    "mav_type_for_motors",
    "mode_name",
    "set_mode_params",
]

Flavour = Literal["px4", "ardupilot"]

_PX4_MAIN = {"MANUAL": 1, "ALTCTL": 2, "POSCTL": 3, "AUTO": 4, "ACRO": 5, "OFFBOARD": 6,
             "STABILIZED": 7, "RATTITUDE": 8}
_PX4_AUTO_SUB = {"READY": 1, "TAKEOFF": 2, "LOITER": 3, "MISSION": 4, "RTL": 5, "LAND": 6,
                 "FOLLOW_TARGET": 8, "PRECLAND": 9}


def _px4_modes() -> dict[str, tuple[int, int]]:
    modes = {name: (main, 0) for name, main in _PX4_MAIN.items() if name != "AUTO"}
    modes.update({f"AUTO.{name}": (_PX4_MAIN["AUTO"], sub) for name, sub in _PX4_AUTO_SUB.items()})
    return modes


PX4_MODES: dict[str, tuple[int, int]] = _px4_modes()
"""PX4 mode name → (main mode, sub mode)."""

ARDUPILOT_MODES: dict[str, int] = {
    "STABILIZE": 0, "ACRO": 1, "ALT_HOLD": 2, "AUTO": 3, "GUIDED": 4, "LOITER": 5, "RTL": 6,
    "CIRCLE": 7, "LAND": 9, "DRIFT": 11, "SPORT": 13, "FLIP": 14, "AUTOTUNE": 15, "POSHOLD": 16,
    "BRAKE": 17, "THROW": 18, "AVOID_ADSB": 19, "GUIDED_NOGPS": 20, "SMART_RTL": 21,
    "FLOWHOLD": 22, "FOLLOW": 23, "ZIGZAG": 24, "SYSTEMID": 25, "AUTOROTATE": 26, "AUTO_RTL": 27,
}
"""ArduCopter mode name → custom_mode number."""


def flavour_of(autopilot: int) -> Flavour | None:
    """The flavour for HEARTBEAT.autopilot (MAV_AUTOPILOT), or None for anything else."""
    if autopilot == MAV_AUTOPILOT_PX4:
        return "px4"
    if autopilot == MAV_AUTOPILOT_ARDUPILOTMEGA:
        return "ardupilot"
    return None


def modes(flavour: Flavour) -> tuple[str, ...]:
    """Every mode name the flavour knows."""
    return tuple(PX4_MODES) if flavour == "px4" else tuple(ARDUPILOT_MODES)


def custom_mode(flavour: Flavour, name: str) -> int:
    """HEARTBEAT.custom_mode for a mode name; ValueError naming the valid ones."""
    if flavour == "px4":
        if name not in PX4_MODES:
            raise ValueError(f"{name!r} is not a PX4 mode; expected one of {', '.join(PX4_MODES)}")
        main, sub = PX4_MODES[name]
        return main << 16 | sub << 24
    if name not in ARDUPILOT_MODES:
        raise ValueError(f"{name!r} is not an ArduCopter mode; expected one of {', '.join(ARDUPILOT_MODES)}")
    return ARDUPILOT_MODES[name]


def mode_name(flavour: Flavour, custom: int) -> str:
    """The mode name for HEARTBEAT.custom_mode (``UNKNOWN(n)`` when the number is not known)."""
    if flavour == "px4":
        main, sub = (custom >> 16) & 0xFF, (custom >> 24) & 0xFF
        for name, (m, s) in PX4_MODES.items():
            if m == main and (s == sub or (s == 0 and main != _PX4_MAIN["AUTO"])):
                return name
        return f"UNKNOWN({custom})"
    for name, n in ARDUPILOT_MODES.items():
        if n == custom:
            return name
    return f"UNKNOWN({custom})"


def set_mode_params(flavour: Flavour, name: str) -> tuple[float, float, float]:
    """(param1, param2, param3) of MAV_CMD_DO_SET_MODE for a mode name."""
    custom_mode(flavour, name)  # validates the name
    if flavour == "px4":
        main, sub = PX4_MODES[name]
        return float(MAV_MODE_FLAG_CUSTOM_MODE_ENABLED), float(main), float(sub)
    return float(MAV_MODE_FLAG_CUSTOM_MODE_ENABLED), float(ARDUPILOT_MODES[name]), 0.0


def mode_from_params(flavour: Flavour, param2: float, param3: float) -> str | None:
    """The mode a DO_SET_MODE asks for (the autopilot's side), or None when it names none."""
    if flavour == "px4":
        for name, (m, s) in PX4_MODES.items():
            if m == int(param2) and s == int(param3):
                return name
        return None
    for name, n in ARDUPILOT_MODES.items():
        if n == int(param2):
            return name
    return None


def is_armed(hb: Heartbeat) -> bool:
    """Whether HEARTBEAT.base_mode says the motors are armed."""
    return bool(hb.base_mode & MAV_MODE_FLAG_SAFETY_ARMED)


def mav_type_for_motors(motors: int) -> int:
    """MAV_TYPE for a multirotor with this many motors (quad 2, hexa 13, octo 14, tri 15)."""
    return {3: 15, 4: 2, 6: 13, 8: 14}.get(motors, 2)
