"""The pybullet world driven through the hardware contracts (fast tier; the cloth tier is in test_world_cloth.py)."""

from __future__ import annotations

import math
import resource

import numpy as np
import pytest
from conformance import check_depth_camera, check_robot_arm
from sim_support import sleeve_on_the_forearm_then_the_arm_moves

from hardware.contracts import (
    LABEL_ARM,
    LABEL_GARMENT,
    DepthCamera,
    GroundTruth,
    ParticipantArm,
    RobotArm,
    SimWorld,
)
from hardware.sim import ur10e
from hardware.sim.anthropometry import BODY_MODELS
from hardware.sim.expert import ExpertConfig, ScriptedExpert, run_expert_trial
from hardware.sim.garments import GARMENTS, garment
from hardware.sim.motions import MotionSpec
from hardware.sim.world import PyBulletWorld, WorldConfig, WorldSetup


def _expert(offset_m: float = 0.0) -> ScriptedExpert:
    return ScriptedExpert(ExpertConfig(lateral_offset_m=offset_m))


def test_world_and_its_devices_satisfy_the_contracts(fast_world: PyBulletWorld) -> None:
    fast_world.reset(0, WorldSetup())
    assert isinstance(fast_world, SimWorld)
    assert isinstance(fast_world.robot, RobotArm)
    assert isinstance(fast_world.camera, DepthCamera)
    assert isinstance(fast_world.participant, ParticipantArm)
    assert isinstance(fast_world.ground_truth, GroundTruth)
    check_robot_arm(fast_world.robot, settle=fast_world.step)
    frame = check_depth_camera(fast_world.camera)
    assert frame.labels is not None and frame.points_base.shape[0] > 500
    assert fast_world.ground_truth.get().tier == "fast"


@pytest.mark.parametrize("garment_name", sorted(GARMENTS))
@pytest.mark.parametrize("body", sorted(BODY_MODELS))
def test_good_approach_dresses_every_garment_on_every_body(fast_world, garment_name: str, body: str) -> None:
    fast_world.reset(11, WorldSetup(garment=garment_name, body_model=body))
    out = run_expert_trial(fast_world, _expert())
    assert out.dressed, out
    assert out.insertion_success and out.invalid_contact is None and not out.protective_stop
    assert out.dressing_ratio > 0.9
    assert out.peak_force_n < 60.0


@pytest.mark.parametrize("garment_name", sorted(GARMENTS))
def test_misaligned_approach_snags_on_the_hand_and_does_not_dress(fast_world, garment_name: str) -> None:
    fast_world.reset(5, WorldSetup(garment=garment_name, body_model="male_heavy"))
    # the opening's rim meets the hand: it snags, the force rises, the trial stops and nothing is dressed (the
    # opening yields only once the arm is through it, as the cloth tier's anchored hem does before)
    out = run_expert_trial(fast_world, _expert(garment(garment_name).opening_radius_m + 0.02))
    assert not out.dressed and out.dressing_ratio == 0.0 and not out.insertion_success
    assert out.peak_force_n > 40.0
    assert out.invalid_contact == "garment_body" or out.protective_stop


def test_pulling_the_sleeve_back_off_the_arm_dislodges_it(fast_world) -> None:
    fast_world.reset(4, WorldSetup(garment="shirt", shoulder_rad=0.0, elbow_rad=0.3))
    expert = _expert()
    for _ in range(400):
        fast_world.robot.send_pose_target(
            expert.act(fast_world.robot.get_state(), fast_world.participant.landmarks())
        )
        fast_world.step()
        if fast_world.ground_truth.get().dressing_ratio > 0.3:
            break
    assert fast_world.garment_dislodged_s is None  # dressing so far: nothing came off
    assert not fast_world.garment_off_arm
    lm = fast_world.participant.landmarks()
    off = fast_world.robot.get_state().T_base_tcp.copy()
    off[:3, 3] = lm.hand_tip + 0.15 * (lm.hand_tip - lm.wrist) / np.linalg.norm(lm.hand_tip - lm.wrist)
    for _ in range(40):  # back out along the arm, past the hand tip
        fast_world.robot.send_pose_target(off)
        fast_world.step()
    assert not fast_world.ground_truth.get().inserted
    assert fast_world.garment_dislodged_s is not None
    assert fast_world.garment_off_arm  # and off it now: the runner's end rules read this


