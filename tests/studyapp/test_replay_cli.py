"""`studyapp replay`: a figure (.png) and a self-contained page (.html) of an attempt's recording, its warnings, and
the bad inputs refused in one line with nothing written."""

from __future__ import annotations

import io
import re
from pathlib import Path

import pytest
from cli_support import cli, file_hashes, sqlite_dump
from PIL import Image

from studyapp.replay.synthetic import SyntheticTrial, add_synthetic_attempt
from studyapp.study.attempts import start_attempt
from studyapp.study.folders import create_study
from studyapp.study.participants import enrol
from studyapp.study.schedule import schedule_rows


@pytest.fixture
def attempts(tmp_path):
    """A study with a safety-stopped attempt, an interrupted one and a tampered one, and its method keys."""
    s = create_study(tmp_path / "study", "canonical_motion", seed=7, actor="tester")
    enrol(s, sex="f", height_cm=165, arm_length_cm=70, simulated=True, actor="tester")
    rows = schedule_rows(s, "P01")
    ids = {
        "stopped": add_synthetic_attempt(s, rows[0].trial_id, SyntheticTrial(steps=90, end="safety_force")),
        "interrupted": add_synthetic_attempt(
            s, rows[1].trial_id, SyntheticTrial(steps=90, chunk_rows=16), state="interrupted"
        ),
        "tampered": add_synthetic_attempt(s, rows[2].trial_id, SyntheticTrial(steps=90), state="tampered"),
        "unrecorded": start_attempt(s, rows[3].trial_id, backend="synthetic", actor="tester"),
    }
    methods = {r.method for r in rows}
    path = s.path
    s.close()
    return path, ids, methods


def _fingerprint(folder: Path) -> tuple[dict[str, str], list[str]]:
    return {k: v for k, v in file_hashes(folder).items() if not k.startswith("study.db")}, sqlite_dump(folder)


def test_png_is_the_timeline_with_its_end(attempts, capsys, tmp_path) -> None:
    study, ids, _ = attempts
    out = tmp_path / "stop.png"
    before = _fingerprint(study)
    code, stdout, err = cli(capsys, "replay", "--study", study, "--attempt", ids["stopped"], "--out", out)
    assert code == 0, err
    assert "ended: safety_force at 5.98 s" in stdout and f"wrote {out}" in stdout and not err
    img = Image.open(out)
    assert img.format == "PNG" and img.width > 800 and img.height > 600
    assert _fingerprint(study) == before  # reads only


def test_html_is_one_self_contained_page_with_the_timeline_and_cloud_frames(
    attempts, capsys, tmp_path
) -> None:
    study, ids, methods = attempts
    out = tmp_path / "stop.html"
    code, _, err = cli(capsys, "replay", "--study", study, "--attempt", ids["stopped"], "--out", out)
    assert code == 0, err
    page = out.read_text(encoding="utf-8")
    images = re.findall(r'src="data:image/png;base64,([A-Za-z0-9+/=]+)"', page)
    assert len(images) >= 2  # the timeline and at least one cloud frame, inlined
    import base64

    for data in images[:2]:
        assert Image.open(io.BytesIO(base64.b64decode(data))).width > 100
    assert not re.search(r'(src|href)="(?!data:)', page)  # nothing fetched from elsewhere
    assert "ended: safety_force" in page and "SAFETY STOP" in page
    # blinded by default: codes only, no method key, no word of the adaptation
    assert not [m for m in methods if re.search(rf"\b{m}\b", page)]
    assert not re.search(r"\b(trusted|held|adaptation region)\b", page)
    code, _, _ = cli(capsys, "replay", "--study", study, "--attempt", ids["stopped"], "--out", out,
                     "--engineering")  # fmt: skip
    assert code == 0 and "adaptation region orange" in out.read_text(encoding="utf-8")


@pytest.mark.parametrize(
    ("which", "warning"),
    [("interrupted", "INTERRUPTED: "), ("tampered", "FAILS VERIFICATION: telemetry/000001.npz")],
)
def test_an_interrupted_or_tampered_recording_is_drawn_with_its_warning(attempts, capsys, tmp_path, which,
                                                                        warning) -> None:  # fmt: skip
    study, ids, _ = attempts
    out = tmp_path / f"{which}.html"
    code, _, err = cli(capsys, "replay", "--study", study, "--attempt", ids[which], "--out", out)
    assert code == 0 and f"studyapp: warning: attempt {ids[which]}: {warning}" in err
    assert f'<p class="warning">{warning}' in out.read_text(encoding="utf-8")


@pytest.mark.parametrize(
    ("args", "code", "message"),
    [
        (["--attempt", "999"], 2, "no attempt 999 in this study"),
        (["--attempt", "0"], 2, "expected an id from 1 to"),
        (["--attempt", "-3"], 2, "expected an id from 1 to"),
        (["--attempt", str(2**63)], 2, "expected an id from 1 to"),
        (["--attempt", "two"], 2, "expected a whole number"),
        (["--attempt", "{unrecorded}"], 3, "has no recording"),
        (["--attempt", "{stopped}", "--out", "x.jpg"], 2, "expected a .png or .html file"),
        (["--attempt", "{stopped}", "--out", "no/such/dir/x.png"], 2, "no folder"),
    ],
)
def test_bad_input_is_one_line_and_writes_nothing(attempts, capsys, tmp_path, monkeypatch, args, code,
                                                  message) -> None:  # fmt: skip
    study, ids, _ = attempts
    if "{unrecorded}" in args:  # an attempt whose recording folder never came to be
        import shutil

        shutil.rmtree(study / f"recordings/a{ids['unrecorded']:06d}", ignore_errors=True)
    args = [a.format(**ids) for a in args]
    if "--out" not in args:
        args += ["--out", str(tmp_path / "out" / "x.png")]
        (tmp_path / "out").mkdir()
    monkeypatch.chdir(tmp_path)
    before_out, before = (
        file_hashes(tmp_path / "out") if (tmp_path / "out").exists() else {},
        _fingerprint(study),
    )
    got, stdout, err = cli(capsys, "replay", "--study", study, *args)
    assert got == code, err
    assert err.count("\n") == 1 and err.startswith("studyapp: error: ") and message in err
    assert "Traceback" not in err and not stdout
    assert _fingerprint(study) == before
    assert (file_hashes(tmp_path / "out") if (tmp_path / "out").exists() else {}) == before_out
    assert not list(tmp_path.glob("*.jpg")) and not list(tmp_path.glob("replay-*"))


def test_bench_replay_times_the_first_draw_and_each_step_in_the_app(capsys) -> None:
    code, out, err = cli(capsys, "bench", "replay", "--steps", "30", "--scrub", "8", "--json")
    assert code == 0, err
    import json

    r = json.loads(out)
    assert (
        r["recording"]["ticks"] == 120
        and r["recording"]["clouds"] == 8
        and r["recording"]["integrity"] == "sealed"
    )
    assert 0 < r["replay_layer"]["open_s"] <= r["replay_layer"]["first_draw_work_s"]
    assert 0 < r["screen"]["first_draw_s"] < 30 and r["screen"]["steps_timed"] == 8
    step = r["screen"]["step"]
    assert 0 < step["p50_ms"] <= step["p95_ms"] <= step["max_ms"]
    assert r["screen"]["step_work"]["p50_ms"] <= step["p50_ms"]  # the screen's work is part of key-to-paint
    assert len(r["load_average_before"]) == 3 and r["screen"]["cloud_widget"] == "HalfcellImage"
