"""The simulator: the test harness and the source of training data (DESIGN.md, "The simulator").

The paper's loop model flown by a PD autopilot (:mod:`~companion.sim.dynamics`), people who
pull and twist through a spring–damper arm (:mod:`~companion.sim.people`), wind, pushes,
collisions, knocks, brushing and slow motion (:mod:`~companion.sim.disturbances`), sensors and
message streams (:mod:`~companion.sim.sensors`), named scenarios (:mod:`~companion.sim.scenarios`),
telemetry logs (:mod:`~companion.sim.tlogfile`), training datasets
(:mod:`~companion.sim.dataset`), the comparison with real flights
(:mod:`~companion.sim.calibration`) and the ``companion sim`` command
(:mod:`~companion.sim.cli`). Start with :func:`simulate`; docs/simulator.md explains it all.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from companion.sim.scenarios import (
        INTERACTIONS,
        SCENARIOS,
        Interaction,
        SimResult,
        parse_scenario,
        simulate,
    )

__all__ = ["INTERACTIONS", "SCENARIOS", "Interaction", "SimResult", "parse_scenario", "simulate"]


def __getattr__(name: str) -> Any:
    # Lazy: `companion <anything>` registers the sim command without importing scipy.signal.
    if name in __all__:
        from companion.sim import scenarios

        return getattr(scenarios, name)
    raise AttributeError(f"module 'companion.sim' has no attribute {name!r}")
