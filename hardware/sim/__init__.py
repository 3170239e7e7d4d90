"""The pybullet simulation of the dressing rig (participant, UR10e, garment, camera) behind the hardware contracts.

Import-light: nothing heavy loads until a name below is used (``from hardware.sim import PyBulletWorld``).
"""

from __future__ import annotations

import importlib
from typing import Any

_EXPORTS = {
    "PyBulletWorld": "hardware.sim.world",
    "WorldConfig": "hardware.sim.setup",
    "RobotConfig": "hardware.sim.setup",
    "WorldSetup": "hardware.sim.setup",
    "TIERS": "hardware.sim.setup",
    "MotionSpec": "hardware.sim.motions",
    "CameraConfig": "hardware.sim.camera",
    "CropBox": "hardware.sim.camera",
    "ClothParams": "hardware.sim.garment_models",
    "GuardConfig": "hardware.sim.garment_models",
    "ScriptedExpert": "hardware.sim.expert",
    "ExpertConfig": "hardware.sim.expert",
    "run_expert_trial": "hardware.sim.expert",
    "ScriptedTeleop": "hardware.sim.teleop",
    "BODY_MODELS": "hardware.sim.anthropometry",
    "GARMENTS": "hardware.sim.garments",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    if name in _EXPORTS:
        return getattr(importlib.import_module(_EXPORTS[name]), name)
    raise AttributeError(f"module 'hardware.sim' has no attribute {name!r}")
