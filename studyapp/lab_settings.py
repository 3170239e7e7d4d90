"""The lab's one settings file for the real rig (robot address, camera serial, calibration, crop box, speed caps,
teleoperation), validated at the edge with pydantic so every bad value is named with the file it came from.

The file is TOML. Where it lives: ``--lab PATH``, else ``$STUDYAPP_LAB``, else ``lab.toml`` in the user's config
folder (``platformdirs.user_config_dir("studyapp")``). ``studyapp hardware init-settings`` writes a commented
template. Nothing here imports a device library: the adapters' configs are built from these settings by
``to_*_config`` methods, which import only ``hardware.real`` (whose modules load their libraries in ``connect``).
"""

from __future__ import annotations

import ipaddress
import os
import re
import tomllib
from datetime import timedelta
from pathlib import Path
from typing import Annotated, Any

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from studyapp.errors import UserError

ENV_VAR = "STUDYAPP_LAB"
FILE_NAME = "lab.toml"

_HOSTNAME = re.compile(r"^(?=.{1,253}$)([A-Za-z0-9]([A-Za-z0-9-]{0,61}[A-Za-z0-9])?)(\.[A-Za-z0-9-]{1,63})*$")

Finite = Annotated[float, Field(allow_inf_nan=False)]
Vec3 = tuple[Finite, Finite, Finite]


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class RobotSafetyConfig(_Section):
    """What the teach pendant's safety configuration says (Installation > Safety), written down by whoever set
    it. The controller does not report these numbers over RTDE or the dashboard, so they are compared with the
    protocol's limits from here, and ``checksum`` ties them to the configuration the pendant shows."""

    force_limit_n: Finite = Field(gt=0, le=250)  # the UR10e's "Force" limit, newtons
    momentum_limit_kgms: Finite = Field(gt=0, le=100)  # the "Momentum" limit, kg m/s
    tcp_speed_limit_mps: Finite = Field(gt=0, le=5.0)  # the "Tool speed" limit, m/s
    checksum: str = Field(min_length=4, max_length=16, pattern=r"^[0-9A-Fa-f]+$")


class RobotSettings(_Section):
    host: str
    # Speed caps the adapter applies to every target before the controller sees it (the safety limits above
    # are the controller's own, a layer below).
    max_tcp_speed_mps: Finite = Field(default=0.25, gt=0, le=1.0)
    max_tcp_angular_speed_rad_s: Finite = Field(default=1.0, gt=0, le=3.2)
    servo_rate_hz: Finite = Field(default=500.0, ge=100.0, le=500.0)  # e-Series controllers run at 500 Hz
    servo_lookahead_s: Finite = Field(default=0.1, ge=0.03, le=0.2)  # ur_rtde's documented range
    servo_gain: Finite = Field(default=300.0, ge=100.0, le=2000.0)  # ur_rtde's documented range
    # The servo process holds the arm when no new target came for this long (a runner that hung).
    command_timeout_s: Finite = Field(default=0.25, gt=0.0, le=2.0)
    safety: RobotSafetyConfig

    @field_validator("host")
    @classmethod
    def _host(cls, v: str) -> str:
        v = v.strip()
        try:
            ipaddress.ip_address(v)
            return v
        except ValueError:
            pass
        if not _HOSTNAME.match(v) or v.replace(".", "").isdigit():
            raise ValueError(f"expected the robot's IP address or host name, got {v!r}")
        return v


