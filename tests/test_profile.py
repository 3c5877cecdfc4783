from __future__ import annotations

from pathlib import Path

import numpy as np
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
        ("mass_kg: 1.0", "mass_kg: -1.0", "mass_kg", "[0.01, 1000] kg"),
        ("mass_kg: 1.0", "mass_kg: heavy", "mass_kg", "number"),
        ("mass_kg: 1.0", "mass_kg: 1.0\ncolour: red", "colour", "unknown key"),
        ("T_p: 0.0224, T_1: 0.2776", "T_p: 0.0, T_1: 0.2776", "loops.altitude.T_p", "[0.001, 100] s"),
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
        # an integer too large for a float
        ("mass_kg: 1.0", "mass_kg: " + "9" * 400, "mass_kg", "expected a finite number"),
        # physical ranges
        ("mass_kg: 1.0", "mass_kg: 1.0e+300", "mass_kg", "[0.01, 1000] kg"),
        ("mass_kg: 1.0", "mass_kg: 0.001", "mass_kg", "[0.01, 1000] kg"),
        ("T_p: 0.0224, T_1: 0.2776", "T_p: 0.0224, T_1: 1.0e-320", "loops.altitude.T_1",
         "[0.001, 100] s"),
        ("T_p: 0.0224, T_1: 0.2776", "T_p: 0.0224, T_1: 150.0", "loops.altitude.T_1",
         "[0.001, 100] s"),
        ("T_p: 0.0224, T_1: 0.2776", "T_p: 1.0e+3, T_1: 0.2776", "loops.altitude.T_p",
         "[0.001, 100] s"),
        ("tau: 0.0656", "tau: 1.0e+300", "loops.altitude.tau", "[0, 1] s"),
        ("tau: 0.0656", "tau: -0.01", "loops.altitude.tau", "[0, 1] s"),
        ("K_c: 75.0, K_d: 13.0", "K_c: 75.0, K_d: 0.0", "loops.altitude.K_d", "PD loop"),
        ("K_c: 75.0, K_d: 13.0", "K_c: 75.0, K_d: 0.0", "loops.altitude.K_d", "(0, 1e+06]"),
        ("K_c: 75.0, K_d: 13.0", "K_c: 2.0e+6, K_d: 13.0", "loops.altitude.K_c", "(0, 1e+06]"),
        ("K_eq: 0.1415", "K_eq: 0.0", "loops.altitude.K_eq", "(0, 1e+06]"),
        ("inertia_kg_m2: 0.0100", "inertia_kg_m2: 1.0e+3", "loops.tilt.inertia_kg_m2",
         "[1e-06, 100] kg·m²"),
        ("inertia_kg_m2: 0.0100", "inertia_kg_m2: 1.0e-9", "loops.tilt.inertia_kg_m2",
         "[1e-06, 100] kg·m²"),
        # duplicate keys, nested and top level (YAML would keep the last one)
        ("tau: 0.0656", "tau: 0.0656, tau: 3.0", "loops.altitude.tau", "duplicate key"),
        ("mass_kg: 1.0", "mass_kg: 1.0\nmass_kg: 2.0", "mass_kg", "duplicate key"),
        ("attitude_hz: 250", "attitude_hz: 250\n  attitude_hz: 50", "streams.attitude_hz",
         "duplicate key"),
        # YAML 1.1 reads 5e-1 (no dot) as a string
        ("K_eq: 0.1415", "K_eq: 5e-1", "loops.altitude.K_eq",
         "expected a number, got the string '5e-1' (YAML reads 5e-1 as text: write 5.0e-1)"),
        ("K_eq: 0.1415", "K_eq: 1.5e3", "loops.altitude.K_eq", "write 1.5e+3"),
        ("K_eq: 0.1415", 'K_eq: "0.5"', "loops.altitude.K_eq", "the string '0.5'"),
        # stream rates: the aligner calls samples more than 0.25 s apart a gap
        ("attitude_hz: 250", "attitude_hz: 5", "streams.attitude_hz", "0.25 s"),
        ("local_position_ned_hz: 120", "local_position_ned_hz: 9.5",
         "streams.local_position_ned_hz", "[10, 2000] Hz"),
        ("highres_imu_hz: 250", "highres_imu_hz: 1", "streams.highres_imu_hz", "0.25 s"),
        ("servo_output_raw_hz: 50", "servo_output_raw_hz: 0.5", "streams.servo_output_raw_hz",
         "0 (off) or a rate in [1, 2000] Hz"),
        ("position_target_local_ned_hz: 50", "position_target_local_ned_hz: 5000",
         "streams.position_target_local_ned_hz", "[1, 2000] Hz"),
    ],
)
def test_bad_profiles_name_the_key(old: str, new: str, key: str, reason: str) -> None:
    assert old in BASE_TEXT
    with pytest.raises(ProfileError) as err:
        parse_profile(BASE_TEXT.replace(old, new, 1), "bad.yaml")
    assert err.value.key == key
    assert reason in err.value.reason
    assert str(err.value).startswith("bad.yaml: ")


