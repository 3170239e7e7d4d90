"""`studyapp bench motion`: the paper's Fig. 5 question on the simulator as it stands - per arm speed (0, 1, 2 rad/s)
and method, on the same N scenarios of the sim benchmark's design, the mean dressing ratio, insertion success,
completions and how the trials ended. Besides the protocol's methods, two privileged references: ``expert`` (the
scripted expert on the true arm state, re-planning every control tick: the feasibility ceiling) and
``expert_static_plan`` (the same expert planning on the arm as first seen: what ignoring the motion costs).

Every trial runs through the real runner (studyapp.runner.trial.TrialRunner: controller, adaptation, safety
supervisor, end rules, recorder) on the simulated backend, in lockstep. Each method gets its own throwaway study of
the sim_benchmark protocol with the same seed, so all see the same scenarios; the scenarios are the first N
conditions of each speed in the schedule. Each scenario's peak arm speeds at the hand and elbow are computed from
its motion, and a scenario whose hand outruns the robot's 1 m/s TCP limit is flagged: no robot within that limit
could follow the opening there, so its cell says how many such scenarios it holds.

With ``--workers N`` (a local pool) or ``--engine ray`` the trials run as tasks of a few scenarios of one method
each (:class:`MotionTask`, at most ``MAX_PER_TASK``), every task on its own throwaway study of the same protocol
and seed, so on the same scenarios; the rows are the same as one process's, in the same order (each trial
resets the simulator to its scenario and the policy's sampler to the condition's seed; lockstep pacing).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import shutil
import sys
import tempfile
import time
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from studyapp.study.schedule import ScheduleRow

PROTOCOL = Path(__file__).resolve().parents[2] / "protocols" / "builtin" / "sim_benchmark.toml"
EXPERTS = ("expert", "expert_static_plan")
DEFAULT_METHODS = ("expert", "expert_static_plan", "ours", "ours_no_ta", "dp3", "dp3_ta")
SPEEDS_RAD_S = (0.0, 1.0, 2.0)
TCP_LIMIT_MPS = 1.0  # the UR10e's TCP speed limit (hardware.sim.world.RobotConfig)
# A task's scenarios at most: a task pays its own study and the method's load (about 6 s on a 2-core machine),
# a trial 20-40 s; ten keep that near 2 % while a sweep still splits into enough tasks to keep the workers busy.
MAX_PER_TASK = 10
# The seed whose scenarios chose TA's bound and trust gate (the sweep recorded in sim_benchmark.toml); an
# evaluation runs on other scenarios (bench motion's default seed 1, a study's own seed).
TUNING_SEED = 101


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--trials", type=int, default=20, help="scenarios per speed (default 20)")
    parser.add_argument("--tier", choices=["fast", "cloth"], default="fast")
    parser.add_argument(
        "--skip",
        type=int,
        default=0,
        help="leave out the first SKIP scenarios of each speed (extend a sweep)",
    )
    parser.add_argument(
        "--seed",
        type=int,
        default=1,
        help="the throwaway studies' seed, which draws the scenarios (default 1); tune on a seed kept apart "
        f"from the evaluation's (the TA sweep used {TUNING_SEED})",
    )
    parser.add_argument(
        "--rho", type=float, default=None, help="TA's bound on one correction (default: the protocol's)"
    )
    parser.add_argument(
        "--max-region-speed",
        type=float,
        default=None,
        help="TA's trust gate, m/s: a faster region is not trusted (0: off; default: the protocol's)",
    )
    parser.add_argument(
        "--speed-slack", type=float, default=None, help="the trust gate's slack, m (default: the protocol's)"
    )
    parser.add_argument(
        "--methods",
        nargs="+",
        default=list(DEFAULT_METHODS),
        help=f"methods (default: {' '.join(DEFAULT_METHODS)}); any of the protocol's and {', '.join(EXPERTS)}",
    )
    parser.add_argument(
        "--speeds", nargs="+", type=float, default=list(SPEEDS_RAD_S), help="joint speeds, rad/s"
    )
    parser.add_argument(
        "--motion-delay-s", type=float, default=0.0, help="the arm starts this long after insertion"
    )
    parser.add_argument(
        "--motion-onset-s",
        type=float,
        default=None,
        help="start the motion at this simulated time, inserted or not (default: at insertion)",
    )
    parser.add_argument(
        "--checkpoints",
        type=Path,
        default=None,
        metavar="DIR",
        help="run these checkpoints (DIR/<method>.pt, as bundled) where DIR has one, the bundled ones elsewhere: "
        "compare a retrained method with the bundle on the same scenarios",
    )
    parser.add_argument("--progress", action="store_true", help="one line per trial on stderr")
    parser.add_argument(
        "--engine",
        choices=["local", "ray"],
        default="local",
        help="where the trials run, as dryrun's: local worker processes (default) or Ray tasks (--address, or "
        "a local Ray instance of --workers CPUs); one worker: this process, no spawn",
    )
    parser.add_argument(
        "--workers", type=int, default=1, metavar="N", help="worker processes or Ray CPUs (default 1)"
    )
    parser.add_argument(
        "--address", default=None, metavar="ADDR", help="a Ray cluster's address (with --engine ray)"
    )
    parser.add_argument(
        "--figure",
        type=Path,
        default=None,
        metavar="PNG",
        help="also draw Fig. 5 (the report's figure) of the methods run, to this file",
    )


class _NoNetwork:
    """The expert's stand-in network: one action, the pose it is at (the expert replaces it)."""

    def reset(self, seed: int | None = None) -> None:
        pass

    def predict_poses(self, points_base, T_base_tcp, image=None, history=None):
        return T_base_tcp[None].copy()  # (1, 4, 4)


