"""Attempt locks: a live runner holds its attempt's lock for the attempt's life, and the lock goes when the runner
does, so recovery can tell a dead runner's attempt from a live one."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

from sqlalchemy import text

from studyapp.study.handle import StudyHandle

# Attempt locks: a live runner holds its attempt's lock for the attempt's life, and the lock goes when the runner
# does (killed, crashed, power lost), so recovery can tell a dead runner's attempt from a live one. SQLite studies
# use a flock file per attempt in recordings/ (one machine); PostgreSQL studies a session-level advisory lock on
# the server, so a runner on another machine is seen alive too.


def attempt_lock_path(study: StudyHandle, attempt_id: int) -> Path:
    """The file a live runner holds an exclusive lock on while its attempt runs (the kernel drops it on death).
    SQLite studies only; a PostgreSQL study's attempt locks are advisory locks on the server."""
    return study.path / "recordings" / f".a{attempt_id:06d}.lock"


class AttemptLock:
    """A held attempt lock. ``close()`` removes the lock file and then drops the lock, so a finished attempt leaves
    no ``.aNNNNNN.lock`` behind (a killed runner leaves its file; recovery and ``status`` find it free)."""

    def __init__(self, path: Path, f: Any) -> None:
        self.path = path
        self._file = f

    def fileno(self) -> int:
        return self._file.fileno()

    @property
    def closed(self) -> bool:
        return self._file.closed

    def close(self) -> None:
        if self._file.closed:
            return
        try:
            # Only our own file: another process may have replaced the name since (it then holds that one).
            if os.stat(self.path).st_ino == os.fstat(self._file.fileno()).st_ino:
                self.path.unlink()
        except FileNotFoundError:
            pass
        finally:
            self._file.close()  # drops the flock; the attempt is already concluded in the store

    def __enter__(self) -> AttemptLock:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class _FlockAttemptLocks:
    """SQLite studies: an flock on recordings/.aNNNNNN.lock."""

    def hold(self, study: StudyHandle, attempt_id: int) -> AttemptLock:
        import fcntl

        path = attempt_lock_path(study, attempt_id)
        f = open(path, "a+")  # noqa: SIM115 - the caller owns the lock's lifetime
        try:
            fcntl.flock(f.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BaseException:
            f.close()
            raise
        return AttemptLock(path, f)

    def alive(self, study: StudyHandle, attempt_id: int) -> bool:
        import fcntl

        try:
            fd = os.open(attempt_lock_path(study, attempt_id), os.O_RDONLY)
        except FileNotFoundError:
            return False
        except OSError:
            return True  # cannot look: do not call a runner dead on a guess
        try:
            fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
        except BlockingIOError:
            return True
        finally:
            os.close(fd)  # closing drops the shared lock we may have taken
        return False

    def forget(self, study: StudyHandle, attempt_id: int) -> None:
        attempt_lock_path(study, attempt_id).unlink(missing_ok=True)


# The advisory-lock key space of attempt locks: (ATTEMPT_LOCK_CLASS, attempt id), PostgreSQL's two-int4 form.
# Advisory locks are per database and a study has a database of its own, so attempt ids do not collide.
ATTEMPT_LOCK_CLASS = 0x5354_4154  # "STAT"
# How soon the server notices a runner's machine gone without a goodbye (power cut, cable): TCP keepalives on
# the lock's connection (idle 30 s, then 3 probes 10 s apart); ignored on a local socket, where the kernel tells.
PG_LOCK_KEEPALIVES = {"tcp_keepalives_idle": 30, "tcp_keepalives_interval": 10, "tcp_keepalives_count": 3}


class AdvisoryAttemptLock:
    """A held attempt lock of a PostgreSQL study: a session-level advisory lock on a connection of its own, out of
    the pool, in autocommit (no transaction stays open for the attempt's life). ``close()`` releases the lock and
    closes the connection; a runner that dies drops its connection, and the server drops the lock with it."""

    def __init__(self, conn: Any, attempt_id: int) -> None:
        self._conn = conn
        self.attempt_id = attempt_id

    @property
    def closed(self) -> bool:
        return self._conn.closed

    def close(self) -> None:
        if self._conn.closed:
            return
        try:
            self._conn.execute(
                text("SELECT pg_advisory_unlock(CAST(:c AS integer), CAST(:a AS integer))"),
                {"c": ATTEMPT_LOCK_CLASS, "a": self.attempt_id},
            )
        except Exception:
            pass  # closing the connection below releases it as well
        finally:
            self._conn.close()  # detached from the pool: this really closes it

    def __enter__(self) -> AdvisoryAttemptLock:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class _AdvisoryAttemptLocks:
    """PostgreSQL studies: pg_try_advisory_lock(ATTEMPT_LOCK_CLASS, attempt id) held by the runner's session."""

    def hold(self, study: StudyHandle, attempt_id: int) -> AdvisoryAttemptLock:
        import errno

        conn = study.store.engine.connect().execution_options(isolation_level="AUTOCOMMIT")
        try:
            conn.detach()  # its own session, never handed back to the pool with the lock on it
            for name, value in PG_LOCK_KEEPALIVES.items():
                conn.execute(text(f"SET {name} = {int(value)}"))
            got = conn.execute(
                text("SELECT pg_try_advisory_lock(CAST(:c AS integer), CAST(:a AS integer))"),
                {"c": ATTEMPT_LOCK_CLASS, "a": attempt_id},
            ).scalar()
            if not got:
                raise BlockingIOError(
                    errno.EAGAIN, f"attempt {attempt_id} is held by another runner ({study.store.location})"
                )
        except BaseException:
            conn.close()
            raise
        return AdvisoryAttemptLock(conn, attempt_id)

    def alive(self, study: StudyHandle, attempt_id: int) -> bool:
        # Reads pg_locks only: takes no lock, so it never gets in the way of a runner taking its own.
        with study.store.engine.connect() as conn:
            return bool(
                conn.execute(
                    text(
                        "SELECT EXISTS (SELECT 1 FROM pg_locks WHERE locktype = 'advisory' AND granted "
                        "AND database = (SELECT oid FROM pg_database WHERE datname = current_database()) "
                        "AND classid::bigint = :c AND objid::bigint = :a AND objsubid = 2)"
                    ),
                    {"c": ATTEMPT_LOCK_CLASS, "a": attempt_id},
                ).scalar()
            )

    def forget(self, study: StudyHandle, attempt_id: int) -> None:
        pass  # nothing outlives the runner's session


_ATTEMPT_LOCKS: dict[str, Any] = {"sqlite": _FlockAttemptLocks(), "postgresql": _AdvisoryAttemptLocks()}


def _attempt_locks(study: StudyHandle) -> Any:
    return _ATTEMPT_LOCKS[study.store.engine.dialect.name]


def hold_attempt_lock(study: StudyHandle, attempt_id: int):  # -> AttemptLock | AdvisoryAttemptLock
    """Take attempt `attempt_id`'s lock; keep the returned object open while the attempt runs, ``close()`` it
    after. Raises BlockingIOError when another runner holds it. Prefer :func:`open_attempt`, which takes it before
    the attempt commits."""
    return _attempt_locks(study).hold(study, attempt_id)


def attempt_alive(study: StudyHandle, attempt_id: int) -> bool:
    """Whether a runner still holds this attempt's lock. Reads only: nothing is created, locked for long or written.

    No lock file (SQLite) or no advisory lock (PostgreSQL), or one nobody holds, means the runner is gone
    (killed, crashed, power lost).
    """
    return _attempt_locks(study).alive(study, attempt_id)


def forget_attempt_lock(study: StudyHandle, attempt_id: int) -> None:
    """Remove what a dead runner's lock left behind (its lock file; nothing on PostgreSQL)."""
    _attempt_locks(study).forget(study, attempt_id)
