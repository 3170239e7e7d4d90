"""The simulated camera's unprojection: only pixels whose depth lies in their ray's crop window are unprojected,
which must drop nothing the crop box keeps."""

from __future__ import annotations

import numpy as np
import pytest

from hardware.sim.camera import CameraConfig, CropBox, crop_depth_window, pixel_rays
from hardware.sim.world import PyBulletWorld, WorldConfig, WorldSetup


def test_the_depth_window_holds_every_depth_at_which_the_ray_is_in_the_box() -> None:
    cfg = CameraConfig()
    T = cfg.T_base_camera()
    rays = (pixel_rays(cfg) @ T[:3, :3].T).reshape(-1, 3)
    origin = T[:3, 3]
    z_lo, z_hi = crop_depth_window(rays, origin, cfg.crop)
    z = np.linspace(cfg.near_m, cfg.far_m, 400)
    pts = origin + rays[:, None, :] * z[None, :, None]  # (pixels, depths, 3)
    inside = cfg.crop.contains(pts.reshape(-1, 3)).reshape(len(rays), len(z))
    in_window = (z[None, :] >= z_lo[:, None]) & (z[None, :] <= z_hi[:, None])
    assert inside.any() and not inside.all()  # the box cuts the view: the check means something
    assert not np.any(inside & ~in_window)  # nothing the box keeps is outside its window
    # and the window is the box's, not the whole ray: away from its ends the two agree
    z_mid = 0.5 * (z_lo + z_hi)
    hit = z_hi > z_lo + 0.01
    mid_pts = origin + rays[hit] * z_mid[hit, None]
    assert cfg.crop.contains(mid_pts).all()


def test_the_window_of_a_ray_parallel_to_a_face() -> None:
    box = CropBox(min_base=(0.0, 0.0, 0.0), max_base=(1.0, 1.0, 1.0))
    rays = np.array([[1.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    origins_in, origin_out = np.array([-1.0, 0.5, 0.5]), np.array([-1.0, 2.0, 0.5])
    lo, hi = crop_depth_window(rays, origins_in, box)
    assert lo[0] == pytest.approx(1.0, abs=1e-5) and hi[0] == pytest.approx(2.0, abs=1e-5)
    lo, hi = crop_depth_window(rays, origin_out, box)
    assert np.all(lo > hi)  # never inside


def test_frames_are_the_straightforward_unprojection_of_their_own_depth_image() -> None:
    cfg = WorldConfig(tier="fast")
    with PyBulletWorld(cfg) as world:
        world.reset(3, WorldSetup())
        for _ in range(3):
            frame = world.camera.get_frame()
            z = frame.depth_m.astype(np.float64)
            rays = (pixel_rays(cfg.camera) @ frame.T_base_camera[:3, :3].T)[z > 0]
            pts = rays * z[z > 0, None] + frame.T_base_camera[:3, 3]
            expected = pts[cfg.camera.crop.contains(pts)].astype(np.float32)
            assert len(expected) > 500
            np.testing.assert_array_equal(frame.points_base, expected)
            world.step()
