"""`studyapp hardware check` over the device doubles: every device reported with its versions, rates and safety
state, the calibration's age and the udev rules; not ready (exit 1) when anything a trial needs is missing."""

from __future__ import annotations

import json

import fake_ur_rtde
from rig_fixtures import _calibrate, _lab
from synthetic_scene import STAMPS_MS, T_BASE_CAMERA, record_synthetic

from hardware.real.keyboard import KeyboardTeleop
from hardware.real.realsense import RealSenseCamera, RealSenseConfig
from hardware.real.ur_rtde_arm import URRtdeArm
from studyapp.cli import main
from studyapp.rig.check import as_json, passed, run_checks


def _devices(tmp_path):
    rec = tmp_path / "scene.db3"
    record_synthetic(rec, with_color=False, stamps_ms=[STAMPS_MS[0] + k * 1000 / 30 for k in range(40)])
    fake_ur_rtde.ROBOTS.pop("192.168.1.10", None)
    return dict(
        make_arm=lambda lab: URRtdeArm(lab.arm_config(modules=("fake_ur_rtde",) * 3, isolation="thread")),
        make_camera=lambda lab, T: RealSenseCamera(RealSenseConfig(T_base_camera=tuple(map(tuple, T_BASE_CAMERA)),
                                                                   playback_file=str(rec))),
        make_teleop=lambda lab: KeyboardTeleop(lambda: ""),
    )  # fmt: skip


def _udev(tmp_path):
    d = tmp_path / "rules.d"
    d.mkdir()
    (d / "99-realsense-libusb.rules").write_text('SUBSYSTEMS=="usb", ATTRS{idVendor}=="8086", MODE:="0666"\n')
    (d / "99-spacemouse.rules").write_text('KERNEL=="hidraw*", ATTRS{idVendor}=="256f", MODE="0666"\n')
    return (str(d),)


def test_a_ready_rig_reports_every_device(tmp_path) -> None:
    lab = _lab(tmp_path)
    _calibrate(tmp_path, lab)
    findings = run_checks(lab, udev_dirs=_udev(tmp_path), frames=10, **_devices(tmp_path))
    by = {f.name: f for f in findings}
    assert passed(findings), [f"{f.name}: {f.detail}" for f in findings if not f.ok]
    assert "URSoftware 5" in by["robot"].detail and by["robot"].data["servo"]["rate_hz"] > 50
    assert "days old" in by["calibration"].detail
    assert abs(by["camera"].data["fps"] - 30.0) < 1.0  # by the frames' own timestamps
    assert by["robot safety configuration"].ok and by["robot state"].ok
    json.dumps(as_json(findings), default=str)


def test_missing_pieces_fail_the_check(tmp_path) -> None:
    lab = _lab(tmp_path)  # no calibration stored, no udev rules
    findings = run_checks(lab, udev_dirs=(str(tmp_path),), frames=3, **_devices(tmp_path))
    failed = {f.name for f in findings if not f.ok and f.required}
    assert failed == {"calibration", "udev rules: RealSense"}
    assert not passed(findings)
    arm_maker = _devices(tmp_path)["make_arm"]
    findings = run_checks(
        lab, frames=3, **{**_devices(tmp_path), "make_arm": lambda lab: _stopped(arm_maker(lab))}
    )
    assert any(f.name == "robot state" and not f.ok and "protective stop" in f.detail for f in findings)


def _stopped(arm):
    connect = arm.connect

    def connect_then_stop():
        import time

        connect()
        fake_ur_rtde.robot(arm.config.host).protective_stop()
        deadline = time.monotonic() + 10.0  # however long a busy machine takes to run the servo loop
        while not arm.get_state().is_stopped and time.monotonic() < deadline:
            time.sleep(0.001)

    arm.connect = connect_then_stop
    return arm


def test_the_command_exits_non_zero_and_prints_json(tmp_path, capsys) -> None:
    rc = main(["hardware", "check", "--lab", str(tmp_path / "missing.toml"), "--json"])
    out = json.loads(capsys.readouterr().out)
    assert rc == 1 and not out["ok"]
    assert any(f["name"] == "lab settings" and not f["ok"] for f in out["findings"])
