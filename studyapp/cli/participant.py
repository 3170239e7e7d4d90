"""`studyapp participant add|list|withdraw`: the pseudonymous participant registry."""

from __future__ import annotations

import argparse
import json

from studyapp.cli._common import add_study_arg, open_from, table


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("participant", help="enrol, list and withdraw participants")
    psub = p.add_subparsers(dest="participant_cmd", metavar="ACTION", parser_class=type(p))
    psub.required = True

    add = psub.add_parser("add", help="enrol the next planned slot and print the new pseudonymous ID")
    add_study_arg(add)
    add.add_argument("--sex", required=True, help="f, m or x")
    add.add_argument("--height-cm", required=True, type=float, metavar="H")
    add.add_argument("--arm-length-cm", required=True, type=float, metavar="A", help="hand to shoulder")
    add.add_argument("--handedness", choices=["left", "right", "ambidextrous"], default=None)
    add.add_argument(
        "--consent-form", default=None, metavar="VERSION", help="default: the protocol's form version"
    )
    add.add_argument("--consent-date", default=None, metavar="YYYY-MM-DD", help="default: today")
    add.add_argument(
        "--consent-by", default=None, metavar="NAME", help="who obtained consent (default: operator)"
    )
    kind = add.add_mutually_exclusive_group()
    kind.add_argument(
        "--virtual",
        action="store_true",
        help="a virtual participant, to rehearse in simulation (their outcomes are the simulator's, flagged)",
    )
    kind.add_argument(
        "--rehearsal",
        action="store_true",
        help="a virtual participant whose outcomes you enter by hand after each simulated trial (to rehearse "
        "outcome entry; the simulator's figures are shown beside)",
    )
    add.set_defaults(func=_add)

    ls = psub.add_parser("list", help="list enrolled participants")
    add_study_arg(ls)
    ls.add_argument("--json", action="store_true")
    ls.set_defaults(func=_list)

    wd = psub.add_parser("withdraw", help="withdraw a participant (finished trials are kept)")
    add_study_arg(wd)
    wd.add_argument("id", metavar="ID", help="pseudonym, e.g. P03")
    wd.add_argument("--reason", required=True)
    wd.set_defaults(func=_withdraw)


def _add(args: argparse.Namespace) -> int:
    from studyapp.study.participants import enrol

    with open_from(args) as study:
        info = enrol(
            study,
            sex=args.sex,
            height_cm=args.height_cm,
            arm_length_cm=args.arm_length_cm,
            handedness=args.handedness,
            consent_form_version=args.consent_form,
            consent_date=args.consent_date,
            consent_obtained_by=args.consent_by,
            simulated=args.virtual,
            rehearsal=args.rehearsal,
        )
    print(info.pseudonym)
    return 0


def _list(args: argparse.Namespace) -> int:
    from studyapp.study.participants import list_participants

    with open_from(args) as study:
        infos = list_participants(study)
    if args.json:
        print(json.dumps([{**i.__dict__, "enrolled_at": i.enrolled_at.isoformat()} for i in infos], indent=2))
        return 0
    if not infos:
        print("no participants enrolled yet")
        return 0
    rows = [
        [
            i.pseudonym,
            str(i.slot),
            i.sex,
            f"{i.height_cm:g}",
            f"{i.arm_length_cm:g}",
            f"{i.trials_done}/{i.trials_total}",
            ("withdrawn: " + (i.withdrawal_reason or ""))
            if i.withdrawn
            else ("rehearsal" if i.rehearsal else "virtual" if i.simulated else ""),
        ]
        for i in infos
    ]
    print(table(rows, ["id", "slot", "sex", "height_cm", "arm_cm", "trials", "status"]))
    return 0


def _withdraw(args: argparse.Namespace) -> int:
    from studyapp.study.participants import withdraw

    with open_from(args) as study:
        info = withdraw(study, args.id, args.reason)
    print(f"{info.pseudonym} withdrawn; {info.trials_done} finished trials kept")
    return 0