def test_opening_sits_at_the_tcp_while_nothing_touches_it(fast_world) -> None:
    # the bundled policies were trained on the rigid hoop: with a still arm and no contact nothing has moved
    fast_world.reset(3, WorldSetup(garment="shirt"))
    for _ in range(5):
        fast_world.robot.send_pose_target(fast_world.robot.get_state().T_base_tcp)
        fast_world.step()
        np.testing.assert_array_equal(fast_world.T_base_opening, fast_world.robot.get_state().T_base_tcp)
    gt = fast_world.ground_truth.get()
    np.testing.assert_allclose(
        gt.opening_center_base, fast_world.robot.get_state().T_base_tcp[:3, 3], atol=1e-9
    )


def test_arm_pulls_the_opening_and_the_pull_is_the_tool_force(fast_world) -> None:
    # the sleeve on the forearm, the robot holding still while the arm lifts: the arm drags the opening, the
    # fabric's spring pulls back on the gripper, and a pull past slack + 13.6 cm reaches the 120 N stop
    rc = fast_world.config.robot
    hold = sleeve_on_the_forearm_then_the_arm_moves(fast_world)
    forces, pulls = [], []
    for _ in range(30):
        fast_world.robot.send_pose_target(hold)
        fast_world.step()
        st = fast_world.robot.get_state()
        forces.append(st.tool_force_magnitude_n)
        pulls.append(float(np.linalg.norm(fast_world.opening_displacement_m)))
        if st.is_protective_stopped:
            break
    assert max(pulls) > rc.opening_slack_m  # dragged past the slack
    k = int(np.argmax(pulls))
    expected = rc.opening_slack_stiffness_n_per_m * rc.opening_slack_m + rc.opening_stiffness_n_per_m * (
        pulls[k] - rc.opening_slack_m
    )
    assert forces[k] == pytest.approx(
        expected, abs=3.0
    )  # the spring's pull (+ the sleeve's weight) is the force


def test_opening_that_misses_the_arm_entirely_dresses_nothing(fast_world) -> None:
    fast_world.reset(6, WorldSetup(garment="shirt"))
    out = run_expert_trial(fast_world, _expert(0.35))
    assert out.dressing_ratio == 0.0 and not out.insertion_success


def test_pressing_into_the_arm_raises_force_until_the_robot_stops_itself(fast_world) -> None:
    fast_world.reset(2, WorldSetup(garment="shirt", shoulder_rad=0.0, elbow_rad=0.0))
    robot, lm = fast_world.robot, fast_world.participant.landmarks()
    state = robot.get_state()
    # drive the gripper straight down onto the middle of the forearm
    target = state.T_base_tcp.copy()
    target[:3, 3] = 0.5 * (lm.elbow + lm.wrist) + np.array([0.0, 0.0, -0.2])
    forces = []
    for _ in range(60):
        robot.send_pose_target(target)
        fast_world.step()
        st = robot.get_state()
        forces.append(st.tool_force_magnitude_n)
        if st.is_protective_stopped:
            break
    assert st.is_protective_stopped and "tool force" in st.safety_message
    assert max(forces) > 120.0 and forces[0] < 5.0
    assert fast_world.ground_truth.get().invalid_contact
    # a stopped arm ignores targets until cleared
    held = robot.get_state().T_base_tcp
    robot.send_pose_target(target)
    fast_world.step()
    np.testing.assert_allclose(robot.get_state().T_base_tcp, held)


