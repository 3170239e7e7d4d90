"""Motion-aware trajectory adaptation: register the chunk's reference arm region to the current one (GICP)
and move every pending position target by the bounded transform T^lambda, orientation kept.

``register`` wraps ``small_gicp`` for centimetre-scale clouds of about a hundred points: no voxel
downsampling (its numpy default, 0.25 m, collapses an arm region to a handful of points), covariances from
a small neighbourhood, correspondences gated at a few centimetres, the two regions' centroids as the initial
guess, and every result checked (convergence, inliers, RMS residual, plausibility) before it is trusted;
an untrusted estimate falls back to the identity and says why.
"""

from __future__ import annotations

import functools
import time
from collections.abc import Mapping
from dataclasses import dataclass, field, fields, replace

import numpy as np

from policies import se3
from policies.arm_region import ArmRegionConfig, ArmRegions, extract_regions
from policies.scalar_field import KnnHeatField, diffuse, distance_like


def _check_cloud(points: np.ndarray, name: str) -> np.ndarray:
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"{name}: expected (N, 3), got {points.shape}")
    if not np.all(np.isfinite(points)):
        raise ValueError(f"{name}: contains non-finite values")
    return points


# --------------------------------------------------------------------------------------- registration


@dataclass(frozen=True, kw_only=True)
class RegistrationConfig:
    """GICP settings for arm regions of ~100 points (metres, radians).

    ``max_translation_m`` / ``max_rotation_rad`` bound a plausible inter-frame motion; ``min_inlier_fraction``
    of the reference points must find a correspondence; ``max_rmse_m`` bounds their RMS distance.
    """

    registration_type: str = "GICP"
    max_correspondence_distance_m: float = 0.03
    covariance_neighbors: int = 6
    max_iterations: int = 64
    rotation_epsilon_rad: float = 1e-2
    translation_epsilon_m: float = 5e-4
    min_points: int = 12
    min_inlier_fraction: float = 0.6
    max_rmse_m: float = 0.010
    max_translation_m: float = 0.15
    max_rotation_rad: float = 0.6
    centroid_init: bool = True
    trim_factor: float = 2
    degenerate_ratio: float = 0.03

    def __post_init__(self) -> None:
        if self.registration_type not in ("GICP", "ICP", "PLANE_ICP"):
            raise ValueError(
                f"registration_type: expected GICP, ICP or PLANE_ICP, got {self.registration_type!r}"
            )
        for f in fields(self):
            if f.name in ("registration_type", "centroid_init"):
                continue
            if f.name == "trim_factor":
                value = float(getattr(self, f.name))
                if not np.isfinite(value) or value < 0:
                    raise ValueError(
                        f"{f.name}: expected >= 0 (0 switches it off), got {getattr(self, f.name)!r}"
                    )
                object.__setattr__(self, f.name, value)
                continue
            value = getattr(self, f.name)
            if f.name in ("covariance_neighbors", "max_iterations", "min_points"):
                if int(value) != value or int(value) < 1:
                    raise ValueError(f"{f.name}: expected a positive integer, got {value!r}")
                object.__setattr__(self, f.name, int(value))
            else:
                value = float(value)
                if not np.isfinite(value) or value <= 0:
                    raise ValueError(
                        f"{f.name}: expected a positive finite number, got {getattr(self, f.name)!r}"
                    )
                object.__setattr__(self, f.name, value)
        if self.min_inlier_fraction > 1:
            raise ValueError(
                f"min_inlier_fraction: expected a fraction in (0, 1], got {self.min_inlier_fraction}"
            )
        if self.covariance_neighbors < 5:
            raise ValueError(
                f"covariance_neighbors: small_gicp needs at least 5, got {self.covariance_neighbors}"
            )


@dataclass(frozen=True)
class Registration:
    """One registration of the reference region onto the current one.

    ``T_current_reference`` (4x4) maps reference points onto the current ones; it is the identity when the
    estimate was not trusted (``trusted`` False, ``reason`` says why), and ``T_estimate`` keeps what GICP
    returned. ``inliers`` counts reference points with a correspondence within the gate, ``rmse_m`` is their
    RMS nearest-neighbour distance after alignment, ``fitness`` the inlier fraction.
    """

    T_current_reference: np.ndarray
    converged: bool
    inliers: int
    rmse_m: float
    fitness: float
    iterations: int
    trusted: bool
    reason: str
    T_estimate: np.ndarray


