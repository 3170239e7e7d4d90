"""Running many trials: a participant's pending trials in schedule order, and simulated dry-runs of whole
protocols on a local process pool. Headless; the CLI shows progress from the events and results it gets back.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable, Collection, Iterator
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from protocols import vocabulary as V
from studyapp.runner.trial import (
    AttemptResult,
    LoopSettings,
    PreflightError,
    RunnerEvent,
    StopRequest,
    TrialRunner,
)
from studyapp.study import (
    StudyHandle,
    enrol,
    list_participants,
    open_study,
    recover_interrupted,
    schedule_rows,
)

BACKENDS: dict[str, str] = {
    # name -> "module:factory"; factory(tier=..., seed=...) -> TrialBackend
    "sim": "studyapp.runner.sim_backend:make_sim_backend",
}


def make_backend(name: str, **kwargs: Any):  # -> TrialBackend
    import importlib

    from studyapp.errors import UserError

    if name not in BACKENDS:
        raise UserError(f"--backend must be one of {', '.join(BACKENDS)}, got {name!r}")
    module, _, factory = BACKENDS[name].partition(":")
    return getattr(importlib.import_module(module), factory)(**kwargs)


def make_adapter_factory(*, isolate: bool = False):  # -> AdapterFactory
    """The trajectory adapter of each trial, its shoulder source from the backend. ``isolate`` (real time):
    one adaptation process for the session, restarted for every trial (studyapp.runner.isolated); close the
    factory when done."""
    from studyapp.runner.sim_backend import adapter_for_scenario

    return IsolatedAdapters() if isolate else adapter_for_scenario


class IsolatedAdapters:
    """An AdapterFactory whose adapters run in one child process (started on first use)."""

    def __init__(self, num_points: int | None = None) -> None:
        self._adapter = None
        self.num_points = num_points or LoopSettings().observation_points

    def __call__(self, scenario, backend):
        from studyapp.runner.isolated import ProcessAdapter

        if self._adapter is None:
            self._adapter = ProcessAdapter(num_points=self.num_points)
        return self._adapter.start_trial(backend.shoulder_estimate_base())

    def close(self) -> None:
        if self._adapter is not None:
            self._adapter.close()
            self._adapter = None


# ---------------------------------------------------------------------------------------------------------------


def enrol_virtual_participants(study: StudyHandle, *, actor: str = "dry-run") -> list[str]:
    """Fill every free slot with a virtual participant (body model from the slot or cycled by slot number)."""
    from hardware.sim.anthropometry import body_model

    taken = {p.slot for p in list_participants(study)}
    rows = schedule_rows(study)
    slots = sorted({r["participant_slot"] for r in rows} - taken)
    body_of_slot = {r["participant_slot"]: r["params"].get("body_model") for r in rows}
    out = []
    for slot in slots:
        name = body_of_slot.get(slot) or V.BODY_MODELS[(slot - 1) % len(V.BODY_MODELS)]
        bm = body_model(name)
        info = enrol(
            study,
            sex="f" if bm.sex == "female" else "m",
            height_cm=round(bm.height_m * 100, 1),
            arm_length_cm=round(bm.arm_length_m * 100, 1),
            simulated=True,
            actor=actor,
        )
        out.append(info.pseudonym)
    return out


def pending_trials(
    study: StudyHandle, participant: str | None = None, methods: Collection[str] | None = None
) -> list[int]:
    """Pending trials of enrolled, active participants in schedule order (of ``methods`` only, if given)."""
    return [
        r["trial_id"]
        for r in schedule_rows(study, participant)
        if r["status"] == "pending"
        and r["participant_id"] is not None
        and not r["withdrawn"]
        and (methods is None or r["method"] in methods)
    ]


@dataclass
class RunSummary:
    completed: list[AttemptResult] = field(default_factory=list)
    awaiting_outcome: list[AttemptResult] = field(default_factory=list)
    skipped: dict[int, str] = field(default_factory=dict)  # trial -> preflight reason
    errors: dict[int, str] = field(default_factory=dict)
    recovered: list[int] = field(default_factory=list)
    wall_s: float = 0.0

    def reasons(self) -> dict[str, int]:
        out: dict[str, int] = {}
        for r in self.completed + self.awaiting_outcome:
            out[r.termination_reason] = out.get(r.termination_reason, 0) + 1
        return out


def run_participant(
    study: StudyHandle,
    participant: str,
    *,
    backend_name: str = "sim",
    tier: str = "fast",
    settings: LoopSettings | None = None,
    on_event: Callable[[RunnerEvent], None] | None = None,
    stop: StopRequest | None = None,
    limit: int | None = None,
) -> RunSummary:
    """Run a participant's pending trials in schedule order, one after the other, in this process."""
    from studyapp.runner.methods import make_loader

    summary = RunSummary(recovered=recover_interrupted(study))
    t0 = time.perf_counter()
    backend = make_backend(backend_name, tier=tier)
    # Real time: the network runs in its own process (bench loop: 0.2 % stale actions vs 1.7 % in a thread).
    isolate = settings is not None and settings.pacing == "realtime"
    adapters = make_adapter_factory(isolate=isolate)
    runner = TrialRunner(
        study,
        backend,
        make_loader(study.path, isolate=isolate),
        adapters,
        settings=settings,
        on_event=on_event,
    )
    try:
        for trial in pending_trials(study, participant):
            if stop is not None and stop.is_set():
                break
            if limit is not None and len(summary.completed) + len(summary.awaiting_outcome) >= limit:
                break  # `limit` counts trials that ran; ones skipped at preflight stay pending and do not count
            try:
                res = runner.run_trial(trial, stop)
            except PreflightError as exc:
                summary.skipped[trial] = str(exc)
                continue
            (summary.completed if res.committed else summary.awaiting_outcome).append(res)
            if res.termination_reason == "operator_stop":
                break
    finally:
        backend.close()
        close = getattr(adapters, "close", None)
        if close is not None:
            close()
    summary.wall_s = time.perf_counter() - t0
    return summary


