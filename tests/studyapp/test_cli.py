"""The CLI contract: spellings, JSON fields, exit codes, and no store change on bad input."""

from __future__ import annotations

import json
from pathlib import Path

import pandas as pd
import pytest

from studyapp.cli import main


def run(capsys, *argv: str) -> tuple[int, str, str]:
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


@pytest.fixture
def study_dir(tmp_path: Path, capsys) -> Path:
    d = tmp_path / "s"
    assert run(capsys, "init", "--study", str(d), "--protocol", "canonical_motion", "--seed", "3")[0] == 0
    return d


def test_init_add_schedule_json(study_dir: Path, capsys) -> None:
    code, out, _ = run(
        capsys,
        "participant",
        "add",
        "--study",
        str(study_dir),
        "--sex",
        "f",
        "--height-cm",
        "168",
        "--arm-length-cm",
        "71",
        "--handedness",
        "right",
    )
    assert code == 0 and out.strip() == "P01"
    code, out, _ = run(capsys, "schedule", "--study", str(study_dir), "--json")
    rows = json.loads(out)
    assert code == 0 and len(rows) == 252
    required = {
        "participant_slot",
        "participant_id",
        "block",
        "order",
        "garment",
        "motion",
        "method",
        "status",
    }
    assert required <= set(rows[0])
    assert {r["participant_id"] for r in rows if r["participant_slot"] == 1} == {"P01"}
    assert {r["participant_id"] for r in rows if r["participant_slot"] == 2} == {None}
    code, out, _ = run(capsys, "schedule", "--study", str(study_dir), "--participant", "P01", "--json")
    assert len(json.loads(out)) == 28


def test_export_writes_table_and_dictionary_deidentified(study_dir: Path, tmp_path: Path, capsys) -> None:
    run(
        capsys,
        "participant",
        "add",
        "--study",
        str(study_dir),
        "--sex",
        "m",
        "--height-cm",
        "180",
        "--arm-length-cm",
        "79",
    )
    out = tmp_path / "trials.csv"
    code, _, _ = run(capsys, "export", "--study", str(study_dir), "--out", str(out))
    assert code == 0
    df = pd.read_csv(out)
    assert len(df) == 252 and "height_cm" not in df.columns and "arm_length_cm" not in df.columns
    meta = json.loads((tmp_path / "trials.meta.json").read_text())
    assert meta["provenance"]["protocol_sha256"] and set(meta["columns"]) == set(df.columns)
    assert meta["provenance"]["methods"][0] == "ours"
    assert "| `dressing_ratio` |" in (tmp_path / "trials.dictionary.md").read_text()
    assert df["dressing_ratio"].isna().all()  # nothing measured yet: missing, never 0
    code, _, _ = run(capsys, "export", "--study", str(study_dir), "--out", str(out), "--identified")
    assert "arm_length_cm" in pd.read_csv(out).columns


