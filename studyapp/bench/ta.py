"""`studyapp bench ta`: the trajectory adaptation step (field, U, R, GICP, projection) at 50 Hz rates.

Frames: a synthetic arm (hardware.sim.synthetic_arm) moving at the study's joint speeds with a partly
dressed sleeve advancing up it, D435-like depth noise, 1024 farthest-point-sampled points, rendered before
timing starts. Each frame is fed, in turn, to two adapters in the same process: the run-time one (k-NN graph
heat step, envelope Cholesky, compiled walk) and the straightforward reference (robust_laplacian of the
whole frame plus a sparse LU, every step). Chunks of T_a = 4 steps, the first step of each taking the
reference region. The figures: per-step latency percentiles for both (wall clock and the thread's CPU
time), their ratio, where a step's time goes (field, with its own k-NN / graph / ordering / factorisation /
solve; region; GICP; projection), and the agreement of the two regions of interest on the same frame (IoU),
plus each ROI's purity against the synthetic ground truth.
"""

from __future__ import annotations

import argparse
import os
import platform
import time
from typing import Any

import numpy as np

# issue #30: real time on a 2-core laptop with the app open
TARGET_P99_MS = 6.0
TARGET_P50_MS = 3.0
TARGET_RATIO = 10.0  # the reference pipeline's p50 over the run-time one's, same frames, one run
TARGET_IOU = 0.9
STAGES = ("field", "region", "registration", "projection")
FIELD_PARTS = ("knn", "graph", "order", "factor", "solve")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--frames", type=int, default=240, help="execution steps timed (50 Hz frames; default 240)"
    )
    parser.add_argument("--points", type=int, default=1024, help="points per frame (default 1024)")
    parser.add_argument("--tau", type=float, default=1e-3, help="diffusion time in m^2 (default 1e-3)")
    parser.add_argument("--chunk", type=int, default=4, help="execution horizon T_a (default 4)")
    parser.add_argument("--noise-m", type=float, default=0.002, help="depth noise at 0.8 m (default 0.002)")
    parser.add_argument("--seed", type=int, default=0, help="scene and sampling seed (default 0)")
    parser.add_argument("--warmup", type=int, default=8, help="untimed steps first (default 8)")


def _single_thread() -> dict[str, Any]:
    """Pin the loaded BLAS libraries and torch to one thread."""
    from studyapp.runtime import single_threaded_blas

    info: dict[str, Any] = {"blas_single_threaded": single_threaded_blas()}
    try:
        import torch

        torch.set_num_threads(1)
        info["torch_threads"] = torch.get_num_threads()
    except ImportError:  # the bench does not need torch; report what we can
        info["torch_threads"] = None
    return info


def _frames(args: argparse.Namespace) -> tuple[list[Any], Any]:
    import dataclasses

    from hardware.sim.synthetic_arm import ArmMotion, GarmentConfig, SensorConfig, SyntheticArmScene

    garment = GarmentConfig(boundary_s_m=0.34)
    scene = SyntheticArmScene(
        garment=garment,
        sensor=SensorConfig(noise_m=args.noise_m, num_points=args.points),
        torso=True,
        seed=args.seed,
    )
    # Joint sinusoids of ~12 deg at 0.5 Hz peak at ~0.4 rad/s, with trunk sway; the sleeve advances 3 cm/s.
    motion = ArmMotion(frequency_hz=0.5, sleeve_speed_mps=0.03)
    frames = []
    n = args.frames + args.warmup
    for i in range(n):
        t = i / 50.0
        pose, T = motion.pose_at(scene.neutral_pose, t)
        g = dataclasses.replace(garment, boundary_s_m=garment.boundary_s_m - motion.sleeve_speed_mps * t)
        frames.append(scene.render(pose, T_base_motion=T, garment=g, seed=args.seed * 100003 + i))
    return frames, scene


def _load() -> float | None:
    try:
        return round(os.getloadavg()[0], 2)
    except OSError:
        return None


def _percentiles(ms: list[float]) -> dict[str, float]:
    a = np.asarray(ms)
    return {
        "p50_ms": float(np.percentile(a, 50)),
        "p95_ms": float(np.percentile(a, 95)),
        "p99_ms": float(np.percentile(a, 99)),
        "mean_ms": float(a.mean()),
        "max_ms": float(a.max()),
        "n": int(a.size),
    }


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    sa, sb = set(np.asarray(a).tolist()), set(np.asarray(b).tolist())
    union = len(sa | sb)
    return len(sa & sb) / union if union else 1.0


