"""`studyapp outcome enter|edit|history`: the measured outcome and ratings of an attempt, and audited corrections."""

from __future__ import annotations

import argparse

from studyapp.attempt import STOP_DECISIONS, STOP_REASONS
from studyapp.cli._common import add_study_arg, open_from, table


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("outcome", help="enter or correct a trial's measured outcome and ratings")
    osub = p.add_subparsers(dest="outcome_cmd", metavar="ACTION", parser_class=type(p))
    osub.required = True

    en = osub.add_parser("enter", help="record the outcome of an attempt awaiting it")
    add_study_arg(en)
    en.add_argument("--attempt", required=True, type=int)
    en.add_argument("--covered-arm-cm", required=True, type=float, help="measured dressed arm length")
    en.add_argument("--inserted", required=True, help="yes or no: the hand passed through the opening")
    en.add_argument("--freedom", type=int, default=None, metavar="LEVEL", help="0 (best) .. 5")
    en.add_argument("--comfort", type=int, default=None, metavar="LEVEL", help="0 (best) .. 5")
    en.set_defaults(func=_enter)

    ed = osub.add_parser("edit", help="correct one recorded value (the audit trail keeps old and new)")
    add_study_arg(ed)
    ed.add_argument("--attempt", required=True, type=int)
    ed.add_argument("--field", required=True)
    ed.add_argument("--value", required=True)
    ed.add_argument("--reason", required=True)
    ed.set_defaults(func=_edit)

    st = osub.add_parser(
        "stop", help="after an operator stop: why, and whether the attempt counts or the trial runs again"
    )
    add_study_arg(st)
    st.add_argument("--attempt", required=True, type=int)
    st.add_argument("--why", required=True, choices=list(STOP_REASONS), help="why the robot was stopped")
    st.add_argument(
        "--decision",
        choices=list(STOP_DECISIONS),
        default=None,
        help="counts: the stopped attempt is the trial's result; rerun: the trial runs again (a new attempt, the "
        "stopped one kept). Needed where the protocol's [trials] operator_stop is ask",
    )
    st.add_argument("--note", default=None, help="anything else worth keeping (saved with the answer)")
    st.set_defaults(func=_stop)

    hi = osub.add_parser("history", help="the audit trail of the store")
    add_study_arg(hi)
    hi.add_argument("--limit", type=int, default=50)
    hi.set_defaults(func=_history)


def _enter(args: argparse.Namespace) -> int:
    from studyapp.study.outcomes import enter_outcome, parse_bool

    ratings = {
        k: v for k, v in (("freedom_of_movement", args.freedom), ("comfort", args.comfort)) if v is not None
    }
    with open_from(args) as study:
        ratio = enter_outcome(
            study,
            args.attempt,
            covered_arm_length_cm=args.covered_arm_cm,
            insertion_success=parse_bool(args.inserted, "insertion", field="inserted"),
            ratings=ratings,
        )
    print(f"attempt {args.attempt} committed: dressing ratio {ratio:.3f}")
    return 0


def _edit(args: argparse.Namespace) -> int:
    from studyapp.study.outcomes import edit_outcome

    with open_from(args) as study:
        old, new = edit_outcome(study, args.attempt, args.field, args.value, reason=args.reason)
    print(f"attempt {args.attempt}: {args.field} {old} -> {new} (audited)")
    return 0


def _stop(args: argparse.Namespace) -> int:
    from studyapp.study.attempts import record_stop

    with open_from(args) as study:
        now = record_stop(study, args.attempt, why=args.why, decision=args.decision, note=args.note)
    print(f"attempt {args.attempt}: {STOP_REASONS[args.why]}; its trial is {now.replace('_', ' ')} (audited)")
    return 0


def _history(args: argparse.Namespace) -> int:
    from sqlalchemy import select

    from studyapp.store.models import AuditEntry
    from studyapp.validation import whole

    limit = whole("--limit", args.limit, lo=1, hi=2**63 - 1)
    with open_from(args) as study, study.read() as s:
        entries = s.scalars(select(AuditEntry).order_by(AuditEntry.id.desc()).limit(limit)).all()
        rows = [
            [
                e.at.strftime("%Y-%m-%d %H:%M:%S"),
                e.actor,
                e.action,
                f"{e.table_name}#{e.row_id}",
                e.field or "",
                e.old_value or "",
                e.new_value or "",
                e.reason or "",
            ]
            for e in entries
        ]
    print(table(rows, ["at", "who", "action", "row", "field", "old", "new", "why"]))
    return 0
