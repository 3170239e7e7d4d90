"""The one observation preprocessing path (crop box, farthest-point sampling, normalisation, pose vector),
shared by demonstration recording, training and run time so that the three can never drift apart.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import numpy as np

# Action / pose vector layout: position (3, metres, robot base frame) then the continuous 6-D rotation
# representation of Zhou et al. (CVPR 2019): the first two columns of R, column-major.
POSE_DIM = 9


@dataclass(frozen=True, kw_only=True)
class PreprocessConfig:
    """How a raw cloud in the robot base frame becomes the network's (N, 3) input.

    The crop box is axis-aligned in the robot base frame. Points are normalised by the box itself (centre
    to the origin, one isotropic scale so the box's longest side spans [-1, 1]): the map is fixed by the
    configuration, never fitted, and isotropic so that neighbourhoods and angles are the metric ones.
    """

    crop_min_m: tuple[float, float, float]
    crop_max_m: tuple[float, float, float]
    num_points: int = 1024
    image_hw: tuple[int, int] = (96, 96)

    def __post_init__(self) -> None:
        for name in ("crop_min_m", "crop_max_m"):
            value = tuple(float(v) for v in getattr(self, name))
            if len(value) != 3 or not all(np.isfinite(value)):
                raise ValueError(f"{name}: expected 3 finite floats, got {getattr(self, name)!r}")
            object.__setattr__(self, name, value)
        if not all(lo < hi for lo, hi in zip(self.crop_min_m, self.crop_max_m, strict=True)):
            raise ValueError(
                f"crop_min_m must be < crop_max_m on every axis: {self.crop_min_m} vs {self.crop_max_m}"
            )
        if not 1 <= int(self.num_points) <= 65535:
            raise ValueError(f"num_points: expected 1..65535, got {self.num_points}")
        hw = tuple(int(v) for v in self.image_hw)
        if len(hw) != 2 or min(hw) < 8:
            raise ValueError(f"image_hw: expected (H, W) with both >= 8, got {self.image_hw!r}")
        object.__setattr__(self, "image_hw", hw)

    @property
    def centre_m(self) -> np.ndarray:
        return (np.asarray(self.crop_min_m) + np.asarray(self.crop_max_m)) / 2.0

    @property
    def half_extent_m(self) -> float:
        return float(np.max(np.asarray(self.crop_max_m) - np.asarray(self.crop_min_m)) / 2.0)

    def to_dict(self) -> dict[str, Any]:
        return {k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(self).items()}

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> PreprocessConfig:
        return cls(
            crop_min_m=tuple(data["crop_min_m"]),
            crop_max_m=tuple(data["crop_max_m"]),
            num_points=int(data["num_points"]),
            image_hw=tuple(data.get("image_hw", (96, 96))),
        )

    def with_num_points(self, num_points: int) -> PreprocessConfig:
        return dataclasses.replace(self, num_points=int(num_points))


def _check_points(points: np.ndarray, name: str = "points") -> np.ndarray:
    points = np.asarray(points)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"{name}: expected (N, 3), got {points.shape}")
    return points


def crop_points(points_base: np.ndarray, crop_min_m: Any, crop_max_m: Any) -> np.ndarray:
    """Points inside the closed axis-aligned box. (M, 3) -> (M', 3)."""
    points_base = _check_points(points_base, "points_base")
    lo = np.asarray(crop_min_m, dtype=np.float64)
    hi = np.asarray(crop_max_m, dtype=np.float64)
    inside = np.all((points_base >= lo) & (points_base <= hi), axis=1)
    return points_base[inside]


def farthest_point_sample(points: np.ndarray, num_points: int) -> np.ndarray:
    """Farthest-point sampling to exactly ``num_points``, starting at index 0, the points kept in their input
    order: open3d's ``farthest_point_down_sample`` set, by the exact pruned sampler of
    :mod:`policies.sampling` (the same points; tests/policies/test_preprocess.py holds it to open3d's).

    Deterministic. With fewer points than asked, every point is kept and the set is padded by cycling
    through it again (duplicates change neither the max-pooled features nor the neighbourhoods' geometry).
    (M, 3) -> (num_points, 3) float64.
    """
    points = _check_points(points)
    m = points.shape[0]
    if m == 0:
        raise ValueError("farthest_point_sample: the cloud is empty (nothing inside the crop box?)")
    points = np.ascontiguousarray(points, dtype=np.float64)
    if m <= num_points:
        return np.resize(points, (num_points, 3))
    from policies.sampling import farthest_point_order

    # The sampler stops early once only duplicates remain (a stored cloud padded by cycling, re-cropped):
    # the distinct points it found are padded the same way as a small cloud.
    taken = np.unique(farthest_point_order(points, int(num_points)))
    return np.resize(points[taken], (num_points, 3))


def normalise_points(points_base: np.ndarray, config: PreprocessConfig) -> np.ndarray:
    """Base-frame metres to the network's box-normalised frame (box inside [-1, 1]^3). float32."""
    points_base = _check_points(points_base, "points_base")
    return ((points_base - config.centre_m) / config.half_extent_m).astype(np.float32)


def denormalise_points(points_norm: np.ndarray, config: PreprocessConfig) -> np.ndarray:
    points_norm = _check_points(points_norm, "points_norm")
    return points_norm.astype(np.float64) * config.half_extent_m + config.centre_m


def preprocess_points(points_base: np.ndarray, config: PreprocessConfig) -> np.ndarray:
    """Crop, FPS to ``config.num_points`` and normalise: raw base-frame cloud (M, 3) -> (N, 3) float32.

    Idempotent on its own (un-normalised) output: re-cropping and re-sampling an already sampled cloud of
    N points returns the same set, which is what lets recording store the sampled cloud and training apply
    this very function again.
    """
    cropped = crop_points(points_base, config.crop_min_m, config.crop_max_m)
    return normalise_points(farthest_point_sample(cropped, config.num_points), config)


def sample_points_base(points_base: np.ndarray, config: PreprocessConfig) -> np.ndarray:
    """Crop and FPS only (base frame, metres): what a demonstration store keeps per step."""
    cropped = crop_points(points_base, config.crop_min_m, config.crop_max_m)
    return farthest_point_sample(cropped, config.num_points).astype(np.float32)


def knn_indices(points: np.ndarray, k: int) -> np.ndarray:
    """Indices of the k nearest neighbours of every point, itself included (as DGCNN). (N, 3) -> (N, k).

    scipy's compiled KD-tree; neighbourhoods depend only on the cloud, so training computes them once per
    sample and caches them.
    """
    points = _check_points(points)
    if not 1 <= k <= points.shape[0]:
        raise ValueError(f"k: expected 1..{points.shape[0]}, got {k}")
    from scipy.spatial import cKDTree

    _, idx = cKDTree(points).query(points, k=k)
    idx = np.asarray(idx).reshape(points.shape[0], k)
    return idx.astype(np.int64)


# ---------------------------------------------------------------------------------------------- poses


def matrix_to_rot6d(R: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotation matrices -> (..., 6): first column then second column."""
    R = np.asarray(R, dtype=np.float64)
    if R.shape[-2:] != (3, 3):
        raise ValueError(f"R: expected (..., 3, 3), got {R.shape}")
    return np.concatenate([R[..., :, 0], R[..., :, 1]], axis=-1)


def rot6d_to_matrix(r6: np.ndarray) -> np.ndarray:
    """(..., 6) -> (..., 3, 3) by Gram-Schmidt (the representation's own projection onto SO(3))."""
    r6 = np.asarray(r6, dtype=np.float64)
    if r6.shape[-1] != 6:
        raise ValueError(f"r6: expected (..., 6), got {r6.shape}")
    a1, a2 = r6[..., :3], r6[..., 3:]
    b1 = a1 / np.maximum(np.linalg.norm(a1, axis=-1, keepdims=True), 1e-12)
    a2 = a2 - np.sum(b1 * a2, axis=-1, keepdims=True) * b1
    b2 = a2 / np.maximum(np.linalg.norm(a2, axis=-1, keepdims=True), 1e-12)
    b3 = np.cross(b1, b2)
    return np.stack([b1, b2, b3], axis=-1)


def pose_to_vec9(T_base_x: np.ndarray) -> np.ndarray:
    """(..., 4, 4) homogeneous poses -> (..., 9) [x, y, z, rot6d]."""
    T = np.asarray(T_base_x, dtype=np.float64)
    if T.shape[-2:] != (4, 4):
        raise ValueError(f"T_base_x: expected (..., 4, 4), got {T.shape}")
    return np.concatenate([T[..., :3, 3], matrix_to_rot6d(T[..., :3, :3])], axis=-1)


def vec9_to_pose(vec9: np.ndarray) -> np.ndarray:
    """(..., 9) -> (..., 4, 4); the rotation part is projected onto SO(3)."""
    v = np.asarray(vec9, dtype=np.float64)
    if v.shape[-1] != POSE_DIM:
        raise ValueError(f"vec9: expected (..., 9), got {v.shape}")
    T = np.zeros((*v.shape[:-1], 4, 4))
    T[..., :3, :3] = rot6d_to_matrix(v[..., 3:])
    T[..., :3, 3] = v[..., :3]
    T[..., 3, 3] = 1.0
    return T


# ---------------------------------------------------------------------------------------------- images


def preprocess_images(images: np.ndarray, config: PreprocessConfig) -> np.ndarray:
    """(B, H, W, 3) uint8 RGB -> (B, 3, h, w) float32 in [0, 1] at ``config.image_hw`` (area resampling)."""
    images = np.asarray(images)
    if images.ndim != 4 or images.shape[3] != 3:
        raise ValueError(f"images: expected (B, H, W, 3), got {images.shape}")
    import torch
    import torch.nn.functional as F

    x = torch.from_numpy(np.ascontiguousarray(images)).permute(0, 3, 1, 2).float() / 255.0
    if tuple(x.shape[-2:]) != config.image_hw:
        x = F.interpolate(x, size=config.image_hw, mode="area")
    return x.numpy().astype(np.float32)


def preprocess_image(image: np.ndarray, config: PreprocessConfig) -> np.ndarray:
    """(H, W, 3) uint8 RGB -> (3, h, w) float32: :func:`preprocess_images` on a batch of one."""
    image = np.asarray(image)
    if image.ndim != 3 or image.shape[2] != 3:
        raise ValueError(f"image: expected (H, W, 3), got {image.shape}")
    return preprocess_images(image[None], config)[0]