def _expert_loader(method: str, backend):
    """The scripted expert as the runner's policy: one action per chunk, so it re-plans every control tick."""
    from hardware.sim.expert import ExpertConfig, ScriptedExpert
    from studyapp.bench.loop import _TimedExpert
    from studyapp.runner.executor import LoadedMethod

    policy = _TimedExpert(_NoNetwork(), backend)
    policy.expert = ScriptedExpert(ExpertConfig(static_plan=method == "expert_static_plan"))
    loaded = LoadedMethod(
        policy=policy,
        use_adaptation=False,
        checkpoint_sha256=None,
        prediction_horizon=1,
        execution_horizon=1,
    )
    return lambda _m: loaded


def scenario_rows(
    study, trials: int, speeds: list[float], method: str, skip: int = 0
) -> list[tuple[int, ScheduleRow]]:
    """``trials`` conditions of each speed after the first ``skip``, as the rows of ``method``'s trials: taken
    in turn from each body model (each body's own in schedule order), so that a few trials already span the
    bodies (the schedule lists one virtual participant, one body, at a time). Each comes as ``(scenario,
    row)``, ``scenario`` its place in its speed's sequence, counting the skipped ones: the same condition has the same number in every
    run of the seed, whatever its speeds, methods or ``skip``, so that runs extending a sweep merge."""
    from studyapp.study.schedule import schedule_rows

    rows = schedule_rows(study)
    out: list[tuple[int, ScheduleRow]] = []
    for speed in speeds:
        by_body: dict[str, list[ScheduleRow]] = {}
        seen: set[tuple[int, int]] = set()
        for r in rows:
            if float(r.params.get("speed_rad_s", -1.0)) != float(speed) or r.method != method:
                continue
            key = (r.participant_slot, r.block)
            if key not in seen:
                seen.add(key)
                by_body.setdefault(str(r.params.get("body_model")), []).append(r)
        queues = list(by_body.values())
        turns = [q[i] for i in range(max(map(len, queues), default=0)) for q in queues if i < len(q)]
        out.extend((skip + j, r) for j, r in enumerate(turns[skip : skip + trials]))
    return out


def _recording_figures(study, attempt_id: int) -> dict[str, Any]:
    from studyapp.store.models import Attempt

    with study.read() as s:
        rel = s.get(Attempt, attempt_id).recording_path
    path = study.path / rel
    summary = json.loads((path / "summary.json").read_text()) if (path / "summary.json").exists() else {}
    meta = json.loads((path / "meta.json").read_text()) if (path / "meta.json").exists() else {}
    kinds: Counter[str] = Counter()
    t_motion = None
    events = path / "events.jsonl"
    if events.exists():
        for line in events.read_text(encoding="utf-8").splitlines():
            try:
                ev = json.loads(line)
            except json.JSONDecodeError:
                break
            if ev.get("kind") == "invalid_contact":
                kinds[str(ev.get("contact"))] += 1
            if ev.get("kind") == "phase" and ev.get("phase") == "motion" and t_motion is None:
                t_motion = float(ev["t_s"])
    return {
        "checkpoint_sha256": meta.get("checkpoint_sha256"),
        "invalid_contacts": int(summary.get("invalid_contacts", 0)),
        "contact_kinds": dict(kinds),
        **_registration_counts(path, t_motion),
    }