def _identity_result(reason: str, T_estimate: np.ndarray | None = None, **kw) -> Registration:
    values = {"converged": False, "inliers": 0, "rmse_m": float("nan"), "fitness": 0.0, "iterations": 0}
    values.update(kw)
    return Registration(
        T_current_reference=np.eye(4),
        trusted=False,
        reason=reason,
        T_estimate=np.eye(4) if T_estimate is None else T_estimate,
        **values,
    )


def _prepared(points: np.ndarray, neighbors: int):
    import small_gicp

    cloud = small_gicp.PointCloud(points)
    tree = small_gicp.KdTree(cloud)
    small_gicp.estimate_covariances(cloud, tree, num_neighbors=neighbors)
    return cloud, tree


def _align(target, source, target_tree, init: np.ndarray, cfg: RegistrationConfig):
    import small_gicp

    return small_gicp.align(
        target,
        source,
        target_tree,
        init_T_target_source=init,
        registration_type=cfg.registration_type,
        max_correspondence_distance=cfg.max_correspondence_distance_m,
        num_threads=1,
        max_iterations=cfg.max_iterations,
        rotation_epsilon=cfg.rotation_epsilon_rad,
        translation_epsilon=cfg.translation_epsilon_m,
    )


class ReferenceRegion:
    """A reference region prepared once (centred, covariances estimated) and registered to many currents.

    ``register(reference, current)`` is ``ReferenceRegion(reference).register(current)``; the adapter keeps
    one per chunk, since every execution step registers the same R_t.

    ``axis`` (3,), the arm's axis at a band-shaped region: the initial guess then aligns the two centroids
    across the axis only. Along it a band's centroid is where the garment boundary cut it, not where the arm
    is (a frame whose region is cut 10 cm further along would otherwise start, and on a near-tube stay,
    10 cm off: measured in simulation on still arms, the adaptation's only large errors); GICP still slides
    the band along the axis as far as the shapes pin it.
    """

    def __init__(
        self,
        reference: np.ndarray,
        config: RegistrationConfig | None = None,
        *,
        axis: np.ndarray | None = None,
    ) -> None:
        self.config = config or RegistrationConfig()
        self.points = _check_cloud(reference, "reference")
        self.centre = self.points.mean(axis=0) if len(self.points) else np.zeros(3)
        self.axis = None
        if axis is not None:
            a = np.asarray(axis, dtype=np.float64).reshape(-1)
            norm = float(np.linalg.norm(a)) if a.shape == (3,) else 0.0
            if not np.isfinite(norm) or norm == 0.0:
                raise ValueError(f"axis: expected a non-zero 3-vector, got {axis!r}")
            self.axis = a / norm
        self._ref0 = self.points - self.centre
        self._source = None
        if len(self.points) >= self.config.min_points:
            self._source, _ = _prepared(self._ref0, self.config.covariance_neighbors)

    def register(self, current: np.ndarray) -> Registration:
        """GICP of the reference onto ``current`` (M, 3); see :func:`register`."""
        cfg = self.config
        current = _check_cloud(current, "current")
        ref0 = self._ref0
        if self._source is None or len(current) < cfg.min_points:
            return _identity_result(
                f"too few points (reference {len(ref0)}, current {len(current)}, need {cfg.min_points})"
            )
        cur0 = current - self.centre
        init = np.eye(4)
        if cfg.centroid_init:
            shift = cur0.mean(axis=0)
            if self.axis is not None:  # across the axis only (see the class)
                shift = shift - (shift @ self.axis) * self.axis
            init[:3, 3] = shift
        target, target_tree = _prepared(cur0, cfg.covariance_neighbors)
        result = _align(target, self._source, target_tree, init, cfg)
        T = np.asarray(result.T_target_source, dtype=np.float64)
        if cfg.trim_factor > 0:
            # Reference points far from the current cloud after the first pass (past the other region's
            # end) pull the fit along the arm: drop them and refit from where the first pass ended.
            _, sq0 = target_tree.batch_nearest_neighbor_search(se3.transform_points(T, ref0))
            d0 = np.sqrt(np.asarray(sq0, dtype=np.float64))
            keep = d0 < max(cfg.trim_factor * float(np.median(d0)), 1e-3)
            if cfg.min_points <= np.count_nonzero(keep) < len(ref0):
                source, _ = _prepared(ref0[keep], cfg.covariance_neighbors)
                result = _align(target, source, target_tree, T, cfg)
                T = np.asarray(result.T_target_source, dtype=np.float64)
        # The residual in metres, over all reference points (the library's error is in its own metric).
        _, sq = target_tree.batch_nearest_neighbor_search(se3.transform_points(T, ref0))
        dist = np.sqrt(np.asarray(sq, dtype=np.float64))
        gate = dist < cfg.max_correspondence_distance_m
        inliers = int(np.count_nonzero(gate))
        rmse = float(np.sqrt(np.mean(dist[gate] ** 2))) if inliers else float("nan")
        fitness = inliers / len(ref0)
        # Back to the caller's frame: T_base = Trans(c) T Trans(-c).
        shift = np.eye(4)
        shift[:3, 3] = self.centre
        T_base = shift @ T @ se3.inverse(shift)
        stats = {
            "converged": bool(result.converged),
            "inliers": inliers,
            "rmse_m": rmse,
            "fitness": fitness,
            "iterations": int(result.iterations),
        }
        reason = ""
        if not result.converged:
            reason = f"GICP did not converge in {result.iterations} iterations"
        elif fitness < cfg.min_inlier_fraction:
            reason = (
                f"only {inliers}/{len(ref0)} reference points within {cfg.max_correspondence_distance_m} m"
            )
        elif not rmse <= cfg.max_rmse_m:
            reason = f"RMS residual {rmse:.4f} m above {cfg.max_rmse_m} m"
        else:
            translation = float(np.linalg.norm(T[:3, 3]))  # the region centroid's displacement
            angle = se3.rotation_angle_rad(T)
            if translation > cfg.max_translation_m or angle > cfg.max_rotation_rad:
                reason = f"implausible motion ({translation:.3f} m, {np.degrees(angle):.1f} deg)"
        if reason:
            return _identity_result(reason, T_base, **stats)
        return Registration(T_current_reference=T_base, trusted=True, reason="", T_estimate=T_base, **stats)


