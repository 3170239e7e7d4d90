"""The camera-to-base calibration as a dated file: solved from TCP-touched points (hardware.calibration's rigid
fit), stored with its residual, and refused for a trial when it is missing or older than the lab's limit. The
capture itself (the arm and the camera connected, one point pair per touch) is here too: `studyapp calibrate` is
a face over these operations."""

from __future__ import annotations

import json
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import Any

import numpy as np

from studyapp.errors import StateError, UserError

# A fit worse than this is not stored without --force: at 5 mm RMS the cloud's arm is off by a garment's seam.
MAX_RMS_M = 0.005
MIN_PAIRS = 6


class CalibrationError(StateError):
    """No usable calibration: missing, unreadable, or older than the lab allows. A trial does not start."""


@dataclass(frozen=True, kw_only=True)
class Calibration:
    T_base_camera: np.ndarray  # (4, 4)
    rms_residual_m: float
    max_residual_m: float
    n_pairs: int
    created_utc: datetime
    camera_serial: str | None = None
    robot_host: str | None = None
    method: str = "tcp-touched sphere, Kabsch rigid fit"

    def age(self, now: datetime | None = None) -> timedelta:
        return (now or datetime.now(UTC)) - self.created_utc

    def to_json(self) -> dict:
        return {
            "T_base_camera": np.asarray(self.T_base_camera).tolist(),
            "rms_residual_m": self.rms_residual_m,
            "max_residual_m": self.max_residual_m,
            "n_pairs": self.n_pairs,
            "created_utc": self.created_utc.isoformat(),
            "camera_serial": self.camera_serial,
            "robot_host": self.robot_host,
            "method": self.method,
        }


def solve(points_base: np.ndarray, points_camera: np.ndarray, *, force: bool = False, **meta) -> Calibration:
    """The calibration from N >= 6 pairs: where the TCP (the sphere's centre) was in the base frame and where
    the camera saw the sphere's centre. Refuses a fit with an RMS residual above 5 mm unless ``force``."""
    from hardware.calibration import fit_rigid

    points_base, points_camera = np.asarray(points_base, float), np.asarray(points_camera, float)
    if len(points_base) < MIN_PAIRS:
        raise UserError(f"calibration needs at least {MIN_PAIRS} point pairs, got {len(points_base)}")
    try:
        fit = fit_rigid(points_camera, points_base)
    except ValueError as exc:
        raise UserError(f"calibration: {exc}") from None
    if fit.rms_m > MAX_RMS_M and not force:
        worst = int(np.argmax(fit.residuals_m))
        raise UserError(
            f"calibration: RMS residual {fit.rms_m * 1000:.1f} mm is above {MAX_RMS_M * 1000:.0f} mm (worst pair "
            f"#{worst + 1}: {fit.residuals_m[worst] * 1000:.1f} mm); redo that pose, or store it with --force"
        )
    return Calibration(
        T_base_camera=fit.T_target_source,
        rms_residual_m=fit.rms_m,
        max_residual_m=fit.max_m,
        n_pairs=len(points_base),
        created_utc=datetime.now(UTC),
        **meta,
    )


def save(cal: Calibration, path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(cal.to_json(), indent=2) + "\n", encoding="utf-8")
    tmp.replace(path)  # a crash never leaves half a calibration


def load(path: Path) -> Calibration:
    from hardware.contracts import check_pose

    if not path.is_file():
        raise CalibrationError(
            f"no camera calibration at {path}: run `studyapp calibrate capture` (README: The real rig)"
        )
    try:
        d = json.loads(path.read_text(encoding="utf-8"))
        created = datetime.fromisoformat(d["created_utc"])
        if created.tzinfo is None:
            raise ValueError("created_utc has no time zone")
        return Calibration(
            T_base_camera=check_pose(np.asarray(d["T_base_camera"], float), "T_base_camera"),
            rms_residual_m=float(d["rms_residual_m"]),
            max_residual_m=float(d["max_residual_m"]),
            n_pairs=int(d["n_pairs"]),
            created_utc=created,
            camera_serial=d.get("camera_serial"),
            robot_host=d.get("robot_host"),
            method=d.get("method", ""),
        )
    except (ValueError, KeyError, TypeError) as exc:
        raise CalibrationError(f"{path}: not a readable calibration ({exc}); calibrate again") from None


def load_current(path: Path, max_age: timedelta, *, camera_serial: str | None = None) -> Calibration:
    """The calibration a trial may use, or CalibrationError saying why not (missing, too old, another camera)."""
    cal = load(path)
    age = cal.age()
    if age > max_age:
        raise CalibrationError(
            f"the camera calibration ({path}) is {age.days} days old, above the lab's limit of "
            f"{max_age.days} days: calibrate again (`studyapp calibrate capture`)"
        )
    if age < -timedelta(minutes=5):
        raise CalibrationError(f"the camera calibration ({path}) is dated in the future; check the clock")
    if camera_serial and cal.camera_serial and cal.camera_serial != camera_serial:
        raise CalibrationError(
            f"the calibration ({path}) is of camera {cal.camera_serial}, the lab's camera is {camera_serial}"
        )
    return cal


