"""The SITL tier: tests against a real ArduCopter SITL (``pytest -m sitl``).

Every test in this folder carries the ``sitl`` marker. The launcher is ``$ARDUPILOT_SITL`` when
set, else ``<repo>/../shared/sitl/arducopter-sitl``; without one, every ``sitl`` test is
skipped with one line naming what is missing.

Fixture ``sitl_factory``: ``sitl_factory(frame="+", instance=None, speedup=1.0, defaults=())``
starts an :class:`ardupilot.ArduCopterSitl` (logs in the test's ``tmp_path``; ``instance=None``
takes the lowest instance whose ports are free) and stops every one it started when the test
ends, passed or failed.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Sequence
from pathlib import Path

import pytest

from companion.sim.ardupilot import ArduCopterSitl, find_launcher, free_instance

HERE = Path(__file__).resolve().parent
MAX_INSTANCES = 20


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Mark this folder's tests ``sitl``; skip every ``sitl`` test when there is no SITL."""
    launcher, reason = find_launcher()
    for item in items:
        if item.path.is_relative_to(HERE):
            item.add_marker(pytest.mark.sitl)
        if launcher is None and item.get_closest_marker("sitl") is not None:
            item.add_marker(pytest.mark.skip(reason=reason))


SitlFactory = Callable[..., ArduCopterSitl]


@pytest.fixture
def sitl_factory(tmp_path: Path) -> Iterator[SitlFactory]:
    """Start SITLs for a test; all of them are stopped when it ends."""
    launcher, reason = find_launcher()
    if launcher is None:
        pytest.skip(reason)
    started: list[ArduCopterSitl] = []

    def start(
        frame: str = "+",
        *,
        instance: int | None = None,
        speedup: float = 1.0,
        defaults: Sequence[str | Path] = (),
    ) -> ArduCopterSitl:
        if instance is None:
            taken = {s.instance for s in started}
            free = [n for n in range(MAX_INSTANCES) if n not in taken and ArduCopterSitl.ports_free(n)]
            if not free:
                raise RuntimeError(f"no free SITL instance among 0..{MAX_INSTANCES - 1}")
            instance = free[0]
        sitl = ArduCopterSitl(
            launcher,
            tmp_path / f"sitl{instance}",
            frame=frame,
            instance=instance,
            speedup=speedup,
            defaults=defaults,
        )
        started.append(sitl)
        sitl.start()
        return sitl

    try:
        yield start
    finally:
        for sitl in reversed(started):
            sitl.close()


def hovering_quad(tmp_path_factory: pytest.TempPathFactory, name: str,
                  height_m: float) -> Iterator[ArduCopterSitl]:
    """For a module fixture: the + quad on the lowest free instance, booted to a GUIDED hover at
    ``height_m``; skipped with one line where no SITL is found."""
    launcher, reason = find_launcher()
    if launcher is None:
        pytest.skip(reason)
    with ArduCopterSitl(launcher, tmp_path_factory.mktemp(name), frame="+",
                        instance=free_instance(MAX_INSTANCES)) as s:
        s.hover(height_m)
        yield s
