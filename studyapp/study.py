"""Headless study operations: create a study folder, enrol and withdraw participants, read the schedule, record
and edit outcomes. The CLI and the TUI are faces over these functions; every change goes through the audited store.
"""

from __future__ import annotations

import getpass
import hashlib
import json
import os
import shutil
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import asdict, dataclass
from datetime import UTC, date, datetime
from pathlib import Path
from typing import Any

from sqlalchemy import func, inspect, make_url, select, text
from sqlalchemy.orm import Session, selectinload

from protocols.design import build_schedule
from protocols.schema import Protocol, ProtocolError, load_protocol, parse_protocol
from studyapp import __version__, validation
from studyapp.attempt import END_REASONS, AttemptEnd
from studyapp.errors import (
    DamagedStoreError,
    NotAStudyError,
    ProtocolChangedError,
    ReadOnlyStudyError,
    StateError,
    UserError,
)
from studyapp.store.db import Store, open_store, redacted
from studyapp.store.models import (
    Attempt,
    Condition,
    MethodCode,
    Participant,
    ParticipantSlot,
    Rating,
    Study,
    Trial,
)

DB_NAME = "study.db"  # the embedded store (SQLite) of a study folder
# A study whose store is a server holds this file instead: one line, the SQLAlchemy URL without a password.
STORE_URL_FILE = "store.url"
DB_ENV = "STUDYAPP_DB"  # a server URL: `init`'s default for --db, and an override of store.url (e.g. with a password)
SEXES = ("f", "m", "x")
HANDEDNESS = ("left", "right", "ambidextrous")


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


# ---------------------------------------------------------------------------------------------------------------
# Creating and opening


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


def _create_lock(s: Session) -> None:
    """On a server, two `init`s into one empty database take turns, and the second finds the first's study."""
    if s.get_bind().dialect.name == "postgresql":
        s.execute(text("SELECT pg_advisory_xact_lock(:k)"), {"k": STUDY_CREATE_LOCK})
    if s.scalar(select(func.count()).select_from(Study)):
        raise StateError("this database already holds a study; a new study needs a database of its own")


STUDY_CREATE_LOCK = 0x5354_4352  # "STCR"


def create_study(
    path: Path, protocol: str | Path, seed: int, *, actor: str | None = None, db: str | None = None
) -> StudyHandle:
    """Create a study folder with its store and frozen schedule. All or nothing: on any error no folder is left.

    ``db``: the URL of a PostgreSQL database (empty, or prepared with this app's schema) to hold the store; the
    folder then keeps recordings, reports and protocol.toml, and a ``store.url`` file naming the database
    (without its password). Default: the embedded SQLite store, ``study.db`` in the folder.
    """
    path = Path(path)
    seed = check_seed(seed)
    url = server_url(db)
    override = server_url(os.environ.get(DB_ENV))
    if url is not None and override is not None and not _same_database(url, override):
        raise UserError(
            f"--db names {redacted(url)} but ${DB_ENV} names {redacted(override)}; every later command would "
            f"take ${DB_ENV}'s. Unset it or make the two name the same database"
        )
    try:
        proto = load_protocol(protocol)
    except ProtocolError as exc:
        raise UserError(str(exc)) from None
    _check_new_folder(path)
    schedule = build_schedule(proto, seed)
    path.parent.mkdir(parents=True, exist_ok=True)
    # Build in a sibling temp folder and rename into place, so an interrupted init never leaves a half study.
    tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.init-", dir=path.parent))
    placed = False
    try:
        (tmp / "recordings").mkdir()
        (tmp / "reports").mkdir()
        (tmp / "protocol.toml").write_text(proto.text, encoding="utf-8")
        if url is not None:
            _write_store_url(tmp, url)
        store = open_store(url if url is not None else tmp / DB_NAME, create=True)
        try:
            with store.session(actor=actor or default_actor(), reason="study created") as s:
                _create_lock(s)
                _fill_study(s, path.name, proto, seed, schedule)
                if url is not None:
                    # The folder is put in place before the rows commit; a failed commit removes it again.
                    s.flush()
                    _place(tmp, path)
                    placed = True
        finally:
            store.close()
        if not placed:
            _place(tmp, path)
            placed = True
    except BaseException:
        shutil.rmtree(path if placed else tmp, ignore_errors=True)
        raise
    return open_study(path)


