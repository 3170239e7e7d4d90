"""The replay layer (studyapp/replay): a recording read lazily and checked as `verify` checks it, its timeline,
the end where it happened, values at a cursor, what older recordings lack said as such, blinding, and that it
reads only. Recordings come from the runner's own Recorder (synthetic, seeded) and one from the real runner."""

from __future__ import annotations

import importlib.util
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from cli_support import file_hashes, sqlite_dump

from studyapp.errors import StateError, UserError
from studyapp.recording import read_recording
from studyapp.replay import open_attempt, open_recording, open_trial
from studyapp.replay.synthetic import (
    CONTROL_RATE_HZ,
    SyntheticTrial,
    add_synthetic_attempt,
    interrupt_recording,
    tamper_recording,
    write_synthetic_recording,
)
from studyapp.replay.timeline import CORRECTION_CODES
from studyapp.study.folders import create_study
from studyapp.study.participants import enrol
from studyapp.study.schedule import schedule_rows

TA_WORDS = ("trusted", "held", "fresh", "adaptation", "repeated", "correction")


def _write(tmp_path: Path, name: str = "rec", **kw) -> Path:
    path = tmp_path / name
    write_synthetic_recording(path, SyntheticTrial(**kw))
    return path


def _truth(path: Path) -> dict:
    """The recording as the runner's own reader reads it, whole (the replay layer must agree with it)."""
    return read_recording(path)


# -- a sealed recording --------------------------------------------------------------------------------------------
def test_a_sealed_recording_opens_lazily_and_agrees_with_the_full_reader(tmp_path) -> None:
    path = _write(tmp_path, steps=120, end="safety_force")
    r = open_recording(path)
    assert r.integrity.status == "sealed" and r.integrity.warning is None
    assert r.recording.chunk_reads == 0  # the timeline read columns; no whole chunk (no cloud) yet
    truth = _truth(path)
    tel = truth["streams"]["telemetry"]
    tl = r.timeline
    np.testing.assert_array_equal(tl.t_s, tel["t_s"])
    np.testing.assert_allclose(tl.series["force"].values, np.linalg.norm(tel["tool_force_n"], axis=1))
    np.testing.assert_allclose(tl.series["ratio"].values, tel["dressing_ratio"])
    # a cloud is read when it is drawn, and it is the newest observed at or before the cursor
    t = 3.1
    k = r.cloud_index(t)
    clouds = truth["streams"]["clouds"]
    assert clouds["t_obs_s"][k] <= t < clouds["t_obs_s"][k + 1]
    np.testing.assert_array_equal(r.cloud(k), clouds["points_base"][k])
    assert r.recording.chunk_reads == 1


def test_the_end_is_marked_at_the_tick_it_happened(tmp_path) -> None:
    path = _write(tmp_path, steps=120, end="safety_force")
    r = open_recording(path)
    tl = r.timeline
    safety = next(e for e in _truth(path)["events"] if e["kind"] == "safety")
    end = tl.end
    assert end.reason == "safety_force" and end.recorded
    assert end.t_s == safety["t_s"]
    # the stop's own tick is not recorded (the loop stops before recording it): the last recorded one is
    assert end.tick == tl.ticks - 1 and tl.t_s[end.tick] < end.t_s
    assert "123.4 N" in end.text and "120 N" in end.text
    ends = [m for m in tl.marks if m.ends]
    assert [m.kind for m in ends] == ["safety"]
    lanes = {lane.key: lane for lane in tl.lanes(60, engineering=False)}
    col = tl.column(end.t_s, 60, tl.t_end_s)
    assert lanes["events"].cells[col] == "S" and lanes["events"].styles[col] == "end"


@pytest.mark.parametrize(
    ("end", "kind"),
    [("invalid_contact", "invalid_contact"), ("operator_stop", "operator_stop"), ("step_cap", None)],
)
def test_every_end_is_found_where_it_happened(tmp_path, end, kind) -> None:
    path = _write(tmp_path, steps=40, end=end, contact_at_s=1.8)
    tl = open_recording(path).timeline
    events = _truth(path)["events"]
    assert tl.end.reason == end
    if kind is None:  # no event of its own: the last tick recorded ended it
        assert tl.end.t_s == tl.t_s[-1] and tl.end.tick == tl.ticks - 1
        assert tl.lanes(50, engineering=False)[-1].cells[-1] == "■"
    else:
        cause = [e for e in events if e["kind"] == kind][-1]  # the contact that ended it, not the earlier one
        assert tl.end.t_s == cause["t_s"] and tl.end.tick == tl.tick_at(cause["t_s"])
        assert [m.t_s for m in tl.marks if m.ends] == [cause["t_s"]]
    early = [m for m in tl.marks if m.kind == "invalid_contact" and not m.ends]
    assert early and "does not end on it" in early[0].text


