"""One attempt ready to replay: where it sits in the study (trial, participant, blinded code), its recording
opened lazily and checked against the store, its timeline, and the cloud at any instant.

The store is only read. Method names never appear here: an attempt is named by its study's blinded code.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from studyapp.errors import StateError, UserError
from studyapp.replay.cloud import CloudView
from studyapp.replay.reader import Integrity, LazyRecording, ReplayError
from studyapp.replay.timeline import Timeline

if TYPE_CHECKING:
    from studyapp.study.handle import StudyHandle

MAX_ID = 2**63 - 1  # SQLite's (and PostgreSQL's bigint) largest integer


@dataclass(frozen=True, kw_only=True)
class AttemptInfo:
    """An attempt as the store holds it, in the words a face shows (the blinded code, never the method)."""

    attempt_id: int
    trial_id: int
    trial_number: int  # the trial's place in its participant's schedule (1, 2, ...: what the session shows)
    number: int  # the attempt's number within its trial
    of: int  # the trial's attempts so far
    participant: str | None
    garment: str
    motion: str
    method_code: str
    status: str
    termination_reason: str | None
    recording_path: str | None
    recording_sha256: str | None
    trial_attempt_ids: tuple[int, ...]  # every attempt of the trial, in order

    @property
    def title(self) -> str:
        who = (
            f"{self.participant}'s trial {self.trial_number}"
            if self.participant
            else f"trial {self.trial_id}"
        )
        return (
            f"{who} · {self.garment} × {self.motion.replace('_', ' ')} · method "
            f"{self.method_code} · attempt {self.number}/{self.of} (id {self.attempt_id})"
        )


def check_attempt_id(value: object) -> int:
    """An attempt id as a person typed it: a whole number the store can hold, else UserError."""
    try:
        n = int(str(value))
    except ValueError:
        raise UserError(f"attempt: expected a whole number (the attempt id), got {value!r}") from None
    if not 1 <= n <= MAX_ID:
        raise UserError(f"attempt: expected an id from 1 to {MAX_ID}, got {n}")
    return n


def attempt_info(study: StudyHandle, attempt_id: int) -> AttemptInfo:
    """The attempt's place in the study, or UserError when the study has no such attempt."""
    from studyapp.store.models import Attempt, MethodCode
    from studyapp.study.schedule import schedule_rows

    attempt_id = check_attempt_id(attempt_id)
    with study.read() as s:
        a = s.get(Attempt, attempt_id)
        if a is None or a.trial.condition.slot.study_id != study.study_id:
            raise UserError(
                f"no attempt {attempt_id} in this study (`studyapp status --study ...` lists them)"
            )
        t = a.trial
        cond = t.condition
        code = s.get(MethodCode, (study.study_id, t.method))
        person = cond.slot.participant
        ids = tuple(x.id for x in t.attempts)
        fields = dict(
            attempt_id=a.id,
            trial_id=t.id,
            number=a.number,
            of=len(ids),
            participant=person.pseudonym if person else None,
            garment=cond.garment,
            motion=cond.motion,
            method_code=code.code if code else "?",
            status=a.status,
            termination_reason=a.termination_reason,
            recording_path=a.recording_path,
            recording_sha256=a.recording_sha256,
            trial_attempt_ids=ids,
        )
    # the trial's number as the session shows it: the schedule numbers it (one numbering for every face)
    rows = schedule_rows(study, fields["participant"])
    number = next(r.number for r in rows if r.trial_id == fields["trial_id"])
    return AttemptInfo(trial_number=number, **fields)