def _registration_counts(path: Path, t_motion_s: float | None) -> dict[str, int]:
    """TA's registrations in the recording's adaptation stream (fresh and held corrections; a held one was not
    trusted), in all and in the motion phase: the share of the simulator's own frames the trust gates reject."""
    import numpy as np

    cols: dict[str, list[np.ndarray]] = {}
    for chunk in sorted((path / "adaptation").glob("*.npz")):
        with np.load(chunk) as c:
            if "trusted" in c and "t_s" in c:
                n = c["t_s"].size
                for k, default in (("t_s", 0.0), ("trusted", True), ("lambda_", 1.0), ("converged", True),
                                   ("fitness", 1.0), ("rmse_m", 0.0), ("roi_size", 1 << 30)):  # fmt: skip
                    cols.setdefault(k, []).append(c[k].ravel() if k in c else np.full(n, default))
    keys = ("registrations", "untrusted", "registrations_motion", "untrusted_motion", "bounded_motion")
    if not cols:
        return {**dict.fromkeys(keys, 0), "untrusted_motion_by": {}}
    a = {k: np.concatenate(v) for k, v in cols.items()}
    ok = a["trusted"].astype(bool)
    moving = a["t_s"] >= t_motion_s if t_motion_s is not None else np.zeros_like(ok)
    # bounded: the correction was cut short by rho (lambda < 1; a held correction is bounded as well)
    bounded = moving & (a["lambda_"] < 1.0 - 1e-9)
    counts = (ok.size, (~ok).sum(), moving.sum(), (~ok & moving).sum(), bounded.sum())
    out: dict[str, Any] = {k: int(v) for k, v in zip(keys, counts, strict=True)}
    out["untrusted_motion_by"] = _untrusted_by(a, ~ok & moving)
    return out


# What rejected an untrusted registration, in the order policies.adaptation checks (see _untrusted_by).
UNTRUSTED_CAUSES = ("too_few_points", "not_converged", "few_inliers", "rmse", "other")


def _untrusted_by(a: dict[str, Any], rows) -> dict[str, int]:
    """Which check rejected each untrusted registration, in the order policies.adaptation checks them (the
    recording keeps the figures, not the reason's text): a region too small to register (GICP never ran, and
    the recording reads it as not converged), GICP's convergence, the inlier fraction, the RMS residual, then the
    rest (implausible motion, the region-speed gate)."""
    import numpy as np

    from policies.adaptation import RegistrationConfig

    cfg = RegistrationConfig()
    left = rows.copy()
    out = {}
    for name, failed in zip(
        UNTRUSTED_CAUSES,
        (
            a["roi_size"] < cfg.min_points,
            ~a["converged"].astype(bool),
            a["fitness"] < cfg.min_inlier_fraction,
            ~(a["rmse_m"] <= cfg.max_rmse_m),
            np.ones_like(left),
        ),
        strict=True,
    ):
        out[name] = int((left & failed).sum())
        left &= ~failed
    return out


