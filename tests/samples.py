"""One message of each type the product models, and float32-aware equality, for the codec tests."""

from __future__ import annotations

from dataclasses import fields

import pytest

from companion.messages import (
    Attitude,
    Heartbeat,
    HighresImu,
    LocalPositionNed,
    Message,
    PositionTargetLocalNed,
    ServoOutputRaw,
)

SAMPLES: list[Message] = [
    Heartbeat(type=2, autopilot=3, base_mode=217, custom_mode=5, system_status=4),
    Attitude(123_456, 0.0123, -0.0456, 3.1, 0.1, -0.2, 0.3),
    LocalPositionNed(123_460, 1.25, -2.5, -10.1, 0.01, -0.02, 0.5),
    ServoOutputRaw(4_000_000_000, 0, (1100, 1200, 1300, 1400, 1500, 1600, 1700, 1800) + (1900,) * 8),
    PositionTargetLocalNed(123_470, 1, 0b0000_1111_1100_0000, 1.0, -2.0, -10.0, 0.1, 0.2, -0.3),
    HighresImu(1_700_000_000_123_456, 0.12, -0.05, -9.79, 0.001, -0.002, 0.0031),
]


def assert_same(expected: Message, got: Message) -> None:
    """Field-by-field equality; floats travel as float32 (relative error <= 2**-24)."""
    assert type(got) is type(expected)
    for f in fields(expected):
        want, have = getattr(expected, f.name), getattr(got, f.name)
        if isinstance(want, float):
            assert have == pytest.approx(want, rel=1e-7, abs=1e-38), f.name
        else:
            assert have == want, f.name