def join_study(path: Path, db: str) -> StudyHandle:
    """A study folder for this machine (another rig, a dry-run host) on a study whose store is already on a
    server: recordings/, reports/, the frozen protocol.toml and store.url. Nothing in the database changes."""
    path = Path(path)
    url = server_url(db)
    if url is None:
        raise UserError("--join needs --db URL: the server database that holds the study")
    _check_new_folder(path)
    store = open_store(url)
    try:
        with store.read() as s:
            study = s.scalars(select(Study)).one_or_none()
            if study is None:
                raise NotAStudyError(
                    f"{store.location} holds no study to join; create one with `studyapp init`"
                )
            frozen_text = study.protocol_text
    finally:
        store.close()
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.init-", dir=path.parent))
    try:
        (tmp / "recordings").mkdir()
        (tmp / "reports").mkdir()
        (tmp / "protocol.toml").write_text(frozen_text, encoding="utf-8")
        _write_store_url(tmp, url)
        _place(tmp, path)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return open_study(path)


def _check_new_folder(path: Path) -> None:
    if path.exists() and (not path.is_dir() or any(path.iterdir())):
        raise UserError(f"{path} already exists and is not an empty folder; choose a new study folder")
    if path.parent.exists() and not path.parent.is_dir():
        raise UserError(f"{path.parent} is a file, not a folder to create the study in")


def _place(tmp: Path, path: Path) -> None:
    if path.exists():
        path.rmdir()
    os.replace(tmp, path)


def _fill_study(s: Session, name: str, proto: Protocol, seed: int, schedule: Any) -> None:
    study = Study(
        name=name,
        protocol_name=proto.name,
        protocol_kind=proto.spec.kind,
        protocol_text=proto.text,
        protocol_sha256=proto.sha256,
        seed=seed,
        software_version=__version__,
        balance_json=json.dumps(asdict(schedule.balance), sort_keys=True),
    )
    s.add(study)
    s.flush()
    for pos, method in enumerate(proto.spec.methods, start=1):
        s.add(MethodCode(study_id=study.id, method=method, position=pos, code=schedule.method_codes[method]))
    for slot in schedule.slots:
        slot_row = ParticipantSlot(study_id=study.id, slot=slot.slot, body_model=slot.body_model)
        s.add(slot_row)
        for block in slot.blocks:
            cond = Condition(
                slot=slot_row,
                block=block.index,
                garment=block.garment,
                motion=block.motion,
                params_json=json.dumps(block.params, sort_keys=True),
                motion_seed=block.motion_seed,
            )
            s.add(cond)
            for order, method in enumerate(block.methods, start=1):
                s.add(Trial(condition=cond, order=order, method=method, status="pending"))


def open_study(path: Path) -> StudyHandle:
    """Open a study folder, or raise the app's error saying what the folder or its store is instead.

    The store is the folder's study.db (SQLite) or the database its store.url names (PostgreSQL; $STUDYAPP_DB
    may give the same database's URL with a password). Nothing is written: an empty, foreign, damaged or newer
    store is refused as it is (see :func:`studyapp.store.db.open_store`); a folder that cannot be written, or a
    database this user may only read, opens read-only.
    """
    path = Path(path)
    if not path.exists():
        raise UserError(f"{path}: no such folder; create a study with `studyapp init --study {path}`")
    if not path.is_dir():
        raise UserError(f"{path} is a file, not a study folder")
    db = path / DB_NAME
    url = store_url_of(path)
    if url is not None and db.exists():
        raise DamagedStoreError(
            f"{path} holds both {DB_NAME} and {STORE_URL_FILE}; a study folder has one store. Move away the one "
            "that is not this study's"
        )
    if url is None and not db.exists():
        raise NotAStudyError(
            f"{path} is not a study folder (no {DB_NAME} or {STORE_URL_FILE}); create one with `studyapp init`"
        )
    store = open_store(url if url is not None else db)
    where = store.location if url is not None else str(db)
    try:
        with store.read() as s:
            if "studies" not in inspect(s.connection()).get_table_names():
                raise NotAStudyError(f"{where} holds no study")
            study = s.scalars(select(Study)).one_or_none()
            if study is None:
                raise NotAStudyError(f"{where} holds no study")
            try:
                proto = parse_protocol(study.protocol_text, source=f"{path.name}/protocol (frozen)")
            except ProtocolError as exc:
                raise DamagedStoreError(
                    f"{where}: the frozen protocol text no longer validates ({exc})"
                ) from None
            if proto.sha256 != study.protocol_sha256:
                raise DamagedStoreError(
                    f"{where}: the frozen protocol text does not match its own recorded sha256; restore "
                    f"{DB_NAME if url is None else 'the database'} from a backup"
                )
            return StudyHandle(path=path, store=store, study_id=study.id, protocol=proto)
    except BaseException:
        store.close()
        raise