def run_method(
    method: str, args: argparse.Namespace, log, only: set[tuple[float, int]] | None = None
) -> list[dict[str, Any]]:
    """One method's trials on its own throwaway study; a row per trial. ``only``: just these (speed, scenario)
    of the ones ``args`` asks for (a task's share of a sweep)."""
    from hardware.sim.motions import peak_speeds
    from studyapp.runner.executor import LoopSettings
    from studyapp.runner.methods import make_loader
    from studyapp.runner.registry import make_adapter_factory
    from studyapp.runner.session import enrol_virtual_participants
    from studyapp.runner.sim_backend import SimBackend
    from studyapp.runner.trial import TrialRunner
    from studyapp.study.folders import create_study

    out = []
    with tempfile.TemporaryDirectory(prefix="bench-motion-") as tmp:
        protocol = protocol_with_adaptation(PROTOCOL, adaptation_overrides(args), Path(tmp))
        study = create_study(Path(tmp) / "study", protocol, args.seed, actor="bench")
        with study:
            protocol_methods = list(study.protocol.spec.methods)
            own = getattr(args, "checkpoints", None)
            if own is not None:  # a study's own checkpoints/ take precedence over the bundled ones
                (study.path / "checkpoints").mkdir(exist_ok=True)
                for f in own.glob("*.pt"):
                    shutil.copy2(f, study.path / "checkpoints" / f.name)
            enrol_virtual_participants(study, actor="bench")
            rows = scenario_rows(
                study,
                args.trials,
                args.speeds,
                protocol_methods[0] if method in EXPERTS else method,
                skip=getattr(args, "skip", 0),
            )
            if only is not None:
                rows = [(n, r) for n, r in rows if (float(r.params["speed_rad_s"]), n) in only]
            backend = SimBackend(
                args.tier, motion_delay_s=args.motion_delay_s, motion_onset_s=args.motion_onset_s
            )
            adapters = make_adapter_factory(isolate=False)
            loader = _expert_loader(method, backend) if method in EXPERTS else make_loader(study.path)
            runner = TrialRunner(
                study, backend, loader, adapters, settings=LoopSettings(pacing="lockstep"), operator="bench"
            )
            try:
                for scenario, row in rows:
                    t0 = time.perf_counter()
                    res = runner.run_trial(row.trial_id)
                    speeds = peak_speeds(backend.world.participant.motion)
                    fig = _recording_figures(study, res.attempt_id)
                    out.append(
                        {
                            "method": method,
                            "speed_rad_s": float(row.params["speed_rad_s"]),
                            "scenario": scenario,
                            "motion": row.motion,
                            "garment": row.garment,
                            "body_model": row.params.get("body_model"),
                            "termination_reason": res.termination_reason,
                            "dressing_ratio": float(res.dressing_ratio or 0.0),
                            "insertion_success": bool(res.insertion_success),
                            "garment_dislodged": backend.garment_dislodged_s() is not None,
                            "peak_hand_mps": speeds["hand_mps"],
                            "peak_elbow_mps": speeds["elbow_mps"],
                            "beyond_robot": speeds["hand_mps"] > TCP_LIMIT_MPS,
                            "wall_s": time.perf_counter() - t0,
                            **fig,
                        }
                    )
                    log(out[-1])
            finally:
                backend.close()
                for owner in (adapters, loader):
                    close = getattr(owner, "close", None)
                    if close is not None:
                        close()
    return out


# The arguments a task's trials depend on (the rest only shape the driver's output).
TASK_ARGS = ("trials", "tier", "skip", "seed", "rho", "max_region_speed", "speed_slack", "speeds",
             "motion_delay_s", "motion_onset_s", "checkpoints")  # fmt: skip


@dataclass(frozen=True)
class MotionTask:
    """A few scenarios of one method, run by a worker on its own throwaway study (:func:`run_task`)."""

    method: str
    settings: dict[str, Any]  # TASK_ARGS of the command line (plain values: it is pickled)
    scenarios: tuple[tuple[float, int], ...]  # (speed, scenario) of the sweep's numbering
    threads: int | None = None  # the worker's torch threads (the machine's cores shared among the workers)


def run_task(task: MotionTask) -> list[dict[str, Any]]:
    """A worker's side: the task's trials, a row each (the function every engine runs for bench motion)."""
    if task.threads:
        import torch

        torch.set_num_threads(task.threads)
    args = argparse.Namespace(**task.settings)
    return run_method(task.method, args, lambda _row: None, only=set(task.scenarios))