def test_full_outcome_entry_and_edit_via_cli(study_dir: Path, capsys) -> None:
    from studyapp.study.attempts import finish_attempt, start_attempt
    from studyapp.study.folders import open_study
    from studyapp.study.schedule import schedule_rows

    run(
        capsys,
        "participant",
        "add",
        "--study",
        str(study_dir),
        "--sex",
        "f",
        "--height-cm",
        "165",
        "--arm-length-cm",
        "70",
    )
    with open_study(study_dir) as study:
        trial = schedule_rows(study, "P01")[0].trial_id
        attempt = start_attempt(study, trial, backend="real", actor="op")
        finish_attempt(study, attempt, termination_reason="dressing_complete", actor="op")
    code, out, err = run(
        capsys,
        "outcome",
        "enter",
        "--study",
        str(study_dir),
        "--attempt",
        str(attempt),
        "--covered-arm-cm",
        "63",
        "--inserted",
        "yes",
        "--freedom",
        "0",
        "--comfort",
        "1",
    )
    assert code == 0, err
    assert "0.900" in out
    code, out, _ = run(
        capsys,
        "outcome",
        "edit",
        "--study",
        str(study_dir),
        "--attempt",
        str(attempt),
        "--field",
        "insertion_success",
        "--value",
        "no",
        "--reason",
        "video review",
    )
    assert code == 0 and "yes -> no" in out
    code, out, _ = run(capsys, "outcome", "history", "--study", str(study_dir))
    assert "insertion_success" in out and "video review" in out


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (
            ["participant", "add", "--sex", "female", "--height-cm", "160", "--arm-length-cm", "70"],
            "--sex: sex must be",
        ),
        (
            ["participant", "add", "--sex", "f", "--height-cm", "16", "--arm-length-cm", "70"],
            "--height-cm: height must be",
        ),
        (["participant", "withdraw", "P05", "--reason", "x"], "no participant 'P05'"),
        (["schedule", "--participant", "P09"], "no participant 'P09'"),
        (
            ["outcome", "edit", "--attempt", "99", "--field", "comfort", "--value", "1", "--reason", "x"],
            "no attempt 99",
        ),
        (["export", "--out", "/nonexistent/dir/t.csv"], "does not exist"),
    ],
)
def test_bad_input_exits_2_with_one_message_and_no_change(
    study_dir: Path, capsys, dump_store, argv, message
) -> None:
    before = dump_store(study_dir)
    argv = [
        argv[0],
        *([argv[1]] if argv[0] in ("participant", "outcome") else []),
        "--study",
        str(study_dir),
        *argv[2 if argv[0] in ("participant", "outcome") else 1 :],
    ]
    code, _out, err = run(capsys, *argv)
    assert code == 2
    assert message in err and err.count("\n") == 1 and "Traceback" not in err
    assert dump_store(study_dir) == before


def test_enrolment_past_the_planned_slots_exits_3_without_change(tmp_path: Path, capsys, dump_store) -> None:
    d = tmp_path / "cap"
    run(capsys, "init", "--study", str(d), "--protocol", "capability", "--seed", "1")
    for _ in range(3):
        assert (
            run(
                capsys,
                "participant",
                "add",
                "--study",
                str(d),
                "--sex",
                "x",
                "--height-cm",
                "170",
                "--arm-length-cm",
                "72",
            )[0]
            == 0
        )
    before = dump_store(d)
    code, _, err = run(
        capsys,
        "participant",
        "add",
        "--study",
        str(d),
        "--sex",
        "x",
        "--height-cm",
        "170",
        "--arm-length-cm",
        "72",
    )
    assert code == 3 and "all 3 planned participant slots" in err
    assert dump_store(d) == before


def test_bad_protocol_file_exits_2_and_creates_nothing(tmp_path: Path, capsys) -> None:
    bad = tmp_path / "lab.toml"
    text = (Path(__file__).parents[2] / "protocols" / "builtin" / "canonical_motion.toml").read_text()
    bad.write_text(text.replace('"phone_use"', '"phone_call"'))
    code, _, err = run(capsys, "init", "--study", str(tmp_path / "new"), "--protocol", str(bad))
    assert code == 2 and "lab.toml: design.motions[4]: unknown motion 'phone_call'" in err
    assert not (tmp_path / "new").exists()
    assert [p.name for p in tmp_path.iterdir()] == ["lab.toml"]


def test_unknown_command_and_missing_flag_exit_2(capsys) -> None:
    with pytest.raises(SystemExit) as exc:
        main(["frobnicate"])
    assert exc.value.code == 2
    with pytest.raises(SystemExit) as exc:
        main(["init", "--protocol", "canonical_motion"])
    assert exc.value.code == 2 and "--study" in capsys.readouterr().err


def test_protocol_check_reports_balance(capsys) -> None:
    code, out, _ = run(capsys, "protocol", "check", "canonical_motion", "--seed", "4")
    assert code == 0 and "252 trials" in out and "cells exact" in out


def test_a_running_trial_is_shown_by_its_blinded_code_only(capsys) -> None:
    from studyapp.cli._common import print_runner_event
    from studyapp.runner.events import Limits, TrialStarted

    limits = Limits(max_tool_force_n=120, max_joint_momentum_kgms=20, stall_timeout_s=5)
    print_runner_event(
        TrialStarted(
            trial_id=7, attempt_id=3, method_code="E", pacing="realtime", control_rate_hz=60, limits=limits
        )
    )
    out = capsys.readouterr().out
    assert "trial 7: method E (attempt id 3)" in out and "dp3" not in out
