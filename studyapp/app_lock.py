"""One writer per study: the terminal app holds an exclusive flock on a file in the study folder while it has
the study open, so a second app on the same folder is refused with who holds it, instead of both writing.

The kernel drops the lock when the holder dies (killed, crashed), so a stale lock file never blocks a restart.
"""

from __future__ import annotations

import fcntl
import json
import os
import socket
from datetime import UTC, datetime
from pathlib import Path
from typing import IO

from studyapp.errors import StateError

LOCK_NAME = ".studyapp-app.lock"


class StudyLock:
    """An exclusive, non-blocking lock on ``<study>/.studyapp-app.lock``; release() or close the process to free."""

    def __init__(self, study_dir: Path, holder: str) -> None:
        self.path = Path(study_dir) / LOCK_NAME
        self.holder = holder
        self._file: IO[str] | None = None

    def acquire(self) -> StudyLock:
        f = open(self.path, "a+", encoding="utf-8")  # noqa: SIM115 - held open for the lock's lifetime
        try:
            fcntl.flock(f.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            f.seek(0)
            who = _describe(f.read())
            f.close()
            raise StateError(
                f"the study {self.path.parent} is already open in another studyapp window{who}; "
                "one writer per study: close it there first"
            ) from None
        self._file = f
        self._since = datetime.now(UTC).isoformat(timespec="seconds")
        self._write()
        return self

    def name_holder(self, operator: str) -> None:
        """Who holds the study, once the app knows (it asks at start-up): a second window names them."""
        self.holder = operator
        if self._file is not None:
            self._write()

    def _write(self) -> None:
        assert self._file is not None
        info = {
            "pid": os.getpid(),
            "host": socket.gethostname(),
            "operator": self.holder,
            "since": self._since,
        }
        self._file.seek(0)
        self._file.truncate()
        self._file.write(json.dumps(info))
        self._file.flush()

    def release(self) -> None:
        if self._file is not None:
            self._file.close()  # closing the descriptor drops the flock
            self._file = None

    @property
    def held(self) -> bool:
        return self._file is not None

    def __enter__(self) -> StudyLock:
        return self.acquire()

    def __exit__(self, *exc: object) -> None:
        self.release()


def _describe(text: str) -> str:
    try:
        info = json.loads(text)
    except ValueError:
        return ""
    return f" (operator {info.get('operator')}, pid {info.get('pid')} on {info.get('host')}, since {info.get('since')})"
