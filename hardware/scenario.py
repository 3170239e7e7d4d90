"""What one trial is, as the protocol and the participant registry define it: the condition (garment, motion and
its parameters), the participant, the posture and the caps. Every backend sets its trial up from it: the
simulated world builds itself from one (:meth:`hardware.sim.world.WorldSetup.from_scenario`), the rig names its
camera recordings after one. Pure data: importing this loads nothing.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True, kw_only=True)
class Scenario:
    """Everything a backend needs to set up one trial (the condition, the participant, the caps)."""

    garment: str
    motion: str
    motion_seed: int
    height_cm: float
    arm_length_cm: float
    sex: str
    body_model: str | None = None
    speed_rad_s: float | None = None
    amplitude_cm: float | None = None
    frequency_hz: float | None = None
    # the posture, as the protocol draws it: an offset in degrees into each joint's 45 degree range (None: the
    # backend's own draw)
    shoulder_deg: float | None = None
    elbow_deg: float | None = None
    max_duration_s: float | None = None  # simulation cap (500 execution steps)
    # the protocol's [phases]: the participant starts the motion this long after the hand is through, ramping in
    # over motion_ramp_s (None: the backend's own setting)
    motion_delay_s: float | None = None
    motion_ramp_s: float | None = None
    # the protocol's [outcomes] shoulder_line_cm, in metres (None: the simulator's own)
    shoulder_line_m: float | None = None
