"""`studyapp sim ...`: look at and try the simulator - a snapshot of what the policy sees, one scripted trial
(the operations: studyapp.simulation)."""

from __future__ import annotations

import argparse
import json

from protocols.vocabulary import BODY_MODELS as BODIES
from protocols.vocabulary import GARMENTS


def register(sub: argparse._SubParsersAction) -> None:
    parser = sub.add_parser("sim", help="the pybullet simulator: snapshots and scripted trials")
    sim_sub = parser.add_subparsers(dest="sim_command", metavar="SUBCOMMAND", parser_class=type(parser))
    sim_sub.required = True

    snap = sim_sub.add_parser("snapshot", help="render a mid-trial frame from the simulator camera to a PNG")
    _common(snap)
    snap.add_argument("--out", required=True, help="PNG file to write")
    snap.add_argument(
        "--step", type=int, default=60, help="control steps of the scripted expert before the frame"
    )
    snap.add_argument("--width", type=int, default=320, help="camera image width for the snapshot (pixels)")
    snap.add_argument("--height", type=int, default=240, help="camera image height (pixels)")
    snap.add_argument("--noise", action="store_true", help="D435-like depth noise and holes")
    snap.set_defaults(func=_snapshot)

    trial = sim_sub.add_parser(
        "trial", help="run one scripted-expert trial and print its ground-truth outcome"
    )
    _common(trial)
    trial.add_argument(
        "--lateral-offset-m", type=float, default=0.0, help="deliberate misalignment of the expert"
    )
    trial.add_argument("--max-steps", type=int, default=500)
    trial.add_argument("--json", action="store_true", help="print the outcome as JSON")
    trial.set_defaults(func=_trial)


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--garment", default="shirt", help=f"one of {', '.join(GARMENTS)}")
    p.add_argument("--body", default="male_slim", help=f"one of {', '.join(BODIES)}")
    p.add_argument("--tier", default="fast", help="cloth (deformable reference) or fast (geometric sleeve)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--motion", default="static", help="motion pattern once the hand is in (e.g. displace_045)"
    )
    p.add_argument("--speed-rad-s", type=float, default=1.0)


def _scene(args: argparse.Namespace):  # -> SimScene
    from studyapp.simulation import SimScene

    return SimScene(garment=args.garment, body=args.body, tier=args.tier, seed=args.seed, motion=args.motion,
                    speed_rad_s=args.speed_rad_s)  # fmt: skip


def _snapshot(args: argparse.Namespace) -> int:
    from studyapp.simulation import snapshot

    snap = snapshot(_scene(args), args.out, step=args.step, width=args.width, height=args.height,
                    noise=args.noise)  # fmt: skip
    print(f"wrote {snap.out} ({snap.n_points} points in the crop box)")
    return 0


def _trial(args: argparse.Namespace) -> int:
    from studyapp.simulation import expert_trial

    result = expert_trial(_scene(args), lateral_offset_m=args.lateral_offset_m, max_steps=args.max_steps)
    if args.json:
        print(json.dumps(result, indent=2, sort_keys=True))
    else:
        for k in sorted(result):
            print(f"{k:>22}: {result[k]}")
    return 0