def test_the_cursor_shows_every_value_at_that_instant(tmp_path) -> None:
    path = _write(tmp_path, steps=60, end="step_cap")
    tl = open_recording(path).timeline
    tel = _truth(path)["streams"]["telemetry"]
    i = 130
    t = tel["t_s"][i] + 0.5 / CONTROL_RATE_HZ  # between two ticks: the earlier one's values
    got = {rd.label: rd.text for rd in tl.readings(t, engineering=True)}
    assert f"tick {i} " in got["time"]
    assert got["phase"] == ("motion" if tel["phase"][i] else "static insertion")
    assert got["force"].startswith(f"{np.linalg.norm(tel['tool_force_n'][i]):6.1f} / 120 N")
    assert got["moment"].startswith(f"{tel['joint_momentum_kgms'][i]:6.1f} / 20")
    assert got["ratio"] == f"{tel['dressing_ratio'][i]:.2f}"
    assert got["stall"].startswith(f"{tel['stall_s'][i]:6.1f} / 5 s")
    state = CORRECTION_CODES[int(tel["correction_state"][i])]
    assert got["corr."].startswith({"fresh": "fresh", "held": "held", "repeated": "repeated"}[state])


def test_next_and_previous_event_step_through_the_events_not_the_chunks(tmp_path) -> None:
    path = _write(tmp_path, steps=60, end="invalid_contact", contact_at_s=2.0)
    tl = open_recording(path).timeline
    times = [m.t_s for m in tl.events()]
    assert len(times) == 3  # the motion phase, the early contact, the ending one
    assert tl.next_event(0.0).t_s == times[0]
    assert tl.next_event(times[0]).t_s == times[1]
    assert tl.previous_event(times[2]).t_s == times[1]
    assert tl.next_event(times[-1]) is None and tl.previous_event(times[0]) is None


# -- interrupted and failing recordings --------------------------------------------------------------------------
def test_an_interrupted_recording_replays_up_to_its_last_whole_chunk_and_says_so(tmp_path) -> None:
    path = _write(tmp_path, steps=100, end="step_cap", chunk_rows=32)
    full = len(_truth(path)["streams"]["telemetry"]["t_s"])
    interrupt_recording(path, 4.0)
    r = open_recording(path)
    assert r.integrity.status == "interrupted"
    assert "INTERRUPTED" in r.integrity.warning and "last whole chunk" in r.integrity.warning
    tl = r.timeline
    assert tl.ticks < full and tl.ticks % 32 == 0 and tl.t_s[-1] <= 4.0
    assert not tl.end.recorded and tl.end.reason == "interrupted" and tl.end.tick == tl.ticks - 1
    assert "stops at" in tl.end.text
    assert r.recording.torn_events  # the kill's half line is skipped, the whole lines before it read
    assert [m.kind for m in tl.events()] == ["phase"]
    lane = tl.lanes(40, engineering=False)[-1]
    assert lane.cells[tl.column(tl.end.t_s, 40, tl.t_end_s)] == "┆"


def test_a_tampered_recording_is_shown_with_the_warning_never_silently(tmp_path) -> None:
    path = _write(tmp_path, steps=60, end="step_cap")
    before = open_recording(path).timeline.series["force"].values.copy()
    changed = tamper_recording(path)
    r = open_recording(path)
    assert r.integrity.status == "failed"
    assert r.integrity.warning == f"FAILS VERIFICATION: telemetry/{changed.name} does not match its checksum"
    after = r.timeline.series["force"].values
    assert len(after) == len(before) and not np.allclose(after, before)  # shown as it now is


def test_the_store_checksum_is_checked_too(tmp_path) -> None:
    path = _write(tmp_path, steps=20, end="step_cap")
    sha = json.loads((path / "MANIFEST.json").read_text())["sha256"]
    assert open_recording(path, expected_sha256=sha).integrity.status == "sealed"
    other = open_recording(path, expected_sha256="0" * 64).integrity
    assert other.status == "failed" and "checksum the store recorded" in other.detail
    (path / "MANIFEST.json").unlink()
    gone = open_recording(path, expected_sha256=sha).integrity
    assert gone.status == "failed" and "manifest was removed" in gone.detail
    assert open_recording(path).integrity.status == "interrupted"  # without the store's word: interrupted


