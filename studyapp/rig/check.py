"""`studyapp hardware check`, headless: connect to each configured device and say plainly what a trial would
find missing (library versions, the robot's controller and safety state, the servo rate, the camera's
firmware, USB link, frame rate and timestamp domain, the calibration's age, the SpaceMouse, the udev rules).

Each finding is ``required`` (a trial cannot run without it) or not (demonstrations need the SpaceMouse; a
note). The command exits non-zero when a required one fails.
"""

from __future__ import annotations

import glob
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

UDEV_DIRS = ("/etc/udev/rules.d", "/lib/udev/rules.d", "/usr/lib/udev/rules.d")
REALSENSE_VENDOR = "8086"  # Intel
SPACEMOUSE_VENDORS = ("256f", "046d")  # 3Dconnexion, and Logitech for the older SpaceMouse models


@dataclass
class Finding:
    name: str
    ok: bool
    required: bool
    detail: str
    data: dict[str, Any] = field(default_factory=dict)


def _version(dist: str) -> str | None:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version(dist)
    except PackageNotFoundError:
        return None


def udev_rules(dirs=UDEV_DIRS) -> dict[str, list[str]]:
    """Rules files that grant access to a RealSense (Intel's vendor id) and to a SpaceMouse's hidraw node."""
    found: dict[str, list[str]] = {"realsense": [], "spacemouse": []}
    for d in dirs:
        for path in sorted(glob.glob(str(Path(d) / "*.rules"))):
            try:
                text = Path(path).read_text(errors="ignore").lower()
            except OSError:
                continue
            if REALSENSE_VENDOR in text and ("realsense" in text or "idvendor" in text):
                found["realsense"].append(path)
            if "hidraw" in text and any(v in text for v in SPACEMOUSE_VENDORS):
                found["spacemouse"].append(path)
    return found


def run_checks(
    lab=None,
    *,
    lab_error: str | None = None,
    make_arm: Callable[[Any], Any] | None = None,
    make_camera: Callable[[Any, Any], Any] | None = None,
    make_teleop: Callable[[Any], Any] | None = None,
    udev_dirs=UDEV_DIRS,
    protocol_limits=None,
    frames: int = 15,
) -> list[Finding]:
    out: list[Finding] = []
    for dist, required in (("ur_rtde", True), ("pyrealsense2", True), ("pyspacemouse", False)):
        v = _version(dist)
        out.append(Finding(f"library {dist}", v is not None, required, v or "not installed", {"version": v}))
    rules = udev_rules(udev_dirs)
    out.append(Finding("udev rules: RealSense", bool(rules["realsense"]), True,
                       ", ".join(rules["realsense"]) or "none (frame metadata and exposure times need them; "
                       "see the README)"))  # fmt: skip
    out.append(Finding("udev rules: SpaceMouse hidraw", bool(rules["spacemouse"]), False,
                       ", ".join(rules["spacemouse"]) or "none (pyspacemouse cannot open /dev/hidraw* as a user)"))  # fmt: skip
    if lab is None:
        out.append(Finding("lab settings", False, True, lab_error or "not found"))
        return out
    out.append(Finding("lab settings", True, True, str(lab.source or "(given)")))
    cal = _check_calibration(lab, out)
    _check_robot(lab, out, make_arm, protocol_limits)
    _check_camera(lab, cal, out, make_camera, frames)
    _check_spacemouse(lab, out, make_teleop)
    return out


def _check_calibration(lab, out: list[Finding]):
    from studyapp.rig import calibration as cal_mod

    try:
        cal = cal_mod.load_current(
            lab.calibration_path(), lab.calibration.max_age, camera_serial=lab.camera.serial
        )
    except cal_mod.CalibrationError as exc:
        out.append(Finding("calibration", False, True, str(exc)))
        return None
    age_days = cal.age().total_seconds() / 86400
    out.append(Finding("calibration", True, True,
                       f"{age_days:.1f} days old (limit {lab.calibration.max_age_days:g}), RMS residual "
                       f"{cal.rms_residual_m * 1000:.2f} mm over {cal.n_pairs} pairs",
                       {"age_days": age_days, "rms_residual_m": cal.rms_residual_m}))  # fmt: skip
    return cal


