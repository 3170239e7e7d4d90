"""Where a sweep's trials run: this process, a local process pool (the default), or a Ray cluster.

The driver (:func:`run_sweep`) alone writes the study store. For each trial it checks that the method's
checkpoint loads (one that is missing or does not load leaves the trial pending, nothing written), opens the
attempt and holds its lock while a worker runs it, then checks the recording against its manifest and commits
the end. A worker runs :func:`studyapp.runner.worker.execute_job`, the one trial function of every engine,
which loads no store code. Workers on this machine (this process, the local pool, a local Ray instance) write
each recording in place, into the study folder; a Ray cluster's workers write a scratch folder and hand the
recording back, and the driver lays it into place. A worker lost mid-trial (killed, out of memory, its node
gone) costs only what it was running: the driver brings home what it can reach of the partial recording, marks
the attempt interrupted, keeps it, and runs the trial again as a new attempt (once).

Results do not depend on which worker ran what: each trial resets the simulator to its scenario and the
policy's sampler to the condition's seed, and lockstep pacing makes the world wait for the computation.
"""

from __future__ import annotations

import hashlib
import io
import os
import shutil
import tarfile
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from studyapp.errors import StateError
from studyapp.runner.executor import PreflightError
from studyapp.runner.trial import AttemptResult, commit_execution, plan_trial
from studyapp.runner.worker import JobResult, TrialJob, _executors, collect_leftover, execute_job
from studyapp.study.attempts import interrupt_attempt, open_attempt
from studyapp.study.handle import StudyHandle

ENGINES = ("local", "ray")
MAX_TRIES = 2  # a trial whose worker was lost is run once more; both attempts are kept


def _unpack(data: bytes, target: Path) -> None:
    """Lay a recording into the study folder: unpacked beside it, then renamed into place (all or nothing)."""
    incoming = target.with_name(f".{target.name}.incoming")
    shutil.rmtree(incoming, ignore_errors=True)
    incoming.mkdir(parents=True)
    with tarfile.open(fileobj=io.BytesIO(data), mode="r") as tar:
        tar.extractall(incoming, filter="data")
    os.replace(incoming, target)


# ---------------------------------------------------------------------------------------------------------------
# Engines: submit jobs, hand back results as they finish; a lost worker's job comes back as WorkerLost.


class WorkerLost(Exception):
    """The worker running a job died (killed, crashed, out of memory, its node gone)."""


class InProcess:
    """The jobs run one after the other in this process (one worker, nothing spawned)."""

    workers = 1
    in_place = True  # the recording is written straight into the study folder
    scratch_root: str | None = None

    def __init__(self) -> None:
        self._jobs: list[tuple[int, Callable[[Any], Any], Any]] = []

    def submit(self, job: TrialJob) -> None:
        self.submit_call(job.attempt_id, execute_job, job)

    def submit_call(self, key: int, fn: Callable[[Any], Any], arg: Any) -> None:
        """Any one-argument task (``fn`` importable by name), its value handed back under ``key``."""
        self._jobs.append((key, fn, arg))

    def results(self) -> Iterator[tuple[int, Any]]:
        while self._jobs:
            key, fn, arg = self._jobs.pop(0)
            try:
                yield key, fn(arg)
            except Exception as exc:  # the trial's own error, reported like a worker's
                yield key, exc

    def close(self) -> None:
        for ex in _executors.values():
            ex.backend.close()
        _executors.clear()


