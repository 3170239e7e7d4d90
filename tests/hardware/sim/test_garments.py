"""Garment specs and their generated cloth meshes."""

from __future__ import annotations

import numpy as np
import pytest

from hardware.sim.garments import GARMENTS, garment


def test_three_garments_with_different_sleeves_in_the_stable_mesh_range() -> None:
    assert sorted(GARMENTS) == ["shirt", "vest", "windbreaker"]
    lengths = [garment(n).sleeve_length_m for n in ("vest", "shirt", "windbreaker")]
    assert lengths == sorted(lengths) and len(set(lengths)) == 3
    for spec in GARMENTS.values():
        # docs/SPEC.md's measurement: <= 320 vertices stay stable at 1/240 s; every opening clears a hand
        assert spec.n_vertices <= 320
        assert spec.opening_radius_m > 0.09


@pytest.mark.parametrize("name", sorted(GARMENTS))
def test_mesh_hem_is_the_opening_ring_and_file_is_cached(name: str, tmp_path) -> None:
    spec = garment(name)
    V, F = spec.mesh()
    hem = V[: spec.n_around]
    np.testing.assert_allclose(np.linalg.norm(hem[:, :2], axis=1), spec.opening_radius_m)
    np.testing.assert_allclose(hem[:, 2], 0.0)
    assert V[:, 2].min() == pytest.approx(-spec.sleeve_length_m)
    assert F.shape[1] == 3 and F.max() == V.shape[0] - 1
    p1 = spec.mesh_path(tmp_path)
    mtime = p1.stat().st_mtime_ns
    assert spec.mesh_path(tmp_path) == p1 and p1.stat().st_mtime_ns == mtime
    assert sum(1 for line in p1.read_text().splitlines() if line.startswith("v ")) == V.shape[0]
