"""The embedded default study: a canonical-protocol study folder in the user's data directory, created on first
use with a virtual participant, so a newcomer runs a simulated trial within a minute of installing, and a
rehearsal participant, whose simulated trials' outcomes the newcomer enters by hand (the form a real participant's
trial needs, never seen otherwise before the first real session).

Headless: `studyapp tui` (no --study) and `studyapp walkthrough` both open it through :func:`open_default_study`.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

from studyapp.study.folders import create_study, open_study
from studyapp.study.handle import StudyHandle
from studyapp.study.participants import enrol, list_participants

DATA_DIR_ENV = (
    "STUDYAPP_DATA_DIR"  # overrides the platform's user data directory (tests, a lab's shared disk)
)
DEFAULT_PROTOCOL = "canonical_motion"
DEFAULT_SEED = 20261212
STUDY_FOLDER = "default-study"
# The virtual participant: an adult of median build (the simulator builds the arm from these figures).
VIRTUAL_PARTICIPANT = {"sex": "x", "height_cm": 172.0, "arm_length_cm": 74.0}


def data_dir() -> Path:
    """Where studyapp keeps its own files: $STUDYAPP_DATA_DIR, else the platform's user data directory."""
    override = os.environ.get(DATA_DIR_ENV)
    if override:
        return Path(override)
    import platformdirs

    return Path(platformdirs.user_data_dir("studyapp", appauthor=False))


def default_study_dir() -> Path:
    return data_dir() / STUDY_FOLDER


@dataclass
class DefaultStudy:
    """The opened study and what opening it did (for the face to say)."""

    study: StudyHandle
    created: bool = False
    enrolled: list[tuple[str, str]] = field(default_factory=list)  # (pseudonym, virtual | rehearsal)

    def messages(self) -> list[str]:
        out = []
        if self.created:
            out.append(
                f"created the default study {self.study.path} "
                f"({DEFAULT_PROTOCOL} protocol, seed {DEFAULT_SEED}, simulated backend)"
            )
        else:
            out.append(f"opened the study {self.study.path}")
        for p, kind in self.enrolled:
            out.append(
                f"enrolled virtual participant {p} (simulated: outcomes and ratings flagged as such)"
                if kind == "virtual"
                else f"enrolled rehearsal participant {p} (virtual: you enter its outcomes by hand, to rehearse)"
            )
        return out


def open_default_study(path: Path | None = None, *, actor: str) -> DefaultStudy:
    """Open the default study at `path` (default: :func:`default_study_dir`), creating it on first use.

    A study without participants gets one virtual participant, so a first trial can be run at once.
    """
    path = Path(path) if path is not None else default_study_dir()
    created = False
    if (path / "study.db").is_file():
        study = open_study(path)
    else:
        study = create_study(path, DEFAULT_PROTOCOL, DEFAULT_SEED, actor=actor)
        created = True
    enrolled = []
    try:
        if not list_participants(study):
            info = enrol(study, simulated=True, actor=actor, **VIRTUAL_PARTICIPANT)
            enrolled.append((info.pseudonym, "virtual"))
            info = enrol(study, rehearsal=True, actor=actor, **VIRTUAL_PARTICIPANT)
            enrolled.append((info.pseudonym, "rehearsal"))
    except BaseException:
        study.close()
        raise
    return DefaultStudy(study=study, created=created, enrolled=enrolled)