PROTOCOL_FILE = "protocol.toml"


def protocol_file_problem(study: StudyHandle) -> str | None:
    """Why the study's protocol.toml no longer is the frozen protocol (changed, missing, unreadable), or None."""
    f = study.path / PROTOCOL_FILE
    try:
        data = f.read_bytes()
    except FileNotFoundError:
        return f"{f} is missing"
    except IsADirectoryError:
        return f"{f} is a folder, not the protocol file"
    except OSError as exc:
        return f"{f} cannot be read ({exc.strerror})"
    sha = hashlib.sha256(data).hexdigest()
    if sha != study.protocol.sha256:
        return (
            f"{f} was changed after the study was created (its sha256 is {sha[:12]}..., the frozen protocol's "
            f"{study.protocol.sha256[:12]}...)"
        )
    return None


def check_protocol_file(study: StudyHandle) -> None:
    """Refuse to run trials when protocol.toml differs from the protocol the schedule was frozen from."""
    problem = protocol_file_problem(study)
    if problem is not None:
        raise ProtocolChangedError(
            f"{problem}; no trial runs against a protocol that is not the study's frozen one. Write the frozen "
            f"text back with `studyapp protocol restore --study {study.path}` (an edited file is kept beside "
            "it), or start a new study for the changed protocol"
        )


def restore_protocol_file(study: StudyHandle) -> tuple[Path, Path | None]:
    """Write the frozen protocol text back to protocol.toml; an edited file is first kept as protocol.toml.edited-*.

    Returns the protocol file and where the edited copy was kept (None when there was none).
    """
    if study.store.readonly:
        raise ReadOnlyStudyError(f"{study.path} is read-only; the protocol file cannot be written back")
    f = study.path / PROTOCOL_FILE
    if protocol_file_problem(study) is None:
        return f, None
    kept = None
    if f.is_file():
        kept = f.with_name(f"{PROTOCOL_FILE}.edited-{datetime.now(UTC):%Y%m%dT%H%M%SZ}")
        os.replace(f, kept)
    elif f.exists():
        raise UserError(f"{f} is a folder; move it away, then run this again")
    fd, tmp = tempfile.mkstemp(prefix=f".{PROTOCOL_FILE}.", dir=study.path)
    try:
        with os.fdopen(fd, "wb") as out:
            out.write(study.protocol.text.encode("utf-8"))
            out.flush()
            os.fsync(out.fileno())
        os.replace(tmp, f)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return f, kept


# ---------------------------------------------------------------------------------------------------------------
# Participants


@dataclass(frozen=True, kw_only=True)
class ParticipantInfo:
    pseudonym: str
    slot: int
    sex: str
    height_cm: float
    arm_length_cm: float
    handedness: str | None
    simulated: bool
    enrolled_at: datetime
    withdrawn: bool
    withdrawal_reason: str | None
    trials_done: int
    trials_total: int


def pseudonym_for(slot: int) -> str:
    # From the slot number, never from identity; wide enough for any planned study size.
    return f"P{slot:02d}"


def _check_range(name: str, value: float, lo: float, hi: float, unit: str) -> float:
    return validation.number(name, value, lo=lo, hi=hi, unit=unit)


SEED_LIMIT = 2**63  # build_schedule's range: the seed is stored as SQLite's signed 64-bit INTEGER


def check_seed(seed: object, name: str = "--seed") -> int:
    """A schedule seed: a whole number in [0, 2**63)."""
    return validation.whole(name, seed, lo=0, hi=SEED_LIMIT - 1)


