"""`studyapp bench dryrun`: a sweep's throughput on each engine — trials per hour against worker processes
(1 in this process, a local pool of 2, Ray with 2 local workers), the overhead per task, and what a cluster of N
such machines would do.

Every configuration runs the same trials (a fresh study of one protocol and seed each; by default static arms so
each trial runs to completion, ``--protocol`` for another). A task's own wall time is measured in its worker; the
driver's time per task is what the one driver spent on it itself (planning, the checkpoint checks, opening the
attempt, bringing the recording home, verifying and committing), measured around its own work; the overhead per
task is what the wall clock spent beyond the tasks' own time on all workers (spawning, loading, the store, the
transfer, idle workers), per task.

The projection to N machines: each worker's cycle per trial is the task and the driver's turn on it (the driver
commits a result and dispatches that worker's next task before it starts), and the one driver serves every
worker in turn, so one trial takes max((task + driver) / workers, driver) of wall clock: a cluster never does
better than one trial per driver's turn. The trial count is the protocol's own (its schedule's total).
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
    parser.add_argument(
        "--protocol",
        type=Path,
        default=STATIC_PROTOCOL,
        metavar="TOML",
        help=f"the protocol whose trials run and whose schedule the projection counts (default "
        f"{STATIC_PROTOCOL.relative_to(STATIC_PROTOCOL.parents[2])}; e.g. protocols/builtin/sim_benchmark.toml)",
    )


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
    protocol = Path(getattr(args, "protocol", STATIC_PROTOCOL))
    if not protocol.is_file():
        raise UserError(f"--protocol: no protocol file {protocol}")
    reference = machine_reference_ms()
    rows = [_one(name, args, protocol) for name in names]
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
        "protocol": rows[0]["protocol"],
        "protocol_file": str(protocol),
        "tier": args.tier,
        "trials_per_config": args.trials,
        "configs": rows,
        "projection": _projection(ray or rows[-1], args.nodes, rows[0]["protocol_trials"]),
    }


def _one(name: str, args: argparse.Namespace, protocol: Path) -> dict[str, Any]:
    from studyapp.runner.engines import InProcess, make_engine, run_sweep
    from studyapp.runner.session import enrol_virtual_participants, pending_trials
    from studyapp.study.folders import create_study
    from studyapp.study.schedule import schedule_rows

    engine_name, workers = CONFIGS[name]
    with tempfile.TemporaryDirectory(prefix="bench-dryrun-") as tmp:
        study = create_study(Path(tmp) / "study", protocol, args.seed, actor="bench")
        with study:
            enrol_virtual_participants(study, actor="bench")
            name_of, total = study.protocol.spec.name, len(schedule_rows(study))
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
        "protocol": name_of,
        "protocol_trials": total,  # its schedule's total: the trials a sweep of this protocol runs
        "engine": engine_name,
        "workers": workers,
        "trials": done,
        "errors": len(sweep.errors),
        "wall_s": wall,
        "engine_start_s": t_started - t0,
        "trials_per_hour": 3600.0 * done / wall if wall > 0 else 0.0,
        "task_wall_s_mean": busy / done if done else None,
        # the one driver's own time per task (paid one trial after the other, whatever the workers)
        "driver_s_per_task": sweep.driver_s / done if done else None,
        # what the wall clock spent beyond the tasks' own time on all workers, per task (spawning, idle workers)
        "overhead_per_task_s": (wall * workers - busy) / done if done else None,
    }


def _projection(r: dict[str, Any], nodes: int, trials: int) -> dict[str, Any]:
    """N machines like this one, each with the measured configuration's workers, one driver: a trial takes
    max((task + driver) / workers, driver) of wall clock (see the module's text); ``trials``: the protocol's."""
    task = r["task_wall_s_mean"] or 0.0
    driver = r.get("driver_s_per_task") or 0.0
    workers = r["workers"] * nodes
    per_task = max((task + driver) / workers, driver)
    # what the measured run spent beyond its trials at that pace (starting the engine and its workers, their
    # imports, the last trials' tail): paid once per sweep, not per trial
    mine = max((task + driver) / r["workers"], driver)
    start = max(r.get("wall_s", 0.0) - r.get("trials", 0) * mine, 0.0)
    return {
        "from": r["config"],
        "nodes": nodes,
        "workers": workers,
        "task_s": task,
        "driver_s_per_task": driver,
        "driver_bound": driver > 0 and driver >= (task + driver) / workers,
        "trials_per_hour": 3600.0 / per_task if per_task > 0 else None,
        "trials": trials,
        "trials_from": f"{r['protocol']}'s schedule",
        "start_s": start,
        "hours": (trials * per_task + start) / 3600.0 if per_task > 0 else None,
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
            f"driver {c['driver_s_per_task'] or 0:.2f} s/task, overhead {c['overhead_per_task_s'] or 0:.1f} s/task, "
            f"errors {c['errors']}"
        )
    p = r["projection"]
    if p["trials_per_hour"]:
        bound = " (bound by the one driver's time per trial)" if p["driver_bound"] else ""
        lines.append(
            f"  projection: {p['nodes']} such machines ({p['workers']} workers, from {p['from']}; task "
            f"{p['task_s']:.1f} s, the one driver's {p['driver_s_per_task']:.2f} s per trial, not divided by the "
            f"workers): {p['trials_per_hour']:.0f} trials/h{bound}; the {p['trials']} trials of "
            f"{p['trials_from']} ({r['protocol_file']}) in {p['hours']:.2f} h, with the measured run's "
            f"{p['start_s']:.0f} s of start and tail once"
        )
    return "\n".join(lines)
