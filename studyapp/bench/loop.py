"""`studyapp bench loop`: one simulated trial through the real runner, controller, adaptation and recorder,
paced by the wall clock, and the rates, latencies and deadline misses it achieved.

The policy is the method's bundled checkpoint when there is one. Without one, a freshly initialised network of
the method's registered architecture is evaluated at every chunk (its latency is the real one) while the targets
actually sent come from the simulator's scripted expert, so the trial runs its full length instead of ending in a
protective stop after the first random chunk. The output says which was used; in the second case the trial's
outcome is the expert's and is never reported as the method's.
"""

from __future__ import annotations

import argparse
import os
import platform
import tempfile
from pathlib import Path
from typing import Any

STATIC_PROTOCOL = Path(__file__).resolve().parents[2] / "protocols" / "examples" / "sim_static_eval.toml"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--tier", choices=["fast", "cloth"], default="fast")
    parser.add_argument(
        "--backend",
        choices=["sim", "real", "replay"],
        default="sim",
        help="sim (default), real (the rig of the lab settings: the robot moves, with no participant), or "
        "replay (the camera side from --recording)",
    )
    parser.add_argument("--recording", type=Path, default=None, metavar="FILE", help="with --backend replay")
    parser.add_argument("--method", default="ours", help="method key (default ours: policy + TA)")
    parser.add_argument("--pacing", choices=["realtime", "lockstep"], default="realtime")
    parser.add_argument(
        "--threads",
        type=int,
        default=1,
        help="torch CPU threads (default 1, as the runner's network process)",
    )
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument(
        "--handover",
        choices=["bridge", "early", "hold"],
        default="bridge",
        help="how a chunk hands over to the next in real time: bridge (default: ask when T_a actions have run, "
        "keep commanding the chunk's next predicted actions meanwhile), early (ask early by the measured "
        "inference latency), hold (ask when T_a actions have run, hold meanwhile)",
    )
    parser.add_argument(
        "--inference",
        choices=["process", "thread", "both"],
        default="both",
        help="where the network runs in realtime pacing (default both: thread as the baseline, then process)",
    )


def _loaded(method: str, study_dir: Path, isolate: bool = False):  # -> LoadedMethod, weights description
    from studyapp.runner.executor import LoadedMethod, PreflightError
    from studyapp.runner.methods import PolicyAdapter, make_loader

    try:
        return make_loader(study_dir, isolate=isolate)(method), "bundled checkpoint"
    except PreflightError:
        pass
    import dataclasses

    from hardware.sim.camera import CropBox
    from policies.methods import method_config
    from studyapp.bench.policy import fresh_policy

    config = method_config(method)
    policy = fresh_policy(config.weights_of, "cpu", "cpu", config.num_points)
    crop = CropBox()  # the simulated camera's crop box, as the demonstrations will be recorded with
    policy.preprocess = dataclasses.replace(
        policy.preprocess, crop_min_m=tuple(crop.min_base), crop_max_m=tuple(crop.max_base)
    )
    loaded = LoadedMethod(
        policy=PolicyAdapter(policy),
        use_adaptation=config.adaptation,
        checkpoint_sha256=None,
        needs_image=config.modality == "image",
        prediction_horizon=config.horizon,
        execution_horizon=min(config.n_action_steps, config.horizon),
    )
    return loaded, "freshly initialised weights (timing only; no checkpoint bundled yet)"


class _TimedExpert:
    """Timing harness only: runs the network for its latency, sends the scripted expert's target."""

    def __init__(self, network, backend) -> None:
        from hardware.sim.expert import ScriptedExpert

        self.network, self.backend, self.expert = network, backend, ScriptedExpert()

    def reset(self, seed: int | None = None) -> None:
        self.network.reset(seed)
        self.expert.reset()

    def predict_poses(self, points_base, T_base_tcp, image=None, history=None):
        import numpy as np

        poses = self.network.predict_poses(points_base, T_base_tcp, image, history=history)
        world = self.backend.world
        target = self.expert.act(world.robot.get_state(), world.participant.landmarks())
        return np.stack([target] * len(poses))


