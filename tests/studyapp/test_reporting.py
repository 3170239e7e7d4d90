"""The study's report as the app and `studyapp report --study` make it: a blinded one (methods by their codes, in
code order, no key) while the experimenter is blinded, and each safety event linked to its trial's replay."""

from __future__ import annotations

import re

from protocols.vocabulary import METHODS
from studyapp.attempt import AttemptEnd, SimulatedOutcome
from studyapp.replay.synthetic import SyntheticTrial, add_synthetic_attempt
from studyapp.reporting import BLINDED_MARKER, list_reports, make_study_report, report_is_blinded
from studyapp.study.attempts import conclude_attempt, start_attempt
from studyapp.study.participants import enrol
from studyapp.study.schedule import schedule_rows

OUTCOME = SimulatedOutcome(covered_arm_length_cm=50.0, insertion_success=True,
                           ratings={"freedom_of_movement": 1, "comfort": 2})  # fmt: skip


def _study_with_a_safety_stop(study):
    enrol(study, sex="f", height_cm=165, arm_length_cm=70, simulated=True, actor="t")
    rows = schedule_rows(study, "P01")
    stopped = add_synthetic_attempt(study, rows[0].trial_id, SyntheticTrial(steps=60, end="safety_force"))
    for row in rows[1:8]:
        a = start_attempt(study, row.trial_id, backend="sim", simulated=True, actor="t")
        conclude_attempt(
            study, a, AttemptEnd(termination_reason="dressing_complete", outcome=OUTCOME), actor="t"
        )
    return stopped


def test_each_safety_event_links_to_its_replay_figure(canonical_study) -> None:
    attempt = _study_with_a_safety_stop(canonical_study)
    report = make_study_report(canonical_study.path)
    figure = report.out_dir / "replays" / f"a{attempt:06d}.png"
    assert figure.is_file() and figure.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    md = (report.out_dir / "report.md").read_text(encoding="utf-8")
    assert "## Safety events and their replays" in md
    assert re.search(rf"P01 trial 1 attempt 1: safety force .* replay replays/a{attempt:06d}\.png", md), md
    assert "data:image/png;base64" in (report.out_dir / "report.html").read_text(encoding="utf-8")


def test_a_blinded_report_names_no_method_and_is_listed_as_blinded(canonical_study) -> None:
    _study_with_a_safety_stop(canonical_study)
    blinded = make_study_report(canonical_study.path, blinded=True)
    named = make_study_report(canonical_study.path)
    assert report_is_blinded(blinded.out_dir) and (blinded.out_dir / BLINDED_MARKER).is_file()
    assert not report_is_blinded(named.out_dir) and set(list_reports(canonical_study.path)) == {
        blinded.out_dir,
        named.out_dir,
    }
    names = "|".join(re.escape(n) for n in sorted({*METHODS, *METHODS.values()}, key=len, reverse=True))
    for f in blinded.out_dir.glob("*.md"):
        text = f.read_text(encoding="utf-8")
        assert not re.search(rf"(?<![A-Za-z0-9])({names})(?![A-Za-z0-9])", text), (f.name, text[:400])
    assert "method " in (blinded.out_dir / "report.md").read_text(encoding="utf-8")
    # the same analysis, unblinded: the methods by name
    assert re.search(rf"(?<![A-Za-z0-9])({names})(?![A-Za-z0-9])", (named.out_dir / "report.md").read_text())