class CameraSettings(_Section):
    serial: str = Field(
        pattern=r"^[0-9]{6,20}$"
    )  # the D435i's serial number (rs-enumerate-devices prints it)
    width: int = Field(default=424, ge=16, le=1280)
    height: int = Field(default=240, ge=12, le=720)
    fps: int = Field(default=30)
    timeout_ms: int = Field(default=200, ge=10, le=5000)
    warmup_frames: int = Field(default=30, ge=0, le=300)  # auto-exposure settles over the first second
    with_rgb: bool = False
    # Frames stamped in the host's arrival time (no metadata: missing udev rules or kernel patch) are refused:
    # the adaptation's speed check needs the exposure time.
    require_global_time: bool = True
    crop_min_m: Vec3
    crop_max_m: Vec3

    @field_validator("fps")
    @classmethod
    def _fps(cls, v: int) -> int:
        if v not in (6, 15, 30, 60, 90):
            raise ValueError(f"the D435i streams depth at 6, 15, 30, 60 or 90 fps, got {v}")
        return v

    @model_validator(mode="after")
    def _crop(self) -> CameraSettings:
        bad = [a for a, lo, hi in zip("xyz", self.crop_min_m, self.crop_max_m, strict=True) if lo >= hi]
        if bad:
            raise ValueError(
                f"crop_min_m must be below crop_max_m on every axis; not on {', '.join(bad)} "
                f"({list(self.crop_min_m)} vs {list(self.crop_max_m)})"
            )
        return self


class CalibrationSettings(_Section):
    file: Path  # relative paths are relative to the settings file
    max_age_days: Finite = Field(default=30.0, gt=0, le=3650)

    @property
    def max_age(self) -> timedelta:
        return timedelta(days=self.max_age_days)


class SpaceMouseSettings(_Section):
    path: str | None = None  # e.g. /dev/hidraw3; None: the first SpaceMouse found
    deadzone: Finite = Field(default=0.08, ge=0.0, lt=0.5)
    linear_scale_mps: Finite = Field(default=0.10, gt=0, le=0.5)  # full deflection -> this TCP speed
    angular_scale_rad_s: Finite = Field(default=0.5, gt=0, le=2.0)
    # The device's frame (pyspacemouse's HID_Z_UP: x right, y away from the operator, z up) turned about the
    # robot base's z axis by this angle gives the base frame; 0 when the operator faces along the base's +y.
    yaw_deg: Finite = Field(default=0.0, ge=-180.0, le=180.0)
    stale_timeout_s: Finite = Field(default=0.15, gt=0.0, le=1.0)


class LabSettings(_Section):
    """The whole file. ``source`` is where it was read from (None when built in code)."""

    robot: RobotSettings
    camera: CameraSettings
    calibration: CalibrationSettings
    spacemouse: SpaceMouseSettings = Field(default_factory=SpaceMouseSettings)
    source: Path | None = Field(default=None, exclude=True)

    def calibration_path(self) -> Path:
        p = Path(os.path.expanduser(self.calibration.file))
        if not p.is_absolute() and self.source is not None:
            p = self.source.parent / p
        return p

    # -- the adapters' configs (hardware.real: frozen dataclasses, no device library loaded)
    def arm_config(self, **overrides: Any):  # -> hardware.real.ur_rtde_arm.URRtdeConfig
        from hardware.real.ur_rtde_arm import URRtdeConfig

        r = self.robot
        kw = dict(
            host=r.host,
            max_tcp_speed_mps=r.max_tcp_speed_mps,
            max_tcp_angular_speed_rad_s=r.max_tcp_angular_speed_rad_s,
            servo_rate_hz=r.servo_rate_hz,
            servo_lookahead_s=r.servo_lookahead_s,
            servo_gain=r.servo_gain,
            command_timeout_s=r.command_timeout_s,
        )
        kw.update(overrides)
        return URRtdeConfig(**kw)

    def camera_config(self, T_base_camera, **overrides: Any):  # -> hardware.real.realsense.RealSenseConfig
        from hardware.real.realsense import RealSenseConfig

        c = self.camera
        kw = dict(
            T_base_camera=tuple(map(tuple, T_base_camera)),
            serial=c.serial,
            width=c.width,
            height=c.height,
            fps=c.fps,
            timeout_ms=c.timeout_ms,
            warmup_frames=c.warmup_frames,
            with_rgb=c.with_rgb,
            require_global_time=c.require_global_time,
        )
        kw.update(overrides)
        return RealSenseConfig(**kw)

    def spacemouse_config(self, **overrides: Any):  # -> hardware.real.spacemouse.SpaceMouseConfig
        from hardware.real.spacemouse import SpaceMouseConfig

        s = self.spacemouse
        kw = dict(path=s.path, deadzone=s.deadzone, yaw_deg=s.yaw_deg, stale_timeout_s=s.stale_timeout_s)
        kw.update(overrides)
        return SpaceMouseConfig(**kw)


