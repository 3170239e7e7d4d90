"""Dry-runs through the real simulator, bundled checkpoints and store: virtual participants, skips, outcomes."""

from __future__ import annotations

import pytest

from studyapp.runner.session import dry_run, pending_trials
from studyapp.store.models import Attempt
from studyapp.study.participants import list_participants
from studyapp.study.schedule import schedule_rows


def test_dry_run_enrols_virtual_participants_runs_and_skips_honestly(canonical_study) -> None:
    study = canonical_study
    before = len(pending_trials(study))  # nobody enrolled yet: nothing is runnable
    assert before == 0
    summary = dry_run(study, workers=1, limit=8, tier="fast")
    people = list_participants(study)
    assert len(people) == 9 and all(p.simulated for p in people)
    ran = summary.completed + summary.awaiting_outcome
    assert len(ran) + len(summary.skipped) + len(summary.errors) == 8 and not summary.errors
    rows = {r.trial_id: r for r in schedule_rows(study)}
    for (
        trial,
        why,
    ) in summary.skipped.items():  # a method without a checkpoint: left pending, never a stand-in
        assert rows[trial].status == "pending" and rows[trial].method in ("diff_mpc", "bc_lstm")
        assert "no checkpoint" in why or "not available" in why
    with study.read() as s:
        for res in summary.completed:
            a = s.get(Attempt, res.attempt_id)
            assert a.simulated and a.status == "completed" and a.dressing_ratio is not None
            assert {r.scale for r in a.ratings} == {"freedom_of_movement", "comfort"}
            assert all(r.simulated for r in a.ratings)
            assert rows[a.trial_id].status == "completed"


def test_dry_run_on_a_process_pool_commits_like_in_process(canonical_study) -> None:
    # two spawned workers, each with its own simulator and store connection (the path `dryrun --workers 2` takes)
    summary = dry_run(canonical_study, workers=2, limit=2, tier="fast")
    assert not summary.errors and len(summary.completed) + len(summary.skipped) == 2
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
