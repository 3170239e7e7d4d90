"""Ground truth shared by both fidelity tiers: dressing progress along the arm and the contact model. Numpy only.

Dressing ratio: the arc length, from the hand tip, at which the arm centreline crosses the garment's opening,
over the dressable length: hand tip to the *shoulder line*, :data:`SHOULDER_LINE_M` short of the shoulder
joint (where the shoulder cap and the gripper leave no room to go further, and where a measured arm length
ends). So the ratio reaches 1 exactly when the sleeve is fully on. It is counted only while the centreline
passes *through* the opening and only after the hand went in through it (an opening pushed sideways through
the forearm does not count). The opening is the rigid hoop (fast tier) or the simulated hem nodes (cloth tier).

Contact: the hoop and the gripper are rigid and kinematic, so their contact with the (kinematic) participant is
a penalty model - force proportional to penetration depth along the body's surface normal. The force is
uncalibrated; it is there so that pressing into the arm raises the tool force the way it does on the rig.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from hardware.sim.geometry import polyline_ring_crossings, ring_frame

# The shoulder line, measured along the arm from the shoulder joint: the sleeve is fully on (dressing ratio 1)
# when the opening crosses the arm here. A protocol may set its own ([outcomes] shoulder_line_cm); this is the
# builtin protocols' value and the demonstrations' end (they were recorded ending at this line).
SHOULDER_LINE_M = 0.05


@dataclass(frozen=True, kw_only=True)
class DressingState:
    dressing_ratio: float
    inserted: bool
    insertion_time_s: float | None
    crossing_s_m: float | None  # where the centreline passes through the opening (from the hand tip)
    dislodged: bool  # the opening left the arm sideways since the last update


class DressingTracker:
    """Tracks insertion and progress from successive (centreline, opening ring) observations."""

    def __init__(self, arm_length_m: float, shoulder_line_m: float = SHOULDER_LINE_M) -> None:
        """``arm_length_m``: hand tip to shoulder joint; ``shoulder_line_m``: the shoulder line's distance from
        the joint (the ratio's denominator is their difference)."""
        if arm_length_m <= 0:
            raise ValueError(f"arm_length_m: expected > 0, got {arm_length_m}")
        if not (0.0 <= shoulder_line_m < 0.5 * arm_length_m):
            half = 0.5 * arm_length_m
            raise ValueError(
                f"shoulder_line_m: expected 0 .. half the arm length ({half:.2f} m), got {shoulder_line_m}"
            )
        self.arm_length_m = float(arm_length_m)
        self.dressable_length_m = float(arm_length_m - shoulder_line_m)
        self.reset()

    def reset(self) -> None:
        self.inserted = False
        self.insertion_time_s: float | None = None
        self._prev_side: float | None = None
        self.state = DressingState(
            dressing_ratio=0.0, inserted=False, insertion_time_s=None, crossing_s_m=None, dislodged=False
        )

    def update(self, t_s: float, centreline: np.ndarray, ring: np.ndarray, axis: np.ndarray) -> DressingState:
        """``centreline`` (M, 3) from the hand tip to the shoulder; ``ring`` (K, 3) the opening; ``axis`` (3,)
        the dressing direction of the opening (TCP z)."""
        centreline = np.asarray(centreline, dtype=float)
        ring = np.asarray(ring, dtype=float)
        if centreline.ndim != 2 or centreline.shape[1] != 3 or centreline.shape[0] < 2:
            raise ValueError(f"centreline: expected (M >= 2, 3), got {centreline.shape}")
        if ring.ndim != 2 or ring.shape[1] != 3 or ring.shape[0] < 3:
            raise ValueError(f"ring: expected (K >= 3, 3), got {ring.shape}")
        c, n = ring_frame(ring, np.asarray(axis, dtype=float))
        side = float(n @ (centreline[0] - c))  # > 0: the hand tip is still in front of the opening
        crossings = polyline_ring_crossings(centreline, ring, n)
        inside = [s for s, ok, _ in crossings if ok]
        dislodged = False
        if not self.inserted:
            crossed = self._prev_side is not None and self._prev_side > 0.0 >= side
            if crossed and inside:
                self.inserted = True
                if self.insertion_time_s is None:
                    self.insertion_time_s = float(t_s)
        elif side > 0.0:
            self.inserted = False  # the hand came back out through the opening
        elif not inside:
            self.inserted = False  # the opening slid off the arm sideways: the garment is off
            dislodged = True
        self._prev_side = side
        s_cross = max(inside) if (self.inserted and inside) else None
        ratio = 0.0 if s_cross is None else float(np.clip(s_cross / self.dressable_length_m, 0.0, 1.0))
        self.state = DressingState(
            dressing_ratio=ratio,
            inserted=self.inserted,
            insertion_time_s=self.insertion_time_s,
            crossing_s_m=s_cross,
            dislodged=dislodged,
        )
        return self.state


SdfFn = Callable[[np.ndarray], np.ndarray]


def sdf_normals(sdf: SdfFn, points: np.ndarray, eps: float = 1e-4) -> np.ndarray:
    """Unit outward normals (N, 3) of a signed distance function at ``points`` by central differences
    (one call of ``sdf`` on all six offsets)."""
    n = points.shape[0]
    offsets = np.concatenate([np.eye(3), -np.eye(3)]) * eps  # (6, 3)
    d = sdf((points[None, :, :] + offsets[:, None, :]).reshape(-1, 3)).reshape(6, n)
    g = (d[:3] - d[3:]).T
    return g / np.maximum(np.linalg.norm(g, axis=1, keepdims=True), 1e-12)


@dataclass(frozen=True, kw_only=True)
class ContactResult:
    force_n: np.ndarray  # (3,) on the tool
    max_penetration_m: float


def penalty_contact(
    sdf: SdfFn, points: np.ndarray, radius_m: float, stiffness_n_per_m: float, weight: float
) -> ContactResult:
    """Penalty force on a rigid tool sampled by ``points`` (N, 3) with thickness ``radius_m``.

    Each sample pushes back along the body's normal with ``stiffness * depth * weight`` (``weight`` is the
    sample's share of a contact patch).
    """
    d = sdf(points) - radius_m
    pen = np.maximum(-d, 0.0)
    if not np.any(pen > 0):
        return ContactResult(force_n=np.zeros(3), max_penetration_m=0.0)
    hit = pen > 0
    normals = sdf_normals(sdf, points[hit])
    f = stiffness_n_per_m * weight * (pen[hit][:, None] * normals).sum(axis=0)
    return ContactResult(force_n=f, max_penetration_m=float(pen.max()))
