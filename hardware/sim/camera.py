"""The simulated depth camera: pybullet's ER_TINY_RENDERER, unprojected to a point cloud in the robot base frame,
cropped to the protocol's box, with optional D435-like noise and holes; segmentation kept as ground-truth labels.

Placement follows the rig: above and in front of the seated participant, looking down at the dressing arm.
The D435's depth stream has ~58 degrees vertical field of view; its depth RMS error grows with distance
squared (about 2 % at 2 m in Intel's datasheet), modelled as sigma = ``noise_sigma_at_1m_m`` * z^2.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from hardware.contracts import (
    LABEL_NONE,
    CameraIntrinsics,
    DepthFrame,
    Device,
)
from hardware.sim.geometry import normalize

PIXEL_OFFSET_U = 0.0
PIXEL_OFFSET_V = 1.0


@dataclass(frozen=True, kw_only=True)
class CropBox:
    """Axis-aligned box in the robot base frame, metres."""

    # default: the dressing arm's whole workspace (every posture and motion of the four body models, the
    # arm's 45 degree joint ranges and the mount jitter), the hand-side half of the torso and the gripper
    min_base: tuple[float, float, float] = (0.05, -0.30, -0.35)
    max_base: tuple[float, float, float] = (1.00, 0.80, 0.70)

    def __post_init__(self) -> None:
        lo, hi = np.asarray(self.min_base, float), np.asarray(self.max_base, float)
        if lo.shape != (3,) or hi.shape != (3,):
            raise ValueError("min_base/max_base: expected 3 numbers each")
        if np.any(lo >= hi):
            raise ValueError(
                f"min_base: must be below max_base on every axis, got {self.min_base} / {self.max_base}"
            )

    def contains(self, points: np.ndarray) -> np.ndarray:
        lo, hi = np.asarray(self.min_base), np.asarray(self.max_base)
        return np.all((points >= lo) & (points <= hi), axis=1)


@dataclass(frozen=True, kw_only=True)
class CameraConfig:
    width: int = 160
    height: int = 120
    vertical_fov_deg: float = 58.0
    near_m: float = 0.15
    far_m: float = 2.5
    eye_base: tuple[float, float, float] = (1.30, 0.25, 0.95)
    target_base: tuple[float, float, float] = (0.55, 0.30, 0.05)
    up_base: tuple[float, float, float] = (0.0, 0.0, 1.0)
    crop: CropBox = field(default_factory=CropBox)
    noise: bool = False
    noise_sigma_at_1m_m: float = 0.005
    dropout_fraction: float = 0.02  # random holes
    edge_dropout_m: float = (
        0.03  # depth jumps larger than this lose their pixels half the time (flying pixels)
    )
    with_rgb: bool = True
    with_labels: bool = True

    def __post_init__(self) -> None:
        if not (16 <= self.width <= 1920 and 12 <= self.height <= 1080):
            raise ValueError(f"width/height: expected 16..1920 x 12..1080, got {self.width}x{self.height}")
        if not (10.0 <= self.vertical_fov_deg <= 120.0):
            raise ValueError(f"vertical_fov_deg: expected 10..120, got {self.vertical_fov_deg}")
        if not (0 < self.near_m < self.far_m):
            raise ValueError(f"near_m/far_m: expected 0 < near < far, got {self.near_m}, {self.far_m}")
        if not (0.0 <= self.dropout_fraction < 1.0):
            raise ValueError(f"dropout_fraction: expected [0, 1), got {self.dropout_fraction}")
        if self.noise_sigma_at_1m_m < 0:
            raise ValueError(f"noise_sigma_at_1m_m: expected >= 0, got {self.noise_sigma_at_1m_m}")

    def intrinsics(self) -> CameraIntrinsics:
        """OpenCV convention (pixel (i, j) sees x = (i - cx) / fx * z), matched to the renderer's sampling."""
        fy = 0.5 * self.height / math.tan(math.radians(self.vertical_fov_deg) / 2)
        return CameraIntrinsics(
            width=self.width, height=self.height, fx=fy, fy=fy,
            cx=0.5 * self.width - PIXEL_OFFSET_U, cy=0.5 * self.height - PIXEL_OFFSET_V,
        )  # fmt: skip

    def T_base_camera(self) -> np.ndarray:
        """Camera optical frame (OpenCV: x right, y down, z forward) in the base frame."""
        eye = np.asarray(self.eye_base, float)
        z = normalize(np.asarray(self.target_base, float) - eye)
        x = normalize(np.cross(z, np.asarray(self.up_base, float)))
        y = np.cross(z, x)
        T = np.eye(4)
        T[:3, :3] = np.column_stack([x, y, z])
        T[:3, 3] = eye
        return T

    def gl_matrices(self) -> tuple[list[float], list[float]]:
        """pybullet view and projection matrices (column-major lists)."""
        import pybullet as p

        view = p.computeViewMatrix(list(self.eye_base), list(self.target_base), list(self.up_base))
        proj = p.computeProjectionMatrixFOV(
            self.vertical_fov_deg, self.width / self.height, self.near_m, self.far_m
        )
        return list(view), list(proj)


