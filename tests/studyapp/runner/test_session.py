"""Dry-runs through the real simulator, bundled checkpoints and store: virtual participants, skips, outcomes."""

from __future__ import annotations

from pathlib import Path

import pytest
from sqlalchemy import select

from studyapp.runner.session import dry_run, pending_trials
from studyapp.store.models import Attempt
from studyapp.study.participants import list_participants
from studyapp.study.schedule import schedule_rows

HIDDEN = "dp_image"  # its checkpoint is taken away: with seed 7, P01's 4th trial


def _bundle_without(folder: Path, method: str) -> Path:
    """The bundled checkpoints but ``method``'s, as links in ``folder``."""
    from studyapp.runner import methods

    folder.mkdir()
    for f in methods.BUNDLED_DIR.iterdir():
        if f.stem != method:
            (folder / f.name).symlink_to(f)
    return folder


def test_dry_run_enrols_virtual_participants_runs_and_skips_honestly(
    canonical_study, tmp_path, monkeypatch
) -> None:
    study = canonical_study
    before = len(pending_trials(study))  # nobody enrolled yet: nothing is runnable
    assert before == 0
    monkeypatch.setattr("studyapp.runner.methods.BUNDLED_DIR", _bundle_without(tmp_path / "bundled", HIDDEN))
    summary = dry_run(study, workers=1, limit=4, tier="fast")
    people = list_participants(study)
    assert len(people) == 9 and all(p.simulated for p in people)
    assert (
        not summary.errors and not summary.awaiting_outcome
    )  # a virtual trial commits the simulator's outcome
    rows = {r.trial_id: r for r in schedule_rows(study)}
    ran = {r.trial_id for r in summary.completed}
    assert len(ran) + len(summary.skipped) == 4
    # the trials whose method has a checkpoint ran, the one without was skipped: neither all run nor all skipped
    assert ran and {rows[t].method for t in ran} <= set(study.protocol.spec.methods) - {HIDDEN}
    assert {rows[t].method for t in summary.skipped} == {HIDDEN}, "seed 7: P01's first 4 trials include it"
    with study.read() as s:
        for (
            trial,
            why,
        ) in summary.skipped.items():  # a method without a checkpoint: left pending, never a stand-in
            assert rows[trial].status == "pending" and f"no checkpoint for {HIDDEN}" in why
            assert not s.scalars(select(Attempt).where(Attempt.trial_id == trial)).all()  # nothing written
        for res in summary.completed:
            a = s.get(Attempt, res.attempt_id)
            assert a.simulated and a.status == "completed" and a.dressing_ratio is not None
            assert {r.scale for r in a.ratings} == {"freedom_of_movement", "comfort"}
            assert all(r.simulated for r in a.ratings)
            assert rows[a.trial_id].status == "completed"


def test_dry_run_on_a_process_pool_commits_like_in_process(canonical_study) -> None:
    # two spawned workers, each with its own simulator and store connection (the path `dryrun --workers 2` takes);
    # every method has a bundled checkpoint, so both trials run and commit
    summary = dry_run(canonical_study, workers=2, limit=2, tier="fast")
    assert not summary.errors and not summary.skipped and len(summary.completed) == 2
    with canonical_study.read() as s:
        for res in summary.completed:
            a = s.get(Attempt, res.attempt_id)
            assert a.status == "completed" and a.simulated and a.dressing_ratio is not None


def test_pool_workers_leave_when_their_parent_is_gone(tmp_path) -> None:
    import subprocess
    import sys
    import textwrap
    import time

    # a child that watches a parent pid which is not its parent exits at its first check
    code = textwrap.dedent(
        """
        import time
        from studyapp.runner.engines import _watch_parent
        _watch_parent(parent_pid=-1, poll_s=0.05)
        time.sleep(30)
        """
    )
    t0 = time.monotonic()
    done = subprocess.run([sys.executable, "-c", code], timeout=25)
    assert done.returncode == 3 and time.monotonic() - t0 < 20


def test_dry_run_of_one_method_runs_only_its_trials(canonical_study) -> None:
    from studyapp.errors import UserError

    with pytest.raises(UserError, match="not in this study's protocol"):
        dry_run(canonical_study, limit=1, methods=["nope"])
    summary = dry_run(canonical_study, workers=1, limit=2, tier="fast", methods=["bc_lstm"])
    ran = summary.completed + summary.awaiting_outcome
    assert len(ran) == 2 and not summary.errors
    rows = {r.trial_id: r for r in schedule_rows(canonical_study)}
    assert {rows[r.trial_id].method for r in ran} == {"bc_lstm"}
    assert {r.method for r in rows.values() if r.status != "pending"} == {"bc_lstm"}


def test_the_isolated_adapters_run_the_configuration_they_are_handed() -> None:
    import numpy as np

    from policies.adaptation import AdapterConfig
    from studyapp.runner.registry import IsolatedAdapters

    class Backend:
        def shoulder_estimate_base(self):
            return np.array([0.0, 0.3, 1.0])

    factory = IsolatedAdapters(num_points=64)
    try:
        assert factory(None, Backend()).config == AdapterConfig()  # no protocol setting: the defaults
        tuned = AdapterConfig().with_overrides({"rho": 0.25})
        adapter = factory(None, Backend(), config=tuned)
        assert adapter.config.rho == 0.25  # a child started with the protocol's configuration
        assert factory(None, Backend(), config=tuned) is adapter  # and kept while it stays the same
    finally:
        factory.close()
