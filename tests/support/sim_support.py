"""Simulator set-ups tests of both tiers share (tests/hardware/sim/test_world.py and test_world_cloth.py)."""

from __future__ import annotations

import numpy as np

from hardware.sim.expert import ExpertConfig, ScriptedExpert
from hardware.sim.motions import MotionSpec
from hardware.sim.world import PyBulletWorld, WorldSetup


def sleeve_on_the_forearm_then_the_arm_moves(world: PyBulletWorld) -> np.ndarray:
    """The scripted expert brings the shirt's sleeve onto the forearm (ratio > 0.3), then the arm starts moving
    (displace_180 at 1 rad/s, no ramp). Returns the TCP pose the robot is to hold while the arm drags the opening."""
    world.reset(4, WorldSetup(garment="shirt", shoulder_rad=0.0, elbow_rad=0.3,
                            motion=MotionSpec(pattern="displace_180", speed_rad_s=1.0, ramp_s=0.0)))  # fmt: skip
    expert = ScriptedExpert(ExpertConfig())
    for _ in range(400):
        world.robot.send_pose_target(expert.act(world.robot.get_state(), world.participant.landmarks()))
        world.step()
        if world.ground_truth.get().dressing_ratio > 0.3:
            break
    assert world.ground_truth.get().dressing_ratio > 0.3
    world.participant.start_motion()
    return world.robot.get_state().T_base_tcp
