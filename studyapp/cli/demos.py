"""`studyapp demos record|info`: demonstration episode stores (the operations: studyapp.demos)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("demos", help="record and inspect demonstration datasets")
    dsub = p.add_subparsers(dest="demos_cmd", metavar="ACTION", parser_class=type(p))
    dsub.required = True
    rec = dsub.add_parser("record", help="record demonstrations into an episode store (created or appended)")
    rec.add_argument(
        "--backend",
        choices=["sim"],
        default="sim",
        help="sim: the pybullet robot (driven by the expert, or live by a person with --teleop spacemouse|keyboard)",
    )
    rec.add_argument(
        "--teleop",
        choices=["scripted", "dart", "exploratory", "spacemouse", "keyboard"],
        default="scripted",
        help="scripted: the simulator's expert, successes only; dart: the expert executed with injected "
        "noise and labelled with its clean targets (recovery data, DART), successes only; exploratory: the expert "
        "with perturbations and excursions, every episode kept (Diff-MPC's model-based data); spacemouse / "
        "keyboard: you drive the simulated robot live (left button / space: done, right button / x: discard, "
        "both buttons / q: quit), successes only",
    )
    rec.add_argument(
        "--lab",
        type=Path,
        default=None,
        metavar="PATH",
        help="lab settings for the SpaceMouse (deadzone, scales, axis yaw); default: the built-in values",
    )
    rec.add_argument("--episodes", type=int, required=True, metavar="N", help="episodes to keep")
    rec.add_argument(
        "--max-steps", type=int, default=None, help="step cap per episode (default 500; exploratory 200)"
    )
    rec.add_argument("--num-points", type=int, default=1024, help="points per stored cloud (default 1024)")
    rec.add_argument("--out", type=Path, required=True, metavar="PATH")
    rec.add_argument("--seed", type=int, default=0)
    rec.add_argument("--tier", choices=["fast", "cloth"], default="fast")
    rec.add_argument("--no-images", action="store_true", help="do not store RGB images (DP-image needs them)")
    for joint, lo, hi in (("shoulder", -22.5, 22.5), ("elbow", 0.0, 45.0)):
        rec.add_argument(
            f"--{joint}-deg",
            type=_angle_range,
            default=None,
            metavar="LO,HI",
            help=f"draw the {joint} angle from LO..HI degrees (within {lo:g}..{hi:g}; default the whole range): "
            "targeted collection where a policy is weak; write a negative LO with '=': "
            f"--{joint}-deg=-20,-8",
        )
    rec.set_defaults(func=_record)
    info = dsub.add_parser("info", help="episodes, outcomes and the data hash of a store")
    info.add_argument("path", type=Path)
    info.set_defaults(func=_info)


def _angle_range(text: str) -> tuple[float, float]:
    try:
        lo, hi = (float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected LO,HI in degrees, got {text!r}") from None
    return lo, hi


def _record(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from studyapp.demos import LIVE_TELEOPS, record_sim_demos

    if args.teleop in LIVE_TELEOPS:
        return _record_live(args)

    bar = None  # made at the first episode, so an argument error is not printed across a progress bar

    def progress(s) -> None:
        nonlocal bar
        if bar is None:
            bar = tqdm(total=args.episodes, unit="episode", file=sys.stderr, dynamic_ncols=True)
        bar.n = s.kept
        bar.set_postfix_str(f"discarded {s.discarded}")
        bar.refresh()

    s = record_sim_demos(
        args.out,
        args.episodes,
        teleop=args.teleop,
        shoulder_deg=args.shoulder_deg,
        elbow_deg=args.elbow_deg,
        progress=progress,
        **_recording_args(args),
    )
    if bar is not None:
        bar.close()
    _print_summary(s, per_episode=True)
    return 0


def _recording_args(args: argparse.Namespace) -> dict:
    """What both recorders take from the command line alike."""
    return dict(
        seed=args.seed,
        tier=args.tier,
        store_images=not args.no_images,
        max_steps=args.max_steps,
        num_points=args.num_points,
    )


def _print_summary(s, *, per_episode: bool) -> None:
    line = (
        f"kept {s.kept} episodes ({s.steps} steps), discarded {s.discarded} ({s.reasons}) in {s.wall_s:.0f} s"
    )
    print(line + (f" ({s.wall_s / max(s.kept, 1):.1f} s per kept episode)" if per_episode else ""))
    print(f"data hash {s.data_hash}")


def _record_live(args: argparse.Namespace) -> int:
    from studyapp.demos import record_teleop_demos

    lab = None
    if args.lab is not None:
        from studyapp.lab_settings import load_lab_settings

        lab = load_lab_settings(args.lab)
    print(
        f"driving the simulated robot with the {args.teleop}: done = left button / space, discard = right button "
        "/ x, quit = both buttons / q; the camera view is a window, or live_view.png in the store without a display",
        file=sys.stderr,
    )

    def progress(s) -> None:
        print(f"  kept {s.kept}/{args.episodes}, discarded {s.discarded} ({s.reasons})", file=sys.stderr)

    s = record_teleop_demos(
        args.out, args.episodes, teleop=args.teleop, lab=lab, progress=progress, **_recording_args(args)
    )
    _print_summary(s, per_episode=False)
    return 0


def _info(args: argparse.Namespace) -> int:
    from studyapp.demos import demo_store_info

    info = demo_store_info(args.path)
    print(f"{args.path}: {info.n_episodes} episodes, data hash {info.data_hash}")
    for (g, b), n in info.by_scene.items():
        print(f"  {g:<12} {b:<13} {n}")
    return 0
