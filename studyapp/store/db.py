"""Engines, sessions, migrations and the audit hook of the study store. Nothing is built at import time."""

from __future__ import annotations

import json
import os
import sqlite3
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from datetime import date, datetime
from pathlib import Path
from typing import Any
from urllib.parse import quote

from sqlalchemy import Engine, create_engine, event, inspect
from sqlalchemy.orm import Session, sessionmaker
from sqlalchemy.pool import QueuePool

from studyapp.errors import (
    DamagedStoreError,
    NewerStoreError,
    NotAStudyError,
    ReadOnlyStudyError,
    StateError,
    StoreLockedError,
)
from studyapp.store.models import AuditEntry, Base

MIGRATIONS_DIR = Path(__file__).parent / "migrations"


BUSY_TIMEOUT_MS = 10_000  # how long a writer queues behind another (dry-run workers commit in turn)
SQLITE_HEADER = b"SQLite format 3\x00"


def make_engine(url: str, *, readonly_path: Path | None = None) -> Engine:
    """An engine for a SQLAlchemy URL. SQLite gets WAL, foreign keys on and synchronous=FULL on every connection.

    synchronous=FULL (not WAL's usual NORMAL) so that a committed trial survives a power cut or a pulled cable,
    not only a crash of this process.

    ``readonly_path``: open that SQLite file without ever writing (a study folder on a read-only mount or
    without write permission); ``url`` is then ignored.
    """
    if readonly_path is not None:
        uri = _readonly_uri(readonly_path)
        # A pool of its own connections, as for a file URL ("sqlite://" alone would share one per thread).
        engine = create_engine(
            "sqlite://",
            creator=lambda: sqlite3.connect(uri, uri=True, timeout=BUSY_TIMEOUT_MS / 1000),
            poolclass=QueuePool,
        )
    else:
        engine = create_engine(url)
    if engine.dialect.name == "sqlite":

        @event.listens_for(engine, "connect")
        def _pragmas(dbapi_conn: Any, _record: Any) -> None:
            # Let SQLAlchemy, not pysqlite, decide when transactions begin (needed for SAVEPOINT and DDL).
            dbapi_conn.isolation_level = None
            cur = dbapi_conn.cursor()
            if readonly_path is None:  # the journal mode is a write to the file's header; a reader leaves it
                cur.execute("PRAGMA journal_mode=WAL")
            cur.execute("PRAGMA foreign_keys=ON")
            cur.execute("PRAGMA synchronous=FULL")
            cur.execute(f"PRAGMA busy_timeout={int(BUSY_TIMEOUT_MS)}")
            cur.close()

        @event.listens_for(engine, "begin")
        def _begin(conn: Any) -> None:
            # Writers take the write lock up front (IMMEDIATE), so two writers queue on the busy timeout instead
            # of one failing half-way when it upgrades; readers use a plain deferred BEGIN and never block.
            readonly = conn.get_execution_options().get("studyapp_readonly", False)
            conn.exec_driver_sql("BEGIN" if readonly or readonly_path is not None else "BEGIN IMMEDIATE")

    return engine


def _readonly_uri(path: Path) -> str:
    """A URI that reads `path` without creating or changing any file beside it.

    ``mode=ro`` still needs the WAL index (-shm) beside the database, which a read-only folder cannot hold;
    ``immutable=1`` reads the file as it is. That is only right when no committed transaction waits in a -wal
    file, which the opener checks first (it refuses such a store rather than show stale data).
    """
    return f"file:{quote(str(Path(path).resolve()))}?immutable=1"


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
    """An open study store: the engine and a session factory with the audit hook installed.

    A store opened ``readonly`` (its folder cannot be written) serves :meth:`read` as usual and refuses
    :meth:`session` before anything is begun, naming the folder.
    """

    engine: Engine
    sessions: sessionmaker[Session]
    readonly: bool = False
    location: str = ""

    @contextmanager
    def session(self, actor: str | None = None, reason: str | None = None) -> Iterator[Session]:
        """A unit of work: commits on success, rolls back everything on any error (nothing half-written)."""
        if self.readonly:
            raise ReadOnlyStudyError(
                f"{self.location} is read-only (no write permission or a read-only file system); this command "
                "changes the study, so run it where the folder can be written. Reading commands (status, "
                "schedule, export, report, verify) work as they are"
            )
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


# ---------------------------------------------------------------------------------------------------------------
# Opening: tell "not a study", "damaged", "newer than this app", "read-only" and "locked" apart before any write.


@dataclass(frozen=True)
class Probe:
    """What a look at a SQLite file found, without writing a byte: its tables and this app's revision in it."""

    path: Path
    writable: bool
    tables: frozenset[str]
    revision: str | None


