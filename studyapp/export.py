"""The tidy per-trial table: one row per planned trial with its accepted attempt's outcomes and ratings.

This table (and the provenance beside it) is the only interface between a study and analysis/: the analysis
works the same on a study folder and on an exported CSV.
"""

from __future__ import annotations

import json
import os
import tempfile
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import pandas as pd
from sqlalchemy import select
from sqlalchemy.orm import selectinload

from protocols import vocabulary as V
from studyapp import __version__
from studyapp.errors import UserError
from studyapp.store.models import Condition, MethodCode, ParticipantSlot, PolicyCheckpoint, Study, Trial
from studyapp.study.folders import open_study
from studyapp.study.handle import StudyHandle

# name -> (dtype, description): the data dictionary written beside every export.
COLUMNS: dict[str, tuple[str, str]] = {
    "study": ("str", "study folder name"),
    "protocol": ("str", "protocol name (canonical_motion, capability, sim_benchmark or a lab's own)"),
    "protocol_kind": ("str", "human | capability | sim_benchmark"),
    "participant": (
        "str",
        "pseudonym (P01, ...) from the slot number, never from identity; empty if not enrolled",
    ),
    "participant_slot": ("int", "planned participant slot, 1-based"),
    "sex": ("str", "f | m | x, as the participant reported"),
    "height_cm": ("float", "body height in cm (only in identified exports)"),
    "arm_length_cm": ("float", "arm length hand to shoulder in cm (only in identified exports)"),
    "block": ("int", "condition block within the participant, 1-based, in run order"),
    "order": ("int", "position of the method within its block, 1-based"),
    "trial_id": ("int", "trial id in the study store"),
    "garment": ("str", "vest | shirt | windbreaker"),
    "motion": ("str", "arm motion of the condition (canonical motion, sim pattern or capability swing)"),
    "method": ("str", "method key (ours, ours_no_ta, dp3, dp3_ta, dp_image, diff_mpc, bc_lstm)"),
    "method_label": ("str", "method name as in the paper"),
    "method_code": ("str", "the study's blinded code of the method (what participants saw)"),
    "speed_rad_s": ("float", "simulation benchmark: arm joint speed in rad/s"),
    "amplitude_cm": ("float", "capability test: swing amplitude in cm"),
    "frequency_hz": ("float", "capability test: swing frequency in Hz"),
    "body_model": ("str", "simulation: virtual participant's body model"),
    "motion_seed": (
        "int",
        "seed of the condition's motion sequence, the same for every method of the condition",
    ),
    "status": (
        "str",
        "pending | running | stopped (waits for the operator's word) | awaiting_outcome | completed | skipped",
    ),
    "attempt": ("int", "number of the accepted attempt (empty if none)"),
    "n_attempts": ("int", "attempts made at this trial, all kept in the store"),
    "termination_reason": (
        "str",
        "why the accepted attempt ended (dressing_complete, invalid_contact, stall, ...)",
    ),
    "covered_arm_length_cm": ("float", "measured dressed arm length in cm"),
    "dressing_ratio": ("float", "covered arm length / arm length, in [0, 1]"),
    "insertion_success": ("bool", "the hand passed through the sleeve opening"),
    "freedom_of_movement": ("float", "freedom-of-movement rating as a score, 1.0 (best) .. 0.0"),
    "comfort": ("float", "comfort rating as a score, 1.0 (best) .. 0.0"),
    "freedom_of_movement_level": ("int", "freedom-of-movement level 0 (best) .. 5"),
    "comfort_level": ("int", "comfort level 0 (best) .. 5"),
    "simulated": ("bool", "the trial ran in simulation"),
    "ratings_simulated": ("bool", "the ratings came from the virtual-participant model, not a person"),
    "backend": ("str", "sim | real"),
    "tier": ("str", "simulation fidelity tier (cloth | fast), empty on the real rig"),
    "started_at": ("str", "attempt start, ISO 8601 UTC"),
    "ended_at": ("str", "attempt end, ISO 8601 UTC"),
    "duration_s": ("float", "attempt duration in seconds"),
    "timing_degraded": (
        "bool",
        "the accepted attempt's loop missed the protocol's [timing] rates (late ticks, stale commands, fresh "
        "corrections): not a valid trial of the method; empty where not judged (lockstep simulation)",
    ),
    "stop_reason": (
        "str",
        "an operator stop's reason (participant_asked, safety_concern, technical_problem, mistake); empty otherwise",
    ),
    "stop_decision": (
        "str",
        "what the operator made of the stop: counts (as it is) | rerun; empty otherwise",
    ),
}
IDENTIFYING = ("height_cm", "arm_length_cm")


