"""The study store's schema: SQLAlchemy 2.0 typed models. The schema itself rejects impossible values.

Migrations (Alembic, under ``migrations/``) create and evolve these tables; never ``create_all`` a real study.
"""

from __future__ import annotations

from datetime import UTC, datetime

from sqlalchemy import (
    BigInteger,
    Boolean,
    CheckConstraint,
    DateTime,
    Float,
    ForeignKey,
    Integer,
    MetaData,
    String,
    Text,
    UniqueConstraint,
)
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column, relationship

NAMING_CONVENTION = {
    "ix": "ix_%(column_0_label)s",
    "uq": "uq_%(table_name)s_%(column_0_N_name)s",
    "ck": "ck_%(table_name)s_%(constraint_name)s",
    "fk": "fk_%(table_name)s_%(column_0_name)s_%(referred_table_name)s",
    "pk": "pk_%(table_name)s",
}

# "stopped": an operator stop waits for the operator's word (why, and whether the trial counts or runs again)
TRIAL_STATUSES = ("pending", "running", "stopped", "awaiting_outcome", "completed", "skipped")
ATTEMPT_STATUSES = ("running", "stopped", "awaiting_outcome", "completed", "interrupted", "aborted")
STOP_DECISIONS = ("counts", "rerun")
ACCESS_KINDS = ("unblind", "key_view", "engineering_panel")
RATING_SCALES = ("freedom_of_movement", "comfort")


def utcnow() -> datetime:
    return datetime.now(UTC)


def _in(column: str, values: tuple[str, ...]) -> str:
    return f"{column} IN ({', '.join(repr(v) for v in values)})"


class Base(DeclarativeBase):
    metadata = MetaData(naming_convention=NAMING_CONVENTION)


class Study(Base):
    __tablename__ = "studies"

    id: Mapped[int] = mapped_column(primary_key=True)
    name: Mapped[str] = mapped_column(String(200))
    protocol_name: Mapped[str] = mapped_column(String(100))
    protocol_kind: Mapped[str] = mapped_column(String(30))
    protocol_text: Mapped[str] = mapped_column(Text)
    protocol_sha256: Mapped[str] = mapped_column(String(64))
    # 64-bit: BIGINT on PostgreSQL, whose INTEGER is 32-bit (SQLite's INTEGER holds 64 bits as it is).
    seed: Mapped[int] = mapped_column(BigInteger().with_variant(Integer(), "sqlite"))
    software_version: Mapped[str] = mapped_column(String(50))
    created_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow)
    balance_json: Mapped[str] = mapped_column(Text)  # what the design achieved, frozen with the schedule

    slots: Mapped[list[ParticipantSlot]] = relationship(
        back_populates="study", order_by="ParticipantSlot.slot"
    )
    method_codes: Mapped[list[MethodCode]] = relationship(back_populates="study")

    __table_args__ = (
        CheckConstraint("length(protocol_sha256) = 64", name="sha256_length"),
        CheckConstraint("seed >= 0", name="seed_nonnegative"),
    )


class MethodCode(Base):
    """The blinded code (A-G) of each method in a study; participants only ever see the code."""

    __tablename__ = "method_codes"

    study_id: Mapped[int] = mapped_column(ForeignKey("studies.id", ondelete="CASCADE"), primary_key=True)
    method: Mapped[str] = mapped_column(String(50), primary_key=True)
    position: Mapped[int] = mapped_column(Integer)  # the protocol's order
    code: Mapped[str] = mapped_column(String(4))

    study: Mapped[Study] = relationship(back_populates="method_codes")

    __table_args__ = (UniqueConstraint("study_id", "code"), UniqueConstraint("study_id", "position"))


class ParticipantSlot(Base):
    """A planned participant of the frozen schedule; enrolment fills the lowest free slot."""

    __tablename__ = "participant_slots"

    id: Mapped[int] = mapped_column(primary_key=True)
    study_id: Mapped[int] = mapped_column(ForeignKey("studies.id", ondelete="CASCADE"), index=True)
    slot: Mapped[int] = mapped_column(Integer)
    body_model: Mapped[str | None] = mapped_column(String(50))

    study: Mapped[Study] = relationship(back_populates="slots")
    participant: Mapped[Participant | None] = relationship(back_populates="slot", uselist=False)
    conditions: Mapped[list[Condition]] = relationship(back_populates="slot", order_by="Condition.block")

    __table_args__ = (
        UniqueConstraint("study_id", "slot"),
        CheckConstraint("slot >= 1", name="slot_positive"),
    )


