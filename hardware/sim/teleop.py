"""A scripted teleoperator: the :class:`hardware.contracts.Teleop` contract driven by the scripted expert.

It stands in for the SpaceMouse when demonstrations are recorded in simulation (``--teleop scripted``): each
``get_state()`` returns the twist that moves the TCP toward the expert's next target within one control period,
scaled to [-1, 1] by ``linear_scale_mps`` / ``angular_scale_rad_s`` (a recorder turns it back into a target
with the same scales). Its twist is in the robot base frame; button 0 is "episode done".
"""

from __future__ import annotations

import numpy as np

from hardware.contracts import Device, TeleopState
from hardware.sim.expert import ScriptedExpert
from hardware.sim.geometry import pose, rotation_exp, rotation_log


class ScriptedTeleop(Device):
    kind = "teleop"

    def __init__(
        self,
        world,
        expert: ScriptedExpert | None = None,
        *,
        linear_scale_mps: float = 0.25,
        angular_scale_rad_s: float = 1.0,
    ) -> None:
        if linear_scale_mps <= 0 or angular_scale_rad_s <= 0:
            raise ValueError("linear_scale_mps/angular_scale_rad_s: expected > 0")
        self.world = world
        self.expert = expert or ScriptedExpert()
        self.linear_scale_mps = linear_scale_mps
        self.angular_scale_rad_s = angular_scale_rad_s
        self._connected = False

    @property
    def is_connected(self) -> bool:
        return self._connected

    def _open(self) -> None:
        self._connected = True
        self.expert.reset()

    def _close(self) -> None:
        self._connected = False

    def get_state(self) -> TeleopState:
        self._require_connected()
        state = self.world.robot.get_state()
        target = self.expert.act(state, self.world.participant.landmarks())
        dt = self.world.config.control_dt_s
        T = state.T_base_tcp
        v = (target[:3, 3] - T[:3, 3]) / (self.linear_scale_mps * dt)
        w = rotation_log(target[:3, :3] @ T[:3, :3].T) / (self.angular_scale_rad_s * dt)
        twist = np.concatenate([v, w])
        peak = float(np.abs(twist).max())
        if peak > 1.0:  # keep the direction, as a person pushing the puck to its stop would
            twist /= peak
        return TeleopState(timestamp_s=state.timestamp_s, twist=twist, buttons=(self.expert.done,))

    def target_from(self, T_base_tcp: np.ndarray, twist: np.ndarray) -> np.ndarray:
        """The TCP target a twist asks for over one control period (what a recorder sends)."""
        dt = self.world.config.control_dt_s
        d = np.asarray(twist[:3]) * self.linear_scale_mps * dt
        w = np.asarray(twist[3:]) * self.angular_scale_rad_s * dt
        return pose(rotation_exp(w) @ T_base_tcp[:3, :3], T_base_tcp[:3, 3] + d)
