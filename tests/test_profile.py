from __future__ import annotations

from pathlib import Path

import pytest

from companion.cli import main
from companion.errors import ProfileError
from companion.profile import load_profile, parse_profile

AIRFRAMES = Path(__file__).resolve().parent.parent / "airframes"
BASE_TEXT = (AIRFRAMES / "qdrone-base.yaml").read_text()


def test_shipped_profiles_load() -> None:
    base = load_profile(AIRFRAMES / "qdrone-base.yaml")
    hexa = load_profile(AIRFRAMES / "f550-hexa.yaml")
    load_profile(AIRFRAMES / "TEMPLATE.yaml")
    # paper Table 4
    assert base.loops.altitude.K_c == 75.0 and base.loops.altitude.tau == 0.0656
    assert hexa.mass_kg == 2.26 and hexa.loops.altitude.K_eq == 0.5090
    assert base.loops.altitude.K_p == pytest.approx(0.1415 * 1.0)
    assert hexa.loops.altitude.K_p == pytest.approx(0.5090 * 2.26)
    assert base.loops.tilt.assumed and not base.loops.altitude.assumed
    assert base.motors.spin == (1, -1, -1, 1)


@pytest.mark.parametrize(
    ("old", "new", "key", "reason"),
    [
        ("mass_kg: 1.0", "mass_kg: -1.0", "mass_kg", "> 0"),
        ("mass_kg: 1.0", "mass_kg: heavy", "mass_kg", "number"),
        ("mass_kg: 1.0", "mass_kg: 1.0\ncolour: red", "colour", "unknown key"),
        ("T_p: 0.0224, T_1: 0.2776", "T_p: 0.0, T_1: 0.2776", "loops.altitude.T_p", "> 0"),
        ("K_c: 75.0, K_d: 13.0", "K_c: 75.0, K_d: 13.0, K_i: 1.0", "loops.altitude.K_i", "unknown"),
        ("K_c: 75.0, K_d: 13.0", "K_c: 75.0", "loops.altitude.K_d", "missing"),
        # a PD that cannot fly this loop: derivative far too small for 65 ms of delay
        ("K_c: 75.0, K_d: 13.0", "K_c: 750.0, K_d: 0.1", "loops.altitude", "unstable"),
        ("autopilot: px4", "autopilot: betaflight", "autopilot", "px4"),
        ("hold: {method: loiter", "hold: {method: brake", "hold.method", "not a hold method"),
        ("spin: [ccw, cw, cw, ccw]", "spin: [ccw, ccw, cw, ccw]", "motors.spin", "as many"),
        ("method: gripper, gripper_instance: 1", "method: gripper", "release.gripper_instance",
         "missing"),
        ("assumed: false}", "assumed: no_idea}", "loops.altitude.assumed", "true or false"),
    ],
)
def test_bad_profiles_name_the_key(old: str, new: str, key: str, reason: str) -> None:
    assert old in BASE_TEXT
    with pytest.raises(ProfileError) as err:
        parse_profile(BASE_TEXT.replace(old, new, 1), "bad.yaml")
    assert err.value.key == key
    assert reason in err.value.reason
    assert str(err.value).startswith("bad.yaml: ")


def test_malformed_yaml_and_wrong_top_level() -> None:
    with pytest.raises(ProfileError, match="not valid YAML"):
        parse_profile("name: [unclosed", "x.yaml")
    with pytest.raises(ProfileError, match="expected a mapping"):
        parse_profile("- just\n- a list\n", "x.yaml")
    with pytest.raises(ProfileError, match="cannot read"):
        load_profile("/nonexistent/profile.yaml")


def test_check_command_prints_verdict(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "bad.yaml"
    bad.write_text(BASE_TEXT.replace("mass_kg: 1.0", "mass_kg: 0"))
    assert main(["check", str(AIRFRAMES / "f550-hexa.yaml")]) == 0
    assert "OK" in capsys.readouterr().out
    assert main(["check", str(bad)]) == 1
    out = capsys.readouterr().out
    assert "FAIL" in out and "mass_kg" in out
