"""bench motion: every method meets the same scenarios, the cells count what happened, and the expert runs
through the real runner as a policy."""

from __future__ import annotations

import argparse
from pathlib import Path

import pytest

from studyapp.bench import BENCHES
from studyapp.bench import motion as bench_motion
from studyapp.errors import UserError


def _args(**kw) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    bench_motion.add_arguments(parser)
    args = parser.parse_args([])
    for k, v in kw.items():
        setattr(args, k, v)
    return args


def test_registered_with_the_issue_defaults() -> None:
    assert BENCHES["motion"][0] == "studyapp.bench.motion"
    args = _args()
    assert args.speeds == [0.0, 1.0, 2.0] and args.tier == "fast"
    assert {"expert", "expert_static_plan", "ours", "ours_no_ta", "dp3", "dp3_ta"} == set(args.methods)


def test_every_method_gets_the_same_scenarios(tmp_path: Path) -> None:
    from studyapp.runner.session import enrol_virtual_participants
    from studyapp.study.folders import create_study

    picked = {}
    for method in ("ours", "dp3"):
        study = create_study(tmp_path / method, bench_motion.PROTOCOL, 5, actor="t")
        with study:
            enrol_virtual_participants(study, actor="t")
            rows = bench_motion.scenario_rows(study, 3, [0.0, 2.0], method)
        assert [r.method for _, r in rows] == [method] * 6
        assert [r.params["speed_rad_s"] for _, r in rows] == [0.0] * 3 + [2.0] * 3
        picked[method] = [(r.garment, r.motion, r.motion_seed, r.params["shoulder_deg"]) for _, r in rows]
    assert picked["ours"] == picked["dp3"]
    assert len(set(picked["ours"])) == 6  # six different scenarios


def test_a_few_scenarios_already_span_the_body_models(tmp_path: Path) -> None:
    from studyapp.runner.session import enrol_virtual_participants
    from studyapp.study.folders import create_study

    study = create_study(tmp_path / "s", bench_motion.PROTOCOL, 1, actor="t")
    with study:
        enrol_virtual_participants(study, actor="t")
        rows = bench_motion.scenario_rows(study, 8, [1.0], "ours")
    bodies = [r.params["body_model"] for _, r in rows]
    # the schedule lists 18 male_slim conditions at 1 rad/s before any other body (seed 1); taken in turn
    assert len(set(bodies[:4])) == 4 and len(set(bodies)) == 4, bodies
    assert all(bodies.count(b) == 2 for b in set(bodies)), bodies


def test_cells_count_ratio_insertion_completion_ends_and_flags() -> None:
    def trial(method, speed, reason, ratio, inserted, beyond=False, contacts=0):
        return {"method": method, "speed_rad_s": speed, "termination_reason": reason, "dressing_ratio": ratio,
                "insertion_success": inserted, "garment_dislodged": False, "beyond_robot": beyond,
                "invalid_contacts": contacts, "contact_kinds": {"gripper_body": contacts} if contacts else {}}  # fmt: skip

    cells = bench_motion.cells(
        [
            trial("ours", 1.0, "dressing_complete", 0.94, True),
            trial("ours", 1.0, "step_cap", 0.2, True, contacts=2),
            trial("ours", 1.0, "safety_force", 0.0, False, beyond=True),
            trial("dp3", 1.0, "step_cap", 0.0, False),
        ]
    )
    ours = next(c for c in cells if c["method"] == "ours")
    assert ours["n"] == 3 and ours["completed"] == 1
    assert ours["mean_ratio"] == pytest.approx((0.94 + 0.2) / 3)
    assert ours["insertion_rate"] == pytest.approx(2 / 3)
    assert ours["ends"] == {"dressing_complete": 1, "step_cap": 1, "safety_force": 1}
    assert ours["trials_with_invalid_contact"] == 1 and ours["invalid_contact_kinds"] == {"gripper_body": 2}
    assert ours["beyond_robot"] == 1 and ours["mean_ratio_followable"] == pytest.approx(0.57)
    assert next(c for c in cells if c["method"] == "dp3")["n"] == 1


