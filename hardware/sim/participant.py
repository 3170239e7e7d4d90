"""The simulated participant's dressing-side arm: its kinematics, posture and motion (:class:`SimParticipant`) and
the :class:`hardware.contracts.ParticipantArm` over it (:class:`SimParticipantArm`). The world places it for
each trial and moves it along its motion as simulated time passes; nothing here touches pybullet.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from hardware.contracts import ArmLandmarks
from hardware.sim.anthropometry import BodyModel
from hardware.sim.arm_model import ArmKinematics, ArmPose
from hardware.sim.motions import MotionSpec, MotionTrajectory


class SimParticipant:
    """The arm's body model and kinematics, its joints (``q``: shoulder, elbow) and pose (``arm``), its motion and
    when that motion started (``motion_start_s``; None: not yet, the arm holds still)."""

    def place(self, body: BodyModel, kin: ArmKinematics, q: np.ndarray, motion: MotionSpec) -> None:
        """A trial's arm: still at joints ``q``, ``motion`` chosen but not started."""
        self.body, self.kin = body, kin
        self.q = np.asarray(q, dtype=float)
        self.motion = self.trajectory(motion)
        self.motion_start_s: float | None = None
        self.arm: ArmPose = self.kin.pose(self.q)

    def trajectory(self, spec: MotionSpec) -> MotionTrajectory:
        """``spec`` as a trajectory from the present posture."""
        b = self.body
        return MotionTrajectory(
            spec, self.q, self.kin.arm_length_m, (b.upper_arm_length_m, b.forearm_length_m + b.hand_length_m)
        )

    def set_motion(self, spec: MotionSpec) -> None:
        self.motion = self.trajectory(spec)
        self.motion_start_s = None

    def start_motion(self, t_s: float) -> None:
        if self.motion_start_s is None:
            self.motion_start_s = t_s

    def stop_motion(self) -> None:
        self.set_motion(MotionSpec())

    @property
    def is_moving(self) -> bool:
        return self.motion_start_s is not None and self.motion.peak_speed_rad_s > 0

    def advance(self, t_s: float) -> None:
        """The arm where its motion has it at simulated time ``t_s`` (still, until the motion starts)."""
        if self.motion_start_s is not None:
            self.q = self.motion.q(t_s - self.motion_start_s)
            self.arm = self.kin.pose(self.q)

    def landmarks(self, t_s: float) -> ArmLandmarks:
        a = self.arm
        return ArmLandmarks(
            timestamp_s=t_s,
            shoulder=a.shoulder.copy(),
            elbow=a.elbow.copy(),
            wrist=a.wrist.copy(),
            hand_tip=a.hand_tip.copy(),
            joint_positions_rad=self.q.copy(),
            arm_length_m=self.kin.arm_length_m,
        )


class SimParticipantArm:
    """:class:`hardware.contracts.ParticipantArm` of the simulated participant, on the world's clock."""

    def __init__(self, participant: SimParticipant, clock: Callable[[], float]) -> None:
        self._p, self._clock = participant, clock

    def set_motion(
        self,
        pattern: str,
        *,
        speed_rad_s: float = 1.0,
        amplitude_cm: float | None = None,
        frequency_hz: float | None = None,
        seed: int = 0,
    ) -> None:
        spec = MotionSpec(
            pattern=pattern,
            speed_rad_s=speed_rad_s,
            amplitude_cm=amplitude_cm,
            frequency_hz=frequency_hz,
            seed=seed,
        )
        self._p.set_motion(spec)

    def start_motion(self) -> None:
        self._p.start_motion(self._clock())

    def stop_motion(self) -> None:
        self._p.stop_motion()

    @property
    def is_moving(self) -> bool:
        return self._p.is_moving

    @property
    def motion(self) -> MotionTrajectory:
        return self._p.motion

    def landmarks(self) -> ArmLandmarks:
        return self._p.landmarks(self._clock())
