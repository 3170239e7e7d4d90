"""Shared fixtures: small real studies in temporary folders (no mocks of the store)."""

from __future__ import annotations

import itertools
import os
import shutil
import sqlite3
import subprocess
import tempfile
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import pytest
from pg_support import PG_ROOT_PREFIX, _as_server_user, _pg_bindir, start_server, stop_leftover_servers

from studyapp.study.folders import create_study
from studyapp.study.handle import StudyHandle
from studyapp.study.participants import enrol


@pytest.fixture
def canonical_study(tmp_path: Path, store_backend: StoreBackend) -> Iterator[StudyHandle]:
    study = create_study(tmp_path / "study", "canonical_motion", seed=7, actor="tester", db=store_backend.url)
    yield study
    study.close()


@pytest.fixture
def enrolled_study(canonical_study: StudyHandle) -> StudyHandle:
    enrol(canonical_study, sex="f", height_cm=165, arm_length_cm=70, actor="tester")
    enrol(canonical_study, sex="m", height_cm=182, arm_length_cm=80, actor="tester")
    return canonical_study


def _dump_store(study_dir: Path) -> list[str]:
    if (study_dir / "store.url").exists():
        return _dump_server_store(study_dir)
    con = sqlite3.connect(study_dir / "study.db")
    try:
        return list(con.iterdump())
    finally:
        con.close()


@pytest.fixture
def dump_store():
    """Every row of every table as SQL text: two dumps are equal iff the store did not change."""
    return _dump_store


# ---------------------------------------------------------------------------------------------------------------
# PostgreSQL: a throwaway server of Debian's package, started once per test session on a unix socket in a temp
# folder (no TCP listener), so the store's tests run against a real server on both backends. Missing binaries
# fail the tests that need them: CI must catch a broken install, never skip past it.
#
# A test run killed outright (kill -9, a closed terminal) cannot stop its server. Each server's folder names the
# test run that owns it (PG_OWNER_FILE: its pid and start time), and every session first stops the servers whose
# owner is gone and removes their folders; the servers of test runs still going (another shell's) are left alone.


@dataclass
class PostgresServer:
    """A running throwaway server: databases made on demand, URLs on its socket, superuser `studyapp`."""

    socket_dir: Path
    template: str = "studyapp_head"  # this app's schema at head, no study: the quick start of a test database
    _ids: itertools.count = field(default_factory=itertools.count)

    def url(self, database: str, user: str = "studyapp") -> str:
        return f"postgresql+psycopg://{user}@/{database}?host={self.socket_dir}"

    def admin(self, sql: str) -> None:
        from sqlalchemy import create_engine

        engine = create_engine(self.url("postgres"), isolation_level="AUTOCOMMIT")
        try:
            with engine.connect() as conn:
                conn.exec_driver_sql(sql)
        finally:
            engine.dispose()

    def new_database(self, *, empty: bool = False) -> str:
        """A new database's name: empty (template0), or with this app's schema at head and no study in it."""
        name = f"t{os.getpid()}_{next(self._ids)}"
        self.admin(f"CREATE DATABASE {name} TEMPLATE {'template0' if empty else self.template}")
        return name

    def drop_database(self, name: str) -> None:
        self.admin(f"DROP DATABASE IF EXISTS {name} WITH (FORCE)")


@pytest.fixture(scope="session")
def postgres_server() -> Iterator[PostgresServer]:
    bindir = _pg_bindir()
    stop_leftover_servers(bindir=bindir)  # what killed test runs left behind
    root = Path(tempfile.mkdtemp(prefix=PG_ROOT_PREFIX))
    data, log = root / "data", root / "server.log"
    try:
        start_server(root, bindir)
    except subprocess.CalledProcessError as exc:
        server_log = log.read_text(errors="replace") if log.exists() else ""
        shutil.rmtree(root, ignore_errors=True)
        pytest.fail(f"the test PostgreSQL server did not start: {exc.stderr or exc.stdout}\n{server_log}")
    server = PostgresServer(socket_dir=root)
    try:
        from studyapp.store.db import make_engine, migrate

        server.admin(f"CREATE DATABASE {server.template}")
        engine = make_engine(server.url(server.template))
        migrate(engine)
        engine.dispose()
        yield server
    finally:
        subprocess.run(
            _as_server_user([str(bindir / "pg_ctl"), "-D", str(data), "-m", "immediate", "-w", "stop"]),
            capture_output=True,
            timeout=60,
        )
        shutil.rmtree(root, ignore_errors=True)


@dataclass
class StoreBackend:
    """Which store a test's studies use: `url` is None for SQLite (study.db in the folder), else a fresh
    PostgreSQL database (with this app's schema, no study) that is dropped after the test."""

    name: str
    url: str | None = None
    server: PostgresServer | None = None
    databases: list[str] = field(default_factory=list)

    def empty_url(self, tmp_path: Path) -> str:
        """The URL of a new, empty database of this backend."""
        if self.server is None:
            return f"sqlite:///{tmp_path / f'empty{len(self.databases)}.db'}"
        name = self.server.new_database(empty=True)
        self.databases.append(name)
        return self.server.url(name)


BACKENDS = ("sqlite", "postgresql")


@pytest.fixture
def store_backend(request: pytest.FixtureRequest, monkeypatch: pytest.MonkeyPatch) -> Iterator[StoreBackend]:
    """SQLite unless a test asks for both, with
    ``@pytest.mark.parametrize("store_backend", ["sqlite", "postgresql"], indirect=True)``. $STUDYAPP_DB is
    unset either way (a test that wants `init` to find the database there sets it)."""
    name = getattr(request, "param", "sqlite")
    monkeypatch.delenv("STUDYAPP_DB", raising=False)
    if name == "sqlite":
        yield StoreBackend("sqlite")
        return
    if name != "postgresql":
        raise ValueError(f"unknown store backend {name!r}; expected one of {BACKENDS}")
    server: PostgresServer = request.getfixturevalue("postgres_server")
    db = server.new_database()
    backend = StoreBackend("postgresql", url=server.url(db), server=server, databases=[db])
    try:
        yield backend
    finally:
        for d in backend.databases:
            server.drop_database(d)


def _dump_server_store(study_dir: Path) -> list[str]:
    """A server store's every row as text, table by table, in a fixed order."""
    from sqlalchemy import create_engine, inspect, text

    from studyapp.study.location import store_url_of

    engine = create_engine(store_url_of(study_dir))
    try:
        with engine.connect() as conn:
            out = []
            for table in sorted(inspect(conn).get_table_names()):
                rows = conn.execute(text(f'SELECT * FROM "{table}"')).all()
                out += sorted(f"{table}: {tuple(r)!r}" for r in rows)
            return out
    finally:
        engine.dispose()