# ---------------------------------------------------------------------------------------------------------------
# Dry-runs on a process pool: each worker opens the study, builds its own simulator and loads its own policies.

_worker: dict[str, Any] = {}


def _watch_parent(parent_pid: int, poll_s: float = 1.0) -> None:
    """In a pool worker: exit as soon as the dry-run that spawned it is gone (killed, or its terminal closed),
    instead of lingering with the study open. An attempt in flight is left 'running' under its flock, so the
    next start marks it interrupted and keeps it, as for any killed runner."""
    import threading

    def watch() -> None:
        while True:
            time.sleep(poll_s)
            if os.getppid() != parent_pid:  # re-parented: the parent died
                os._exit(3)

    threading.Thread(target=watch, name="parent-watch", daemon=True).start()


def _init_worker(study_dir: str, tier: str, threads: int, parent_pid: int | None = None) -> None:
    if parent_pid is not None:
        _watch_parent(parent_pid)
    import torch

    torch.set_num_threads(threads)
    from studyapp.runner.methods import make_loader

    study = open_study(Path(study_dir))
    backend = make_backend("sim", tier=tier)
    _worker["runner"] = TrialRunner(
        study, backend, make_loader(study.path), make_adapter_factory(), operator="dry-run"
    )


def _run_in_worker(trial_id: int) -> tuple[int, str, Any]:
    try:
        return trial_id, "ok", _worker["runner"].run_trial(trial_id)
    except PreflightError as exc:
        return trial_id, "skipped", str(exc)
    except Exception as exc:  # one broken trial must not end a 252-trial dry-run; it is reported
        return trial_id, "error", f"{type(exc).__name__}: {exc}"


def dry_run(
    study: StudyHandle,
    *,
    workers: int = 1,
    limit: int | None = None,
    tier: str = "fast",
    methods: Collection[str] | None = None,
    progress: Callable[[int, int, int, str], None] | None = None,
) -> RunSummary:
    """Enrol virtual participants, then run every pending trial in simulation (at most `limit`; of `methods`
    only, if given: e.g. the trials of a method whose checkpoint was just replaced)."""
    if methods is not None:
        from studyapp.errors import UserError

        unknown = sorted(set(methods) - set(study.protocol.spec.methods))
        if unknown:
            raise UserError(
                f"--method: {', '.join(unknown)} not in this study's protocol "
                f"(its methods: {', '.join(study.protocol.spec.methods)})"
            )
    summary = RunSummary(recovered=recover_interrupted(study, actor="dry-run"))
    enrol_virtual_participants(study)
    trials = pending_trials(study, methods=methods)[:limit]
    t0 = time.perf_counter()
    threads = max(1, (os.cpu_count() or 1) // max(workers, 1))
    if workers <= 1:
        _init_worker(str(study.path), tier, threads)
        results: Iterator[tuple[int, str, Any]] = (_run_in_worker(t) for t in trials)
        try:
            _collect(results, summary, len(trials), progress)
        finally:
            _worker.pop("runner").backend.close()
    else:
        import multiprocessing as mp

        with ProcessPoolExecutor(
            max_workers=workers,
            mp_context=mp.get_context(
                "spawn"
            ),  # a fresh interpreter per worker: no forked pybullet/torch state
            initializer=_init_worker,
            initargs=(str(study.path), tier, threads, os.getpid()),
        ) as pool:
            futures = [pool.submit(_run_in_worker, t) for t in trials]
            _collect((f.result() for f in as_completed(futures)), summary, len(trials), progress)
    summary.wall_s = time.perf_counter() - t0
    return summary


def _collect(results, summary: RunSummary, total: int, progress) -> None:
    for n, (trial, kind, value) in enumerate(results, start=1):
        if kind == "ok":
            (summary.completed if value.committed else summary.awaiting_outcome).append(value)
        elif kind == "skipped":
            summary.skipped[trial] = value
        else:
            summary.errors[trial] = value
        if progress is not None:
            progress(n, total, trial, kind if kind != "ok" else value.termination_reason)
