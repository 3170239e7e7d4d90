"""The scripted teleoperator satisfies the Teleop contract and its twists dress the arm like the expert."""

from __future__ import annotations

from conformance import check_teleop

from hardware.sim.teleop import ScriptedTeleop
from hardware.sim.world import WorldSetup


def test_scripted_teleop_conforms_and_dresses(fast_world) -> None:
    fast_world.reset(12, WorldSetup(garment="shirt"))
    teleop = ScriptedTeleop(fast_world)
    check_teleop(teleop)
    teleop.connect()
    for _ in range(300):
        state = teleop.get_state()
        if state.buttons[0]:
            break
        robot = fast_world.robot.get_state()
        fast_world.robot.send_pose_target(teleop.target_from(robot.T_base_tcp, state.twist))
        fast_world.step()
    gt = fast_world.ground_truth.get()
    assert state.buttons[0] and gt.insertion_success and gt.dressing_ratio > 0.9
