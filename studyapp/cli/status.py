"""`studyapp status`: progress, attempts and safety events of a study."""

from __future__ import annotations

import argparse
import json
from collections import Counter

from studyapp.cli._common import add_study_arg, open_from, table


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("status", help="show progress, attempts and safety events")
    add_study_arg(p)
    p.add_argument("--json", action="store_true")
    p.add_argument(
        "--quick",
        action="store_true",
        help="check only that every sealed recording's files are there, without their checksums",
    )
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from studyapp.status import study_status

    with open_from(args) as study:
        st = study_status(study, checksums=not args.quick)
    if args.json:
        print(json.dumps(st, indent=2))
        return 0
    by = st["trials_by_status"]
    print(
        f"{st['study']}: protocol {st['protocol']} ({st['protocol_sha256'][:12]})"
        + ("  [read-only folder]" if st["read_only"] else "")
    )
    if st["protocol_file"]:
        print(f"  PROTOCOL CHANGED: {st['protocol_file']}; trials will not run until it is restored")
        print(f"    (studyapp protocol restore --study {args.study})")
    print(f"  trials {st['trials']}: " + ", ".join(f"{k} {v}" for k, v in sorted(by.items())))
    print(
        f"  attempts {st['attempts']}: "
        + ", ".join(f"{k} {v}" for k, v in sorted(st["attempts_by_status"].items()))
    )
    if st["interrupted_unrecorded"]:
        ids = ", ".join(str(i) for i in st["interrupted_unrecorded"])
        print(f"  interrupted (runner gone, recorded at the next run): attempt {ids}")
    _print_recordings(st["recordings"])
    _print_ends(st)
    if st["participants"]:
        rows = [
            [
                p["id"],
                str(p["slot"]),
                "yes" if p["simulated"] else "",
                "yes" if p["withdrawn"] else "",
                str(p["trials"].get("completed", 0)),
                str(sum(p["trials"].values())),
            ]
            for p in st["participants"]
        ]
        print()
        print(table(rows, ["id", "slot", "virtual", "withdrawn", "done", "trials"]))
    if st["safety_events"]:
        print(f"\nsafety events ({len(st['safety_events'])}):")
        for e in st["safety_events"][-10:]:
            print(
                f"  trial {e['trial_id']} attempt {e['attempt_id']}: {e['kind']} at {e['t_s']:.2f} s "
                f"(value {e['value']}, limit {e['limit']})"
            )
    return 0


def _print_recordings(rec: dict) -> None:
    """The sealed recordings' check, those held by other rigs and every one that fails."""
    print(
        f"  recordings: {rec['verified']}/{rec['sealed']} sealed ones "
        + ("match their checksums" if rec["checksums"] else "complete (checksums not checked: --quick)")
    )
    for rig, n in sorted(rec["other_rigs"].items()):
        print(f"  {n} recording(s) held by rig {rig} (checked there, with `studyapp status` or `verify`)")
    for f in rec["failed"]:
        print(
            f"  RECORDING FAILS VERIFICATION: attempt {f['attempt_id']} (trial {f['trial_id']}): {f['problem']}"
        )


def _print_ends(st: dict) -> None:
    """How attempts ended, the operator stops (and the ones still waiting for the operator's word) and the
    timing-degraded attempts."""
    if st["termination_reasons"]:
        print("  ends: " + ", ".join(f"{k} {v}" for k, v in sorted(st["termination_reasons"].items())))
    stops = st["operator_stops"]
    if stops:
        said = Counter(f"{s['reason']} ({s['decision']})" for s in stops if s["decision"] is not None)
        waiting = [s for s in stops if s["decision"] is None]
        print(
            f"  operator stops {len(stops)}: "
            + ", ".join(f"{k} {v}" for k, v in sorted(said.items()))
            + (", " if said and waiting else "")
            + (
                "waiting for the operator's word: trial "
                + ", ".join(str(s["trial_id"]) for s in waiting)
                + " (`studyapp outcome stop`)"
                if waiting
                else ""
            )
        )
    degraded = st["timing_degraded"]
    if degraded:
        accepted = [d for d in degraded if d["accepted"]]
        print(
            f"  TIMING DEGRADED (the loop missed the protocol's rates): {len(degraded)} attempt(s), "
            f"{len(accepted)} of them accepted (trial "
            + (", ".join(str(d["trial_id"]) for d in accepted) or "none")
            + "); `studyapp report --exclude-timing-degraded` leaves them out"
        )