def enrol(
    study: StudyHandle,
    *,
    sex: str,
    height_cm: float,
    arm_length_cm: float,
    handedness: str | None = None,
    consent_form_version: str | None = None,
    consent_date: str | None = None,
    consent_obtained_by: str | None = None,
    simulated: bool = False,
    actor: str | None = None,
) -> ParticipantInfo:
    """Enrol the next planned slot and return the new participant (pseudonym P01, P02, ...)."""
    if sex not in SEXES:
        raise UserError(f"--sex must be one of {', '.join(SEXES)}, got {sex!r}")
    height_cm = _check_range("--height-cm", height_cm, 50, 250, "cm")
    arm_length_cm = _check_range("--arm-length-cm", arm_length_cm, 20, 120, "cm")
    if arm_length_cm >= height_cm:
        raise UserError(
            f"--arm-length-cm ({arm_length_cm:g}) must be shorter than --height-cm ({height_cm:g})"
        )
    if handedness is not None and handedness not in HANDEDNESS:
        raise UserError(f"--handedness must be one of {', '.join(HANDEDNESS)}, got {handedness!r}")
    if not simulated:
        consent_form_version = consent_form_version or (
            study.protocol.spec.consent.form_version if study.protocol.spec.consent else None
        )
        if not consent_form_version:
            raise UserError("--consent-form is required: the protocol names no consent form version")
        consent_date = consent_date or date.today().isoformat()
        try:
            date.fromisoformat(consent_date)
        except ValueError:
            raise UserError(
                f"--consent-date must be an ISO date (YYYY-MM-DD), got {consent_date!r}"
            ) from None
        consent_obtained_by = consent_obtained_by or actor or default_actor()
    with study.session(actor=actor, reason="participant enrolled") as s:
        # Two rigs enrolling at once on one PostgreSQL study take turns here, so they never pick the same slot
        # (SQLite serialises its writers anyway; FOR UPDATE is a no-op there).
        s.execute(select(Study.id).where(Study.id == study.study_id).with_for_update())
        slot = s.scalars(
            select(ParticipantSlot)
            .where(ParticipantSlot.study_id == study.study_id, ~ParticipantSlot.participant.has())
            .order_by(ParticipantSlot.slot)
            .limit(1)
        ).first()
        if slot is None:
            n = s.scalar(
                select(func.count())
                .select_from(ParticipantSlot)
                .where(ParticipantSlot.study_id == study.study_id)
            )
            raise StateError(f"all {n} planned participant slots of this study are enrolled; no slot left")
        p = Participant(
            study_id=study.study_id,
            slot_id=slot.id,
            pseudonym=pseudonym_for(slot.slot),
            sex=sex,
            height_cm=float(height_cm),
            arm_length_cm=float(arm_length_cm),
            handedness=handedness,
            simulated=simulated,
            consent_form_version=consent_form_version,
            consent_date=consent_date,
            consent_obtained_by=consent_obtained_by,
        )
        s.add(p)
        s.flush()
        return _participant_info(s, p)


def _participant_info(s: Session, p: Participant) -> ParticipantInfo:
    trials = s.scalars(select(Trial.status).join(Condition).where(Condition.slot_id == p.slot_id)).all()
    return ParticipantInfo(
        pseudonym=p.pseudonym,
        slot=p.slot.slot,
        sex=p.sex,
        height_cm=p.height_cm,
        arm_length_cm=p.arm_length_cm,
        handedness=p.handedness,
        simulated=p.simulated,
        enrolled_at=p.enrolled_at,
        withdrawn=p.withdrawn_at is not None,
        withdrawal_reason=p.withdrawal_reason,
        trials_done=sum(t in ("completed", "skipped") for t in trials),
        trials_total=len(trials),
    )


def _participant(s: Session, study: StudyHandle, pseudonym: str) -> Participant:
    p = s.scalars(
        select(Participant).where(Participant.study_id == study.study_id, Participant.pseudonym == pseudonym)
    ).one_or_none()
    if p is None:
        known = s.scalars(select(Participant.pseudonym).where(Participant.study_id == study.study_id)).all()
        raise UserError(
            f"no participant {pseudonym!r} in this study (enrolled: {', '.join(known) or 'none'})"
        )
    return p


def list_participants(study: StudyHandle) -> list[ParticipantInfo]:
    with study.read() as s:
        ps = s.scalars(
            select(Participant).where(Participant.study_id == study.study_id).order_by(Participant.pseudonym)
        ).all()
        return [_participant_info(s, p) for p in ps]


def withdraw(study: StudyHandle, pseudonym: str, reason: str, *, actor: str | None = None) -> ParticipantInfo:
    """Withdraw a participant: their finished trials are kept, no further attempt can be started."""
    if not reason.strip():
        raise UserError("--reason must say why the participant is withdrawn")
    with study.session(actor=actor, reason=reason) as s:
        p = _participant(s, study, pseudonym)
        if p.withdrawn_at is not None:
            raise StateError(f"{pseudonym} was already withdrawn on {p.withdrawn_at:%Y-%m-%d}")
        p.withdrawn_at = datetime.now(UTC)
        p.withdrawal_reason = reason
        s.flush()
        return _participant_info(s, p)