def depth_buffer_to_metric(depth_buffer: np.ndarray, cfg: CameraConfig) -> np.ndarray:
    """OpenGL depth buffer (H, W) in [0, 1] -> metric depth along the optical axis (H, W), 0 where no return."""
    n, f = cfg.near_m, cfg.far_m
    z = f * n / (f - (f - n) * depth_buffer)
    return np.where(depth_buffer >= 1.0 - 1e-7, 0.0, z).astype(np.float32)


def pixel_rays(cfg: CameraConfig) -> np.ndarray:
    """(H, W, 3) camera-frame rays with unit z: a pixel at depth z sees the point ``z * ray``."""
    K = cfg.intrinsics()
    u = np.arange(cfg.width, dtype=np.float64)
    v = np.arange(cfg.height, dtype=np.float64)
    rays = np.empty((cfg.height, cfg.width, 3))
    rays[..., 0] = ((u - K.cx) / K.fx)[None, :]
    rays[..., 1] = ((v - K.cy) / K.fy)[:, None]
    rays[..., 2] = 1.0
    return rays


def depth_buffer_to_camera_points(
    depth_buffer: np.ndarray, cfg: CameraConfig
) -> tuple[np.ndarray, np.ndarray]:
    """OpenGL depth buffer (H, W) -> metric depth (H, W) (0: no return) and camera-frame points (H, W, 3)."""
    z = depth_buffer_to_metric(depth_buffer, cfg)
    return z, pixel_rays(cfg) * z[..., None]


def crop_depth_window(
    rays_base: np.ndarray, origin_base: np.ndarray, crop: CropBox, margin: float = 1e-6
) -> tuple[np.ndarray, np.ndarray]:
    """Per ray (N, 3) from ``origin_base``, the depths z (along the optical axis: the point is origin + z ray)
    at which it is inside the crop box, (z_lo (N,), z_hi (N,)), empty (z_lo > z_hi) where it misses the box.
    Widened by ``margin`` (relative and absolute) so that rounding never drops a point the box's own test
    keeps: it preselects the pixels worth unprojecting."""
    lo, hi = np.asarray(crop.min_base, float), np.asarray(crop.max_base, float)
    o = np.asarray(origin_base, float)
    with np.errstate(divide="ignore", invalid="ignore"):
        t1, t2 = (lo - o) / rays_base, (hi - o) / rays_base
    parallel = rays_base == 0.0  # such a ray is inside the slab everywhere or nowhere
    inside = (lo <= o) & (o <= hi)
    near = np.where(parallel, np.where(inside, -np.inf, np.inf), np.minimum(t1, t2))
    far = np.where(parallel, np.where(inside, np.inf, -np.inf), np.maximum(t1, t2))
    z_lo, z_hi = near.max(axis=1), far.min(axis=1)
    widen_lo = margin * (1.0 + np.minimum(np.abs(z_lo), 1e6))  # (finite: a ray that misses stays empty)
    widen_hi = margin * (1.0 + np.minimum(np.abs(z_hi), 1e6))
    return z_lo - widen_lo, z_hi + widen_hi


