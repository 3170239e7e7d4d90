"""The RealSense D435i over ``pyrealsense2`` behind :class:`hardware.contracts.DepthCamera`.

The depth stream is deprojected by the SDK (``rs.pointcloud``) into the camera's optical frame (x right, y down,
z forward, metres), moved to the robot base with the calibrated extrinsics ``T_base_camera`` and cropped to the
protocol's box. Real frames carry no labels.
"""

from __future__ import annotations

import importlib
import time
from dataclasses import dataclass

import numpy as np

from hardware.contracts import CameraIntrinsics, DepthFrame, DeviceError, DeviceNotConnectedError, check_pose


@dataclass(frozen=True, kw_only=True)
class RealSenseConfig:
    T_base_camera: tuple[tuple[float, ...], ...]  # 4x4 hand-eye calibration, row-major
    crop_min_base: tuple[float, float, float]
    crop_max_base: tuple[float, float, float]
    serial: str | None = None
    width: int = 424
    height: int = 240
    fps: int = 30
    timeout_ms: int = 200
    with_rgb: bool = False

    def __post_init__(self) -> None:
        check_pose(np.asarray(self.T_base_camera, dtype=float), "T_base_camera")
        if not all(a < b for a, b in zip(self.crop_min_base, self.crop_max_base, strict=True)):
            raise ValueError("crop_min_base: must be below crop_max_base on every axis")
        if self.timeout_ms <= 0:
            raise ValueError(f"timeout_ms: expected > 0, got {self.timeout_ms}")


class RealSenseCamera:
    def __init__(self, config: RealSenseConfig) -> None:
        self.config = config
        self._rs = None
        self._pipeline = None
        self._T = np.asarray(config.T_base_camera, dtype=float)

    @property
    def is_connected(self) -> bool:
        return self._pipeline is not None

    def connect(self) -> None:
        if self._pipeline is not None:
            return
        try:
            rs = importlib.import_module("pyrealsense2")
        except ImportError as exc:  # pragma: no cover - depends on the rig
            raise DeviceError("camera: pyrealsense2 is not installed") from exc
        c = self.config
        cfg = rs.config()
        if c.serial:
            cfg.enable_device(c.serial)
        cfg.enable_stream(rs.stream.depth, c.width, c.height, rs.format.z16, c.fps)
        if c.with_rgb:
            cfg.enable_stream(rs.stream.color, c.width, c.height, rs.format.rgb8, c.fps)
        pipeline = rs.pipeline()
        profile = pipeline.start(cfg)
        intr = profile.get_stream(rs.stream.depth).as_video_stream_profile().get_intrinsics()
        self._intrinsics = CameraIntrinsics(width=intr.width, height=intr.height, fx=intr.fx, fy=intr.fy,
                                            cx=intr.ppx, cy=intr.ppy)  # fmt: skip
        self._pointcloud = rs.pointcloud()
        self._rs, self._pipeline = rs, pipeline

    def disconnect(self) -> None:
        if self._pipeline is not None:
            try:
                self._pipeline.stop()
            finally:
                self._pipeline = None

    def get_frame(self) -> DepthFrame:
        if self._pipeline is None:
            raise DeviceNotConnectedError("camera: not connected")
        t0 = time.perf_counter()
        try:
            frames = self._pipeline.wait_for_frames(self.config.timeout_ms)
        except RuntimeError as exc:
            raise DeviceError(f"camera: no frame within {self.config.timeout_ms} ms") from exc
        stamp = time.monotonic()
        depth = frames.get_depth_frame()
        points = self._pointcloud.calculate(depth)
        xyz = np.asanyarray(points.get_vertices()).view(np.float32).reshape(-1, 3)
        xyz = xyz[xyz[:, 2] > 0]
        pts = xyz.astype(np.float64) @ self._T[:3, :3].T + self._T[:3, 3]
        lo, hi = np.asarray(self.config.crop_min_base), np.asarray(self.config.crop_max_base)
        pts = pts[np.all((pts >= lo) & (pts <= hi), axis=1)].astype(np.float32)
        depth_m = np.asarray(depth.get_data(), dtype=np.float32) * float(depth.get_units())
        rgb = None
        if self.config.with_rgb:
            rgb = np.asarray(frames.get_color_frame().get_data(), dtype=np.uint8)
        return DepthFrame(
            timestamp_s=stamp,
            points_base=pts,
            T_base_camera=self._T,
            intrinsics=self._intrinsics,
            labels=None,
            rgb=rgb,
            depth_m=depth_m,
            timings_ms={"cloud_ms": 1e3 * (time.perf_counter() - t0)},
        )
