"""Study folders: created all or nothing with their frozen schedule, joined from another rig, opened (or refused,
saying what the folder is instead); and the integrity of the frozen protocol file."""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import socket
import tempfile
from dataclasses import asdict
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from sqlalchemy import func, inspect, select, text
from sqlalchemy.orm import Session

from protocols.design import build_schedule
from protocols.schema import Protocol, ProtocolError, load_protocol, parse_protocol
from studyapp import __version__, validation
from studyapp.errors import (
    DamagedStoreError,
    NotAStudyError,
    ProtocolChangedError,
    ReadOnlyStudyError,
    StateError,
    UserError,
)
from studyapp.store.db import open_store, redacted
from studyapp.store.models import Condition, MethodCode, ParticipantSlot, Study, Trial
from studyapp.study.handle import StudyHandle, default_actor
from studyapp.study.location import (
    DB_ENV,
    DB_NAME,
    STORE_URL_FILE,
    _same_database,
    _write_store_url,
    server_url,
    store_url_of,
)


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


def rig_of(path: Path) -> str:
    """Which rig a study folder is: this machine and the folder (``host:/absolute/path``). Several rigs share one
    PostgreSQL study, each with its own folder; an attempt's recording lives in the folder of the rig that ran it."""
    return f"{socket.gethostname()}:{Path(path).resolve()}"[:300]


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


def check_protocol_file(study: StudyHandle, refused: str | None = None) -> None:
    """Refuse to run trials, or to make the change ``refused`` names ("enrolling a participant"), when
    protocol.toml differs from the protocol the schedule was frozen from. A change to a read-only study is
    refused for that first (its session says so), as what stands in the way of any write."""
    if refused is not None and study.store.readonly:
        return
    problem = protocol_file_problem(study)
    if problem is not None:
        what = (
            "no trial runs against a protocol that is not the study's frozen one"
            if refused is None
            else f"{refused} is refused while the protocol file is not the study's frozen one"
        )
        raise ProtocolChangedError(
            f"{problem}; {what}. See what changed with `studyapp protocol diff --study {study.path}`, then "
            f"write the frozen text back with `studyapp protocol restore --study {study.path}` (an edited file is "
            "kept beside it), or start a new study for the changed protocol"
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


SEED_LIMIT = 2**63  # build_schedule's range: the seed is stored as SQLite's signed 64-bit INTEGER


def check_seed(seed: object, name: str = "--seed") -> int:
    """A schedule seed: a whole number in [0, 2**63)."""
    return validation.whole(name, seed, lo=0, hi=SEED_LIMIT - 1)
