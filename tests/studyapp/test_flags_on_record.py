"""What the store flags on an attempt reaches every reader of the study: an attempt whose loop missed the protocol's
rates (``timing_degraded``) and an operator stop (its reason, the operator's word, or the trial waiting for it) are
in `status`, in the export's columns, and the report can leave the degraded trials out (saying how many)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from analysis.schema import read_trials_csv, validate_trials
from analysis.subsets import split_trials
from protocols.schema import load_protocol
from studyapp.attempt import AttemptEnd, SimulatedOutcome
from studyapp.cli import main
from studyapp.export import trial_table, write_export
from studyapp.status import study_status
from studyapp.study.attempts import conclude_attempt, record_stop, start_attempt
from studyapp.study.folders import create_study
from studyapp.study.participants import enrol
from studyapp.study.schedule import schedule_rows

OUTCOME = SimulatedOutcome(
    covered_arm_length_cm=35.0, insertion_success=True, ratings={"freedom_of_movement": 1, "comfort": 2}
)


@pytest.fixture(scope="module")
def study_dir(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, int]]:
    """A canonical study whose P01 has four trials done: one whose loop missed the rates, one plain, one
    operator stop that counts, one operator stop still waiting for the operator's word."""
    root = tmp_path_factory.mktemp("flags")
    f = root / "protocol.toml"
    f.write_text(load_protocol("canonical_motion").text, encoding="utf-8")
    study = create_study(root / "s", f, 7, actor="t")
    with study:
        enrol(study, sex="f", height_cm=165, arm_length_cm=70, simulated=True, actor="t")
        rows = schedule_rows(study, "P01")
        trials = {k: rows[i].trial_id for i, k in enumerate(("degraded", "plain", "counts", "waiting"))}

        def run(trial: int, **end) -> int:
            a = start_attempt(study, trial, backend="sim", simulated=True, actor="op")
            conclude_attempt(study, a, AttemptEnd(outcome=OUTCOME, **end), actor="op")
            return a

        run(
            trials["degraded"],
            termination_reason="dressing_complete",
            timing_problems=("late ticks 12.0% (protocol: at most 1%)",),
            timing_figures={"late_fraction": 0.12},
        )
        run(trials["plain"], termination_reason="dressing_complete", timing_problems=(), timing_figures={})
        a = run(trials["counts"], termination_reason="operator_stop")
        record_stop(study, a, why="participant_asked", decision="counts", actor="JS")
        run(trials["waiting"], termination_reason="operator_stop")
    return root / "s", trials


def test_status_names_the_degraded_attempt_and_the_stops(study_dir, capsys) -> None:
    path, trials = study_dir
    from studyapp.study.folders import open_study

    with open_study(path) as study:
        st = study_status(study)
    assert [(d["trial_id"], d["accepted"]) for d in st["timing_degraded"]] == [(trials["degraded"], True)]
    stops = {s["trial_id"]: (s["reason"], s["decision"]) for s in st["operator_stops"]}
    assert stops == {trials["counts"]: ("participant_asked", "counts"), trials["waiting"]: (None, None)}
    assert main(["status", "--study", str(path)]) == 0
    out = capsys.readouterr().out
    assert "operator stops 2: participant_asked (counts) 1" in out
    assert f"waiting for the operator's word: trial {trials['waiting']}" in out
    assert (
        f"TIMING DEGRADED (the loop missed the protocol's rates): 1 attempt(s), 1 of them accepted (trial {trials['degraded']})"
        in out
    )
    assert main(["status", "--study", str(path), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["timing_degraded"][0]["trial_id"] == trials["degraded"]


def test_the_export_carries_the_flags_and_the_report_can_leave_degraded_trials_out(
    study_dir, tmp_path
) -> None:
    path, trials = study_dir
    from studyapp.study.folders import open_study

    with open_study(path) as study:
        df, _ = trial_table(study)
        write_export(study, tmp_path / "t.csv")
    by = df.set_index("trial_id")
    assert by.loc[trials["degraded"], "timing_degraded"] == True  # noqa: E712 (a nullable boolean)
    assert by.loc[trials["plain"], "timing_degraded"] == False  # noqa: E712
    assert by.loc[trials["counts"], ["stop_reason", "stop_decision"]].tolist() == [
        "participant_asked",
        "counts",
    ]
    assert by.loc[trials["waiting"], "status"] == "stopped"
    assert by[["timing_degraded", "stop_reason"]].drop(index=list(trials.values())).isna().all().all()

    read, _ = read_trials_csv(tmp_path / "t.csv")  # the export reads back with its new columns
    kept = split_trials(validate_trials(read))
    left = split_trials(validate_trials(read), exclude_timing_degraded=True)
    assert set(kept.outcomes["trial_id"]) == {trials["degraded"], trials["plain"], trials["counts"]}
    assert set(left.outcomes["trial_id"]) == {trials["plain"], trials["counts"]}
    assert any("1 counted trial(s) ran with the loop missing" in n for n in kept.notes)
    assert any("excluded 1 trial(s) whose loop missed" in n for n in left.notes)

    out = tmp_path / "report"
    assert (
        main(["report", "--trials", str(tmp_path / "t.csv"), "--out", str(out), "--exclude-timing-degraded"])
        == 0
    )
    results = json.loads((out / "results.json").read_text())
    assert results["exclude_timing_degraded"] is True and results["n_outcomes"] == 2
    assert "excluded 1 trial(s) whose loop missed the protocol's rates" in (out / "report.md").read_text()