def sphere_centre_camera(camera, *, radius_m: float, frames: int = 5) -> np.ndarray:
    """Where the camera sees the calibration sphere's centre (camera frame): the nearest blob in each of
    ``frames`` frames, fitted as a sphere, the median of the centres. ``camera`` streams with the identity as
    its extrinsics (points in the camera's optical frame). Refuses a fit whose radius is off by > 30 %."""
    from hardware.calibration import fit_sphere, nearest_blob

    centres = []
    for _ in range(frames):
        pts = camera.get_frame().points_base
        blob = nearest_blob(pts, depth_band_m=1.5 * radius_m)
        c, r, _ = fit_sphere(blob)
        if abs(r - radius_m) > 0.3 * radius_m:
            raise UserError(
                f"the nearest object is not the {radius_m * 100:.1f} cm sphere (fitted radius {r * 100:.1f} cm): "
                "hold it closest to the camera, nothing in front of it"
            )
        centres.append(c)
    return np.median(np.asarray(centres), axis=0)


def read_pairs(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """A CSV with columns base_x, base_y, base_z, camera_x, camera_y, camera_z (metres), one pair per row."""
    import csv

    cols = ("base_x", "base_y", "base_z", "camera_x", "camera_y", "camera_z")
    try:
        with open(path, newline="", encoding="utf-8") as fh:
            rows = list(csv.DictReader(fh))
    except FileNotFoundError:
        raise UserError(f"--pairs {path}: no such file") from None
    if not rows or any(c not in rows[0] for c in cols):
        raise UserError(f"{path}: expected a header with {', '.join(cols)}")
    try:
        data = np.array([[float(r[c]) for c in cols] for r in rows])
    except ValueError as exc:
        raise UserError(f"{path}: {exc}") from None
    if not np.all(np.isfinite(data)):
        raise UserError(f"{path}: contains non-finite values")
    return data[:, :3], data[:, 3:]


def write_pairs(path: Path, base: np.ndarray, camera: np.ndarray) -> None:
    lines = ["base_x,base_y,base_z,camera_x,camera_y,camera_z"]
    lines += [",".join(f"{v:.6f}" for v in (*b, *c)) for b, c in zip(base, camera, strict=True)]
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")


def store(lab: Any, points_base: np.ndarray, points_camera: np.ndarray, *, force: bool = False,
          out: Path | None = None) -> tuple[Calibration, Path]:  # fmt: skip
    """Solve the calibration from the pairs and save it at ``out`` (default: the lab's calibration file), with the
    lab's camera serial and robot host when a lab is given. Returns it and where it went."""
    c = solve(points_base, points_camera, force=force, camera_serial=lab.camera.serial if lab else None,
              robot_host=lab.robot.host if lab else None)  # fmt: skip
    path = out or lab.calibration_path()
    save(c, path)
    return c, path


def keep_pairs(lab: Any, points_base: np.ndarray, points_camera: np.ndarray) -> Path:
    """Keep captured pairs beside the lab's calibration file (PATH.pairs.csv), so they can be solved again."""
    pairs = lab.calibration_path().with_suffix(".pairs.csv")
    pairs.parent.mkdir(parents=True, exist_ok=True)
    write_pairs(pairs, np.asarray(points_base), np.asarray(points_camera))
    return pairs


class CaptureRig:
    """The arm and the camera of a capture, connected: each :meth:`touch` is one point pair."""

    def __init__(self, arm: Any, camera: Any, *, radius_m: float) -> None:
        self._arm, self._camera, self.radius_m = arm, camera, radius_m

    def touch(self) -> tuple[np.ndarray, np.ndarray]:
        """Where the TCP (the sphere's centre) is in the base frame, and where the camera sees the sphere's centre
        in its own frame: ``(p_base, p_camera)``, each (3,)."""
        p_base = self._arm.get_state().T_base_tcp[:3, 3]
        return p_base, sphere_centre_camera(self._camera, radius_m=self.radius_m)


@contextmanager
def capture_rig(
    lab: Any,
    *,
    radius_m: float,
    make_arm: Callable[[Any], Any] | None = None,
    make_camera: Callable[[Any], Any] | None = None,
) -> Iterator[CaptureRig]:
    """The lab's arm and camera connected for a capture (the camera streams in its own frame: identity
    extrinsics), disconnected on leaving. ``make_arm(lab)``/``make_camera(lab)`` replace the real devices."""
    if make_arm is None:
        from hardware.real.ur_rtde_arm import URRtdeArm

        def make_arm(lab):
            return URRtdeArm(lab.arm_config())

    if make_camera is None:
        from hardware.real.realsense import RealSenseCamera

        def make_camera(lab):
            return RealSenseCamera(lab.camera_config(np.eye(4)))  # points in the camera's own frame

    arm = make_arm(lab)
    camera = make_camera(lab)
    arm.connect()
    camera.connect()
    try:
        yield CaptureRig(arm, camera, radius_m=radius_m)
    finally:
        camera.disconnect()
        arm.disconnect()