def machine_reference_ms(repeats: int = 7) -> float:
    """The median time of one fixed computation (robust_laplacian on 1024 seeded points; docs/SPEC.md's table: 17 ms),
    measured in this process beside the loop's figures: this machine's speed varies up to 3x from day to day,
    so a figure is read against this one."""
    import time

    import numpy as np
    import robust_laplacian

    points = np.random.default_rng(0).normal(size=(1024, 3))
    times = []
    for _ in range(repeats):
        t = time.perf_counter_ns()
        robust_laplacian.point_cloud_laplacian(points)
        times.append((time.perf_counter_ns() - t) / 1e6)
    return float(np.median(times))


class CpuMeter:
    """Where the CPU goes during one trial: each process's CPU time (user + system, psutil) per second of the
    trial's wall time, from its "trial_started" event to its "trial_finished" (so the children's start-up and
    the network's first load are not counted), and the control thread's own (``time.thread_time``: the events
    are emitted on it). The children are named by their pid: the network's process, the adaptation's, any
    other (multiprocessing's resource tracker) as "other"."""

    def __init__(self, network_pid: int | None) -> None:
        import psutil

        self._psutil = psutil
        self.network_pid = network_pid
        self.me = psutil.Process()
        self.start: tuple[int, float, dict[int, tuple[str, float]]] | None = None
        self.result: dict[str, Any] | None = None

    def _sample(self) -> tuple[int, float, dict[int, tuple[str, float]]]:
        import time

        procs: dict[int, tuple[str, float]] = {}
        for p in [self.me, *self.me.children(recursive=True)]:
            try:
                t = p.cpu_times()
                procs[p.pid] = (self._name(p), t.user + t.system)
            except self._psutil.Error:  # ended between the listing and the read
                continue
        return time.perf_counter_ns(), time.thread_time(), procs

    def _name(self, p: Any) -> str:
        if p.pid == self.me.pid:
            return "control process"
        if p.pid == self.network_pid:
            return "network process"
        try:
            line = " ".join(p.cmdline())
        except self._psutil.Error:
            line = ""
        return "other" if "resource_tracker" in line or "semaphore_tracker" in line else "adaptation process"

    def __call__(self, event: Any) -> None:
        if event.kind == "trial_started":
            self.start = self._sample()
        elif event.kind == "trial_finished" and self.start is not None:
            end = self._sample()
            wall_s = (end[0] - self.start[0]) / 1e9
            cores: dict[str, float] = {}
            for pid, (name, cpu) in end[2].items():
                before = self.start[2].get(pid, (name, 0.0))[1]  # a child born in the trial: all its time
                cores[name] = cores.get(name, 0.0) + (cpu - before) / wall_s
            cores["control thread"] = (end[1] - self.start[1]) / wall_s
            self.result = {
                "wall_s": wall_s,
                "cores": cores,
                "total_cores": sum(v for k, v in cores.items() if k != "control thread"),
            }


def run(args: argparse.Namespace) -> dict[str, Any]:
    modes = ["thread", "process"] if args.inference == "both" else [args.inference]
    reference = machine_reference_ms()
    runs = {mode: _one(args, isolate=mode == "process") for mode in modes}
    out = dict(runs[modes[-1]])
    out["inference_in"] = modes[-1]
    out["machine"]["reference_laplacian_1024_ms"] = reference
    if len(runs) > 1:
        out["baseline_thread"] = runs["thread"]
    return out


