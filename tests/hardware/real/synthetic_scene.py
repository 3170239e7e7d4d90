"""A known scene recorded with pyrealsense2 itself (rs.software_device -> rs.recorder, a rosbag2 .db3): a table at
the base's z = 0 and a 0.2 m box, seen from 1.2 m straight above. Used by the camera and rig tests."""

from __future__ import annotations

import time

import numpy as np
import pyrealsense2 as rs

W, H, FX = 64, 48, 50.0
CAM_HEIGHT_M = 1.2
T_BASE_CAMERA = np.array(  # 1.2 m above the base origin's table, looking straight down (OpenCV optical frame)
    [[1.0, 0.0, 0.0, 0.5], [0.0, -1.0, 0.0, 0.0], [0.0, 0.0, -1.0, CAM_HEIGHT_M], [0.0, 0.0, 0.0, 1.0]]
)
BOX = (slice(10, 20), slice(10, 30))  # rows, columns of a 0.2 m tall box on the table
T0_MS = 1.7e12  # global time: the host's wall clock in ms
STAMPS_MS = [T0_MS + k * 1000.0 / 30 for k in (0, 1, 2, 3, 5, 6, 7, 8)]  # frame 4 was dropped


def _stream(kind, fmt, bpp, w, h, uid, fx):
    intr = rs.intrinsics()
    intr.width, intr.height, intr.ppx, intr.ppy, intr.fx, intr.fy = w, h, w / 2, h / 2, fx, fx
    intr.model, intr.coeffs = rs.distortion.none, [0.0] * 5
    vs = rs.video_stream()
    vs.type, vs.index, vs.uid, vs.width, vs.height, vs.fps, vs.bpp, vs.fmt = kind, 0, uid, w, h, 30, bpp, fmt
    vs.intrinsics = intr
    return vs


def scene_depth_mm() -> np.ndarray:
    d = np.full((H, W), int(CAM_HEIGHT_M * 1000), np.uint16)
    d[BOX] = int((CAM_HEIGHT_M - 0.2) * 1000)
    d[0, 0] = 0  # a hole
    return d


def record_synthetic(path, *, with_color: bool, stamps_ms=None, real_time: bool = False) -> None:
    """A real pyrealsense2 recording of the known scene: depth (and a colour stream at twice the resolution,
    left half red, right half blue), global-time stamps STAMPS_MS. The recorder times the file by when frames
    arrive, not by their stamps: ``real_time`` writes each frame after its stamp's gap to the previous one, so
    a real-time playback lasts as long as the stamps say (written at full speed, 30 frames at 30 fps play in
    ~30 ms, too short for a busy host's syncer to pair one)."""
    dev = rs.software_device()
    depth_sensor = dev.add_sensor("Stereo Module")
    dp = depth_sensor.add_video_stream(_stream(rs.stream.depth, rs.format.z16, 2, W, H, 0, FX), True)
    depth_sensor.add_read_only_option(rs.option.depth_units, 0.001)
    sensors = [(depth_sensor, dp)]
    if with_color:
        color_sensor = dev.add_sensor("RGB Camera")
        cp = color_sensor.add_video_stream(
            _stream(rs.stream.color, rs.format.rgb8, 3, 2 * W, 2 * H, 1, 2 * FX), True
        )
        ext = rs.extrinsics()
        ext.rotation, ext.translation = [1, 0, 0, 0, 1, 0, 0, 0, 1], [0.0, 0.0, 0.0]
        dp.register_extrinsics_to(cp, ext)
        sensors.append((color_sensor, cp))
    dev.register_info(rs.camera_info.name, "synthetic D435i")
    dev.register_info(rs.camera_info.serial_number, "000000000001")
    recorder = rs.recorder(str(path), dev)
    sync = rs.syncer()
    for s, p in sensors:
        s.open(p)
        s.start(sync)
    color = np.zeros((2 * H, 2 * W, 3), np.uint8)
    color[:, :W] = (255, 0, 0)
    color[:, W:] = (0, 0, 255)
    stamps = STAMPS_MS if stamps_ms is None else stamps_ms
    for n, t_ms in enumerate(stamps):
        if real_time and n:
            time.sleep((t_ms - stamps[n - 1]) / 1000.0)
        for s, p in sensors:
            img = scene_depth_mm() if s is depth_sensor else color
            f = rs.software_video_frame()
            f.pixels, f.bpp = img, img.itemsize * (1 if img.ndim == 2 else 3)
            f.stride = f.bpp * img.shape[1]
            f.timestamp, f.domain, f.frame_number = t_ms, rs.timestamp_domain.global_time, n
            f.profile = p.as_video_stream_profile()
            s.on_video_frame(f)
        sync.wait_for_frames(1000)
    for s, _ in sensors:
        s.stop()
        s.close()
    del recorder  # the file is complete once the recorder is gone


def expected_points_base() -> np.ndarray:
    """The scene deprojected by hand (pinhole, integer pixel coordinates as the SDK does), in the base frame."""
    d = scene_depth_mm().astype(np.float64) / 1000.0
    v, u = np.mgrid[0:H, 0:W]
    cam = np.stack([(u - W / 2) / FX * d, (v - H / 2) / FX * d, d], axis=-1).reshape(-1, 3)
    cam = cam[cam[:, 2] > 0]
    return cam @ T_BASE_CAMERA[:3, :3].T + T_BASE_CAMERA[:3, 3]
