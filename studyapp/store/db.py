"""Engines, sessions, migrations and the audit hook of the study store. Nothing is built at import time.

Two backends: SQLite (the embedded default, one file in the study folder) and PostgreSQL (a server several rigs
and dry-run drivers write to at once). Both run the same Alembic migrations and the same audit hook.
"""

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

from sqlalchemy import URL, Engine, create_engine, event, inspect, make_url, text
from sqlalchemy.orm import Session, sessionmaker
from sqlalchemy.pool import QueuePool

from studyapp.errors import (
    DamagedStoreError,
    NewerStoreError,
    NotAStudyError,
    ReadOnlyStudyError,
    StateError,
    StoreLockedError,
    UserError,
)
from studyapp.store.models import AuditEntry, Base

MIGRATIONS_DIR = Path(__file__).parent / "migrations"


BUSY_TIMEOUT_MS = 10_000  # how long a writer queues behind another (dry-run workers commit in turn)
SQLITE_HEADER = b"SQLite format 3\x00"
PG_CONNECT_TIMEOUT_S = 10  # an unreachable server is reported after this long, not after the OS's TCP timeout
# A writer waiting on another's row lock gives up after this long with StoreLockedError, as SQLite's busy timeout.
PG_LOCK_TIMEOUT_MS = BUSY_TIMEOUT_MS
PG_MIGRATION_WAIT_S = 300  # a migration waits this long for another process's migration of the same store
# Key of the transaction-level advisory lock that makes two processes migrating one PostgreSQL store take turns.
PG_MIGRATION_LOCK = 0x5354_4D47  # "STMG"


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
    elif make_url(url).get_backend_name() == "postgresql":
        # Timestamps come back in UTC whatever the server's zone, as SQLite's naive UTC values are read here.
        engine = create_engine(
            url,
            pool_pre_ping=True,
            connect_args={
                "connect_timeout": PG_CONNECT_TIMEOUT_S,
                "application_name": "studyapp",
                "options": f"-c timezone=UTC -c lock_timeout={int(PG_LOCK_TIMEOUT_MS)}",
            },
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


def alembic_config(engine: Engine | None = None):  # -> alembic.config.Config
    """Alembic's configuration for this app's migrations. Migrations run on a connection handed in
    (``cfg.attributes["connection"]``, see :func:`migrate`), so no URL (nor its password) is kept in it."""
    from alembic.config import Config

    cfg = Config()
    cfg.set_main_option("script_location", str(MIGRATIONS_DIR))
    return cfg


def migrate(engine: Engine, revision: str = "head") -> None:
    """Upgrade the database to `revision` (default: the newest), in one transaction.

    On PostgreSQL two processes opening a store that is behind (two rigs started together) take turns on an
    advisory lock; the second then finds the store at head and has nothing to do.
    """
    from alembic import command

    cfg = alembic_config(engine)
    with engine.begin() as conn:
        if conn.dialect.name == "postgresql":
            conn.execute(text(f"SET LOCAL lock_timeout = '{int(PG_MIGRATION_WAIT_S)}s'"))
            conn.execute(text("SELECT pg_advisory_xact_lock(:k)"), {"k": PG_MIGRATION_LOCK})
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
    readonly_why: str = ""  # what makes it read-only, when it is not the folder (a server's refusal)

    @property
    def dialect(self) -> str:
        """The backend's name: "sqlite" or "postgresql"."""
        return self.engine.dialect.name

    @contextmanager
    def session(self, actor: str | None = None, reason: str | None = None) -> Iterator[Session]:
        """A unit of work: commits on success, rolls back everything on any error (nothing half-written)."""
        if self.readonly:
            why = self.readonly_why or "no write permission or a read-only file system"
            where = (
                "as a user that may write there" if self.readonly_why else "where the folder can be written"
            )
            raise ReadOnlyStudyError(
                f"{self.location} is read-only ({why}); this command changes the study, so run it {where}. "
                "Reading commands (status, schedule, export, report, verify) work as they are"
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


def check_revision(
    location: str, revision: str | None, tables: frozenset[str] | None, *, kind: str = "SQLite database"
) -> str:
    """'head' or 'behind' for a store of this app; else the error that says what the file (or database) is."""
    known = known_revisions()
    heads = set(known) - {d for d in known.values() if d}
    head = next(iter(heads))
    if revision is None:
        if tables is not None and not tables:
            how = "`studyapp init --study NEW_FOLDER`" + (" --db URL" if kind != "SQLite database" else "")
            raise NotAStudyError(
                f"{location} is an empty {kind}, not a study store; it was left as it is. Create a "
                f"study with {how}"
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

    A ``postgresql+psycopg://`` URL opens a server's database with the equivalent checks (see
    :func:`open_postgres`); a ``sqlite:///`` URL is the same as its path.
    """
    url = str(url_or_path)
    if "://" in url:
        try:
            parsed = make_url(url)
        except Exception:
            raise UserError(
                f"{url!r} is not a database URL (expected e.g. postgresql+psycopg://HOST/NAME)"
            ) from None
        if parsed.get_backend_name() == "sqlite":
            if not parsed.database or parsed.database == ":memory:":
                raise UserError(f"{url}: a study store is a file; name it (sqlite:///PATH)")
            url = parsed.database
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
        backend = make_url(url).get_backend_name()
        opener = SERVER_BACKENDS.get(backend)
        if opener is None:
            raise UserError(
                f"{redacted(url)}: a {backend!r} store is not supported; the store is SQLite (study.db in the "
                f"study folder) or a server of: {', '.join(sorted(SERVER_BACKENDS))}"
            )
        return opener(url, create=create)
    if state == "behind":
        # An older store of this app is upgraded in place; Alembic's batch mode keeps SQLite's constraints.
        try:
            migrate(engine)
        except Exception:
            engine.dispose()
            raise
    return _store(engine, readonly=readonly, location=location)


def _store(engine: Engine, *, readonly: bool, location: str, readonly_why: str = "") -> Store:
    factory = sessionmaker(bind=engine, expire_on_commit=False)
    _install_audit(factory)
    return Store(
        engine=engine, sessions=factory, readonly=readonly, location=location, readonly_why=readonly_why
    )


# ---------------------------------------------------------------------------------------------------------------
# PostgreSQL: the same checks, told apart by what the server says (unreachable, no such database, refused login,
# a database without this app's tables, a newer revision, a user or server that may not write).


def redacted(url: str | URL) -> str:
    """The URL without its password: what is shown, logged and written into a study folder."""
    u = make_url(url) if isinstance(url, str) else url
    # URL.set(password=None) would keep the password (None there means "unchanged"): build it anew.
    bare = URL.create(u.drivername, u.username, None, u.host, u.port, u.database, u.query)
    return bare.render_as_string(hide_password=False)


def _first_line(exc: BaseException) -> str:
    lines = [ln.strip() for ln in str(exc).splitlines() if ln.strip()]
    return lines[0] if lines else type(exc).__name__


def classify_pg_error(exc: BaseException, location: str = "the study store") -> StateError | UserError:
    """The app's error for a PostgreSQL (psycopg) error met while opening, reading or writing the store.

    libpq reports connection failures as text, without an SQLSTATE, so those are told apart by their words;
    errors the server raised inside a session carry one.
    """
    msg = str(exc)
    low = msg.lower()
    line = _first_line(exc).removeprefix("connection failed: ").removeprefix("connection is bad: ")
    sqlstate = getattr(exc, "sqlstate", None) or ""
    if sqlstate.startswith("23"):
        return StateError(f"{location} refused the change ({line}); nothing was written")
    if "database" in low and "does not exist" in low:
        return NotAStudyError(
            f"{location}: the server has no such database ({line.split('FATAL:')[-1].strip()}). Create an empty "
            "one (`createdb NAME`) and a study in it with `studyapp init --study NEW_FOLDER --db URL`"
        )
    if "role" in low and "does not exist" in low:
        return StateError(f"{location}: the server knows no such user ({line.split('FATAL:')[-1].strip()})")
    if "password" in low or "authentication failed" in low:
        return StateError(
            f"{location}: the server refused the login ({line.split('FATAL:')[-1].strip()}). studyapp never "
            "keeps a password in the study folder: put it in ~/.pgpass (or the file $PGPASSFILE names) or "
            "$PGPASSWORD, or give the whole URL in $STUDYAPP_DB"
        )
    if sqlstate == "25006" or "read-only transaction" in low:
        return ReadOnlyStudyError(f"{location} is read-only ({line}); this command writes to the study")
    if sqlstate == "42501" or "permission denied" in low:
        return ReadOnlyStudyError(f"{location}: this user may not write the study ({line})")
    if sqlstate in ("40001", "40P01", "55P03"):  # serialisation failure, deadlock, lock timeout
        return StoreLockedError(
            f"{location}: another writer holds what this change needs ({line}); try again"
        )
    if not sqlstate and any(
        w in low
        for w in (
            "connection refused",
            "no such file or directory",
            "could not translate host name",
            "timeout expired",
            "could not connect",
            "server closed the connection",
            "connection to server",
            "network is unreachable",
            "no route to host",
        )
    ):
        return StateError(
            f"cannot reach the PostgreSQL server of {location} ({line}). Check that the server runs and that "
            "this machine may connect to it (host, port, pg_hba.conf); nothing was written"
        )
    return StateError(f"{location}: {line}")


def classify_db_error(exc: BaseException, location: str | None = None) -> StateError | UserError | None:
    """The app's error for a database error of either backend (a SQLAlchemy wrapper is unwrapped); None when
    `exc` is not a database error at all."""
    from sqlalchemy.exc import DBAPIError

    if isinstance(exc, DBAPIError) and exc.orig is not None:
        exc = exc.orig
    if isinstance(exc, sqlite3.Error):
        return classify_sqlite_error(exc, Path(location) if location else None)
    try:
        import psycopg
    except ImportError:  # pragma: no cover - psycopg is a dependency
        return None
    if isinstance(exc, psycopg.Error):
        return classify_pg_error(exc, location or "the study store")
    return None


def _pg_probe(conn: Any) -> tuple[frozenset[str], str | None, bool, str]:
    """(tables, this app's revision, whether a study is in it, why it cannot be written or "") of a database."""
    tables = frozenset(inspect(conn).get_table_names())
    revision = None
    if "alembic_version" in tables:
        rows = conn.execute(text("SELECT version_num FROM alembic_version")).all()
        revision = rows[0][0] if len(rows) == 1 else None
    has_study = False
    if "studies" in tables and revision is not None:
        has_study = bool(conn.execute(text("SELECT EXISTS (SELECT 1 FROM studies)")).scalar())
    why = ""
    if conn.execute(text("SELECT pg_is_in_recovery()")).scalar():
        why = "the server is a standby that only serves reads"
    elif conn.execute(text("SELECT current_setting('default_transaction_read_only')")).scalar() == "on":
        why = "this user's or database's transactions are read-only (default_transaction_read_only)"
    elif {"attempts", "trials", "audit_log"} <= tables:
        may = conn.execute(
            text(
                "SELECT has_table_privilege('attempts', 'INSERT') AND has_table_privilege('trials', 'UPDATE') "
                "AND has_table_privilege('audit_log', 'INSERT')"
            )
        ).scalar()
        if not may:
            why = f"the user {conn.execute(text('SELECT current_user')).scalar()!r} may only read the study"
    return tables, revision, has_study, why


def open_postgres(url: str, *, create: bool = False) -> Store:
    """Open (or, with ``create``, prepare) the PostgreSQL store at `url`; see :func:`open_store`.

    A new study goes into an empty database, or into one that carries this app's schema and no study yet (made
    ready by an administrator); a database holding a study, another application's tables or a newer revision
    is refused unchanged.
    """
    location = redacted(url)
    engine = make_engine(url)
    try:
        try:
            with engine.connect() as conn:
                tables, revision, has_study, readonly_why = _pg_probe(conn)
        except Exception as exc:
            translated = classify_db_error(exc, location)
            if translated is None:
                raise
            raise translated from None
        if create:
            if readonly_why:
                raise ReadOnlyStudyError(f"{location} is read-only ({readonly_why}); no study can be created")
            if tables:
                check_revision(location, revision, tables, kind="PostgreSQL database")
                if has_study:
                    raise StateError(
                        f"{location} already holds a study; a new study needs a database of its own "
                        "(`createdb NAME`). To give another rig a folder for that study, use `studyapp init "
                        "--study NEW_FOLDER --db URL --join`"
                    )
            migrate(engine)
            return _store(engine, readonly=False, location=location)
        state = check_revision(location, revision, tables, kind="PostgreSQL database")
        if readonly_why and state == "behind":
            raise ReadOnlyStudyError(
                f"{location} needs upgrading to this version's schema, but it is read-only ({readonly_why}); "
                "open it once as a user that may write there"
            )
        if state == "behind":
            migrate(engine)
        return _store(engine, readonly=bool(readonly_why), location=location, readonly_why=readonly_why)
    except BaseException:
        engine.dispose()
        raise


# Server backends by SQLAlchemy backend name; SQLite (a path) is handled by open_store itself.
SERVER_BACKENDS = {"postgresql": open_postgres}


__all__ = [
    "Base",
    "Probe",
    "Store",
    "check_revision",
    "classify_db_error",
    "classify_pg_error",
    "classify_sqlite_error",
    "current_revision",
    "head_revision",
    "make_engine",
    "migrate",
    "open_postgres",
    "open_store",
    "probe_sqlite",
    "redacted",
]
