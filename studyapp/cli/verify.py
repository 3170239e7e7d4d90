"""`studyapp verify`: check every sealed recording of a study against its manifest and the checksum in the store."""

from __future__ import annotations

import argparse

from studyapp.cli._common import add_study_arg, open_from


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "verify",
        help="check every sealed recording against its manifest and the store's checksum",
        description="Exit 0 when every sealed recording matches; exit 3 naming each one that does not. "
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
    unsealed = [c for c in checks if c.ok is None and c.path]
    for c in failed:
        print(f"FAIL attempt {c.attempt_id} (trial {c.trial_id}): {c.problem}")
    print(f"{len(sealed) - len(failed)}/{len(sealed)} sealed recordings match their checksums")
    if unsealed:
        print(f"  {len(unsealed)} unsealed (interrupted or running) attempt(s) not checked")
    if failed:
        raise StateError(
            f"{len(failed)} of {len(sealed)} sealed recordings fail verification "
            f"(first: attempt {failed[0].attempt_id}: {failed[0].problem})"
        )
    return 0