def make_tasks(args: argparse.Namespace, workers: int) -> list[MotionTask]:
    """Each method's scenarios in tasks of at most MAX_PER_TASK, fewer where the sweep is small, so that every
    worker has about four tasks to run (a short tail); methods first, then speeds and scenarios."""
    settings = {k: getattr(args, k, None) for k in TASK_ARGS}
    settings["checkpoints"] = None if settings["checkpoints"] is None else Path(settings["checkpoints"])
    pairs = [(float(v), args.skip + j) for v in args.speeds for j in range(args.trials)]
    per = max(1, min(MAX_PER_TASK, math.ceil(len(pairs) * len(args.methods) / (4 * workers))))
    threads = max(1, (os.cpu_count() or 1) // workers)
    return [
        MotionTask(method, settings, tuple(pairs[i : i + per]), threads)
        for method in args.methods
        for i in range(0, len(pairs), per)
    ]


def run_on_engine(args: argparse.Namespace, log) -> tuple[list[dict[str, Any]], int]:
    """The sweep's tasks on ``--engine``/``--workers`` (a worker lost mid-task: its task runs once more); the rows
    in one process's order, and how many tasks ran."""
    from studyapp.errors import StateError
    from studyapp.runner.engines import MAX_TRIES, WorkerLost, make_engine

    engine = make_engine(args.engine, args.workers, getattr(args, "address", None))
    tasks = make_tasks(args, engine.workers)
    rows: list[dict[str, Any]] = []
    try:
        for key, task in enumerate(tasks):
            engine.submit_call(key, run_task, task)
        tries = dict.fromkeys(range(len(tasks)), 1)
        for key, value in engine.results():
            if isinstance(value, WorkerLost) and tries[key] < MAX_TRIES:
                tries[key] += 1
                engine.submit_call(key, run_task, tasks[key])
                continue
            if isinstance(value, WorkerLost):
                raise StateError(f"bench motion: a worker was lost twice running {tasks[key]}: {value}")
            if isinstance(value, BaseException):
                raise value
            for row in value:
                log(row)
            rows += value
    finally:
        engine.close()
    order = {m: i for i, m in enumerate(args.methods)}
    speeds = {float(v): i for i, v in enumerate(args.speeds)}
    rows.sort(key=lambda t: (order[t["method"]], speeds[t["speed_rad_s"]], t["scenario"]))
    return rows, len(tasks)


def adaptation_overrides(args: argparse.Namespace) -> dict[str, float]:
    """The TA settings the command line sets (AdapterConfig field names), over the protocol's."""
    given = {
        "rho": getattr(args, "rho", None),
        "max_region_speed_m_s": getattr(args, "max_region_speed", None),
        "speed_slack_m": getattr(args, "speed_slack", None),
    }
    return {k: float(v) for k, v in given.items() if v is not None}


def protocol_with_adaptation(protocol: Path, overrides: dict[str, float], folder: Path) -> Path:
    """The protocol itself, or a copy in ``folder`` whose [control.adaptation] also sets ``overrides``: the
    throwaway study then records what its trials ran, and the runner configures TA from it as in any study."""
    if not overrides:
        return protocol
    import tomllib

    from protocols.schema import parse_protocol

    text = protocol.read_text(encoding="utf-8")
    table = tomllib.loads(text).get("control", {}).get("adaptation", {})
    if table:  # a table cannot be given twice: drop the file's own, its keys are carried over below
        start = re.search(r"^\[control\.adaptation\]", text, re.MULTILINE).start()
        nxt = re.search(r"^\[", text[start + 1 :], re.MULTILINE)
        text = text[:start] + ("" if nxt is None else text[start + 1 + nxt.start() :])
    merged = {**table, **overrides, "chosen_by": "bench motion --rho/--max-region-speed/--speed-slack"}
    lines = [f"{k} = {json.dumps(v)}" for k, v in merged.items()]
    text = text.rstrip("\n") + "\n\n[control.adaptation]\n" + "\n".join(lines) + "\n"
    out = folder / protocol.name
    out.write_text(text, encoding="utf-8")
    parse_protocol(text, source=str(out))  # fails here, naming the key, rather than in the study
    return out


def cells(trials: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per (speed, method): the issue's figures, plus contacts, dislodged sleeves and flagged scenarios; how the
    trials ended as Fig. 5's table groups the ends (analysis.stats.END_CLASSES: a protective stop is a failure
    scored at the ratio it reached); TA's registrations in motion, the trusted share and what rejected the rest."""
    from analysis.stats import end_counts

    groups: dict[tuple[float, str], list[dict[str, Any]]] = {}
    for t in trials:
        groups.setdefault((t["speed_rad_s"], t["method"]), []).append(t)
    out = []
    for (speed, method), ts in groups.items():
        n = len(ts)
        followable = [t for t in ts if not t["beyond_robot"]]
        kinds: Counter[str] = Counter()
        for t in ts:
            kinds.update(t["contact_kinds"])
        out.append(
            {
                "speed_rad_s": speed,
                "method": method,
                "n": n,
                "mean_ratio": sum(t["dressing_ratio"] for t in ts) / n,
                "insertion_rate": sum(t["insertion_success"] for t in ts) / n,
                "completed": sum(t["termination_reason"] == "dressing_complete" for t in ts),
                "ends": dict(Counter(t["termination_reason"] for t in ts)),
                "end_classes": end_counts([t["termination_reason"] for t in ts]),
                "trials_with_invalid_contact": sum(t["invalid_contacts"] > 0 for t in ts),
                "invalid_contact_kinds": dict(kinds),
                "garment_dislodged": sum(t["garment_dislodged"] for t in ts),
                "beyond_robot": n - len(followable),
                "registrations_motion": sum(t.get("registrations_motion", 0) for t in ts),
                "untrusted_share_motion": _share(ts, "untrusted_motion", "registrations_motion"),
                "trusted_share_motion": _trusted(ts),
                "untrusted_share": _share(ts, "untrusted", "registrations"),
                "bounded_share_motion": _share(ts, "bounded_motion", "registrations_motion"),
                "untrusted_motion_by": dict(
                    sum((Counter(t.get("untrusted_motion_by", {})) for t in ts), Counter())
                ),
                "mean_ratio_followable": (
                    sum(t["dressing_ratio"] for t in followable) / len(followable) if followable else None
                ),
            }
        )
    return out


def paired(trials: list[dict[str, Any]], a: str, b: str) -> list[dict[str, Any]]:
    """Per speed: ``a`` - ``b`` in dressing ratio over the scenarios both ran (the same scenario index is the
    same condition for every method), through the report's own paired contrast (analysis.stats)."""
    import pandas as pd

    from analysis.stats import paired_differences

    rows = pd.DataFrame(trials, columns=["method", "speed_rad_s", "scenario", "dressing_ratio"])
    return paired_differences(rows, a, b, keys=("scenario",))


def draw_fig5(trials: list[dict[str, Any]], path: Path) -> Path:
    """Fig. 5 through the report's own figure (analysis.figures.fig5_sim_speed) from the policy methods' rows."""
    import pandas as pd

    from analysis.figures import fig5_sim_speed
    from protocols.vocabulary import METHODS

    rows = pd.DataFrame([t for t in trials if t["method"] in METHODS])
    if rows.empty:
        from studyapp.errors import UserError

        raise UserError(
            "--figure: Fig. 5 needs at least one of the protocol's methods (the experts are not drawn)"
        )
    methods = [m for m in METHODS if m in set(rows["method"])]
    fig = fig5_sim_speed(rows, methods=methods, labels=METHODS, title="Arm-motion speed (bench motion)")
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=150)
    return path


