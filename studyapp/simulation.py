"""Looking at and trying the pybullet simulator, headless: a snapshot of what the policy sees mid-trial, and one
scripted-expert trial with its ground-truth outcome. `studyapp sim snapshot|trial` is a face over these; the
simulator is loaded only when an operation runs."""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from protocols.vocabulary import BODY_MODELS, GARMENTS
from studyapp.errors import UserError

TIERS = ("cloth", "fast")
MAX_SNAPSHOT_STEP = 500
MAX_TRIAL_STEPS = 5000


@dataclass(frozen=True, kw_only=True)
class SimScene:
    """The scene a snapshot or a trial is made in. Messages name the CLI's flags (the app's form shows the same)."""

    garment: str = "shirt"
    body: str = "male_slim"
    tier: str = "fast"  # cloth (deformable reference) or fast (geometric sleeve)
    seed: int = 0
    motion: str = "static"  # the motion pattern once the hand is in (e.g. displace_045)
    speed_rad_s: float = 1.0


def check_scene(scene: SimScene) -> None:
    """Refuse a scene the simulator has no model of, by the field that is wrong (UserError)."""
    if scene.garment not in GARMENTS:
        raise UserError(f"--garment: expected one of {', '.join(GARMENTS)}, got {scene.garment!r}")
    if scene.body not in BODY_MODELS:
        raise UserError(f"--body: expected one of {', '.join(BODY_MODELS)}, got {scene.body!r}")
    if scene.tier not in TIERS:
        raise UserError(f"--tier: expected cloth or fast, got {scene.tier!r}")
    from hardware.sim.motions import ALL_PATTERNS

    if scene.motion not in ALL_PATTERNS:
        raise UserError(f"--motion: expected one of {', '.join(ALL_PATTERNS)}, got {scene.motion!r}")


def open_world(scene: SimScene, camera: Any = None):  # -> PyBulletWorld, reset to the scene
    """A simulated world reset to ``scene`` (the motion starts once the hand is in); the caller closes it."""
    from hardware.sim.motions import MotionSpec
    from hardware.sim.world import PyBulletWorld, WorldConfig, WorldSetup

    cfg = WorldConfig(tier=scene.tier) if camera is None else WorldConfig(tier=scene.tier, camera=camera)
    world = PyBulletWorld(cfg)
    try:
        motion = MotionSpec(pattern=scene.motion, speed_rad_s=scene.speed_rad_s, seed=scene.seed)
    except ValueError as exc:
        world.close()
        raise UserError(str(exc)) from None
    world.reset(scene.seed, WorldSetup(garment=scene.garment, body_model=scene.body, motion=motion,
                                       start_motion_on_insertion=True))  # fmt: skip
    return world


@dataclass(frozen=True, kw_only=True)
class Snapshot:
    out: Path
    n_points: int  # points of the cropped cloud in the frame drawn


def snapshot(
    scene: SimScene,
    out: str | Path,
    *,
    step: int = 60,
    width: int = 320,
    height: int = 240,
    noise: bool = False,
) -> Snapshot:
    """Drive the scripted expert ``step`` control steps into the scene and draw the camera's frame (RGB, depth
    and the cropped cloud with its ground-truth labels) to the PNG ``out``."""
    check_scene(scene)
    given, out = str(out), Path(out)
    if out.suffix.lower() != ".png":
        raise UserError(f"--out: expected a .png file, got {given!r}")
    if step < 0 or step > MAX_SNAPSHOT_STEP:
        raise UserError(f"--step: expected 0..{MAX_SNAPSHOT_STEP}, got {step}")
    if not out.parent.exists():
        raise UserError(f"--out: folder {str(out.parent)!r} does not exist")
    from dataclasses import replace

    from hardware.sim.camera import CameraConfig
    from hardware.sim.expert import ScriptedExpert

    try:
        cam = replace(CameraConfig(), width=width, height=height, noise=noise)
    except ValueError as exc:
        raise UserError(str(exc)) from None
    with open_world(scene, cam) as world:
        expert = ScriptedExpert()
        for _ in range(step):
            world.robot.send_pose_target(expert.act(world.robot.get_state(), world.participant.landmarks()))
            if world.step():
                break
        frame = world.camera.get_frame()
        title = _snapshot_title(scene, step, world.ground_truth.get(), world.robot.get_state())
        draw_frame(frame, title, out)
    return Snapshot(out=out, n_points=int(frame.points_base.shape[0]))


def _snapshot_title(scene: SimScene, step: int, gt: Any, state: Any) -> str:
    title = (
        f"{scene.tier} tier | {scene.garment} on {scene.body} | seed {scene.seed} | step {step} "
        f"(t = {gt.timestamp_s:.2f} s) | dressing ratio {gt.dressing_ratio:.2f} | "
        f"inserted {gt.inserted} | tool force {state.tool_force_magnitude_n:.1f} N"
    )
    if gt.simulator_fault:
        title += f" | FAULT {gt.simulator_fault}"
    return title


def draw_frame(frame: Any, title: str, out: Path) -> None:
    """A camera frame as three panels (RGB, depth, the labelled cloud in the robot base frame) in a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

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
    _draw_cloud(fig.add_subplot(1, 3, 3, projection="3d"), frame)
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)


def _draw_cloud(ax: Any, frame: Any) -> None:
    import numpy as np

    from hardware.contracts import LABEL_NAMES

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


def expert_trial(scene: SimScene, *, lateral_offset_m: float = 0.0, max_steps: int = 500) -> dict[str, Any]:
    """One scripted-expert trial in the scene to ``max_steps`` (not stopped when the expert is done), its
    ground-truth outcome with ``dressed``, the wall time and the world's description, as one flat dict."""
    check_scene(scene)
    if not (1 <= max_steps <= MAX_TRIAL_STEPS):
        raise UserError(f"--max-steps: expected 1..{MAX_TRIAL_STEPS}, got {max_steps}")
    if not math.isfinite(lateral_offset_m) or abs(lateral_offset_m) > 1.0:
        raise UserError(f"--lateral-offset-m: expected within +/- 1 m, got {lateral_offset_m}")
    from hardware.sim.expert import ExpertConfig, ScriptedExpert, run_expert_trial

    with open_world(scene) as world:
        t0 = time.perf_counter()
        outcome = run_expert_trial(world, ScriptedExpert(ExpertConfig(lateral_offset_m=lateral_offset_m)),
                                   max_steps, stop_when_done=False)  # fmt: skip
        return {
            **outcome.__dict__,
            "dressed": outcome.dressed,
            "wall_s": time.perf_counter() - t0,
            **world.info(),
        }