# -- what older recordings lack ----------------------------------------------------------------------------------
def test_an_older_recording_says_not_recorded_and_derives_the_correction_state_exactly(tmp_path) -> None:
    new = open_recording(_write(tmp_path, "new", steps=80, end="step_cap", extended=True)).timeline
    old = open_recording(_write(tmp_path, "old", steps=80, end="step_cap", extended=False)).timeline
    for key in ("ratio", "stall", "late"):
        assert new.series[key].recorded and not old.series[key].recorded
        assert "not recorded" in old.series[key].note
    got = {rd.label: rd.text for rd in old.readings(3.0, engineering=True)}
    assert got["ratio"].startswith("not recorded (end: ") and got["stall"] == "not recorded"
    assert "late not recorded (" in got["loop"]
    # the same trial: the state derived from the adaptation stream is the one the new recording carries
    np.testing.assert_array_equal(old.series["correction"].values, new.series["correction"].values)
    assert "derived" in old.series["correction"].note
    lanes = {lane.key: lane for lane in old.lanes(50, engineering=True)}
    assert lanes["ratio"].cells.strip().startswith("not recorded")


def test_a_method_without_adaptation_reads_off(tmp_path) -> None:
    tl = open_recording(
        _write(tmp_path, steps=30, end="step_cap", use_adaptation=False, extended=False)
    ).timeline
    assert set(tl.series["correction"].values) == {CORRECTION_CODES.index("off")}


# -- blinding ------------------------------------------------------------------------------------------------------
def test_without_the_engineering_panel_nothing_tells_a_method_with_adaptation_from_one_without(
    tmp_path,
) -> None:
    with_ta = open_recording(_write(tmp_path, "ta", steps=60, end="step_cap", use_adaptation=True))
    without = open_recording(_write(tmp_path, "no", steps=60, end="step_cap", use_adaptation=False))

    def shown(r) -> list[str]:
        tl = r.timeline
        words = [lane.cells for lane in tl.lanes(70, engineering=False)]
        words += [rd.text for t in np.linspace(0, tl.t_end_s, 25) for rd in tl.readings(t, engineering=False)]
        words += [r.picture(t, 40, 20, engineering=False)[1] for t in (1.0, 3.0)]
        return words

    for r in (with_ta, without):
        text = " ".join(shown(r)).lower()
        assert not [w for w in TA_WORDS if w in text], text
        assert "synthetic" not in r.title  # the method (meta's "method") is never the title
    # and with the panel open the differences are there to see
    assert "fresh" in " ".join(rd.text for rd in with_ta.timeline.readings(0.5, engineering=True))
    assert "off" in " ".join(rd.text for rd in without.timeline.readings(0.5, engineering=True))
    region = with_ta.picture(3.0, 40, 20, engineering=True)
    assert "region orange" in region[1] and (region[0] == (255, 140, 0)).all(axis=2).any()
    assert not (with_ta.picture(3.0, 40, 20, engineering=False)[0] == (255, 140, 0)).all(axis=2).any()


# -- attempts of a study -----------------------------------------------------------------------------------------
@pytest.fixture
def study(tmp_path):
    s = create_study(tmp_path / "study", "canonical_motion", seed=7, actor="tester")
    enrol(s, sex="f", height_cm=165, arm_length_cm=70, simulated=True, actor="tester")
    yield s
    s.close()


def test_an_attempt_is_titled_by_its_participants_trial_number_as_the_session_shows_it(study) -> None:
    enrol(study, sex="m", height_cm=180, arm_length_cm=75, simulated=True, actor="tester")
    rows = schedule_rows(study, "P02")
    for row in (rows[0], rows[9]):
        assert row.trial_id != row.number  # the database id is not what the session shows
        r = open_attempt(study, add_synthetic_attempt(study, row.trial_id, SyntheticTrial(steps=40)))
        assert r.title.startswith(f"P02's trial {row.number} · "), r.title


def test_an_attempt_of_a_study_is_named_by_its_code_and_checked_against_the_store(study) -> None:
    row = schedule_rows(study, "P01")[0]
    stopped = add_synthetic_attempt(study, row.trial_id, SyntheticTrial(steps=60), state="interrupted")
    rerun = add_synthetic_attempt(study, row.trial_id, SyntheticTrial(steps=80, end="step_cap"))
    r = open_attempt(study, rerun)
    assert r.integrity.status == "sealed"
    assert f"method {row.method_code}" in r.title and row.method not in r.title
    assert "attempt 2/2" in r.title and "P01" in r.title
    both = open_trial(study, stopped)
    assert [a.info.attempt_id for a in both] == [stopped, rerun]
    assert both[0].integrity.status == "interrupted"
    with pytest.raises(UserError, match="no attempt 999"):
        open_attempt(study, 999)
    with pytest.raises(UserError, match="from 1 to"):
        open_attempt(study, 0)
    import shutil

    shutil.rmtree(study.path / r.info.recording_path)
    with pytest.raises(StateError, match="is missing"):
        open_attempt(study, rerun)