def test_in_range_edges_and_optional_streams_off_load() -> None:
    text = (BASE_TEXT.replace("mass_kg: 1.0", "mass_kg: 1000")
            .replace("tau: 0.0656", "tau: 0")
            .replace("servo_output_raw_hz: 50", "servo_output_raw_hz: 0")
            .replace("position_target_local_ned_hz: 50", "position_target_local_ned_hz: 1")
            .replace("attitude_hz: 250", "attitude_hz: 10"))
    p = parse_profile(text, "edges.yaml")
    assert p.mass_kg == 1000.0 and p.loops.altitude.tau == 0.0
    assert p.streams.servo_output_raw_hz == 0.0 and p.streams.position_target_local_ned_hz == 1.0
    assert p.streams.attitude_hz == 10.0


def test_yaml_merge_keys_may_override_without_being_duplicates() -> None:
    text = BASE_TEXT.replace(
        "  tilt: {K_c: 4.0,",
        "  tilt: &tilt {K_c: 4.0,",
    ).replace(
        "  yaw: {K_c: 1.32, K_d: 0.98, K_eq: 20.0, T_p: 0.0224, T_1: 1.7, tau: 0.015,\n"
        "        inertia_kg_m2: 0.0148, assumed: true}",
        "  yaw: {<<: *tilt, K_c: 1.32, K_d: 0.98, K_eq: 20.0, T_1: 1.7, inertia_kg_m2: 0.0148}",
    )
    assert "<<: *tilt" in text
    p = parse_profile(text, "merge.yaml")
    assert p.loops.yaw.K_c == 1.32 and p.loops.yaw.T_p == 0.0224 and p.loops.yaw.assumed


@pytest.mark.parametrize("failure", ["raises", "nan"])
def test_pole_computation_failure_names_the_loop(monkeypatch: pytest.MonkeyPatch, failure: str) -> None:
    def broken(*args: object, **kwargs: object) -> object:
        if failure == "raises":
            raise np.linalg.LinAlgError("Array must not contain infs or NaNs")
        return np.array([np.nan + 0j, -1.0 + 0j])

    monkeypatch.setattr("companion.profile.closed_loop_poles", broken)
    with pytest.raises(ProfileError) as err:
        parse_profile(BASE_TEXT, "bad.yaml")
    assert err.value.key == "loops.altitude"
    assert "cannot be computed" in err.value.reason


@pytest.mark.parametrize(
    "content",
    [
        # the rest is UTF-8; one Latin-1 degree sign in a comment
        BASE_TEXT.encode().replace(b"mass_kg: 1.0", b"mass_kg: 1.0   # 15\xb0"),
        b"\x89PNG\r\n\x1a\n\x00\x00\x00\rIHDR" + bytes(range(256)),
    ],
    ids=["latin-1 comment", "binary"],
)
def test_file_not_utf8(tmp_path: Path, content: bytes) -> None:
    bad = tmp_path / "bad.yaml"
    bad.write_bytes(content)
    with pytest.raises(ProfileError) as err:
        load_profile(bad)
    assert err.value.key == "(file)"
    assert err.value.reason.startswith("not UTF-8 text")


def test_yaml_nested_too_deeply() -> None:
    with pytest.raises(ProfileError, match="nested too deeply"):
        parse_profile("[" * 100_000, "deep.yaml")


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
