"""`studyapp sim snapshot|trial` and `studyapp bench sim`, run for real on the fast tier (small)."""

from __future__ import annotations

import json

import pytest

from studyapp.cli import main


def test_snapshot_writes_a_png(tmp_path, capsys) -> None:
    out = tmp_path / "snap.png"
    assert main(["sim", "snapshot", "--out", str(out), "--tier", "fast", "--step", "40", "--width", "160",
                 "--height", "120", "--garment", "vest"]) == 0  # fmt: skip
    data = out.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 20_000
    assert "points in the crop box" in capsys.readouterr().out


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--garment", "toga"], "--garment"),
        (["--tier", "medium"], "--tier"),
        (["--motion", "moonwalk"], "--motion"),
        (["--step", "9999"], "--step"),
    ],
)
def test_snapshot_rejects_bad_input_with_exit_2(tmp_path, capsys, argv, message) -> None:
    assert main(["sim", "snapshot", "--out", str(tmp_path / "x.png"), *argv]) == 2
    assert message in capsys.readouterr().err


def test_trial_reports_the_ground_truth_outcome(capsys) -> None:
    assert main(["sim", "trial", "--tier", "fast", "--garment", "shirt", "--json", "--max-steps", "200"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["dressed"] and result["tier"] == "fast" and result["dressing_ratio"] > 0.9
    assert main(["sim", "trial", "--tier", "fast", "--json", "--lateral-offset-m", "0.12"]) == 0
    assert not json.loads(capsys.readouterr().out)["dressed"]


def test_bench_sim_reports_the_split(capsys) -> None:
    assert main(["bench", "sim", "--tier", "fast", "--steps", "20", "--json"]) == 0
    r = json.loads(capsys.readouterr().out)
    t = r["trial"]
    assert t["steps"] == 20 and t["tier"] == "fast"
    parts = t["physics_s"] + t["render_s"] + t["point_cloud_s"] + t["other_s"]
    assert parts == pytest.approx(t["wall_s"], rel=0.05)
    assert r["machine"]["cpu_count"] >= 1 and t["trials_per_hour_all_cores_estimate"] > 0
    assert main(["bench", "sim", "--tier", "fast", "--steps", "5"]) == 0
    assert "rendering" in capsys.readouterr().out
