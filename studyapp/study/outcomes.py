"""Outcomes: the measured covered arm length (its ratio), insertion and the protocol's ratings, written in one place
for the experimenter's entry and the simulator's commit; and audited corrections of one value."""

from __future__ import annotations

from sqlalchemy.orm import Session  # noqa: F401

from studyapp import validation
from studyapp.attempt import END_REASONS
from studyapp.errors import StateError, UserError
from studyapp.store.models import Attempt, Rating
from studyapp.study.handle import StudyHandle
from studyapp.study.rows import attempt_row


def _rating_score(study: StudyHandle, scale: str, level: int) -> float:
    try:
        rating = study.protocol.spec.rating(scale)
    except KeyError:
        raise UserError(f"this study's protocol has no {scale!r} rating") from None
    if not 0 <= level < len(rating.scores):
        raise UserError(
            f"{scale} level must be 0..{len(rating.scores) - 1} (0 = {rating.levels[0]!r}, "
            f"{len(rating.scores) - 1} = {rating.levels[-1]!r}), got {level}"
        )
    return rating.scores[level]


def enter_outcome(
    study: StudyHandle,
    attempt_id: int,
    *,
    covered_arm_length_cm: float,
    insertion_success: bool,
    ratings: dict[str, int],
    simulated_ratings: bool = False,
    actor: str | None = None,
) -> float:
    """Record the measured covered arm length, insertion and ratings; commit the attempt. Returns the ratio."""
    covered_arm_length_cm = validation.number("--covered-arm-cm", covered_arm_length_cm, lo=0, unit="cm")
    with study.session(actor=actor, reason="outcome entered") as s:
        a = attempt_row(s, study, attempt_id)
        if a.status != "awaiting_outcome":
            raise StateError(
                f"attempt {attempt_id} is {a.status}; use `studyapp outcome edit` to change an outcome"
            )
        return record_outcome(
            study,
            a,
            covered_arm_length_cm=covered_arm_length_cm,
            insertion_success=insertion_success,
            ratings=ratings,
            simulated_ratings=simulated_ratings,
        )


def record_outcome(
    study: StudyHandle,
    a: Attempt,
    *,
    covered_arm_length_cm: float,
    insertion_success: bool,
    ratings: dict[str, int],
    simulated_ratings: bool,
) -> float:
    """Set an attempt's outcome and ratings and make it the trial's accepted attempt, inside the caller's session.

    The one place outcomes are written: the experimenter's entry and the simulator's automatic commit both use it.
    Everything is validated before anything is set. Returns the dressing ratio.
    """
    arm = a.trial.condition.slot.participant.arm_length_cm  # type: ignore[union-attr]
    ratio = _ratio(covered_arm_length_cm, arm)
    missing = [r.key for r in study.protocol.spec.ratings if r.key not in ratings]
    if missing:
        raise UserError(f"missing rating(s): {', '.join(missing)}")
    ratings = {scale: validation.whole(f"{scale} level", level) for scale, level in ratings.items()}
    scores = {scale: _rating_score(study, scale, level) for scale, level in ratings.items()}
    a.covered_arm_length_cm = float(covered_arm_length_cm)
    a.dressing_ratio = ratio
    a.insertion_success = bool(insertion_success)
    for scale, level in ratings.items():
        a.ratings.append(Rating(scale=scale, level=level, score=scores[scale], simulated=simulated_ratings))
    a.status = "completed"
    # The newest completed attempt is the accepted one; earlier ones stay, unaccepted.
    for other in a.trial.attempts:
        if other.accepted and other is not a:
            other.accepted = False
    a.accepted = True
    a.trial.status = "completed"
    return ratio


def _ratio(covered_cm: float, arm_cm: float) -> float:
    covered_cm = validation.number("covered arm length", covered_cm, lo=0, unit="cm")
    if covered_cm > arm_cm:
        raise UserError(
            f"covered arm length {covered_cm:g} cm exceeds the participant's arm length {arm_cm:g} cm"
        )
    return covered_cm / arm_cm


EDITABLE_FIELDS = (
    "covered_arm_length_cm",
    "insertion_success",
    "freedom_of_movement",
    "comfort",
    "termination_reason",
)


def edit_outcome(
    study: StudyHandle, attempt_id: int, field: str, value: str, *, reason: str, actor: str | None = None
) -> tuple[str, str]:
    """Correct one recorded value of a finished attempt. The audit trail keeps the old and the new value."""
    if field not in EDITABLE_FIELDS:
        raise UserError(f"--field must be one of {', '.join(EDITABLE_FIELDS)}, got {field!r}")
    if not reason.strip():
        raise UserError("--reason is required: say why the recorded value is being changed")
    with study.session(actor=actor, reason=reason) as s:
        a = attempt_row(s, study, attempt_id)
        if a.status != "completed":
            raise StateError(
                f"attempt {attempt_id} is {a.status}; only completed attempts have outcomes to edit"
            )
        if field == "covered_arm_length_cm":
            covered = _parse_float(field, value)
            arm = a.trial.condition.slot.participant.arm_length_cm  # type: ignore[union-attr]
            old = f"{a.covered_arm_length_cm:g}"
            a.dressing_ratio = _ratio(covered, arm)
            a.covered_arm_length_cm = covered
            return old, f"{covered:g}"
        if field == "insertion_success":
            new = parse_bool(value, field)
            old = str(a.insertion_success).lower()
            a.insertion_success = new
            return old, str(new).lower()
        if field == "termination_reason":
            if value not in END_REASONS:
                raise UserError(
                    f"--value for termination_reason must be one of {', '.join(END_REASONS)}, got {value!r}"
                )
            old = a.termination_reason or ""
            a.termination_reason = value
            return old, value
        level = _parse_int(field, value)
        score = _rating_score(study, field, level)
        rating = next((r for r in a.ratings if r.scale == field), None)
        if rating is None:
            raise StateError(f"attempt {attempt_id} has no {field} rating to edit")
        old = str(rating.level)
        rating.level, rating.score = level, score
        return old, str(level)


def parse_bool(value: str, name: str) -> bool:
    v = value.strip().lower()
    if v in ("yes", "y", "true", "1"):
        return True
    if v in ("no", "n", "false", "0"):
        return False
    raise UserError(f"{name} must be yes or no, got {value!r}")


def _parse_float(name: str, value: str) -> float:
    return validation.number(name, value)


def _parse_int(name: str, value: str) -> int:
    try:
        return int(value)
    except ValueError:
        raise UserError(f"{name} must be a whole number, got {value!r}") from None
