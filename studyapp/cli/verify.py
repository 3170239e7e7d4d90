"""`studyapp verify`: check every sealed recording of a study against its manifest and the checksum in the store."""

from __future__ import annotations

import argparse

from studyapp.cli._common import add_study_arg, open_from


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "verify",
        help="check every sealed recording against its manifest and the store's checksum",
        description="Exit 0 when every sealed recording this rig holds matches; exit 3 naming each one that "
        "does not. Recordings another rig holds (a study on PostgreSQL) are named with their rig, not checked. "
        "Reads only (works on a read-only folder).",
    )
    add_study_arg(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from studyapp.errors import StateError
    from studyapp.status import check_recordings

    with open_from(args) as study:
        checks = check_recordings(study)
    sealed = [c for c in checks if c.ok is not None]
    failed = [c for c in checks if c.ok is False]
    unsealed = [c for c in checks if c.ok is None and c.path and c.rig is None]
    elsewhere: dict[str, int] = {}
    for c in checks:
        if c.rig is not None:
            elsewhere[c.rig] = elsewhere.get(c.rig, 0) + 1
    for c in failed:
        print(f"FAIL attempt {c.attempt_id} (trial {c.trial_id}): {c.problem}")
    here = " this rig holds" if elsewhere else ""  # several rigs share the study (PostgreSQL)
    print(f"{len(sealed) - len(failed)}/{len(sealed)} sealed recordings{here} match their checksums")
    for rig, n in sorted(elsewhere.items()):
        print(f"  {n} recording(s) held by rig {rig}: verify them there")
    if unsealed:
        print(f"  {len(unsealed)} unsealed (interrupted or running) attempt(s) not checked")
    if failed:
        raise StateError(
            f"{len(failed)} of {len(sealed)} sealed recordings fail verification "
            f"(first: attempt {failed[0].attempt_id}: {failed[0].problem})"
        )
    return 0
