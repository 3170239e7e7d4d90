"""Seeded synthetic trial tables in the export's schema, for the analysis and report tests (not a test module)."""

from __future__ import annotations

import numpy as np
import pandas as pd

METHODS = {
    "ours": "Ours",
    "ours_no_ta": "Ours w/o TA",
    "dp3": "DP3",
    "dp3_ta": "DP3 + TA",
    "dp_image": "DP-image",
    "diff_mpc": "Diff-MPC",
    "bc_lstm": "BC-LSTM",
}
GARMENTS = ("vest", "shirt", "windbreaker")
MOTIONS = ("up_and_down", "side_to_side", "back_and_forth", "waving", "phone_use", "object_receiving")
# Mean dressing ratio, success probability and mean rating level (0 best) per method.
EFFECTS = {
    "ours": (0.9, 0.95, 0.6),
    "ours_no_ta": (0.8, 0.9, 1.5),
    "dp3": (0.65, 0.8, 2.0),
    "dp3_ta": (0.7, 0.85, 1.8),
    "dp_image": (0.35, 0.5, 3.0),
    "diff_mpc": (0.25, 0.4, 3.5),
    "bc_lstm": (0.5, 0.6, 2.5),
}


def provenance(**overrides) -> dict:
    base = {
        "study": "synthetic",
        "protocol": "canonical_motion",
        "protocol_kind": "human",
        "protocol_sha256": "ab" * 32,
        "seed": 7,
        "software_version": "0.1.0",
        "exported_at": "2026-01-01T00:00:00Z",
        "methods": list(METHODS),
        "method_labels": dict(METHODS),
        "method_codes": {m: chr(ord("A") + i) for i, m in enumerate(METHODS)},
        "garments": list(GARMENTS),
        "motions": list(MOTIONS),
        "checkpoints": {m: (f"{i:02d}" * 32 if m != "diff_mpc" else None) for i, m in enumerate(METHODS)},
        "deidentified": True,
        "n_planned_trials": 252,
    }
    base.update(overrides)
    return base


def canonical_trials(seed: int = 0, n_participants: int = 9) -> pd.DataFrame:
    """A completed canonical-motion study: participants x 4 condition blocks x 7 methods, human ratings."""
    rng = np.random.default_rng(seed)
    rows = []
    trial_id = 0
    for p in range(n_participants):
        garments = [GARMENTS[(p + k) % 3] for k in range(2)]
        motions = [MOTIONS[(2 * p + k) % 6] for k in range(2)]
        conditions = [(g, m) for g in garments for m in motions]
        for block, (garment, motion) in enumerate(conditions, start=1):
            order = rng.permutation(len(METHODS))
            for position, mi in enumerate(order, start=1):
                method = list(METHODS)[mi]
                mean_ratio, p_success, mean_level = EFFECTS[method]
                success = bool(rng.random() < p_success)
                ratio = (
                    float(np.clip(rng.normal(mean_ratio, 0.12), 0, 1))
                    if success
                    else float(rng.uniform(0, 0.2))
                )
                ratio = round(ratio, 3)
                fom = int(np.clip(round(rng.normal(mean_level, 1.0)), 0, 5))
                com = int(np.clip(round(rng.normal(mean_level, 1.0)), 0, 5))
                trial_id += 1
                rows.append(
                    {
                        "study": "synthetic",
                        "protocol": "canonical_motion",
                        "protocol_kind": "human",
                        "participant": f"P{p + 1:02d}",
                        "participant_slot": p + 1,
                        "sex": "f" if p < 3 else "m",
                        "block": block,
                        "order": position,
                        "trial_id": trial_id,
                        "garment": garment,
                        "motion": motion,
                        "method": method,
                        "method_label": METHODS[method],
                        "method_code": chr(ord("A") + mi),
                        "speed_rad_s": np.nan,
                        "amplitude_cm": np.nan,
                        "frequency_hz": np.nan,
                        "body_model": None,
                        "motion_seed": 1000 * (p + 1) + block,
                        "status": "completed",
                        "attempt": 1,
                        "n_attempts": 1,
                        "termination_reason": "dressing_complete" if ratio > 0.95 else "stall",
                        "covered_arm_length_cm": round(ratio * 60.0, 3),
                        "dressing_ratio": ratio,
                        "insertion_success": success,
                        "freedom_of_movement": round(1.0 - 0.2 * fom, 1),
                        "comfort": round(1.0 - 0.2 * com, 1),
                        "freedom_of_movement_level": fom,
                        "comfort_level": com,
                        "simulated": False,
                        "ratings_simulated": False,
                        "backend": "real",
                        "tier": None,
                        "started_at": "2026-01-01T10:00:00Z",
                        "ended_at": "2026-01-01T10:01:00Z",
                        "duration_s": 60.0,
                    }
                )
    return pd.DataFrame(rows)