def _trusted(ts: list[dict[str, Any]]) -> float | None:
    untrusted = _share(ts, "untrusted_motion", "registrations_motion")
    return None if untrusted is None else 1.0 - untrusted


def _share(ts: list[dict[str, Any]], part: str, whole: str) -> float | None:
    total = sum(t.get(whole, 0) for t in ts)
    return sum(t.get(part, 0) for t in ts) / total if total else None


def pattern_speed_table(speeds: list[float], grid: int = 3) -> list[dict[str, Any]]:
    """Per benchmark pattern and speed: the peak hand and elbow speeds (m/s) over a grid of postures (``grid`` x
    ``grid`` over both 45 degree ranges) and the four body models, and the share of those a robot within the
    1 m/s TCP limit could not follow at the hand."""
    import numpy as np

    from hardware.sim.anthropometry import body_model
    from hardware.sim.arm_model import ELBOW_RANGE_RAD, SHOULDER_RANGE_RAD
    from hardware.sim.motions import MotionSpec, MotionTrajectory, peak_speeds
    from protocols.vocabulary import BODY_MODELS, SIM_PATTERNS

    postures = [
        np.array([qs, qe])
        for qs in np.linspace(*SHOULDER_RANGE_RAD, grid)
        for qe in np.linspace(*ELBOW_RANGE_RAD, grid)
    ]
    out = []
    for pattern in SIM_PATTERNS:
        for speed in speeds:
            if speed == 0.0:
                continue
            hand, elbow = [], []
            for name in BODY_MODELS:
                b = body_model(name)
                lengths = (b.upper_arm_length_m, b.forearm_length_m + b.hand_length_m)
                for q0 in postures:
                    traj = MotionTrajectory(
                        MotionSpec(pattern=pattern, speed_rad_s=speed), q0, b.arm_length_m, lengths
                    )
                    pk = peak_speeds(traj, duration_s=6.0, dt_s=0.01)
                    hand.append(pk["hand_mps"])
                    elbow.append(pk["elbow_mps"])
            out.append(
                {
                    "pattern": pattern,
                    "speed_rad_s": speed,
                    "peak_hand_mps_median": float(np.median(hand)),
                    "peak_hand_mps_max": float(np.max(hand)),
                    "peak_elbow_mps_max": float(np.max(elbow)),
                    "beyond_robot_share": float(np.mean(np.array(hand) > TCP_LIMIT_MPS)),
                    "beyond_robot": bool(np.median(hand) > TCP_LIMIT_MPS),
                }
            )
    return out


