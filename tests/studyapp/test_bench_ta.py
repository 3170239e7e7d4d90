"""`studyapp bench ta` runs end to end and reports both pipelines on the same frames (no timing asserts)."""

from __future__ import annotations

import argparse

import pytest

from studyapp.bench import ta


def test_iou_of_two_index_sets() -> None:
    assert ta._iou([1, 2, 3], [2, 3, 4]) == pytest.approx(0.5)
    assert ta._iou([5, 6], [6, 5]) == 1.0
    assert ta._iou([1], [2]) == 0.0
    assert ta._iou([], []) == 1.0


def test_bench_reports_both_pipelines_and_their_agreement():
    parser = argparse.ArgumentParser()
    ta.add_arguments(parser)
    args = parser.parse_args(["--frames", "8", "--warmup", "0"])
    result = ta.run(args)
    for name in ("fast", "reference"):
        step = result[name]["step"]
        assert step["n"] == 8 and 0 < step["p50_ms"] <= step["p95_ms"] <= step["p99_ms"] <= step["max_ms"]
        # both regions of interest lie in the band at the garment boundary (measured: 0.999 and 0.991)
        assert result[name]["roi_purity_mean"] >= 0.95
    # The run-time field's regions agree with the reference's on the same frames (these 8 seeded frames:
    # median IoU 0.94, mean 0.87 with one frame at 0.47). A k-NN heat step at ten times or a third of the
    # diffusion time, with k = 3, or from the wrong source point scores a median of 0.04-0.43.
    iou = result["roi_iou"]
    assert iou["median"] >= 0.9 and iou["mean"] >= 0.8
    assert 0.0 <= iou["min"] <= iou["mean"] <= 1.0
    assert result["machine"]["cpu_count"] >= 1
    # where a step's time goes: every stage, and the run-time field's own parts, which add up to the field
    fast = result["fast"]["stage_p50_ms"]
    assert set(ta.STAGES) <= set(fast) and all(fast[s] >= 0 for s in ta.STAGES)
    parts = sum(fast[f"field_{p}"] for p in ta.FIELD_PARTS)
    assert 0 < parts <= 1.5 * fast["field"]
    assert set(result["targets"]) == {"p50_le_3ms", "p99_le_6ms", "ratio_ge_10x", "mean_iou_ge_0_9"}
    text = ta.format_text(result)
    assert "p99" in text and "IoU" in text and "field by part" in text
