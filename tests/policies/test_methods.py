"""The method registry: the study's seven methods as configurations, variants sharing weights."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from policies.methods import (
    METHOD_CONFIGS,
    DiffusionConfig,
    EdgeConvConfig,
    MethodConfig,
    MethodNotAvailableError,
    build_model,
    method_config,
    trainable_methods,
)
from protocols.vocabulary import METHODS

torch.set_num_threads(1)


def test_registry_is_the_studys_vocabulary_in_order() -> None:
    assert list(METHOD_CONFIGS) == list(METHODS)
    for key, config in METHOD_CONFIGS.items():
        assert config.key == key and config.label == METHODS[key]


def test_variants_run_their_owners_weights_with_ta_flipped() -> None:
    for variant, owner in (("ours_no_ta", "ours"), ("dp3_ta", "dp3")):
        v, o = METHOD_CONFIGS[variant], METHOD_CONFIGS[owner]
        assert v.weights_of == owner and not v.owns_weights
        assert v.adaptation != o.adaptation
        # everything that shapes the network or its inference is the owner's
        strip = {"key", "label", "adaptation", "weights_of"}
        assert {k: x for k, x in v.to_dict().items() if k not in strip} == {
            k: x for k, x in o.to_dict().items() if k not in strip
        }
    assert METHOD_CONFIGS["ours"].adaptation and not METHOD_CONFIGS["dp3"].adaptation
    assert trainable_methods() == ["ours", "dp3", "dp_image", "diff_mpc", "bc_lstm"]


def test_the_paper_settings_are_what_is_registered() -> None:
    ours = METHOD_CONFIGS["ours"]
    assert (ours.horizon, ours.n_action_steps, ours.control_hz) == (8, 4, 15.0)
    assert ours.encoder_name == "edgeconv" and ours.family == "diffusion"
    assert ours.diffusion is not None and ours.diffusion.prediction_type == "epsilon"
    inference = ours.inference_settings()
    assert (
        inference["sampler"] == "ddim"
        and inference["num_inference_steps"] == ours.diffusion.num_inference_steps
    )
    assert METHOD_CONFIGS["dp3"].encoder_name == "pointnet"
    assert METHOD_CONFIGS["dp_image"].modality == "image"
    bc = METHOD_CONFIGS["bc_lstm"]
    assert bc.family == "bc_rnn" and bc.bc is not None and bc.bc.num_layers == 2 and bc.bc.num_modes > 1


def test_diff_mpc_is_a_real_method_and_unavailable_ones_refuse_to_build() -> None:
    config = METHOD_CONFIGS["diff_mpc"]
    assert config.available and config.family == "diff_mpc" and "diff_mpc" in trainable_methods()
    assert config.n_action_steps == 1 and config.horizon == config.mpc.horizon  # re-plans every step
    inference = config.inference_settings()
    assert inference["planner"] == "cem" and inference["mpc_samples"] == config.mpc.samples
    assert inference["sampler"] == "ddim" and inference["latent_dim"] == config.dynamics.latent_dim
    model = build_model(config)
    assert model.encode(torch.zeros(2, config.num_points, 3)).shape == (2, config.dynamics.latent_dim)
    assert MethodConfig.from_dict(config.to_dict()) == config
    unavailable = dataclasses.replace(config, available=False, unavailable_reason="its rig is not built")
    with pytest.raises(MethodNotAvailableError, match="not available yet: its rig is not built"):
        build_model(unavailable)
    with pytest.raises(ValueError, match="T_a = 1"):
        dataclasses.replace(config, n_action_steps=2)


def test_configs_are_frozen_validated_and_round_trip() -> None:
    ours = METHOD_CONFIGS["ours"]
    with pytest.raises(dataclasses.FrozenInstanceError):
        ours.horizon = 16  # type: ignore[misc]
    with pytest.raises(ValueError, match="n_action_steps"):
        dataclasses.replace(ours, n_action_steps=9)
    with pytest.raises(ValueError, match="num_inference_steps"):
        DiffusionConfig(num_train_timesteps=10, num_inference_steps=20)
    with pytest.raises(ValueError, match="encoder"):
        dataclasses.replace(ours, encoder_name="pointnet")  # EdgeConvConfig given for a PointNet
    with pytest.raises(ValueError, match="k"):
        EdgeConvConfig(k=0)
    for profile in ("cpu", "field"):
        for key in METHOD_CONFIGS:
            config = method_config(key, profile)
            assert MethodConfig.from_dict(config.to_dict()) == config


def test_field_profile_is_wider_and_every_trainable_method_builds() -> None:
    cpu, field = method_config("ours", "cpu"), method_config("ours", "field")
    assert field.profile == "field" and field.diffusion.down_dims[-1] > cpu.diffusion.down_dims[-1]  # type: ignore[union-attr]
    for key in trainable_methods():
        torch.manual_seed(0)
        model = build_model(METHOD_CONFIGS[key])
        assert sum(p.numel() for p in model.parameters()) > 10_000
    with pytest.raises(KeyError, match="unknown method"):
        method_config("ours_v2")