def run(args: argparse.Namespace) -> dict[str, Any]:
    from studyapp.errors import UserError

    if not 1 <= args.trials <= 70 - args.skip or args.skip < 0:
        raise UserError(
            f"--trials, --skip: expected 1 <= trials <= 70 - skip (the protocol's scenarios per speed), got "
            f"{args.trials} and {args.skip}"
        )
    bad = [s for s in args.speeds if s not in SPEEDS_RAD_S]
    if bad:
        raise UserError(f"--speeds: the protocol's speeds are {SPEEDS_RAD_S}, got {bad}")
    own = getattr(args, "checkpoints", None)
    if own is not None and not (own.is_dir() and any(own.glob("*.pt"))):
        raise UserError(f"--checkpoints: {own} is not a folder of checkpoints (<method>.pt)")
    workers = getattr(args, "workers", 1)
    engine = getattr(args, "engine", "local")
    if workers < 1:
        raise UserError(f"--workers must be at least 1, got {workers}")
    if getattr(args, "address", None) is not None and engine != "ray":
        raise UserError("--address names a Ray cluster; it goes with --engine ray")
    from protocols.schema import load_protocol

    protocol_methods = list(load_protocol(PROTOCOL).spec.methods)
    unknown = [m for m in args.methods if m not in EXPERTS and m not in protocol_methods]
    if unknown:
        raise UserError(
            f"--methods: {', '.join(map(repr, unknown))} neither {' nor '.join(EXPERTS)} nor one of the "
            f"protocol's ({', '.join(protocol_methods)})"
        )
    figure = getattr(args, "figure", None)
    if figure is not None and figure.suffix.lower() not in (".png", ".pdf", ".svg"):
        raise UserError(f"--figure: expected a .png, .pdf or .svg file, got {figure}")

    def log(t: dict[str, Any]) -> None:
        if args.progress:
            print(json.dumps(t), file=sys.stderr, flush=True)

    t0 = time.perf_counter()
    trials: list[dict[str, Any]] = []
    wall: dict[str, float] = {}
    serial = engine == "local" and workers == 1 and getattr(args, "address", None) is None
    if serial:  # one worker: this process, no spawn, each row logged as its trial ends
        tasks = len(args.methods)
        for method in args.methods:
            tm = time.perf_counter()
            trials += run_method(method, args, log)
            wall[method] = time.perf_counter() - tm
    else:
        trials, tasks = run_on_engine(args, log)
    from analysis.stats import SPEED_CONTRASTS  # the comparisons the paper's claim is about, as the report's

    result = {
        "tier": args.tier,
        "checkpoints": str(own) if own is not None else "bundled",
        "seed": args.seed,
        "trials_per_speed": args.trials,
        "motion_delay_s": args.motion_delay_s,
        "motion_onset_s": args.motion_onset_s,
        "adaptation_overrides": adaptation_overrides(args),
        "tcp_limit_mps": TCP_LIMIT_MPS,
        "cells": cells(trials),
        "paired": [row for a, b in SPEED_CONTRASTS for row in paired(trials, a, b)],
        "pattern_speeds": pattern_speed_table(list(args.speeds)),
        "trials": trials,
        "wall_s": time.perf_counter() - t0,
        "engine": "process" if serial else engine,
        "workers": workers,
        "tasks": tasks,
        "wall_s_per_method": wall,  # one process only (the engines run the methods side by side)
        "trial_s_per_method": {m: sum(t["wall_s"] for t in trials if t["method"] == m) for m in args.methods},
    }
    if figure is not None:
        result["figure"] = str(draw_fig5(trials, figure))
    return result


def _pct(share: float | None) -> str:
    return "-" if share is None else f"{100 * share:.0f} %"