class AttemptReplay:
    """An attempt's recording on its timeline, with its cloud at any instant. Build with :func:`open_attempt`
    (an attempt of a study) or :func:`open_recording` (a bare recording folder)."""

    def __init__(self, recording: LazyRecording, info: AttemptInfo | None = None) -> None:
        self.recording = recording
        self.info = info
        self.timeline = Timeline(recording)
        self._view: CloudView | None = None

    @property
    def integrity(self) -> Integrity:
        return self.recording.integrity

    @property
    def title(self) -> str:
        if self.info is not None:
            return self.info.title
        return f"recording {self.recording.path.name}"

    # -- the cloud at an instant -----------------------------------------------------------------------------
    @property
    def clouds(self) -> int:
        return self.recording.length("clouds")

    def cloud_index(self, t_s: float) -> int | None:
        """The newest cloud observed at or before `t_s` (None before the first, or without clouds)."""
        s = self.recording.streams.get("clouds")
        return None if s is None else s.at_or_before(t_s)

    def cloud(self, index: int) -> np.ndarray | None:
        """(N, 3) points of a cloud, base frame."""
        return self.recording.value("clouds", "points_base", index)

    def region_at(self, t_s: float) -> np.ndarray | None:
        """(K, 3) the region the adaptation registered at the newest correction at or before `t_s`, where the
        recording carries it (roi_points_base); None otherwise."""
        s = self.recording.streams.get("adaptation")
        if s is None or not self.recording.has("adaptation", "roi_points_base"):
            return None
        i = s.at_or_before(t_s)
        if i is None:
            return None
        roi = self.recording.value("adaptation", "roi_points_base", i)
        return None if roi is None else np.asarray(roi, dtype=np.float64).reshape(-1, 3)

    @property
    def records_region(self) -> bool:
        return self.recording.has("adaptation", "roi_points_base")

    def poses_at(self, t_s: float) -> tuple[np.ndarray | None, np.ndarray | None]:
        """The TCP's position and the commanded target's (3,) at the tick at or before `t_s`."""
        i = self.timeline.tick_at(t_s)
        if i is None:
            return None, None
        tcp = self.recording.value("telemetry", "T_base_tcp", i)
        target = self.recording.value("telemetry", "T_base_target", i)
        return (
            None if tcp is None else np.asarray(tcp)[:3, 3],
            None if target is None else np.asarray(target)[:3, 3],
        )

    def view(self) -> CloudView:
        """The recording's one view, fitted to its first and last clouds (two chunks read, once)."""
        if self._view is None:
            n = self.clouds
            ends = sorted({0, n - 1}) if n else []
            self._view = CloudView(*[self.cloud(i) for i in ends])
        return self._view

    def picture(
        self, t_s: float, width_px: int, height_px: int, *, engineering: bool, dot_px: int = 1
    ) -> tuple[np.ndarray | None, str]:
        """The cloud at `t_s` as (H, W, 3) uint8 with its caption; (None, why) when there is none to show. The
        adaptation's region is drawn only with ``engineering`` (it exists only for methods with the adaptation)."""
        k = self.cloud_index(t_s)
        if k is None:
            why = (
                "no clouds in this recording" if not self.clouds else "no cloud observed yet at this instant"
            )
            return None, why
        points = self.cloud(k)
        region = self.region_at(t_s) if engineering else None
        tcp, target = self.poses_at(t_s)
        img = self.view().raster(
            points, width_px, height_px, region=region, tcp=tcp, target=target, dot_px=dot_px
        )
        t_obs = float(self.recording.times("clouds")[k])
        caption = f"cloud {k + 1}/{self.clouds} observed {t_obs:.2f} s · TCP green, target magenta"
        if engineering:
            if region is not None:
                caption += " · adaptation region orange"
            elif not self.records_region:
                caption += " · adaptation region not recorded"
        return img, caption


def open_recording(path: Path, *, expected_sha256: str | None = None, running: bool = False) -> AttemptReplay:
    """A bare recording folder, replayed (ReplayError when there is no recording there)."""
    return AttemptReplay(LazyRecording(Path(path), expected_sha256=expected_sha256, running=running))


def open_attempt(study: StudyHandle, attempt_id: int) -> AttemptReplay:
    """An attempt of a study, its recording checked as `studyapp verify` checks it. UserError: no such attempt;
    StateError: the attempt has no recording (it never started recording, or its folder is gone)."""
    info = attempt_info(study, attempt_id)
    path = None if info.recording_path is None else study.path / info.recording_path
    if path is None or not path.is_dir():
        if info.recording_sha256 is not None:  # the store saw it sealed: it was there
            raise StateError(f"attempt {info.attempt_id}: its recording {info.recording_path} is missing")
        if info.status == "running":
            raise StateError(f"attempt {info.attempt_id} has no recording yet (it is running)")
        raise StateError(
            f"attempt {info.attempt_id} has no recording (it ended before anything was recorded)"
        )
    try:
        rec = LazyRecording(path, expected_sha256=info.recording_sha256, running=info.status == "running")
    except ReplayError as exc:
        raise StateError(f"attempt {info.attempt_id}: {exc}") from None
    return AttemptReplay(rec, info)


def open_trial(study: StudyHandle, attempt_id: int) -> list[AttemptReplay]:
    """Every attempt of the trial `attempt_id` belongs to, in order (a stopped one and its re-run), each with a
    recording; the attempts without one are left out."""
    info = attempt_info(study, attempt_id)
    out = []
    for a in info.trial_attempt_ids:
        try:
            out.append(open_attempt(study, a))
        except StateError:
            continue
    return out
