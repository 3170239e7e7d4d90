"""Running many trials: a participant's pending trials in schedule order, and simulated dry-runs of whole
protocols on a local process pool. Headless; the CLI shows progress from the events and results it gets back.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Collection
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from protocols import vocabulary as V
from studyapp.runner.events import RunnerEvent
from studyapp.runner.executor import LoadedMethod, LoopSettings, PreflightError, StopRequest
from studyapp.runner.registry import SIMULATED_BACKENDS, make_adapter_factory, make_backend
from studyapp.runner.trial import AttemptResult, TrialRunner
from studyapp.study.attempts import recover_interrupted
from studyapp.study.folders import check_protocol_file
from studyapp.study.handle import StudyHandle
from studyapp.study.participants import enrol, list_participants
from studyapp.study.schedule import schedule_rows

# ---------------------------------------------------------------------------------------------------------------


def enrol_virtual_participants(study: StudyHandle, *, actor: str = "dry-run") -> list[str]:
    """Fill every free slot with a virtual participant (body model from the slot or cycled by slot number).

    Only in a study without real participants: beside a real one, the free slots belong to the participants
    still to come, and a virtual participant in one would take it for good. Returns the new pseudonyms.
    """
    from hardware.sim.anthropometry import body_model

    people = list_participants(study)
    if any(not p.simulated for p in people):
        return []
    taken = {p.slot for p in people}
    rows = schedule_rows(study)
    slots = sorted({r.participant_slot for r in rows} - taken)
    body_of_slot = {r.participant_slot: r.params.get("body_model") for r in rows}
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
    study: StudyHandle,
    participant: str | None = None,
    methods: Collection[str] | None = None,
    *,
    virtual_only: bool = False,
) -> list[int]:
    """Pending trials of enrolled, active participants in schedule order (of ``methods`` only, if given;
    of virtual participants only with ``virtual_only``: what a dry-run may fill)."""
    virtual = {p.pseudonym for p in list_participants(study) if p.simulated} if virtual_only else set()
    return [
        r.trial_id
        for r in schedule_rows(study, participant)
        if r.status == "pending"
        and r.participant_id is not None
        and not r.withdrawn
        and (methods is None or r.method in methods)
        and (not virtual_only or r.participant_id in virtual)
    ]


def dry_run_refusal(study: StudyHandle, methods: Collection[str] | None = None) -> str | None:
    """Why a dry-run of this study would have no virtual participant's trial to run, or None when it has one.

    A dry-run only ever runs virtual participants' trials: it never touches a real participant's, and it never
    takes a free slot beside real participants (see :func:`enrol_virtual_participants`).
    """
    people = list_participants(study)
    real = [p.pseudonym for p in people if not p.simulated]
    free = len({r.participant_slot for r in schedule_rows(study)}) - len(people)
    if pending_trials(study, methods=methods, virtual_only=True) or (free and not real):
        return None  # a virtual participant's trial to run, or free slots to enrol virtual participants into
    which = " of these methods" if methods else ""
    if not real:
        return f"nothing to dry-run: every virtual participant's trial{which} has been run (or awaits its outcome)"
    if free:
        reason = (
            f"it has real participants ({', '.join(real)}), and its {free} free slot(s) are kept for the "
            "participants still to come"
        )
    elif len(real) == len(people):
        reason = f"all {len(people)} slots are held by real participants"
    else:
        reason = f"its virtual participants have no pending trial{which}"
    return (
        f"no slot for a dry-run in this study: {reason}; a dry-run never runs a real participant's trials. "
        f"Rehearse on a dry-run copy instead: `studyapp init --study COPY --protocol "
        f"{study.path / 'protocol.toml'} --seed {_seed(study)}` makes the same schedule"
    )


def _collect_leftovers(study: StudyHandle, attempts: list[int]) -> None:
    """Attempts whose driver died mid-sweep: what their workers left in this machine's scratch folders (a
    cluster's worker on this node) comes home to their recordings/aNNNNNN now."""
    import tempfile

    from studyapp.runner.engines import scratch_tag
    from studyapp.runner.worker import collect_leftover

    for attempt in attempts:
        target = study.path / f"recordings/a{attempt:06d}"
        collect_leftover(Path(tempfile.gettempdir()), scratch_tag(study), attempt, target)


def _seed(study: StudyHandle) -> int:
    from studyapp.store.models import Study

    with study.read() as s:
        st = s.get(Study, study.study_id)
        return st.seed if st is not None else 0