class LocalPool:
    """A pool of spawned local processes (a fresh interpreter each: no forked pybullet/torch state)."""

    in_place = True  # on this machine: each recording is written straight into the study folder
    scratch_root: str | None = None

    def __init__(self, workers: int) -> None:
        self.workers = workers
        self._pool = self._new_pool()
        self._futures: dict[Any, tuple[int, Any]] = {}  # future -> (attempt, the pool it was submitted to)

    def _new_pool(self):
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor

        return ProcessPoolExecutor(
            max_workers=self.workers,
            mp_context=mp.get_context("spawn"),
            initializer=_watch_parent,
            initargs=(os.getpid(),),
        )

    def submit(self, job: TrialJob) -> None:
        self.submit_call(job.attempt_id, execute_job, job)

    def submit_call(self, key: int, fn: Callable[[Any], Any], arg: Any) -> None:
        """Any one-argument task (``fn`` importable by name, ``arg`` picklable), handed back under ``key``."""
        self._futures[self._pool.submit(fn, arg)] = (key, self._pool)

    def results(self) -> Iterator[tuple[int, Any]]:
        """Each finished job's (attempt id, result or exception), as they finish, until none is in flight."""
        from concurrent.futures import FIRST_COMPLETED, wait
        from concurrent.futures.process import BrokenProcessPool

        while self._futures:
            done, _ = wait(list(self._futures), return_when=FIRST_COMPLETED)
            broken = False
            back: list[tuple[int, JobResult | BaseException]] = []
            for f in done:
                attempt, pool = self._futures.pop(f)
                value: JobResult | BaseException
                try:
                    value = f.result()
                except BrokenProcessPool as exc:
                    # A process pool cannot replace a dead worker: every job it had in flight is lost with it.
                    broken = broken or pool is self._pool  # (a job of a pool already replaced: just lost)
                    value = WorkerLost(f"a pool worker died ({exc})")
                except Exception as exc:  # the trial's own error, reported like the other engines'
                    value = exc
                back.append((attempt, value))
            if broken:  # a new pool before the driver hears of it: its retry is submitted to this one
                self._pool.shutdown(wait=False, cancel_futures=True)
                self._pool = self._new_pool()
            yield from back

    def close(self) -> None:
        self._pool.shutdown(wait=True, cancel_futures=True)


class RayEngine:
    """One Ray task per trial on a Ray cluster (``address``), or a local Ray instance of ``workers`` CPUs.

    A local instance is kept on the loopback interface. A task is never retried by Ray itself: the driver
    does that, so the lost attempt is recorded as interrupted and the retry is a new attempt. A local
    instance's workers write each recording in place (``in_place``); a cluster's write a scratch folder under
    ``scratch_root`` (their node's temporary folder by default) and hand the recording back."""

    def __init__(
        self,
        workers: int,
        address: str | None = None,
        *,
        in_place: bool | None = None,
        scratch_root: str | None = None,
    ) -> None:
        if address is None:
            _keep_local_ray_on_loopback()
        import ray

        self.ray = ray
        self._owns = not ray.is_initialized()
        if self._owns:
            kwargs: dict[str, Any] = {"include_dashboard": False, "log_to_driver": False}
            if address is None:
                kwargs["num_cpus"] = workers
            ray.init(address=address, **kwargs)
            if address is None:
                ip = ray.util.get_node_ip_address()
                if ip not in LOOPBACK:  # never serve this machine's trials to the network: refuse instead
                    ray.shutdown()
                    raise StateError(
                        f"the local Ray instance would listen on {ip}, not on the loopback interface; nothing "
                        "was run (start Ray yourself and pass --address to use a cluster)"
                    )
        self.workers = workers
        self.in_place = address is None if in_place is None else in_place
        self.scratch_root = scratch_root
        self._tasks: dict[Callable[[Any], Any], Any] = {}  # each function as a Ray task, made once
        self._refs: dict[Any, int] = {}

    def submit(self, job: TrialJob) -> None:
        self.submit_call(job.attempt_id, execute_job, job)

    def submit_call(self, key: int, fn: Callable[[Any], Any], arg: Any) -> None:
        """Any one-argument task (``fn`` importable on the workers), its value handed back under ``key``."""
        if fn not in self._tasks:
            self._tasks[fn] = self.ray.remote(num_cpus=1, max_retries=0)(fn)
        self._refs[self._tasks[fn].remote(arg)] = key

    def results(self) -> Iterator[tuple[int, Any]]:
        ray = self.ray
        while self._refs:
            done, _ = ray.wait(list(self._refs), num_returns=1)
            for ref in done:
                attempt = self._refs.pop(ref)
                try:
                    yield attempt, ray.get(ref)
                except (ray.exceptions.WorkerCrashedError, ray.exceptions.NodeDiedError) as exc:
                    yield attempt, WorkerLost(str(exc).splitlines()[0])
                except ray.exceptions.RayTaskError as exc:  # the trial function raised: its own error
                    yield attempt, exc.as_instanceof_cause()

    def close(self) -> None:
        if self._owns:
            self.ray.shutdown()


