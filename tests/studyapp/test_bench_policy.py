"""`studyapp bench policy` times every requested method's registered network, Diff-MPC's planner included."""

from __future__ import annotations

import json

from studyapp.cli import main


def test_bench_policy_reports_chunk_latency_per_method(capsys, tmp_path, monkeypatch) -> None:
    monkeypatch.setenv("STUDYAPP_ONNX_CACHE", str(tmp_path))  # the exported denoisers, not the user's cache
    args = ["bench", "policy", "--methods", "diff_mpc", "dp3", "--reps", "3", "--points", "256"]
    assert main([*args, "--threads", "1", "--json", "--no-cuda"]) == 0
    out = json.loads(capsys.readouterr().out)
    methods = out["methods"]
    assert set(methods) == {"diff_mpc", "dp3"}
    for key, horizon in (("diff_mpc", 3), ("dp3", 8)):
        cpu = methods[key]["cpu"]
        assert cpu["n"] == 3 and 0 < cpu["p50_ms"] <= cpu["p95_ms"]
        assert cpu["actions_per_call"] == horizon == methods[key]["inference"]["horizon_T_p"]
    # what a plan costs is recorded with it: the planner's budget
    inference = methods["diff_mpc"]["inference"]
    assert inference["planner"] == "cem" and inference["mpc_samples"] * inference["mpc_iterations"] > 0
    assert out["machine"]["torch_threads"] == 1
    # where the time goes, by stage, for the diffusion policies
    stages = methods["dp3"]["cpu"]["stage_p50_ms"]
    assert set(stages) == {"preprocess", "encode", "denoise", "postprocess"}
    assert stages["denoise"] > 0 and sum(stages.values()) <= methods["dp3"]["cpu"]["p95_ms"] * 1.5
