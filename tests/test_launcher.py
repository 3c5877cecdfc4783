"""Finding a SITL launcher: the user's environment variable, else the build beside the checkout."""

from __future__ import annotations

from pathlib import Path

import pytest

from companion.sim.launcher import locate


def test_the_variable_wins_and_what_is_missing_is_named(tmp_path: Path,
                                                         monkeypatch: pytest.MonkeyPatch) -> None:
    default = tmp_path / "shared" / "sitl" / "arducopter-sitl"
    monkeypatch.delenv("X_SITL", raising=False)
    assert locate("X_SITL", default, "ArduCopter SITL") == (
        None, f"ArduCopter SITL not found: set X_SITL or provide ../shared/sitl/arducopter-sitl ({default})")
    default.parent.mkdir(parents=True)
    default.write_text("#!/bin/sh\n")
    assert locate("X_SITL", default, "ArduCopter SITL")[0] is None  # not executable
    default.chmod(0o755)
    assert locate("X_SITL", default, "ArduCopter SITL") == (default, "")
    mine = tmp_path / "my-sitl"
    monkeypatch.setenv("X_SITL", str(mine))
    assert locate("X_SITL", default, "PX4 SITL") == (
        None, f"PX4 SITL not found: X_SITL={mine} is not an executable file")
    mine.write_text("#!/bin/sh\n")
    mine.chmod(0o755)
    assert locate("X_SITL", default, "PX4 SITL") == (mine, "")