def _rows(method: str, speed: float, ratios: list[float]) -> list[dict]:
    return [{"method": method, "speed_rad_s": speed, "scenario": i, "dressing_ratio": r, "insertion_success": r > 0}
            for i, r in enumerate(ratios)]  # fmt: skip


def test_paired_differences_match_scenario_for_scenario_with_the_paired_t_interval() -> None:
    import numpy as np
    from scipy import stats

    a, b = [1.0, 0.8, 0.5, 1.0], [0.9, 0.8, 0.2, 0.6]
    trials = _rows("ours", 1.0, a) + _rows("ours_no_ta", 1.0, b) + _rows("ours", 2.0, [0.5, 0.7])
    trials += _rows("ours_no_ta", 2.0, [0.4, 0.6]) + _rows("ours_no_ta", 0.0, [1.0])  # no Ours at 0: no pair
    rows = bench_motion.paired(trials, "ours", "ours_no_ta")
    assert [r["speed_rad_s"] for r in rows] == [1.0, 2.0]
    one = rows[0]
    d = np.subtract(a, b)
    half = stats.t.ppf(0.975, len(d) - 1) * d.std(ddof=1) / np.sqrt(len(d))
    assert one["n"] == 4 and one["mean_diff"] == pytest.approx(d.mean())
    assert one["ci95"] == pytest.approx([d.mean() - half, d.mean() + half])
    assert (one["a_better"], one["b_better"]) == (3, 0)
    # the same difference in every scenario: no spread, the interval is the difference
    assert rows[1]["mean_diff"] == pytest.approx(0.1) and rows[1]["ci95"] == pytest.approx([0.1, 0.1])


def test_figure_is_the_reports_fig5_of_the_policy_methods(tmp_path: Path) -> None:
    trials = (
        _rows("ours", 0.0, [1.0, 1.0]) + _rows("ours", 1.0, [0.9, 0.4]) + _rows("expert", 1.0, [1.0, 1.0])
    )
    trials += _rows("dp3", 0.0, [1.0, 0.8]) + _rows("dp3", 1.0, [0.3, 0.2])
    out = bench_motion.draw_fig5(trials, tmp_path / "fig5.png")
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and out.stat().st_size > 10_000
    with pytest.raises(UserError, match="--figure"):
        bench_motion.draw_fig5(_rows("expert", 1.0, [1.0]), tmp_path / "none.png")


def test_refuses_unknown_methods_and_speeds() -> None:
    with pytest.raises(UserError, match="--speeds"):
        bench_motion.run(_args(speeds=[0.5]))
    with pytest.raises(UserError, match="--trials"):
        bench_motion.run(_args(trials=0))
    with pytest.raises(UserError, match="--figure"):
        bench_motion.run(_args(figure=Path("fig5.txt"), trials=1, speeds=[0.0]))
    with pytest.raises(UserError, match="moonwalker"):
        bench_motion.run(_args(methods=["moonwalker"], trials=1, speeds=[0.0]))


@pytest.mark.slow
def test_expert_dresses_a_still_arm_through_the_runner() -> None:
    # ~20-40 s: the scripted expert as the runner's policy, one action per chunk, on the first still scenario
    out = bench_motion.run(_args(trials=1, speeds=[0.0], methods=["expert"]))
    (cell,) = out["cells"]
    assert cell["method"] == "expert" and cell["n"] == 1 and cell["speed_rad_s"] == 0.0
    assert cell["ends"] == {"dressing_complete": 1} and cell["insertion_rate"] == 1.0
    assert cell["mean_ratio"] > 0.9
    (t,) = out["trials"]
    assert t["peak_hand_mps"] == 0.0 and not t["beyond_robot"]


