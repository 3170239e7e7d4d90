"""The four simulated body models (male/female x slim/heavy): arm segment lengths and radii from published data.

Lengths are Drillis & Contini's (1966) proportions of stature, as tabulated in Winter, *Biomechanics and
Motor Control of Human Movement* (4th ed., 2009, Fig. 4.1): upper arm 0.186 H, forearm 0.146 H, hand
0.108 H, shoulder breadth 0.259 H. Girths are approximate means of the US Army ANSUR II survey (Gordon et al.,
2014; rounded here): biceps circumference 35.7 / 29.6 cm, forearm 30.9 / 26.0 cm, wrist 17.5 / 15.1 cm,
hand breadth 8.9 / 7.9 cm, stature 175.6 / 162.9 cm (men / women). "Slim" scales girths by 0.90 and "heavy"
by 1.15 (roughly the 10th and 90th percentiles); the capsules are round, so a radius is girth / 2 pi
(relaxed limbs: 0.93 of the flexed biceps and forearm girths). Numpy-free, no physics.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

# Drillis & Contini (1966) via Winter (2009): segment length / stature.
UPPER_ARM_PER_H = 0.186
FOREARM_PER_H = 0.146
HAND_PER_H = 0.108
SHOULDER_BREADTH_PER_H = 0.259
SHOULDER_TO_HIP_PER_H = 0.288  # 0.818 H (shoulder) - 0.530 H (hip), standing heights

# ANSUR II (Gordon et al. 2014), approximate means, metres.
_ANSUR = {
    "male": {"stature": 1.756, "biceps": 0.357, "forearm": 0.309, "wrist": 0.175, "hand_breadth": 0.089},
    "female": {"stature": 1.629, "biceps": 0.296, "forearm": 0.260, "wrist": 0.151, "hand_breadth": 0.079},
}
_BUILD_GIRTH_SCALE = {"slim": 0.90, "heavy": 1.15}
_RELAXED = 0.93  # relaxed / flexed girth


@dataclass(frozen=True, kw_only=True)
class BodyModel:
    """A participant's dressing-side arm and torso, metres. Radii are capsule radii."""

    name: str
    sex: str
    build: str
    height_m: float
    upper_arm_length_m: float
    forearm_length_m: float
    hand_length_m: float
    upper_arm_radius_m: float
    forearm_radius_m: float
    hand_radius_m: float
    shoulder_radius_m: float  # collision sphere at the shoulder (deltoid)
    elbow_radius_m: float
    wrist_radius_m: float
    torso_half_width_m: float  # from the body's midline to the lateral chest wall
    torso_half_depth_m: float
    torso_height_m: float

    def __post_init__(self) -> None:
        for name in (
            "height_m",
            "upper_arm_length_m",
            "forearm_length_m",
            "hand_length_m",
            "upper_arm_radius_m",
            "forearm_radius_m",
            "hand_radius_m",
            "shoulder_radius_m",
            "elbow_radius_m",
            "wrist_radius_m",
            "torso_half_width_m",
            "torso_half_depth_m",
            "torso_height_m",
        ):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{name}: expected a positive length, got {value!r}")
        if self.sex not in _ANSUR:
            raise ValueError(f"sex: expected one of {sorted(_ANSUR)}, got {self.sex!r}")
        if self.build not in _BUILD_GIRTH_SCALE:
            raise ValueError(f"build: expected one of {sorted(_BUILD_GIRTH_SCALE)}, got {self.build!r}")

    @property
    def arm_length_m(self) -> float:
        """Hand tip to shoulder joint along the centreline: the dressing ratio's denominator."""
        return self.upper_arm_length_m + self.forearm_length_m + self.hand_length_m

    @property
    def max_limb_radius_m(self) -> float:
        return max(self.hand_radius_m, self.forearm_radius_m, self.upper_arm_radius_m, self.elbow_radius_m)


def make_body_model(
    sex: str, build: str, height_m: float | None = None, name: str | None = None
) -> BodyModel:
    """Build a body model from sex ("male"/"female"), build ("slim"/"heavy") and stature (default: ANSUR mean)."""
    if sex not in _ANSUR:
        raise ValueError(f"sex: expected one of {sorted(_ANSUR)}, got {sex!r}")
    if build not in _BUILD_GIRTH_SCALE:
        raise ValueError(f"build: expected one of {sorted(_BUILD_GIRTH_SCALE)}, got {build!r}")
    a = _ANSUR[sex]
    h = float(a["stature"] if height_m is None else height_m)
    if not (1.2 <= h <= 2.2):
        raise ValueError(f"height_m: expected 1.2 .. 2.2 m, got {h}")
    # girths follow stature proportionally around the survey mean (a taller person has thicker limbs)
    g = _BUILD_GIRTH_SCALE[build] * (h / a["stature"])
    two_pi = 2.0 * math.pi
    upper_r = _RELAXED * a["biceps"] * g / two_pi
    wrist_r = a["wrist"] * g / two_pi
    forearm_belly_r = _RELAXED * a["forearm"] * g / two_pi
    forearm_r = 0.5 * (forearm_belly_r + wrist_r)  # a straight capsule: the belly-to-wrist mean
    hand_r = 0.45 * a["hand_breadth"] * (1.0 if build == "slim" else 1.05) * (h / a["stature"])
    depth = (0.11 if sex == "male" else 0.10) * (1.0 if build == "slim" else 1.3) * (h / a["stature"])
    return BodyModel(
        name=name or f"{sex}_{build}",
        sex=sex,
        build=build,
        height_m=h,
        upper_arm_length_m=UPPER_ARM_PER_H * h,
        forearm_length_m=FOREARM_PER_H * h,
        hand_length_m=HAND_PER_H * h,
        upper_arm_radius_m=upper_r,
        forearm_radius_m=forearm_r,
        hand_radius_m=hand_r,
        shoulder_radius_m=1.15 * upper_r,
        elbow_radius_m=0.5 * (upper_r + forearm_r),
        wrist_radius_m=wrist_r,
        torso_half_width_m=0.5 * SHOULDER_BREADTH_PER_H * h - 1.1 * upper_r,
        torso_half_depth_m=depth,
        torso_height_m=SHOULDER_TO_HIP_PER_H * h,
    )


BODY_MODELS: dict[str, BodyModel] = {
    f"{sex}_{build}": make_body_model(sex, build) for sex in ("male", "female") for build in ("slim", "heavy")
}


def body_model(name: str) -> BodyModel:
    """One of the four named models (``male_slim``, ``male_heavy``, ``female_slim``, ``female_heavy``)."""
    try:
        return BODY_MODELS[name]
    except KeyError:
        raise ValueError(f"body_model: expected one of {sorted(BODY_MODELS)}, got {name!r}") from None


def body_model_for_participant(sex: str, height_cm: float, build: str = "slim") -> BodyModel:
    """A body model scaled to a participant's stature (for dry runs of enrolled participants).

    ``sex`` accepts "m"/"f" or "male"/"female".
    """
    sex_key = {"m": "male", "f": "female"}.get(sex.lower(), sex.lower())
    return make_body_model(
        sex_key, build, height_m=height_cm / 100.0, name=f"{sex_key}_{build}_{height_cm:.0f}cm"
    )