LOOPBACK = frozenset({"127.0.0.1", "::1", "localhost"})
RAY_CLUSTERS_ENV = "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"  # Ray's own switch; "0": a node on 127.0.0.1 only


def _keep_local_ray_on_loopback() -> None:
    """A local Ray instance whose processes listen on 127.0.0.1 only, however Ray was imported.

    Ray's switch is an environment variable read once, when ``ray`` is first imported (its
    ``ray_constants.ENABLE_RAY_CLUSTER``); set after that import it does nothing, and the instance's gcs_server,
    raylet and workers listen on every interface. So the variable is set (for the processes Ray starts, which
    read it at their own import) and, where Ray is loaded already, the constant it was read into as well. The
    node's address is checked after ``ray.init`` in any case (RayEngine)."""
    import sys

    os.environ[RAY_CLUSTERS_ENV] = "0"
    constants = sys.modules.get("ray._private.ray_constants")
    if constants is not None:
        constants.ENABLE_RAY_CLUSTER = False


def make_engine(name: str, workers: int, address: str | None = None) -> LocalPool | RayEngine:
    from studyapp.errors import UserError

    if name == "ray":
        return RayEngine(workers, address)
    if address is not None:
        raise UserError("--address names a Ray cluster; it goes with --engine ray")
    if name == "local":
        return LocalPool(workers)
    raise UserError(f"--engine must be one of {', '.join(ENGINES)}, got {name!r}")


def _watch_parent(parent_pid: int, poll_s: float = 1.0) -> None:
    """In a pool worker: exit as soon as the driver that spawned it is gone (killed, or its terminal closed),
    instead of lingering. The driver's attempt locks died with it, so the next start marks its attempts
    interrupted and keeps them, as for any killed runner."""
    import threading

    def watch() -> None:
        while True:
            time.sleep(poll_s)
            if os.getppid() != parent_pid:  # re-parented: the parent died
                os._exit(3)

    threading.Thread(target=watch, name="parent-watch", daemon=True).start()


# ---------------------------------------------------------------------------------------------------------------
# The driver


@dataclass
class SweepOutcome:
    """What happened to each trial of a sweep (the dry-run's RunSummary is filled from it)."""

    results: list[AttemptResult]
    skipped: dict[int, str]  # trial -> why it stayed pending (nothing written, or its attempt interrupted)
    errors: dict[int, str]
    elsewhere: dict[int, str]  # trial -> taken by another runner meanwhile ("completed on rig ...")
    interrupted: list[int]  # attempts whose worker was lost (kept, marked interrupted)
    task_wall_s: list[float]  # each finished job's own wall time in its worker (load + trial + packing)
    # the driver's own time (planning, the checkpoint checks, opening attempts, bringing recordings home,
    # verifying and committing): what the one driver pays per trial, one after the other, however many workers
    driver_s: float = 0.0


def run_sweep(
    study: StudyHandle,
    trials: list[int],
    *,
    engine: InProcess | LocalPool | RayEngine,
    tier: str = "fast",
    pacing: str = "lockstep",
    progress: Callable[[int, int, int, str], None] | None = None,
    actor: str = "dry-run",
) -> SweepOutcome:
    """Run ``trials`` on ``engine``, at most one per worker at a time, committing each as it finishes."""
    sweep = _Sweep(study, trials, engine=engine, tier=tier, pacing=pacing, progress=progress, actor=actor)
    return sweep.run()


