"""`studyapp hardware unlock`, headless, over the UR double: a stopped robot is unlocked only after the operator's
yes (and after the message that the controller's wait begins), a running one is left alone, and a refusal is the
app's StateError with the arm disconnected either way."""

from __future__ import annotations

import time

import fake_ur_rtde
import pytest
from rig_fixtures import _lab

from hardware.real.ur_rtde_arm import URRtdeArm
from studyapp.errors import StateError
from studyapp.rig.unlock import clear_protective_stop

HOST = "192.168.1.10"  # the lab template's robot


@pytest.fixture
def arms(tmp_path):
    fake_ur_rtde.ROBOTS.pop(HOST, None)
    made: list[URRtdeArm] = []

    def make_arm(lab):
        made.append(URRtdeArm(lab.arm_config(modules=("fake_ur_rtde",) * 3, isolation="thread",
                                             unlock_wait_s=0.3)))  # fmt: skip
        return made[-1]

    robot = fake_ur_rtde.robot(HOST)
    robot.unlock_after_s = 0.3  # the controller's 5 s, shortened with the adapter's wait
    return _lab(tmp_path), make_arm, made, robot


def test_a_running_robot_is_left_alone(arms) -> None:
    lab, make_arm, made, robot = arms
    said: list[str] = []
    asked: list[str] = []
    done = clear_protective_stop(lab, confirm=lambda q: asked.append(q) or True, on_stopped=said.append,
                                 make_arm=make_arm)  # fmt: skip
    assert done is None and not said and not asked
    assert "unlockProtectiveStop" not in robot.calls and not made[0].is_connected


def test_a_stopped_robot_is_unlocked_after_the_operators_yes(arms) -> None:
    lab, make_arm, made, robot = arms
    robot.protective_stop()
    order: list[str] = []
    done = clear_protective_stop(lab, confirm=lambda q: order.append(f"asked: {q}") or True,
                                 on_stopped=lambda m: order.append(f"said: {m}"), make_arm=make_arm)  # fmt: skip
    assert "re-uploaded" in done
    assert order[0] == "said: protective stop" and "participant clear" in order[1]
    assert time.monotonic() - robot.t_protective >= 0.3 and not robot.protective
    assert not made[0].is_connected


def test_without_the_operators_yes_nothing_is_unlocked(arms) -> None:
    lab, make_arm, made, robot = arms
    robot.protective_stop()
    with pytest.raises(StateError, match="did not confirm"):
        clear_protective_stop(lab, confirm=lambda q: False, make_arm=make_arm)
    assert robot.protective and "unlockProtectiveStop" not in robot.calls
    assert not made[0].is_connected
