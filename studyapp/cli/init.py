"""`studyapp init`: create a study folder, its store and the frozen schedule of its protocol; or, with --join, a
folder on this machine for a study whose store is already on a PostgreSQL server."""

from __future__ import annotations

import argparse
import os
import secrets
from pathlib import Path


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("init", help="create a study folder with its store and frozen schedule")
    p.add_argument("--study", required=True, type=Path, metavar="DIR", help="the new study folder")
    p.add_argument(
        "--protocol", metavar="NAME_OR_PATH", help="built-in protocol name or a .toml file (not with --join)"
    )
    p.add_argument(
        "--seed", type=int, default=None, help="schedule seed (default: drawn at random and recorded)"
    )
    p.add_argument(
        "--db",
        metavar="URL",
        default=None,
        help="keep the store in this PostgreSQL database (postgresql+psycopg://USER@HOST:PORT/NAME; empty, made "
        "with createdb) instead of study.db in the folder; default $STUDYAPP_DB, else SQLite. The folder records "
        "the URL without its password (libpq reads that from ~/.pgpass or $PGPASSWORD)",
    )
    p.add_argument(
        "--join",
        action="store_true",
        help="the --db database already holds a study (another rig's): make this machine's folder for it",
    )
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from sqlalchemy import make_url

    from studyapp.errors import UserError
    from studyapp.store.models import Study
    from studyapp.study.folders import create_study, join_study
    from studyapp.study.location import DB_ENV, STORE_URL_FILE
    from studyapp.study.schedule import schedule_rows

    db = args.db if args.db is not None else os.environ.get(DB_ENV) or None
    if args.join:
        if args.protocol is not None or args.seed is not None:
            raise UserError(
                "--join takes the study's frozen protocol and seed from its database; drop --protocol/--seed"
            )
        if db is None:
            raise UserError("--join needs --db URL: the PostgreSQL database that holds the study")
        study = join_study(args.study, db)
    else:
        if args.protocol is None:
            raise UserError("--protocol is required: a built-in protocol name or a .toml file")
        seed = args.seed if args.seed is not None else secrets.randbelow(2**31)
        study = create_study(args.study, args.protocol, seed, db=db)
    with study:
        spec = study.protocol.spec
        rows = schedule_rows(study)
        slots = len({r.participant_slot for r in rows})
        verb = "joined" if args.join else "created"
        print(f"{verb} study {study.path} ({spec.title})")
        with study.read() as s:
            seed = s.get(Study, study.study_id).seed
        print(f"  protocol {study.protocol.name}  sha256 {study.protocol.sha256[:16]}...  seed {seed}")
        print(f"  {slots} participant slots, {len(rows)} trials, {len(spec.methods)} methods")
        if study.store.dialect != "sqlite":
            print(f"  store {study.store.location} (named in {study.path / STORE_URL_FILE})")
            if db is not None and make_url(db).password:
                print(
                    "  the password given in the URL was not kept: later commands read it from ~/.pgpass (or "
                    "$PGPASSFILE), $PGPASSWORD or a $STUDYAPP_DB URL"
                )
        if not args.join:
            print(
                f"  next: studyapp participant add --study {study.path} --sex f|m|x --height-cm H --arm-length-cm A"
            )
    return 0