def _iso(dt: datetime | None) -> str | None:
    if dt is None:
        return None
    if dt.tzinfo is None:
        dt = dt.replace(tzinfo=UTC)
    return dt.astimezone(UTC).isoformat()


def trial_table(study: StudyHandle, *, deidentified: bool = True) -> tuple[pd.DataFrame, dict[str, Any]]:
    """The tidy trial table and its provenance for an open study."""
    with study.read() as s:
        st = s.get(Study, study.study_id)
        assert st is not None
        codes = {m.method: m.code for m in s.scalars(select(MethodCode).where(MethodCode.study_id == st.id))}
        checkpoints = {c.method: c.sha256 for c in s.scalars(select(PolicyCheckpoint))}
        records = [_trial_record(t, st, codes) for t in _planned_trials(s, st)]
        provenance = _provenance(
            study, st, codes, checkpoints, n_planned=len(records), deidentified=deidentified
        )
    columns = [c for c in COLUMNS if not (deidentified and c in IDENTIFYING)]
    df = pd.DataFrame.from_records(records, columns=list(COLUMNS))[columns]
    return _typed(df), provenance


def _planned_trials(s, st: Study) -> list[Trial]:
    """Every trial of the study with its attempts, condition, slot and participant loaded, in run order."""
    return s.scalars(
        select(Trial)
        .join(Condition)
        .join(ParticipantSlot)
        .where(ParticipantSlot.study_id == st.id)
        .options(
            selectinload(Trial.attempts),
            selectinload(Trial.condition)
            .selectinload(Condition.slot)
            .selectinload(ParticipantSlot.participant),
        )
        .order_by(ParticipantSlot.slot, Condition.block, Trial.order)
    ).all()


def _trial_record(t: Trial, st: Study, codes: dict[str, str]) -> dict[str, Any]:
    """One row of the table: the trial's plan, and its accepted attempt's outcome and ratings where it has one."""
    cond, slot = t.condition, t.condition.slot
    p = slot.participant
    params = json.loads(cond.params_json)
    acc = next((a for a in t.attempts if a.accepted), None)
    ratings = {r.scale: r for r in acc.ratings} if acc else {}
    fom, com = ratings.get("freedom_of_movement"), ratings.get("comfort")
    return {
        "study": st.name,
        "protocol": st.protocol_name,
        "protocol_kind": st.protocol_kind,
        "participant": p.pseudonym if p else None,
        "participant_slot": slot.slot,
        "sex": p.sex if p else None,
        "height_cm": p.height_cm if p else None,
        "arm_length_cm": p.arm_length_cm if p else None,
        "block": cond.block,
        "order": t.order,
        "trial_id": t.id,
        "garment": cond.garment,
        "motion": cond.motion,
        "method": t.method,
        "method_label": V.METHODS.get(t.method, t.method),
        "method_code": codes.get(t.method),
        "speed_rad_s": params.get("speed_rad_s"),
        "amplitude_cm": params.get("amplitude_cm"),
        "frequency_hz": params.get("frequency_hz"),
        "body_model": params.get("body_model", slot.body_model),
        "motion_seed": cond.motion_seed,
        "status": t.status,
        "attempt": acc.number if acc else None,
        "n_attempts": len(t.attempts),
        "termination_reason": acc.termination_reason if acc else None,
        "covered_arm_length_cm": acc.covered_arm_length_cm if acc else None,
        "dressing_ratio": acc.dressing_ratio if acc else None,
        "insertion_success": acc.insertion_success if acc else None,
        "freedom_of_movement": fom.score if fom else None,
        "comfort": com.score if com else None,
        "freedom_of_movement_level": fom.level if fom else None,
        "comfort_level": com.level if com else None,
        "simulated": acc.simulated if acc else None,
        "ratings_simulated": (fom.simulated if fom else (com.simulated if com else None)),
        "backend": acc.backend if acc else None,
        "tier": acc.tier if acc else None,
        "started_at": _iso(acc.started_at) if acc else None,
        "ended_at": _iso(acc.ended_at) if acc else None,
        "duration_s": ((acc.ended_at - acc.started_at).total_seconds() if acc and acc.ended_at else None),
        "timing_degraded": acc.timing_degraded if acc else None,
        "stop_reason": acc.stop_reason if acc else None,
        "stop_decision": acc.stop_decision if acc else None,
    }


