"""Shared fixtures for the hardware tests; makes the conformance checks importable from every subfolder."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).parent))


@pytest.fixture(scope="module")
def fast_world():
    """One fast-tier world per test module (reset it in each test)."""
    from hardware.sim.world import PyBulletWorld, WorldConfig

    world = PyBulletWorld(WorldConfig(tier="fast"))
    yield world
    world.close()