# ---------------------------------------------------------------------------------------------------------------
# Schedule


def schedule_rows(study: StudyHandle, participant: str | None = None) -> list[dict[str, Any]]:
    """The frozen schedule as rows, one per trial, in slot, block and order order."""
    with study.read() as s:
        codes = dict(
            s.execute(
                select(MethodCode.method, MethodCode.code).where(MethodCode.study_id == study.study_id)
            ).all()
        )
        q = (
            select(Trial, Condition, ParticipantSlot)
            .join(Condition, Trial.condition_id == Condition.id)
            .join(ParticipantSlot, Condition.slot_id == ParticipantSlot.id)
            .where(ParticipantSlot.study_id == study.study_id)
            .options(selectinload(Trial.attempts), selectinload(ParticipantSlot.participant))
            .order_by(ParticipantSlot.slot, Condition.block, Trial.order)
        )
        if participant is not None:
            p = _participant(s, study, participant)
            q = q.where(ParticipantSlot.id == p.slot_id)
        rows = []
        for trial, cond, slot in s.execute(q).all():
            p = slot.participant
            rows.append(
                {
                    "trial_id": trial.id,
                    "participant_slot": slot.slot,
                    "participant_id": p.pseudonym if p else None,
                    "block": cond.block,
                    "order": trial.order,
                    "garment": cond.garment,
                    "motion": cond.motion,
                    "method": trial.method,
                    "method_code": codes[trial.method],
                    "params": json.loads(cond.params_json),
                    "motion_seed": cond.motion_seed,
                    "status": trial.status,
                    "attempts": len(trial.attempts),
                    "withdrawn": bool(p and p.withdrawn_at is not None),
                }
            )
        return rows


# ---------------------------------------------------------------------------------------------------------------
# Attempts and outcomes


def _trial(s: Session, study: StudyHandle, trial_id: int, *, for_update: bool = False) -> Trial:
    # for_update: the trial's row stays locked to the end of the transaction (SELECT ... FOR UPDATE on
    # PostgreSQL; SQLite's writers are serialised by BEGIN IMMEDIATE already, and it has no FOR UPDATE).
    t = s.get(Trial, trial_id, with_for_update=for_update)
    if t is None or t.condition.slot.study_id != study.study_id:
        raise UserError(f"no trial {trial_id} in this study (see `studyapp schedule` for trial ids)")
    return t


def start_attempt(
    study: StudyHandle,
    trial_id: int,
    *,
    backend: str,
    tier: str | None = None,
    simulated: bool = False,
    rerun: bool = False,
    actor: str | None = None,
) -> int:
    """Open a new attempt of a trial; returns the attempt id. No lock is taken: a caller that runs the attempt
    should use :func:`open_attempt`, which takes the attempt's lock before the attempt is committed as running.

    A completed trial (or one still waiting for its outcome) is only run again with ``rerun=True``; every
    earlier attempt is kept, and one left waiting for an outcome is marked aborted. Safe against concurrent
    writers: two processes never open attempts of one trial at once (the second gets StateError "running
    right now", or the trial's new status).
    """
    attempt_id, _ = _open_attempt(
        study, trial_id, backend=backend, tier=tier, simulated=simulated, rerun=rerun, actor=actor, lock=False
    )
    return attempt_id


def open_attempt(
    study: StudyHandle,
    trial_id: int,
    *,
    backend: str,
    tier: str | None = None,
    simulated: bool = False,
    rerun: bool = False,
    actor: str | None = None,
) -> tuple[int, Any]:
    """Open a new attempt of a trial holding its lock: returns ``(attempt_id, lock)``. Close the lock once the
    attempt is concluded (or interrupted); a runner that dies drops it, and recovery then finds the attempt dead.

    The lock is taken before the attempt commits as running, so no recovery or ``status`` ever sees this live
    attempt without its lock (as it could between :func:`start_attempt` and :func:`hold_attempt_lock`).
    Refusals as for :func:`start_attempt`.
    """
    attempt_id, lock = _open_attempt(
        study, trial_id, backend=backend, tier=tier, simulated=simulated, rerun=rerun, actor=actor, lock=True
    )
    return attempt_id, lock