class _Sweep:
    """One sweep's driver: the queue of trials, the attempts running on the engine and the tally."""

    def __init__(
        self,
        study: StudyHandle,
        trials: list[int],
        *,
        engine: InProcess | LocalPool | RayEngine,
        tier: str,
        pacing: str,
        progress: Callable[[int, int, int, str], None] | None,
        actor: str,
    ) -> None:
        self.study, self.trials, self.engine = study, trials, engine
        self.tier, self.pacing, self.progress, self.actor = tier, pacing, progress, actor
        self.out = SweepOutcome(
            results=[], skipped={}, errors={}, elsewhere={}, interrupted=[], task_wall_s=[]
        )
        self.threads = max(1, (os.cpu_count() or 1) // max(engine.workers, 1))
        self.queue = [(t, 1) for t in trials]
        self.running: dict[int, tuple[int, int, Any]] = {}  # attempt -> (trial, try, lock)
        self.finished = 0

    def run(self) -> SweepOutcome:
        study, engine, out = self.study, self.engine, self.out
        try:
            t0 = time.perf_counter()
            self.dispatch()
            out.driver_s += time.perf_counter() - t0
            # the wait (and an in-process engine's trial) is not the driver's time
            for attempt, value in engine.results():
                t0 = time.perf_counter()
                trial, tries, lock = self.running.pop(attempt)
                try:
                    _bring_home(study, attempt, value, engine)
                    _settle(study, trial, attempt, tries, value, self.queue, out, self.report, self.actor)
                finally:
                    lock.close()
                self.dispatch()
                out.driver_s += time.perf_counter() - t0
        finally:
            for _, _, lock in self.running.values():
                lock.close()
        return out

    def dispatch(self) -> None:
        """Open an attempt for each queued trial while a worker is free, and hand it to the engine; a trial that
        cannot run (no or a damaged checkpoint, another driver has it) is reported and nothing is written."""
        from studyapp.runner.methods import check_loads, resolve_checkpoint

        study, engine = self.study, self.engine
        while self.queue and len(self.running) < engine.workers:
            trial, tries = self.queue.pop(0)
            try:
                plan = plan_trial(study, trial)
                path = resolve_checkpoint(plan.method, study.path)  # missing: stays pending, nothing written
                check_loads(plan.method, path)  # damaged, another method's: likewise, before any attempt
            except PreflightError as exc:
                self.report(trial, skipped=str(exc))
                continue
            try:
                attempt, lock = open_attempt(
                    study, trial, backend="sim", tier=self.tier, simulated=True, actor=self.actor
                )
            except StateError as exc:  # another driver has it (several writing one PostgreSQL study)
                taken = _taken_elsewhere(study, trial)
                if taken:
                    self.report(trial, elsewhere=taken)
                else:
                    self.report(trial, skipped=str(exc))
                continue
            self.running[attempt] = (trial, tries, lock)
            engine.submit(
                TrialJob(
                    plan=plan,
                    attempt_id=attempt,
                    protocol_text=study.protocol.text,
                    protocol_source=f"{study.path.name}/protocol (frozen)",
                    tier=self.tier,
                    pacing=self.pacing,
                    checkpoints={plan.method: str(path)},
                    threads=self.threads,
                    study_dir=str(study.path.resolve()) if engine.in_place else None,
                    scratch_root=engine.scratch_root,
                    scratch_tag=scratch_tag(study),
                )
            )

    def report(
        self,
        trial: int,
        *,
        result: AttemptResult | None = None,
        skipped: str = "",
        error: str = "",
        elsewhere: str = "",
    ) -> None:
        """Count one trial as finished: its result, or why it was skipped, is elsewhere or failed."""
        out = self.out
        self.finished += 1
        if result is not None:
            out.results.append(result)
        elif elsewhere:
            out.elsewhere[trial] = elsewhere
        elif skipped:
            out.skipped[trial] = skipped
        else:
            out.errors[trial] = error
        if self.progress is not None:
            what = (
                result.termination_reason
                if result
                else ("elsewhere" if elsewhere else "skipped" if skipped else "error")
            )
            self.progress(self.finished, len(self.trials), trial, what)


def _taken_elsewhere(study: StudyHandle, trial: int) -> str | None:
    """What became of a trial another runner took since this sweep listed it ("completed on rig HOST:/folder"),
    or None when it is still pending (then it was refused for a reason of its own)."""
    from studyapp.store.models import Trial

    with study.read() as s:
        t = s.get(Trial, trial)
        if t is None or t.status == "pending" or not t.attempts:
            return None
        last = max(t.attempts, key=lambda a: a.number)
        where = f"rig {last.recording_rig}" if last.recording_rig else "another runner"
        return f"{t.status.replace('_', ' ')} on {where} (attempt {last.id})"


def scratch_tag(study: StudyHandle) -> str:
    """Names a study in its workers' scratch folders (attempt ids are only unique within a study)."""
    return hashlib.sha256(str(study.path.resolve()).encode()).hexdigest()[:10]


def scratch_roots(engine: Any) -> list[Path]:
    """Where this driver can look for what its workers left: the engine's scratch root, or this machine's
    temporary folder (a worker on this node, or one that shares it)."""
    import tempfile

    return [Path(engine.scratch_root or tempfile.gettempdir())]


def _bring_home(study: StudyHandle, attempt: int, value: Any, engine: Any) -> None:
    """Whatever the job's end, the attempt's recording (whole or partial) is laid into the study folder when it
    came back or can be reached, and the worker's scratch folder is gone: handed back bytes are unpacked; a lost
    or failed worker's scratch folder is collected where this machine reaches it. In place: already there."""
    target = study.path / f"recordings/a{attempt:06d}"
    if isinstance(value, JobResult) and value.recording:
        _unpack(value.recording, target)
        return
    if isinstance(value, JobResult) and value.execution is not None:
        return  # written in place
    if isinstance(value, BaseException):
        for root in scratch_roots(engine):
            collect_leftover(root, scratch_tag(study), attempt, target)


def _settle(study, trial, attempt, tries, value, queue, out, report, actor) -> None:
    """One job came back: commit it, or record why not (and queue the retry of a lost worker's trial)."""
    if isinstance(value, WorkerLost):
        interrupt_attempt(study, attempt, f"worker lost: {value}", actor=actor)
        out.interrupted.append(attempt)
        if tries < MAX_TRIES:
            queue.insert(0, (trial, tries + 1))
        else:
            report(trial, error=f"worker lost twice ({value}); attempts kept, trial pending")
        return
    if isinstance(value, BaseException):  # one broken trial must not end a 1470-trial sweep; it is reported
        interrupt_attempt(study, attempt, f"error: {type(value).__name__}: {value}", actor=actor)
        report(trial, error=f"{type(value).__name__}: {value}")
        return
    out.task_wall_s.append(value.wall_s)
    if value.execution is None and value.started:  # failed mid-trial: its partial recording is kept
        interrupt_attempt(study, attempt, f"error: {value.error}", actor=actor)
        report(trial, error=str(value.error))
        return
    if value.execution is None:
        interrupt_attempt(study, attempt, f"could not start: {value.error}", actor=actor)
        report(trial, skipped=str(value.error))
        return
    from studyapp.recording import verify_recording

    target = study.path / value.execution.end.recording_path
    if verify_recording(target) != value.execution.end.recording_sha256:
        raise RuntimeError(f"recording of attempt {attempt} does not match its manifest after the transfer")
    report(trial, result=commit_execution(study, trial, attempt, value.execution, actor=actor))
