"""`studyapp protocol list|show|check`: the built-in protocols and validation of a lab's own files."""

from __future__ import annotations

import argparse

from studyapp.cli._common import add_study_arg, open_from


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
    restore = psub.add_parser(
        "restore",
        help="write a study's frozen protocol text back to its protocol.toml (an edited file is kept beside it)",
    )
    add_study_arg(restore)
    restore.set_defaults(func=_restore)
    diff = psub.add_parser("diff", help="show how a study's protocol.toml differs from its frozen protocol")
    add_study_arg(diff)
    diff.set_defaults(func=_diff)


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
    from studyapp.study.folders import check_seed

    proto = _load(args.name)
    sched = build_schedule(proto, check_seed(args.seed))
    print(
        f"{proto.source}: valid ({proto.spec.kind}); seed {args.seed}: {len(sched.slots)} slots, {sched.n_trials} trials"
    )
    print(f"  balance: {sched.balance.summary()}")
    return 0


def _restore(args: argparse.Namespace) -> int:
    from studyapp.study.folders import restore_protocol_file

    with open_from(args) as study:
        path, kept = restore_protocol_file(study)
    if kept is None and path.is_file():
        print(
            f"{path} already is the frozen protocol (sha256 {study.protocol.sha256[:16]}...); nothing to do"
        )
    else:
        print(f"wrote the frozen protocol back to {path} (sha256 {study.protocol.sha256[:16]}...)")
        if kept is not None:
            print(f"  the edited file is kept as {kept}")
    return 0


def _diff(args: argparse.Namespace) -> int:
    import difflib

    from studyapp.study.folders import PROTOCOL_FILE, protocol_file_problem

    with open_from(args) as study:
        problem = protocol_file_problem(study)
        frozen = study.protocol.text
    if problem is None:
        print("protocol.toml is the frozen protocol")
        return 0
    f = args.study / PROTOCOL_FILE
    try:
        current = f.read_text(encoding="utf-8", errors="replace")
    except OSError:
        current = ""
    lines = difflib.unified_diff(
        frozen.splitlines(keepends=True),
        current.splitlines(keepends=True),
        fromfile="frozen (in study.db)",
        tofile=str(f),
    )
    print(problem)
    print("".join(lines), end="")
    return 1