@dataclass
class RunSummary:
    completed: list[AttemptResult] = field(default_factory=list)
    awaiting_outcome: list[AttemptResult] = field(default_factory=list)
    stopped: list[AttemptResult] = field(
        default_factory=list
    )  # operator stops waiting for the operator's word
    rerun: list[AttemptResult] = field(
        default_factory=list
    )  # stopped, sent back to run again by the protocol
    skipped: dict[int, str] = field(default_factory=dict)  # trial -> preflight reason
    # trial -> taken by another runner meanwhile (another rig on the same PostgreSQL study): not this run's
    elsewhere: dict[int, str] = field(default_factory=dict)
    errors: dict[int, str] = field(default_factory=dict)
    recovered: list[int] = field(default_factory=list)
    interrupted: list[int] = field(default_factory=list)  # attempts whose worker was lost (kept, retried)
    wall_s: float = 0.0

    def add(self, r: AttemptResult) -> None:
        """File a finished attempt by what it waits for now."""
        if r.committed:
            self.completed.append(r)
        elif r.awaiting == "decision":
            self.stopped.append(r)
        elif r.awaiting == "outcome":
            self.awaiting_outcome.append(r)
        else:
            self.rerun.append(r)

    @property
    def ran(self) -> int:
        return len(self.completed) + len(self.awaiting_outcome) + len(self.stopped) + len(self.rerun)

    def reasons(self) -> dict[str, int]:
        out: dict[str, int] = {}
        for r in self.completed + self.awaiting_outcome + self.stopped + self.rerun:
            out[r.termination_reason] = out.get(r.termination_reason, 0) + 1
        return out


class TrialSession:
    """One participant's session on one backend: the backend, the method loader and the adaptation held open
    across trials, so the TUI and ``run`` start each trial without reloading anything. Real-time pacing (the
    default here) puts the network and the adaptation in their own processes (studyapp.runner.isolated):
    bench loop measured 0.2 % stale actions that way against 1.7 % with the network in a thread.

    ``run_trial`` raises PreflightError (nothing written, the trial stays pending) and stops the robot in the
    cycle ``stop.request()`` arrives in. Close it (or use it as a context manager) to end the child processes.
    """

    def __init__(
        self,
        study: StudyHandle,
        *,
        backend_name: str = "sim",
        tier: str = "fast",
        settings: LoopSettings | None = None,
        on_event: Callable[[RunnerEvent], None] | None = None,
        operator: str | None = None,
        recording: Path | None = None,
    ) -> None:
        from studyapp.runner.methods import make_loader

        self.study = study
        self.settings = settings or LoopSettings(pacing="realtime")
        isolate = self.settings.pacing == "realtime"
        # The rig compares the robot's safety configuration with this study's protocol and records the camera
        # into its folder; a replay reads the camera side of a trial from ``recording``.
        options: dict[str, Any] = {}
        if backend_name == "real":
            options["study"] = study
        elif backend_name == "replay":
            options["recording"] = recording
        self.backend = make_backend(backend_name, tier=tier, **options)
        self.adapters = make_adapter_factory(isolate=isolate)
        self.runner = TrialRunner(
            study,
            self.backend,
            make_loader(study.path, isolate=isolate),
            self.adapters,
            settings=self.settings,
            on_event=on_event,
            operator=operator,
        )

    @property
    def simulated(self) -> bool:
        return bool(self.backend.simulated)

    def preflight(self, trial_id: int) -> LoadedMethod:
        """Load the trial's checkpoint and connect the backend now (PreflightError with the reason)."""
        return self.runner.preflight(trial_id)[1]

    def warm_up(self, trial_id: int, loaded: LoadedMethod):  # -> WarmUp
        return self.runner.warm_up(trial_id, loaded)

    def run_trial(
        self, trial_id: int, stop: StopRequest | None = None, *, rerun: bool = False
    ) -> AttemptResult:
        return self.runner.run_trial(trial_id, stop, rerun=rerun)

    def close(self) -> None:
        self.backend.close()
        for owner in (self.adapters, self.runner.load_method):
            close = getattr(owner, "close", None)
            if close is not None:
                close()

    def __enter__(self) -> TrialSession:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def check_can_run(study: StudyHandle, participant: str, *, simulated_backend: bool) -> None:
    """Refuse, before anything is written, a session that could run nothing or the wrong thing: an unknown or
    withdrawn participant, a real participant on a simulated backend (a simulated outcome would be committed as
    that person's result), or a protocol file that no longer matches the study's frozen one."""
    from studyapp.errors import StateError, UserError

    people = {p.pseudonym: p for p in list_participants(study)}
    p = people.get(participant)
    if p is None:
        known = ", ".join(people) or "nobody is enrolled yet"
        raise UserError(f"no participant {participant!r} in this study (enrolled: {known})")
    if p.withdrawn:
        raise StateError(
            f"{participant} is withdrawn ({p.withdrawal_reason or 'no reason given'}); no trials are run for them"
        )
    if simulated_backend and not p.simulated:
        raise StateError(
            f"{participant} is a real participant: a simulated backend would commit the simulator's outcome as "
            f"their result. Run their trials on the rig, or rehearse with a virtual participant "
            f"(`studyapp participant add --virtual ...`) or `studyapp dryrun`"
        )
    check_protocol_file(study)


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
    operator: str | None = None,
    recording: Path | None = None,
) -> RunSummary:
    """Run a participant's pending trials in schedule order, one after the other (``settings`` None: lockstep,
    as a walk-through; `studyapp run` passes real time)."""
    check_can_run(study, participant, simulated_backend=backend_name in SIMULATED_BACKENDS)
    summary = RunSummary(recovered=recover_interrupted(study))
    t0 = time.perf_counter()
    with TrialSession(
        study,
        backend_name=backend_name,
        tier=tier,
        settings=settings or LoopSettings(),
        on_event=on_event,
        operator=operator,
        recording=recording,
    ) as session:
        for trial in pending_trials(study, participant):
            if stop is not None and stop.is_set():
                break
            if limit is not None and summary.ran >= limit:
                break  # `limit` counts trials that ran; ones skipped at preflight stay pending and do not count
            try:
                res = session.run_trial(trial, stop)
            except PreflightError as exc:
                summary.skipped[trial] = str(exc)
                continue
            summary.add(res)
            if res.termination_reason == "operator_stop":
                break
    summary.wall_s = time.perf_counter() - t0
    return summary


