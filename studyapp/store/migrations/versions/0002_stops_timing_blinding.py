"""operator stops, loop timing, blinding access, rehearsal participants, the rig of a recording

Revision ID: 0002
Revises: 0001
Create Date: 2026-12-22

- trials and attempts may be ``stopped``: an operator stop waits for the operator's word (why, and whether the
  trial counts as it is or runs again); attempts keep that word (``stop_reason``, ``stop_decision``);
- attempts keep whether the real-time loop held the protocol's rates (``timing_degraded``, ``timing_json``) and
  which rig holds their recording (``recording_rig``: several rigs may share one PostgreSQL study);
- participants may be ``rehearsal`` participants (virtual, their outcomes entered by hand);
- ``access_log``: each deliberate look behind the blinding (unblinding, views of the key, the engineering panel).

SQLite rebuilds a table to change its CHECK constraints (Alembic's batch mode); the trigger on ``attempts`` goes
with the old table and is made again.
"""

import importlib

import sqlalchemy as sa
from alembic import op

revision = "0002"
down_revision = "0001"
branch_labels = None
depends_on = None

_initial = importlib.import_module("studyapp.store.migrations.versions.0001_initial_schema")

OLD_TRIAL = ("pending", "running", "awaiting_outcome", "completed", "skipped")
NEW_TRIAL = ("pending", "running", "stopped", "awaiting_outcome", "completed", "skipped")
OLD_ATTEMPT = ("running", "awaiting_outcome", "completed", "interrupted", "aborted")
NEW_ATTEMPT = ("running", "stopped", "awaiting_outcome", "completed", "interrupted", "aborted")


def _in(column: str, values: tuple[str, ...]) -> str:
    return f"{column} IN ({', '.join(repr(v) for v in values)})"


def _attempt_trigger(make: bool) -> None:
    """SQLite: the trigger on attempts names participants and trials, which are rebuilt here; it is dropped
    before the rebuilds (SQLite refuses to rename a table a trigger names) and made again after them."""
    if op.get_bind().dialect.name == "sqlite":
        op.execute("DROP TRIGGER IF EXISTS attempts_need_active_participant")
        if make:
            op.execute(_initial.TRIGGERS["attempts_need_active_participant"])


def upgrade() -> None:
    _attempt_trigger(make=False)
    op.create_table(
        "access_log",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("study_id", sa.Integer(), nullable=False),
        sa.Column("at", sa.DateTime(timezone=True), nullable=False),
        sa.Column("actor", sa.String(length=100), nullable=False),
        sa.Column("kind", sa.String(length=30), nullable=False),
        sa.Column("reason", sa.Text(), nullable=True),
        sa.Column("attempt_id", sa.Integer(), nullable=True),
        sa.CheckConstraint(
            "kind IN ('unblind', 'key_view', 'engineering_panel')", name=op.f("ck_access_log_kind_known")
        ),
        sa.CheckConstraint(
            "kind != 'unblind' OR length(reason) > 0", name=op.f("ck_access_log_unblind_has_reason")
        ),
        sa.ForeignKeyConstraint(
            ["attempt_id"], ["attempts.id"], name=op.f("fk_access_log_attempt_id_attempts")
        ),
        sa.ForeignKeyConstraint(
            ["study_id"], ["studies.id"], name=op.f("fk_access_log_study_id_studies"), ondelete="CASCADE"
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_access_log")),
    )
    op.create_index(op.f("ix_access_log_study_id"), "access_log", ["study_id"], unique=False)
    with op.batch_alter_table("participants") as batch_op:
        batch_op.add_column(sa.Column("rehearsal", sa.Boolean(), nullable=False, server_default="0"))
        batch_op.create_check_constraint("rehearsal_is_virtual", "NOT rehearsal OR simulated")
    with op.batch_alter_table("trials") as batch_op:
        batch_op.drop_constraint(op.f("ck_trials_status_known"), type_="check")
        batch_op.create_check_constraint("status_known", _in("status", NEW_TRIAL))
    with op.batch_alter_table("attempts") as batch_op:
        batch_op.add_column(sa.Column("recording_rig", sa.String(length=300), nullable=True))
        batch_op.add_column(sa.Column("stop_reason", sa.String(length=30), nullable=True))
        batch_op.add_column(sa.Column("stop_decision", sa.String(length=10), nullable=True))
        batch_op.add_column(sa.Column("timing_degraded", sa.Boolean(), nullable=True))
        batch_op.add_column(sa.Column("timing_json", sa.Text(), nullable=True))
        batch_op.drop_constraint(op.f("ck_attempts_status_known"), type_="check")
        batch_op.create_check_constraint("status_known", _in("status", NEW_ATTEMPT))
        batch_op.create_check_constraint(
            "decision_known", "stop_decision IS NULL OR stop_decision IN ('counts', 'rerun')"
        )
    _attempt_trigger(make=True)


def downgrade() -> None:
    _attempt_trigger(make=False)
    with op.batch_alter_table("attempts") as batch_op:
        batch_op.drop_constraint(op.f("ck_attempts_decision_known"), type_="check")
        batch_op.drop_constraint(op.f("ck_attempts_status_known"), type_="check")
        batch_op.create_check_constraint("status_known", _in("status", OLD_ATTEMPT))
        for column in ("timing_json", "timing_degraded", "stop_decision", "stop_reason", "recording_rig"):
            batch_op.drop_column(column)
    with op.batch_alter_table("trials") as batch_op:
        batch_op.drop_constraint(op.f("ck_trials_status_known"), type_="check")
        batch_op.create_check_constraint("status_known", _in("status", OLD_TRIAL))
    with op.batch_alter_table("participants") as batch_op:
        batch_op.drop_constraint(op.f("ck_participants_rehearsal_is_virtual"), type_="check")
        batch_op.drop_column("rehearsal")
    op.drop_index(op.f("ix_access_log_study_id"), table_name="access_log")
    op.drop_table("access_log")
    _attempt_trigger(make=True)
