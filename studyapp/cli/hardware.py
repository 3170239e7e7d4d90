"""`studyapp hardware check|init-settings|unlock`: the real rig's devices, its settings file, protective stops
(the operations: studyapp.rig.check, studyapp.lab_settings, studyapp.rig.unlock)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def add_lab_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--lab",
        type=Path,
        default=None,
        metavar="PATH",
        help="the lab settings file (default $STUDYAPP_LAB, else lab.toml in the user's config folder)",
    )


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("hardware", help="the real rig: check the devices, write the settings, clear a stop")
    hsub = p.add_subparsers(dest="hardware_cmd", metavar="ACTION", parser_class=type(p))
    hsub.required = True
    c = hsub.add_parser("check", help="connect to each device and say what a trial would find missing")
    add_lab_arg(c)
    c.add_argument("--json", action="store_true", help="print the findings as JSON")
    c.set_defaults(func=_check)
    i = hsub.add_parser("init-settings", help="write a commented lab settings template to fill in")
    i.add_argument("path", type=Path, nargs="?", default=None, help="where (default: the default location)")
    i.set_defaults(func=_init)
    u = hsub.add_parser("unlock", help="clear a protective stop as ur_rtde documents it, after you confirm")
    add_lab_arg(u)
    u.add_argument("--yes", action="store_true", help="confirm without asking (the operator ran this)")
    u.set_defaults(func=_unlock)


def _check(args: argparse.Namespace) -> int:
    from studyapp.errors import UserError
    from studyapp.lab_settings import load_lab_settings
    from studyapp.rig.check import as_json, passed, run_checks

    lab, lab_error = None, None
    try:
        lab = load_lab_settings(args.lab)
    except UserError as exc:
        lab_error = str(exc)
    findings = run_checks(lab, lab_error=lab_error)
    if args.json:
        print(json.dumps(as_json(findings), indent=2, default=str))
    else:
        for f in findings:
            mark = "ok  " if f.ok else ("FAIL" if f.required else "warn")
            print(f"  {mark} {f.name}: {f.detail}")
        print("the rig is ready for a trial" if passed(findings) else "the rig is NOT ready for a trial")
    return 0 if passed(findings) else 1


def _init(args: argparse.Namespace) -> int:
    from studyapp.errors import UserError
    from studyapp.lab_settings import TEMPLATE, default_path

    path = args.path or default_path()
    if path.exists():
        raise UserError(f"{path} exists; edit it, or give another path")
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(TEMPLATE, encoding="utf-8")
    print(f"wrote {path}: fill in the robot's IP, the camera's serial and the pendant's safety limits")
    return 0


def _unlock(args: argparse.Namespace) -> int:
    from studyapp.lab_settings import load_lab_settings
    from studyapp.rig.unlock import clear_protective_stop

    lab = load_lab_settings(args.lab)

    def confirm(question: str) -> bool:
        if args.yes:
            return True
        if not sys.stdin.isatty():
            return False
        return input(f"{question} [y/N] ").strip().lower() in ("y", "yes")

    def waiting(message: str) -> None:
        print(f"robot: {message}; waiting out the controller's 5 s before unlocking ...")

    done = clear_protective_stop(lab, confirm=confirm, on_stopped=waiting)
    print("the robot is not stopped; nothing to clear" if done is None else done)
    return 0
