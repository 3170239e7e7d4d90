"""The study's vocabulary: every factor level a protocol may name. Pure data, no imports beyond the stdlib.

The simulator, the policy registry and the analysis all key on these strings; a protocol naming anything
else is rejected at load time.
"""

from __future__ import annotations

GARMENTS: tuple[str, ...] = ("vest", "shirt", "windbreaker")

CANONICAL_MOTIONS: tuple[str, ...] = (
    "up_and_down",
    "side_to_side",
    "back_and_forth",
    "waving",
    "phone_use",
    "object_receiving",
)

# The simulation benchmark: 8 planar displacement directions (degrees in the arm's motion plane) and two rotations.
SIM_PATTERNS: tuple[str, ...] = (
    *(f"displace_{deg:03d}" for deg in range(0, 360, 45)),
    "rotate_cw",
    "rotate_ccw",
)
SIM_SPEEDS_RAD_S: tuple[float, ...] = (0.0, 1.0, 2.0)

CAPABILITY_MOTIONS: tuple[str, ...] = ("swing_horizontal", "swing_vertical")
CAPABILITY_AMPLITUDES_CM: tuple[float, ...] = (20.0, 40.0, 60.0, 80.0, 100.0)
CAPABILITY_FREQUENCIES_HZ: tuple[float, ...] = (0.2, 0.4, 0.6, 0.8, 1.0)

BODY_MODELS: tuple[str, ...] = ("male_slim", "male_heavy", "female_slim", "female_heavy")

# Method key -> label, in the paper's order. Methods are configurations (policies/ registry), not code branches.
METHODS: dict[str, str] = {
    "ours": "Ours",
    "ours_no_ta": "Ours w/o TA",
    "dp3": "DP3",
    "dp3_ta": "DP3 + TA",
    "dp_image": "DP-image",
    "diff_mpc": "Diff-MPC",
    "bc_lstm": "BC-LSTM",
}

MOTIONS: tuple[str, ...] = (*CANONICAL_MOTIONS, *SIM_PATTERNS, *CAPABILITY_MOTIONS)

# The two subjective ratings; six ordinal levels, level 0 is the best (score 1.0), level 5 the worst (0.0).
RATINGS: dict[str, str] = {"freedom_of_movement": "Freedom of movement", "comfort": "Comfort"}
RATING_SCORES: tuple[float, ...] = (1.0, 0.8, 0.6, 0.4, 0.2, 0.0)
