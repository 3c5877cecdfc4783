"""Pull start → detection, → hold ACK, → release ACK: the service against the fake autopilot over
UDP (tests/test_service.py's harness), 6 pulls per flavour, 3 flights at a time.

    .venv/bin/python bench/handover.py
"""
import asyncio
import statistics
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))
from test_service import BASE, HEXA, fly

from companion.messages import (
    MAV_CMD_DO_GRIPPER,
    MAV_CMD_DO_SET_MODE,
    MAV_CMD_DO_SET_SERVO,
)


async def one(prof, seed):
    def stop(fake, s):
        return fake.gripper == "open" if prof is BASE else fake.servo_pwm.get(9) == 1900

    f = await fly(Path(tempfile.mkdtemp()), prof, "sdp", seed, duration_s=14.0, stop_when=stop)
    pull = f.pull_start_monotonic()
    rel = MAV_CMD_DO_GRIPPER if prof is BASE else MAV_CMD_DO_SET_SERVO
    det = f.kinds("detection")
    ack = f.final_acks(rel)
    hold = f.final_acks(MAV_CMD_DO_SET_MODE)
    if not ack:
        return None
    return (det[0]["mono_s"] - pull, hold[0][0] - pull, ack[0][0] - pull)

async def main():
    for prof in (BASE, HEXA):
        res = []
        for batch in ([0, 1, 2], [6, 7, 8]):
            res += await asyncio.gather(*(one(prof, s) for s in batch))
        ok = [r for r in res if r]
        print(prof.name, "released", len(ok), "of", len(res))
        for i, what in enumerate(("detection logged", "hold ACK", "release ACK")):
            xs = [r[i] for r in ok]
            print(f"  pull start → {what}: median {statistics.median(xs):.2f} s, max {max(xs):.2f} s")
asyncio.run(main())
