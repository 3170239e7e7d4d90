"""The D435i adapter: a real pyrealsense2 recording of a synthetic scene (rs.software_device -> rs.recorder, rosbag2
.db3) replayed through the adapter's own playback path, checking geometry, intrinsics, colour alignment and
timestamps; and the live path over a pyrealsense2 double (frame timeouts, warm-up, arrival-time stamps refused,
hardware reset).
"""

from __future__ import annotations

import sys
import time
import types

import numpy as np
import pytest
from conformance import check_depth_camera

from hardware.contracts import DeviceError
from hardware.real.realsense import RealSenseCamera, RealSenseConfig

rs = pytest.importorskip("pyrealsense2")

from synthetic_scene import (  # noqa: E402
    CAM_HEIGHT_M,
    FX,
    STAMPS_MS,
    T_BASE_CAMERA,
    H,
    W,
    expected_points_base,
    record_synthetic,
)


def _sorted(p: np.ndarray) -> np.ndarray:
    return p[np.lexsort(np.round(p, 4).T)]


def _replay(path, **kw) -> RealSenseCamera:
    return RealSenseCamera(RealSenseConfig(T_base_camera=tuple(map(tuple, T_BASE_CAMERA)), playback_file=str(path),
                                           **kw))  # fmt: skip


def test_recorded_scene_replays_with_its_geometry_and_exposure_times(tmp_path) -> None:
    path = tmp_path / "scene.db3"
    record_synthetic(path, with_color=False)
    cam = _replay(path)
    t_connect = time.monotonic()
    frame = check_depth_camera(cam)  # the contract, on a replayed stream
    frames = [frame]
    with pytest.raises(DeviceError, match="no more frames"):
        while True:
            frames.append(cam.get_frame())
    cam.disconnect()
    assert len(frames) == len(STAMPS_MS)
    assert frame.intrinsics.width == W and frame.intrinsics.fx == pytest.approx(FX)
    assert cam.last_timestamp_domain == "global_time"
    # geometry: the table at z = 0 and the box top at z = 0.2 in the base frame, every pixel where it belongs
    np.testing.assert_allclose(_sorted(frame.points_base), _sorted(expected_points_base()), atol=2e-6)
    z = frame.points_base[:, 2]
    assert np.sum(np.abs(z - 0.2) < 1e-6) == 10 * 20 and np.sum(np.abs(z) < 1e-6) == W * H - 200 - 1
    # time: the frames' own stamps, intervals as recorded (the dropped frame shows as a 67 ms gap), not arrival
    t = np.array([f.timestamp_s for f in frames])
    np.testing.assert_allclose(np.diff(t), np.diff(STAMPS_MS) / 1000.0, atol=1e-6)
    assert abs(t[0] - t_connect) < 1.0


def test_replay_crops_to_the_box_given(tmp_path) -> None:
    path = tmp_path / "scene.db3"
    record_synthetic(path, with_color=False)
    cam = _replay(path, crop_min_base=(-1.0, -1.0, 0.1), crop_max_base=(2.0, 1.0, 0.5))
    cam.connect()
    frame = cam.get_frame()
    cam.disconnect()
    assert frame.points_base.shape == (200, 3) and np.allclose(frame.points_base[:, 2], 0.2, atol=1e-6)