class Participant(Base):
    """A pseudonymous participant (P01, ...): the pseudonym is the slot number, never derived from identity."""

    __tablename__ = "participants"

    id: Mapped[int] = mapped_column(primary_key=True)
    study_id: Mapped[int] = mapped_column(ForeignKey("studies.id", ondelete="CASCADE"), index=True)
    slot_id: Mapped[int] = mapped_column(ForeignKey("participant_slots.id"), unique=True)
    pseudonym: Mapped[str] = mapped_column(String(20))
    sex: Mapped[str] = mapped_column(String(1))
    height_cm: Mapped[float] = mapped_column(Float)
    arm_length_cm: Mapped[float] = mapped_column(Float)
    handedness: Mapped[str | None] = mapped_column(String(10))
    simulated: Mapped[bool] = mapped_column(Boolean, default=False)
    # a virtual participant whose outcomes the experimenter enters by hand, to rehearse outcome entry
    rehearsal: Mapped[bool] = mapped_column(Boolean, default=False, server_default="0")
    enrolled_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow)
    consent_form_version: Mapped[str | None] = mapped_column(String(50))
    consent_date: Mapped[str | None] = mapped_column(String(10))  # ISO date
    consent_obtained_by: Mapped[str | None] = mapped_column(String(100))
    withdrawn_at: Mapped[datetime | None] = mapped_column(DateTime(timezone=True))
    withdrawal_reason: Mapped[str | None] = mapped_column(Text)

    slot: Mapped[ParticipantSlot] = relationship(back_populates="participant")

    __table_args__ = (
        UniqueConstraint("study_id", "pseudonym"),
        CheckConstraint(_in("sex", ("f", "m", "x")), name="sex_known"),
        CheckConstraint("height_cm BETWEEN 50 AND 250", name="height_range"),
        CheckConstraint("arm_length_cm BETWEEN 20 AND 120", name="arm_length_range"),
        CheckConstraint(
            "handedness IS NULL OR " + _in("handedness", ("left", "right", "ambidextrous")), name="hand"
        ),
        CheckConstraint("(withdrawn_at IS NULL) = (withdrawal_reason IS NULL)", name="withdrawal_has_reason"),
        CheckConstraint(
            "simulated OR (consent_form_version IS NOT NULL AND consent_date IS NOT NULL "
            "AND consent_obtained_by IS NOT NULL)",
            name="consent_recorded",
        ),
        CheckConstraint("NOT rehearsal OR simulated", name="rehearsal_is_virtual"),
    )


class Condition(Base):
    """One block of the schedule: a garment x motion condition, run once with every method."""

    __tablename__ = "conditions"

    id: Mapped[int] = mapped_column(primary_key=True)
    slot_id: Mapped[int] = mapped_column(ForeignKey("participant_slots.id", ondelete="CASCADE"), index=True)
    block: Mapped[int] = mapped_column(Integer)
    garment: Mapped[str] = mapped_column(String(50))
    motion: Mapped[str] = mapped_column(String(50))
    params_json: Mapped[str] = mapped_column(Text, default="{}")
    motion_seed: Mapped[int] = mapped_column(Integer)

    slot: Mapped[ParticipantSlot] = relationship(back_populates="conditions")
    trials: Mapped[list[Trial]] = relationship(back_populates="condition", order_by="Trial.order")

    __table_args__ = (
        UniqueConstraint("slot_id", "block"),
        CheckConstraint("block >= 1", name="block_positive"),
    )


class Trial(Base):
    """A planned trial (condition x method); every try at it is an Attempt, and all attempts are kept."""

    __tablename__ = "trials"

    id: Mapped[int] = mapped_column(primary_key=True)
    condition_id: Mapped[int] = mapped_column(ForeignKey("conditions.id", ondelete="CASCADE"), index=True)
    order: Mapped[int] = mapped_column(Integer)
    method: Mapped[str] = mapped_column(String(50))
    status: Mapped[str] = mapped_column(String(20), default="pending")

    condition: Mapped[Condition] = relationship(back_populates="trials")
    attempts: Mapped[list[Attempt]] = relationship(back_populates="trial", order_by="Attempt.number")

    __table_args__ = (
        UniqueConstraint("condition_id", "order"),
        CheckConstraint(_in("status", TRIAL_STATUSES), name="status_known"),
        CheckConstraint('"order" >= 1', name="order_positive"),
    )


