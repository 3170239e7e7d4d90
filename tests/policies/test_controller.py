"""The two-rate controller: observation-stamped chunks, stale actions dropped, TA on position only."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from policies.controller import Controller, ControllerConfig


def chunk(n: int = 8) -> np.ndarray:
    poses = np.stack([np.eye(4) for _ in range(n)])
    for i in range(n):
        poses[i, :3, 3] = (0.1 * i, 0.0, 0.0)
        poses[i, :3, :3] = Rotation.from_euler("z", 10 * i, degrees=True).as_matrix()
    return poses


class Shift:
    def __init__(self, T: np.ndarray) -> None:
        self.T, self.refs, self.times = T, 0, []

    def set_reference(self, points_base: np.ndarray, t_s: float | None = None) -> None:
        self.refs += 1
        self.times.append(("reference", t_s))

    def correction(self, points_base: np.ndarray, t_s: float | None = None):
        self.times.append(("correction", t_s))
        return self.T, {"lambda": 0.5}


def test_config_is_validated() -> None:
    with pytest.raises(ValueError, match="execution_horizon"):
        ControllerConfig(execution_horizon=9, prediction_horizon=8)
    with pytest.raises(ValueError, match="use_adaptation"):
        Controller(ControllerConfig(use_adaptation=True))


def test_actions_are_held_in_their_own_step_and_go_stale_after_the_execution_horizon() -> None:
    cfg = ControllerConfig(use_adaptation=False)
    c = Controller(cfg)
    assert c.command(0.0).T_base_target is None  # nothing yet
    poses = chunk()
    c.accept_chunk(1.0, poses)
    dt = cfg.dt_action_s
    for i in range(4):
        for frac in (0.0, 0.5, 0.99):
            cmd = c.command(1.0 + (i + frac) * dt)
            np.testing.assert_allclose(cmd.T_base_target, poses[i])
    assert c.command(1.0 + 4 * dt + 1e-6).T_base_target is None
    assert c.stats["stale_commands"] == 2


def test_an_older_chunk_never_replaces_a_newer_one() -> None:
    c = Controller(ControllerConfig(use_adaptation=False))
    assert c.accept_chunk(2.0, chunk())
    assert not c.accept_chunk(1.9, chunk() + 1.0)
    np.testing.assert_allclose(c.command(2.0).T_base_target, chunk()[0])


def test_chunk_requests_follow_the_chunk_period() -> None:
    cfg = ControllerConfig(use_adaptation=False)
    c = Controller(cfg)
    assert c.wants_chunk(0.0)
    c.mark_requested(0.0)
    assert not c.wants_chunk(cfg.chunk_period_s * 0.9)
    assert c.wants_chunk(cfg.chunk_period_s)
    # the real-time loop asks early by its lead (the measured inference latency)
    c.request_lead_s = 0.1
    assert c.wants_chunk(cfg.chunk_period_s - 0.1) and not c.wants_chunk(cfg.chunk_period_s - 0.11)


def test_a_bridged_chunk_gives_its_next_actions_until_the_next_arrives() -> None:
    cfg = ControllerConfig(use_adaptation=False)
    dt = cfg.dt_action_s
    held, bridged = (
        Controller(cfg),
        Controller(cfg, bridge_actions=cfg.prediction_horizon - cfg.execution_horizon),
    )
    for c in (held, bridged):
        c.accept_chunk(0.0, chunk())
    # past T_a actions: holding gives no command; bridging gives the chunk's predicted action T_a, then T_a + 1
    assert held.command(4.2 * dt).T_base_target is None and held.stats["stale_commands"] == 1
    np.testing.assert_allclose(bridged.command(4.2 * dt).T_base_target, chunk()[4])
    np.testing.assert_allclose(bridged.command(5.5 * dt).T_base_target, chunk()[5])
    # never past the prediction horizon
    assert bridged.command(8.0 * dt).T_base_target is None and bridged.stats["stale_commands"] == 1
    # the next chunk takes over where time is in it
    assert bridged.accept_chunk(4.0 * dt, chunk() + 1.0)
    np.testing.assert_allclose(bridged.command(4.9 * dt).T_base_target, chunk()[0] + 1.0)


def test_adaptation_moves_position_and_keeps_orientation() -> None:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("x", 30, degrees=True).as_matrix()
    T[:3, 3] = (0.0, 0.05, -0.02)
    adapter = Shift(T)
    c = Controller(ControllerConfig(use_adaptation=True), adapter)
    poses = chunk()
    c.accept_chunk(0.0, poses, points_base=np.zeros((10, 3)))
    assert adapter.refs == 1
    cmd = c.command(0.07, points_base=np.zeros((10, 3)))  # action 1
    np.testing.assert_allclose(cmd.T_base_target[:3, 3], T[:3, :3] @ poses[1, :3, 3] + T[:3, 3])
    np.testing.assert_allclose(cmd.T_base_target[:3, :3], poses[1, :3, :3])
    assert cmd.diagnostics["lambda"] == 0.5


def test_the_clouds_own_times_reach_the_adapter() -> None:
    # The adaptation's speed check needs when each cloud was taken, not when the controller was asked.
    adapter = Shift(np.eye(4))
    c = Controller(ControllerConfig(use_adaptation=True), adapter)
    c.accept_chunk(1.0, chunk(), points_base=np.zeros((10, 3)), points_t_s=0.98)
    c.command(1.07, points_base=np.zeros((10, 3)), points_t_s=1.05)
    c.command(1.08, points_base=np.zeros((10, 3)))
    assert adapter.times == [("reference", 0.98), ("correction", 1.05), ("correction", None)]


def test_bad_chunk_shape_is_refused() -> None:
    c = Controller(ControllerConfig(use_adaptation=False))
    with pytest.raises(ValueError, match=r"expected poses \(T_p>=4, 4, 4\)"):
        c.accept_chunk(0.0, np.zeros((3, 4, 4)))
