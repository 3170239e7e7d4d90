"""`studyapp sim ...`: look at and try the simulator - a snapshot of what the policy sees, one scripted trial."""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

from protocols.vocabulary import BODY_MODELS as BODIES
from protocols.vocabulary import GARMENTS
from studyapp.errors import UserError

TIERS = ("cloth", "fast")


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


def _check(args: argparse.Namespace) -> None:
    if args.garment not in GARMENTS:
        raise UserError(f"--garment: expected one of {', '.join(GARMENTS)}, got {args.garment!r}")
    if args.body not in BODIES:
        raise UserError(f"--body: expected one of {', '.join(BODIES)}, got {args.body!r}")
    if args.tier not in TIERS:
        raise UserError(f"--tier: expected cloth or fast, got {args.tier!r}")
    from hardware.sim.motions import ALL_PATTERNS

    if args.motion not in ALL_PATTERNS:
        raise UserError(f"--motion: expected one of {', '.join(ALL_PATTERNS)}, got {args.motion!r}")


def _world(args: argparse.Namespace, camera=None):
    from hardware.sim.motions import MotionSpec
    from hardware.sim.world import PyBulletWorld, WorldConfig, WorldSetup

    cfg = WorldConfig(tier=args.tier) if camera is None else WorldConfig(tier=args.tier, camera=camera)
    world = PyBulletWorld(cfg)
    try:
        motion = MotionSpec(pattern=args.motion, speed_rad_s=args.speed_rad_s, seed=args.seed)
    except ValueError as exc:
        world.close()
        raise UserError(str(exc)) from None
    world.reset(args.seed, WorldSetup(garment=args.garment, body_model=args.body, motion=motion,
                                      start_motion_on_insertion=True))  # fmt: skip
    return world


def _snapshot(args: argparse.Namespace) -> int:
    _check(args)
    out = Path(args.out)
    if out.suffix.lower() != ".png":
        raise UserError(f"--out: expected a .png file, got {args.out!r}")
    if args.step < 0 or args.step > 500:
        raise UserError(f"--step: expected 0..500, got {args.step}")
    if not out.parent.exists():
        raise UserError(f"--out: folder {str(out.parent)!r} does not exist")
    from dataclasses import replace

    from hardware.sim.camera import CameraConfig
    from hardware.sim.expert import ScriptedExpert

    try:
        cam = replace(CameraConfig(), width=args.width, height=args.height, noise=args.noise)
    except ValueError as exc:
        raise UserError(str(exc)) from None
    with _world(args, cam) as world:
        expert = ScriptedExpert()
        for _ in range(args.step):
            world.robot.send_pose_target(expert.act(world.robot.get_state(), world.participant.landmarks()))
            if world.step():
                break
        frame = world.camera.get_frame()
        gt = world.ground_truth.get()
        state = world.robot.get_state()
        title = (
            f"{args.tier} tier | {args.garment} on {args.body} | seed {args.seed} | step {args.step} "
            f"(t = {gt.timestamp_s:.2f} s) | dressing ratio {gt.dressing_ratio:.2f} | "
            f"inserted {gt.inserted} | tool force {state.tool_force_magnitude_n:.1f} N"
        )
        if gt.simulator_fault:
            title += f" | FAULT {gt.simulator_fault}"
        _draw(frame, title, out)
    print(f"wrote {out} ({frame.points_base.shape[0]} points in the crop box)")
    return 0


def _draw(frame, title: str, out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    from hardware.contracts import LABEL_NAMES

    fig = plt.figure(figsize=(15, 4.8))
    ax = fig.add_subplot(1, 3, 1)
    ax.imshow(frame.rgb)
    ax.set_title("RGB (ER_TINY_RENDERER)")
    ax.axis("off")
    ax = fig.add_subplot(1, 3, 2)
    depth = np.where(frame.depth_m > 0, frame.depth_m, np.nan)
    im = ax.imshow(depth, cmap="viridis")
    fig.colorbar(im, ax=ax, fraction=0.046, label="depth (m)")
    ax.set_title("depth")
    ax.axis("off")
    ax = fig.add_subplot(1, 3, 3, projection="3d")
    pts = frame.points_base
    if pts.shape[0]:
        colours = {1: "#d9a07a", 2: "#3f72d9", 3: "#404040", 4: "#9a9a9a", 0: "#cccccc"}
        labels = frame.labels if frame.labels is not None else np.zeros(pts.shape[0], dtype=np.uint8)
        for lab in np.unique(labels):
            m = labels == lab
            ax.scatter(pts[m, 0], pts[m, 1], pts[m, 2], s=1.5, c=colours.get(int(lab), "k"),
                       label=f"{LABEL_NAMES.get(int(lab), lab)} ({int(m.sum())})")  # fmt: skip
        ax.legend(loc="upper left", fontsize=7, markerscale=5)
        span = (pts.max(0) - pts.min(0)).max() / 2
        mid = (pts.max(0) + pts.min(0)) / 2
        ax.set_xlim(mid[0] - span, mid[0] + span)
        ax.set_ylim(mid[1] - span, mid[1] + span)
        ax.set_zlim(mid[2] - span, mid[2] + span)
    ax.view_init(elev=35, azim=-150)
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_zlabel("z (m)")
    ax.set_title("cropped cloud, robot base frame\n(colours: ground-truth labels, never given to policies)",
                 fontsize=9)  # fmt: skip
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)


def _trial(args: argparse.Namespace) -> int:
    _check(args)
    if not (1 <= args.max_steps <= 5000):
        raise UserError(f"--max-steps: expected 1..5000, got {args.max_steps}")
    if not math.isfinite(args.lateral_offset_m) or abs(args.lateral_offset_m) > 1.0:
        raise UserError(f"--lateral-offset-m: expected within +/- 1 m, got {args.lateral_offset_m}")
    import time

    from hardware.sim.expert import ExpertConfig, ScriptedExpert, run_expert_trial

    with _world(args) as world:
        t0 = time.perf_counter()
        outcome = run_expert_trial(world, ScriptedExpert(ExpertConfig(lateral_offset_m=args.lateral_offset_m)),
                                   args.max_steps, stop_when_done=False)  # fmt: skip
        result = {
            **outcome.__dict__,
            "dressed": outcome.dressed,
            "wall_s": time.perf_counter() - t0,
            **world.info(),
        }
    if args.json:
        print(json.dumps(result, indent=2, sort_keys=True))
    else:
        for k in sorted(result):
            print(f"{k:>22}: {result[k]}")
    return 0
