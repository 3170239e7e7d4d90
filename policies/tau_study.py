"""The Fig. 6 diffusion-time metrics for one pair of frames: scalar RMSE and registration RMSE at one tau.

For each frame: the field from its shoulder source, U and R; then R_reference is registered onto
R_current and both metrics are read in the reference frame (the current clouds mapped back by T^-1):

* ``registration_rmse_m``: the symmetric nearest-neighbour RMS distance between the registered current
  arm region and the reference arm region, sqrt((mean d(a, B)^2 + mean d(b, A)^2) / 2) over R;
* ``scalar_rmse``: the RMS difference of the rank-normalised field between matched arm points: each point of
  the current U, mapped back, against its nearest reference U point. Ranks are taken within each frame's U
  (1 at the shoulder, 0 at the garment boundary), so garment points entering or leaving the view do not
  shift the arm's ranks.

The transform is the one the adaptation would use (identity when the registration is not trusted; the
flag is returned). Pure computation: the clouds, the sources and tau in, numbers out.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from policies import se3
from policies.adaptation import Registration, RegistrationConfig, register
from policies.arm_region import ArmRegionConfig, ArmRegions, extract_regions
from policies.scalar_field import KnnHeatField, diffuse, distance_like, rank_normalise


@dataclass(frozen=True)
class FrameRegions:
    """One frame's field (u, phi) and regions."""

    u: np.ndarray
    phi: np.ndarray
    regions: ArmRegions


@dataclass(frozen=True)
class TauMetrics:
    """The Fig. 6 metrics of one frame pair at one tau, with what they were computed from."""

    tau_m2: float
    scalar_rmse: float
    registration_rmse_m: float
    registration: Registration
    reference: FrameRegions
    current: FrameRegions


def frame_regions(
    points: np.ndarray,
    source_index: int,
    tau_m2: float,
    *,
    field_method: str = "robust",
    region_config: ArmRegionConfig | None = None,
) -> FrameRegions:
    """Field and regions of one cloud. ``field_method``: "robust" (the paper's construction) or "knn"."""
    if field_method == "robust":
        u = diffuse(points, source_index, tau_m2)
    elif field_method == "knn":
        u = KnnHeatField(points, tau_m2).solve(source_index)
    else:
        raise ValueError(f"field_method: expected 'robust' or 'knn', got {field_method!r}")
    phi = distance_like(u, tau_m2, source_index)
    return FrameRegions(u=u, phi=phi, regions=extract_regions(points, phi, source_index, region_config))


def symmetric_nn_rmse(a: np.ndarray, b: np.ndarray) -> float:
    """sqrt((mean_a d(a, B)^2 + mean_b d(b, A)^2) / 2) for clouds (N, 3) and (M, 3); NaN if either is empty."""
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    if a.ndim != 2 or a.shape[1:] != (3,) or b.ndim != 2 or b.shape[1:] != (3,):
        raise ValueError(f"expected (N, 3) and (M, 3), got {a.shape} and {b.shape}")
    if len(a) == 0 or len(b) == 0:
        return float("nan")
    d_ab, _ = cKDTree(b).query(a)
    d_ba, _ = cKDTree(a).query(b)
    return float(np.sqrt(0.5 * (np.mean(d_ab**2) + np.mean(d_ba**2))))


def matched_scalar_rmse(
    reference_points: np.ndarray,
    reference_values: np.ndarray,
    current_points: np.ndarray,
    current_values: np.ndarray,
) -> float:
    """RMS of value differences between each current point and its nearest reference point. NaN if empty."""
    if len(reference_points) == 0 or len(current_points) == 0:
        return float("nan")
    _, idx = cKDTree(reference_points).query(current_points)
    diff = np.asarray(current_values) - np.asarray(reference_values)[idx]
    return float(np.sqrt(np.mean(diff**2)))


def tau_metrics(
    reference_points: np.ndarray,
    reference_source: int,
    current_points: np.ndarray,
    current_source: int,
    tau_m2: float,
    *,
    field_method: str = "robust",
    region_config: ArmRegionConfig | None = None,
    registration_config: RegistrationConfig | None = None,
) -> TauMetrics:
    """Both Fig. 6 metrics for the frame pair at diffusion time ``tau_m2`` (see the module docstring)."""
    ref = frame_regions(
        reference_points, reference_source, tau_m2, field_method=field_method, region_config=region_config
    )
    cur = frame_regions(
        current_points, current_source, tau_m2, field_method=field_method, region_config=region_config
    )
    roi_ref = np.asarray(reference_points)[ref.regions.roi_indices]
    roi_cur = np.asarray(current_points)[cur.regions.roi_indices]
    reg = register(roi_ref, roi_cur, registration_config)
    T_back = se3.inverse(reg.T_current_reference)
    registration_rmse = (
        symmetric_nn_rmse(se3.transform_points(T_back, roi_cur), roi_ref) if len(roi_cur) else float("nan")
    )

    u_ref_idx = np.flatnonzero(ref.regions.uncovered_mask)
    u_cur_idx = np.flatnonzero(cur.regions.uncovered_mask)
    if len(u_ref_idx) >= 2 and len(u_cur_idx) >= 2:
        rank_ref = rank_normalise(ref.u[u_ref_idx])
        rank_cur = rank_normalise(cur.u[u_cur_idx])
        scalar_rmse = matched_scalar_rmse(
            np.asarray(reference_points)[u_ref_idx],
            rank_ref,
            se3.transform_points(T_back, np.asarray(current_points)[u_cur_idx]),
            rank_cur,
        )
    else:
        scalar_rmse = float("nan")
    return TauMetrics(
        tau_m2=float(tau_m2),
        scalar_rmse=scalar_rmse,
        registration_rmse_m=registration_rmse,
        registration=reg,
        reference=ref,
        current=cur,
    )
