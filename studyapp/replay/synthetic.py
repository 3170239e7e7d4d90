"""Seeded, deterministic recordings written with the runner's own Recorder, for tests, snapshots and `bench replay`.

A made-up trial of an arm along the base frame's x axis: a static insertion, then an arm swinging up and down
while the sleeve advances. Every stream and event the control loop writes (studyapp/runner/loop.py: telemetry per
tick, adaptation per fresh/held correction, a cloud at each chunk install, phase / contact / safety / stop events,
trial_finished) is written with the same keys and shapes, so the replay layer reads what a trial writes.
``extended=True`` adds what the recording is to carry next (per-tick dressing_ratio, stall_s, late and
correction_state; the adaptation's roi_points_base); ``extended=False`` is a recording as trials wrote them
before. The replay layer never calls this module.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from studyapp.recording import MANIFEST, Recorder
from studyapp.replay.timeline import CORRECTION_CODES

CONTROL_RATE_HZ = 60.0
TICKS_PER_STEP = 4  # an execution step is one action at 15 Hz: 4 control ticks at 60 Hz
CHUNK_TICKS = 16  # a chunk every T_a = 4 actions
T_INSERT_S = 1.5
LIMITS = {
    "device_timeout_s": 0.5,
    "max_joint_momentum_kgms": 20.0,
    "max_tool_force_n": 120.0,
    "stall_min_motion_m": 0.01,
    "stall_timeout_s": 5.0,
}
ENDS = ("dressing_complete", "step_cap", "safety_force", "invalid_contact", "operator_stop", "stall")


@dataclass(frozen=True, kw_only=True)
class SyntheticTrial:
    """What the made-up trial does: its length, how it ends, what it carries."""

    steps: int = 120  # execution steps (15 Hz); the trial lasts steps * 4 control ticks at 60 Hz
    end: str = "step_cap"  # one of ENDS; the end happens at the last tick
    seed: int = 0
    points: int = 1024  # points per cloud
    use_adaptation: bool = True
    extended: bool = True  # carry the fields recordings are to carry next
    held_from_s: float | None = 2.0  # the adaptation holds (not trusted) from here for 0.5 s
    stale_at_s: float | None = 3.0  # the chunk runs out for 4 ticks here
    contact_at_s: float | None = None  # an invalid contact that does not end the trial
    chunk_rows: int = 64

    def __post_init__(self) -> None:
        if self.end not in ENDS:
            raise ValueError(f"end: expected one of {ENDS}, got {self.end!r}")
        if self.steps < 4:
            raise ValueError(f"steps: expected >= 4, got {self.steps}")
        if self.points < 16:
            raise ValueError(f"points: expected >= 16, got {self.points}")


def _pose(p: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, 3] = p
    return T


def _arm_points(rng: np.random.Generator, n: int, lift_m: float, covered: float) -> np.ndarray:
    """(n, 3) points of an arm from shoulder (x = 0.1) to hand (x = 0.7) lifted by ``lift_m``, and a sleeve tube
    around the hand's side, covering ``covered`` of it."""
    n_sleeve = n // 3
    n_arm = n - n_sleeve
    u = rng.random(n_arm)
    angle = rng.random(n_arm) * 2 * math.pi
    x = 0.1 + 0.6 * u
    arm = np.stack(
        [x, 0.30 + 0.045 * np.cos(angle), 0.40 - 0.15 * u + lift_m * u + 0.045 * np.sin(angle)], axis=1
    )
    start = 0.7 - 0.6 * max(covered, 0.05)
    us = rng.random(n_sleeve)
    a2 = rng.random(n_sleeve) * 2 * math.pi
    xs = start + (0.78 - start) * us
    ux = (xs - 0.1) / 0.6
    sleeve = np.stack(
        [xs, 0.30 + 0.075 * np.cos(a2), 0.40 - 0.15 * ux + lift_m * ux + 0.075 * np.sin(a2)], axis=1
    )
    return np.concatenate([arm, sleeve]).astype(np.float32)