class SimDepthCamera(Device):
    """The :class:`hardware.contracts.DepthCamera` of the simulated rig.

    ``render`` is the world's callback: it brings the visuals up to date and returns pybullet's
    ``getCameraImage`` tuple; ``label_of`` maps segmentation ids to ``LABEL_*`` codes (an int8 lookup).
    """

    kind = "camera"

    def __init__(
        self,
        config: CameraConfig,
        render: Callable[[SimDepthCamera], tuple],
        clock: Callable[[], float],
        label_lut: Callable[[], np.ndarray],
    ) -> None:
        self.config = config
        self._render = render
        self._clock = clock
        self._label_lut = label_lut
        self._connected = False
        self._rng = np.random.default_rng(0)
        self._T_base_camera = config.T_base_camera()
        self._intrinsics = config.intrinsics()
        self._gl: tuple[list[float], list[float]] | None = None
        # the base-frame direction of every pixel's ray, computed once: a point is origin + z * ray
        self._rays_base = (pixel_rays(config) @ self._T_base_camera[:3, :3].T).astype(np.float64)
        self._rays_flat = self._rays_base.reshape(-1, 3)
        # and the depths at which each ray is inside the crop box: only those pixels are unprojected
        self._z_window = crop_depth_window(self._rays_flat, self._T_base_camera[:3, 3], config.crop)

    def gl_matrices(self) -> tuple[list[float], list[float]]:
        if self._gl is None:
            self._gl = self.config.gl_matrices()
        return self._gl

    def reseed(self, seed: int) -> None:
        self._rng = np.random.default_rng(seed)

    @property
    def is_connected(self) -> bool:
        return self._connected

    def _open(self) -> None:
        self._connected = True

    def _close(self) -> None:
        self._connected = False

    def get_frame(self) -> DepthFrame:
        self._require_connected()
        cfg = self.config
        t0 = time.perf_counter()
        img = self._render(self)
        t1 = time.perf_counter()
        h, w = cfg.height, cfg.width
        depth_buf = np.asarray(img[3], dtype=np.float64).reshape(h, w)
        depth_m = depth_buffer_to_metric(depth_buf, cfg)
        valid = depth_m > 0
        if cfg.noise:
            valid &= self._holes(depth_m)
            sigma = cfg.noise_sigma_at_1m_m * depth_m.astype(np.float64) ** 2
            noisy = depth_m + self._rng.standard_normal(depth_m.shape) * sigma  # along the viewing ray
            depth_m = np.where(valid, noisy, 0.0).astype(np.float32)
        # Unproject only the pixels whose depth lies in their ray's window through the crop box (a slightly
        # widened one), then apply the box's own test to those: the same points, in the same pixel order.
        z = depth_m.reshape(-1)
        z_lo, z_hi = self._z_window
        pix = np.flatnonzero(valid.reshape(-1) & (z >= z_lo) & (z <= z_hi))
        pts_base = self._rays_flat[pix] * z[pix, None].astype(np.float64) + self._T_base_camera[:3, 3]
        keep = cfg.crop.contains(pts_base)
        pts_base = pts_base[keep].astype(np.float32)
        labels = None
        if cfg.with_labels:
            seg = np.asarray(img[4], dtype=np.int64).reshape(-1)[pix[keep]]
            lut = self._label_lut()
            idx = np.where((seg >= 0) & (seg < lut.shape[0]), seg, -1)
            labels = np.where(idx >= 0, lut[np.clip(idx, 0, None)], LABEL_NONE).astype(np.uint8)
        rgb = None
        if cfg.with_rgb:
            rgb = np.asarray(img[2], dtype=np.uint8).reshape(h, w, 4)[..., :3].copy()
        t2 = time.perf_counter()
        return DepthFrame(
            timestamp_s=self._clock(),
            points_base=pts_base,
            T_base_camera=self._T_base_camera,
            intrinsics=self._intrinsics,
            labels=labels,
            rgb=rgb,
            depth_m=depth_m,
            timings_ms={"render_ms": 1e3 * (t1 - t0), "cloud_ms": 1e3 * (t2 - t1)},
        )

    def _holes(self, depth_m: np.ndarray) -> np.ndarray:
        cfg = self.config
        keep = self._rng.random(depth_m.shape) >= cfg.dropout_fraction
        if cfg.edge_dropout_m > 0:
            jump = np.zeros(depth_m.shape, dtype=bool)
            dz_x = np.abs(np.diff(depth_m, axis=1)) > cfg.edge_dropout_m
            dz_y = np.abs(np.diff(depth_m, axis=0)) > cfg.edge_dropout_m
            jump[:, 1:] |= dz_x
            jump[:, :-1] |= dz_x
            jump[1:, :] |= dz_y
            jump[:-1, :] |= dz_y
            keep &= ~(jump & (self._rng.random(depth_m.shape) < 0.5))
        return keep
