"""The worker's side of a sweep: :func:`execute_job`, the one trial function of every engine (this process, a local
pool, a Ray task). A worker runs the attempt with its own simulator and policies, writes the recording into a
scratch folder and hands it back as bytes, so nothing but the driver needs the study folder; it loads no store
code (studyapp/runner/engines.py is the driver, which alone writes the study).
"""

from __future__ import annotations

import io
import os
import tarfile
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

from studyapp.runner.executor import (
    Execution,
    LoopSettings,
    PreflightError,
    StopRequest,
    TrialExecutor,
    TrialPlan,
)


@dataclass(frozen=True, kw_only=True)
class TrialJob:
    """One attempt for a worker: everything it needs, nothing that needs the study folder."""

    plan: TrialPlan
    attempt_id: int
    protocol_text: str
    protocol_source: str
    tier: str
    pacing: str
    checkpoints: dict[str, str]  # method -> checkpoint path (resolved by the driver; same install or shared)
    threads: int = 1


@dataclass(frozen=True, kw_only=True)
class JobResult:
    attempt_id: int
    execution: Execution | None  # None: the worker could not start it (preflight), see ``error``
    recording: bytes  # the recording folder as an uncompressed tar (its chunks are compressed already)
    error: str | None
    worker_pid: int
    wall_s: float


# ---------------------------------------------------------------------------------------------------------------
# The worker's side: one TrialExecutor per (tier, pacing, protocol) kept for the worker's life, so a worker loads
# its simulator and policies once.

_executors: dict[tuple[str, str, str], TrialExecutor] = {}


def _executor(job: TrialJob) -> TrialExecutor:
    key = (job.tier, job.pacing, job.protocol_text)
    if key not in _executors:
        import torch

        from protocols.schema import parse_protocol
        from studyapp.runner.methods import make_loader
        from studyapp.runner.registry import make_adapter_factory, make_backend

        torch.set_num_threads(job.threads)
        isolate = job.pacing == "realtime"
        load = make_loader(None, isolate=isolate)
        paths = dict(job.checkpoints)
        _executors[key] = TrialExecutor(
            parse_protocol(job.protocol_text, source=job.protocol_source),
            make_backend("sim", tier=job.tier),
            lambda method: load(method, checkpoint=Path(paths[method]) if method in paths else None),
            make_adapter_factory(isolate=isolate),
            settings=LoopSettings(pacing=job.pacing),  # type: ignore[arg-type]
        )
    return _executors[key]


def execute_job(job: TrialJob) -> JobResult:
    """Run one attempt in this worker and hand back its end and its recording (the one trial function)."""
    t0 = time.perf_counter()
    ex = _executor(job)
    with tempfile.TemporaryDirectory(prefix="studyapp-trial-") as scratch:
        try:
            loaded = ex.preflight(job.plan)
            controller = ex.prepare(job.plan, loaded)
        except PreflightError as exc:
            return JobResult(
                attempt_id=job.attempt_id,
                execution=None,
                recording=b"",
                error=str(exc),
                worker_pid=os.getpid(),
                wall_s=time.perf_counter() - t0,
            )
        done = ex.execute(job.plan, loaded, controller, job.attempt_id, Path(scratch), StopRequest())
        return JobResult(
            attempt_id=job.attempt_id,
            execution=done,
            recording=_pack(Path(scratch) / done.end.recording_path),
            error=None,
            worker_pid=os.getpid(),
            wall_s=time.perf_counter() - t0,
        )


def _pack(folder: Path) -> bytes:
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w") as tar:
        tar.add(folder, arcname=".")
    return buf.getvalue()
