"""`studyapp bench sim`: one 500-step simulated trial at 15 Hz with the camera every step, timed by part.

The trial is the scripted expert dressing a shirt while the arm moves after insertion (up_and_down at
1 rad/s by default); every step renders the camera as the runner does (no segmentation labels), unprojects
and crops the cloud and farthest-point-samples it to 1024 points with the policies' own preprocessing.
Reported: wall time split into physics (world stepping, incl. ground truth and contact), rendering (the
world's visual sync and pybullet's TinyRenderer; the renderer alone is timed apart on the final, unchanged
scene), unprojection + crop, FPS and the rest (expert, commands); camera ms per frame by the same parts;
trials per hour with one process per core (wall time scaled by the core count: an estimate, no pool is run). ``--baseline`` runs the same trial with the straightforward
settings measured before (320-vertex sleeve at 1/480 s for cloth, a 320x240 camera) in the same process.
"""

from __future__ import annotations

import argparse
import os
import platform
import time
from dataclasses import replace
from typing import Any

import numpy as np

from protocols.vocabulary import BODY_MODELS, GARMENTS


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--tier", default="fast", choices=("cloth", "fast"), help="simulator fidelity tier")
    parser.add_argument("--steps", type=int, default=500, help="control steps (15 Hz)")
    parser.add_argument("--garment", default="shirt", choices=GARMENTS)
    parser.add_argument("--body", default="male_slim", choices=BODY_MODELS)
    parser.add_argument("--motion", default="up_and_down", help="arm motion pattern after insertion")
    parser.add_argument("--speed-rad-s", type=float, default=1.0)
    parser.add_argument("--width", type=int, default=160, help="camera width (pixels)")
    parser.add_argument("--height", type=int, default=120, help="camera height (pixels)")
    parser.add_argument("--points", type=int, default=1024, help="farthest-point samples per frame")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--baseline", action="store_true", help="also time the straightforward settings")


def _machine() -> dict:
    info = {"platform": platform.platform(), "python": platform.python_version(), "cpu_count": os.cpu_count()}
    try:
        import torch

        info["torch_threads"] = torch.get_num_threads()
    except ImportError:  # pragma: no cover - torch is a dependency
        info["torch_threads"] = None
    return info


def time_trial(tier: str, *, steps: int, garment: str, body: str, motion: str, speed_rad_s: float, width: int,
               height: int, points: int, seed: int, naive: bool = False) -> dict:  # fmt: skip
    """Run one timed trial; returns the figures (seconds, milliseconds) and its ground-truth outcome."""
    from hardware.sim.camera import CameraConfig
    from hardware.sim.garment_models import ClothParams
    from hardware.sim.garments import garment as garment_spec
    from hardware.sim.motions import MotionSpec
    from hardware.sim.world import PyBulletWorld, WorldConfig, WorldSetup
    from policies.preprocess import farthest_point_sample

    spec = garment_spec(garment)
    cloth = ClothParams()
    cam = replace(CameraConfig(), width=width, height=height, with_labels=False)  # as the runner renders
    if naive:  # the straightforward set-up measured before: 320-vertex sleeve at 1/480 s, 320x240 camera
        spec = replace(spec, n_around=20, n_rings_override=16)
        cloth = replace(cloth, physics_dt_s=1.0 / 480.0)
        cam = replace(cam, width=320, height=240)
    cfg = WorldConfig(tier=tier, cloth=cloth, camera=cam)
    scenario = WorldSetup(
        garment=spec, body_model=body, motion=MotionSpec(pattern=motion, speed_rad_s=speed_rad_s, seed=seed),
        start_motion_on_insertion=True,
    )  # fmt: skip
    farthest_point_sample(np.random.default_rng(0).random((2 * points, 3)), points)  # compile/load untimed
    t_reset = time.perf_counter()
    with PyBulletWorld(cfg) as world:
        world.reset(seed, scenario)
        reset_s = time.perf_counter() - t_reset
        t_wall = time.perf_counter()
        t_cpu = time.process_time()
        run = _run_steps(world, steps, points)
        wall = time.perf_counter() - t_wall
        cpu = time.process_time() - t_cpu
        gt = world.ground_truth.get()
        info = world.info()
        raster_ms = []  # the renderer alone: the final scene again, nothing left to sync
        for _ in range(30):
            t0 = time.perf_counter()
            world.camera._render(world.camera)
            raster_ms.append(1e3 * (time.perf_counter() - t0))
    physics, render, cloud, fps = run["physics_s"], run["render_s"], run["cloud_s"], run["fps_s"]
    frame_ms, parts_ms, n_points = run["frame_ms"], run["parts_ms"], run["n_points"]
    done_steps, fault = run["steps"], run["fault"]
    cores = os.cpu_count() or 1
    return {
        "tier": tier,
        "naive": naive,
        "steps": done_steps,
        "wall_s": wall,
        "cpu_s": cpu,
        "reset_s": reset_s,
        "physics_s": physics,
        "render_s": render,
        "point_cloud_s": cloud,
        "fps_s": fps,
        "other_s": max(0.0, wall - physics - render - cloud),
        "camera_ms_per_frame_mean": float(np.mean(frame_ms)) if frame_ms else 0.0,
        "camera_ms_per_frame_p50": float(np.median(frame_ms)) if frame_ms else 0.0,
        "camera_stage_p50_ms": {k: float(np.median(v)) for k, v in parts_ms.items() if v},
        "renderer_alone_p50_ms": float(np.median(raster_ms)),
        "camera_ms_per_frame_p95": float(np.percentile(frame_ms, 95)) if frame_ms else 0.0,
        "trials_per_hour_one_core": 3600.0 / (wall + reset_s),
        "trials_per_hour_all_cores_estimate": cores * 3600.0 / (wall + reset_s),
        "camera": f"{cam.width}x{cam.height}",
        "cropped_points_mean": float(np.mean(n_points)) if n_points else 0.0,
        "cloth_vertices": info["cloth_vertices"],
        "physics_dt_s": info["physics_dt_s"],
        "outcome": {
            "dressing_ratio": gt.dressing_ratio,
            "insertion_success": gt.insertion_success,
            "invalid_contact": gt.invalid_contact_kind,
            "simulator_fault": fault,
        },
    }


