"""`studyapp report`: --study and --trials give the same report; bad input exits 2 with the bad thing named."""

from __future__ import annotations

import importlib.util
import json
import random
import re
from pathlib import Path

import pytest

from studyapp.cli import main

_SYNTH = Path(__file__).resolve().parents[1] / "analysis" / "synth_trials.py"


def _synth():
    spec = importlib.util.spec_from_file_location("report_cli_synth_trials", _SYNTH)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def run(capsys, *argv: str) -> tuple[int, str, str]:
    code = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


@pytest.fixture(scope="module")
def real_study(tmp_path_factory) -> Path:
    """A canonical study in the real store: two participants enrolled, 40 trials with outcomes (partial)."""
    from studyapp.study.attempts import finish_attempt, start_attempt
    from studyapp.study.folders import create_study
    from studyapp.study.outcomes import enter_outcome
    from studyapp.study.participants import enrol
    from studyapp.study.schedule import schedule_rows

    path = tmp_path_factory.mktemp("study") / "s"
    rng = random.Random(11)
    with create_study(path, "canonical_motion", 5, actor="tester") as study:
        for sex, arm in (("f", 70.0), ("m", 80.0)):
            enrol(study, sex=sex, height_cm=175, arm_length_cm=arm, actor="tester")
        rows = [r for r in schedule_rows(study) if r.participant_id]
        for r in rows[:20] + rows[28:48]:
            arm = 70.0 if r.participant_id == "P01" else 80.0
            attempt = start_attempt(study, r.trial_id, backend="real", actor="tester")
            finish_attempt(
                study, attempt, termination_reason=rng.choice(["dressing_complete", "stall"]), actor="tester"
            )
            enter_outcome(
                study,
                attempt,
                covered_arm_length_cm=rng.choice([0.0, 0.5, 0.75, 1.0]) * arm,
                insertion_success=rng.random() < 0.8,
                ratings={"freedom_of_movement": rng.randrange(6), "comfort": rng.randrange(6)},
                actor="tester",
            )
    (path / "reports" / "tau_sweep.csv").write_text(_synth().tau_sweep(trials=3).to_csv(index=False))
    return path


_VOLATILE = re.compile(r"exported_at")


def _comparable(path: Path) -> bytes:
    """A report file's content, minus the export time (the store's provenance is stamped when read)."""
    data = path.read_bytes()
    if path.suffix in (".md", ".json"):
        return b"\n".join(line for line in data.splitlines() if not _VOLATILE.search(line.decode()))
    if path.suffix == ".html":
        return re.sub(rb"<td>exported_at</td><td>[^<]*</td>", b"", data)
    return data


def test_trials_report_equals_study_report(real_study: Path, tmp_path: Path, capsys) -> None:
    csv = tmp_path / "trials.csv"
    assert run(capsys, "export", "--study", real_study, "--out", csv)[0] == 0
    code, out, _ = run(capsys, "report", "--study", real_study)
    assert code == 0, out
    made = [p for p in (real_study / "reports").iterdir() if p.is_dir()]
    assert len(made) == 1 and re.fullmatch(r"\d{8}T\d{6}Z", made[0].name)
    from_study = made[0]
    from_trials = tmp_path / "from_trials"
    code, out, _ = run(
        capsys,
        "report",
        "--trials",
        csv,
        "--out",
        from_trials,
        "--tau-sweep",
        real_study / "reports" / "tau_sweep.csv",
    )
    assert code == 0
    assert "PARTIAL study: 40 of 252 planned trials have outcomes." in out
    names = sorted(p.name for p in from_study.iterdir())
    assert names == sorted(p.name for p in from_trials.iterdir())
    assert {"fig9_outcomes.png", "fig10_ratings.pdf", "fig6_tau.png", "report.html"} <= set(names)
    for name in names:
        assert _comparable(from_study / name) == _comparable(from_trials / name), name
    results = json.loads((from_trials / "results.json").read_text())
    assert results["n_outcomes"] == 40 and results["provenance"]["protocol"] == "canonical_motion"


def test_trials_needs_out_and_names_bad_columns(tmp_path: Path, capsys) -> None:
    synth = _synth()
    csv = tmp_path / "t.csv"
    synth.canonical_trials(seed=0, n_participants=1).to_csv(csv, index=False)
    code, _, err = run(capsys, "report", "--trials", csv)
    assert code == 2 and "--out DIR is required with --trials" in err
    synth.canonical_trials(seed=0, n_participants=1).drop(columns=["dressing_ratio"]).to_csv(csv, index=False)
    code, _, err = run(capsys, "report", "--trials", csv, "--out", tmp_path / "r")
    assert code == 2 and "'dressing_ratio'" in err and "Traceback" not in err
    code, _, err = run(capsys, "report", "--trials", tmp_path / "none.csv", "--out", tmp_path / "r")
    assert code == 2 and "none.csv" in err
    code, _, err = run(capsys, "report", "--study", tmp_path / "no_study")
    assert code == 2 and "no_study" in err


def test_trials_reads_the_meta_beside_the_csv(tmp_path: Path, capsys) -> None:
    synth = _synth()
    csv = tmp_path / "t.csv"
    synth.canonical_trials(seed=1, n_participants=2).to_csv(csv, index=False)
    (tmp_path / "t.meta.json").write_text(
        json.dumps({"provenance": synth.provenance(seed=1234), "columns": {}})
    )
    code, out, _ = run(capsys, "report", "--trials", csv, "--out", tmp_path / "r")
    assert code == 0 and "wrote the report" in out
    assert "| seed | 1234 |" in (tmp_path / "r" / "report.md").read_text()
    assert (tmp_path / "r" / "table_garments.tex").stat().st_size > 0