def write_synthetic_recording(
    path: Path, trial: SyntheticTrial = SyntheticTrial(), *, meta: dict[str, Any] | None = None
) -> str:
    """Write a sealed recording of `trial` into `path` (which must not exist); return its sha256."""
    rng = np.random.default_rng(trial.seed)
    dt = 1.0 / CONTROL_RATE_HZ
    ticks = trial.steps * TICKS_PER_STEP
    base_meta: dict[str, Any] = {
        "trial_id": 1,
        "attempt_id": 1,
        "method": "synthetic",
        "use_adaptation": trial.use_adaptation,
        "backend": "synthetic",
        "tier": "synthetic",
        "pacing": "lockstep",
        "control_rate_hz": CONTROL_RATE_HZ,
        "limits": dict(LIMITS),
        "end_on_invalid_contact": True,
        "synthetic": {"seed": trial.seed, "steps": trial.steps, "end": trial.end},
    }
    rec = Recorder(path, {**base_meta, **(meta or {})}, chunk_rows=trial.chunk_rows)
    # the tick the trial ends in: a safety or operator stop ends before that tick is recorded (as in the loop)
    last = ticks - 1
    stops_before_record = trial.end in ("safety_force", "operator_stop", "stall")
    inserted_at = round(T_INSERT_S / dt)
    peak_force = 0.0
    ratio = 0.0
    stall_s = 0.0
    contacts = 0
    held_T = np.eye(4)
    for i in range(ticks):
        t = i * dt
        motion = i >= inserted_at
        progress = (i - inserted_at) / max(last - inserted_at, 1) if motion else 0.0
        lift = 0.05 * math.sin(2 * math.pi * 0.5 * (t - T_INSERT_S)) if motion else 0.0
        if trial.end == "dressing_complete":
            ratio = min(1.0, 1.02 * progress)
        elif trial.end == "stall":
            ratio = min(0.35, 3 * progress)  # stuck a third of the way up (give it >= 110 steps to stall 5 s)
        else:
            ratio = 0.9 * progress
        x = 0.78 - 0.6 * ratio if motion else 0.78 + 0.1 * (1 - i / max(inserted_at, 1))
        stall_s = stall_s + dt if trial.end == "stall" and ratio >= 0.35 else 0.0
        tcp = np.array([x, 0.30, 0.40 - 0.15 * ratio + lift * ratio])
        force = 4.0 + 6.0 * abs(lift) * 20 + rng.normal(0, 0.8)
        if trial.end == "safety_force" and i >= last - 30:
            # the sleeve catches: the force climbs to just under its limit, and over it in the last tick
            force = min(force + (i - (last - 30)) * 3.7, LIMITS["max_tool_force_n"] - 1.5)
        momentum = 1.2 + 0.8 * abs(math.cos(t)) + rng.normal(0, 0.05)
        if i == last and stops_before_record:
            _write_stop(rec, trial.end, t, force, stall_s)
            duration = t
            break
        if i % CHUNK_TICKS == 0:  # a chunk installed: its observation cloud
            cloud = _arm_points(rng, trial.points, lift, ratio)
            rec.record("clouds", t_obs_s=t, points_base=cloud)
        stale = trial.stale_at_s is not None and trial.stale_at_s <= t < trial.stale_at_s + 4 * dt
        target = np.full((4, 4), np.nan) if stale else _pose(tcp + np.array([-0.004, 0.0, 0.002 * lift]))
        held = trial.held_from_s is not None and trial.held_from_s <= t < trial.held_from_s + 0.5
        if not trial.use_adaptation:
            state, correction = "off", np.eye(4)
        elif stale:
            state, correction = "stale", held_T
        else:
            state = "held" if held else ("fresh" if i % 2 == 0 else "repeated")
            if not held:
                held_T = _pose(np.array([0.0, 0.0, lift * 0.5]))
            correction = held_T
        peak_force = max(peak_force, force)
        row: dict[str, Any] = dict(
            t_s=t,
            T_base_tcp=_pose(tcp),
            T_base_target=target,
            correction=correction,
            tool_force_n=np.array([0.0, 0.0, force]),
            joint_momentum_kgms=momentum,
            stale=stale,
            phase=1 if motion else 0,
        )
        if trial.extended:
            row.update(
                dressing_ratio=ratio,
                stall_s=stall_s,
                late=bool(i % 97 == 13),
                correction_state=CORRECTION_CODES.index(state),
            )
        rec.record("telemetry", **row)
        if state in ("fresh", "held"):
            rec.record("adaptation", **_adaptation_row(i, t, ratio, lift, correction, held, trial.extended))
        if i == inserted_at:
            rec.event("phase", t, phase="motion")
        if trial.contact_at_s is not None and abs(t - trial.contact_at_s) < dt / 2:
            contacts += 1
            rec.event("invalid_contact", t, contact="garment_body", ends=False)
        if i == last:
            if trial.end == "invalid_contact":
                contacts += 1
                rec.event("invalid_contact", t, contact="gripper_body", ends=True)
            duration = t + dt  # the loop advances the clock once more after an end rule's tick
    rec.event("trial_finished", duration, reason=trial.end)
    summary = {
        "termination_reason": trial.end,
        "duration_s": duration,
        "ticks": last + (0 if stops_before_record else 1),
        "inserted": True,
        "t_insertion_s": T_INSERT_S,
        "dressing_ratio_gt": ratio,
        "peak_force_n": peak_force,
        "mean_force_motion_n": 0.0,
        "invalid_contacts": contacts,
        "loop": {"late_ticks": (ticks - 13) // 97 + 1, "stale_commands": 4 if trial.stale_at_s else 0},
    }
    return rec.close(summary)


def _write_stop(rec: Recorder, end: str, t: float, force: float, stall_s: float) -> None:
    """The event of a stop that ends the trial before its tick is recorded (a safety limit or the operator)."""
    if end == "operator_stop":
        rec.event("operator_stop", t)
        return
    if end == "safety_force":
        value = max(force, LIMITS["max_tool_force_n"] + 3.4)
        data = {"safety_kind": "safety_force", "value": value, "limit": LIMITS["max_tool_force_n"],
                "message": f"tool force {value:.1f} N over the {LIMITS['max_tool_force_n']:g} N limit"}  # fmt: skip
    else:
        data = {"safety_kind": "stall", "value": stall_s, "limit": LIMITS["stall_timeout_s"],
                "message": f"stalled {stall_s:.1f} s (limit {LIMITS['stall_timeout_s']:g} s)"}  # fmt: skip
    rec.flush()
    rec.event("safety", t, **data)


def _adaptation_row(
    i: int, t: float, ratio: float, lift: float, correction: np.ndarray, held: bool, extended: bool
) -> dict[str, Any]:
    """TA's diagnostics of tick ``i``: a trusted registration, or a held one (few inliers, poor fitness)."""
    diag: dict[str, Any] = dict(
        t_s=t,
        stale=False,
        roi_size=96,
        region_complete=True,
        roi_indices=np.arange(96),
        T=correction,
        lambda_=1.0,
        trusted=not held,
        held=held,
        converged=True,
        inliers=96 if not held else 12,
        rmse_m=0.0015 if not held else 0.02,
        fitness=1.0 if not held else 0.2,
    )
    if extended:
        k = 60 + (i % 37)  # the region's size varies: a ragged row in the chunk
        diag["roi_points_base"] = np.stack(
            [np.linspace(0.7 - 0.6 * ratio - 0.06, 0.7 - 0.6 * ratio, k), np.full(k, 0.30 + 0.045),
             np.full(k, 0.40 - 0.15 * (1 - ratio) + lift * (1 - ratio))], axis=1)  # fmt: skip
    return diag


def interrupt_recording(path: Path, at_s: float) -> None:
    """Make a sealed recording look as a kill at ``at_s`` would leave it: no manifest, no summary, only the whole
    chunks written before then (a chunk is written when its 64 rows are full), the events up to then and a torn
    last line, and a half-written chunk's temporary file."""
    path = Path(path)
    (path / MANIFEST).unlink()
    (path / "summary.json").unlink()
    for folder in sorted(p for p in path.iterdir() if p.is_dir()):
        chunks = sorted(folder.glob("*.npz"))
        times = []
        for c in chunks:
            with np.load(c) as z:
                times.append(z["t_obs_s" if "t_obs_s" in z.files else "t_s"])
        full_rows = len(times[0]) if times else 0
        for c, t in zip(chunks, times, strict=True):
            if t[-1] > at_s or len(t) < full_rows:  # not yet written at the kill, or the short one of close()
                c.unlink()
        (folder / f".{len(list(folder.glob('*.npz'))):06d}.npz.tmp").write_bytes(b"PK\x03\x04 torn")
    lines = (path / "events.jsonl").read_text(encoding="utf-8").splitlines()
    events = [json.loads(ln) for ln in lines]
    kept = [
        ln for ln, e in zip(lines, events, strict=True) if e["t_s"] <= at_s and e["kind"] != "trial_finished"
    ]
    (path / "events.jsonl").write_text("".join(f"{ln}\n" for ln in kept) + '{"kind": "pha', encoding="utf-8")


def tamper_recording(path: Path, *, stream: str = "telemetry", chunk: int = 1) -> Path:
    """Change one chunk of a sealed recording after the fact (its forces halved): it no longer matches its
    manifest. Returns the changed file."""
    f = Path(path) / stream / f"{chunk:06d}.npz"
    with np.load(f) as z:
        arrays = {k: z[k] for k in z.files}
    if "tool_force_n" in arrays:
        arrays["tool_force_n"] = arrays["tool_force_n"] * 0.5
    else:
        first = next(iter(arrays))
        arrays[first] = arrays[first] * 0.5
    with open(f, "wb") as out:
        np.savez(out, **arrays)
    return f


def add_synthetic_attempt(
    study: Any,  # StudyHandle
    trial_id: int,
    trial: SyntheticTrial = SyntheticTrial(),
    *,
    state: str = "sealed",
    actor: str = "synthetic",
) -> int:
    """A new attempt of `trial_id` in the study's store, its recording the synthetic one, as a trial leaves it:
    ``sealed`` (ended, its checksum in the store), ``interrupted`` (the runner died 60 % of the way through; the
    attempt is marked interrupted) or ``tampered`` (sealed, then a chunk changed). Returns the attempt id."""
    from studyapp.attempt import AttemptEnd, SafetyRecord
    from studyapp.study.attempts import conclude_attempt, interrupt_attempt, start_attempt
    from studyapp.study.schedule import schedule_rows

    if state not in ("sealed", "interrupted", "tampered"):
        raise ValueError(f"state: expected sealed, interrupted or tampered, got {state!r}")
    row = next(r for r in schedule_rows(study) if r.trial_id == trial_id)
    attempt_id = start_attempt(study, trial_id, backend="synthetic", tier="synthetic", simulated=True,
                               rerun=row.status in ("completed", "awaiting_outcome"), actor=actor)  # fmt: skip
    rel = f"recordings/a{attempt_id:06d}"
    meta = {"trial_id": trial_id, "attempt_id": attempt_id, "method": row.method}
    sha = write_synthetic_recording(study.path / rel, trial, meta=meta)
    if state == "interrupted":
        interrupt_recording(study.path / rel, 0.6 * trial.steps * TICKS_PER_STEP / CONTROL_RATE_HZ)
        interrupt_attempt(study, attempt_id, "synthetic: the runner died", actor=actor)
        return attempt_id
    safety = ()
    if trial.end in (
        "safety_force",
        "safety_momentum",
        "protective_stop",
        "stall",
    ):  # the supervisor's record
        safety = (SafetyRecord(t_s=trial.steps * TICKS_PER_STEP / CONTROL_RATE_HZ, kind=trial.end, value=None,
                               limit=None, message=f"synthetic {trial.end.replace('_', ' ')}"),)  # fmt: skip
    end = AttemptEnd(
        termination_reason=trial.end, recording_path=rel, recording_sha256=sha, safety_events=safety
    )
    conclude_attempt(study, attempt_id, end, actor=actor)
    if trial.end == "operator_stop" and study.protocol.spec.trials.operator_stop == "ask":
        from studyapp.study.attempts import record_stop

        record_stop(
            study, attempt_id, why="participant_asked", decision="rerun", actor=actor
        )  # a stopped one, run again
    if state == "tampered":
        tamper_recording(study.path / rel)
    return attempt_id