def _one(args: argparse.Namespace, *, isolate: bool) -> dict[str, Any]:
    import torch

    from studyapp.runner.executor import LoopSettings
    from studyapp.runner.registry import make_adapter_factory, make_backend
    from studyapp.runner.session import enrol_virtual_participants
    from studyapp.runner.trial import TrialRunner
    from studyapp.study.folders import create_study
    from studyapp.study.schedule import schedule_rows

    torch.set_num_threads(args.threads)
    with tempfile.TemporaryDirectory(prefix="bench-loop-") as tmp:
        # A static-arm scenario: the trial then runs until the sleeve is on (several seconds) instead of ending at
        # the first jam of a moving arm, so there are enough ticks to measure.
        study = create_study(Path(tmp) / "study", STATIC_PROTOCOL, args.seed, actor="bench")
        with study:
            enrol_virtual_participants(study, actor="bench")
            trial = next(r for r in schedule_rows(study, "P01") if r.method == args.method)
            isolate = isolate and args.pacing == "realtime"
            loaded, weights = _loaded(args.method, study.path, isolate=isolate)
            options = {"real": {"study": study}, "replay": {"recording": args.recording}}.get(
                args.backend, {}
            )
            backend = make_backend(args.backend, tier=args.tier, **options)
            adapters = make_adapter_factory(isolate=isolate)
            if loaded.checkpoint_sha256 is None:
                import dataclasses

                loaded = dataclasses.replace(loaded, policy=_TimedExpert(loaded.policy, backend))
                weights += "; targets from the scripted expert"
            network = getattr(getattr(loaded.policy, "network", loaded.policy), "_proc", None)
            cpu = CpuMeter(network.pid if network is not None else None)
            try:
                runner = TrialRunner(
                    study,
                    backend,
                    lambda m: loaded,
                    adapters,
                    settings=LoopSettings(pacing=args.pacing, handover=getattr(args, "handover", "bridge")),
                    on_event=cpu,
                    operator="bench",
                )
                res = runner.run_trial(trial.trial_id)
            finally:
                backend.close()
                for owner in (loaded.policy, adapters):
                    close = getattr(owner, "close", None)
                    if close is not None:
                        close()
    return _result(args, res, loaded, weights, isolate, cpu)


def _result(
    args: argparse.Namespace, res: Any, loaded: Any, weights: str, isolate: bool, cpu: CpuMeter
) -> dict[str, Any]:
    """One run's figures: the trial's loop statistics, what ran where, the targets and the CPU profile."""
    loop = res.loop
    return {
        "machine": {"platform": platform.platform(), "cpus": os.cpu_count(), "torch_threads": args.threads},
        "method": args.method,
        "weights": weights,
        "tier": args.tier,
        "backend": args.backend,
        "pacing": args.pacing,
        "inference_in": "process" if isolate else "thread",
        "handover": getattr(args, "handover", "bridge") if args.pacing == "realtime" else None,
        # the expert harness's outcome is the expert's, never the method's
        "dressing_ratio": res.dressing_ratio if weights == "bundled checkpoint" else None,
        "adaptation_in": ("a process" if isolate else "the control thread")
        if loaded.use_adaptation
        else None,
        "termination_reason": res.termination_reason,
        # actions at 15 Hz, a chunk every T_a = 4 actions, TA at every control tick in between
        "targets": {
            "action_rate_hz": 15.0,
            "chunk_rate_hz": 15.0 / 4,
            "adaptation_rate_hz_min": 50.0,
            "missed_deadlines_max": 0.01,
        },
        # cores used per second of the trial, by process (the control thread's share of its process beside)
        "cpu": cpu.result,
        # the control thread's tick parts as milliseconds of wall time per second of the trial
        "tick_parts_ms_per_s": {
            k: v["mean"] * loop["ticks"] / loop["wall_s"]
            for k, v in loop.get("tick_parts_ms", {}).items()
            if v.get("mean") is not None and loop.get("wall_s")
        },
        **loop,
    }


def _f(v: Any, fmt: str = ".1f") -> str:
    return "-" if v is None else format(v, fmt)


