"""The worker's side of a sweep: :func:`execute_job`, the one trial function of every engine (this process, a local
pool, a Ray task). A worker runs the attempt with its own simulator and policies and loads no store code
(studyapp/runner/engines.py is the driver, which alone writes the store).

Where the recording goes while the attempt runs:
- *in place* (``TrialJob.study_dir``: a worker on the driver's machine): straight into the study folder's
  ``recordings/aNNNNNN``, as a trial run in this process writes it, so whatever kills the worker, the attempt's
  partial recording is already where the study keeps it, and no scratch folder exists;
- *scratch* (a worker on another node): into ``studyapp-trial-<study>-aNNNNNN-<pid>-*`` under
  ``TrialJob.scratch_root`` (the node's temporary folder by default), handed back as bytes when the attempt
  ends (a failed one hands back its partial recording with its error) and removed. A worker killed outright
  leaves it: the driver collects it where it can reach it (:func:`collect_leftover`), and a later job on that
  node removes any left by a dead process after :data:`SCRATCH_GRACE_S` (a driver that can never reach it).
"""

from __future__ import annotations

import io
import os
import shutil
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
    # Write the recording in place, into this study folder (a worker on the driver's machine), or else:
    study_dir: str | None = None
    scratch_root: str | None = None  # where the scratch folder is made (default: the node's temp folder)
    scratch_tag: str = "study"  # names the study in the scratch folder's name (attempt ids are per study)


@dataclass(frozen=True, kw_only=True)
class JobResult:
    attempt_id: int
    execution: Execution | None  # None: the worker could not start it (preflight), see ``error``
    recording: bytes  # scratch: the recording folder as an uncompressed tar (chunks are compressed already);
    # b"" when it was written in place, or when there is none
    error: str | None
    worker_pid: int
    wall_s: float
    started: bool = False  # the attempt ran: with no execution, it failed mid-way (its recording is partial)


SCRATCH_PREFIX = "studyapp-trial-"
SCRATCH_GRACE_S = 600.0  # a dead worker's scratch is the driver's to collect for this long, then removed


def scratch_name(tag: str, attempt_id: int) -> str:
    """The start of an attempt's scratch folder's name (its worker's pid and a random part follow)."""
    return f"{SCRATCH_PREFIX}{tag}-a{attempt_id:06d}-"


def collect_leftover(root: Path, tag: str, attempt_id: int, target: Path) -> bool:
    """Bring home what a lost worker left in its scratch folder under ``root`` (reachable from here: the same
    node, or shared storage): its partial recording laid at ``target`` (unless one is there already), the
    scratch folder removed. Whether a recording was brought home."""
    brought = False
    for leftover in sorted(Path(root).glob(scratch_name(tag, attempt_id) + "*")):
        partial = leftover / target.relative_to(target.parent.parent)
        if partial.is_dir() and not target.exists():
            incoming = target.with_name(f".{target.name}.incoming")
            shutil.rmtree(incoming, ignore_errors=True)
            shutil.copytree(partial, incoming)
            os.replace(incoming, target)
            brought = True
        shutil.rmtree(leftover, ignore_errors=True)
    return brought


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def sweep_stale_scratch(root: Path, *, grace_s: float = SCRATCH_GRACE_S) -> list[Path]:
    """Remove scratch folders under ``root`` whose worker process is gone, once no driver collected them within
    ``grace_s``. Returns what was removed."""
    removed = []
    now = time.time()
    for folder in Path(root).glob(SCRATCH_PREFIX + "*"):
        try:
            pid = int(folder.name.rsplit("-", 2)[-2])
            old = now - folder.stat().st_mtime > grace_s
        except (ValueError, IndexError, OSError):
            continue
        if old and not _pid_alive(pid):
            shutil.rmtree(folder, ignore_errors=True)
            removed.append(folder)
    return removed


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

    def result(**kw) -> JobResult:
        kw.setdefault("recording", b"")
        kw.setdefault("error", None)
        return JobResult(
            attempt_id=job.attempt_id, worker_pid=os.getpid(), wall_s=time.perf_counter() - t0, **kw
        )

    try:
        loaded = ex.preflight(job.plan)
        controller = ex.prepare(job.plan, loaded)
    except PreflightError as exc:
        return result(execution=None, error=str(exc))
    if job.study_dir is not None:  # in place: a kill leaves the partial recording in the study already
        done = ex.execute(job.plan, loaded, controller, job.attempt_id, Path(job.study_dir), StopRequest())
        return result(execution=done, started=True)
    root = Path(job.scratch_root or tempfile.gettempdir())
    sweep_stale_scratch(root)
    scratch = Path(
        tempfile.mkdtemp(prefix=f"{scratch_name(job.scratch_tag, job.attempt_id)}{os.getpid()}-", dir=root)
    )
    try:
        try:
            done = ex.execute(job.plan, loaded, controller, job.attempt_id, scratch, StopRequest())
        except Exception as exc:  # the trial's own error mid-way: its partial recording goes home with it
            partial = scratch / f"recordings/a{job.attempt_id:06d}"
            return result(
                execution=None,
                started=True,
                error=f"{type(exc).__name__}: {exc}",
                recording=_pack(partial) if partial.is_dir() else b"",
            )
        return result(execution=done, started=True, recording=_pack(scratch / done.end.recording_path))
    finally:
        shutil.rmtree(scratch, ignore_errors=True)


def _pack(folder: Path) -> bytes:
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w") as tar:
        tar.add(folder, arcname=".")
    return buf.getvalue()