def make_pending(trials: pd.DataFrame, mask) -> pd.DataFrame:
    """Mark the rows in ``mask`` as planned but not run: status pending, every outcome empty."""
    out = trials.copy()
    outcome_cols = [
        "attempt",
        "n_attempts",
        "termination_reason",
        "covered_arm_length_cm",
        "dressing_ratio",
        "insertion_success",
        "freedom_of_movement",
        "comfort",
        "freedom_of_movement_level",
        "comfort_level",
        "started_at",
        "ended_at",
        "duration_s",
    ]
    out = out.astype({c: object for c in outcome_cols})
    out.loc[mask, outcome_cols] = None
    out.loc[mask, "status"] = "pending"
    return out


def capability_trials(seed: int = 0) -> pd.DataFrame:
    """A capability test: 2 planes x 5 amplitudes x 5 frequencies x 3 repetitions with Ours only."""
    rng = np.random.default_rng(seed)
    rows = []
    for plane in ("swing_horizontal", "swing_vertical"):
        for amp in (20.0, 40.0, 60.0, 80.0, 100.0):
            for freq in (0.2, 0.4, 0.6, 0.8, 1.0):
                for rep in range(3):
                    hard = amp >= 80 and freq >= 0.8
                    ratio = float(np.clip(rng.normal(0.6 if hard else 0.95, 0.05), 0, 1))
                    rows.append(
                        {
                            "participant": f"P{rep + 1:02d}",
                            "block": 1,
                            "method": "ours",
                            "motion": plane,
                            "garment": "shirt",
                            "amplitude_cm": amp,
                            "frequency_hz": freq,
                            "status": "completed",
                            "dressing_ratio": round(ratio, 3),
                            "insertion_success": True,
                            "simulated": False,
                        }
                    )
    return pd.DataFrame(rows)


def sim_benchmark_trials(seed: int = 0, per_cell: int = 6, paired: bool = False) -> pd.DataFrame:
    """A small simulation benchmark: 7 methods x 3 speeds x per_cell randomised trials, no participants;
    ``paired``: every method of a speed runs the same scenarios (one virtual participant x block each), as
    the protocol's schedule does."""
    rng = np.random.default_rng(seed)
    rows = []
    for method, (mean_ratio, p_success, _) in EFFECTS.items():
        for speed in (0.0, 1.0, 2.0):
            for i in range(per_cell):
                success = bool(rng.random() < p_success - (0.1 * speed if method != "ours" else 0.0))
                ratio = float(np.clip(rng.normal(mean_ratio - 0.05 * speed, 0.05), 0, 1)) if success else 0.1
                rows.append(
                    {
                        "participant": f"P{1 + i % 4:02d}" if paired else None,
                        "block": int(speed) * per_cell + i if paired else None,
                        "method": method,
                        "method_label": METHODS[method],
                        "garment": GARMENTS[i % 3],
                        "motion": "displace_000" if i % 2 else "rotate_cw",
                        "body_model": "male_slim",
                        "speed_rad_s": speed,
                        "status": "completed",
                        "dressing_ratio": round(ratio, 3),
                        "insertion_success": success,
                        "simulated": True,
                        "ratings_simulated": None,
                        "protocol_kind": "sim_benchmark",
                    }
                )
                if paired:  # how it ended: dressed, or a protective stop / the step cap short of the shoulder
                    end = "dressing_complete" if success else ("safety_force" if i % 2 else "step_cap")
                    rows[-1]["termination_reason"] = end
    return pd.DataFrame(rows)


def tau_sweep(seed: int = 0, trials: int = 10) -> pd.DataFrame:
    rng = np.random.default_rng(seed)
    rows = []
    for tau in (1e-4, 1e-3, 1e-2, 1e-1):
        for t in range(trials):
            rows.append(
                {
                    "tau": tau,
                    "trial": t,
                    "scalar_rmse": abs(rng.normal(0.05, 0.01)),
                    "registration_rmse": abs(rng.normal(0.004, 0.001)),
                }
            )
    return pd.DataFrame(rows)