def test_the_ta_overrides_make_a_protocol_that_records_them(tmp_path: Path) -> None:
    from protocols.schema import load_protocol

    assert bench_motion.adaptation_overrides(_args()) == {}
    assert bench_motion.protocol_with_adaptation(bench_motion.PROTOCOL, {}, tmp_path) == bench_motion.PROTOCOL
    over = bench_motion.adaptation_overrides(_args(rho=0.25, max_region_speed=0.0))
    assert over == {"rho": 0.25, "max_region_speed_m_s": 0.0}
    path = bench_motion.protocol_with_adaptation(bench_motion.PROTOCOL, over, tmp_path)
    spec = load_protocol(path).spec
    base = load_protocol(bench_motion.PROTOCOL).spec
    assert spec.control.adaptation.overrides() == {**base.control.adaptation.overrides(), **over}
    assert spec.design == base.design  # the same scenarios
    # a second override replaces the first table (a TOML table may not be given twice)
    (tmp_path / "again").mkdir()
    again = bench_motion.protocol_with_adaptation(path, {"rho": 0.4}, tmp_path / "again")
    assert load_protocol(again).spec.control.adaptation.rho == 0.4


def test_the_tuning_seed_is_kept_apart_from_the_evaluations() -> None:
    from studyapp.default_study import DEFAULT_SEED

    assert bench_motion.TUNING_SEED not in (_args().seed, DEFAULT_SEED)


def test_skip_extends_a_sweep_with_the_next_scenarios(tmp_path: Path) -> None:
    from studyapp.runner.session import enrol_virtual_participants
    from studyapp.study.folders import create_study

    study = create_study(tmp_path / "s", bench_motion.PROTOCOL, 5, actor="t")
    with study:
        enrol_virtual_participants(study, actor="t")
        first = bench_motion.scenario_rows(study, 4, [1.0], "ours")
        head = bench_motion.scenario_rows(study, 2, [1.0], "ours")
        rest = bench_motion.scenario_rows(study, 2, [1.0], "ours", skip=2)
        both_speeds = bench_motion.scenario_rows(study, 2, [0.0, 1.0], "ours", skip=2)
    assert [r.trial_id for _, r in head + rest] == [r.trial_id for _, r in first]
    # a condition keeps its number in every run, whatever the skip and the speeds asked for: runs merge
    assert [n for n, _ in first] == [0, 1, 2, 3]
    assert [n for n, _ in rest] == [2, 3]
    assert [(r.params["speed_rad_s"], n) for n, r in both_speeds] == [
        (0.0, 2),
        (0.0, 3),
        (1.0, 2),
        (1.0, 3),
    ]
    assert [r.trial_id for _, r in both_speeds[2:]] == [r.trial_id for _, r in rest]


def test_registration_counts_split_the_untrusted_by_the_check_that_rejected_them(tmp_path: Path) -> None:
    import numpy as np

    (tmp_path / "adaptation").mkdir()
    np.savez(
        tmp_path / "adaptation" / "000000.npz",
        t_s=np.array([0.0, 1.0, 1.1, 1.2, 1.3, 1.4, 1.5]),
        trusted=np.array([True, True, False, False, False, False, False]),
        lambda_=np.array([1.0, 0.5, 1.0, 1.0, 1.0, 1.0, 1.0]),
        # the last: a region of 5 points, never registered (the adapter records it as not converged, fitness 0)
        converged=np.array([True, True, False, True, True, True, False]),
        fitness=np.array([1.0, 1.0, 1.0, 0.3, 0.9, 0.9, 0.0]),
        rmse_m=np.array([0.001, 0.001, 0.001, 0.001, 0.02, 0.001, np.nan]),
        roi_size=np.array([96, 96, 96, 96, 96, 96, 5]),
    )
    c = bench_motion._registration_counts(tmp_path, t_motion_s=0.5)
    assert (c["registrations"], c["untrusted"], c["registrations_motion"], c["untrusted_motion"]) == (
        7,
        5,
        6,
        5,
    )
    assert c["bounded_motion"] == 1
    assert c["untrusted_motion_by"] == {
        "too_few_points": 1,
        "not_converged": 1,
        "few_inliers": 1,
        "rmse": 1,
        "other": 1,
    }