def _open_attempt(
    study: StudyHandle,
    trial_id: int,
    *,
    backend: str,
    tier: str | None,
    simulated: bool,
    rerun: bool,
    actor: str | None,
    lock: bool,
) -> tuple[int, Any]:
    check_protocol_file(study)  # the one gate every trial passes: never run against an edited protocol
    held = None
    try:
        with study.session(actor=actor, reason="attempt started") as s:
            # The trial's row is locked before its status is read: a second writer waits here, then sees
            # "running" (or what the first made of it), so two never open attempts of one trial at once.
            t = _trial(s, study, trial_id, for_update=True)
            participant = t.condition.slot.participant
            if participant is None:
                raise StateError(
                    f"trial {trial_id} belongs to slot {t.condition.slot.slot}, which nobody is enrolled in"
                )
            if participant.withdrawn_at is not None:
                raise StateError(f"{participant.pseudonym} is withdrawn; no new attempts")
            if t.status == "running":
                raise StateError(f"trial {trial_id} is running right now")
            if t.status in ("completed", "awaiting_outcome"):
                if not rerun:
                    # No command reruns a finished trial (its attempts are all kept); say what can be done instead.
                    what = (
                        "enter its measured outcome with `studyapp outcome enter`"
                        if t.status == "awaiting_outcome"
                        else "correct its outcome with `studyapp outcome edit` (audited)"
                    )
                    raise StateError(f"trial {trial_id} is {t.status} and is not run again; {what}")
                for other in t.attempts:
                    if other.status == "awaiting_outcome":
                        other.status = "aborted"
            number = 1 + max((a.number for a in t.attempts), default=0)
            a = Attempt(
                trial_id=t.id,
                number=number,
                status="running",
                backend=backend,
                tier=tier,
                simulated=simulated,
                operator=actor or default_actor(),
            )
            s.add(a)
            t.status = "running"
            s.flush()
            # Known before the first sample is written, so an interrupted attempt still points at its partial data.
            a.recording_path = f"recordings/a{a.id:06d}"
            if lock:
                held = hold_attempt_lock(study, a.id)  # before the commit: never visible running and unlocked
            attempt_id = a.id
    except BaseException:
        if held is not None:
            held.close()
        raise
    return attempt_id, held


def finish_attempt(
    study: StudyHandle,
    attempt_id: int,
    *,
    termination_reason: str,
    recording_path: str | None = None,
    recording_sha256: str | None = None,
    actor: str | None = None,
) -> None:
    """The trial ended (any reason); it now waits for the measured outcome and the ratings."""
    conclude_attempt(
        study,
        attempt_id,
        AttemptEnd(
            termination_reason=termination_reason,
            recording_path=recording_path,
            recording_sha256=recording_sha256,
        ),
        actor=actor,
    )


def conclude_attempt(
    study: StudyHandle, attempt_id: int, end: AttemptEnd, *, actor: str | None = None
) -> float | None:
    """End a running attempt in one transaction: its reason and sealed recording, the checkpoint it ran (the
    store knows every checkpoint any of its trials ran; reports list them), its safety events, and either the
    simulated outcome (committed with it, ratings flagged simulated) or the wait for the measured one.
    Returns the dressing ratio when an outcome was committed."""
    from studyapp.store.models import PolicyCheckpoint, SafetyEvent

    with study.session(actor=actor, reason=f"attempt ended: {end.termination_reason}") as s:
        a = _attempt(s, study, attempt_id)
        if a.status != "running":
            raise StateError(f"attempt {attempt_id} is {a.status}, not running")
        a.ended_at = datetime.now(UTC)
        a.termination_reason = end.termination_reason
        a.recording_path = end.recording_path
        a.recording_sha256 = end.recording_sha256
        if end.checkpoint is not None:
            method, path, sha = end.checkpoint
            if s.scalar(select(PolicyCheckpoint.id).where(PolicyCheckpoint.sha256 == sha)) is None:
                s.add(PolicyCheckpoint(method=method, path=path, sha256=sha))
        for v in end.safety_events:
            s.add(
                SafetyEvent(
                    attempt_id=a.id,
                    t_s=v.t_s,
                    kind=v.kind,
                    value=v.value,
                    limit_value=v.limit,
                    details_json=json.dumps({"message": v.message}),
                )
            )
        if end.outcome is None:
            a.status = "awaiting_outcome"
            a.trial.status = "awaiting_outcome"
            return None
        protocol_scales = {r.key for r in study.protocol.spec.ratings}
        return record_outcome(
            study,
            a,
            covered_arm_length_cm=end.outcome.covered_arm_length_cm,
            insertion_success=end.outcome.insertion_success,
            ratings={k: v for k, v in end.outcome.ratings.items() if k in protocol_scales},
            simulated_ratings=True,
        )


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


