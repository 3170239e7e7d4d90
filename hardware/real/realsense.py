"""The RealSense D435i over ``pyrealsense2`` behind :class:`hardware.contracts.DepthCamera`, live or replayed.

The depth stream is deprojected by the SDK (``rs.pointcloud``) into the camera's optical frame (x right, y down,
z forward, metres) and moved to the robot base with the calibrated extrinsics ``T_base_camera``; the crop box,
when one is given, is the caller's (the application passes the one preprocessing path's box). Colour, where it
is used, is aligned to the depth image with ``rs.align`` so the image and the depth intrinsics describe the same
pixels. Real frames carry no labels.

Time: a frame is stamped with its own timestamp (the exposure, in librealsense's *global* time domain: the
camera's clock mapped to the host's wall clock), converted to this host's ``time.monotonic()``. A frame stamped
in the host's arrival time (``system_time``: the frame metadata is missing, usually the udev rules) is refused
unless ``require_global_time`` is off, since the adaptation's speed check needs the exposure time. A replayed
frame keeps its recorded intervals, shifted so that the first one falls at the moment of ``connect()``.

Recording and replay are pyrealsense2's own: ``record_file`` makes the pipeline write everything it streams
(``rs.config.enable_record_to_file``; this library version writes rosbag2 ``.db3``), ``playback_file`` streams a
recording instead of a device (``enable_device_from_file``), frame by frame unless ``playback_real_time``.
"""

from __future__ import annotations

import importlib
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from hardware.contracts import CameraIntrinsics, DepthFrame, Device, DeviceError, check_pose


@dataclass(frozen=True, kw_only=True)
class RealSenseConfig:
    T_base_camera: tuple[tuple[float, ...], ...]  # 4x4 extrinsic calibration (camera optical frame in base)
    crop_min_base: tuple[float, float, float] | None = None  # None: no crop here (the caller crops)
    crop_max_base: tuple[float, float, float] | None = None
    serial: str | None = None
    width: int = 424
    height: int = 240
    fps: int = 30
    timeout_ms: int = 200
    warmup_frames: int = 30  # dropped after start: auto-exposure settles over the first second
    with_rgb: bool = False
    require_global_time: bool = True
    reset_on_connect: bool = False  # hardware_reset() first (a camera left streaming by a crashed run)
    reset_timeout_s: float = 10.0
    record_file: str | None = None
    playback_file: str | None = None
    playback_real_time: bool = False

    def __post_init__(self) -> None:
        check_pose(np.asarray(self.T_base_camera, dtype=float), "T_base_camera")
        if (self.crop_min_base is None) != (self.crop_max_base is None):
            raise ValueError("crop_min_base/crop_max_base: give both or neither")
        if self.crop_min_base is not None and not all(
            a < b for a, b in zip(self.crop_min_base, self.crop_max_base, strict=True)
        ):
            raise ValueError("crop_min_base: must be below crop_max_base on every axis")
        if self.timeout_ms <= 0:
            raise ValueError(f"timeout_ms: expected > 0, got {self.timeout_ms}")
        if self.warmup_frames < 0:
            raise ValueError(f"warmup_frames: expected >= 0, got {self.warmup_frames}")
        if self.width <= 0 or self.height <= 0 or self.fps <= 0:
            raise ValueError(f"width/height/fps: expected > 0, got {self.width}x{self.height}@{self.fps}")
        if self.record_file and self.playback_file:
            raise ValueError("record_file/playback_file: a replayed stream is not recorded again")


def cloud_from_vertices(vertices: np.ndarray, T_base_camera: np.ndarray, crop=None) -> np.ndarray:
    """SDK vertices (N, 3) camera frame -> base-frame points (M, 3) float32, holes (z = 0) dropped, cropped to
    ``crop = (lo, hi)`` when given."""
    xyz = np.asarray(vertices, dtype=np.float32).reshape(-1, 3)
    xyz = xyz[xyz[:, 2] > 0]
    pts = xyz.astype(np.float64) @ T_base_camera[:3, :3].T + T_base_camera[:3, 3]
    if crop is not None:
        lo, hi = (np.asarray(b, dtype=np.float64) for b in crop)
        pts = pts[np.all((pts >= lo) & (pts <= hi), axis=1)]
    return pts.astype(np.float32)