def known_revisions() -> dict[str, str | None]:
    """Every revision of this app's migration chain -> the revision it follows (None for the first)."""
    from alembic.config import Config
    from alembic.script import ScriptDirectory

    cfg = Config()
    cfg.set_main_option("script_location", str(MIGRATIONS_DIR))
    script = ScriptDirectory.from_config(cfg)
    return {r.revision: r.down_revision for r in script.walk_revisions()}  # type: ignore[misc]


def folder_writable(path: Path) -> bool:
    """Whether this process may create and change files in `path`'s folder and `path` itself (if it exists).

    os.access honours permissions and read-only mounts (EROFS) alike; SQLite needs the folder writable too,
    for its -wal and -shm files beside the database.
    """
    folder = path.parent if path.parent != Path("") else Path(".")
    if not os.access(folder, os.W_OK | os.X_OK):
        return False
    return not path.exists() or os.access(path, os.W_OK)


def _damaged(path: Path | None, what: str) -> DamagedStoreError:
    name = str(path) if path is not None else "the study store (study.db)"
    recordings = f"under {path.parent / 'recordings'} " if path is not None else ""
    return DamagedStoreError(
        f"{name} is damaged ({what}). It was not changed. Restore study.db from a backup; the recordings "
        f"{recordings}are separate files and are intact"
    )


def _locked(path: Path | None) -> StoreLockedError:
    name = str(path) if path is not None else "the study store"
    return StoreLockedError(
        f"{name} is locked by another process (waited {BUSY_TIMEOUT_MS / 1000:g} s): a run, dry-run or "
        "another command is writing to this study. Try again when it has finished"
    )


def classify_sqlite_error(exc: sqlite3.Error, path: Path | None = None) -> StateError:
    """The app's error for a SQLite error met while reading or writing the store (at `path`, when known)."""
    msg = str(exc).lower()
    name = str(path) if path is not None else "the study store"
    if isinstance(exc, sqlite3.IntegrityError):
        return StateError(f"{name} refused the change ({exc}); nothing was written")
    if "locked" in msg or "busy" in msg:
        return _locked(path)
    if "not a database" in msg or "malformed" in msg or "corrupt" in msg:
        return _damaged(path, str(exc))
    if "readonly" in msg or "read-only" in msg:
        where = path.parent if path is not None else "the study folder"
        return ReadOnlyStudyError(f"{where} is read-only ({exc}); this command writes to the study")
    if "disk i/o" in msg or "unable to open" in msg:
        return StateError(f"{name} could not be read ({exc}); check the disk and the file's permissions")
    if "full" in msg:
        return StateError(f"{name}: {exc}; free some space and try again (nothing was written)")
    return StateError(f"{name}: {exc}")


def probe_sqlite(path: Path) -> Probe:
    """Look at a SQLite study file without changing it; raise the app's error for anything but a readable store.

    Order matters: an empty or foreign file is "not a study" (and never migrated into), bytes that are not
    SQLite or a file shorter than its header says are "damaged", a lock held past the busy timeout is "locked".
    """
    path = Path(path)
    try:
        size = path.stat().st_size
        with open(path, "rb") as f:
            header = f.read(100)
    except IsADirectoryError:
        raise NotAStudyError(f"{path} is a folder, not a study store") from None
    except FileNotFoundError:
        raise NotAStudyError(f"no study store at {path}") from None
    except PermissionError as exc:
        raise StateError(f"{path} cannot be read: {exc.strerror}") from None
    if size == 0:
        raise NotAStudyError(
            f"{path} is an empty file (0 bytes), not a study store; it was left as it is. Create a study "
            "with `studyapp init --study NEW_FOLDER`"
        )
    if not header.startswith(SQLITE_HEADER):
        raise _damaged(path, "it is not an SQLite database: its first bytes are not the SQLite header")
    if len(header) < 100:
        raise _damaged(path, f"truncated to {size} bytes, shorter than the 100-byte header")
    page_size = int.from_bytes(header[16:18], "big")
    page_size = 65536 if page_size == 1 else page_size
    n_pages = int.from_bytes(header[28:32], "big")
    header_size_valid = header[92:96] == header[24:28]  # SQLite's own test that the page count is current
    wal = path.with_name(path.name + "-wal")
    wal_pending = wal.exists() and wal.stat().st_size > 0
    if page_size < 512 or page_size & (page_size - 1):
        raise _damaged(path, f"its header names an impossible page size {page_size}")
    if not wal_pending and header_size_valid and n_pages and size < n_pages * page_size:
        raise _damaged(path, f"truncated: {size} bytes of the {n_pages * page_size} its header records")
    if not wal_pending and size < page_size:
        raise _damaged(path, f"truncated: {size} bytes, less than one {page_size}-byte page")
    writable = folder_writable(path)
    if not writable and wal_pending:
        raise ReadOnlyStudyError(
            f"{path.parent} is read-only, and {wal.name} beside the store holds committed changes not yet "
            "folded into it; reading now would show stale data. Open the study once where it can be written"
        )
    # Writable: a plain connection that only reads (the last one to close folds and removes -wal/-shm, as any
    # reader would); read-only: immutable, creating nothing.
    uri = f"file:{quote(str(path.resolve()))}" + ("" if writable else "?immutable=1")
    try:
        con = sqlite3.connect(uri, uri=True, timeout=BUSY_TIMEOUT_MS / 1000)
    except sqlite3.Error as exc:
        raise classify_sqlite_error(exc, path) from None
    try:
        con.execute(f"PRAGMA busy_timeout={int(BUSY_TIMEOUT_MS)}")
        check = [r[0] for r in con.execute("PRAGMA quick_check(5)")]
        if check != ["ok"]:
            raise _damaged(path, "; ".join(check))
        tables = frozenset(r[0] for r in con.execute("SELECT name FROM sqlite_master WHERE type = 'table'"))
        revision = None
        if "alembic_version" in tables:
            rows = con.execute("SELECT version_num FROM alembic_version").fetchall()
            revision = rows[0][0] if len(rows) == 1 else None
    except sqlite3.Error as exc:
        raise classify_sqlite_error(exc, path) from None
    finally:
        con.close()
    return Probe(path=path, writable=writable, tables=tables, revision=revision)


