"""The feasibility ceiling of the moving-arm benchmark: the privileged scripted expert (true arm state, re-planning
every control step) dresses still and moving arms; the same expert planning on the arm as first seen (as if it
stayed still) fails where the arm moves the opening fast. If the first fails, the world is wrong, not the policies.

Few seeded scenarios (the sim benchmark's patterns, garments and bodies), fast tier at the world's control rate,
the paper's end rules (contacts are counted, they do not end the trial), the runner's completion line.
"""

from __future__ import annotations

import pytest

from hardware.sim.expert import ExpertConfig, ScriptedExpert, run_expert_trial
from hardware.sim.motions import MotionSpec
from hardware.sim.world import PyBulletWorld, WorldConfig, WorldSetup

# the benchmark's patterns that move the opening fastest come first: a static plan loses them
PATTERNS = ("displace_000", "rotate_cw", "displace_180", "rotate_ccw", "displace_045", "displace_270")
GARMENTS = ("shirt", "vest", "windbreaker")
BODIES = ("male_slim", "female_heavy", "male_heavy", "female_slim")
MAX_STEPS = 500


@pytest.fixture(scope="module")
def world():
    with PyBulletWorld(WorldConfig(tier="fast")) as w:
        yield w


def _dressed(world: PyBulletWorld, k: int, speed: float, *, static_plan: bool) -> bool:
    pattern = PATTERNS[k % len(PATTERNS)]
    world.reset(
        9100 + k,
        WorldSetup(
            garment=GARMENTS[k % 3],
            body_model=BODIES[k % 4],
            motion=MotionSpec(pattern=pattern, speed_rad_s=speed, seed=k),
            start_motion_on_insertion=True,
        ),
    )
    line = 1.0  # the shoulder line: studyapp.runner.executor.COMPLETE_RATIO (hardware never imports studyapp)
    out = run_expert_trial(
        world,
        ScriptedExpert(ExpertConfig(static_plan=static_plan)),
        MAX_STEPS,
        end_on_invalid_contact=False,
        complete_ratio=line,
    )
    return out.insertion_success and out.dressing_ratio >= line and out.simulator_fault is None


@pytest.mark.slow
def test_tracking_expert_dresses_still_and_moving_arms_and_a_static_plan_degrades(world) -> None:
    n = len(PATTERNS)
    tracking = {v: sum(_dressed(world, k, v, static_plan=False) for k in range(n)) for v in (0.0, 1.0, 2.0)}
    static = {v: sum(_dressed(world, k, v, static_plan=True) for k in range(n)) for v in (1.0, 2.0)}
    # the ceiling: >= 95 % of the still and 1 rad/s cells (all of 6 here), and at 2 rad/s 5 of 6 at least
    assert tracking[0.0] == n and tracking[1.0] == n, tracking
    assert tracking[2.0] >= n - 1, tracking
    # planning as if the arm were still: it loses the fast-moving patterns, and more of them as the arm speeds up
    assert static[1.0] <= n - 2 and static[2.0] <= static[1.0], static
    assert static[2.0] < tracking[2.0]
