"""Shared fixtures: small real studies in temporary folders (no mocks of the store)."""

from __future__ import annotations

import glob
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

PG_BINDIR_ENV = (
    "STUDYAPP_PG_BINDIR"  # another distribution's server binaries; Debian's are found by themselves
)
PG_SERVER_USER = "postgres"  # the server refuses to run as root; Debian's package makes this user


def _pg_bindir() -> Path:
    if os.environ.get(PG_BINDIR_ENV):
        candidates = [Path(os.environ[PG_BINDIR_ENV])]
    else:
        found = glob.glob("/usr/lib/postgresql/*/bin")
        candidates = sorted((Path(d) for d in found), key=lambda d: int(d.parent.name), reverse=True)
    for d in candidates:
        if (d / "initdb").is_file() and (d / "pg_ctl").is_file():
            return d
    pytest.fail(
        "PostgreSQL's server is not installed (no initdb/pg_ctl under /usr/lib/postgresql/*/bin): install "
        "Debian's `postgresql` package (`./dev setup` does) or name the binaries' folder in $" + PG_BINDIR_ENV
    )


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


def _as_server_user(cmd: list[str]) -> list[str]:
    if os.geteuid() != 0:
        return cmd
    import pwd

    try:
        pwd.getpwnam(PG_SERVER_USER)
    except KeyError:
        pytest.fail(f"the tests run as root and there is no {PG_SERVER_USER!r} user to run PostgreSQL as")
    return ["runuser", "-u", PG_SERVER_USER, "--", *cmd]


@pytest.fixture(scope="session")
def postgres_server() -> Iterator[PostgresServer]:
    bindir = _pg_bindir()
    root = Path(tempfile.mkdtemp(prefix="studyapp-pg-"))
    if os.geteuid() == 0:
        shutil.chown(root, user=PG_SERVER_USER)
    data, log = root / "data", root / "server.log"
    run = {"check": True, "capture_output": True, "text": True, "timeout": 120}
    try:
        subprocess.run(
            _as_server_user(
                [
                    str(bindir / "initdb"),
                    "-D",
                    str(data),
                    "-U",
                    "studyapp",
                    "--auth=trust",
                    "--no-sync",
                    "-E",
                    "UTF8",
                    "--no-locale",
                ]
            ),
            **run,
        )
        # Durability off (a throwaway server); no TCP listener at all, only the socket in `root`.
        options = (
            f"-c listen_addresses='' -c unix_socket_directories='{root}' -c fsync=off "
            "-c synchronous_commit=off -c full_page_writes=off -c max_connections=200"
        )
        subprocess.run(
            _as_server_user(
                [
                    str(bindir / "pg_ctl"),
                    "-D",
                    str(data),
                    "-l",
                    str(log),
                    "-w",
                    "-t",
                    "60",
                    "-o",
                    options,
                    "start",
                ]
            ),
            **run,
        )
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
