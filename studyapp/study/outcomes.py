"""Outcomes: the measured covered arm length (its ratio), insertion and the protocol's ratings, written in one place
for the experimenter's entry and the simulator's commit; and audited corrections of one value.

Ratings are the protocol's scales: each has its labelled levels (level 0 the best), and every message names the
rating and the level's label, never a bare number."""

from __future__ import annotations

from dataclasses import dataclass

from protocols.schema import ProtocolSpec
from studyapp import validation
from studyapp.attempt import END_REASONS
from studyapp.errors import FieldError, StateError, UserError
from studyapp.store.models import Attempt, Rating
from studyapp.study.handle import StudyHandle
from studyapp.study.notes import write_note
from studyapp.study.rows import attempt_row


def level_text(spec: ProtocolSpec, scale: str, level: int | None) -> str:
    """A rating's level as a person reads it: ``2 (Slightly comfortable)``."""
    if level is None:
        return "–"
    try:
        return f"{level} ({spec.rating(scale).levels[level]})"
    except (KeyError, IndexError):
        return str(level)


def _rating_score(study: StudyHandle, scale: str, level: int, *, field: str | None = None) -> float:
    try:
        rating = study.protocol.spec.rating(scale)
    except KeyError:
        raise UserError(f"this study's protocol has no {scale!r} rating") from None
    if not 0 <= level < len(rating.scores):
        raise FieldError(
            field or scale,
            f"{rating.label.lower()} must be a level from 0 ({rating.levels[0]}) to {len(rating.scores) - 1} "
            f"({rating.levels[-1]}), got {level}",
        )
    return rating.scores[level]


def ratio_of(covered_cm: float, arm_cm: float) -> float:
    """The dressing ratio of a measured covered length on an arm of ``arm_cm``: covered / arm, in [0, 1]."""
    covered_cm = validation.number(
        "covered arm length", covered_cm, lo=0, unit="cm", field="covered_arm_length_cm"
    )
    if covered_cm > arm_cm:
        raise FieldError(
            "covered_arm_length_cm",
            f"covered arm length {covered_cm:g} cm exceeds the participant's arm length {arm_cm:g} cm",
        )
    return covered_cm / arm_cm


def enter_outcome(
    study: StudyHandle,
    attempt_id: int,
    *,
    covered_arm_length_cm: float,
    insertion_success: bool,
    ratings: dict[str, int],
    simulated_ratings: bool = False,
    note: str | None = None,
    actor: str | None = None,
) -> float:
    """Record the measured covered arm length, insertion and ratings (and the operator's note, in the same
    transaction); commit the attempt. Returns the ratio."""
    with study.session(actor=actor, reason="outcome entered") as s:
        a = attempt_row(s, study, attempt_id)
        if a.status != "awaiting_outcome":
            raise StateError(
                f"attempt {attempt_id} is {a.status}; use `studyapp outcome edit` to change an outcome"
            )
        ratio = record_outcome(
            study,
            a,
            covered_arm_length_cm=covered_arm_length_cm,
            insertion_success=insertion_success,
            ratings=ratings,
            simulated_ratings=simulated_ratings,
        )
        if note and note.strip():
            write_note(s, study, note, attempt_id=a.id, trial_id=a.trial_id, author=s.info["actor"])
        return ratio


def set_outcome(
    study: StudyHandle,
    a: Attempt,
    *,
    covered_arm_length_cm: float,
    insertion_success: bool,
    ratings: dict[str, int],
    simulated_ratings: bool,
) -> float:
    """Set an attempt's measured outcome and ratings inside the caller's session (the attempt's status is the
    caller's). Everything is validated before anything is set. Returns the dressing ratio."""
    arm = a.trial.condition.slot.participant.arm_length_cm  # type: ignore[union-attr]
    ratio = ratio_of(covered_arm_length_cm, arm)
    spec = study.protocol.spec
    missing = [r.label.lower() for r in spec.ratings if r.key not in ratings]
    if missing:
        raise FieldError(
            next(r.key for r in spec.ratings if r.key not in ratings),
            f"choose a level of {', '.join(missing)}",
        )
    ratings = {scale: validation.whole(scale, level, field=scale) for scale, level in ratings.items()}
    scores = {scale: _rating_score(study, scale, level) for scale, level in ratings.items()}
    a.covered_arm_length_cm = float(covered_arm_length_cm)
    a.dressing_ratio = ratio
    a.insertion_success = bool(insertion_success)
    for scale, level in ratings.items():
        a.ratings.append(Rating(scale=scale, level=level, score=scores[scale], simulated=simulated_ratings))
    return ratio