def recover_interrupted(study: StudyHandle, *, actor: str | None = None) -> list[int]:
    """Mark attempts whose runner died (killed, crashed, power lost) as interrupted; their trials are pending again.

    An attempt is only taken for dead when nobody holds its lock, so a runner still at work elsewhere (another
    process, or on PostgreSQL another machine) is left alone. The interrupted attempt and its partial recording are kept. Returns the recovered attempt ids.
    """
    recovered = []
    with study.session(actor=actor or "recovery", reason="runner died mid-attempt; marked interrupted") as s:
        running = s.scalars(
            select(Attempt)
            .join(Trial)
            .join(Condition)
            .join(ParticipantSlot)
            .where(ParticipantSlot.study_id == study.study_id, Attempt.status == "running")
            # Locked, so a runner concluding one of them meanwhile waits (it is alive, holding its lock) or has
            # finished first (its row no longer matches): never an ended attempt marked interrupted over.
            .with_for_update(of=Attempt)
        ).all()
        for a in running:
            if attempt_alive(study, a.id):
                continue
            _mark_interrupted(a)
            recovered.append(a.id)
    for attempt_id in recovered:
        _attempt_locks(study).forget(study, attempt_id)
    return recovered


def interrupt_attempt(study: StudyHandle, attempt_id: int, why: str, *, actor: str | None = None) -> None:
    """Mark one running attempt interrupted now (the worker running it was lost, or could not start it): it is
    kept, and its trial is pending again for a new attempt. ``why`` goes into the audit trail."""
    with study.session(actor=actor, reason=f"attempt interrupted: {why}") as s:
        a = _attempt(s, study, attempt_id)
        if a.status != "running":
            raise StateError(f"attempt {attempt_id} is {a.status}, not running")
        _mark_interrupted(a)


def _mark_interrupted(a: Attempt) -> None:
    a.status = "interrupted"
    a.ended_at = datetime.now(UTC)
    a.termination_reason = "interrupted"
    if a.trial.status == "running":
        a.trial.status = "pending"


def _attempt(s: Session, study: StudyHandle, attempt_id: int) -> Attempt:
    a = s.get(Attempt, attempt_id)
    if a is None or a.trial.condition.slot.study_id != study.study_id:
        raise UserError(f"no attempt {attempt_id} in this study")
    return a


def _rating_score(study: StudyHandle, scale: str, level: int) -> float:
    try:
        rating = study.protocol.spec.rating(scale)
    except KeyError:
        raise UserError(f"this study's protocol has no {scale!r} rating") from None
    if not 0 <= level < len(rating.scores):
        raise UserError(
            f"{scale} level must be 0..{len(rating.scores) - 1} (0 = {rating.levels[0]!r}, "
            f"{len(rating.scores) - 1} = {rating.levels[-1]!r}), got {level}"
        )
    return rating.scores[level]


def enter_outcome(
    study: StudyHandle,
    attempt_id: int,
    *,
    covered_arm_length_cm: float,
    insertion_success: bool,
    ratings: dict[str, int],
    simulated_ratings: bool = False,
    actor: str | None = None,
) -> float:
    """Record the measured covered arm length, insertion and ratings; commit the attempt. Returns the ratio."""
    covered_arm_length_cm = validation.number("--covered-arm-cm", covered_arm_length_cm, lo=0, unit="cm")
    with study.session(actor=actor, reason="outcome entered") as s:
        a = _attempt(s, study, attempt_id)
        if a.status != "awaiting_outcome":
            raise StateError(
                f"attempt {attempt_id} is {a.status}; use `studyapp outcome edit` to change an outcome"
            )
        return record_outcome(
            study,
            a,
            covered_arm_length_cm=covered_arm_length_cm,
            insertion_success=insertion_success,
            ratings=ratings,
            simulated_ratings=simulated_ratings,
        )