def test_checkpoints_must_be_a_folder_of_checkpoints(tmp_path: Path) -> None:
    with pytest.raises(UserError, match="--checkpoints"):
        bench_motion.run(_args(checkpoints=tmp_path / "nowhere", trials=1, speeds=[0.0]))
    (tmp_path / "empty").mkdir()
    with pytest.raises(UserError, match="--checkpoints"):
        bench_motion.run(_args(checkpoints=tmp_path / "empty", trials=1, speeds=[0.0]))


@pytest.mark.slow
def test_a_folder_of_checkpoints_runs_in_place_of_the_bundled_ones(tmp_path: Path) -> None:
    # ~20-40 s: one still-arm BC-LSTM trial on a re-saved copy of the bundled weights (the same network, another
    # file, so another sha256): the trial must run the folder's file, not the bundled one
    import hashlib

    import torch

    from studyapp.runner.methods import BUNDLED_DIR

    own = tmp_path / "own"
    own.mkdir()
    ckpt = torch.load(BUNDLED_DIR / "bc_lstm.pt", map_location="cpu", weights_only=False)
    torch.save({**ckpt, "note": "re-saved for a test"}, own / "bc_lstm.pt")
    sha = hashlib.sha256((own / "bc_lstm.pt").read_bytes()).hexdigest()
    assert sha != hashlib.sha256((BUNDLED_DIR / "bc_lstm.pt").read_bytes()).hexdigest()
    out = bench_motion.run(_args(checkpoints=own, trials=1, speeds=[0.0], methods=["bc_lstm"]))
    (t,) = out["trials"]
    assert t["checkpoint_sha256"] == sha and out["checkpoints"] == str(own)
    assert "checkpoints from" in bench_motion.format_text(out)


def test_tasks_split_each_methods_scenarios_in_the_sweeps_numbering() -> None:
    args = _args(methods=["ours", "dp3"], speeds=[0.0, 1.0], trials=3, skip=2)
    tasks = bench_motion.make_tasks(args, workers=1)  # 12 trials, 1 worker: about 4 tasks, at most 3 each
    assert [t.method for t in tasks] == ["ours", "ours", "dp3", "dp3"]
    assert tasks[0].scenarios == ((0.0, 2), (0.0, 3), (0.0, 4)) and tasks[1].scenarios == (
        (1.0, 2),
        (1.0, 3),
        (1.0, 4),
    )
    assert tasks[0].settings["skip"] == 2 and tasks[0].settings["speeds"] == [0.0, 1.0]
    # every scenario of every method in exactly one task, whatever the workers
    for workers in (1, 2, 64):
        got = sorted((t.method, s) for t in bench_motion.make_tasks(args, workers) for s in t.scenarios)
        assert got == sorted((m, (v, n)) for m in ("ours", "dp3") for v in (0.0, 1.0) for n in (2, 3, 4))
    big = bench_motion.make_tasks(_args(methods=["ours"], trials=60), workers=1)
    assert max(len(t.scenarios) for t in big) == bench_motion.MAX_PER_TASK


def test_engine_arguments_are_checked_before_anything_runs() -> None:
    with pytest.raises(UserError, match="--workers"):
        bench_motion.run(_args(workers=0, trials=1, speeds=[0.0]))
    with pytest.raises(UserError, match="--address"):
        bench_motion.run(_args(address="ray://head:10001", trials=1, speeds=[0.0]))