def accept_outcome(a: Attempt) -> None:
    """Make an attempt with its outcome set the trial's result: completed and accepted (the newest completed
    attempt is the accepted one; earlier ones stay, unaccepted)."""
    a.status = "completed"
    for other in a.trial.attempts:
        if other.accepted and other is not a:
            other.accepted = False
    a.accepted = True
    a.trial.status = "completed"


def record_outcome(
    study: StudyHandle,
    a: Attempt,
    *,
    covered_arm_length_cm: float,
    insertion_success: bool,
    ratings: dict[str, int],
    simulated_ratings: bool,
) -> float:
    """Set an attempt's outcome and make it the trial's accepted attempt, inside the caller's session: the one
    place outcomes are committed, for the experimenter's entry and the simulator's automatic commit alike."""
    ratio = set_outcome(
        study,
        a,
        covered_arm_length_cm=covered_arm_length_cm,
        insertion_success=insertion_success,
        ratings=ratings,
        simulated_ratings=simulated_ratings,
    )
    accept_outcome(a)
    return ratio


@dataclass(frozen=True)
class EditableField:
    key: str
    label: str  # as a form names it
    hint: str  # what a new value looks like


def editable_fields(spec: ProtocolSpec) -> list[EditableField]:
    """The values of a finished attempt that may be corrected: the measurement, insertion, the protocol's own
    ratings (with their levels) and the termination reason."""
    out = [
        EditableField("covered_arm_length_cm", "covered arm length (cm)", "a length in cm"),
        EditableField("insertion_success", "hand through the opening", "yes or no"),
    ]
    for r in spec.ratings:
        levels = ", ".join(f"{i} {label}" for i, label in enumerate(r.levels))
        out.append(EditableField(r.key, r.label, levels))
    out.append(EditableField("termination_reason", "termination reason", ", ".join(END_REASONS)))
    return out


def edit_outcome(
    study: StudyHandle, attempt_id: int, field: str, value: str, *, reason: str, actor: str | None = None
) -> tuple[str, str]:
    """Correct one recorded value of a finished attempt. The audit trail keeps the old and the new value; the
    returned pair says them as a person reads them (a rating's level with its label)."""
    spec = study.protocol.spec
    keys = [f.key for f in editable_fields(spec)]
    if field not in keys:
        raise FieldError("field", f"the value to correct must be one of {', '.join(keys)}, got {field!r}")
    if not reason.strip():
        raise FieldError("reason", "say why the recorded value is being changed")
    with study.session(actor=actor, reason=reason) as s:
        a = attempt_row(s, study, attempt_id)
        if a.status != "completed":
            raise StateError(
                f"attempt {attempt_id} is {a.status}; only completed attempts have outcomes to edit"
            )
        if field == "covered_arm_length_cm":
            covered = validation.number("covered arm length", value, field="value")
            arm = a.trial.condition.slot.participant.arm_length_cm  # type: ignore[union-attr]
            old = f"{a.covered_arm_length_cm:g}"
            a.dressing_ratio = ratio_of(covered, arm)
            a.covered_arm_length_cm = covered
            return old, f"{covered:g}"
        if field == "insertion_success":
            new = parse_bool(value, "hand through the opening", field="value")
            old = "yes" if a.insertion_success else "no"
            a.insertion_success = new
            return old, "yes" if new else "no"
        if field == "termination_reason":
            if value not in END_REASONS:
                raise FieldError(
                    "value", f"the termination reason must be one of {', '.join(END_REASONS)}, got {value!r}"
                )
            old = a.termination_reason or ""
            a.termination_reason = value
            return old, value
        level = validation.whole(spec.rating(field).label.lower(), value, field="value")
        score = _rating_score(study, field, level, field="value")
        rating = next((r for r in a.ratings if r.scale == field), None)
        if rating is None:
            raise StateError(f"attempt {attempt_id} has no {spec.rating(field).label.lower()} rating to edit")
        old = level_text(spec, field, rating.level)
        rating.level, rating.score = level, score
        return old, level_text(spec, field, level)


def parse_bool(value: str, name: str, *, field: str) -> bool:
    v = value.strip().lower()
    if v in ("yes", "y", "true", "1"):
        return True
    if v in ("no", "n", "false", "0"):
        return False
    raise FieldError(field, f"{name} must be yes or no, got {value!r}")
