"""`studyapp replay --out x.html` in headless Chromium: the page draws its timeline and its cloud frames (Debian's
`chromium`, which `./dev` installs; skipped where there is none)."""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
from cli_support import cli
from PIL import Image

from studyapp.replay.synthetic import SyntheticTrial, add_synthetic_attempt
from studyapp.study.folders import create_study
from studyapp.study.participants import enrol
from studyapp.study.schedule import schedule_rows

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
pytestmark = pytest.mark.skipif(CHROMIUM is None, reason="no chromium here (./dev installs Debian's)")


def _chromium(tmp_path: Path, *args: str) -> subprocess.CompletedProcess:
    profile = tmp_path / f"profile-{len(list(tmp_path.glob('profile-*')))}"  # a fresh one each run
    cmd = [CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
           "--disable-component-update", "--disable-sync", "--no-first-run", f"--user-data-dir={profile}", *args]  # fmt: skip
    return subprocess.run(cmd, capture_output=True, text=True, timeout=120)


@pytest.fixture
def page(tmp_path, capsys) -> Path:
    s = create_study(tmp_path / "study", "canonical_motion", seed=7, actor="tester")
    enrol(s, sex="f", height_cm=165, arm_length_cm=70, simulated=True, actor="tester")
    a = add_synthetic_attempt(
        s, schedule_rows(s, "P01")[0].trial_id, SyntheticTrial(steps=60, end="invalid_contact")
    )
    s.close()
    out = tmp_path / "replay.html"
    code, _, err = cli(capsys, "replay", "--study", tmp_path / "study", "--attempt", a, "--out", out)
    assert code == 0, err
    return out


def test_the_page_renders_its_timeline_and_cloud_frames_in_chromium(page, tmp_path) -> None:
    # The page's own script records, once loaded, whether the browser decoded each image (naturalWidth > 0).
    dom = _chromium(tmp_path, "--virtual-time-budget=5000", "--dump-dom", page.as_uri())
    assert dom.returncode == 0, dom.stderr[-2000:]
    body = dom.stdout[dom.stdout.index("<body") :].split(">", 1)[0]
    assert 'data-timeline="drawn"' in body, body
    frames = int(body.split('data-cloud-frames="')[1].split('"')[0])
    assert frames >= 1
    # and on screen: the timeline's motion-phase shading and a cloud frame's dark background are drawn
    shot = tmp_path / "shot.png"
    res = _chromium(
        tmp_path, "--window-size=1280,2200", "--hide-scrollbars", f"--screenshot={shot}", page.as_uri()
    )
    assert res.returncode == 0 and shot.exists(), res.stderr[-2000:]
    px = np.asarray(Image.open(shot).convert("RGB")).reshape(-1, 3)
    count = {name: int((px == rgb).all(axis=1).sum()) for name, rgb in
             {"motion shading": (242, 230, 255), "cloud background": (18, 20, 28)}.items()}  # fmt: skip
    assert count["motion shading"] > 5000 and count["cloud background"] > 5000, count