@pytest.mark.slow
def test_a_local_pool_gives_the_rows_of_one_process_and_a_stop_scores_the_ratio_it_reached() -> None:
    # ~40-60 s on 2 cores: Ours w/o TA on the first two 1 rad/s scenarios of seed 1 (one dresses in ~13 s, the
    # other ends in a protective stop in ~3 s), in this process and as two tasks on a pool of two workers
    serial = bench_motion.run(_args(trials=2, speeds=[1.0], methods=["ours_no_ta"]))
    pooled = bench_motion.run(_args(trials=2, speeds=[1.0], methods=["ours_no_ta"], workers=2))
    assert (serial["engine"], pooled["engine"], pooled["tasks"]) == ("process", "local", 2)

    def strip(rows):
        return [{k: v for k, v in t.items() if k != "wall_s"} for t in rows]

    assert strip(pooled["trials"]) == strip(serial["trials"])
    assert [t["scenario"] for t in pooled["trials"]] == [0, 1]
    assert pooled["cells"] == serial["cells"]
    # the robot's own protective stop (120 N / 20 kg m/s) ends the trial as a failure scored where it stopped
    stopped = [t for t in serial["trials"] if t["termination_reason"] in ("protective_stop", "safety_force")]
    assert stopped, [t["termination_reason"] for t in serial["trials"]]
    assert all(t["insertion_success"] and 0.0 < t["dressing_ratio"] < 1.0 for t in stopped)


def test_cells_group_the_ends_as_fig5s_table_and_count_tas_trusted_registrations_per_speed() -> None:
    def trial(method, reason, ratio, reg=0, untrusted=0, by=None):
        return {"method": method, "speed_rad_s": 1.0, "termination_reason": reason, "dressing_ratio": ratio,
                "insertion_success": True, "garment_dislodged": False, "beyond_robot": False, "invalid_contacts": 0,
                "contact_kinds": {}, "registrations_motion": reg, "untrusted_motion": untrusted,
                "untrusted_motion_by": by or {}}  # fmt: skip

    trials = [
        trial("ours", "dressing_complete", 1.0, 100, 10, {"too_few_points": 6, "rmse": 4}),
        trial("ours", "protective_stop", 0.3, 50, 30, {"too_few_points": 20, "not_converged": 10}),
        trial("ours", "safety_force", 0.2),
        trial("ours", "step_cap", 0.6),
        trial("ours", "stall", 0.5),
        trial("ours", "garment_dislodged", 0.1),
        trial("ours_no_ta", "simulator_fault", 0.0),
    ]
    ours, no_ta = sorted(bench_motion.cells(trials), key=lambda c: c["method"])
    assert ours["end_classes"] == {"dressed": 1, "stop": 2, "stall": 1, "step_cap": 1, "contact": 0,
                                   "dislodged": 1, "other": 0}  # fmt: skip
    assert no_ta["end_classes"]["other"] == 1 and no_ta["trusted_share_motion"] is None
    # the stopped trials count at the ratio they reached, not as zero
    assert ours["mean_ratio"] == pytest.approx((1.0 + 0.3 + 0.2 + 0.6 + 0.5 + 0.1) / 6)
    assert ours["registrations_motion"] == 150 and ours["trusted_share_motion"] == pytest.approx(110 / 150)
    assert ours["untrusted_motion_by"] == {"too_few_points": 26, "rmse": 4, "not_converged": 10}
    text = bench_motion.format_text(
        {
            "trials_per_speed": 6,
            "tier": "fast",
            "seed": 1,
            "wall_s": 1.0,
            "tcp_limit_mps": 1.0,
            "cells": [ours, no_ta],
            "engine": "local",
            "workers": 2,
            "tasks": 3,
        }
    )
    assert "(local engine, 2 workers, 3 tasks)" in text and "dressed    stop   stall     cap contact" in text
    line = next(x for x in text.splitlines() if "of 150 trusted" in x)
    assert (
        "73 % of 150 trusted; untrusted 40: too_few_points 26 (65 %), not_converged 10 (25 %), rmse 4 (10 %)"
        in line
    )