def default_path() -> Path:
    env = os.environ.get(ENV_VAR)
    if env:
        return Path(env).expanduser()
    import platformdirs

    return Path(platformdirs.user_config_dir("studyapp", appauthor=False)) / FILE_NAME


def load_lab_settings(path: str | Path | None = None) -> LabSettings:
    """Read and validate the lab's settings; a UserError names the file and every bad value in it."""
    p = Path(path).expanduser() if path is not None else default_path()
    where = "" if path is not None else f" (from ${ENV_VAR})" if os.environ.get(ENV_VAR) else ""
    if not p.is_file():
        raise UserError(
            f"no lab settings at {p}{where}: the real rig needs one (robot IP, camera serial, calibration); "
            f"write a template with `studyapp hardware init-settings {p}` and fill it in"
        )
    try:
        data = tomllib.loads(p.read_text(encoding="utf-8"))
    except tomllib.TOMLDecodeError as exc:
        raise UserError(f"{p}: not valid TOML ({exc})") from None
    except UnicodeDecodeError:
        raise UserError(f"{p}: not a text file") from None
    return parse_lab_settings(data, source=p)


def parse_lab_settings(data: dict[str, Any], *, source: Path | None = None) -> LabSettings:
    try:
        return LabSettings.model_validate({**data, "source": source})
    except ValidationError as exc:
        raise UserError(f"{source or 'lab settings'}: {describe_errors(exc)}") from None


def describe_errors(exc: ValidationError) -> str:
    """One clause per bad value: ``camera.serial = 'abc': String should match ...``."""
    parts = []
    for err in exc.errors():
        loc = ".".join(str(x) for x in err["loc"]) or "(file)"
        msg = err["msg"].removeprefix("Value error, ")
        if err["type"] == "missing":
            parts.append(f"{loc}: missing")
        elif err["type"] == "extra_forbidden":
            parts.append(f"{loc}: not a setting (misspelt?)")
        else:
            parts.append(f"{loc} = {err.get('input')!r}: {msg}")
    return "; ".join(parts)


TEMPLATE = """\
# The real rig's settings (studyapp). Every value is checked when a command reads this file.

[robot]
host = "192.168.1.10"            # the UR10e controller's IP address (teach pendant: Settings > Network)
max_tcp_speed_mps = 0.25         # the adapter's cap on every target, whatever the policy asks
max_tcp_angular_speed_rad_s = 1.0
servo_rate_hz = 500              # e-Series controllers: 500
servo_lookahead_s = 0.1          # ur_rtde servoL: 0.03 .. 0.2
servo_gain = 300                 # ur_rtde servoL: 100 .. 2000
command_timeout_s = 0.25         # the servo process holds the arm when no target came for this long

[robot.safety]                   # copy from the pendant: Installation > Safety > Robot Limits
force_limit_n = 120
momentum_limit_kgms = 20
tcp_speed_limit_mps = 0.5
checksum = "0000"                # the safety checksum shown at the pendant's top right

[camera]
serial = "000000000000"          # rs-enumerate-devices -s
width = 424
height = 240
fps = 30
timeout_ms = 200
warmup_frames = 30
with_rgb = false                 # true for image-conditioned methods (DP-image)
require_global_time = true
crop_min_m = [0.05, -0.30, -0.35]  # robot base frame, metres
crop_max_m = [1.00, 0.80, 0.70]

[calibration]
file = "calibration.json"        # written by `studyapp calibrate`; relative to this file
max_age_days = 30                # trials are refused with an older calibration

[spacemouse]
deadzone = 0.08
linear_scale_mps = 0.10
angular_scale_rad_s = 0.5
yaw_deg = 0.0
stale_timeout_s = 0.15
"""