class Attempt(Base):
    __tablename__ = "attempts"

    id: Mapped[int] = mapped_column(primary_key=True)
    trial_id: Mapped[int] = mapped_column(ForeignKey("trials.id", ondelete="CASCADE"), index=True)
    number: Mapped[int] = mapped_column(Integer)
    status: Mapped[str] = mapped_column(String(20), default="running")
    accepted: Mapped[bool] = mapped_column(Boolean, default=False)
    backend: Mapped[str] = mapped_column(String(20))
    tier: Mapped[str | None] = mapped_column(String(20))
    simulated: Mapped[bool] = mapped_column(Boolean, default=False)
    operator: Mapped[str | None] = mapped_column(String(100))
    started_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow)
    ended_at: Mapped[datetime | None] = mapped_column(DateTime(timezone=True))
    termination_reason: Mapped[str | None] = mapped_column(String(50))
    covered_arm_length_cm: Mapped[float | None] = mapped_column(Float)
    dressing_ratio: Mapped[float | None] = mapped_column(Float)
    insertion_success: Mapped[bool | None] = mapped_column(Boolean)
    recording_path: Mapped[str | None] = mapped_column(String(500))
    recording_sha256: Mapped[str | None] = mapped_column(String(64))
    # which rig (host and study folder) holds the recording: several rigs may share one PostgreSQL study
    recording_rig: Mapped[str | None] = mapped_column(String(300))
    # an operator stop: why (studyapp.attempt.STOP_REASONS) and what the operator (or the protocol) decided
    stop_reason: Mapped[str | None] = mapped_column(String(30))
    stop_decision: Mapped[str | None] = mapped_column(String(10))
    # real time only: whether the loop missed the protocol's rates ([timing]), and the figures it was judged on
    timing_degraded: Mapped[bool | None] = mapped_column(Boolean)
    timing_json: Mapped[str | None] = mapped_column(Text)

    trial: Mapped[Trial] = relationship(back_populates="attempts")
    ratings: Mapped[list[Rating]] = relationship(back_populates="attempt", order_by="Rating.scale")
    safety_events: Mapped[list[SafetyEvent]] = relationship(back_populates="attempt")

    __table_args__ = (
        UniqueConstraint("trial_id", "number"),
        CheckConstraint(_in("status", ATTEMPT_STATUSES), name="status_known"),
        CheckConstraint("number >= 1", name="number_positive"),
        CheckConstraint("dressing_ratio IS NULL OR dressing_ratio BETWEEN 0 AND 1", name="ratio_range"),
        CheckConstraint("covered_arm_length_cm IS NULL OR covered_arm_length_cm >= 0", name="covered_nonneg"),
        CheckConstraint("NOT accepted OR status = 'completed'", name="accepted_is_completed"),
        CheckConstraint("ended_at IS NULL OR ended_at >= started_at", name="ends_after_start"),
        CheckConstraint(
            "stop_decision IS NULL OR " + _in("stop_decision", STOP_DECISIONS), name="decision_known"
        ),
    )


class Rating(Base):
    """A subjective rating: level 0 (best, score 1.0) .. 5 (worst, score 0.0) on one of the two scales."""

    __tablename__ = "ratings"

    id: Mapped[int] = mapped_column(primary_key=True)
    attempt_id: Mapped[int] = mapped_column(ForeignKey("attempts.id", ondelete="CASCADE"), index=True)
    scale: Mapped[str] = mapped_column(String(30))
    level: Mapped[int] = mapped_column(Integer)
    score: Mapped[float] = mapped_column(Float)
    simulated: Mapped[bool] = mapped_column(Boolean, default=False)

    attempt: Mapped[Attempt] = relationship(back_populates="ratings")

    __table_args__ = (
        UniqueConstraint("attempt_id", "scale"),
        CheckConstraint(_in("scale", RATING_SCALES), name="scale_known"),
        CheckConstraint("level BETWEEN 0 AND 5", name="level_range"),
        CheckConstraint("score BETWEEN 0 AND 1", name="score_range"),
    )


