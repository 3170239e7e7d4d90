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
    assert trainable_methods() == ["ours", "dp3", "dp_image", "bc_lstm"]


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


def test_diff_mpc_is_declared_but_not_a_stand_in() -> None:
    config = METHOD_CONFIGS["diff_mpc"]
    assert not config.available and "later issue" in config.unavailable_reason
    with pytest.raises(MethodNotAvailableError, match="not available"):
        build_model(config)
    assert "diff_mpc" not in trainable_methods()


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