def register(
    reference: np.ndarray, current: np.ndarray, config: RegistrationConfig | None = None
) -> Registration:
    """GICP of ``reference`` (N, 3) onto ``current`` (M, 3), both in metres in one frame.

    Works in coordinates centred on the reference region (so rotations are about the region, not the far
    base origin), starts from the two centroids aligned, refits once without the reference points left far
    from the current cloud (``trim_factor``; the regions' ends never coincide) and checks the result.
    Returns a :class:`Registration`; ``T_current_reference`` is trustworthy only if ``trusted``.
    """
    return ReferenceRegion(reference, config).register(current)


# ------------------------------------------------------------------------------------ bounded correction


def correction_fraction(T: np.ndarray, rho: float, eps: float) -> float:
    """lambda = min(1, rho / (||Log T|| + eps))."""
    rho, eps = float(rho), float(eps)
    if not np.isfinite(rho) or rho < 0:
        raise ValueError(f"rho: expected a non-negative finite number, got {rho!r}")
    if not np.isfinite(eps) or eps <= 0:
        raise ValueError(f"eps: expected a positive finite number, got {eps!r}")
    return float(min(1.0, rho / (se3.norm(T) + eps)))


def bounded_correction(T: np.ndarray, rho: float, eps: float) -> np.ndarray:
    """T^lambda = Exp(lambda Log T) with lambda = min(1, rho / (||Log T|| + eps)). (4, 4) -> (4, 4)."""
    return se3.power(T, correction_fraction(T, rho, eps))


def remove_roll(T: np.ndarray, axis: np.ndarray, pivot: np.ndarray) -> np.ndarray:
    """T without its rotation about ``axis`` through ``pivot`` (swing-twist split; the twist is dropped).

    An arm region of ~100 points is a short band of a near-tube: its roll about the limb's own axis barely
    changes the registration cost, so GICP returns an arbitrary one (several degrees on sampled clouds), and
    it would swing targets that sit off the axis. The pivot keeps its estimated displacement.
    """
    T = np.asarray(T, dtype=np.float64)
    a = np.asarray(axis, dtype=np.float64)
    a = a / np.linalg.norm(a)
    pivot = np.asarray(pivot, dtype=np.float64)
    R = T[:3, :3]
    # The swing is the smallest rotation taking the axis where R takes it: R = swing @ twist(axis).
    b = R @ a
    v = np.array([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]])  # a x b
    c = float(a @ b)
    if c < -1.0 + 1e-9:  # the axis flipped: no unique swing; leave T as it is
        return T.copy()
    K = np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])
    swing = np.eye(3) + K + K @ K / (1.0 + c)
    out = np.eye(4)
    out[:3, :3] = swing
    out[:3, 3] = R @ pivot + T[:3, 3] - swing @ pivot
    return out