class SafetyEvent(Base):
    __tablename__ = "safety_events"

    id: Mapped[int] = mapped_column(primary_key=True)
    attempt_id: Mapped[int] = mapped_column(ForeignKey("attempts.id", ondelete="CASCADE"), index=True)
    at: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow)
    t_s: Mapped[float] = mapped_column(Float)  # seconds since the attempt started
    kind: Mapped[str] = mapped_column(String(50))
    value: Mapped[float | None] = mapped_column(Float)
    limit_value: Mapped[float | None] = mapped_column(Float)
    details_json: Mapped[str] = mapped_column(Text, default="{}")

    attempt: Mapped[Attempt] = relationship(back_populates="safety_events")


class Note(Base):
    __tablename__ = "notes"

    id: Mapped[int] = mapped_column(primary_key=True)
    study_id: Mapped[int] = mapped_column(ForeignKey("studies.id", ondelete="CASCADE"), index=True)
    participant_id: Mapped[int | None] = mapped_column(ForeignKey("participants.id"))
    trial_id: Mapped[int | None] = mapped_column(ForeignKey("trials.id"))
    attempt_id: Mapped[int | None] = mapped_column(ForeignKey("attempts.id"))
    author: Mapped[str] = mapped_column(String(100))
    created_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow)
    text: Mapped[str] = mapped_column(Text)

    __table_args__ = (CheckConstraint("length(text) > 0", name="text_nonempty"),)


class Demonstration(Base):
    """A demonstration dataset (an episode store on disk) known to this study."""

    __tablename__ = "demonstrations"

    id: Mapped[int] = mapped_column(primary_key=True)
    path: Mapped[str] = mapped_column(String(500))
    source: Mapped[str] = mapped_column(String(10))
    n_episodes: Mapped[int] = mapped_column(Integer)
    sha256: Mapped[str] = mapped_column(String(64))
    operator: Mapped[str | None] = mapped_column(String(100))
    created_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow)

    __table_args__ = (
        CheckConstraint(_in("source", ("sim", "real")), name="source_known"),
        CheckConstraint("n_episodes >= 0", name="episodes_nonneg"),
    )


class PolicyCheckpoint(Base):
    __tablename__ = "policy_checkpoints"

    id: Mapped[int] = mapped_column(primary_key=True)
    method: Mapped[str] = mapped_column(String(50))
    path: Mapped[str] = mapped_column(String(500))
    sha256: Mapped[str] = mapped_column(String(64), unique=True)
    data_sha256: Mapped[str | None] = mapped_column(String(64))
    config_json: Mapped[str] = mapped_column(Text, default="{}")
    created_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow)


class AccessEntry(Base):
    """A deliberate look behind the blinding: unblinding the study (with a typed reason), each later view of the
    method key, and each opening of the live view's engineering panel (adaptation details)."""

    __tablename__ = "access_log"

    id: Mapped[int] = mapped_column(primary_key=True)
    study_id: Mapped[int] = mapped_column(ForeignKey("studies.id", ondelete="CASCADE"), index=True)
    at: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow)
    actor: Mapped[str] = mapped_column(String(100))
    kind: Mapped[str] = mapped_column(String(30))
    reason: Mapped[str | None] = mapped_column(Text)
    attempt_id: Mapped[int | None] = mapped_column(ForeignKey("attempts.id"))

    __table_args__ = (
        CheckConstraint(_in("kind", ACCESS_KINDS), name="kind_known"),
        CheckConstraint("kind != 'unblind' OR length(reason) > 0", name="unblind_has_reason"),
    )


class AuditEntry(Base):
    """Append-only (database triggers forbid UPDATE and DELETE): who changed what, when, from what, why."""

    __tablename__ = "audit_log"

    id: Mapped[int] = mapped_column(primary_key=True)
    at: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow)
    actor: Mapped[str] = mapped_column(String(100))
    action: Mapped[str] = mapped_column(String(10))
    table_name: Mapped[str] = mapped_column(String(50))
    row_id: Mapped[int | None] = mapped_column(Integer)
    field: Mapped[str | None] = mapped_column(String(50))
    old_value: Mapped[str | None] = mapped_column(Text)
    new_value: Mapped[str | None] = mapped_column(Text)
    reason: Mapped[str | None] = mapped_column(Text)

    __table_args__ = (CheckConstraint(_in("action", ("create", "update", "delete")), name="action_known"),)
