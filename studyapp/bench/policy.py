"""`studyapp bench policy`: action-chunk latency per method (observation to actions) and, with
--train-step, one training step of Ours with the naive edge tensor vs the split EdgeConv and cached kNN.

Networks are freshly initialised with the registered (real) architecture and the real number of DDIM
steps; latency does not depend on what the weights learned. Variants that run another method's weights
(Ours w/o TA, DP3 + TA) share that network's figure: the adaptation's cost is `studyapp bench ta`'s.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import platform
import time
from typing import Any

import numpy as np

from protocols.vocabulary import METHODS

STAGES = ("preprocess", "encode", "denoise", "postprocess")
CROP_MIN_M = (-0.4, -0.4, 0.0)
CROP_MAX_M = (0.4, 0.4, 0.8)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--reps", type=int, default=50, help="timed chunks per method (default 50)")
    # One thread is what the runner gives the network's process on this 2-core machine class (the control
    # loop and the adaptation have the other core). At 2 threads on a busy machine every torch operator
    # waits to wake a second OpenMP worker: Ours' encoder took 170-210 ms per chunk there instead of 2 ms.
    parser.add_argument(
        "--threads",
        type=int,
        default=1,
        help="torch CPU threads (default 1, as the runner's network process)",
    )
    parser.add_argument("--points", type=int, default=1024, help="points per observation (default 1024)")
    parser.add_argument(
        "--profile", default="cpu", choices=("cpu", "field"), help="network sizes (default cpu)"
    )
    parser.add_argument("--methods", nargs="+", default=None, help="only these method keys")
    parser.add_argument(
        "--no-cuda", action="store_true", help="skip the CUDA timings even if a GPU is present"
    )
    parser.add_argument(
        "--train-step",
        action="store_true",
        help="also time one Ours training step, naive vs optimised (slow)",
    )
    parser.add_argument(
        "--train-batch", type=int, default=64, help="batch size for --train-step (default 64)"
    )


def _percentiles(samples_s: list[float]) -> dict[str, float]:
    ms = np.asarray(samples_s) * 1e3
    return {"p50_ms": float(np.percentile(ms, 50)), "p95_ms": float(np.percentile(ms, 95)), "n": int(ms.size)}


def _synthetic_observation(rng: np.random.Generator, num_points: int) -> Any:
    from policies.policy import Observation

    # An arm-like cylinder with a sleeve-like ring, inside the crop box; exactly num_points raw points.
    s = rng.uniform(0.0, 0.6, num_points)
    phi = rng.uniform(0.0, 2 * np.pi, num_points)
    r = np.where(s > 0.4, 0.07, 0.04)
    points = np.stack([s - 0.3, r * np.cos(phi), 0.4 + r * np.sin(phi)], axis=1)
    T = np.eye(4)
    T[:3, 3] = (0.25, 0.0, 0.5)
    image = rng.integers(0, 255, (120, 160, 3), dtype=np.uint8)
    return Observation(points_base=points, T_base_tcp=T, t_s=0.0, image_rgb=image)


def fresh_policy(key: str, profile: str, device: str, num_points: int) -> Any:
    """``key``'s registered network at ``profile``, untrained, over ``num_points`` points (timing only)."""
    from policies.methods import method_config
    from policies.policy import Policy
    from policies.preprocess import PreprocessConfig

    config = dataclasses.replace(method_config(key, profile), num_points=num_points)
    preprocess = PreprocessConfig(crop_min_m=CROP_MIN_M, crop_max_m=CROP_MAX_M, num_points=num_points)
    return Policy.untrained(config, preprocess=preprocess, device=device)


def _time_policy(policy: Any, obs: Any, reps: int, device: str) -> dict[str, Any]:
    import torch

    def sync() -> None:
        if device.startswith("cuda"):
            torch.cuda.synchronize()

    for _ in range(5):  # warm-up: allocator, kernels, first calls of the compiled sampler
        policy.predict_chunk(obs)
    sync()
    samples = []
    stages: dict[str, list[float]] = {}
    for _ in range(reps):
        t0 = time.perf_counter_ns()
        chunk = policy.predict_chunk(obs)
        sync()
        samples.append((time.perf_counter_ns() - t0) / 1e9)
        for stage, ms in policy.last_timings_ms.items():
            stages.setdefault(stage, []).append(ms)
    out = _percentiles(samples)
    out["actions_per_call"] = int(chunk.actions.shape[0])
    # where a chunk's time goes: the observation's preprocessing (crop, FPS, kNN), the encoder (once per
    # chunk), the DDIM denoising steps, the actions' unnormalising
    out["stage_p50_ms"] = {stage: float(np.median(v)) for stage, v in stages.items()}
    out["runtime"] = getattr(policy.model, "inference_runtime", "eager")
    return out


