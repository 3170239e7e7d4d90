"""`studyapp calibrate capture|solve|show`: the camera-to-robot-base calibration (README: The real rig)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from studyapp.cli.hardware import add_lab_arg


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("calibrate", help="the camera's extrinsic calibration to the robot base")
    csub = p.add_subparsers(dest="calibrate_cmd", metavar="ACTION", parser_class=type(p))
    csub.required = True
    cap = csub.add_parser("capture", help="on the rig: touch poses with the TCP sphere, then solve and store")
    add_lab_arg(cap)
    cap.add_argument("--poses", type=int, default=10, help="poses to capture (default 10, at least 6)")
    cap.add_argument("--sphere-radius-m", type=float, default=0.02, help="the sphere's radius (default 0.02)")
    cap.add_argument("--force", action="store_true", help="store even with an RMS residual above 5 mm")
    cap.set_defaults(func=_capture)
    sol = csub.add_parser("solve", help="solve and store from a CSV of point pairs")
    add_lab_arg(sol)
    sol.add_argument("--pairs", type=Path, required=True, metavar="CSV")
    sol.add_argument(
        "--out", type=Path, default=None, help="where to store (default: the lab's calibration file)"
    )
    sol.add_argument("--force", action="store_true", help="store even with an RMS residual above 5 mm")
    sol.set_defaults(func=_solve)
    show = csub.add_parser("show", help="the stored calibration, its residual and age")
    add_lab_arg(show)
    show.set_defaults(func=_show)


def _store(lab, base, camera, *, force: bool, out: Path | None = None) -> int:
    from studyapp.rig import calibration as cal

    c, path = cal.store(lab, base, camera, force=force, out=out)
    print(f"stored {path}: {c.n_pairs} pairs, RMS residual {c.rms_residual_m * 1000:.2f} mm "
          f"(worst {c.max_residual_m * 1000:.2f} mm)")  # fmt: skip
    return 0


def _solve(args: argparse.Namespace) -> int:
    from studyapp.errors import UserError
    from studyapp.lab_settings import load_lab_settings
    from studyapp.rig import calibration as cal

    base, camera = cal.read_pairs(args.pairs)
    lab = None
    try:
        lab = load_lab_settings(args.lab)
    except UserError:
        if args.out is None:
            raise
    return _store(lab, base, camera, force=args.force, out=args.out)


def _capture(args: argparse.Namespace) -> int:
    import numpy as np

    from studyapp.errors import UserError
    from studyapp.lab_settings import load_lab_settings
    from studyapp.rig import calibration as cal
    from studyapp.validation import number, whole

    poses = whole("--poses", args.poses, lo=cal.MIN_PAIRS, hi=100)
    radius = number("--sphere-radius-m", args.sphere_radius_m, lo=0.005, hi=0.1, unit="m")
    if not sys.stdin.isatty():
        raise UserError("calibrate capture is interactive: run it in a terminal at the rig")
    lab = load_lab_settings(args.lab)
    base, cam = [], []
    with cal.capture_rig(lab, radius_m=radius) as rig:
        print(f"The TCP must be set on the pendant to the sphere's centre ({radius * 100:.1f} cm radius).")
        print(
            "Move the robot in freedrive so the sphere is the nearest object to the camera, spread the poses"
        )
        print("over the participant's workspace (near/far, left/right, high/low), press Enter at each.")
        for k in range(poses):
            input(f"pose {k + 1}/{poses}: place the sphere, hands off the robot, Enter ")
            p_base, p_cam = rig.touch()
            base.append(p_base)
            cam.append(p_cam)
            print(f"  base {np.round(p_base, 4)}  camera {np.round(p_cam, 4)}")
    pairs = cal.keep_pairs(lab, np.asarray(base), np.asarray(cam))
    print(f"pairs kept in {pairs} (re-solve with `studyapp calibrate solve --pairs {pairs}`)")
    return _store(lab, np.asarray(base), np.asarray(cam), force=args.force)


def _show(args: argparse.Namespace) -> int:
    import numpy as np

    from studyapp.lab_settings import load_lab_settings
    from studyapp.rig import calibration as cal

    lab = load_lab_settings(args.lab)
    c = cal.load(lab.calibration_path())
    age = c.age()
    state = "too old for a trial" if age > lab.calibration.max_age else "current"
    print(f"{lab.calibration_path()}: {c.created_utc:%Y-%m-%d %H:%M} UTC, {age.days} days old ({state}; limit "
          f"{lab.calibration.max_age_days:g}), RMS {c.rms_residual_m * 1000:.2f} mm over {c.n_pairs} pairs")  # fmt: skip
    print(np.array2string(np.asarray(c.T_base_camera), precision=4, suppress_small=True))
    return 0