def _step_all(adapters: dict[str, Any], frames: list[Any], args: argparse.Namespace) -> dict[str, Any]:
    """Every frame to every adapter in turn (chunks of T_a steps): per adapter the step's wall and thread CPU
    times, its stages, its ROI's purity and its registrations; the two ROIs' IoU per frame."""
    step_ms: dict[str, list[float]] = {k: [] for k in adapters}
    cpu_ms: dict[str, list[float]] = {k: [] for k in adapters}  # this thread's CPU time: less load-dependent
    stage_ms: dict[str, dict[str, list[float]]] = {
        k: {s: [] for s in (*STAGES, *(f"field_{p}" for p in FIELD_PARTS))} for k in adapters
    }
    purity: dict[str, list[float]] = {k: [] for k in adapters}
    trusted: dict[str, int] = dict.fromkeys(adapters, 0)
    registrations: dict[str, int] = dict.fromkeys(adapters, 0)
    ious: list[float] = []
    for i, frame in enumerate(frames):
        rois = {}
        for name, adapter in adapters.items():
            if i % args.chunk == 0:
                # The chunk's targets: a short approach along the arm near the garment boundary.
                start = frame.landmarks_base["elbow"]
                adapter.new_chunk(start + np.outer(np.arange(args.chunk), [0.0, 0.01, 0.0]))
            t0, c0 = time.perf_counter_ns(), time.thread_time_ns()
            out = adapter.step(frame.points_base)
            elapsed, cpu = (time.perf_counter_ns() - t0) / 1e6, (time.thread_time_ns() - c0) / 1e6
            rois[name] = out.roi_indices
            if i < args.warmup:
                continue
            step_ms[name].append(elapsed)
            cpu_ms[name].append(cpu)
            for s in stage_ms[name]:
                if s in out.timings_ms:
                    stage_ms[name][s].append(out.timings_ms[s])
            band = frame.boundary_band_mask(2 * len(out.roi_indices)) if len(out.roi_indices) else None
            purity[name].append(float(band[out.roi_indices].mean()) if band is not None else 0.0)
            if out.registration is not None:
                registrations[name] += 1
                trusted[name] += int(out.registration.trusted)
        if i >= args.warmup:
            ious.append(_iou(rois["fast"], rois["reference"]))
    per_adapter = {
        name: {
            "step": _percentiles(step_ms[name]),
            "step_cpu": _percentiles(cpu_ms[name]),
            "stage_p50_ms": {s: float(np.median(v)) for s, v in stage_ms[name].items() if v},
            "stage_p99_ms": {s: float(np.percentile(v, 99)) for s, v in stage_ms[name].items() if v},
            "roi_purity_mean": float(np.mean(purity[name])),
            "registrations_trusted": f"{trusted[name]}/{registrations[name]}",
        }
        for name in adapters
    }
    return {"adapters": per_adapter, "ious": np.asarray(ious)}


def run(args: argparse.Namespace) -> dict[str, Any]:
    machine = {
        "platform": platform.platform(),
        "cpu_count": os.cpu_count(),
        "python": platform.python_version(),
    }
    machine.update(_single_thread())
    machine["load_average_1m"] = _load()

    from policies.adaptation import AdapterConfig, TrajectoryAdapter

    t_render = time.perf_counter()
    frames, _ = _frames(args)
    render_s = time.perf_counter() - t_render
    shoulder = frames[0].landmarks_base["shoulder"]
    adapters = {
        "fast": TrajectoryAdapter(
            shoulder_base_m=shoulder, config=AdapterConfig(tau_m2=args.tau, field_method="knn")
        ),
        "reference": TrajectoryAdapter(
            shoulder_base_m=shoulder, config=AdapterConfig(tau_m2=args.tau, field_method="robust")
        ),
    }
    stepped = _step_all(adapters, frames, args)
    result: dict[str, Any] = {
        "machine": machine,
        "config": {
            "frames": args.frames,
            "points": args.points,
            "tau_m2": args.tau,
            "chunk": args.chunk,
            "noise_m": args.noise_m,
            "seed": args.seed,
            "render_s": round(render_s, 2),
        },
        **stepped["adapters"],
    }
    f, r = result["fast"]["step"], result["reference"]["step"]
    iou = stepped["ious"]
    result["ratio_reference_over_fast"] = {
        "p50": r["p50_ms"] / f["p50_ms"],
        "p95": r["p95_ms"] / f["p95_ms"],
        "p99": r["p99_ms"] / f["p99_ms"],
    }
    result["roi_iou"] = {
        "mean": float(iou.mean()),
        "median": float(np.median(iou)),
        "p10": float(np.percentile(iou, 10)),
        "min": float(iou.min()),
        "fraction_at_least_0_9": float(np.mean(iou >= TARGET_IOU)),
    }
    result["machine"]["load_average_1m_after"] = _load()
    result["targets"] = {
        "p50_le_3ms": f["p50_ms"] <= TARGET_P50_MS,
        "p99_le_6ms": f["p99_ms"] <= TARGET_P99_MS,
        "ratio_ge_10x": result["ratio_reference_over_fast"]["p50"] >= TARGET_RATIO,
        "mean_iou_ge_0_9": result["roi_iou"]["mean"] >= TARGET_IOU,
    }
    return result