class RealSenseCamera(Device):
    kind = "camera"

    def __init__(self, config: RealSenseConfig) -> None:
        self.config = config
        self._rs: Any = None
        self._pipeline: Any = None
        self._T = np.asarray(config.T_base_camera, dtype=float)
        self._intrinsics: CameraIntrinsics | None = None
        self._replay_offset_s: float | None = None
        self.last_timestamp_domain: str | None = None
        self.frames_delivered = 0
        self.info: dict[str, str] = {}

    @property
    def is_connected(self) -> bool:
        return self._pipeline is not None

    @property
    def is_playback(self) -> bool:
        return self.config.playback_file is not None

    def _lib(self):
        if self._rs is None:
            try:
                self._rs = importlib.import_module("pyrealsense2")
            except ImportError as exc:  # pragma: no cover - depends on the rig
                raise DeviceError("camera: pyrealsense2 is not installed") from exc
        return self._rs

    def _open(self) -> None:
        rs, c = self._lib(), self.config
        if c.playback_file is not None and not Path(c.playback_file).is_file():
            raise DeviceError(f"camera: no recording at {c.playback_file}")
        ctx = rs.context()
        if c.reset_on_connect and c.playback_file is None:
            self.hardware_reset(ctx)
        if c.playback_file is not None:
            self._connect_playback(rs, ctx)
            return
        cfg = rs.config()
        if c.serial:
            cfg.enable_device(c.serial)
        cfg.enable_stream(rs.stream.depth, c.width, c.height, rs.format.z16, c.fps)
        if c.with_rgb:
            cfg.enable_stream(rs.stream.color, c.width, c.height, rs.format.rgb8, c.fps)
        if c.record_file is not None:
            cfg.enable_record_to_file(str(c.record_file))
        pipeline = rs.pipeline(ctx)
        try:
            profile = pipeline.start(cfg)
        except RuntimeError as exc:
            raise DeviceError(f"camera: could not start camera {c.serial or '(any)'}: {exc}") from exc
        try:
            device = profile.get_device()
            self._enable_global_time(rs, device)
            self.info = _device_info(rs, device)
            self._set_intrinsics(profile.get_stream(rs.stream.depth).as_video_stream_profile())
            self._pointcloud = rs.pointcloud()
            self._align = rs.align(rs.stream.depth) if c.with_rgb else None
            self._pipeline = pipeline
            for _ in range(c.warmup_frames):
                self._wait()
        except BaseException:
            self._pipeline = None
            pipeline.stop()
            raise

    def _connect_playback(self, rs, ctx) -> None:
        """A recording played through its device's sensors into a syncer, with the playback's real-time mode
        set before the first frame (through a pipeline, a frame-by-frame replay drops frames at its start)."""
        c = self.config
        try:
            device = ctx.load_device(str(c.playback_file))
        except RuntimeError as exc:
            raise DeviceError(f"camera: could not open the recording {c.playback_file}: {exc}") from exc
        playback = device.as_playback()
        playback.set_real_time(bool(c.playback_real_time))
        wanted = {rs.stream.depth} | ({rs.stream.color} if c.with_rgb else set())
        sync = rs.syncer(8)
        started, depth_profile = [], None
        for sensor in device.query_sensors():
            profiles = [p for p in sensor.get_stream_profiles() if p.stream_type() in wanted]
            if not profiles:
                continue
            sensor.open(profiles)
            sensor.start(sync)
            started.append(sensor)
            for p in profiles:
                if p.stream_type() == rs.stream.depth:
                    depth_profile = p
        if depth_profile is None:
            for sensor in started:
                sensor.stop()
                sensor.close()
            raise DeviceError(f"camera: the recording {c.playback_file} has no depth stream")
        self.info = _device_info(rs, device)
        self._set_intrinsics(depth_profile.as_video_stream_profile())
        self._pointcloud = rs.pointcloud()
        self._align = rs.align(rs.stream.depth) if c.with_rgb else None
        self._playback = (device, playback, sync, started)
        self._pipeline = _PlaybackHandle(playback, sync, started)
        self._replay_offset_s = None

    def _set_intrinsics(self, vsp) -> None:
        intr = vsp.get_intrinsics()
        self._intrinsics = CameraIntrinsics(
            width=intr.width, height=intr.height, fx=intr.fx, fy=intr.fy, cx=intr.ppx, cy=intr.ppy
        )

    def _enable_global_time(self, rs, device) -> None:
        for sensor in device.query_sensors():
            if sensor.supports(rs.option.global_time_enabled):
                sensor.set_option(rs.option.global_time_enabled, 1.0)

    def hardware_reset(self, ctx=None) -> None:
        """Reset the camera (it drops off the USB bus and comes back) and wait until it enumerates again."""
        rs, serial = self._lib(), self.config.serial
        ctx = ctx or rs.context()
        devices = [d for d in ctx.query_devices() if not serial or _serial(rs, d) == serial]
        if not devices:
            raise DeviceError(f"camera: {serial or 'no RealSense'} not found to reset")
        serial = _serial(rs, devices[0])
        devices[0].hardware_reset()
        deadline = time.monotonic() + self.config.reset_timeout_s
        time.sleep(1.0)  # it first disappears
        while time.monotonic() < deadline:
            if any(_serial(rs, d) == serial for d in rs.context().query_devices()):
                return
            time.sleep(0.25)
        raise DeviceError(
            f"camera: {serial} did not come back within {self.config.reset_timeout_s:g} s of a reset"
        )

    def _close(self) -> None:
        try:
            self._pipeline.stop()  # also closes a recording's file
        finally:
            self._pipeline = None

    def _wait(self):
        if self.is_playback:
            return self._wait_playback()
        try:
            return self._pipeline.wait_for_frames(self.config.timeout_ms)
        except RuntimeError as exc:
            raise DeviceError(f"camera: no frame within {self.config.timeout_ms} ms ({exc})") from exc

    def _wait_playback(self):
        """A recording ends when the playback says it stopped, not at the first slow frame (a frame-by-frame
        replay on a busy machine may take longer than a live frame's timeout)."""
        rs, (_, playback, sync, _) = self._rs, self._playback
        deadline = time.monotonic() + max(5.0, self.config.timeout_ms / 1000.0)
        while True:
            ok, frames = sync.try_wait_for_frames(self.config.timeout_ms)
            if ok:
                return frames
            if playback.current_status() == rs.playback_status.stopped:
                raise DeviceError(f"camera: the recording {self.config.playback_file} has no more frames")
            if time.monotonic() > deadline:
                raise DeviceError(f"camera: the recording {self.config.playback_file} stalled")

    def get_frame(self) -> DepthFrame:
        self._require_connected()
        rs = self._rs
        t0 = time.perf_counter()
        frames = self._wait()
        if self._align is not None:
            # a frame set from the syncer may hold one stream only (the first of a pair, a dropped partner):
            # alignment needs both, so wait for a complete one within the timeout
            deadline = time.monotonic() + self.config.timeout_ms / 1000.0
            while not (frames.get_depth_frame() and frames.get_color_frame()):
                if time.monotonic() > deadline:
                    raise DeviceError(f"camera: no depth and colour pair within {self.config.timeout_ms} ms")
                frames = self._wait()
            frames = self._align.process(frames)
        depth = frames.get_depth_frame()
        if not depth:
            raise DeviceError("camera: a frame set without a depth frame")
        stamp_s = self._stamp(rs, depth)
        xyz = np.asanyarray(self._pointcloud.calculate(depth).get_vertices()).view(np.float32).reshape(-1, 3)
        crop = None
        if self.config.crop_min_base is not None:
            crop = (self.config.crop_min_base, self.config.crop_max_base)
        pts = cloud_from_vertices(xyz, self._T, crop)
        depth_m = np.asanyarray(depth.get_data()).astype(np.float32) * float(depth.get_units())
        rgb = None
        if self._align is not None:
            color = frames.get_color_frame()
            if not color:
                raise DeviceError("camera: a frame set without its colour frame")
            rgb = np.array(np.asanyarray(color.get_data()), dtype=np.uint8)
        self.frames_delivered += 1
        return DepthFrame(
            timestamp_s=stamp_s,
            points_base=pts,
            T_base_camera=self._T,
            intrinsics=self._intrinsics,
            labels=None,
            rgb=rgb,
            depth_m=depth_m,
            timings_ms={
                "cloud_ms": 1e3 * (time.perf_counter() - t0),
                "age_ms": 1e3 * (time.monotonic() - stamp_s),  # exposure to here
            },
        )

    def _stamp(self, rs, frame) -> float:
        """The frame's own time on this host's monotonic clock (see the module docstring)."""
        domain = frame.get_frame_timestamp_domain()
        self.last_timestamp_domain = str(domain).rsplit(".", 1)[-1]
        t_frame_s = float(frame.get_timestamp()) / 1000.0
        if self.is_playback or domain == rs.timestamp_domain.hardware_clock:
            if domain == rs.timestamp_domain.hardware_clock and self.config.require_global_time:
                raise DeviceError("camera: frames carry the camera's hardware clock; enable global time")
            if self._replay_offset_s is None:  # keep the intervals, start at now
                self._replay_offset_s = time.monotonic() - t_frame_s
            return t_frame_s + self._replay_offset_s
        if domain == rs.timestamp_domain.system_time and self.config.require_global_time:
            raise DeviceError(
                "camera: frames are stamped with the host's arrival time, not the exposure (no frame metadata: "
                "install librealsense's udev rules, see the README's rig section)"
            )
        # global_time (and system_time) are the host's wall clock in ms: moved to the monotonic clock
        return t_frame_s - (time.time() - time.monotonic())