def _where(r: dict[str, Any]) -> str:
    if r.get("engine", "process") == "process":
        return ""
    return f" ({r['engine']} engine, {r['workers']} workers, {r['tasks']} tasks)"


def format_text(r: dict[str, Any]) -> str:
    from analysis.stats import END_CLASSES

    short = {"step_cap": "cap", "dislodged": "off"}
    ends_head = " ".join(f"{short.get(k, k):>7}" for k in END_CLASSES)
    lines = [
        f"bench motion: {r['trials_per_speed']} scenarios per speed, tier {r['tier']}, seed {r['seed']}, "
        f"{r['wall_s']:.0f} s wall{_where(r)}; a scenario is flagged when the hand outruns the {r['tcp_limit_mps']} m/s "
        "TCP limit",
        f"  {'speed':>5} {'method':<20} {'n':>3} {'ratio':>6} {'insert':>6}  {ends_head}  {'touched':>7} "
        f"{'dislodged':>9} {'flagged':>7} {'trusted':>7}",
    ]
    if r.get("adaptation_overrides"):
        lines.insert(1, f"  TA set by the command line: {r['adaptation_overrides']}")
    if r.get("checkpoints", "bundled") != "bundled":
        lines.insert(1, f"  checkpoints from {r['checkpoints']} where it has one, bundled elsewhere")
    for c in sorted(r["cells"], key=lambda c: (c["speed_rad_s"], c["method"])):
        ends = " ".join(f"{c['end_classes'][k]:>7}" for k in END_CLASSES)
        lines.append(
            f"  {c['speed_rad_s']:>5.1f} {c['method']:<20} {c['n']:>3} {c['mean_ratio']:>6.3f} "
            f"{c['insertion_rate']:>6.2f}  {ends}  {c['trials_with_invalid_contact']:>7} "
            f"{c['garment_dislodged']:>9} {c['beyond_robot']:>7} {_pct(c.get('trusted_share_motion')):>7}"
        )
    lines += [
        "  ends: dressed; stop = the robot's protective stop (120 N tool force, 20 kg m/s joint momentum), a failure",
        "  scored at the ratio it reached; stall; cap = the step cap; contact = an invalid contact that ended it (the",
        "  benchmark counts contacts, 'touched', and goes on); off = the garment off the arm; other = a fault",
    ]
    ta = [c for c in r["cells"] if c.get("registrations_motion")]
    if ta:
        lines.append(
            "  TA's registrations in motion, trusted, and what rejected the others (in the adapter's order of checks; "
            "'other': the implausible-motion check or the region-speed gate, which the recording does not tell apart)"
        )
    for c in sorted(ta, key=lambda c: (c["speed_rad_s"], c["method"])):
        n, by = c["registrations_motion"], c.get("untrusted_motion_by", {})
        untrusted = sum(by.values())
        causes = ", ".join(
            f"{k} {by[k]:,} ({100 * by[k] / untrusted:.0f} %)" for k in UNTRUSTED_CAUSES if by.get(k)
        )
        lines.append(
            f"  {c['speed_rad_s']:>5.1f} {c['method']:<20} {_pct(c.get('trusted_share_motion')):>5} of {n:,} "
            f"trusted; untrusted {untrusted:,}{': ' + causes if causes else ''}"
        )
    for p in r.get("paired", []):
        lo, hi = p["ci95"]
        ci = "-" if lo is None else f"[{lo:+.3f}, {hi:+.3f}]"
        lines.append(
            f"  {p['speed_rad_s']:>5.1f} {p['a']} - {p['b']}: {p['mean_diff']:+.3f} (paired t 95 % CI {ci}, "
            f"n {p['n']}; better in {p['a_better']} / {p['b_better']})"
        )
    if r.get("figure"):
        lines.append(f"  Fig. 5: {r['figure']}")
    lines.append(
        "  peak speed at the hand (median / max over postures and bodies, m/s); * = median beyond the TCP limit"
    )
    for p in r.get("pattern_speeds", []):
        lines.append(
            f"  {p['pattern']:<14} {p['speed_rad_s']:>3.1f} rad/s  hand {p['peak_hand_mps_median']:.2f} / "
            f"{p['peak_hand_mps_max']:.2f}  elbow max {p['peak_elbow_mps_max']:.2f}  beyond the limit in "
            f"{100 * p['beyond_robot_share']:.0f} %{' *' if p['beyond_robot'] else ''}"
        )
    return "\n".join(lines)