def _check_robot(lab, out: list[Finding], make_arm, protocol_limits) -> None:
    from studyapp.rig.safety import ProtocolLimits, compare

    if make_arm is None:
        from hardware.real.ur_rtde_arm import URRtdeArm

        def make_arm(lab):
            return URRtdeArm(lab.arm_config(connect_timeout_s=8.0))

    arm = make_arm(lab)
    try:
        arm.connect()
    except Exception as exc:
        out.append(Finding("robot", False, True, f"{lab.robot.host}: {exc}"))
        return
    try:
        report = arm.controller_report()
        time.sleep(0.5)  # let the servo loop run to measure its rate
        figures = arm.servo_figures() if hasattr(arm, "servo_figures") else {}
        state = arm.get_state()
        out.append(Finding("robot", True, True,
                           f"{report.get('model')} serial {report.get('serial')}, {report.get('polyscope')}, "
                           f"servo loop {figures.get('rate_hz', 0):.0f} Hz (step time {report.get('step_time_s')} s)",
                           {"report": report, "servo": figures}))  # fmt: skip
        findings = compare(lab.robot.safety, protocol_limits or ProtocolLimits(), report,
                           max_tcp_speed_mps=lab.robot.max_tcp_speed_mps)  # fmt: skip
        bad = [f.what for f in findings if not f.ok]
        notes = [f.what for f in findings if f.ok]
        out.append(Finding("robot safety configuration", not bad, True,
                           "; ".join(bad) or f"force {lab.robot.safety.force_limit_n:g} N, momentum "
                           f"{lab.robot.safety.momentum_limit_kgms:g} kg m/s, checksum {lab.robot.safety.checksum} "
                           "(as the lab settings record them) within the protocol's; " + (report.get("safety_status") or ""),
                           {"notes": notes}))  # fmt: skip
        out.append(Finding("robot state", not state.is_stopped, True,
                           state.safety_message or "running, not stopped"))  # fmt: skip
    finally:
        arm.disconnect()


def _check_camera(lab, cal, out: list[Finding], make_camera, frames: int) -> None:
    import numpy as np

    T = cal.T_base_camera if cal is not None else np.eye(4)
    if make_camera is None:
        from hardware.real.realsense import RealSenseCamera

        def make_camera(lab, T):
            return RealSenseCamera(lab.camera_config(T, warmup_frames=5))

    cam = make_camera(lab, T)
    try:
        cam.connect()
    except Exception as exc:
        out.append(Finding("camera", False, True, f"{lab.camera.serial}: {exc}"))
        return
    try:
        stamps = []
        for _ in range(frames):
            stamps.append(cam.get_frame().timestamp_s)
        fps = (
            (len(stamps) - 1) / (stamps[-1] - stamps[0])
            if len(stamps) > 1 and stamps[-1] > stamps[0]
            else 0.0
        )
        info = dict(getattr(cam, "info", {}))
        usb = info.get("usb_type_descriptor", "")
        detail = (f"{info.get('name', 'RealSense')} serial {info.get('serial_number')}, firmware "
                  f"{info.get('firmware_version')}, USB {usb or '?'}, {fps:.1f} fps by its own timestamps "
                  f"({getattr(cam, 'last_timestamp_domain', '?')})")  # fmt: skip
        out.append(Finding("camera", True, True, detail, {"info": info, "fps": fps}))
        if usb and not usb.startswith("3"):
            out.append(Finding("camera USB link", False, False, f"USB {usb}: use a USB 3 port and cable"))
        if fps < 0.8 * lab.camera.fps:
            out.append(Finding("camera rate", False, True, f"{fps:.1f} fps, the lab asks {lab.camera.fps}"))
    except Exception as exc:
        out.append(Finding("camera", False, True, f"streams no frames: {exc}"))
    finally:
        cam.disconnect()


def _check_spacemouse(lab, out: list[Finding], make_teleop) -> None:
    if make_teleop is None:
        from hardware.real.spacemouse import SpaceMouseTeleop

        def make_teleop(lab):
            return SpaceMouseTeleop(lab.spacemouse_config())

    dev = make_teleop(lab)
    try:
        dev.connect()
    except Exception as exc:
        out.append(
            Finding("SpaceMouse", False, False, f"{exc} (demonstrations only; the keyboard is the fallback)")
        )
        return
    try:
        out.append(Finding("SpaceMouse", True, False, str(getattr(dev, "info", {}) or "connected")))
    finally:
        dev.disconnect()


def passed(findings: list[Finding]) -> bool:
    return all(f.ok for f in findings if f.required)


def as_json(findings: list[Finding]) -> dict[str, Any]:
    return {"ok": passed(findings), "findings": [asdict(f) for f in findings]}
