"""The 3Dconnexion SpaceMouse over ``pyspacemouse`` behind :class:`hardware.contracts.Teleop`."""

from __future__ import annotations

import importlib
import time
from dataclasses import dataclass

import numpy as np

from hardware.contracts import DeviceError, DeviceNotConnectedError, TeleopState


@dataclass(frozen=True, kw_only=True)
class SpaceMouseConfig:
    deadband: float = 0.05  # axis values below this read as zero (the puck never rests exactly at 0)

    def __post_init__(self) -> None:
        if not (0.0 <= self.deadband < 1.0):
            raise ValueError(f"deadband: expected [0, 1), got {self.deadband}")


class SpaceMouseTeleop:
    def __init__(self, config: SpaceMouseConfig | None = None) -> None:
        self.config = config or SpaceMouseConfig()
        self._lib = None

    @property
    def is_connected(self) -> bool:
        return self._lib is not None

    def connect(self) -> None:
        if self._lib is not None:
            return
        try:
            lib = importlib.import_module("pyspacemouse")
        except ImportError as exc:  # pragma: no cover - depends on the rig
            raise DeviceError("teleop: pyspacemouse is not installed") from exc
        if not lib.open():
            raise DeviceError("teleop: no SpaceMouse found")
        self._lib = lib

    def disconnect(self) -> None:
        if self._lib is not None:
            try:
                self._lib.close()
            finally:
                self._lib = None

    def get_state(self) -> TeleopState:
        if self._lib is None:
            raise DeviceNotConnectedError("teleop: not connected")
        s = self._lib.read()
        twist = np.clip(np.array([s.x, s.y, s.z, s.roll, s.pitch, s.yaw], dtype=float), -1.0, 1.0)
        twist[np.abs(twist) < self.config.deadband] = 0.0
        return TeleopState(
            timestamp_s=time.monotonic(), twist=twist, buttons=tuple(bool(b) for b in s.buttons)
        )
