"""Engines, sessions, migrations and the audit hook of the study store. Nothing is built at import time."""

from __future__ import annotations

import json
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from datetime import date, datetime
from pathlib import Path
from typing import Any

from sqlalchemy import Engine, create_engine, event, inspect
from sqlalchemy.orm import Session, sessionmaker

from studyapp.store.models import AuditEntry, Base

MIGRATIONS_DIR = Path(__file__).parent / "migrations"


def make_engine(url: str) -> Engine:
    """An engine for a SQLAlchemy URL. SQLite gets WAL, foreign keys on and synchronous=FULL on every connection.

    synchronous=FULL (not WAL's usual NORMAL) so that a committed trial survives a power cut or a pulled cable,
    not only a crash of this process.
    """
    engine = create_engine(url)
    if engine.dialect.name == "sqlite":

        @event.listens_for(engine, "connect")
        def _pragmas(dbapi_conn: Any, _record: Any) -> None:
            # Let SQLAlchemy, not pysqlite, decide when transactions begin (needed for SAVEPOINT and DDL).
            dbapi_conn.isolation_level = None
            cur = dbapi_conn.cursor()
            cur.execute("PRAGMA journal_mode=WAL")
            cur.execute("PRAGMA foreign_keys=ON")
            cur.execute("PRAGMA synchronous=FULL")
            cur.execute("PRAGMA busy_timeout=10000")
            cur.close()

        @event.listens_for(engine, "begin")
        def _begin(conn: Any) -> None:
            # Writers take the write lock up front (IMMEDIATE), so two writers queue on the busy timeout instead
            # of one failing half-way when it upgrades; readers use a plain deferred BEGIN and never block.
            readonly = conn.get_execution_options().get("studyapp_readonly", False)
            conn.exec_driver_sql("BEGIN" if readonly else "BEGIN IMMEDIATE")

    return engine


def alembic_config(engine: Engine):  # -> alembic.config.Config
    from alembic.config import Config

    cfg = Config()
    cfg.set_main_option("script_location", str(MIGRATIONS_DIR))
    cfg.set_main_option("sqlalchemy.url", engine.url.render_as_string(hide_password=False))
    return cfg


def migrate(engine: Engine, revision: str = "head") -> None:
    """Upgrade the database to `revision` (default: the newest)."""
    from alembic import command

    cfg = alembic_config(engine)
    with engine.begin() as conn:
        cfg.attributes["connection"] = conn
        command.upgrade(cfg, revision)


def current_revision(engine: Engine) -> str | None:
    from alembic.runtime.migration import MigrationContext

    with engine.connect() as conn:
        return MigrationContext.configure(conn).get_current_revision()


def head_revision(engine: Engine) -> str:
    from alembic.script import ScriptDirectory

    heads = ScriptDirectory.from_config(alembic_config(engine)).get_heads()
    if len(heads) != 1:
        raise RuntimeError(f"the migration chain has {len(heads)} heads, expected one: {heads}")
    return heads[0]


def _jsonable(value: Any) -> str | None:
    if value is None:
        return None
    if isinstance(value, datetime | date):
        return value.isoformat()
    if isinstance(value, bool | int | float | str):
        return json.dumps(value)
    return json.dumps(str(value))


def _install_audit(session_factory: sessionmaker[Session]) -> None:
    """Every change made through a session leaves audit rows: one per changed column, with old and new values.

    The actor and the reason come from ``session.info["actor"]`` / ``session.info["reason"]``; a change with no
    actor is refused, so no code path can edit the store anonymously.
    """

    @event.listens_for(session_factory, "before_flush")
    def _audit(session: Session, _ctx: Any, _instances: Any) -> None:
        actor = session.info.get("actor")
        reason = session.info.get("reason")
        entries: list[AuditEntry] = []
        pending = [o for o in session.new if not isinstance(o, AuditEntry)]
        for obj in session.dirty:
            if isinstance(obj, AuditEntry) or not session.is_modified(obj, include_collections=False):
                continue
            state = inspect(obj)
            for attr in state.mapper.column_attrs:
                hist = state.attrs[attr.key].history
                if not hist.has_changes():
                    continue
                old = hist.deleted[0] if hist.deleted else None
                new = hist.added[0] if hist.added else None
                if _jsonable(old) == _jsonable(new):
                    continue
                entries.append(
                    AuditEntry(
                        actor=actor or "",
                        action="update",
                        table_name=obj.__tablename__,
                        row_id=getattr(obj, "id", None),
                        field=attr.key,
                        old_value=_jsonable(old),
                        new_value=_jsonable(new),
                        reason=reason,
                    )
                )
        for obj in session.deleted:
            entries.append(
                AuditEntry(
                    actor=actor or "",
                    action="delete",
                    table_name=obj.__tablename__,
                    row_id=getattr(obj, "id", None),
                    reason=reason,
                )
            )
        if (entries or pending) and not actor:
            raise PermissionError("a change to the study store needs an actor (session.info['actor'])")
        session.add_all(entries)
        if pending:
            session.info.setdefault("_created", []).extend(pending)

    @event.listens_for(session_factory, "after_flush")
    def _audit_creates(session: Session, _ctx: Any) -> None:
        # Creations are logged after the flush, when the new rows have their ids.
        created = session.info.pop("_created", [])
        if not created:
            return
        actor, reason = session.info.get("actor"), session.info.get("reason")
        rows = [
            {
                "at": datetime.now().astimezone(),
                "actor": actor,
                "action": "create",
                "table_name": o.__tablename__,
                "row_id": getattr(o, "id", None),
                "field": None,
                "old_value": None,
                "new_value": None,
                "reason": reason,
            }
            for o in created
        ]
        session.connection().execute(AuditEntry.__table__.insert(), rows)


@dataclass
class Store:
    """An open study store: the engine and a session factory with the audit hook installed."""

    engine: Engine
    sessions: sessionmaker[Session]

    @contextmanager
    def session(self, actor: str | None = None, reason: str | None = None) -> Iterator[Session]:
        """A unit of work: commits on success, rolls back everything on any error (nothing half-written)."""
        with self.sessions() as session:
            session.info["actor"] = actor
            session.info["reason"] = reason
            try:
                yield session
                session.commit()
            except BaseException:
                session.rollback()
                raise

    @contextmanager
    def read(self) -> Iterator[Session]:
        """A read-only unit of work: a deferred transaction that never takes the write lock; nothing is committed."""
        with Session(
            bind=self.engine.execution_options(studyapp_readonly=True), expire_on_commit=False
        ) as session:
            try:
                yield session
                if session.new or session.dirty or session.deleted:
                    raise RuntimeError("a read-only session was used to change the store")
            finally:
                session.rollback()

    def close(self) -> None:
        self.engine.dispose()


def open_store(url_or_path: str | Path, *, create: bool = False) -> Store:
    """Open (and, with create=True, create and migrate) the store at a SQLAlchemy URL or a SQLite file path."""
    url = str(url_or_path)
    if "://" not in url:
        path = Path(url)
        if not create and not path.exists():
            raise FileNotFoundError(f"no study store at {path}")
        url = f"sqlite:///{path}"
    engine = make_engine(url)
    if create:
        migrate(engine)
    else:
        rev, head = current_revision(engine), head_revision(engine)
        if rev != head:
            # Old studies are upgraded in place; Alembic's batch mode keeps SQLite's constraints.
            migrate(engine)
    factory = sessionmaker(bind=engine, expire_on_commit=False)
    _install_audit(factory)
    return Store(engine=engine, sessions=factory)


__all__ = ["Base", "Store", "current_revision", "head_revision", "make_engine", "migrate", "open_store"]
