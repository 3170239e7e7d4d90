"""An open study: its folder, its store, its row id and its frozen protocol; and who the actor of a change is."""

from __future__ import annotations

import getpass
import os
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

from sqlalchemy.orm import Session

from protocols.schema import Protocol
from studyapp.store.db import Store


def default_actor() -> str:
    """Who is at the keyboard: $STUDYAPP_OPERATOR, else the login name."""
    return os.environ.get("STUDYAPP_OPERATOR") or getpass.getuser()


@dataclass
class StudyHandle:
    """An open study folder: its store, its row id and its frozen protocol."""

    path: Path
    store: Store
    study_id: int
    protocol: Protocol

    @property
    def recordings_dir(self) -> Path:
        return self.path / "recordings"

    @property
    def reports_dir(self) -> Path:
        return self.path / "reports"

    @contextmanager
    def session(self, actor: str | None = None, reason: str | None = None) -> Iterator[Session]:
        with self.store.session(actor=actor or default_actor(), reason=reason) as s:
            yield s

    @contextmanager
    def read(self) -> Iterator[Session]:
        with self.store.read() as s:
            yield s

    def close(self) -> None:
        self.store.close()

    def __enter__(self) -> StudyHandle:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