# The denoiser's runtimes compared on Ours' network in one sitting: what freeze_for_inference chooses
# between, and eager torch, whose actions are the reference.
RUNTIMES = ("eager", "torchscript", "onnxruntime")


def _runtime_policy(key: str, profile: str, num_points: int, runtime: str) -> tuple[Any, float]:
    """``key``'s fresh network with its denoiser on ``runtime``, and the seconds making that runtime took."""
    policy = fresh_policy(key, profile, "cpu", num_points)
    model = policy.model
    t0 = time.perf_counter()
    model._frozen_unet, model.inference_runtime = None, "eager"
    if runtime != "eager":
        x = torch_randn(1, model.horizon, model.action_dim)
        k = torch_full(model.schedule.num_train_timesteps // 2)
        cond = torch_randn(1, model.obs_encoder.out_dim)
        make = model._onnx_unet if runtime == "onnxruntime" else model._torchscript_unet
        net = make(x, k, cond)
        if net is None:
            raise RuntimeError(f"{runtime} is not available here")
        model._frozen_unet, model._frozen_batch, model.inference_runtime = net, 1, runtime
    return policy, time.perf_counter() - t0


def torch_randn(*shape: int) -> Any:
    import torch

    return torch.randn(*shape, generator=torch.Generator().manual_seed(0))


def torch_full(k: int) -> Any:
    import torch

    return torch.full((1,), k, dtype=torch.long)


def compare_runtimes(key: str, profile: str, num_points: int, obs: Any, reps: int) -> dict[str, Any]:
    """Chunk latency per denoiser runtime (interleaved reps, so a burst of load hits all alike), the time
    each took to make, and the largest difference of its actions from eager torch's on fixed seeds."""
    policies = {}
    out: dict[str, Any] = {}
    for runtime in RUNTIMES:
        try:
            policies[runtime], make_s = _runtime_policy(key, profile, num_points, runtime)
        except RuntimeError as exc:
            out[runtime] = {"status": str(exc)}
            continue
        out[runtime] = {"make_s": make_s}
    reference = {}
    for seed in range(3):
        for runtime, policy in policies.items():
            policy.reset(seed)
            actions = policy.predict_chunk(obs).actions
            if runtime == "eager":
                reference[seed] = actions
            else:
                diff = float(np.max(np.abs(actions - reference[seed])))
                out[runtime]["max_action_diff"] = max(out[runtime].get("max_action_diff", 0.0), diff)
    samples: dict[str, list[float]] = {r: [] for r in policies}
    denoise: dict[str, list[float]] = {r: [] for r in policies}
    for _ in range(reps):
        for runtime, policy in policies.items():
            t0 = time.perf_counter_ns()
            policy.predict_chunk(obs)
            samples[runtime].append((time.perf_counter_ns() - t0) / 1e9)
            denoise[runtime].append(policy.last_timings_ms["denoise"])
    for runtime, t in samples.items():
        out[runtime].update(_percentiles(t))
        out[runtime]["denoise_p50_ms"] = float(np.median(denoise[runtime]))
    return out


def _train_steppers(num_points: int, batch: int) -> dict[str, Any]:
    """One optimiser step of the real Ours model on random clouds, as a callable per variant: naive = edge
    tensor [p_i, p_j - p_i] materialised and kNN recomputed per batch (cdist + topk); optimised = split
    first layer, max commuted with the activation, kNN indices cached as the training set does."""
    import torch

    from policies.encoders import knn_indices_torch
    from policies.methods import build_model, method_config

    config = method_config("ours")
    points = torch.rand(batch, 1, num_points, 3) * 2 - 1
    pose = torch.rand(batch, 1, 9) * 2 - 1
    action = torch.rand(batch, config.horizon, 9) * 2 - 1
    steppers = {}
    for variant in ("naive", "optimised"):
        torch.manual_seed(0)
        model = build_model(config)
        model.obs_encoder.visual.use_reference = variant == "naive"
        optimizer = torch.optim.AdamW(model.parameters(), lr=1e-4)
        knn = None if variant == "naive" else knn_indices_torch(points[:, 0], config.encoder.k)[:, None]

        def step(model: Any = model, optimizer: Any = optimizer, knn: Any = knn) -> None:
            obs = {"points": points, "pose": pose}
            if knn is not None:
                obs["knn"] = knn
            loss = model.compute_loss(obs, action)
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()

        steppers[variant] = step
    return steppers


def _time_train_steps(num_points: int, batch: int, reps: int) -> dict[str, Any]:
    steppers = _train_steppers(num_points, batch)
    times: dict[str, list[float]] = {name: [] for name in steppers}
    for step in steppers.values():  # warm-up: one-off allocation
        step()
    for _ in range(reps):  # interleaved, so a burst of load on this shared machine hits both alike
        for name, step in steppers.items():
            t0 = time.perf_counter()
            step()
            times[name].append(time.perf_counter() - t0)
    out: dict[str, Any] = {
        name: {"median_s": float(np.median(t)), "min_s": float(np.min(t)), "n": len(t)}
        for name, t in times.items()
    }
    out["speedup_median"] = out["naive"]["median_s"] / out["optimised"]["median_s"]
    return out


def run(args: argparse.Namespace) -> dict[str, Any]:
    import torch

    from policies.methods import METHOD_CONFIGS

    torch.set_num_threads(args.threads)
    rng = np.random.default_rng(0)
    obs = _synthetic_observation(rng, args.points)
    devices = ["cpu"]
    if torch.cuda.is_available() and not args.no_cuda:
        devices.append("cuda")
    result: dict[str, Any] = {
        "what": "chunk latency: raw observation (cloud + ee pose, or image + pose) -> actions, incl. crop/FPS/kNN",
        "weights": "freshly initialised, registered architecture, real DDIM step count (latency is weight-independent)",
        "points": args.points,
        "profile": args.profile,
        "reps": args.reps,
        "machine": {
            "platform": platform.platform(),
            "processor": platform.processor() or platform.machine(),
            "cpu_count": os.cpu_count(),
            "torch_threads": torch.get_num_threads(),
            "torch": str(torch.__version__),
            "cuda": torch.cuda.get_device_name(0) if "cuda" in devices else None,
            "load_avg_1m_before": os.getloadavg()[0],  # this machine is shared: contention shows in p95
        },
        "methods": {},
    }
    timed: dict[tuple[str, str], dict[str, Any]] = {}
    for key, config in METHOD_CONFIGS.items():
        if args.methods and key not in args.methods:
            continue
        entry: dict[str, Any] = {"label": METHODS.get(key, config.label)}
        if not config.available:
            entry["status"] = f"not available yet: {config.unavailable_reason}"
            result["methods"][key] = entry
            continue
        owner = config.weights_of
        entry["network"] = owner
        entry["inference"] = config.inference_settings()
        for device in devices:
            if (owner, device) not in timed:
                policy = fresh_policy(owner, args.profile, device, args.points)
                timed[(owner, device)] = _time_policy(policy, obs, args.reps, device)
            entry[device] = timed[(owner, device)]
        if owner != key:
            entry["status"] = (
                f"same network as {owner} (TA {'on' if config.adaptation else 'off'}; TA cost: bench ta)"
            )
        result["methods"][key] = entry
    # The chunk figures above start from exactly --points raw points (sampling is then a copy); a camera
    # gives more: time the crop + FPS + kNN of a 8x larger raw cloud on its own.
    from policies.methods import method_config as _mc
    from policies.policy import prepare_points
    from policies.preprocess import PreprocessConfig

    if "ours" in result["methods"] and "cpu" in result["methods"]["ours"]:
        result["runtimes_ours"] = compare_runtimes(
            "ours", args.profile, args.points, obs, max(5, args.reps // 2)
        )
    big = _synthetic_observation(rng, 8 * args.points).points_base
    pp = PreprocessConfig(crop_min_m=CROP_MIN_M, crop_max_m=CROP_MAX_M, num_points=args.points)
    ours = dataclasses.replace(_mc("ours", args.profile), num_points=args.points)
    samples = []
    for i in range(args.reps + 3):
        t0 = time.perf_counter()
        prepare_points(big, config=ours, preprocess=pp)
        if i >= 3:
            samples.append(time.perf_counter() - t0)
    result["preprocess_large_cloud"] = {"raw_points": int(big.shape[0]), **_percentiles(samples)}
    if args.train_step:
        steps = {str(n): _time_train_steps(n, args.train_batch, reps=5) for n in (1024, 512)}
        result["train_step"] = {"batch": args.train_batch, "model": "ours (cpu profile)", "by_points": steps}
    result["machine"]["load_avg_1m_after"] = os.getloadavg()[0]
    return result


def format_text(result: dict[str, Any]) -> str:
    m = result["machine"]
    lines = [
        f"policy chunk latency at {result['points']} points, profile {result['profile']}, {result['reps']} reps",
        f"  {result['weights']}",
        f"  {result['what']}",
        f"  machine: {m['processor']}, {m['cpu_count']} CPUs, torch {m['torch']} with {m['torch_threads']} threads"
        + (f", CUDA {m['cuda']}" if m["cuda"] else ", no CUDA")
        + f"; 1-min load {m['load_avg_1m_before']:.2f} before, {m.get('load_avg_1m_after', float('nan')):.2f} after",
        "",
        f"  {'method':<12} {'device':<6} {'p50 ms':>8} {'p95 ms':>8} {'actions':>8}  note",
    ]
    for key, entry in result["methods"].items():
        devices = [d for d in ("cpu", "cuda") if d in entry]
        if not devices:
            lines.append(f"  {key:<12} {'-':<6} {'-':>8} {'-':>8} {'-':>8}  {entry['status']}")
            continue
        for device in devices:
            t = entry[device]
            note = entry.get("status", "")
            if t["actions_per_call"] == 1:
                note = (note + "; " if note else "") + "one action per observation (BC-RNN, closed loop)"
            lines.append(
                f"  {key:<12} {device:<6} {t['p50_ms']:>8.1f} {t['p95_ms']:>8.1f} {t['actions_per_call']:>8}  {note}"
            )
    stage_rows = [(k, e) for k, e in result["methods"].items() if "cpu" in e and e["cpu"].get("stage_p50_ms")]
    if stage_rows:
        lines += [
            "",
            "  where a chunk's time goes (cpu, p50 ms): preprocess / encode / denoise / postprocess, runtime",
        ]
        for key, entry in stage_rows:
            st = entry["cpu"]["stage_p50_ms"]
            parts = " / ".join(f"{st[s]:.2f}" if s in st else "-" for s in STAGES)
            lines.append(f"  {key:<12} {parts}   {entry['cpu']['runtime']}")
    if "runtimes_ours" in result:
        lines += [
            "",
            "  Ours' denoiser by runtime, interleaved in one sitting (max |actions - eager's| on 3 seeds):",
        ]
        for runtime, r in result["runtimes_ours"].items():
            if "p50_ms" not in r:
                lines.append(f"    {runtime:<12} {r.get('status', '')}")
                continue
            diff = f"{r['max_action_diff']:.1e}" if "max_action_diff" in r else "(reference)"
            lines.append(
                f"    {runtime:<12} p50 {r['p50_ms']:7.1f} ms  p95 {r['p95_ms']:7.1f} ms  denoise {r['denoise_p50_ms']:6.1f} ms"
                f"  made in {r['make_s']:.2f} s  actions {diff}"
            )
    if "preprocess_large_cloud" in result:
        p = result["preprocess_large_cloud"]
        lines.append(
            f"  crop + FPS + kNN of a {p['raw_points']}-point raw cloud to {result['points']}:"
            f" p50 {p['p50_ms']:.1f} ms, p95 {p['p95_ms']:.1f} ms (add to the chunk figures for camera clouds)"
        )
    if "train_step" in result:
        ts = result["train_step"]
        lines += [
            "",
            f"  one training step of {ts['model']}, batch {ts['batch']} (5 interleaved reps after a warm-up):",
        ]
        for n, row in ts["by_points"].items():
            lines.append(
                f"    {n:>5} points: naive median {row['naive']['median_s']:.2f} s (min {row['naive']['min_s']:.2f}),"
                f" optimised median {row['optimised']['median_s']:.2f} s (min {row['optimised']['min_s']:.2f})"
                f"  ({row['speedup_median']:.1f}x)"
            )
    return "\n".join(lines)