def remove_slide(T: np.ndarray, axis: np.ndarray, pivot: np.ndarray) -> np.ndarray:
    """T without the pivot's displacement along ``axis`` (its rotation and its motion across the axis kept).

    Along the arm a band of it shows where it was cut, not where the arm is: its end is the garment boundary,
    and that moves as the robot draws the sleeve on, or jumps when a frame's region is cut elsewhere. A
    registration's slide along the axis is that cut moving (measured on still arms in simulation: the
    adaptation's only large errors, 5-14 cm, were such slides), and following it would chase the robot's own
    progress. The arm's motion across its axis, which the band pins, is kept.
    """
    T = np.asarray(T, dtype=np.float64)
    a = np.asarray(axis, dtype=np.float64)
    a = a / np.linalg.norm(a)
    pivot = np.asarray(pivot, dtype=np.float64)
    d = T[:3, :3] @ pivot + T[:3, 3] - pivot
    out = T.copy()
    out[:3, 3] -= (d @ a) * a
    return out


def arm_centric_correction(
    T: np.ndarray, centre: np.ndarray, rho: float, eps: float
) -> tuple[np.ndarray, float]:
    """The bounded correction computed in the arm-centric frame (origin at ``centre``, base axes).

    The chunk's targets are expressed relative to the arm (the paper's arm-centric frame), so ||Log T|| is
    measured there: in the base frame a small rotation of the arm about itself would read as a large
    translation about the far-away base origin. Returns (T^lambda in the base frame, lambda).
    """
    shift = np.eye(4)
    shift[:3, 3] = np.asarray(centre, dtype=np.float64)
    local = se3.inverse(shift) @ np.asarray(T, dtype=np.float64) @ shift
    xi = se3.log(local)
    lam = float(min(1.0, float(rho) / (float(np.linalg.norm(xi)) + float(eps))))
    return shift @ se3.exp(lam * xi) @ se3.inverse(shift), lam


# ----------------------------------------------------------------------------------------- the adapter


@functools.cache
def warm_up_kernels() -> None:
    """Load (or, the first time on a machine, compile: tens of seconds) the compiled field and walk, once per
    process, on a small synthetic limb: an adapter is made at a trial's start, and its first 50 Hz step
    should not be the one that waits for the compiler."""
    rng = np.random.default_rng(0)
    s, a = rng.uniform(0.0, 0.6, 600), rng.uniform(0.0, np.pi, 600)
    limb = np.stack([s, 0.04 * np.cos(a), 0.04 * np.sin(a)], axis=1)
    source = int(np.argmin(s))
    u = KnnHeatField(limb, 1e-3).solve(source)
    extract_regions(limb, distance_like(u, 1e-3, source), source)


# What a protocol or a sweep may set at run time: the correction's bound and the registration's trust gate.
TUNABLE_AT_RUN_TIME = ("rho", "max_region_speed_m_s", "speed_slack_m")


