"""Shared fixtures: small real studies in temporary folders (no mocks of the store)."""

from __future__ import annotations

import sqlite3
from collections.abc import Iterator
from pathlib import Path

import pytest

from studyapp.study import StudyHandle, create_study, enrol


@pytest.fixture
def canonical_study(tmp_path: Path) -> Iterator[StudyHandle]:
    study = create_study(tmp_path / "study", "canonical_motion", seed=7, actor="tester")
    yield study
    study.close()


@pytest.fixture
def enrolled_study(canonical_study: StudyHandle) -> StudyHandle:
    enrol(canonical_study, sex="f", height_cm=165, arm_length_cm=70, actor="tester")
    enrol(canonical_study, sex="m", height_cm=182, arm_length_cm=80, actor="tester")
    return canonical_study


def _dump_store(study_dir: Path) -> list[str]:
    con = sqlite3.connect(study_dir / "study.db")
    try:
        return list(con.iterdump())
    finally:
        con.close()


@pytest.fixture
def dump_store():
    """Every row of every table as SQL text: two dumps are equal iff the store did not change."""
    return _dump_store