def format_text(result: dict[str, Any]) -> str:
    m, c = result["machine"], result["config"]
    lines = [
        "trajectory adaptation step (field + U + R + GICP + projection), single-threaded",
        f"machine: {m['platform']}, {m['cpu_count']} CPUs, torch threads {m['torch_threads']}, "
        f"load average {m['load_average_1m']} before, {m['load_average_1m_after']} after",
        f"frames: {c['frames']} timed steps of {c['points']} points, tau {c['tau_m2']:g} m^2, T_a {c['chunk']}, "
        f"depth noise {c['noise_m']} m (rendered in {c['render_s']} s, untimed)",
        "",
        f"{'':12s} {'p50 ms':>8s} {'p95 ms':>8s} {'p99 ms':>8s} {'max ms':>8s}   stage p50 ms (field / region / GICP / proj)"
        "   ROI purity  trusted",
    ]
    for name, label in (("fast", "run-time"), ("reference", "reference")):
        s, st = result[name]["step"], result[name]["stage_p50_ms"]
        lines.append(
            f"{label:12s} {s['p50_ms']:8.2f} {s['p95_ms']:8.2f} {s['p99_ms']:8.2f} {s['max_ms']:8.2f}   "
            f"{st['field']:.2f} / {st['region']:.2f} / {st['registration']:.2f} / {st['projection']:.3f}"
            f"{'':14s}{result[name]['roi_purity_mean']:.3f}  {result[name]['registrations_trusted']}"
        )
    r = result["ratio_reference_over_fast"]
    lines.append(f"ratio reference / run-time: p50 {r['p50']:.1f}x, p95 {r['p95']:.1f}x, p99 {r['p99']:.1f}x")
    fc, rc = result["fast"]["step_cpu"], result["reference"]["step_cpu"]
    lines.append(
        f"thread CPU time per step (less sensitive to other load): run-time p50 {fc['p50_ms']:.2f} / p99 "
        f"{fc['p99_ms']:.2f} ms, reference p50 {rc['p50_ms']:.2f} / p99 {rc['p99_ms']:.2f} ms"
    )
    iou = result["roi_iou"]
    lines.append(
        f"ROI IoU run-time vs reference (same frame): mean {iou['mean']:.3f}, median {iou['median']:.3f}, "
        f"p10 {iou['p10']:.3f}, min {iou['min']:.3f}, frames >= 0.9: {100 * iou['fraction_at_least_0_9']:.0f}%"
    )
    fs = result["fast"]
    parts = [p for p in FIELD_PARTS if f"field_{p}" in fs["stage_p50_ms"]]
    if parts:
        lines.append(
            "run-time field by part, p50 / p99 ms: "
            + ", ".join(
                f"{p} {fs['stage_p50_ms'][f'field_{p}']:.2f} / {fs['stage_p99_ms'][f'field_{p}']:.2f}"
                for p in parts
            )
        )
    lines.append(
        "run-time stages p99 ms: "
        + ", ".join(f"{s} {fs['stage_p99_ms'][s]:.2f}" for s in STAGES if s in fs["stage_p99_ms"])
    )
    t = result["targets"]
    lines.append(
        "targets (idle 2-core machine): "
        + ", ".join(
            f"{label} {'met' if t[key] else 'MISSED'}"
            for key, label in (
                ("p50_le_3ms", "p50 <= 3 ms"),
                ("p99_le_6ms", "p99 <= 6 ms"),
                ("ratio_ge_10x", ">= 10x the reference"),
                ("mean_iou_ge_0_9", "mean IoU >= 0.9"),
            )
        )
    )
    return "\n".join(lines)