def record_outcome(
    study: StudyHandle,
    a: Attempt,
    *,
    covered_arm_length_cm: float,
    insertion_success: bool,
    ratings: dict[str, int],
    simulated_ratings: bool,
) -> float:
    """Set an attempt's outcome and ratings and make it the trial's accepted attempt, inside the caller's session.

    The one place outcomes are written: the experimenter's entry and the simulator's automatic commit both use it.
    Everything is validated before anything is set. Returns the dressing ratio.
    """
    arm = a.trial.condition.slot.participant.arm_length_cm  # type: ignore[union-attr]
    ratio = _ratio(covered_arm_length_cm, arm)
    missing = [r.key for r in study.protocol.spec.ratings if r.key not in ratings]
    if missing:
        raise UserError(f"missing rating(s): {', '.join(missing)}")
    ratings = {scale: validation.whole(f"{scale} level", level) for scale, level in ratings.items()}
    scores = {scale: _rating_score(study, scale, level) for scale, level in ratings.items()}
    a.covered_arm_length_cm = float(covered_arm_length_cm)
    a.dressing_ratio = ratio
    a.insertion_success = bool(insertion_success)
    for scale, level in ratings.items():
        a.ratings.append(Rating(scale=scale, level=level, score=scores[scale], simulated=simulated_ratings))
    a.status = "completed"
    # The newest completed attempt is the accepted one; earlier ones stay, unaccepted.
    for other in a.trial.attempts:
        if other.accepted and other is not a:
            other.accepted = False
    a.accepted = True
    a.trial.status = "completed"
    return ratio


def _ratio(covered_cm: float, arm_cm: float) -> float:
    covered_cm = validation.number("covered arm length", covered_cm, lo=0, unit="cm")
    if covered_cm > arm_cm:
        raise UserError(
            f"covered arm length {covered_cm:g} cm exceeds the participant's arm length {arm_cm:g} cm"
        )
    return covered_cm / arm_cm


EDITABLE_FIELDS = (
    "covered_arm_length_cm",
    "insertion_success",
    "freedom_of_movement",
    "comfort",
    "termination_reason",
)


def edit_outcome(
    study: StudyHandle, attempt_id: int, field: str, value: str, *, reason: str, actor: str | None = None
) -> tuple[str, str]:
    """Correct one recorded value of a finished attempt. The audit trail keeps the old and the new value."""
    if field not in EDITABLE_FIELDS:
        raise UserError(f"--field must be one of {', '.join(EDITABLE_FIELDS)}, got {field!r}")
    if not reason.strip():
        raise UserError("--reason is required: say why the recorded value is being changed")
    with study.session(actor=actor, reason=reason) as s:
        a = _attempt(s, study, attempt_id)
        if a.status != "completed":
            raise StateError(
                f"attempt {attempt_id} is {a.status}; only completed attempts have outcomes to edit"
            )
        if field == "covered_arm_length_cm":
            covered = _parse_float(field, value)
            arm = a.trial.condition.slot.participant.arm_length_cm  # type: ignore[union-attr]
            old = f"{a.covered_arm_length_cm:g}"
            a.dressing_ratio = _ratio(covered, arm)
            a.covered_arm_length_cm = covered
            return old, f"{covered:g}"
        if field == "insertion_success":
            new = parse_bool(value, field)
            old = str(a.insertion_success).lower()
            a.insertion_success = new
            return old, str(new).lower()
        if field == "termination_reason":
            if value not in END_REASONS:
                raise UserError(
                    f"--value for termination_reason must be one of {', '.join(END_REASONS)}, got {value!r}"
                )
            old = a.termination_reason or ""
            a.termination_reason = value
            return old, value
        level = _parse_int(field, value)
        score = _rating_score(study, field, level)
        rating = next((r for r in a.ratings if r.scale == field), None)
        if rating is None:
            raise StateError(f"attempt {attempt_id} has no {field} rating to edit")
        old = str(rating.level)
        rating.level, rating.score = level, score
        return old, str(level)


def parse_bool(value: str, name: str) -> bool:
    v = value.strip().lower()
    if v in ("yes", "y", "true", "1"):
        return True
    if v in ("no", "n", "false", "0"):
        return False
    raise UserError(f"{name} must be yes or no, got {value!r}")


def _parse_float(name: str, value: str) -> float:
    return validation.number(name, value)


def _parse_int(name: str, value: str) -> int:
    try:
        return int(value)
    except ValueError:
        raise UserError(f"{name} must be a whole number, got {value!r}") from None
