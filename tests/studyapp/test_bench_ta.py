"""`studyapp bench ta` runs end to end and reports both pipelines on the same frames (no timing asserts)."""

from __future__ import annotations

import argparse

from studyapp.bench import ta


def test_bench_reports_both_pipelines_and_their_agreement():
    parser = argparse.ArgumentParser()
    ta.add_arguments(parser)
    args = parser.parse_args(["--frames", "8", "--warmup", "0"])
    result = ta.run(args)
    for name in ("fast", "reference"):
        step = result[name]["step"]
        assert step["n"] == 8 and 0 < step["p50_ms"] <= step["p95_ms"] <= step["p99_ms"] <= step["max_ms"]
        assert 0.0 <= result[name]["roi_purity_mean"] <= 1.0
    assert 0.0 <= result["roi_iou"]["min"] <= result["roi_iou"]["mean"] <= 1.0
    assert result["machine"]["cpu_count"] >= 1
    text = ta.format_text(result)
    assert "p99" in text and "IoU" in text