def test_robot_respects_tcp_and_joint_speed_limits(fast_world) -> None:
    fast_world.reset(3, WorldSetup())
    robot = fast_world.robot
    cfg = fast_world.config
    s0 = robot.get_state()
    target = s0.T_base_tcp.copy()
    target[:3, 3] += np.array([0.0, 0.3, 0.2])
    momenta = []
    for _ in range(15):
        prev = robot.get_state()
        sent = robot.send_pose_target(target)
        assert (
            np.linalg.norm(sent[:3, 3] - prev.T_base_tcp[:3, 3])
            <= cfg.robot.max_tcp_speed_mps * cfg.control_dt_s + 1e-9
        )
        fast_world.step()
        st = robot.get_state()
        momenta.append(st.joint_momentum_kgms)
        assert st.tcp_speed_mps <= cfg.robot.max_tcp_speed_mps + 1e-9
        assert np.all(np.abs(st.joint_speeds_rad_s) <= ur10e.JOINT_SPEED_LIMIT_RAD_S + 1e-9)
        # the reported joints really produce the reported TCP pose
        np.testing.assert_allclose(
            ur10e.forward(st.joint_positions_rad, fast_world.T_flange_tcp), st.T_base_tcp, atol=1e-6
        )
    assert np.linalg.norm(robot.get_state().T_base_tcp[:3, 3] - target[:3, 3]) < 1e-3
    assert momenta[0] > 0.5 and momenta[-1] == 0.0  # moving arm has momentum, one at rest has none


def test_same_seed_same_trial_different_seed_different_trial(fast_world) -> None:
    def run(seed: int):
        fast_world.reset(seed, WorldSetup(motion=MotionSpec(pattern="rotate_cw", speed_rad_s=1.0),
                                        start_motion_on_insertion=True))  # fmt: skip
        expert, frames = _expert(), []
        for k in range(60):
            fast_world.robot.send_pose_target(
                expert.act(fast_world.robot.get_state(), fast_world.participant.landmarks())
            )
            fast_world.step()
            if k % 20 == 0:
                frames.append(fast_world.camera.get_frame().points_base.copy())
        return fast_world.robot.get_state(), fast_world.participant.landmarks(), frames

    a, b, c = run(21), run(21), run(22)
    np.testing.assert_array_equal(a[0].T_base_tcp, b[0].T_base_tcp)
    np.testing.assert_array_equal(a[1].hand_tip, b[1].hand_tip)
    for fa, fb in zip(a[2], b[2], strict=True):
        np.testing.assert_array_equal(fa, fb)
    assert not np.allclose(a[1].hand_tip, c[1].hand_tip)


@pytest.mark.parametrize("pattern", ["displace_000", "displace_135", "rotate_ccw", "up_and_down", "waving"])
def test_arm_is_static_until_insertion_then_moves_within_range_and_speed(fast_world, pattern: str) -> None:
    speed = 2.0
    fast_world.reset(
        8, WorldSetup(motion=MotionSpec(pattern=pattern, speed_rad_s=speed), start_motion_on_insertion=True)
    )
    participant = fast_world.participant
    expert = _expert()
    qs, moving_flags, inserted = [], [], []
    for _ in range(200):
        fast_world.robot.send_pose_target(expert.act(fast_world.robot.get_state(), participant.landmarks()))
        fast_world.step()
        qs.append(participant.landmarks().joint_positions_rad)
        moving_flags.append(participant.is_moving)
        inserted.append(fast_world.ground_truth.get().insertion_success)
    qs = np.array(qs)
    first_in = inserted.index(True)
    assert np.ptp(qs[: first_in + 1], axis=0).max() == 0.0  # static before insertion
    assert moving_flags[first_in] and np.ptp(qs[first_in:], axis=0).max() > 0.1
    traj = participant.motion  # the benchmark's patterns move beyond the posture ranges (motions.py)
    assert np.all(qs >= traj.lo - 1e-9) and np.all(qs <= traj.hi + 1e-9)
    dt = fast_world.config.control_dt_s
    assert np.linalg.norm(np.diff(qs, axis=0), axis=1).max() / dt <= speed * 1.02


