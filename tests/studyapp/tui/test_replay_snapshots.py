"""The replay screen pinned with pytest-textual-snapshot at 80x24 and 120x40, from fixed recordings (seeded, written
by the runner's own Recorder): one attempt that ended on a safety stop (blinded: codes only, the adaptation behind
the engineering panel), and a trial's interrupted attempt above its re-run (the panel open). The cloud is drawn in
half-blocks (the terminal's own choice varies). Update after an intended change with
`pytest tests/studyapp/tui/test_replay_snapshots.py --snapshot-update`."""

from __future__ import annotations

import asyncio
import time

import pytest
from textual_image.widget import HalfcellImage

from studyapp.replay.synthetic import SyntheticTrial, add_synthetic_attempt
from studyapp.study.folders import create_study
from studyapp.study.participants import enrol
from studyapp.study.schedule import schedule_rows
from studyapp.tui.app import StudyApp
from studyapp.tui.screens.replay import ReplayScreen

SIZES = [(80, 24), (120, 40)]


@pytest.fixture(autouse=True)
def _halfcells(monkeypatch) -> None:
    monkeypatch.setattr(ReplayScreen, "cloud_widget", HalfcellImage)


@pytest.fixture
def recorded(tmp_path):
    s = create_study(tmp_path / "study", "canonical_motion", seed=7, actor="tester")
    enrol(s, sex="f", height_cm=165, arm_length_cm=70, simulated=True, actor="tester")
    rows = schedule_rows(s, "P01")
    ids = {
        "stop": [add_synthetic_attempt(s, rows[0].trial_id, SyntheticTrial(steps=120, end="safety_force",
                                                                              contact_at_s=2.5, seed=1))],
        "rerun": [
            add_synthetic_attempt(s, rows[1].trial_id, SyntheticTrial(steps=120, chunk_rows=16, seed=2),
                                  state="interrupted"),
            add_synthetic_attempt(s, rows[1].trial_id, SyntheticTrial(steps=150, end="dressing_complete", seed=3)),
        ],
    }  # fmt: skip
    yield s, ids
    s.close()


def _open(ids: list[int], *, blinded: bool, keys: tuple[str, ...] = ()):
    async def run_before(pilot) -> None:
        screen = ReplayScreen(pilot.app.study, ids, blinded=blinded, open_engineering=lambda: True)
        pilot.app.push_screen(screen)
        # loaded (a worker thread) and drawn once (after the first refresh: the picture is made)
        await _until(lambda: screen.replays and screen._shown_picture is not None, "the replay drawn")
        await pilot.press(*keys)
        if "e" in keys:  # the panel opens from a worker, once its callback said yes
            await _until(lambda: screen.engineering, "the engineering panel")
        await pilot.pause()

    return run_before


async def _until(condition, what: str, timeout_s: float = 20.0) -> None:
    end = time.monotonic() + timeout_s
    while not condition():
        assert time.monotonic() < end, f"timed out after {timeout_s:g} s waiting for {what}"
        await asyncio.sleep(0.05)


CASES = {
    "stop-blinded": ("stop", True, ("p",)),  # the invalid contact before the stop: the cursor on an event
    "rerun-engineering": ("rerun", True, ("e", "down")),
}


@pytest.mark.parametrize("size", SIZES, ids=lambda s: f"{s[0]}x{s[1]}")
@pytest.mark.parametrize("case", list(CASES))
def test_replay_screen(snap_compare, recorded, case, size) -> None:
    study, ids = recorded
    which, blinded, keys = CASES[case]
    app = StudyApp(study, operator="JS", simulated_backend=False)
    assert snap_compare(app, terminal_size=size, run_before=_open(ids[which], blinded=blinded, keys=keys))
