"""The body models follow their published proportions and order sensibly."""

from __future__ import annotations

import pytest

from hardware.sim.anthropometry import (
    BODY_MODELS,
    FOREARM_PER_H,
    HAND_PER_H,
    UPPER_ARM_PER_H,
    body_model,
    body_model_for_participant,
    make_body_model,
)


def test_the_four_named_models_exist() -> None:
    assert sorted(BODY_MODELS) == ["female_heavy", "female_slim", "male_heavy", "male_slim"]
    with pytest.raises(ValueError, match="body_model"):
        body_model("child")


@pytest.mark.parametrize("name", sorted(BODY_MODELS))
def test_segment_lengths_are_drillis_contini_fractions_of_height(name: str) -> None:
    b = body_model(name)
    assert b.upper_arm_length_m == pytest.approx(UPPER_ARM_PER_H * b.height_m)
    assert b.forearm_length_m == pytest.approx(FOREARM_PER_H * b.height_m)
    assert b.hand_length_m == pytest.approx(HAND_PER_H * b.height_m)
    assert b.arm_length_m == pytest.approx((UPPER_ARM_PER_H + FOREARM_PER_H + HAND_PER_H) * b.height_m)
    # limbs taper from the upper arm to the wrist, and are plausibly human (2-8 cm radii)
    assert b.upper_arm_radius_m > b.forearm_radius_m > b.wrist_radius_m
    assert b.wrist_radius_m > 0.02 and b.upper_arm_radius_m < 0.08


def test_heavy_is_thicker_and_men_are_taller() -> None:
    for sex in ("male", "female"):
        slim, heavy = body_model(f"{sex}_slim"), body_model(f"{sex}_heavy")
        assert heavy.upper_arm_radius_m > slim.upper_arm_radius_m
        assert heavy.forearm_radius_m > slim.forearm_radius_m
        assert heavy.height_m == slim.height_m
    assert body_model("male_slim").height_m > body_model("female_slim").height_m


def test_participant_scaling_follows_height_and_validates() -> None:
    short = body_model_for_participant("f", 162.0)
    tall = body_model_for_participant("m", 185.0, build="heavy")
    assert tall.arm_length_m / short.arm_length_m == pytest.approx(185.0 / 162.0)
    with pytest.raises(ValueError, match="height_m"):
        make_body_model("male", "slim", height_m=3.0)
    with pytest.raises(ValueError, match="build"):
        make_body_model("male", "round")