# ---------------------------------------------------------------------------------------------------------------
# Dry-runs: a sweep over the engines of studyapp/runner/engines.py (the driver alone writes the store).


def dry_run(
    study: StudyHandle,
    *,
    workers: int = 1,
    limit: int | None = None,
    tier: str = "fast",
    methods: Collection[str] | None = None,
    progress: Callable[[int, int, int, str], None] | None = None,
    pacing: str = "lockstep",
    engine: str = "local",
    address: str | None = None,
) -> RunSummary:
    """Enrol virtual participants, then run their pending trials in simulation (at most `limit`; of `methods`
    only, if given: e.g. the trials of a method whose checkpoint was just replaced). Real participants' trials
    are never run; where no virtual participant's trial is left, it refuses (StateError) saying why."""
    if methods is not None:
        from studyapp.errors import UserError

        unknown = sorted(set(methods) - set(study.protocol.spec.methods))
        if unknown:
            raise UserError(
                f"--method: {', '.join(unknown)} not in this study's protocol "
                f"(its methods: {', '.join(study.protocol.spec.methods)})"
            )
    # Every refusal comes before the first write: an edited protocol, no virtual participant's slot to fill.
    check_protocol_file(study)
    why = dry_run_refusal(study, methods)
    if why is not None:
        from studyapp.errors import StateError

        raise StateError(why)
    summary = RunSummary(recovered=recover_interrupted(study, actor="dry-run"))
    _collect_leftovers(study, summary.recovered)
    enrol_virtual_participants(study)
    # Virtual participants only, whatever else is enrolled: a simulated result never lands in a real trial.
    trials = pending_trials(study, methods=methods, virtual_only=True)[:limit]
    t0 = time.perf_counter()
    from studyapp.runner.engines import InProcess, make_engine, run_sweep

    if engine == "local" and workers <= 1 and address is None:
        runner = InProcess()  # one worker: this process, no spawn
    else:
        runner = make_engine(engine, workers, address)
    try:
        sweep = run_sweep(study, trials, engine=runner, tier=tier, pacing=pacing, progress=progress)
    finally:
        runner.close()
    for res in sweep.results:
        summary.add(res)
    summary.skipped.update(sweep.skipped)
    summary.elsewhere.update(sweep.elsewhere)
    summary.errors.update(sweep.errors)
    summary.interrupted = sweep.interrupted
    summary.wall_s = time.perf_counter() - t0
    return summary
