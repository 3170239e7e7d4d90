"""`studyapp protocol list|show|check`: the built-in protocols and validation of a lab's own files."""

from __future__ import annotations

import argparse


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("protocol", help="list, show or check protocol files")
    psub = p.add_subparsers(dest="protocol_cmd", metavar="ACTION", parser_class=type(p))
    psub.required = True
    psub.add_parser("list", help="the built-in protocols").set_defaults(func=_list)
    show = psub.add_parser("show", help="print a protocol's text and hash")
    show.add_argument("name", metavar="NAME_OR_PATH")
    show.set_defaults(func=_show)
    check = psub.add_parser("check", help="validate a protocol file and print its schedule's balance")
    check.add_argument("name", metavar="NAME_OR_PATH")
    check.add_argument("--seed", type=int, default=0)
    check.set_defaults(func=_check)


def _load(name: str):  # -> Protocol
    from protocols.schema import ProtocolError, load_protocol
    from studyapp.errors import UserError

    try:
        return load_protocol(name)
    except ProtocolError as exc:
        raise UserError(str(exc)) from None


def _list(args: argparse.Namespace) -> int:
    from protocols.schema import builtin_names

    for name in builtin_names():
        proto = _load(name)
        print(f"{name:20s} {proto.spec.title}  (sha256 {proto.sha256[:12]})")
    return 0


def _show(args: argparse.Namespace) -> int:
    proto = _load(args.name)
    print(f"# {proto.source}  sha256 {proto.sha256}")
    print(proto.text)
    return 0


def _check(args: argparse.Namespace) -> int:
    from protocols.design import build_schedule

    proto = _load(args.name)
    sched = build_schedule(proto, args.seed)
    print(
        f"{proto.source}: valid ({proto.spec.kind}); seed {args.seed}: {len(sched.slots)} slots, {sched.n_trials} trials"
    )
    print(f"  balance: {sched.balance.summary()}")
    return 0