def _run_steps(world: Any, steps: int, points: int) -> dict:
    """The scripted expert's trial, the camera and FPS every step: seconds by part, per-frame ms by part."""
    from hardware.sim.expert import ScriptedExpert
    from policies.preprocess import farthest_point_sample

    expert = ScriptedExpert()
    out: dict = {"physics_s": 0.0, "render_s": 0.0, "cloud_s": 0.0, "fps_s": 0.0, "steps": 0, "fault": None}
    out.update(frame_ms=[], n_points=[], parts_ms={"render": [], "unproject": [], "fps": []})
    for _ in range(steps):
        frame = world.camera.get_frame()
        out["n_points"].append(frame.points_base.shape[0])
        t0 = time.perf_counter()
        if frame.points_base.shape[0]:
            farthest_point_sample(frame.points_base, points)
        t_fps = time.perf_counter() - t0
        render_ms, cloud_ms = frame.timings_ms["render_ms"], frame.timings_ms["cloud_ms"]
        out["render_s"] += render_ms / 1e3
        out["cloud_s"] += cloud_ms / 1e3 + t_fps
        out["fps_s"] += t_fps
        out["frame_ms"].append(render_ms + cloud_ms + 1e3 * t_fps)
        for part, ms in (("render", render_ms), ("unproject", cloud_ms), ("fps", 1e3 * t_fps)):
            out["parts_ms"][part].append(ms)
        world.robot.send_pose_target(expert.act(world.robot.get_state(), world.participant.landmarks()))
        t0 = time.perf_counter()
        out["fault"] = world.step()
        out["physics_s"] += time.perf_counter() - t0
        out["steps"] += 1
        if out["fault"]:
            break
    return out


def run(args: argparse.Namespace) -> dict:
    if not (1 <= args.steps <= 5000):
        from studyapp.errors import UserError

        raise UserError(f"--steps: expected 1..5000, got {args.steps}")
    kw = dict(steps=args.steps, garment=args.garment, body=args.body, motion=args.motion,
              speed_rad_s=args.speed_rad_s, width=args.width, height=args.height, points=args.points, seed=args.seed)  # fmt: skip
    result = {"machine": _machine(), "points": args.points, "trial": time_trial(args.tier, **kw)}
    result["targets"] = {"cloth_wall_s": 30.0, "fast_wall_s": 2.0, "camera_ms_per_frame": 2.0}  # issue #30
    if args.baseline:
        base = time_trial(args.tier, naive=True, **kw)
        result["baseline"] = base
        result["speedup_vs_baseline"] = base["wall_s"] / result["trial"]["wall_s"]
    return result


def format_text(result: dict) -> str:
    m, t = result["machine"], result["trial"]

    def block(r: dict, name: str) -> list[str]:
        o = r["outcome"]
        return [
            f"{name}: tier {r['tier']}, {r['steps']} steps at 15 Hz, camera {r['camera']} every step, "
            f"cloth vertices {r['cloth_vertices']}, physics dt {r['physics_dt_s']:.5f} s",
            f"  wall            {r['wall_s']:8.2f} s   (reset {r['reset_s']:.2f} s, not included; "
            f"process CPU time {r['cpu_s']:.2f} s - CPU above wall means helper threads, below it a busy machine)",
            f"  physics         {r['physics_s']:8.2f} s",
            f"  rendering       {r['render_s']:8.2f} s",
            f"  point cloud     {r['point_cloud_s']:8.2f} s   (of which FPS {r['fps_s']:.2f} s)",
            f"  other           {r['other_s']:8.2f} s",
            f"  camera+cloud+FPS per frame: {r['cropped_points_mean']:.0f} cropped points on average -> "
            f"{result_points} by FPS, mean {r['camera_ms_per_frame_mean']:.2f} ms, "
            f"p95 {r['camera_ms_per_frame_p95']:.2f} ms",
            "  camera per frame by part, p50 ms: "
            + " / ".join(f"{k} {v:.2f}" for k, v in r["camera_stage_p50_ms"].items())
            + f" (the renderer alone, unchanged scene: {r['renderer_alone_p50_ms']:.2f} ms)",
            f"  trials/hour: {r['trials_per_hour_one_core']:.0f} on one core, "
            f"~{r['trials_per_hour_all_cores_estimate']:.0f} with one process per core (estimate)",
            f"  outcome: dressing ratio {o['dressing_ratio']:.3f}, inserted {o['insertion_success']}, "
            f"invalid contact {o['invalid_contact']}, fault {o['simulator_fault']}",
        ]

    result_points = result.get("points", 1024)
    lines = [f"machine: {m['platform']}, {m['cpu_count']} CPUs, torch threads {m['torch_threads']}"]
    lines += block(t, "trial")
    target = result["targets"]["cloth_wall_s" if t["tier"] == "cloth" else "fast_wall_s"]
    camera_target = result["targets"]["camera_ms_per_frame"]
    lines.append(f"  target: <= {target:.0f} s per trial, <= {camera_target:.0f} ms camera per frame")
    if "baseline" in result:
        lines += block(result["baseline"], "baseline (straightforward settings)")
        lines.append(f"speed-up vs baseline: {result['speedup_vs_baseline']:.2f}x")
    return "\n".join(lines)
