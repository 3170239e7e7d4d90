"""initial schema

Revision ID: 0001
Revises:
Create Date: 2026-12-12

Tables, constraints, and the triggers that keep the audit trail append-only and refuse attempts for
withdrawn or unenrolled participants (checks a CHECK constraint cannot express across tables), in SQLite's
dialect and in PostgreSQL's (plpgsql functions; there TRUNCATE of the audit trail is refused as well).
The schedule seed is a BIGINT on PostgreSQL (its INTEGER is 32-bit; SQLite's INTEGER already holds 64 bits,
so the SQLite schema is unchanged).
"""

import sqlalchemy as sa
from alembic import op

revision = "0001"
down_revision = None
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.create_table(
        "audit_log",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("at", sa.DateTime(timezone=True), nullable=False),
        sa.Column("actor", sa.String(length=100), nullable=False),
        sa.Column("action", sa.String(length=10), nullable=False),
        sa.Column("table_name", sa.String(length=50), nullable=False),
        sa.Column("row_id", sa.Integer(), nullable=True),
        sa.Column("field", sa.String(length=50), nullable=True),
        sa.Column("old_value", sa.Text(), nullable=True),
        sa.Column("new_value", sa.Text(), nullable=True),
        sa.Column("reason", sa.Text(), nullable=True),
        sa.CheckConstraint(
            "action IN ('create', 'update', 'delete')", name=op.f("ck_audit_log_action_known")
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_audit_log")),
    )
    op.create_table(
        "demonstrations",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("path", sa.String(length=500), nullable=False),
        sa.Column("source", sa.String(length=10), nullable=False),
        sa.Column("n_episodes", sa.Integer(), nullable=False),
        sa.Column("sha256", sa.String(length=64), nullable=False),
        sa.Column("operator", sa.String(length=100), nullable=True),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.CheckConstraint("source IN ('sim', 'real')", name=op.f("ck_demonstrations_source_known")),
        sa.CheckConstraint("n_episodes >= 0", name=op.f("ck_demonstrations_episodes_nonneg")),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_demonstrations")),
    )
    op.create_table(
        "policy_checkpoints",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("method", sa.String(length=50), nullable=False),
        sa.Column("path", sa.String(length=500), nullable=False),
        sa.Column("sha256", sa.String(length=64), nullable=False),
        sa.Column("data_sha256", sa.String(length=64), nullable=True),
        sa.Column("config_json", sa.Text(), nullable=False),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_policy_checkpoints")),
        sa.UniqueConstraint("sha256", name=op.f("uq_policy_checkpoints_sha256")),
    )
    op.create_table(
        "studies",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("name", sa.String(length=200), nullable=False),
        sa.Column("protocol_name", sa.String(length=100), nullable=False),
        sa.Column("protocol_kind", sa.String(length=30), nullable=False),
        sa.Column("protocol_text", sa.Text(), nullable=False),
        sa.Column("protocol_sha256", sa.String(length=64), nullable=False),
        sa.Column("seed", sa.BigInteger().with_variant(sa.Integer(), "sqlite"), nullable=False),
        sa.Column("software_version", sa.String(length=50), nullable=False),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.Column("balance_json", sa.Text(), nullable=False),
        sa.CheckConstraint("length(protocol_sha256) = 64", name=op.f("ck_studies_sha256_length")),
        sa.CheckConstraint("seed >= 0", name=op.f("ck_studies_seed_nonnegative")),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_studies")),
    )
    op.create_table(
        "method_codes",
        sa.Column("study_id", sa.Integer(), nullable=False),
        sa.Column("method", sa.String(length=50), nullable=False),
        sa.Column("position", sa.Integer(), nullable=False),
        sa.Column("code", sa.String(length=4), nullable=False),
        sa.ForeignKeyConstraint(
            ["study_id"], ["studies.id"], name=op.f("fk_method_codes_study_id_studies"), ondelete="CASCADE"
        ),
        sa.PrimaryKeyConstraint("study_id", "method", name=op.f("pk_method_codes")),
        sa.UniqueConstraint("study_id", "code", name=op.f("uq_method_codes_study_id_code")),
        sa.UniqueConstraint("study_id", "position", name=op.f("uq_method_codes_study_id_position")),
    )
    op.create_table(
        "participant_slots",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("study_id", sa.Integer(), nullable=False),
        sa.Column("slot", sa.Integer(), nullable=False),
        sa.Column("body_model", sa.String(length=50), nullable=True),
        sa.CheckConstraint("slot >= 1", name=op.f("ck_participant_slots_slot_positive")),
        sa.ForeignKeyConstraint(
            ["study_id"],
            ["studies.id"],
            name=op.f("fk_participant_slots_study_id_studies"),
            ondelete="CASCADE",
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_participant_slots")),
        sa.UniqueConstraint("study_id", "slot", name=op.f("uq_participant_slots_study_id_slot")),
    )
    with op.batch_alter_table("participant_slots", schema=None) as batch_op:
        batch_op.create_index(batch_op.f("ix_participant_slots_study_id"), ["study_id"], unique=False)

    op.create_table(
        "conditions",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("slot_id", sa.Integer(), nullable=False),
        sa.Column("block", sa.Integer(), nullable=False),
        sa.Column("garment", sa.String(length=50), nullable=False),
        sa.Column("motion", sa.String(length=50), nullable=False),
        sa.Column("params_json", sa.Text(), nullable=False),
        sa.Column("motion_seed", sa.Integer(), nullable=False),
        sa.CheckConstraint("block >= 1", name=op.f("ck_conditions_block_positive")),
        sa.ForeignKeyConstraint(
            ["slot_id"],
            ["participant_slots.id"],
            name=op.f("fk_conditions_slot_id_participant_slots"),
            ondelete="CASCADE",
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_conditions")),
        sa.UniqueConstraint("slot_id", "block", name=op.f("uq_conditions_slot_id_block")),
    )
    with op.batch_alter_table("conditions", schema=None) as batch_op:
        batch_op.create_index(batch_op.f("ix_conditions_slot_id"), ["slot_id"], unique=False)

    op.create_table(
        "participants",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("study_id", sa.Integer(), nullable=False),
        sa.Column("slot_id", sa.Integer(), nullable=False),
        sa.Column("pseudonym", sa.String(length=20), nullable=False),
        sa.Column("sex", sa.String(length=1), nullable=False),
        sa.Column("height_cm", sa.Float(), nullable=False),
        sa.Column("arm_length_cm", sa.Float(), nullable=False),
        sa.Column("handedness", sa.String(length=10), nullable=True),
        sa.Column("simulated", sa.Boolean(), nullable=False),
        sa.Column("enrolled_at", sa.DateTime(timezone=True), nullable=False),
        sa.Column("consent_form_version", sa.String(length=50), nullable=True),
        sa.Column("consent_date", sa.String(length=10), nullable=True),
        sa.Column("consent_obtained_by", sa.String(length=100), nullable=True),
        sa.Column("withdrawn_at", sa.DateTime(timezone=True), nullable=True),
        sa.Column("withdrawal_reason", sa.Text(), nullable=True),
        sa.CheckConstraint(
            "handedness IS NULL OR handedness IN ('left', 'right', 'ambidextrous')",
            name=op.f("ck_participants_hand"),
        ),
        sa.CheckConstraint("sex IN ('f', 'm', 'x')", name=op.f("ck_participants_sex_known")),
        sa.CheckConstraint(
            "(withdrawn_at IS NULL) = (withdrawal_reason IS NULL)",
            name=op.f("ck_participants_withdrawal_has_reason"),
        ),
        sa.CheckConstraint("arm_length_cm BETWEEN 20 AND 120", name=op.f("ck_participants_arm_length_range")),
        sa.CheckConstraint("height_cm BETWEEN 50 AND 250", name=op.f("ck_participants_height_range")),
        sa.CheckConstraint(
            "simulated OR (consent_form_version IS NOT NULL AND consent_date IS NOT NULL AND consent_obtained_by IS NOT NULL)",
            name=op.f("ck_participants_consent_recorded"),
        ),
        sa.ForeignKeyConstraint(
            ["slot_id"], ["participant_slots.id"], name=op.f("fk_participants_slot_id_participant_slots")
        ),
        sa.ForeignKeyConstraint(
            ["study_id"], ["studies.id"], name=op.f("fk_participants_study_id_studies"), ondelete="CASCADE"
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_participants")),
        sa.UniqueConstraint("slot_id", name=op.f("uq_participants_slot_id")),
        sa.UniqueConstraint("study_id", "pseudonym", name=op.f("uq_participants_study_id_pseudonym")),
    )
    with op.batch_alter_table("participants", schema=None) as batch_op:
        batch_op.create_index(batch_op.f("ix_participants_study_id"), ["study_id"], unique=False)

    op.create_table(
        "trials",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("condition_id", sa.Integer(), nullable=False),
        sa.Column("order", sa.Integer(), nullable=False),
        sa.Column("method", sa.String(length=50), nullable=False),
        sa.Column("status", sa.String(length=20), nullable=False),
        sa.CheckConstraint(
            "status IN ('pending', 'running', 'awaiting_outcome', 'completed', 'skipped')",
            name=op.f("ck_trials_status_known"),
        ),
        sa.CheckConstraint('"order" >= 1', name=op.f("ck_trials_order_positive")),
        sa.ForeignKeyConstraint(
            ["condition_id"],
            ["conditions.id"],
            name=op.f("fk_trials_condition_id_conditions"),
            ondelete="CASCADE",
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_trials")),
        sa.UniqueConstraint("condition_id", "order", name=op.f("uq_trials_condition_id_order")),
    )
    with op.batch_alter_table("trials", schema=None) as batch_op:
        batch_op.create_index(batch_op.f("ix_trials_condition_id"), ["condition_id"], unique=False)

    op.create_table(
        "attempts",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("trial_id", sa.Integer(), nullable=False),
        sa.Column("number", sa.Integer(), nullable=False),
        sa.Column("status", sa.String(length=20), nullable=False),
        sa.Column("accepted", sa.Boolean(), nullable=False),
        sa.Column("backend", sa.String(length=20), nullable=False),
        sa.Column("tier", sa.String(length=20), nullable=True),
        sa.Column("simulated", sa.Boolean(), nullable=False),
        sa.Column("operator", sa.String(length=100), nullable=True),
        sa.Column("started_at", sa.DateTime(timezone=True), nullable=False),
        sa.Column("ended_at", sa.DateTime(timezone=True), nullable=True),
        sa.Column("termination_reason", sa.String(length=50), nullable=True),
        sa.Column("covered_arm_length_cm", sa.Float(), nullable=True),
        sa.Column("dressing_ratio", sa.Float(), nullable=True),
        sa.Column("insertion_success", sa.Boolean(), nullable=True),
        sa.Column("recording_path", sa.String(length=500), nullable=True),
        sa.Column("recording_sha256", sa.String(length=64), nullable=True),
        sa.CheckConstraint(
            "NOT accepted OR status = 'completed'", name=op.f("ck_attempts_accepted_is_completed")
        ),
        sa.CheckConstraint(
            "status IN ('running', 'awaiting_outcome', 'completed', 'interrupted', 'aborted')",
            name=op.f("ck_attempts_status_known"),
        ),
        sa.CheckConstraint(
            "covered_arm_length_cm IS NULL OR covered_arm_length_cm >= 0",
            name=op.f("ck_attempts_covered_nonneg"),
        ),
        sa.CheckConstraint(
            "dressing_ratio IS NULL OR dressing_ratio BETWEEN 0 AND 1", name=op.f("ck_attempts_ratio_range")
        ),
        sa.CheckConstraint(
            "ended_at IS NULL OR ended_at >= started_at", name=op.f("ck_attempts_ends_after_start")
        ),
        sa.CheckConstraint("number >= 1", name=op.f("ck_attempts_number_positive")),
        sa.ForeignKeyConstraint(
            ["trial_id"], ["trials.id"], name=op.f("fk_attempts_trial_id_trials"), ondelete="CASCADE"
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_attempts")),
        sa.UniqueConstraint("trial_id", "number", name=op.f("uq_attempts_trial_id_number")),
    )
    with op.batch_alter_table("attempts", schema=None) as batch_op:
        batch_op.create_index(batch_op.f("ix_attempts_trial_id"), ["trial_id"], unique=False)

    op.create_table(
        "notes",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("study_id", sa.Integer(), nullable=False),
        sa.Column("participant_id", sa.Integer(), nullable=True),
        sa.Column("trial_id", sa.Integer(), nullable=True),
        sa.Column("attempt_id", sa.Integer(), nullable=True),
        sa.Column("author", sa.String(length=100), nullable=False),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.Column("text", sa.Text(), nullable=False),
        sa.CheckConstraint("length(text) > 0", name=op.f("ck_notes_text_nonempty")),
        sa.ForeignKeyConstraint(["attempt_id"], ["attempts.id"], name=op.f("fk_notes_attempt_id_attempts")),
        sa.ForeignKeyConstraint(
            ["participant_id"], ["participants.id"], name=op.f("fk_notes_participant_id_participants")
        ),
        sa.ForeignKeyConstraint(
            ["study_id"], ["studies.id"], name=op.f("fk_notes_study_id_studies"), ondelete="CASCADE"
        ),
        sa.ForeignKeyConstraint(["trial_id"], ["trials.id"], name=op.f("fk_notes_trial_id_trials")),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_notes")),
    )
    with op.batch_alter_table("notes", schema=None) as batch_op:
        batch_op.create_index(batch_op.f("ix_notes_study_id"), ["study_id"], unique=False)

    op.create_table(
        "ratings",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("attempt_id", sa.Integer(), nullable=False),
        sa.Column("scale", sa.String(length=30), nullable=False),
        sa.Column("level", sa.Integer(), nullable=False),
        sa.Column("score", sa.Float(), nullable=False),
        sa.Column("simulated", sa.Boolean(), nullable=False),
        sa.CheckConstraint(
            "scale IN ('freedom_of_movement', 'comfort')", name=op.f("ck_ratings_scale_known")
        ),
        sa.CheckConstraint("level BETWEEN 0 AND 5", name=op.f("ck_ratings_level_range")),
        sa.CheckConstraint("score BETWEEN 0 AND 1", name=op.f("ck_ratings_score_range")),
        sa.ForeignKeyConstraint(
            ["attempt_id"], ["attempts.id"], name=op.f("fk_ratings_attempt_id_attempts"), ondelete="CASCADE"
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_ratings")),
        sa.UniqueConstraint("attempt_id", "scale", name=op.f("uq_ratings_attempt_id_scale")),
    )
    with op.batch_alter_table("ratings", schema=None) as batch_op:
        batch_op.create_index(batch_op.f("ix_ratings_attempt_id"), ["attempt_id"], unique=False)

    op.create_table(
        "safety_events",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("attempt_id", sa.Integer(), nullable=False),
        sa.Column("at", sa.DateTime(timezone=True), nullable=False),
        sa.Column("t_s", sa.Float(), nullable=False),
        sa.Column("kind", sa.String(length=50), nullable=False),
        sa.Column("value", sa.Float(), nullable=True),
        sa.Column("limit_value", sa.Float(), nullable=True),
        sa.Column("details_json", sa.Text(), nullable=False),
        sa.ForeignKeyConstraint(
            ["attempt_id"],
            ["attempts.id"],
            name=op.f("fk_safety_events_attempt_id_attempts"),
            ondelete="CASCADE",
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_safety_events")),
    )
    with op.batch_alter_table("safety_events", schema=None) as batch_op:
        batch_op.create_index(batch_op.f("ix_safety_events_attempt_id"), ["attempt_id"], unique=False)
    _create_triggers()


TRIGGERS = {
    "audit_log_no_update": """
        CREATE TRIGGER audit_log_no_update BEFORE UPDATE ON audit_log
        BEGIN SELECT RAISE(ABORT, 'audit_log is append-only'); END""",
    "audit_log_no_delete": """
        CREATE TRIGGER audit_log_no_delete BEFORE DELETE ON audit_log
        BEGIN SELECT RAISE(ABORT, 'audit_log is append-only'); END""",
    "attempts_need_active_participant": """
        CREATE TRIGGER attempts_need_active_participant BEFORE INSERT ON attempts
        WHEN NOT EXISTS (
            SELECT 1 FROM trials t
            JOIN conditions c ON c.id = t.condition_id
            JOIN participants p ON p.slot_id = c.slot_id
            WHERE t.id = NEW.trial_id AND p.withdrawn_at IS NULL)
        BEGIN SELECT RAISE(ABORT, 'no attempt for a withdrawn or unenrolled participant'); END""",
}


# The same rules in PostgreSQL's dialect. SQLSTATE 23000 (integrity_constraint_violation) so that a refused
# change surfaces as an IntegrityError, as SQLite's RAISE(ABORT) does.
PG_FUNCTIONS = {
    "audit_log_append_only": """
        CREATE FUNCTION audit_log_append_only() RETURNS trigger LANGUAGE plpgsql AS $$
        BEGIN
            RAISE EXCEPTION 'audit_log is append-only' USING ERRCODE = 'integrity_constraint_violation';
        END $$""",
    "attempts_need_active_participant": """
        CREATE FUNCTION attempts_need_active_participant() RETURNS trigger LANGUAGE plpgsql AS $$
        BEGIN
            IF NOT EXISTS (
                SELECT 1 FROM trials t
                JOIN conditions c ON c.id = t.condition_id
                JOIN participants p ON p.slot_id = c.slot_id
                WHERE t.id = NEW.trial_id AND p.withdrawn_at IS NULL) THEN
                RAISE EXCEPTION 'no attempt for a withdrawn or unenrolled participant'
                    USING ERRCODE = 'integrity_constraint_violation';
            END IF;
            RETURN NEW;
        END $$""",
}
PG_TRIGGERS = {
    "audit_log_no_update": (
        "audit_log",
        "CREATE TRIGGER audit_log_no_update BEFORE UPDATE ON audit_log "
        "FOR EACH ROW EXECUTE FUNCTION audit_log_append_only()",
    ),
    "audit_log_no_delete": (
        "audit_log",
        "CREATE TRIGGER audit_log_no_delete BEFORE DELETE ON audit_log "
        "FOR EACH ROW EXECUTE FUNCTION audit_log_append_only()",
    ),
    "audit_log_no_truncate": (
        "audit_log",
        "CREATE TRIGGER audit_log_no_truncate BEFORE TRUNCATE ON audit_log "
        "FOR EACH STATEMENT EXECUTE FUNCTION audit_log_append_only()",
    ),
    "attempts_need_active_participant": (
        "attempts",
        "CREATE TRIGGER attempts_need_active_participant BEFORE INSERT ON attempts "
        "FOR EACH ROW EXECUTE FUNCTION attempts_need_active_participant()",
    ),
}


def _create_triggers() -> None:
    dialect = op.get_bind().dialect.name
    if dialect == "sqlite":
        for sql in TRIGGERS.values():
            op.execute(sql)
    elif dialect == "postgresql":
        for sql in PG_FUNCTIONS.values():
            op.execute(sql)
        for _table, sql in PG_TRIGGERS.values():
            op.execute(sql)
    else:
        raise NotImplementedError(
            f"no audit-trail triggers for {dialect}; the store supports sqlite, postgresql"
        )


def downgrade() -> None:
    dialect = op.get_bind().dialect.name
    if dialect == "sqlite":
        for name in TRIGGERS:
            op.execute(f"DROP TRIGGER IF EXISTS {name}")
    elif dialect == "postgresql":
        for name, (table, _sql) in PG_TRIGGERS.items():
            op.execute(f"DROP TRIGGER IF EXISTS {name} ON {table}")
        for name in PG_FUNCTIONS:
            op.execute(f"DROP FUNCTION IF EXISTS {name}()")
    with op.batch_alter_table("safety_events", schema=None) as batch_op:
        batch_op.drop_index(batch_op.f("ix_safety_events_attempt_id"))

    op.drop_table("safety_events")
    with op.batch_alter_table("ratings", schema=None) as batch_op:
        batch_op.drop_index(batch_op.f("ix_ratings_attempt_id"))

    op.drop_table("ratings")
    with op.batch_alter_table("notes", schema=None) as batch_op:
        batch_op.drop_index(batch_op.f("ix_notes_study_id"))

    op.drop_table("notes")
    with op.batch_alter_table("attempts", schema=None) as batch_op:
        batch_op.drop_index(batch_op.f("ix_attempts_trial_id"))

    op.drop_table("attempts")
    with op.batch_alter_table("trials", schema=None) as batch_op:
        batch_op.drop_index(batch_op.f("ix_trials_condition_id"))

    op.drop_table("trials")
    with op.batch_alter_table("participants", schema=None) as batch_op:
        batch_op.drop_index(batch_op.f("ix_participants_study_id"))

    op.drop_table("participants")
    with op.batch_alter_table("conditions", schema=None) as batch_op:
        batch_op.drop_index(batch_op.f("ix_conditions_slot_id"))

    op.drop_table("conditions")
    with op.batch_alter_table("participant_slots", schema=None) as batch_op:
        batch_op.drop_index(batch_op.f("ix_participant_slots_study_id"))

    op.drop_table("participant_slots")
    op.drop_table("method_codes")
    op.drop_table("studies")
    op.drop_table("policy_checkpoints")
    op.drop_table("demonstrations")
    op.drop_table("audit_log")
