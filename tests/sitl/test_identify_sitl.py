"""`companion identify` judged by real ArduCopter SITL: three airframes of different mass,
thrust and gains, each identified from the excitation the product flies over the companion port,
each then judged on SITL's own shoves and twists, which the fit never saw (identify_proof.py)."""

from __future__ import annotations

import json
import subprocess
import sys
import threading
from collections.abc import Callable
from pathlib import Path

import identify_proof as proof

from companion.profile import load_profile
from companion.sim.ardupilot import ArduCopterSitl

SitlFactory = Callable[..., ArduCopterSitl]

ROOT = Path(__file__).resolve().parents[2]
# one force per pair with the quad (3 kg): the lighter or heavier frame feels force / its mass
FORCES = {"quad": (4.8, 15.0), "freestyle": (4.8,), "callisto": (15.0,)}


def _fly_all(sitl_factory: SitlFactory, tmp_path: Path) -> dict[str, proof.FrameRun]:
    """The three frames side by side, one SITL instance and one thread each."""
    sitls = {k: sitl_factory(frame=proof.FRAMES[k].frame, defaults=proof.FRAMES[k].defaults)
             for k in FORCES}
    runs: dict[str, proof.FrameRun] = {}
    errors: dict[str, BaseException] = {}

    def fly(key: str) -> None:
        try:
            runs[key] = proof.fly_frame(sitls[key], proof.FRAMES[key], tmp_path / key, FORCES[key])
        except BaseException as exc:  # reported below, with the frame's name
            errors[key] = exc

    threads = [threading.Thread(target=fly, args=(k,), name=f"fly {k}") for k in FORCES]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=600)
    for key, exc in errors.items():
        raise AssertionError(f"{key}: {exc}\n{sitls[key].log_tail()}") from exc
    assert set(runs) == set(FORCES), f"flights that did not finish: {set(FORCES) - set(runs)}"
    return runs


def test_three_frames_are_identified_predicted_and_mapped_onto_each_other(
        sitl_factory: SitlFactory, tmp_path: Path) -> None:
    runs = _fly_all(sitl_factory, tmp_path)
    for key, run in runs.items():
        assert run.aborted is None, f"{key}: the excitation was aborted: {run.aborted}"
        profile = load_profile(run.profile_path)  # what `companion check` does
        assert profile.mass_kg == proof.FRAMES[key].mass_kg
        alt, yaw = profile.loops.altitude, profile.loops.yaw
        assert not alt.assumed and alt.controller is not None and yaw.controller is not None
        notes = " ".join(str(n) for n in proof.identified(run, "yaw")["notes"])  # type: ignore[attr-defined]
        assert "PID_TUNING" in notes, f"{key}: the yaw loop was not fitted on the controller's output"
        # the plant predicts the held-out repetition of the excitation
        for loop in ("altitude", "yaw"):
            holdout = float(str(proof.identified(run, loop)["holdout_r2"]))
            assert holdout >= 0.95, f"{key} {loop}: held-out R² {holdout}"
        # the loop model predicts what SITL's own physics did with a force it never saw
        for shove in run.shoves:
            r2, *_ = proof.shove_prediction(profile, shove)
            assert r2 >= 0.95, f"{key}: the {shove.force_n} N shove's e_z predicted with R² {r2:.3f}"
        if key == "quad":  # where the twist stays in the yaw angle P's linear region (see docs)
            for twist in run.twists:
                r2, *_ = proof.twist_prediction(profile, twist)
                assert r2 >= 0.95, f"{key}: the twist's yaw error predicted with R² {r2:.3f}"
    # the same force on two frames: the TID maps one's e_z onto the other's
    for key, force in (("freestyle", 4.8), ("callisto", 15.0)):
        table = proof.transfer(runs[key], runs["quad"], force, variants=("full",))
        raw, mapped = table["raw"]["e_z"], table["full"]["e_z"]
        assert mapped <= raw / 4 and mapped <= 0.10, f"{key} → quad e_z: raw {raw:.3f}, TID {mapped:.3f}"
        raw, mapped = table["raw"]["acc_norm"], table["full"]["acc_norm"]
        assert mapped <= raw / 4, f"{key} → quad ‖a‖: raw {raw:.3f}, TID {mapped:.3f}"
    # and the shipped SDP model, trained on the QDrone's simulator, finds every pull through the
    # identified profile's TID, within the pull or the second after it
    for key, run in runs.items():
        for shove in run.shoves:
            out = subprocess.run([sys.executable, "-m", "companion.cli", "replay", str(shove.tlog),
                                  "--airframe", str(run.profile_path),
                                  "--model", str(ROOT / "models" / "sdp")],
                                 capture_output=True, text=True, timeout=300, check=True)
            events = [json.loads(line) for line in out.stdout.splitlines() if line.startswith("{")]
            found = [e for e in events if e["event"] == "detection"]
            start_ms, end_ms = shove.truth[0][0], shove.truth[-1][0]
            assert found and all(start_ms <= e["time_boot_ms"] <= end_ms + 1000 for e in found), \
                (key, shove.force_n, events)

