"""The safety supervisor stops on each limit, on a stall longer than the timeout, and on silent devices."""

from __future__ import annotations

import numpy as np
import pytest

from studyapp.runner.safety import SafetyLimits, SafetySample, SafetySupervisor

LIMITS = SafetyLimits(max_joint_momentum_kgms=20.0, max_tool_force_n=120.0, stall_timeout_s=5.0)


def sample(
    t: float, *, momentum: float = 1.0, force: float = 5.0, x: float = 0.0, stop: bool = False
) -> SafetySample:
    return SafetySample(
        t_s=t,
        joint_momentum_kgms=momentum,
        tool_force_n=force,
        tcp_position_m=np.array([x, 0.0, 0.0]),
        protective_stop=stop,
    )


def test_limits_are_validated() -> None:
    with pytest.raises(ValueError, match="max_tool_force_n"):
        SafetyLimits(max_joint_momentum_kgms=20, max_tool_force_n=0, stall_timeout_s=5)


@pytest.mark.parametrize(
    ("kw", "kind"),
    [
        ({"momentum": 20.5}, "safety_momentum"),
        ({"force": 121.0}, "safety_force"),
        ({"stop": True}, "protective_stop"),
        ({"force": float("nan")}, "safety_force"),
    ],
)
def test_each_limit_stops_in_the_cycle_it_is_crossed(kw: dict, kind: str) -> None:
    sup = SafetySupervisor(LIMITS)
    for i in range(10):
        assert sup.check(sample(i * 0.02, x=i * 0.01)) is None
    verdict = sup.check(sample(0.2, x=0.1, **kw))
    assert verdict is not None and verdict.kind == kind


def test_a_controllers_stop_is_reported_with_the_controllers_own_reason() -> None:
    # the simulated arm and the UR both say why they stopped; a recording that only says "a protective stop"
    # cannot tell a dragging arm (force) from a policy that lunged (momentum)
    sup = SafetySupervisor(LIMITS)
    plain = sup.check(sample(0.0, stop=True))
    assert plain is not None and plain.message == "the robot controller reports a protective stop"
    s = SafetySample(
        t_s=0.1,
        joint_momentum_kgms=1.0,
        tool_force_n=5.0,
        tcp_position_m=np.zeros(3),
        protective_stop=True,
        stop_message="tool force 142 N over 120 N",
    )
    verdict = SafetySupervisor(LIMITS).check(s)
    assert verdict is not None and verdict.kind == "protective_stop"
    assert verdict.message.endswith(": tool force 142 N over 120 N")


def test_values_at_the_limit_do_not_stop() -> None:
    sup = SafetySupervisor(LIMITS)
    assert sup.check(sample(0.0, momentum=20.0, force=120.0)) is None


def test_stall_fires_only_after_more_than_the_timeout_without_motion() -> None:
    sup = SafetySupervisor(LIMITS)
    t, verdict = 0.0, None
    # Moving for 3 s, then standing still: the stall fires just after 3 + 5 s, not before.
    while verdict is None and t < 20:
        x = min(t, 3.0) * 0.5  # 0.5 m/s, then still
        verdict = sup.check(sample(t, x=x))
        t += 0.02
    assert verdict is not None and verdict.kind == "stall"
    assert 7.95 < verdict.t_s < 8.1


def test_slow_but_steady_motion_is_not_a_stall() -> None:
    sup = SafetySupervisor(LIMITS)
    for i in range(1000):  # 20 s at 3 mm/s: 15 mm per 5 s window, above the 10 mm threshold
        assert sup.check(sample(i * 0.02, x=i * 0.02 * 0.003)) is None


def test_device_fault_when_frames_or_state_stop_arriving() -> None:
    sup = SafetySupervisor(LIMITS)
    assert sup.device_check(10.0, last_frame_s=9.8, last_state_s=9.9) is None
    v = sup.device_check(10.0, last_frame_s=9.2, last_state_s=9.9)
    assert v is not None and v.kind == "device_fault" and "camera" in v.message
    v = sup.device_check(10.0, last_frame_s=9.9, last_state_s=None)
    assert v is not None and "robot state" in v.message
