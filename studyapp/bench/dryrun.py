"""`studyapp bench dryrun`: a sweep's throughput on each engine — trials per hour against worker processes
(1 in this process, a local pool of 2, Ray with 2 local workers), the overhead per task, and what a cluster of N
such machines would do.

Every configuration runs the same trials (a fresh study of one protocol and seed each, static arms so each
trial runs to completion). A task's own wall time is measured in its worker; the overhead per task is what the
driver's wall clock spent beyond the tasks' own time (spawning, loading, the store, the transfer), per task.
"""

from __future__ import annotations

import argparse
import os
import platform
import tempfile
import time
from pathlib import Path
from typing import Any

from studyapp.bench.loop import STATIC_PROTOCOL, machine_reference_ms

CONFIGS = {  # name: (engine, workers)
    "process": ("local", 1),
    "pool2": ("local", 2),
    "ray2": ("ray", 2),
}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--trials", type=int, default=4, help="trials per configuration (default 4)")
    parser.add_argument("--tier", choices=["fast", "cloth"], default="fast")
    parser.add_argument("--seed", type=int, default=3)
    parser.add_argument(
        "--configs",
        default=",".join(CONFIGS),
        help=f"comma-separated, of {', '.join(CONFIGS)} (default all)",
    )
    parser.add_argument("--nodes", type=int, default=8, help="cluster size for the projection (default 8)")


def run(args: argparse.Namespace) -> dict[str, Any]:
    from studyapp.errors import UserError

    names = [c.strip() for c in args.configs.split(",") if c.strip()]
    unknown = sorted(set(names) - set(CONFIGS))
    if unknown or not names:
        raise UserError(
            f"--configs: unknown {', '.join(unknown) or '(none given)'}; choose from {', '.join(CONFIGS)}"
        )
    if args.trials < 1 or args.nodes < 1:
        raise UserError("--trials and --nodes must be at least 1")
    reference = machine_reference_ms()
    rows = [_one(name, args) for name in names]
    base = next((r for r in rows if r["config"] == "process"), rows[0])
    for r in rows:
        r["speedup_vs_" + base["config"]] = r["trials_per_hour"] / base["trials_per_hour"]
    ray = next((r for r in rows if r["engine"] == "ray"), None)
    return {
        "machine": {
            "platform": platform.platform(),
            "cpus": os.cpu_count(),
            "reference_laplacian_1024_ms": reference,
        },
        "protocol": STATIC_PROTOCOL.stem,
        "tier": args.tier,
        "trials_per_config": args.trials,
        "configs": rows,
        "projection": _projection(ray or rows[-1], args.nodes),
    }


def _one(name: str, args: argparse.Namespace) -> dict[str, Any]:
    from studyapp.runner.engines import InProcess, make_engine, run_sweep
    from studyapp.runner.session import enrol_virtual_participants, pending_trials
    from studyapp.study.folders import create_study

    engine_name, workers = CONFIGS[name]
    with tempfile.TemporaryDirectory(prefix="bench-dryrun-") as tmp:
        study = create_study(Path(tmp) / "study", STATIC_PROTOCOL, args.seed, actor="bench")
        with study:
            enrol_virtual_participants(study, actor="bench")
            trials = pending_trials(study, virtual_only=True)[: args.trials]
            t0 = time.perf_counter()
            engine = InProcess() if name == "process" else make_engine(engine_name, workers)
            t_started = time.perf_counter()
            try:
                sweep = run_sweep(study, trials, engine=engine, tier=args.tier)
            finally:
                engine.close()
            wall = time.perf_counter() - t0
    done = len(sweep.results)
    busy = sum(sweep.task_wall_s)
    return {
        "config": name,
        "engine": engine_name,
        "workers": workers,
        "trials": done,
        "errors": len(sweep.errors),
        "wall_s": wall,
        "engine_start_s": t_started - t0,
        "trials_per_hour": 3600.0 * done / wall if wall > 0 else 0.0,
        "task_wall_s_mean": busy / done if done else None,
        # what the driver's clock spent beyond the tasks' own time, per task (the workers share the wall)
        "overhead_per_task_s": (wall * workers - busy) / done if done else None,
    }


def _projection(r: dict[str, Any], nodes: int) -> dict[str, Any]:
    """N machines like this one, each with the measured configuration's workers: the tasks' own time scales
    with the workers; the per-task overhead measured here is kept per task (one driver dispatching)."""
    task = r["task_wall_s_mean"] or 0.0
    per_task = task / r["workers"] / nodes + max(r["overhead_per_task_s"] or 0.0, 0.0) / (
        r["workers"] * nodes
    )
    return {
        "from": r["config"],
        "nodes": nodes,
        "workers": r["workers"] * nodes,
        "trials_per_hour": 3600.0 / per_task if per_task > 0 else None,
        "hours_for_1470_trials": 1470 * per_task / 3600.0 if per_task > 0 else None,
    }


def format_text(r: dict[str, Any]) -> str:
    m = r["machine"]
    lines = [
        f"bench dryrun: {r['trials_per_config']} trials of {r['protocol']} ({r['tier']} tier) per configuration",
        f"  machine: {m['platform']}, {m['cpus']} CPUs; reference (robust_laplacian, 1024 points) "
        f"{m['reference_laplacian_1024_ms']:.1f} ms (docs/SPEC.md: 17 ms)",
    ]
    for c in r["configs"]:
        lines.append(
            f"  {c['config']:<8} {c['engine']:<5} x{c['workers']}: {c['trials_per_hour']:7.1f} trials/h, "
            f"wall {c['wall_s']:.1f} s (engine start {c['engine_start_s']:.1f} s), task {c['task_wall_s_mean'] or 0:.1f} s, "
            f"overhead {c['overhead_per_task_s'] or 0:.1f} s/task, errors {c['errors']}"
        )
    p = r["projection"]
    if p["trials_per_hour"]:
        lines.append(
            f"  projection: {p['nodes']} such machines ({p['workers']} workers, from {p['from']}): "
            f"{p['trials_per_hour']:.0f} trials/h, the 1470-trial benchmark in {p['hours_for_1470_trials']:.2f} h"
        )
    return "\n".join(lines)