def format_text(r: dict[str, Any]) -> str:
    m = r["machine"]
    lines = [
        f"bench loop: one trial of {r['method']} on the {r.get('backend', 'sim')} backend ({r['tier']} tier in "
        f"simulation), {r['pacing']} pacing, weights: {r['weights']}",
        f"  machine: {m['platform']}, {m['cpus']} CPUs, torch threads {m['torch_threads']}; reference "
        f"(robust_laplacian, 1024 points) {_f(m.get('reference_laplacian_1024_ms'), '.1f')} ms (docs/SPEC.md: 17 ms)",
        "  every rate and latency below is by the wall clock (perf_counter_ns); [sim] by the simulator's clock",
    ]
    runs = [r["baseline_thread"], r] if "baseline_thread" in r else [r]
    for run in runs:
        sim = run.get("sim", {})
        lines += [
            f"  -- inference in a {run['inference_in']}: trial ended {run['termination_reason']} after "
            f"{_f(run['wall_s'])} s wall [sim {_f(sim.get('duration_s'))} s], {run['ticks']} control ticks, "
            f"dressing ratio {_f(run.get('dressing_ratio'), '.3f')}"
            + (f", chunk hand-over: {run['handover']}" if run.get("handover") else ""),
            f"  control rate               {_f(run['control_rate_hz'])} Hz   [sim {_f(sim.get('control_rate_hz'))}]; "
            f"tick period p50 {_f(run['tick_period_ms_p50'], '.2f')} ms  p95 {_f(run['tick_period_ms_p95'], '.2f')}"
            f"  max {_f(run['tick_period_ms_max'], '.2f')} ms",
            f"  fresh corrections          {_f(run.get('adaptation_rate_hz'))} Hz   (target >= 50)"
            + (f", computed in {run['adaptation_in']}" if run.get("adaptation_in") else ""),
            f"  chunk rate                 {_f(run['chunk_rate_hz'], '.2f')} Hz   (a chunk per T_a = 4 actions at "
            f"15 Hz: 3.75), {run['chunks']} chunks",
            f"  tick work      p50 {_f(run['tick_ms_p50'], '.2f')} ms  p95 {_f(run['tick_ms_p95'], '.2f')} ms  "
            f"p99 {_f(run['tick_ms_p99'], '.2f')} ms  (period {_f(run['deadline_period_ms'], '.2f')} ms)",
            f"  inference      p50 {_f(run['inference_ms_p50'], '.2f')} ms  p95 {_f(run['inference_ms_p95'], '.2f')} ms",
            f"  adaptation     p50 {_f(run['ta_ms_p50'], '.2f')} ms  p95 {_f(run['ta_ms_p95'], '.2f')} ms  "
            f"p99 {_f(run['ta_ms_p99'], '.2f')} ms; cloud to command p50 {_f(run['ta_age_ms_p50'], '.2f')} ms  "
            f"p95 {_f(run['ta_age_ms_p95'], '.2f')} ms",
            *(
                [
                    "  adaptation clouds: "
                    + ", ".join(f"{k} {v}" for k, v in run["adaptation_counts"].items())
                    + "   (clouds: new frames; handed: to the child; superseded: replaced while waiting; "
                    "dropped: computed for an older chunk)"
                ]
                if run.get("adaptation_counts")
                else []
            ),
            "  tick parts, mean ms: "
            + ", ".join(f"{k} {_f(v['mean'], '.2f')}" for k, v in run.get("tick_parts_ms", {}).items()),
            *(
                [
                    "  CPU, cores per second of the trial: "
                    + ", ".join(f"{k} {v:.2f}" for k, v in run["cpu"]["cores"].items())
                    + f"; all processes {run['cpu']['total_cores']:.2f} of {m['cpus']}"
                ]
                if run.get("cpu")
                else []
            ),
            *(
                [
                    "  control thread, ms per second of the trial: "
                    + ", ".join(f"{k} {v:.0f}" for k, v in run["tick_parts_ms_per_s"].items())
                ]
                if run.get("tick_parts_ms_per_s")
                else []
            ),
            f"  missed deadlines: {run['late_ticks']} late ticks ({_f(100 * (run['late_tick_fraction'] or 0), '.2f')} %), "
            f"{run['stale_commands']} stale commands ({_f(100 * run['stale_fraction'], '.2f')} %)   (target <= 1 %)",
        ]
    return "\n".join(lines)
