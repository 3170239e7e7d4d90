"""`studyapp bench policy` times every requested method's registered network, Diff-MPC's planner included."""

from __future__ import annotations

import json

from studyapp.cli import main


def test_bench_policy_reports_chunk_latency_per_method(capsys) -> None:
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
