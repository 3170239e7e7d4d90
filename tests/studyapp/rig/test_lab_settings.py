"""The lab settings file: the template validates, and each bad value is named with its file (exit 2)."""

from __future__ import annotations

import tomllib

import pytest

from studyapp.errors import UserError
from studyapp.lab_settings import TEMPLATE, load_lab_settings, parse_lab_settings


def _data() -> dict:
    return tomllib.loads(TEMPLATE)


def test_template_is_valid_and_relative_paths_follow_the_file(tmp_path) -> None:
    path = tmp_path / "lab.toml"
    path.write_text(TEMPLATE)
    lab = load_lab_settings(path)
    assert lab.robot.host == "192.168.1.10" and lab.robot.servo_rate_hz == 500
    assert lab.calibration_path() == tmp_path / "calibration.json"
    assert lab.calibration.max_age.days == 30


@pytest.mark.parametrize(
    ("section", "key", "value", "named"),
    [
        ("robot", "host", "not a host!", "robot.host"),
        ("robot", "max_tcp_speed_mps", 3.0, "robot.max_tcp_speed_mps"),
        ("robot", "servo_lookahead_s", 0.5, "robot.servo_lookahead_s"),
        ("camera", "serial", "abc", "camera.serial"),
        ("camera", "fps", 25, "camera.fps"),
        ("camera", "crop_min_m", [2.0, 0.0, 0.0], "crop_min_m must be below crop_max_m"),
        ("calibration", "max_age_days", 0, "calibration.max_age_days"),
        ("robot", "max_tcp_speeed_mps", 0.1, "not a setting"),
    ],
)
def test_each_bad_value_is_named(section, key, value, named) -> None:
    data = _data()
    data[section][key] = value
    with pytest.raises(UserError, match=named.replace(".", r"\.")):
        parse_lab_settings(data)


def test_several_bad_values_are_all_named_and_a_missing_file_says_what_to_do(tmp_path) -> None:
    data = _data()
    data["robot"]["host"] = ""
    data["robot"]["safety"]["force_limit_n"] = float("nan")
    del data["camera"]["serial"]
    with pytest.raises(UserError) as err:
        parse_lab_settings(data, source=tmp_path / "lab.toml")
    msg = str(err.value)
    assert "robot.host" in msg and "robot.safety.force_limit_n" in msg and "camera.serial: missing" in msg
    assert str(tmp_path / "lab.toml") in msg
    with pytest.raises(UserError, match="init-settings"):
        load_lab_settings(tmp_path / "none.toml")
    (tmp_path / "bad.toml").write_text("[robot\n")
    with pytest.raises(UserError, match="not valid TOML"):
        load_lab_settings(tmp_path / "bad.toml")
