"""The cloth tier (pybullet soft body) through the contracts, and its agreement with the fast tier. Slow."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from sim_support import sleeve_on_the_forearm_then_the_arm_moves

from hardware.sim.anthropometry import BODY_MODELS
from hardware.sim.expert import ExpertConfig, ScriptedExpert, run_expert_trial
from hardware.sim.garment_models import ClothParams
from hardware.sim.garments import GARMENTS, garment
from hardware.sim.motions import MotionSpec
from hardware.sim.world import PyBulletWorld, WorldConfig, WorldSetup

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def cloth_world():
    world = PyBulletWorld(WorldConfig(tier="cloth"))
    yield world
    world.close()


def _expert(**kw) -> ScriptedExpert:
    return ScriptedExpert(ExpertConfig(**kw))


@pytest.mark.parametrize("garment_name", sorted(GARMENTS))
@pytest.mark.parametrize("body", sorted(BODY_MODELS))
def test_cloth_good_approach_dresses_every_garment_on_every_body(
    cloth_world, garment_name: str, body: str
) -> None:
    cloth_world.reset(11, WorldSetup(garment=garment_name, body_model=body))
    out = run_expert_trial(cloth_world, _expert())
    assert out.simulator_fault is None, out.simulator_fault
    assert out.dressed and out.dressing_ratio > 0.9, out
    assert out.invalid_contact is None and not out.protective_stop
    # the sleeve really is simulated: it pulls on the gripper with at least its weight
    assert out.peak_force_n >= 9.81 * garment(garment_name).mass_kg * 0.9


def test_cloth_sleeve_hangs_then_lies_along_the_arm(cloth_world) -> None:
    cloth_world.reset(3, WorldSetup(garment="windbreaker", shoulder_rad=0.0, elbow_rad=0.0))
    gm = cloth_world.garment_model
    start_nodes = gm.nodes.copy()
    expert = _expert()
    for _ in range(90):
        cloth_world.robot.send_pose_target(
            expert.act(cloth_world.robot.get_state(), cloth_world.participant.landmarks())
        )
        assert cloth_world.step() is None
    gt = cloth_world.ground_truth.get()
    assert gt.inserted and gt.dressing_ratio > 0.4
    # the free (unanchored) part moved with the hoop, and the hem stays on the hoop
    free = np.setdiff1d(np.arange(gm.nodes.shape[0]), gm.hem)
    assert np.linalg.norm(gm.nodes[free] - start_nodes[free], axis=1).mean() > 0.2
    hem_r = np.linalg.norm(gm.nodes[gm.hem] - gt.opening_center_base, axis=1)
    np.testing.assert_allclose(hem_r, garment("windbreaker").opening_radius_m, atol=2e-3)
    # the sleeve wraps the arm: its nodes stay within the opening's radius of the limb, none deep inside it
    d = cloth_world.kinematics.arm_sdf(gm.nodes[free], cloth_world.arm_pose)
    assert d.min() > -0.02
    assert np.percentile(d, 90) < garment("windbreaker").opening_radius_m


def test_cloth_misaligned_approach_does_not_dress(cloth_world) -> None:
    cloth_world.reset(5, WorldSetup(garment="shirt", body_model="male_heavy"))
    out = run_expert_trial(cloth_world, _expert(lateral_offset_m=garment("shirt").opening_radius_m + 0.02))
    assert out.simulator_fault is None
    assert not out.dressed and out.dressing_ratio == 0.0 and not out.insertion_success
    assert out.peak_force_n > 40.0


APPROACHES = {
    "good": dict(),
    "slightly_off": dict(lateral_offset_m=0.03),
    "tilted": dict(tilt_rad=0.35),
    "rim_on_hand": dict(lateral_offset_m=0.12),
    "too_high": dict(vertical_offset_m=0.11),
    "misses_arm": dict(lateral_offset_m=0.35),
}


@pytest.mark.parametrize("garment_name", ["vest", "windbreaker"])
def test_both_tiers_agree_on_which_scripted_approaches_succeed(garment_name: str) -> None:
    outcomes = {}
    for tier in ("fast", "cloth"):
        with PyBulletWorld(WorldConfig(tier=tier)) as world:
            for name, kw in APPROACHES.items():
                world.reset(17, WorldSetup(garment=garment_name, body_model="female_slim"))
                out = run_expert_trial(world, _expert(**kw))
                assert out.simulator_fault is None, (tier, name, out.simulator_fault)
                outcomes[tier, name] = (out.dressed, out.insertion_success)
    fast = {n: outcomes["fast", n] for n in APPROACHES}
    cloth = {n: outcomes["cloth", n] for n in APPROACHES}
    # The tiers parted on the vest's rim_on_hand while the cloth's hem was anchored rigidly to the gripper (the hand
    # went into the wide opening 12 cm off the gripper's line: the fast tier's opening gave and was dragged on, the
    # cloth's did not). With the hem's carrier on the same compliant opening they agree.
    assert fast == cloth
    # the set is informative: some approaches succeed, some fail
    assert fast["good"][0] and not fast["misses_arm"][0]
    assert any(not ok for name, (ok, _) in fast.items() if name not in ("good", "misses_arm"))


def test_moving_arm_agrees_across_tiers_and_does_not_fault() -> None:
    scenario = WorldSetup(garment="shirt", motion=MotionSpec(pattern="up_and_down", speed_rad_s=1.0),
                        start_motion_on_insertion=True)  # fmt: skip
    results = {}
    for tier in ("fast", "cloth"):
        with PyBulletWorld(WorldConfig(tier=tier)) as world:
            world.reset(7, scenario)
            results[tier] = run_expert_trial(world, _expert(), 220, stop_when_done=False)
    assert results["cloth"].simulator_fault is None
    assert results["fast"].dressed == results["cloth"].dressed
    assert abs(results["fast"].dressing_ratio - results["cloth"].dressing_ratio) < 0.1


def test_cloth_hem_hangs_from_the_compliant_opening_and_its_pull_is_the_tool_force() -> None:
    # the fast tier's drag test on cloth: the sleeve on the forearm, the robot holding still while the arm lifts;
    # the hem's carrier is the displaced opening, not the TCP, and the fabric spring's pull is on the gripper
    with PyBulletWorld(WorldConfig(tier="cloth")) as world:
        rc = world.config.robot
        hold = sleeve_on_the_forearm_then_the_arm_moves(world)
        pulls, carrier_off, forces = [], [], []
        for _ in range(20):
            world.robot.send_pose_target(hold)
            fault = world.step()
            assert fault is None, fault  # the cloth follows the dragged hem without exploding into the arm
            st = world.robot.get_state()
            pulls.append(float(np.linalg.norm(world.opening_displacement_m)))
            forces.append(st.tool_force_magnitude_n)
            pos, _ = world._p.getBasePositionAndOrientation(
                world.garment_model.carrier, physicsClientId=world._cid
            )
            carrier_off.append(float(np.linalg.norm(np.asarray(pos) - hold[:3, 3])))
            if st.is_protective_stopped:
                break
        assert st.is_protective_stopped and "tool force" in st.safety_message  # dragged until the 120 N stop
        k = int(np.argmax(pulls))
        assert pulls[k] > rc.opening_slack_m  # dragged past the slack
        # the hem's carrier is the displaced opening
        np.testing.assert_allclose(carrier_off, pulls, atol=1e-6)
        spring = rc.opening_slack_stiffness_n_per_m * rc.opening_slack_m + rc.opening_stiffness_n_per_m * (
            pulls[k] - rc.opening_slack_m
        )
        assert forces[k] == pytest.approx(
            spring, abs=5.0
        )  # the fabric spring's pull (+ the cloth's) is the force


def test_same_seed_reproduces_the_cloth_exactly() -> None:
    def run() -> np.ndarray:
        with PyBulletWorld(WorldConfig(tier="cloth")) as world:
            world.reset(9, WorldSetup(garment="shirt"))
            expert = _expert()
            for _ in range(50):
                world.robot.send_pose_target(
                    expert.act(world.robot.get_state(), world.participant.landmarks())
                )
                world.step()
            return world.garment_model.nodes.copy()

    np.testing.assert_array_equal(run(), run())


def test_reset_rebuilds_the_cloth_in_the_same_world(cloth_world) -> None:
    def run() -> np.ndarray:
        cloth_world.reset(4, WorldSetup(garment="vest"))
        expert = _expert()
        for _ in range(30):
            cloth_world.robot.send_pose_target(
                expert.act(cloth_world.robot.get_state(), cloth_world.participant.landmarks())
            )
            cloth_world.step()
        return cloth_world.garment_model.nodes.copy()

    first = run()
    cloth_world.reset(5, WorldSetup(garment="windbreaker"))  # something else in between
    cloth_world.step()
    np.testing.assert_array_equal(run(), first)


def test_explosion_guard_fires_on_an_unstable_configuration() -> None:
    # four times the stable time step: once the gripper moves, the mass-spring sleeve blows up
    def drive(world: PyBulletWorld, steps: int) -> str | None:
        expert = _expert()
        for _ in range(steps):
            world.robot.send_pose_target(expert.act(world.robot.get_state(), world.participant.landmarks()))
            fault = world.step()
            if fault:
                return fault
        return None

    with PyBulletWorld(WorldConfig(tier="cloth", cloth=ClothParams(physics_dt_s=1.0 / 60.0))) as world:
        world.reset(0, WorldSetup(garment="shirt"))
        fault = drive(world, 60)
        assert fault is not None and ("explosion" in fault or "penetration" in fault)
        gt = world.ground_truth.get()
        assert gt.simulator_fault == fault
        state = world.robot.get_state()
        assert state.is_protective_stopped  # the world freezes; the trial is a simulator fault
        assert world.step() == fault  # and stays frozen
    # the default configuration is stable over the same motion
    with PyBulletWorld(WorldConfig(tier="cloth")) as world:
        world.reset(0, WorldSetup(garment="shirt"))
        assert drive(world, 60) is None


def test_cloth_camera_cloud_lies_on_the_simulated_cloth(cloth_world) -> None:
    import open3d as o3d

    cloth_world.reset(4, WorldSetup(garment="windbreaker"))
    expert = _expert()
    for _ in range(75):
        cloth_world.robot.send_pose_target(
            expert.act(cloth_world.robot.get_state(), cloth_world.participant.landmarks())
        )
        cloth_world.step()
    frame = cloth_world.camera.get_frame()
    scene = o3d.t.geometry.RaycastingScene()
    for _label, V, F in cloth_world.render_meshes():
        scene.add_triangles(o3d.core.Tensor(V.astype(np.float32)), o3d.core.Tensor(F.astype(np.uint32)))
    d = scene.compute_distance(o3d.core.Tensor(frame.points_base)).numpy()
    assert np.percentile(d, 99) < 0.002 and d.max() < 0.005
    from hardware.contracts import LABEL_GARMENT

    assert (frame.labels == LABEL_GARMENT).sum() > 200


def test_cloth_params_validation() -> None:
    with pytest.raises(ValueError, match="physics_dt_s"):
        ClothParams(physics_dt_s=0.5)
    with pytest.raises(ValueError, match="stiffness_scale"):
        replace(ClothParams(), stiffness_scale=0.0)