@dataclass(frozen=True, kw_only=True)
class AdapterConfig:
    """The adaptation loop's settings.

    ``tau_m2`` the diffusion time; ``field_method`` "knn" (the run-time k-NN graph heat step, k = ``knn_k``) or
    "robust" (robust_laplacian every step: the straightforward reference); ``rho`` and ``eps`` bound the
    correction (||Log T|| in the twist norm, metres and radians together, as in the paper, measured in the
    arm-centric frame at the reference ROI's centroid); ``suppress_roll`` drops the registration's rotation
    about the ROI's own axis, which a near-tubular band cannot observe (see :func:`remove_roll`);
    ``lateral_init``: GICP starts from the two regions' centroids aligned across the arm's axis only, for the
    same reason along it (see :class:`ReferenceRegion`); ``suppress_slide`` drops the registration's
    displacement along that axis (see :func:`remove_slide`);
    ``max_region_speed_m_s`` and ``speed_slack_m``: a registration that would have the reference region
    move faster than this since the last trusted correction (plus the slack, the estimate's own noise) is
    not trusted: an arm does not jump centimetres between two frames 17 ms apart, a region cut from
    another stretch of the arm does. It needs the clouds' times (``t_s``); 0 switches the check off. An
    untrusted registration holds the chunk's last trusted correction (the identity at its start).
    ``shoulder_reset_m``: when no cloud point lies this close to the tracked shoulder estimate, the
    estimate falls back to the configured one; ``shoulder_track_max_m``: how far the tracked estimate may
    move from the configured shoulder (0: no tracking).
    """

    tau_m2: float = 1e-3
    field_method: str = "knn"
    knn_k: int = 8
    rho: float = 0.08
    eps: float = 1e-6
    shoulder_reset_m: float = 0.08
    shoulder_track_max_m: float = 0.02
    suppress_roll: bool = True
    lateral_init: bool = True
    suppress_slide: bool = True
    max_region_speed_m_s: float = 3.0
    speed_slack_m: float = 0.01
    region: ArmRegionConfig = field(default_factory=ArmRegionConfig)
    # One GICP pass in the loop: on 96-point bands the trimmed refit leaves the median error unchanged
    # (measured) and costs a third of the registration time.
    registration: RegistrationConfig = field(default_factory=lambda: RegistrationConfig(trim_factor=0.0))

    def __post_init__(self) -> None:
        tau = float(self.tau_m2)
        if not np.isfinite(tau) or tau <= 0:
            raise ValueError(f"tau_m2: expected a positive diffusion time (m^2), got {self.tau_m2!r}")
        object.__setattr__(self, "tau_m2", tau)
        if self.field_method not in ("knn", "robust"):
            raise ValueError(f"field_method: expected 'knn' or 'robust', got {self.field_method!r}")
        if int(self.knn_k) != self.knn_k or not 3 <= int(self.knn_k) <= 64:
            raise ValueError(f"knn_k: expected an integer in 3..64, got {self.knn_k!r}")
        for name, positive in (
            ("rho", False),
            ("eps", True),
            ("shoulder_reset_m", True),
            ("shoulder_track_max_m", False),
            ("max_region_speed_m_s", False),
            ("speed_slack_m", False),
        ):
            value = float(getattr(self, name))
            if not np.isfinite(value) or value < 0 or (positive and value == 0):
                raise ValueError(
                    f"{name}: expected a {'positive' if positive else 'non-negative'} number, got {value!r}"
                )
            object.__setattr__(self, name, value)

    def with_overrides(self, overrides: Mapping[str, float] | None) -> AdapterConfig:
        """This configuration with a protocol's (or a sweep's) bound and trust gate; only those may be set."""
        if not overrides:
            return self
        unknown = sorted(set(overrides) - set(TUNABLE_AT_RUN_TIME))
        if unknown:
            raise ValueError(
                f"adapter overrides: {unknown} (expected any of {', '.join(TUNABLE_AT_RUN_TIME)})"
            )
        return replace(self, **{k: float(v) for k, v in overrides.items()})


@dataclass(frozen=True)
class RegionEstimate:
    """The field and regions of one cloud: source index, phi (N,), the regions, the ROI's points (K, 3), the
    shoulder estimate the field's source was taken from, and the cloud's time (s; None: not given)."""

    source_index: int
    phi: np.ndarray
    regions: ArmRegions
    roi_points: np.ndarray
    field_ms: float
    region_ms: float
    shoulder_base_m: np.ndarray | None = None
    t_s: float | None = None
    field_parts_ms: dict[str, float] = field(default_factory=dict)  # the run-time field's own stages


@dataclass(frozen=True)
class AdaptationStep:
    """What one execution step returns to the controller.

    ``positions_base`` (K, 3): the pending position targets (this step's first) moved by ``T_applied``;
    ``orientations``: the chunk's orientations for them, untouched. ``registration`` is None at the step that
    set the reference. ``timings_ms``: field, region, registration, projection, total.
    """

    step_index: int
    positions_base: np.ndarray
    orientations: np.ndarray | None
    T_applied: np.ndarray
    lambda_: float
    registration: Registration | None
    roi_size: int
    region_complete: bool
    roi_indices: np.ndarray
    timings_ms: dict[str, float]


