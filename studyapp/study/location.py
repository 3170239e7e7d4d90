"""Where a study's store lives: ``study.db`` (SQLite) in the folder, or a PostgreSQL database that the folder's
``store.url`` names (never with its password; ``$STUDYAPP_DB`` may give the URL with one)."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

from sqlalchemy import make_url

from studyapp.errors import DamagedStoreError, UserError
from studyapp.store.db import redacted

DB_NAME = "study.db"  # the embedded store (SQLite) of a study folder
# A study whose store is a server holds this file instead: one line, the SQLAlchemy URL without a password.
STORE_URL_FILE = "store.url"
DB_ENV = "STUDYAPP_DB"  # a server URL: `init`'s default for --db, and an override of store.url (e.g. with a password)


def server_url(db: str | None) -> str | None:
    """The server URL a study's store lives at, checked; None for the embedded default (SQLite in the folder).

    Only a server URL is taken (``postgresql+psycopg://USER@HOST:PORT/NAME``): SQLite needs no URL, its store
    is ``study.db`` inside the study folder.
    """
    if db is None or not db.strip():
        return None
    db = db.strip()
    try:
        url = make_url(db)
    except Exception:
        raise UserError(
            f"--db {db!r} is not a database URL; expected postgresql+psycopg://USER@HOST/NAME"
        ) from None
    backend = url.get_backend_name()
    if backend == "sqlite":
        raise UserError(
            f"--db {redacted(url)}: SQLite is the default and needs no URL (the store is {DB_NAME} inside the "
            "study folder); --db names a PostgreSQL server's database"
        )
    if backend != "postgresql":
        raise UserError(
            f"--db {redacted(url)}: the store is SQLite (the default) or PostgreSQL, not {backend}"
        )
    if not url.database:
        raise UserError(f"--db {redacted(url)} names no database; add it: .../NAME")
    if url.drivername == "postgresql":
        url = url.set(drivername="postgresql+psycopg")  # psycopg 3 is the driver installed with the app
    return url.render_as_string(hide_password=False)


def _write_store_url(folder: Path, url: str) -> None:
    """The folder's note of which database holds its store: the URL without its password, never a password."""
    (folder / STORE_URL_FILE).write_text(
        "# The store of this study folder (studyapp). No password is kept here: libpq reads it from ~/.pgpass\n"
        "# (or the file $PGPASSFILE names) or $PGPASSWORD; $STUDYAPP_DB may give the whole URL instead.\n"
        f"{redacted(url)}\n",
        encoding="utf-8",
    )


def _same_database(a: str, b: str) -> bool:
    def where(u: Any) -> tuple[Any, ...]:
        # A host name, or the socket folder libpq takes from ?host=...
        return (u.host or u.query.get("host") or "", u.port or 5432, u.database)

    return where(make_url(a)) == where(make_url(b))


def store_url_of(path: Path) -> str | None:
    """The server URL of a study folder (its store.url, or $STUDYAPP_DB naming the same database), or None when
    the folder has no store.url (its store is study.db)."""
    f = Path(path) / STORE_URL_FILE
    try:
        lines = f.read_text(encoding="utf-8").splitlines()
    except FileNotFoundError:
        return None
    except (OSError, UnicodeDecodeError) as exc:
        raise DamagedStoreError(f"{f} cannot be read ({exc}); it names the study's database") from None
    entries = [ln.strip() for ln in lines if ln.strip() and not ln.lstrip().startswith("#")]
    if len(entries) != 1:
        raise DamagedStoreError(
            f"{f} should name one database URL, it holds {len(entries)} lines; write the study's URL back "
            "(postgresql+psycopg://USER@HOST/NAME)"
        )
    try:
        recorded = server_url(entries[0])
    except UserError as exc:
        raise DamagedStoreError(f"{f}: {exc}") from None
    assert recorded is not None
    override = server_url(os.environ.get(DB_ENV))
    if override is None:
        return recorded
    if not _same_database(override, recorded):
        raise UserError(
            f"${DB_ENV} names {redacted(override)}, but the study folder {path} belongs to {redacted(recorded)}; "
            f"unset {DB_ENV} or point it at the study's own database"
        )
    return override