def test_colour_is_aligned_to_depth(tmp_path) -> None:
    path = tmp_path / "scene_rgb.db3"
    # a pair is matched by the syncer from both sensors' threads; 30 of them played over 1 s, so one surely pairs
    # on a busy host (written unpaced they played in ~30 ms, and with four jobs on two cores none paired)
    record_synthetic(
        path, with_color=True, stamps_ms=[STAMPS_MS[0] + k * 1000.0 / 30 for k in range(30)], real_time=True
    )
    cam = _replay(path, with_rgb=True, playback_real_time=True)  # as the replay backend plays it
    cam.connect()
    frame = cam.get_frame()
    cam.disconnect()
    # the colour stream is 128x96 at fx = 100; aligned to depth it is the depth image's 64x48 pixels
    assert frame.rgb.shape == (H, W, 3) and (frame.intrinsics.width, frame.intrinsics.height) == (W, H)
    assert tuple(frame.rgb[H // 2, 2]) == (255, 0, 0) and tuple(frame.rgb[H // 2, W - 3]) == (0, 0, 255)


def test_a_missing_recording_is_a_device_error(tmp_path) -> None:
    with pytest.raises(DeviceError, match="no recording"):
        _replay(tmp_path / "none.db3").connect()


# ------------------------------------------------------------------ the live path over a pyrealsense2 double
class _Domain:
    global_time, system_time, hardware_clock = (
        "timestamp_domain.global_time",
        "timestamp_domain.system_time",
        "hw",
    )


def _install_live_double(monkeypatch, *, domain=_Domain.global_time, stall_after: int | None = None):
    """The calls the live path makes, with pyrealsense2's documented behaviour: wait_for_frames raises
    RuntimeError("Frame didn't arrive within N") on a timeout; timestamps are ms in the frame's domain."""
    log = {"waited": 0, "reset": 0, "global_time_enabled": None, "recorded_to": None}
    real = sys.modules["pyrealsense2"]
    vertex = np.zeros((H * W, 3), np.float32)
    vertex[:, 2] = 1.0

    class Frame:
        def __init__(self, n):
            self.n = n

        def __bool__(self):
            return True

        def get_timestamp(self):
            return time.time() * 1000.0 - 20.0  # exposed 20 ms ago

        def get_frame_timestamp_domain(self):
            return domain

        def get_data(self):
            return np.full((H, W), 1000, np.uint16)

        def get_units(self):
            return 0.001

    class FrameSet:
        def __init__(self, n):
            self.n = n

        def get_depth_frame(self):
            return Frame(self.n)

    class Pipeline:
        def __init__(self, ctx=None):
            pass

        def start(self, cfg):
            intr = types.SimpleNamespace(width=W, height=H, fx=FX, fy=FX, ppx=W / 2, ppy=H / 2)
            vsp = types.SimpleNamespace(get_intrinsics=lambda: intr)
            return types.SimpleNamespace(
                get_device=lambda: Device(),
                get_stream=lambda s: types.SimpleNamespace(as_video_stream_profile=lambda: vsp),
            )

        def wait_for_frames(self, timeout_ms):
            log["waited"] += 1
            if stall_after is not None and log["waited"] > stall_after:
                raise RuntimeError(f"Frame didn't arrive within {timeout_ms}")
            return FrameSet(log["waited"])

        def stop(self):
            pass

    class Sensor:
        def supports(self, option):
            return option == "global_time_enabled"

        def set_option(self, option, value):
            log["global_time_enabled"] = value

    class Device:
        def query_sensors(self):
            return [Sensor()]

        def supports(self, info):
            return True

        def get_info(self, info):
            return "000000000042" if info == "serial_number" else "x"

        def hardware_reset(self):
            log["reset"] += 1

    class Config:
        def enable_device(self, serial):
            log["serial"] = serial

        def enable_stream(self, *a):
            pass

        def enable_record_to_file(self, path):
            log["recorded_to"] = path

    double = types.SimpleNamespace(
        context=lambda: types.SimpleNamespace(query_devices=lambda: [Device()]),
        config=Config,
        pipeline=Pipeline,
        pointcloud=lambda: types.SimpleNamespace(
            calculate=lambda d: types.SimpleNamespace(get_vertices=lambda: vertex)
        ),
        align=real.align,
        stream=types.SimpleNamespace(depth="depth", color="color"),
        format=types.SimpleNamespace(z16="z16", rgb8="rgb8"),
        option=types.SimpleNamespace(global_time_enabled="global_time_enabled"),
        camera_info=types.SimpleNamespace(
            serial_number="serial_number", name="name", firmware_version="fw", usb_type_descriptor="usb",
            product_line="pl",
        ),
        timestamp_domain=_Domain,
    )  # fmt: skip
    monkeypatch.setitem(sys.modules, "pyrealsense2", double)
    return log


def _live(**kw) -> RealSenseCamera:
    return RealSenseCamera(RealSenseConfig(T_base_camera=tuple(map(tuple, T_BASE_CAMERA)), serial="000000000042",
                                           **kw))  # fmt: skip


def test_live_frames_are_stamped_at_exposure_after_warm_up(monkeypatch, tmp_path) -> None:
    log = _install_live_double(monkeypatch)
    cam = _live(warmup_frames=5, record_file=str(tmp_path / "session.db3"))
    before = time.monotonic()
    frame = check_depth_camera(cam)
    assert log["waited"] == 5 + 1 and log["global_time_enabled"] == 1.0  # warm-up frames dropped
    assert log["recorded_to"] == str(tmp_path / "session.db3")
    # the exposure (20 ms before the frame was handed over), on the monotonic clock
    assert before - 0.03 < frame.timestamp_s < time.monotonic() - 0.015
    assert frame.timings_ms["age_ms"] >= 19.0
    np.testing.assert_allclose(frame.points_base[:, 2], CAM_HEIGHT_M - 1.0, atol=1e-6)


def test_a_frame_timeout_is_a_device_fault(monkeypatch) -> None:
    _install_live_double(monkeypatch, stall_after=3)
    cam = _live(warmup_frames=2)
    cam.connect()
    cam.get_frame()
    with pytest.raises(DeviceError, match="no frame within 200 ms"):
        cam.get_frame()


def test_arrival_time_stamps_are_refused_unless_allowed(monkeypatch) -> None:
    _install_live_double(monkeypatch, domain=_Domain.system_time)
    cam = _live(warmup_frames=0)
    cam.connect()
    with pytest.raises(DeviceError, match="arrival time"):
        cam.get_frame()
    cam = _live(warmup_frames=0, require_global_time=False)
    cam.connect()
    assert cam.get_frame().timestamp_s > 0


def test_hardware_reset_on_connect(monkeypatch) -> None:
    log = _install_live_double(monkeypatch)
    monkeypatch.setattr(time, "sleep", lambda s: None)
    cam = _live(warmup_frames=0, reset_on_connect=True)
    cam.connect()
    assert log["reset"] == 1 and cam.info["serial_number"] == "000000000042"
