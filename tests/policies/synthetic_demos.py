"""A tiny generated demonstration set for the policy tests: a straight 'arm' at a varying angle, sampled
as a noisy cylinder, and an end effector that slides from the hand to the shoulder along it. The action
depends on the arm angle (seen in the cloud and the image) and the progress (seen in the pose)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from policies.dataset import DemoStore, EpisodeInfo, StoreSettings
from policies.preprocess import PreprocessConfig

CROP_MIN = (-0.6, -0.6, -0.1)
CROP_MAX = (0.6, 0.6, 0.7)


def settings(num_points: int = 128, image_hw: tuple[int, int] = (32, 32)) -> StoreSettings:
    return StoreSettings(
        preprocess=PreprocessConfig(
            crop_min_m=CROP_MIN, crop_max_m=CROP_MAX, num_points=num_points, image_hw=image_hw
        ),
        T_base_camera=np.eye(4),
        control_hz=15.0,
        camera={"kind": "synthetic"},
    )


def rot_z(angle_rad: float) -> np.ndarray:
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def arm_cloud(angle_rad: float, rng: np.random.Generator, num: int = 300, outside: int = 20) -> np.ndarray:
    """(num + outside, 3) base-frame points: the arm cylinder plus a few points outside the crop box."""
    shoulder = np.array([0.0, 0.0, 0.3])
    axis = rot_z(angle_rad) @ np.array([1.0, 0.0, 0.0])
    s = rng.uniform(0.0, 0.5, num)
    phi = rng.uniform(0, 2 * np.pi, num)
    normal1 = np.cross(axis, [0.0, 0.0, 1.0])
    normal2 = np.cross(axis, normal1)
    radial = 0.04 * (np.cos(phi)[:, None] * normal1 + np.sin(phi)[:, None] * normal2)
    pts = shoulder + s[:, None] * axis + radial + rng.normal(0, 0.002, (num, 3))
    far = rng.uniform(1.0, 2.0, (outside, 3))  # outside the crop box: must be cropped away
    return np.concatenate([pts, far])


def ee_pose(angle_rad: float, progress: float) -> np.ndarray:
    shoulder = np.array([0.0, 0.0, 0.3])
    axis = rot_z(angle_rad) @ np.array([1.0, 0.0, 0.0])
    T = np.eye(4)
    T[:3, :3] = rot_z(angle_rad)
    T[:3, 3] = shoulder + (0.5 - 0.45 * progress) * axis + np.array([0.0, 0.0, 0.1])
    return T


def arm_image(angle_rad: float, hw: tuple[int, int] = (48, 64)) -> np.ndarray:
    h, w = hw
    img = np.zeros((h, w, 3), dtype=np.uint8)
    t = np.linspace(0, 1, 200)
    xs = (w / 2 + t * 0.45 * w * np.cos(angle_rad)).astype(int).clip(0, w - 1)
    ys = (h / 2 + t * 0.45 * h * np.sin(angle_rad)).astype(int).clip(0, h - 1)
    img[ys, xs] = (200, 120, 60)
    return img


def record_episode(
    store: DemoStore, rng: np.random.Generator, n_steps: int, images: bool, signals: bool = False
) -> dict:
    angle = float(rng.uniform(-0.6, 0.6))
    info = EpisodeInfo(
        garment="vest",
        body_model="male_slim",
        arm_config={"shoulder_rad": angle, "elbow_rad": 0.0},
        source="sim",
        operator="scripted",
    )
    writer = store.begin_episode(info)
    for t in range(n_steps):
        progress = t / max(1, n_steps - 1)
        writer.add_step(
            points_base=arm_cloud(angle, rng),
            T_base_tcp=ee_pose(angle, progress),
            T_base_target=ee_pose(angle, min(1.0, progress + 1.0 / max(1, n_steps - 1))),
            t_s=t / 15.0,
            image=arm_image(angle) if images else None,
            signals={"progress_ratio": progress, "invalid_contact": 0.0, "tool_force_n": 1.0}
            if signals
            else None,
        )
    return writer.end({"dressing_ratio": 1.0, "insertion_success": True})


def make_store(
    path: Path,
    *,
    n_episodes: int = 4,
    n_steps: int = 12,
    num_points: int = 128,
    images: bool = True,
    signals: bool = False,
    seed: int = 0,
) -> Path:
    """``signals``: every step carries the simulator signals Diff-MPC trains on (progress = t / n)."""
    rng = np.random.default_rng(seed)
    store = DemoStore.create(path, settings(num_points))
    with store:
        for _ in range(n_episodes):
            record_episode(store, rng, n_steps, images, signals)
    return path


def tiny_config(key: str, **overrides: object):  # -> MethodConfig
    """The registered method with every network shrunk to test size (same parts, same code paths)."""
    import dataclasses

    from policies.methods import (
        EdgeConvConfig,
        ImageCNNConfig,
        PointNetConfig,
        TrainConfig,
        method_config,
    )

    config = method_config(key)
    changes: dict[str, object] = {
        "num_points": 64,
        "pose_out": 16,
        "train": TrainConfig(batch_size=16, lr=3e-3, warmup_steps=2, epochs=2, checkpoint_every_epochs=1000),
    }
    if config.diffusion is not None:
        changes["diffusion"] = dataclasses.replace(
            config.diffusion, down_dims=(16, 32), step_embed_dim=16, n_groups=4
        )
    if config.encoder_name == "edgeconv":
        changes["encoder"] = EdgeConvConfig(k=8, edge_channels=(16,), proj_channels=32, out_dim=16)
    elif config.encoder_name == "pointnet":
        changes["encoder"] = PointNetConfig(channels=(16, 32), out_dim=16)
    else:
        changes["encoder"] = ImageCNNConfig(channels=(8, 16), num_keypoints=8, groups=4, out_dim=16)
    if config.bc is not None:
        changes["bc"] = dataclasses.replace(config.bc, hidden=32, seq_length=4)
    if config.dynamics is not None:
        changes["dynamics"] = dataclasses.replace(
            config.dynamics, latent_dim=8, width=32, depth=2, decoder_points=32, step_embed_dim=8
        )
    changes.update(overrides)
    return dataclasses.replace(config, **changes)
