"""Who may know which method runs, and the deliberate looks behind the blinding.

The protocol's ``[blinding] blinded`` says who is blinded: the participant always; the experimenter too in the
canonical protocol. While the experimenter is blinded, the app names methods by their codes only and keeps
whatever tells methods apart (the trajectory adaptation's details) behind an engineering panel. Unblinding takes a
typed reason and is recorded (actor, time, reason) in the access log, as is every later view of the method key and
every opening of the engineering panel: as REDCap's and Sealed Envelope's randomisation modules keep theirs.
Headless: the app is a face over these; the CLI's reports and exports (the analyst's tools) reveal the mapping, as
docs/SPEC.md says reports do.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from datetime import datetime

from sqlalchemy import select

from protocols.vocabulary import METHODS
from studyapp.errors import FieldError, StateError
from studyapp.store.models import AccessEntry, MethodCode
from studyapp.study.handle import StudyHandle


@dataclass(frozen=True)
class Unblinding:
    at: datetime
    actor: str
    reason: str


def unblinding(study: StudyHandle) -> Unblinding | None:
    """When, by whom and why the study was unblinded (None: never)."""
    with study.read() as s:
        e = s.scalars(
            select(AccessEntry)
            .where(AccessEntry.study_id == study.study_id, AccessEntry.kind == "unblind")
            .order_by(AccessEntry.id)
            .limit(1)
        ).first()
        return None if e is None else Unblinding(at=e.at, actor=e.actor, reason=e.reason or "")


def experimenter_blinded(study: StudyHandle) -> bool:
    """Whether the experimenter's screens must show codes only now: the protocol blinds them and nobody has
    unblinded the study."""
    return study.protocol.spec.blinding.experimenter and unblinding(study) is None


def unblind(study: StudyHandle, reason: str, *, actor: str) -> Unblinding:
    """Unblind the study for the experimenter, with a typed reason (recorded; refused without one, and refused
    where the protocol blinds nobody but the participant, who is never unblinded by the app)."""
    if not study.protocol.spec.blinding.experimenter:
        raise StateError("this study's protocol does not blind the experimenter: there is nothing to unblind")
    if len(reason.strip()) < 5:
        raise FieldError("reason", "say why the study is unblinded (a few words at least); it is recorded")
    if unblinding(study) is not None:
        raise StateError("the study is already unblinded")
    _log(study, "unblind", reason.strip(), actor=actor)
    found = unblinding(study)
    assert found is not None
    return found


def method_key(study: StudyHandle, *, actor: str, why: str = "viewed") -> dict[str, str]:
    """The code -> method mapping, for a look that is recorded (``key_view``). Refused while the experimenter is
    still blinded: unblind first."""
    if experimenter_blinded(study):
        raise StateError(
            "the study is blinded for the experimenter: unblind it (with a reason) to see the key"
        )
    _log(study, "key_view", why, actor=actor)
    with study.read() as s:
        return dict(
            s.execute(
                select(MethodCode.code, MethodCode.method).where(MethodCode.study_id == study.study_id)
            ).all()
        )


def engineering_panel_opened(study: StudyHandle, attempt_id: int | None, *, actor: str) -> None:
    """Record that the operator opened the engineering panel (the adaptation's details) of an attempt."""
    _log(study, "engineering_panel", None, actor=actor, attempt_id=attempt_id)


def _log(
    study: StudyHandle, kind: str, reason: str | None, *, actor: str, attempt_id: int | None = None
) -> None:
    with study.session(actor=actor, reason=f"blinding: {kind}") as s:
        s.add(
            AccessEntry(study_id=study.study_id, actor=actor, kind=kind, reason=reason, attempt_id=attempt_id)
        )


class Redactor:
    """Replaces every method key and label in a text by the method's code ("method C"), for anything a blinded
    face shows that was not written for it (an error message naming a checkpoint, say)."""

    def __init__(self, codes: dict[str, str]) -> None:
        names: list[tuple[str, str]] = []
        for method, code in codes.items():
            names.append((method, code))
            if method in METHODS:
                names.append((METHODS[method], code))
        # longest first, so "Ours w/o TA" goes before "Ours" and "dp3_ta" before "dp3"
        names.sort(key=lambda nc: -len(nc[0]))
        self._pattern = re.compile(
            "|".join(rf"(?<![A-Za-z0-9]){re.escape(n)}(?![A-Za-z0-9])" for n, _ in names), re.IGNORECASE
        )
        self._code = {n.lower(): c for n, c in names}

    def __call__(self, text: str) -> str:
        return self._pattern.sub(lambda m: f"method {self._code[m.group(0).lower()]}", text)

    @classmethod
    def of(cls, study: StudyHandle) -> Redactor:
        with study.read() as s:
            codes = dict(
                s.execute(
                    select(MethodCode.method, MethodCode.code).where(MethodCode.study_id == study.study_id)
                ).all()
            )
        return cls(codes)