def test_camera_cloud_lies_on_the_rendered_surfaces(fast_world) -> None:
    import open3d as o3d

    fast_world.reset(4, WorldSetup(garment="windbreaker"))
    expert = _expert()
    for _ in range(70):  # mid insertion: arm, sleeve and gripper all in view
        fast_world.robot.send_pose_target(
            expert.act(fast_world.robot.get_state(), fast_world.participant.landmarks())
        )
        fast_world.step()
    frame = fast_world.camera.get_frame()
    scene = o3d.t.geometry.RaycastingScene()
    for _label, V, F in fast_world.render_meshes():
        scene.add_triangles(o3d.core.Tensor(V.astype(np.float32)), o3d.core.Tensor(F.astype(np.uint32)))
    d = scene.compute_distance(o3d.core.Tensor(frame.points_base)).numpy()
    assert np.percentile(d, 99) < 0.002 and d.max() < 0.005
    # labels are right: arm points lie on the analytic arm (capsules; 16-gon tessellation ~1 mm)
    arm_pts = frame.points_base[frame.labels == LABEL_ARM].astype(np.float64)
    assert arm_pts.shape[0] > 100 and (frame.labels == LABEL_GARMENT).sum() > 100
    sd = fast_world.kinematics.arm_sdf(arm_pts, fast_world.arm_pose)

    assert np.abs(sd).max() < 0.004
    lo, hi = (
        np.array(fast_world.config.camera.crop.min_base),
        np.array(fast_world.config.camera.crop.max_base),
    )
    assert np.all(frame.points_base >= lo - 1e-6) and np.all(frame.points_base <= hi + 1e-6)
    # depth image and intrinsics agree with the cloud: unprojecting a pixel lands on a cloud point
    K, T = frame.intrinsics, frame.T_base_camera
    j, i = np.argwhere(frame.depth_m > 0)[len(np.argwhere(frame.depth_m > 0)) // 2]
    z = frame.depth_m[j, i]
    p_cam = np.array([(i - K.cx) / K.fx * z, (j - K.cy) / K.fy * z, z])
    p = T[:3, :3] @ p_cam + T[:3, 3]
    if frame.points_base.shape[0] and np.all((p >= lo) & (p <= hi)):
        assert np.linalg.norm(frame.points_base - p, axis=1).min() < 1e-4


def test_noise_makes_holes_and_jitter_but_is_seeded() -> None:
    from dataclasses import replace

    from hardware.sim.camera import CameraConfig

    cfg = WorldConfig(tier="fast", camera=replace(CameraConfig(), noise=True))
    with PyBulletWorld(cfg) as noisy, PyBulletWorld(WorldConfig(tier="fast")) as clean:
        noisy.reset(1, WorldSetup())
        clean.reset(1, WorldSetup())
        fn, fc = noisy.camera.get_frame(), clean.camera.get_frame()
        assert fn.points_base.shape[0] < fc.points_base.shape[0]  # holes
        assert (fn.depth_m == 0).sum() > (fc.depth_m == 0).sum()
        noisy.reset(1, WorldSetup())
        np.testing.assert_array_equal(noisy.camera.get_frame().points_base, fn.points_base)


def test_resets_do_not_leak_memory(fast_world) -> None:
    def rss_kb() -> int:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * resource.getpagesize() // 1024

    for seed in range(5):  # warm up caches and allocator pools
        fast_world.reset(seed, WorldSetup(garment="windbreaker"))
        fast_world.camera.get_frame()
    before = rss_kb()
    for seed in range(40):
        fast_world.reset(seed, WorldSetup(garment=("vest", "shirt", "windbreaker")[seed % 3]))
        fast_world.step()
        fast_world.camera.get_frame()
    grown_mb = (rss_kb() - before) / 1024
    assert grown_mb < 6.0, f"RSS grew {grown_mb:.1f} MB over 40 resets"


def test_scenario_validation_names_the_field() -> None:
    with pytest.raises(ValueError, match="garment"):
        WorldSetup(garment="toga")
    with pytest.raises(ValueError, match="shoulder_rad"):
        WorldSetup(shoulder_rad=math.radians(40))
    with pytest.raises(ValueError, match="tier"):
        WorldConfig(tier="medium")


def test_a_posture_the_robot_cannot_get_in_front_of_is_drawn_again_from_the_same_seed(fast_world) -> None:
    # Found by a seed-101 canonical dry-run: a 162.9 cm participant's horizontal swing put the hand tip 19 cm from
    # the robot's base axis and the start pose 22 cm beyond it, inside the robot's base (no IK solution), and the
    # reset raised. The posture is now drawn again; a seed still means one trial.
    from hardware.sim.anthropometry import body_model_for_participant

    scenario = WorldSetup(garment="vest", body_model=body_model_for_participant("f", 162.9),
                        motion=MotionSpec(pattern="side_to_side", speed_rad_s=1.0, seed=1136605519))  # fmt: skip
    tips = []
    for _ in range(2):
        fast_world.reset(1136605519, scenario)
        tips.append(fast_world.participant.landmarks().hand_tip.copy())
        T = fast_world.robot.get_state().T_base_tcp
        assert np.linalg.norm(T[:2, 3]) > 0.25  # the robot starts clear of its own base
    np.testing.assert_array_equal(tips[0], tips[1])  # reproducible
    assert np.linalg.norm(tips[0] - np.array([0.132, 0.142, 0.114])) > 0.05  # not the first, unreachable draw
    # a fixed posture that no draw can move out of the robot's base raises, naming it
    # (the horizontal plane, shoulder and elbow at the top of their ranges: the hand swung into the robot)
    bad = WorldSetup(garment="vest", body_model=body_model_for_participant("f", 162.9), plane_roll_rad=math.pi / 2,
                   shoulder_rad=math.radians(22.5), elbow_rad=math.radians(45.0),
                   motion=MotionSpec(pattern="side_to_side"), mount_jitter_m=0.0, start_jitter_m=0.0,
                   start_jitter_rad=0.0)  # fmt: skip
    with pytest.raises(RuntimeError, match="out of the robot's reach"):
        fast_world.reset(5, bad)


def test_a_protocol_trial_becomes_the_world_it_is_run_in() -> None:
    from dataclasses import replace

    from hardware.scenario import Scenario
    from hardware.sim.anthropometry import body_model_for_participant
    from hardware.sim.arm_model import ELBOW_RANGE_RAD, SHOULDER_RANGE_RAD
    from hardware.sim.ground_truth import SHOULDER_LINE_M

    trial = Scenario(garment="vest", motion="waving", motion_seed=7, height_cm=162.9, arm_length_cm=60, sex="f",
                     speed_rad_s=2.0, shoulder_deg=10.0, elbow_deg=90.0, motion_ramp_s=0.2,
                     shoulder_line_m=0.04)  # fmt: skip
    setup = WorldSetup.from_scenario(trial, motion_delay_s=1.5, motion_onset_s=3.0)
    assert setup.garment == "vest" and setup.body_model == body_model_for_participant("f", 162.9)
    # the protocol's postures are offsets into the joints' ranges, held inside them
    assert setup.shoulder_rad == pytest.approx(SHOULDER_RANGE_RAD[0] + math.radians(10.0))
    assert setup.elbow_rad == ELBOW_RANGE_RAD[1]
    assert setup.motion == MotionSpec(pattern="waving", speed_rad_s=2.0, seed=7, delay_s=1.5, ramp_s=0.2)
    assert (
        setup.motion_onset_s == 3.0 and not setup.start_motion_on_insertion and setup.shoulder_line_m == 0.04
    )
    # the scenario's own body model and count-down win over the backend's; what neither says, the simulator's
    own = replace(trial, body_model="male_heavy", motion_delay_s=0.5, speed_rad_s=None, shoulder_deg=None,
                  shoulder_line_m=None)  # fmt: skip
    setup = WorldSetup.from_scenario(own, motion_delay_s=1.5)
    assert (
        setup.body_model == "male_heavy" and setup.motion.delay_s == 0.5 and setup.motion.speed_rad_s == 1.0
    )
    assert (
        setup.shoulder_rad is None
        and setup.shoulder_line_m == SHOULDER_LINE_M
        and setup.motion_onset_s is None
    )
