"""Clearing the robot's protective stop as ur_rtde documents it (the controller's 5 s wait, the dashboard's
unlock, the control script re-uploaded), only after the operator confirms. `studyapp hardware unlock` is a face
over this."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from studyapp.errors import StateError


def clear_protective_stop(
    lab: Any,
    *,
    confirm: Callable[[str], bool],
    on_stopped: Callable[[str], None] = lambda message: None,
    make_arm: Callable[[Any], Any] | None = None,
) -> str | None:
    """Connect to the lab's arm and, if it is stopped, clear the stop: ``on_stopped(safety_message)`` first (the
    wait that follows takes seconds), then ``confirm(question)`` asks the operator. Returns what the arm did, or
    None when it was not stopped. A device's refusal or fault (no confirmation included) is a StateError."""
    from hardware.contracts import DeviceError

    if make_arm is None:
        from hardware.real.ur_rtde_arm import URRtdeArm

        def make_arm(lab):
            return URRtdeArm(lab.arm_config())

    arm = make_arm(lab)
    try:
        arm.connect()
        state = arm.get_state()
        if not state.is_stopped:
            return None
        on_stopped(state.safety_message)
        return arm.clear_protective_stop(confirm=confirm)
    except DeviceError as exc:
        raise StateError(str(exc)) from None
    finally:
        arm.disconnect()
