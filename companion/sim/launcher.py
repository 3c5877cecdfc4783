"""Where a SITL launcher is: the one environment variable a user sets, else the build beside
this checkout (``../shared``: what the project is developed and tested against)."""

from __future__ import annotations

import os
from pathlib import Path

__all__ = ["locate"]


def locate(variable: str, default: Path, what: str) -> tuple[Path | None, str]:
    """``$variable`` when set, else ``default``, if it is an executable file; else None and one
    line saying what is missing (``what``: "ArduCopter SITL", "PX4 SITL")."""
    configured = os.environ.get(variable)
    if configured:
        path = Path(configured)
        if path.is_file() and os.access(path, os.X_OK):
            return path, ""
        return None, f"{what} not found: {variable}={configured} is not an executable file"
    if default.is_file() and os.access(default, os.X_OK):
        return default, ""
    shared = Path("..", *default.parts[-3:])
    return None, f"{what} not found: set {variable} or provide {shared} ({default})"