def _provenance(
    study: StudyHandle,
    st: Study,
    codes: dict[str, str],
    checkpoints: dict[str, str],
    *,
    n_planned: int,
    deidentified: bool,
) -> dict[str, Any]:
    """What the table was exported from: the study, its protocol and seed, the software, the methods with
    their labels, blinded codes and checkpoint hashes, the design's levels."""
    spec = study.protocol.spec
    design = spec.design
    return {
        "study": st.name,
        "protocol": st.protocol_name,
        "protocol_kind": st.protocol_kind,
        "protocol_sha256": st.protocol_sha256,
        "seed": st.seed,
        "software_version": st.software_version,
        "exported_with": __version__,
        "exported_at": datetime.now(UTC).isoformat(),
        "methods": list(spec.methods),
        "method_labels": {m: V.METHODS.get(m, m) for m in spec.methods},
        "method_codes": codes,
        "garments": list(getattr(design, "garments", None) or [getattr(design, "garment", "")]),
        "motions": list(design.motions),
        "checkpoints": {m: checkpoints.get(_weights_of(m)) for m in spec.methods},
        "deidentified": deidentified,
        "n_planned_trials": n_planned,
    }


def _weights_of(method: str) -> str:
    """The method whose checkpoint `method` runs (Ours w/o TA runs Ours' weights)."""
    try:
        from policies.methods import method_config

        return method_config(method).weights_of
    except (KeyError, ImportError):
        return method


def _typed(df: pd.DataFrame) -> pd.DataFrame:
    """Give every column its dictionary dtype, with missing values as <NA>/NaN (never 0)."""
    kinds = {"int": "Int64", "float": "Float64", "bool": "boolean", "str": "string"}
    return df.astype({c: kinds[COLUMNS[c][0]] for c in df.columns})


def load_trial_table(study_dir: Path, *, deidentified: bool = True) -> tuple[pd.DataFrame, dict[str, Any]]:
    """The tidy trial table and provenance of the study folder `study_dir`."""
    with open_study(Path(study_dir)) as study:
        return trial_table(study, deidentified=deidentified)


def read_trial_csv(path: Path) -> pd.DataFrame:
    """Read an exported trial table back with its dictionary dtypes (the inverse of ``write_export``)."""
    df = pd.read_csv(path, dtype=str, keep_default_na=False, na_values=[""])
    unknown = [c for c in df.columns if c not in COLUMNS]
    if unknown:
        raise UserError(f"{path}: unknown column(s) {', '.join(unknown)} (see the data dictionary)")
    for c in df.columns:
        if COLUMNS[c][0] == "bool":
            df[c] = df[c].map(
                {"True": True, "False": False, "true": True, "false": False}, na_action="ignore"
            )
    return _typed(df)


def _write_all(files: list[tuple[Path, str]]) -> None:
    """All the files or none: each written to a temporary name beside it and fsynced, and only once every one is
    on disk, all renamed into place (the last one last: the table after its dictionary). A write that fails (a
    full disk) removes every temporary file, leaves whatever was there before, and names the file it failed on."""
    temps: list[Path] = []
    try:
        for path, text in files:
            try:
                fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
                temps.append(Path(tmp))
                with os.fdopen(fd, "w", encoding="utf-8", newline="") as f:
                    f.write(text)
                    f.flush()
                    os.fsync(f.fileno())
            except OSError as exc:  # the path named, and that nothing of the export was left
                what = f"{exc.strerror or type(exc).__name__}; nothing was exported"
                raise OSError(exc.errno, what, str(path)) from exc
        for (path, _), tmp in zip(files, temps, strict=True):
            os.replace(tmp, path)
    except BaseException:
        for tmp in temps:
            tmp.unlink(missing_ok=True)
        raise


