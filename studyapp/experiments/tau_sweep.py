"""The diffusion-time study (Fig. 6): randomised synthetic frame pairs, both metrics at each tau, tidy rows.

A trial is one random scene (body model, arm pose within the study's joint ranges, garment boundary, rim gap
and wrinkles, torso or not, depth noise 0-2 mm) rendered twice: the reference frame and the current frame
after a random rigid motion of the arm and garment (up to 5 cm and 10 degrees about the garment boundary).
The same trials serve every tau (common random numbers: the differences between taus are not sampling
noise). Each row holds the paper's two metrics (``scalar_rmse``, ``registration_rmse`` in metres) and, as
the synthetic ground truth allows, the ROI's purity and the transform's error against the true motion.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor
from typing import Any

import numpy as np

DEFAULT_TAUS_M2: tuple[float, ...] = (1e-4, 3e-4, 1e-3, 3e-3, 1e-2, 3e-2, 1e-1)
COLUMNS: tuple[str, ...] = (
    "tau",
    "trial",
    "scalar_rmse",
    "registration_rmse",
    "registration_trusted",
    "translation_error_mm",
    "rotation_error_deg",
    "roi_size_reference",
    "roi_size_current",
    "roi_purity_reference",
    "roi_purity_current",
    "motion_translation_mm",
    "motion_rotation_deg",
    "noise_m",
    "torso",
    "body_model",
    "field_method",
    "seed",
)


@dataclasses.dataclass(frozen=True)
class _Trial:
    index: int
    reference: Any  # SyntheticFrame
    current: Any
    T_true: np.ndarray
    pivot: np.ndarray
    noise_m: float
    torso: bool
    body_model: str


def make_trial(seed: int, index: int) -> _Trial:
    """Trial ``index`` of the sweep seeded ``seed``: two labelled frames and the true motion between them."""
    from hardware.sim.synthetic_arm import (
        BODY_MODEL_SCALES,
        ArmGeometry,
        SensorConfig,
        SyntheticArmScene,
        random_garment,
        random_pose,
        random_rigid_motion,
    )

    rng = np.random.default_rng([seed, index])
    body = sorted(BODY_MODEL_SCALES)[int(rng.integers(len(BODY_MODEL_SCALES)))]
    noise = float(rng.choice([0.0, 0.001, 0.002]))
    torso = bool(rng.integers(2))
    scene = SyntheticArmScene(
        geometry=ArmGeometry.for_body_model(body),
        garment=random_garment(rng),
        sensor=SensorConfig(noise_m=noise),
        torso=torso,
        seed=int(rng.integers(2**31)),
    )
    pose = random_pose(rng)
    reference = scene.render(pose, seed=int(rng.integers(2**31)))
    # Pivot the motion about the garment boundary band (where the robot works), as seen in the reference.
    band = reference.boundary_band_mask(96)
    pivot = reference.points_base[band].mean(axis=0) if band.any() else reference.landmarks_base["elbow"]
    T_true = random_rigid_motion(
        rng, max_translation_m=0.05, max_rotation_rad=np.deg2rad(10.0), pivot_base_m=pivot
    )
    current = scene.render(pose, T_base_motion=T_true, seed=int(rng.integers(2**31)))
    return _Trial(index, reference, current, T_true, pivot, noise, torso, body)


def _source(frame: Any) -> int:
    return int(np.argmin(np.linalg.norm(frame.points_base - frame.landmarks_base["shoulder"], axis=1)))


def _purity(frame: Any, roi: np.ndarray) -> float:
    if len(roi) == 0:
        return 0.0
    return float(frame.boundary_band_mask(2 * len(roi))[roi].mean())


def trial_rows(trial: _Trial, taus: Sequence[float], field_method: str, seed: int) -> list[dict[str, Any]]:
    """The rows of one trial, one per tau."""
    from policies import se3
    from policies.tau_study import tau_metrics

    rows = []
    ref, cur = trial.reference, trial.current
    for tau in taus:
        m = tau_metrics(
            ref.points_base, _source(ref), cur.points_base, _source(cur), tau, field_method=field_method
        )
        T = m.registration.T_current_reference
        c = trial.pivot[None]
        rows.append(
            {
                "tau": float(tau),
                "trial": trial.index,
                "scalar_rmse": m.scalar_rmse,
                "registration_rmse": m.registration_rmse_m,
                "registration_trusted": bool(m.registration.trusted),
                "translation_error_mm": 1e3
                * float(np.linalg.norm(se3.transform_points(T, c) - se3.transform_points(trial.T_true, c))),
                "rotation_error_deg": float(
                    np.degrees(se3.rotation_angle_rad(se3.inverse(T) @ trial.T_true))
                ),
                "roi_size_reference": len(m.reference.regions.roi_indices),
                "roi_size_current": len(m.current.regions.roi_indices),
                "roi_purity_reference": _purity(ref, m.reference.regions.roi_indices),
                "roi_purity_current": _purity(cur, m.current.regions.roi_indices),
                "motion_translation_mm": 1e3
                * float(np.linalg.norm(se3.transform_points(trial.T_true, c) - c)),
                "motion_rotation_deg": float(np.degrees(se3.rotation_angle_rad(trial.T_true))),
                "noise_m": trial.noise_m,
                "torso": trial.torso,
                "body_model": trial.body_model,
                "field_method": field_method,
                "seed": seed,
            }
        )
    return rows


def _run_trial(args: tuple[int, int, tuple[float, ...], str]) -> list[dict[str, Any]]:
    seed, index, taus, field_method = args
    from studyapp.runtime import single_threaded_blas

    single_threaded_blas()
    return trial_rows(make_trial(seed, index), taus, field_method, seed)


def run_tau_sweep(
    *,
    taus: Sequence[float] = DEFAULT_TAUS_M2,
    trials: int = 50,
    seed: int = 0,
    field_method: str = "robust",
    workers: int = 1,
    progress: Callable[[int, int], None] | None = None,
):
    """All rows of the sweep as a pandas DataFrame with :data:`COLUMNS` (tidy: one row per tau and trial)."""
    import pandas as pd

    taus = tuple(float(t) for t in taus)
    if not taus or any(not np.isfinite(t) or t <= 0 for t in taus):
        raise ValueError(f"taus: expected positive diffusion times (m^2), got {taus!r}")
    if int(trials) < 1:
        raise ValueError(f"trials: expected at least 1, got {trials!r}")
    if field_method not in ("robust", "knn"):
        raise ValueError(f"field_method: expected 'robust' or 'knn', got {field_method!r}")
    jobs = [(int(seed), i, taus, field_method) for i in range(int(trials))]
    rows: list[dict[str, Any]] = []
    if workers <= 1:
        from studyapp.runtime import single_threaded_blas

        single_threaded_blas()
        for done, job in enumerate(jobs, start=1):
            rows.extend(_run_trial(job))
            if progress is not None:
                progress(done, len(jobs))
    else:
        with ProcessPoolExecutor(max_workers=int(workers)) as pool:
            for done, result in enumerate(pool.map(_run_trial, jobs), start=1):
                rows.extend(result)
                if progress is not None:
                    progress(done, len(jobs))
    frame = pd.DataFrame(rows, columns=list(COLUMNS))
    return frame.sort_values(["tau", "trial"], kind="stable").reset_index(drop=True)


def summarise(frame) -> Any:
    """Mean and standard deviation of both metrics per tau (what Fig. 6 plots), plus trust and purity."""
    grouped = frame.groupby("tau")
    out = grouped.agg(
        scalar_rmse_mean=("scalar_rmse", "mean"),
        scalar_rmse_std=("scalar_rmse", "std"),
        registration_rmse_mean=("registration_rmse", "mean"),
        registration_rmse_std=("registration_rmse", "std"),
        trusted_fraction=("registration_trusted", "mean"),
        roi_purity_mean=("roi_purity_current", "mean"),
        translation_error_mm_median=("translation_error_mm", "median"),
        trials=("trial", "nunique"),
    )
    return out.reset_index()


def timed_sweep(**kwargs) -> tuple[Any, float]:
    """:func:`run_tau_sweep` and its wall time in seconds."""
    t0 = time.perf_counter()
    frame = run_tau_sweep(**kwargs)
    return frame, time.perf_counter() - t0
