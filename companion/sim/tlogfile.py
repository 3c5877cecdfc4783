"""A simulated scenario as a telemetry log: ``<out>`` (.tlog) and its side file ``<out>.json``.

The log holds every message of the scenario (HEARTBEAT, ATTITUDE, LOCAL_POSITION_NED,
HIGHRES_IMU, SERVO_OUTPUT_RAW, POSITION_TARGET_LOCAL_NED) as sent by the autopilot, system 1
component 1, stamped with its arrival time in microseconds on the autopilot's boot clock (real
logs stamp UNIX time; readers only need the stamps to be monotonic). The side file is
:meth:`SimResult.describe`: airframe, scenario, seed, events and label intervals, all times in
the autopilot's ``time_boot_ms``, so they line up with the messages' own timestamps.
"""

from __future__ import annotations

import json
from pathlib import Path

from companion.errors import TlogError
from companion.sim.scenarios import SimResult
from companion.tlog import TlogWriter

__all__ = ["AUTOPILOT_COMPONENT_ID", "AUTOPILOT_SYSTEM_ID", "side_file", "write_tlog"]

AUTOPILOT_SYSTEM_ID = 1
AUTOPILOT_COMPONENT_ID = 1


def side_file(path: str | Path) -> Path:
    """The side file of the log at ``path``: the same name with ``.json`` appended."""
    p = Path(path)
    return p.with_name(p.name + ".json")


def write_tlog(result: SimResult, path: str | Path) -> Path:
    """Write ``result`` as the tlog ``path`` plus its side file; return the side file's path."""
    p = Path(path)
    with TlogWriter(p) as log:
        for t_us, message in result.messages:
            log.write(t_us, message, system_id=AUTOPILOT_SYSTEM_ID, component_id=AUTOPILOT_COMPONENT_ID)
    side = side_file(p)
    try:
        side.write_text(json.dumps(result.describe(), indent=1) + "\n", encoding="utf-8")
    except OSError as exc:
        raise TlogError(side, f"cannot write the side file: {exc.strerror or exc}") from exc
    return side