def check_writable(paths: list[Path]) -> None:
    """Refuse, before anything is written, output files that cannot be written: a missing folder, a folder in the
    way, a read-only file system or folder (os.access sees both), a special file system such as /proc."""
    for path in paths:
        folder = path.parent
        if not folder.exists():
            raise UserError(f"folder {folder} does not exist")
        if not folder.is_dir():
            raise UserError(f"{folder} is a file, not a folder to write {path.name} into")
        if path.is_dir():
            raise UserError(f"{path} is a folder; choose another --out (a folder is in the way)")
        if path.exists() and not path.is_file():
            raise UserError(f"{path} is not a regular file; choose another --out")
        if not os.access(folder, os.W_OK | os.X_OK):
            raise UserError(f"{folder} cannot be written (permissions or a read-only file system)")
        if _special_fs(folder):
            raise UserError(
                f"{folder} is on a system file system ({_special_fs(folder)}); choose another --out"
            )


def _special_fs(folder: Path) -> str | None:
    """The type of the kernel's virtual file system `folder` is on (proc, sysfs, ...), else None."""
    try:
        mounts = Path("/proc/self/mounts").read_text().splitlines()
    except OSError:
        return None
    resolved = str(folder.resolve())
    best, kind = "", None
    for line in mounts:
        parts = line.split()
        if len(parts) < 3:
            continue
        point = parts[1].replace("\\040", " ")
        if (resolved == point or resolved.startswith(point.rstrip("/") + "/")) and len(point) > len(best):
            best, kind = point, parts[2]
    return (
        kind if kind in ("proc", "sysfs", "devtmpfs", "cgroup", "cgroup2", "debugfs", "securityfs") else None
    )


def dictionary_paths(out: Path) -> tuple[Path, Path]:
    base = out.with_suffix("")
    return base.with_name(base.name + ".meta.json"), base.with_name(base.name + ".dictionary.md")


def write_export(
    study: StudyHandle, out: Path, *, deidentified: bool = True
) -> tuple[pd.DataFrame, dict[str, Any]]:
    """Write FILE.csv, FILE.meta.json (provenance + column dictionary) and FILE.dictionary.md: all three or none."""
    out = Path(out)
    if out.suffix.lower() != ".csv":
        raise UserError(f"--out must name a .csv file, got {out}")
    meta_path, md_path = dictionary_paths(out)
    check_writable([out, meta_path, md_path])  # all three or none: no CSV left without its dictionary
    df, provenance = trial_table(study, deidentified=deidentified)
    columns = {c: {"dtype": COLUMNS[c][0], "description": COLUMNS[c][1]} for c in df.columns}
    md = [
        f"# Data dictionary: {out.name}",
        "",
        f"Study `{provenance['study']}`, protocol `{provenance['protocol']}` (sha256 `{provenance['protocol_sha256']}`), "
        f"seed {provenance['seed']}, exported {provenance['exported_at']} with studyapp {__version__}. "
        f"{'De-identified: no anthropometrics.' if deidentified else 'IDENTIFIED export: contains anthropometrics.'}",
        "",
        "One row per planned trial; outcomes are those of the accepted attempt; an empty cell is missing, never 0.",
        "",
        "| column | type | meaning |",
        "|---|---|---|",
        *(f"| `{c}` | {v['dtype']} | {v['description']} |" for c, v in columns.items()),
        "",
        "Blinded method codes: "
        + ", ".join(
            f"{c} = {m}" for m, c in sorted(provenance["method_codes"].items(), key=lambda kv: kv[1])
        ),
        "",
    ]
    _write_all(
        [
            (meta_path, json.dumps({"provenance": provenance, "columns": columns}, indent=2, sort_keys=True)),
            (md_path, "\n".join(md)),
            (out, df.to_csv(index=False)),
        ]
    )
    return df, provenance