class TrajectoryAdapter:
    """Holds the current chunk's reference arm region and adapts its pending targets each execution step.

    Use: ``adapter = TrajectoryAdapter(shoulder_base_m=...)``; when a chunk is predicted,
    ``adapter.new_chunk(positions_base, orientations)``; then at every execution step l = 0..T_a-1,
    ``adapter.step(points_base)``. The first step after ``new_chunk`` takes its cloud's region of interest as
    the reference R_t (the chunk's frame; its correction is the identity) unless ``new_chunk`` was given the
    cloud the chunk was predicted from; every later step extracts R_{t+l} from its own cloud, registers R_t
    to it and moves the pending targets l..T_a-1 by T^lambda.

    Where the shoulder source comes from: ``shoulder_base_m`` is a parameter — the simulator's shoulder
    landmark, or on the rig the shoulder position from the session's calibration (the participant's seated
    pose measured once). The field's source is the cloud point nearest to the current estimate. Each trusted
    registration then carries the estimate along (shoulder <- T_{t->t+l} applied to the chunk's shoulder),
    kept within ``shoulder_track_max_m`` (2 cm) of the configured position: T is the local motion of the
    region near the garment boundary, and carried ~30 cm to the shoulder its rotation errors (degrees, on a
    near-tubular band) and the arm's own rotation about the shoulder would walk the estimate off the
    shoulder (measured: 5-8 cm of drift over 5 s unclamped, enough to move the source off the cap); a seated
    participant's shoulder itself moves only centimetres. If no cloud point lies within
    ``shoulder_reset_m`` of the estimate, it falls back to the configured position. ``set_shoulder``
    replaces it (e.g. from a body tracker).
    """

    def __init__(self, *, shoulder_base_m: np.ndarray, config: AdapterConfig | None = None) -> None:
        self.config = config or AdapterConfig()
        warm_up_kernels()  # the compiled field and walk are ready before the first frame needs them
        self._shoulder_calibrated = self._check_shoulder(shoulder_base_m)
        self.shoulder_base_m = self._shoulder_calibrated.copy()
        self._chunk_positions: np.ndarray | None = None
        self._chunk_orientations: np.ndarray | None = None
        self._reference: RegionEstimate | None = None
        self._reference_shoulder = self.shoulder_base_m.copy()
        self._direction_hint: np.ndarray | None = None
        self._prepared_reference: ReferenceRegion | None = None
        # the chunk's last trusted registration (before the bound) and its cloud's time
        self._held_T = np.eye(4)
        self._held_t: float | None = None
        self._step = 0

    @staticmethod
    def _check_shoulder(shoulder: np.ndarray) -> np.ndarray:
        s = np.asarray(shoulder, dtype=np.float64).reshape(-1)
        if s.shape != (3,) or not np.all(np.isfinite(s)):
            raise ValueError(f"shoulder_base_m: expected 3 finite floats, got {shoulder!r}")
        return s

    def set_shoulder(self, shoulder_base_m: np.ndarray) -> None:
        """Replace the shoulder estimate (and the fallback it resets to)."""
        self._shoulder_calibrated = self._check_shoulder(shoulder_base_m)
        self.shoulder_base_m = self._shoulder_calibrated.copy()

    def _track_shoulder(self, T: np.ndarray) -> np.ndarray:
        """The chunk's shoulder carried by T, kept within ``shoulder_track_max_m`` of the configured one."""
        moved = se3.transform_points(T, self._reference_shoulder[None])[0]
        offset = moved - self._shoulder_calibrated
        limit = self.config.shoulder_track_max_m
        dist = float(np.linalg.norm(offset))
        if dist > limit:
            moved = self._shoulder_calibrated + (offset * (limit / dist) if dist > 0 else 0.0)
        return moved

    @property
    def reference(self) -> RegionEstimate | None:
        return self._reference

    # ------------------------------------------------------------------------------ regions

    def estimate_regions(self, points_base: np.ndarray, t_s: float | None = None) -> RegionEstimate:
        """Field, U and R of one cloud (N, 3) in the base frame, from the current shoulder estimate; ``t_s``
        the cloud's time (its exposure), for the speed check."""
        points = _check_cloud(points_base, "points_base")
        t_s = None if t_s is None else float(t_s)
        cfg = self.config
        t0 = time.perf_counter()
        if len(points) < max(2 * cfg.knn_k, 16):  # nothing to see (arm out of the crop box, camera dropout)
            n = len(points)
            regions = ArmRegions(
                uncovered_mask=np.zeros(n, dtype=bool),
                roi_indices=np.zeros(0, dtype=np.int64),
                axis_points=np.zeros((0, 3)),
                axis_direction=np.array([1.0, 0.0, 0.0]),
                axial_m=np.full(n, np.nan),
                boundary_reached=False,
                complete=False,
            )
            return RegionEstimate(
                -1,
                np.zeros(n),
                regions,
                np.zeros((0, 3)),
                (time.perf_counter() - t0) * 1e3,
                0.0,
                self.shoulder_base_m.copy(),
                t_s,
            )
        dist = np.linalg.norm(points - self.shoulder_base_m, axis=1)
        source = int(np.argmin(dist))
        if dist[source] > cfg.shoulder_reset_m:
            self.shoulder_base_m = self._shoulder_calibrated.copy()
            source = int(np.argmin(np.linalg.norm(points - self.shoulder_base_m, axis=1)))
        field_parts: dict[str, float] = {}
        if cfg.field_method == "knn":
            heat = KnnHeatField(points, cfg.tau_m2, cfg.knn_k)
            u = heat.solve(source)
            field_parts = heat.timings_ms
        else:
            u = diffuse(points, source, cfg.tau_m2)
        phi = distance_like(u, cfg.tau_m2, source)
        t1 = time.perf_counter()
        regions = extract_regions(points, phi, source, cfg.region, direction_hint=self._direction_hint)
        t2 = time.perf_counter()
        if regions.complete and regions.shoulder_direction is not None:
            # The arm leaves the shoulder in nearly the same direction 20 ms later: seed the next frame's
            # start with it (clutter at the shoulder, the torso, can pull an unseeded start off the arm).
            self._direction_hint = regions.shoulder_direction
        return RegionEstimate(
            source_index=source,
            phi=phi,
            regions=regions,
            roi_points=points[regions.roi_indices],
            field_ms=(t1 - t0) * 1e3,
            region_ms=(t2 - t1) * 1e3,
            shoulder_base_m=self.shoulder_base_m.copy(),
            t_s=t_s,
            field_parts_ms=field_parts,
        )

    # ------------------------------------------------------------------------------ the loop

    def set_reference(
        self,
        points_base: np.ndarray | None = None,
        *,
        estimate: RegionEstimate | None = None,
        t_s: float | None = None,
    ) -> RegionEstimate:
        """Take the reference region R_t from the cloud the chunk was predicted from (the controller's hook;
        ``t_s`` its time), or install ``estimate``, that cloud's regions computed earlier (an asynchronous
        adapter estimates them while the chunk is being predicted)."""
        if (points_base is None) == (estimate is None):
            raise ValueError("set_reference: expected exactly one of points_base and estimate")
        self._install_reference(estimate if estimate is not None else self.estimate_regions(points_base, t_s))
        return self._reference

    def _install_reference(self, estimate: RegionEstimate) -> None:
        self._reference = estimate
        shoulder = estimate.shoulder_base_m
        self._reference_shoulder = (self.shoulder_base_m if shoulder is None else shoulder).copy()
        self._prepared_reference = None
        self._held_T, self._held_t = np.eye(4), estimate.t_s

    def correction(
        self, points_base: np.ndarray, t_s: float | None = None
    ) -> tuple[np.ndarray, dict[str, object]]:
        """T^lambda (4, 4) for the newest cloud (``t_s`` its time) against the reference region, and
        diagnostics.

        Without a reference yet, this cloud becomes the reference and the correction is the identity.
        Diagnostics: T (the transform the correction bounds: the registration's when trusted, else the
        chunk's last trusted one, ``held``), lambda, trusted, reason, converged, inliers, rmse_m, fitness,
        roi_size, region_complete, roi_indices and timings_ms.
        """
        return self.correction_for(self.estimate_regions(points_base, t_s))

    def correction_for(self, estimate: RegionEstimate) -> tuple[np.ndarray, dict[str, object]]:
        """:meth:`correction` of a cloud whose regions are already estimated (the estimate of the newest cloud
        can so be registered again against a new chunk's reference without estimating it twice)."""
        cfg = self.config
        t_start = time.perf_counter()
        timings = {
            "field": estimate.field_ms,
            "region": estimate.region_ms,
            "registration": 0.0,
            "projection": 0.0,
            **{f"field_{k}": v for k, v in estimate.field_parts_ms.items()},
        }
        diag: dict[str, object] = {
            "roi_size": len(estimate.regions.roi_indices),
            "region_complete": estimate.regions.complete,
            "roi_indices": estimate.regions.roi_indices,
        }
        if self._reference is None:
            self._install_reference(estimate)
            self._reference_shoulder = self.shoulder_base_m.copy()
            T_lambda = np.eye(4)
            diag.update(
                T=np.eye(4), lambda_=0.0, trusted=True, held=False, reason="reference set", registration=None
            )
        else:
            t_reg = time.perf_counter()
            if self._prepared_reference is None:
                self._prepared_reference = ReferenceRegion(
                    self._reference.roi_points,
                    cfg.registration,
                    axis=self._reference.regions.axis_direction if cfg.lateral_init else None,
                )
            reg = self._prepared_reference.register(estimate.roi_points)
            timings["registration"] = (time.perf_counter() - t_reg) * 1e3
            t_proj = time.perf_counter()
            T = reg.T_current_reference
            centre = (
                self._reference.roi_points.mean(axis=0) if len(self._reference.roi_points) else np.zeros(3)
            )
            trusted, reason = reg.trusted, reg.reason
            axis = self._reference.regions.axis_direction
            if cfg.suppress_roll and trusted:
                T = remove_roll(T, axis, centre)
            if cfg.suppress_slide and trusted:
                T = remove_slide(T, axis, centre)
            if trusted:
                reason = self._too_fast(T, estimate.t_s)
                trusted = not reason
            if trusted:
                self._held_T, self._held_t = T, estimate.t_s
                self.shoulder_base_m = self._track_shoulder(T)
            else:
                T = self._held_T
            T_lambda, lam = arm_centric_correction(T, centre, cfg.rho, cfg.eps)
            timings["projection"] = (time.perf_counter() - t_proj) * 1e3
            diag.update(
                T=T,
                lambda_=lam,
                trusted=trusted,
                held=not trusted,
                reason=reason,
                converged=reg.converged,
                inliers=reg.inliers,
                rmse_m=reg.rmse_m,
                fitness=reg.fitness,
                registration=reg,
            )
        # the estimate's own time counts (it was spent on this cloud, now or when it was first estimated)
        timings["total"] = (time.perf_counter() - t_start) * 1e3 + estimate.field_ms + estimate.region_ms
        diag["timings_ms"] = timings
        return T_lambda, diag

    def _too_fast(self, T: np.ndarray, t_s: float | None) -> str:
        """Why T moves the reference region faster than an arm can since the last trusted correction ("" if
        it does not, or if either time is unknown). Called only with a reference installed."""
        cfg = self.config
        if cfg.max_region_speed_m_s == 0 or t_s is None or self._held_t is None:
            return ""
        ref = self._reference.roi_points
        step = se3.transform_points(T, ref) - se3.transform_points(self._held_T, ref)
        moved = float(np.sqrt(np.mean(np.sum(step**2, axis=1))))  # RMS over the region's points
        dt = max(t_s - self._held_t, 0.0)
        allowed = cfg.speed_slack_m + cfg.max_region_speed_m_s * dt
        if moved <= allowed:
            return ""
        return (
            f"too fast: the region would move {moved:.3f} m in {dt:.3f} s "
            f"(at most {allowed:.3f} m at {cfg.max_region_speed_m_s:g} m/s)"
        )

    def new_chunk(
        self,
        positions_base: np.ndarray,
        orientations: np.ndarray | None = None,
        points_base: np.ndarray | None = None,
        t_s: float | None = None,
    ) -> RegionEstimate | None:
        """Start a chunk: (T_a, 3) position targets (base frame) and their orientations (T_a, ...), kept as is.

        With ``points_base`` (the cloud the chunk was predicted from, ``t_s`` its time) the reference region
        is taken now; otherwise from the next ``step``'s cloud.
        """
        positions = np.asarray(positions_base, dtype=np.float64)
        if positions.ndim != 2 or positions.shape[1] != 3 or len(positions) == 0:
            raise ValueError(f"positions_base: expected (T_a, 3) with T_a >= 1, got {positions.shape}")
        if orientations is not None:
            orientations = np.asarray(orientations)
            if len(orientations) != len(positions):
                raise ValueError(f"orientations: expected {len(positions)} entries, got {len(orientations)}")
        self._chunk_positions = positions.copy()
        self._chunk_orientations = None if orientations is None else orientations.copy()
        self._reference = None
        self._prepared_reference = None
        self._held_T, self._held_t = np.eye(4), None
        self._step = 0
        if points_base is not None:
            return self.set_reference(points_base, t_s=t_s)
        return None

    def step(self, points_base: np.ndarray, t_s: float | None = None) -> AdaptationStep:
        """One execution step on the newest cloud (N, 3; ``t_s`` its time): the adapted pending targets and
        diagnostics."""
        if self._chunk_positions is None:
            raise RuntimeError("step() before new_chunk(): there is no chunk to adapt")
        if self._step >= len(self._chunk_positions):
            raise RuntimeError(f"the chunk has {len(self._chunk_positions)} steps; call new_chunk() for more")
        t0 = time.perf_counter()
        T_lambda, diag = self.correction(points_base, t_s)
        t1 = time.perf_counter()
        pending = self._chunk_positions[self._step :]
        adapted = se3.transform_points(T_lambda, pending)
        timings = dict(diag["timings_ms"])  # type: ignore[arg-type]
        timings["projection"] += (time.perf_counter() - t1) * 1e3
        timings["total"] = (time.perf_counter() - t0) * 1e3
        out = AdaptationStep(
            step_index=self._step,
            positions_base=adapted,
            orientations=None if self._chunk_orientations is None else self._chunk_orientations[self._step :],
            T_applied=T_lambda,
            lambda_=float(diag["lambda_"]),  # type: ignore[arg-type]
            registration=diag["registration"],  # type: ignore[arg-type]
            roi_size=int(diag["roi_size"]),  # type: ignore[arg-type]
            region_complete=bool(diag["region_complete"]),
            roi_indices=diag["roi_indices"],  # type: ignore[arg-type]
            timings_ms=timings,
        )
        self._step += 1
        return out