def fingerprint(folder: Path) -> tuple[dict[str, str], list[str]]:
    """Every file but the store's, and the store's rows (its WAL index changes on a mere read)."""
    files = {k: v for k, v in file_hashes(folder).items() if not k.startswith("study.db")}
    return files, sqlite_dump(folder)


def test_replay_reads_only(study, tmp_path) -> None:
    row = schedule_rows(study, "P01")[0]
    a = add_synthetic_attempt(study, row.trial_id, SyntheticTrial(steps=60, end="safety_force"))
    before = fingerprint(study.path)
    r = open_attempt(study, a)
    for t in np.linspace(0, r.timeline.t_end_s, 30):
        r.timeline.readings(t, engineering=True)
        r.picture(t, 30, 20, engineering=True)
    from studyapp.replay.figure import write_html

    write_html(r, tmp_path / "page.html", engineering=True)
    assert fingerprint(study.path) == before


# -- a recording the real runner wrote -------------------------------------------------------------------------
def _runner_fakes():
    spec = importlib.util.spec_from_file_location(
        "runner_fakes", Path(__file__).parent / "runner" / "conftest.py"
    )
    mod = importlib.util.module_from_spec(spec)
    sys.modules["runner_fakes"] = mod  # dataclasses look their module up
    spec.loader.exec_module(mod)
    return mod


def test_a_recording_of_the_real_runner_replays_with_its_safety_stop_at_its_tick(study) -> None:
    from studyapp.runner.trial import TrialRunner
    from studyapp.store.models import SafetyEvent

    fakes = _runner_fakes()
    world = fakes.FakeWorld(faults=fakes.Faults(force_spike_at_s=0.5))
    runner = TrialRunner(study, world, fakes.loader_for(fakes.TowardShoulder()),
                         lambda scenario, backend, **kw: fakes.MeanShiftAdapter(**kw), operator="tester")  # fmt: skip
    trial = next(r.trial_id for r in schedule_rows(study, "P01") if r.method == "ours")
    res = runner.run_trial(trial)
    assert res.termination_reason == "safety_force"
    r = open_attempt(study, res.attempt_id)
    assert r.integrity.status == "sealed"
    with study.read() as s:
        stop = s.query(SafetyEvent).filter_by(attempt_id=res.attempt_id).one()
        stop_t, stop_value = stop.t_s, stop.value
    tl = r.timeline
    assert tl.end.reason == "safety_force" and tl.end.t_s == pytest.approx(stop_t)
    assert tl.end.tick == tl.tick_at(stop_t) and tl.t_s[tl.end.tick] < stop_t
    assert f"{stop_value:.1f}" in tl.end.text
    # the recording has no per-tick state yet: derived from its adaptation stream, trusted at every tick
    codes = set(tl.series["correction"].values.tolist())
    assert codes <= {CORRECTION_CODES.index(s) for s in ("fresh", "held", "repeated", "stale")} and codes
    img, caption = r.picture(tl.end.t_s, 40, 20, engineering=True)
    assert img is not None and "not recorded" in caption  # the region: not in this recording


# -- import hygiene ----------------------------------------------------------------------------------------------
def test_the_replay_layer_never_loads_textual_and_matplotlib_only_for_a_figure() -> None:
    code = (
        "import sys\nimport studyapp.replay, studyapp.replay.synthetic, studyapp.cli.replay\n"
        "a = sorted(m for m in ('textual', 'matplotlib') if m in sys.modules)\n"
        "import studyapp.replay.figure\nb = 'textual' in sys.modules\nprint(a, b)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[] False"


def test_a_trial_shorter_than_its_lane_draws_without_gaps(tmp_path) -> None:
    # 16 ticks on 70 columns: each bin inside a tick's period shows that tick (an early end is a short trial)
    tl = open_recording(_write(tmp_path, steps=4, end="operator_stop", points=64)).timeline
    assert tl.ticks == 15
    lanes = {lane.key: lane for lane in tl.lanes(70, engineering=True)}
    end_col = tl.column(tl.t_s[-1] + tl.period_s, 70, tl.t_end_s)
    for key in ("phase", "force", "momentum", "loop"):
        assert " " not in lanes[key].cells[:end_col], (key, lanes[key].cells)
    assert lanes["events"].cells[tl.column(tl.end.t_s, 70, tl.t_end_s)] == "O"
