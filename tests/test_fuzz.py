"""A short run of bench/fuzz.py's fuzzers: the byte parser and the detection path take garbage
and corruption without an exception, and a hover with no person in it never gives a detection.

The long run is by hand: ``.venv/bin/python bench/fuzz.py --seconds 600`` (docs/reliability.md).
"""

from __future__ import annotations

import dataclasses
import importlib.util
import sys
from pathlib import Path
from types import ModuleType

from companion.messages import HighresImu, LocalPositionNed, Received

ROOT = Path(__file__).resolve().parent.parent
SEED = 20261214  # fixed: each iteration is then the same from run to run, only their number varies
# (at least the number each test asks for, however slow the machine: it then takes longer)


def _load() -> ModuleType:
    spec = importlib.util.spec_from_file_location("fuzz", ROOT / "bench" / "fuzz.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules["fuzz"] = module  # its dataclasses look their module up
    spec.loader.exec_module(module)
    return module


fuzz = _load()


def report(t: object) -> None:
    """The fuzzer's table (shown with ``pytest -s``, or when the test fails)."""
    print("\n" + fuzz.table([t]))


def test_parser_takes_any_bytes_and_keeps_its_counts() -> None:
    t = fuzz.fuzz_parser(3.0, SEED, at_least=50)
    report(t)
    assert t.exceptions == 0 and t.violations == 0, t.failures
    assert t.iterations >= 50 and t.notes["corrupt frames"] > 0 and t.notes["unknown ids"] > 0
    # untouched frames among the garbage are found again (all but a few: see docs/reliability.md)
    assert t.notes["intact frames lost"] <= 0.05 * t.notes["intact frames"]


def test_a_mutated_hover_never_gives_a_detection() -> None:
    t = fuzz.fuzz_path(5.0, SEED, at_least=3)
    report(t)
    assert t.exceptions == 0, t.failures
    assert t.detections == 0, t.failures
    assert t.iterations >= 3 and t.notes["hover declared"] >= 1  # the detector did run


def test_a_corrupted_link_never_gives_a_detection() -> None:
    t = fuzz.fuzz_bytes(4.0, SEED, at_least=2)
    report(t)
    assert t.exceptions == 0, t.failures
    assert t.detections == 0, t.failures
    assert t.iterations >= 2 and t.notes["corrupt frames"] >= 0 and t.bytes > 0


def test_the_path_fuzzer_would_see_a_detection() -> None:
    """The control: a clean pull through the same harness is detected, so zero above means none
    fired, not that none could be counted."""
    t = fuzz.fuzz_path(0.0, SEED, scenario="sdp")
    assert t.exceptions == 0 and t.detections >= 1


def test_values_no_sensor_gives_are_dropped_and_give_no_detection() -> None:
    """What the fuzzer found (docs/reliability.md): in a hover, one LOCAL_POSITION_NED with
    z = 10⁶ m and, 0.6 s later, one HIGHRES_IMU with xacc = −10³⁰⁰ m/s² (its ‖a‖ overflows and
    restarts the detector, which then saw the first one's TID e_z) made the SDP detector fire.
    The aligner now drops both as implausible."""
    msgs = list(fuzz._hover(2))
    t0 = msgs[0].time_boot_ms if hasattr(msgs[0], "time_boot_ms") else msgs[0].time_usec // 1000
    i = next(k for k, m in enumerate(msgs)
             if isinstance(m, LocalPositionNed) and m.time_boot_ms >= t0 + 10_069)
    j = next(k for k, m in enumerate(msgs)
             if isinstance(m, HighresImu) and m.time_usec >= (t0 + 10_658) * 1000)
    msgs[i] = dataclasses.replace(msgs[i], x=-1e300, z=1e6, vz=-3.4028234663852886e38)
    msgs[j] = dataclasses.replace(msgs[j], xacc=-1e300, yacc=0.0, zacc=0.0, zgyro=-1e30)
    path = fuzz.new_path()
    found = []
    for k, m in enumerate(msgs):
        path.push(Received(1, 1, m))
        if k % 16 == 15:
            found += path.pull()
    found += path.pull()
    assert found == []
    assert path.pipeline.aligner.stats.implausible == 2
    assert path.declared_at_us is not None and path.samples > 8000