class _PlaybackHandle:
    """What disconnect() stops for a replay: the recording's started sensors. A frame-by-frame playback blocks
    until its frames are taken, so stopping it mid-file could wait forever: it is switched to real time and
    the syncer drained first (measured: stopping a paused playback hangs; this does not)."""

    def __init__(self, playback, sync, sensors) -> None:
        self.playback, self.sync, self.sensors = playback, sync, sensors

    def stop(self) -> None:
        self.playback.set_real_time(True)
        while self.sync.try_wait_for_frames(50)[0]:
            pass
        for sensor in self.sensors:
            sensor.stop()
            sensor.close()


def _serial(rs, device) -> str:
    return device.get_info(rs.camera_info.serial_number)


def _device_info(rs, device) -> dict[str, str]:
    out = {}
    for key in ("name", "serial_number", "firmware_version", "usb_type_descriptor", "product_line"):
        info = getattr(rs.camera_info, key, None)
        if info is not None and device.supports(info):
            out[key] = str(device.get_info(info))
    return out


def list_devices() -> list[dict[str, str]]:
    """Every RealSense this host sees (name, serial, firmware, USB type): for ``studyapp hardware check``."""
    rs = importlib.import_module("pyrealsense2")
    return [_device_info(rs, d) for d in rs.context().query_devices()]
