"""`studyapp replay`: one attempt's recording as a timeline figure (PNG) or a self-contained page (HTML)."""

from __future__ import annotations

import argparse
from pathlib import Path

from studyapp.cli._common import add_study_arg, open_from

SUFFIXES = (".png", ".html")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "replay",
        help="an attempt's recording as a timeline figure (.png) or a page with its cloud frames (.html)",
        description="Draw what an attempt recorded: phase, dressing progress, force and momentum against their "
        "limits, the stall timer, loop timing, the events and where the trial ended; a .html page adds the "
        "camera's cloud frames. Reads the study only; the recording is checked as `studyapp verify` checks it "
        "and a warning is printed (and drawn) when it was interrupted or fails verification. Methods are named "
        "by their blinded codes; the adaptation's details (trusted / held, its region) only with --engineering.",
    )
    add_study_arg(p)
    p.add_argument(
        "--attempt", required=True, metavar="N", help="the attempt id (`studyapp status` lists them)"
    )
    p.add_argument(
        "--out", type=Path, metavar="FILE", help="FILE.png or FILE.html (default: replay-aNNNNNN.png here)"
    )
    p.add_argument("--engineering", action="store_true",
                   help="add the adaptation's details, which tell methods with it from those without (unblinds)")  # fmt: skip
    p.set_defaults(func=run)


def _check_out(out: Path) -> Path:
    from studyapp.errors import UserError

    if out.suffix.lower() not in SUFFIXES:
        raise UserError(f"--out: expected a .png or .html file, got {str(out)!r}")
    if out.is_dir():
        raise UserError(f"--out: {out} is a folder; name a file in it")
    if not out.parent.is_dir():
        raise UserError(f"--out: no folder {out.parent} to write {out.name} into")
    return out


def run(args: argparse.Namespace) -> int:
    import sys

    from studyapp.replay import check_attempt_id, open_attempt

    attempt_id = check_attempt_id(args.attempt)
    out = _check_out(args.out or Path(f"replay-a{attempt_id:06d}.png"))
    with open_from(args) as study:
        replay = open_attempt(study, attempt_id)
    from studyapp.replay import figure

    if out.suffix.lower() == ".html":
        figure.write_html(replay, out, engineering=args.engineering)
    else:
        figure.write_png([replay], out, engineering=args.engineering)
    tl = replay.timeline
    print(f"{replay.title}")
    print(f"  {tl.end.text}")
    warning = replay.integrity.warning
    if warning:
        print(f"studyapp: warning: attempt {attempt_id}: {warning}", file=sys.stderr)
    print(f"wrote {out}")
    return 0