def check_revision(location: str, revision: str | None, tables: frozenset[str] | None) -> str:
    """'head' or 'behind' for a store of this app; else the error that says what the file is."""
    known = known_revisions()
    heads = set(known) - {d for d in known.values() if d}
    head = next(iter(heads))
    if revision is None:
        if tables is not None and not tables:
            raise NotAStudyError(
                f"{location} is an empty SQLite database, not a study store; it was left as it is. Create a "
                "study with `studyapp init --study NEW_FOLDER`"
            )
        shown = (
            ", ".join(sorted(tables)[:5]) + (", ..." if tables and len(tables) > 5 else "") if tables else ""
        )
        raise NotAStudyError(
            f"{location} is not a study store of this app (it holds another application's tables"
            + (f": {shown}" if shown else "")
            + "); it was left as it is"
        )
    if revision not in known:
        if tables is not None and "studies" not in tables:
            raise NotAStudyError(f"{location} is another application's database (revision {revision!r})")
        raise NewerStoreError(
            f"{location} was written by a newer studyapp (store revision {revision!r}; this version knows up "
            f"to {head!r}). It was not changed; open it with the newer studyapp (pip install -U studyapp)"
        )
    return "head" if revision == head else "behind"


def open_store(url_or_path: str | Path, *, create: bool = False) -> Store:
    """Open the store at a SQLAlchemy URL or a SQLite file path; with ``create=True`` make a new one.

    Migrations run only on a new store (``create``) or on one that carries this app's revision and is behind;
    an empty, foreign, damaged or newer file raises the matching error of :mod:`studyapp.errors` and is never
    written to. A store whose folder cannot be written opens read-only (:attr:`Store.readonly`).
    """
    url = str(url_or_path)
    readonly = False
    location = url
    if "://" not in url:
        path = Path(url)
        location = str(path)
        if create:
            if path.exists():
                raise StateError(f"{path} already exists; a new study store is only made in a new file")
            engine = make_engine(f"sqlite:///{path}")
            migrate(engine)
            return _store(engine, readonly=False, location=str(path.parent))
        probe = probe_sqlite(path)
        state = check_revision(str(path), probe.revision, probe.tables)
        readonly = not probe.writable
        if readonly and state == "behind":
            raise ReadOnlyStudyError(
                f"{path} needs upgrading to this version's schema, but {path.parent} is read-only; open it "
                "once where it can be written"
            )
        engine = make_engine("", readonly_path=path) if readonly else make_engine(f"sqlite:///{path}")
        location = str(path.parent)
    else:
        engine = make_engine(url)
        if create:
            migrate(engine)
            return _store(engine, readonly=False, location=location)
        from sqlalchemy import inspect as sa_inspect

        tables = frozenset(sa_inspect(engine).get_table_names())
        state = check_revision(location, current_revision(engine), tables)
    if state == "behind":
        # An older store of this app is upgraded in place; Alembic's batch mode keeps SQLite's constraints.
        try:
            migrate(engine)
        except Exception:
            engine.dispose()
            raise
    return _store(engine, readonly=readonly, location=location)


def _store(engine: Engine, *, readonly: bool, location: str) -> Store:
    factory = sessionmaker(bind=engine, expire_on_commit=False)
    _install_audit(factory)
    return Store(engine=engine, sessions=factory, readonly=readonly, location=location)


__all__ = [
    "Base",
    "Probe",
    "Store",
    "check_revision",
    "classify_sqlite_error",
    "current_revision",
    "head_revision",
    "make_engine",
    "migrate",
    "open_store",
    "probe_sqlite",
]
