"""The three garments (vest, shirt, windbreaker): opening, sleeve and cloth parameters, and their cloth meshes.

The gripper holds the garment by the leading opening (the armhole; the TCP is the opening's centre and its
z axis the dressing direction). The sleeve trails from the opening toward the cuff along the TCP's -z. The
opening is held open by a rigid hoop in the gripper: every hem node is anchored to it (a two-point pinch
collapses the opening). Meshes are generated, written once to a cache folder and reused.
"""

from __future__ import annotations

import hashlib
import math
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from hardware.sim.geometry import tube_mesh, write_obj


@dataclass(frozen=True, kw_only=True)
class GarmentSpec:
    """One garment. Lengths in metres; cloth parameters are pybullet mass-spring settings (uncalibrated)."""

    name: str
    opening_radius_m: float  # the held armhole (hoop) radius
    sleeve_length_m: float  # opening to cuff
    cuff_radius_m: float
    mass_kg: float  # the simulated part (sleeve)
    elastic_stiffness: float  # pybullet springElasticStiffness
    bending_stiffness: float
    damping_stiffness: float
    friction: float
    n_around: int = 16  # nodes per ring
    n_rings_override: int | None = (
        None  # None: rings spaced like the nodes around (near-equilateral triangles)
    )
    hoop_tube_radius_m: float = 0.008  # the rigid hoop's own thickness (contact model)

    def __post_init__(self) -> None:
        for name in ("opening_radius_m", "sleeve_length_m", "cuff_radius_m", "mass_kg", "elastic_stiffness"):
            if not (getattr(self, name) > 0 and math.isfinite(getattr(self, name))):
                raise ValueError(f"{name}: expected a positive number, got {getattr(self, name)!r}")
        if self.cuff_radius_m > self.opening_radius_m:
            raise ValueError("cuff_radius_m: must not exceed opening_radius_m")
        if self.n_around < 8:
            raise ValueError(f"n_around: expected >= 8, got {self.n_around}")
        if self.n_rings_override is not None and self.n_rings_override < 2:
            raise ValueError(f"n_rings_override: expected >= 2, got {self.n_rings_override}")

    @property
    def n_rings(self) -> int:
        """Rings along the sleeve, spaced like the nodes around it (near-equilateral triangles)."""
        if self.n_rings_override is not None:
            return self.n_rings_override
        spacing = 2 * math.pi * self.opening_radius_m / self.n_around
        return max(2, round(self.sleeve_length_m / spacing) + 1)

    @property
    def n_vertices(self) -> int:
        return self.n_rings * self.n_around

    def ring_radii_m(self) -> np.ndarray:
        return np.linspace(self.opening_radius_m, self.cuff_radius_m, self.n_rings)

    def ring_z_m(self) -> np.ndarray:
        """Ring positions along the TCP z axis (0 at the opening, negative toward the cuff)."""
        return -np.linspace(0.0, self.sleeve_length_m, self.n_rings)

    def mesh(self) -> tuple[np.ndarray, np.ndarray]:
        """Vertices (V, 3) in the opening (TCP) frame and triangles (T, 3); ring 0 (the first n_around
        vertices) is the held hem."""
        return tube_mesh(self.ring_radii_m(), self.ring_z_m(), self.n_around, twist=True)

    def mesh_path(self, cache_dir: str | os.PathLike | None = None) -> Path:
        """Write the mesh as .obj into the cache (once per distinct mesh) and return its path."""
        V, F = self.mesh()
        return mesh_file(V, F, prefix=self.name, cache_dir=cache_dir)


def mesh_file(
    V: np.ndarray,
    F: np.ndarray,
    prefix: str = "mesh",
    cache_dir: str | os.PathLike | None = None,
    normals: bool = False,
) -> Path:
    """An .obj file holding this mesh in the cache folder (written once, keyed by content)."""
    V = np.ascontiguousarray(V, dtype=np.float64)
    F = np.ascontiguousarray(F, dtype=np.int64)
    key = hashlib.sha1(V.round(7).tobytes() + F.tobytes() + bytes([normals])).hexdigest()[:16]
    folder = Path(cache_dir) if cache_dir else Path(tempfile.gettempdir()) / "studyapp_sim_meshes"
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"{prefix}_{key}.obj"
    if not path.exists():
        tmp = path.with_suffix(f".{os.getpid()}.tmp")
        write_obj(tmp, V, F, normals=normals)
        os.replace(tmp, path)  # atomic: parallel workers never read half a file
    return path


GARMENTS: dict[str, GarmentSpec] = {
    # a vest has no sleeve: only the armhole band is simulated
    "vest": GarmentSpec(
        name="vest", opening_radius_m=0.125, sleeve_length_m=0.06, cuff_radius_m=0.12, mass_kg=0.05,
        elastic_stiffness=60.0, bending_stiffness=4.0, damping_stiffness=0.1, friction=0.5,
    ),
    "shirt": GarmentSpec(
        name="shirt", opening_radius_m=0.10, sleeve_length_m=0.24, cuff_radius_m=0.085, mass_kg=0.08,
        elastic_stiffness=40.0, bending_stiffness=2.0, damping_stiffness=0.1, friction=0.5,
    ),
    # nylon shell: stiffer, slipperier, longest sleeve
    "windbreaker": GarmentSpec(
        name="windbreaker", opening_radius_m=0.115, sleeve_length_m=0.34, cuff_radius_m=0.085, mass_kg=0.12,
        elastic_stiffness=60.0, bending_stiffness=3.0, damping_stiffness=0.1, friction=0.35,
    ),
}  # fmt: skip


def garment(name: str) -> GarmentSpec:
    try:
        return GARMENTS[name]
    except KeyError:
        raise ValueError(f"garment: expected one of {sorted(GARMENTS)}, got {name!r}") from None
