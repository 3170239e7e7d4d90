"""The pybullet world (hardware.sim) as the runner's TrialBackend, and the trajectory adapter it is run with.

This is composition only: the world meets the device contracts of hardware/, the runner wants one backend
object; nothing here simulates anything. Ground-truth labels never leave this module: the camera sample the
runner (and so the policy) gets is ``DepthFrame.without_ground_truth()``.
"""

from __future__ import annotations

import numpy as np

from hardware.contracts import RobotState
from hardware.scenario import Scenario
from studyapp.runner.backend import CameraSample, GroundTruth


class SimBackend:
    name = "sim"
    simulated = True

    def __init__(
        self,
        tier: str = "fast",
        *,
        camera_every: int = 1,
        motion_delay_s: float = 0.0,
        motion_ramp_s: float | None = None,
        motion_onset_s: float | None = None,
    ) -> None:
        """``motion_delay_s``: the arm starts moving this long after the runner starts the motion phase (at
        insertion), ramping up to speed over ``motion_ramp_s`` (None: the motions' default, 0.4 s), where the
        scenario (the protocol's [phases]) does not say;
        ``motion_onset_s``: start it at this simulated time instead, inserted or not (insertion can then fail
        under motion, as the paper's insertion-success panel needs)."""
        from dataclasses import replace

        from hardware.sim.motions import DEFAULT_RAMP_S
        from hardware.sim.world import PyBulletWorld, WorldConfig

        self.tier = tier
        self.motion_delay_s = float(motion_delay_s)
        self.motion_ramp_s = DEFAULT_RAMP_S if motion_ramp_s is None else float(motion_ramp_s)
        self.motion_onset_s = motion_onset_s
        config = WorldConfig(tier=tier)
        # The runner never sees the camera's segmentation labels: not rendering them saves ~10 % of a frame.
        config = replace(config, camera=replace(config.camera, with_labels=False))
        self.world = PyBulletWorld(config)
        self.camera_every = max(1, int(camera_every))
        self._tick = 0
        self._fault: str | None = None
        self._frame: CameraSample | None = None

    # -- lifecycle
    def connect(self) -> None:
        # The world is built by prepare(); the simulated arm connects there too.
        pass

    def prepare(self, scenario: Scenario) -> None:
        from hardware.sim.world import WorldSetup

        setup = WorldSetup.from_scenario(
            scenario,
            motion_delay_s=self.motion_delay_s,
            motion_ramp_s=self.motion_ramp_s,
            motion_onset_s=self.motion_onset_s,
        )
        self.world.reset(scenario.motion_seed, setup)
        self.world.robot.connect()
        self._tick, self._fault, self._frame = 0, None, None

    def close(self) -> None:
        self.world.close()

    # -- time
    def now_s(self) -> float:
        return self.world.now_s()

    def advance(self, dt_s: float) -> None:
        fault = self.world.advance(dt_s)
        if fault:
            self._fault = fault
        self._tick += 1

    # -- devices
    def robot_state(self) -> RobotState:
        return self.world.robot.get_state()

    def camera_frame(self) -> CameraSample | None:
        if self._frame is None or self._tick % self.camera_every == 0:
            frame = self.world.camera.get_frame().without_ground_truth()
            self._frame = CameraSample(t_s=frame.timestamp_s, points_base=frame.points_base, image=frame.rgb)
        return self._frame

    def send_target(self, T_base_tcp: np.ndarray) -> np.ndarray:
        return self.world.robot.send_pose_target(T_base_tcp)

    def stop_robot(self) -> None:
        if self.world.robot.is_connected:
            self.world.robot.stop()

    # -- participant and truth
    def insertion_detected(self) -> bool:
        # In simulation the hand-through-opening event comes from the ground truth (the rig: the operator).
        return self.world.ground_truth.get().inserted

    def start_motion(self) -> None:
        self.world.participant.start_motion()

    def garment_dislodged_s(self) -> float | None:
        """When the sleeve first came off the arm after insertion (the hand back out, or the opening slid off),
        if it did (bench motion counts it); the end rules read ``GroundTruth.dislodged``, whether it is off now."""
        return self.world.garment_dislodged_s

    def shoulder_estimate_base(self) -> np.ndarray:
        """Where the adaptation's shoulder source starts: the simulator's landmark (the rig: its calibration)."""
        return self.world.participant.landmarks().shoulder

    def ground_truth(self) -> GroundTruth:
        gt = self.world.ground_truth.get()
        return GroundTruth(
            dressing_ratio=float(gt.dressing_ratio),
            inserted=bool(gt.insertion_success),
            invalid_contact=bool(gt.invalid_contact),
            invalid_contact_kind=gt.invalid_contact_kind,
            fault=self._fault or gt.simulator_fault,
            dislodged=self.world.garment_off_arm,
        )


def make_sim_backend(tier: str = "fast", **kwargs) -> SimBackend:
    return SimBackend(tier, **kwargs)


def adapter_for_scenario(scenario: Scenario, backend, config=None) -> object:
    """The trajectory adapter for one trial, its shoulder source taken from the backend's estimate; ``config``
    (an AdapterConfig) as the protocol sets it, None for the adapter's defaults."""
    from policies.adaptation import TrajectoryAdapter

    return TrajectoryAdapter(shoulder_base_m=backend.shoulder_estimate_base(), config=config)
