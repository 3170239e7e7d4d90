"""The perturbed experts: DART executes noisy targets but labels every step with the clean expert's target
from the state actually reached; the shared Ornstein-Uhlenbeck noise has the stationary size it is given."""

from __future__ import annotations

import numpy as np
import pytest

from hardware.sim.expert import DARTConfig, DARTExpert, OUPoseNoise, ScriptedExpert
from hardware.sim.geometry import rotation_log
from hardware.sim.world import WorldSetup


def test_ou_noise_has_its_stationary_std_and_is_correlated() -> None:
    noise = OUPoseNoise(np.random.default_rng(0), 0.01, 0.05, 0.6)
    offsets = []
    for k in range(20_000):
        noise.apply(np.eye(4), k / 15.0)
        offsets.append(noise.offset.copy())
    x = np.array(offsets)[500:]
    np.testing.assert_allclose(x.std(axis=0), [0.01] * 3 + [0.05] * 3, rtol=0.15)
    lag1 = np.corrcoef(x[:-1, 0], x[1:, 0])[0, 1]
    assert 0.8 < lag1 < 0.95  # 1 - dt/tau = 0.89 for 15 Hz and 0.6 s
    with pytest.raises(ValueError):
        OUPoseNoise(np.random.default_rng(0), 0.01, 0.05, 0.0)


def test_dart_labels_are_the_clean_expert_from_the_reached_state(fast_world) -> None:
    fast_world.reset(3, WorldSetup(garment="vest"))
    dart = DARTExpert(np.random.default_rng(1))
    # a twin expert with the same (loosened) settings, fed the same states, must produce the labels exactly
    twin = ScriptedExpert(dart.expert.config)
    gaps_m, advanced = [], False
    for _ in range(120):
        state, lm = fast_world.robot.get_state(), fast_world.participant.landmarks()
        executed, label = dart.act(state, lm)
        np.testing.assert_array_equal(label, twin.act(state, lm))
        gaps_m.append(float(np.linalg.norm(executed[:3, 3] - label[:3, 3])))
        assert np.linalg.norm(rotation_log(executed[:3, :3] @ label[:3, :3].T)) < 0.5
        fast_world.robot.send_pose_target(executed)
        fast_world.step()
        advanced |= dart.phase == "advance"
    c = DARTConfig()
    assert advanced  # the loosened alignment lets the noisy expert start advancing
    # what is executed strays by about the configured noise (3-D norm of a 3 x sigma Gaussian ~ 1.6 sigma)
    assert 0.5 * c.noise_std_m < np.mean(gaps_m) < 3.0 * c.noise_std_m
