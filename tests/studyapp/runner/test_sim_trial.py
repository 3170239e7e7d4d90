"""The runner on the real pybullet world (fast tier): a good and a bad approach, through store and recorder.

The 'policy' here is the simulator's scripted expert wrapped for the controller: a test double that exercises
the whole runner + backend + adaptation stack, never a method.
"""

from __future__ import annotations

import numpy as np
import pytest

from studyapp.recording import read_recording
from studyapp.runner.executor import LoadedMethod
from studyapp.runner.sim_backend import SimBackend, adapter_for_scenario
from studyapp.runner.trial import TrialRunner
from studyapp.store.models import Attempt
from studyapp.study.participants import enrol
from studyapp.study.schedule import schedule_rows


class ExpertAsPolicy:
    def __init__(self, backend: SimBackend, **expert_kw) -> None:
        from hardware.sim.expert import ExpertConfig, ScriptedExpert

        self.backend, self.expert = backend, ScriptedExpert(ExpertConfig(**expert_kw))

    def reset(self, seed=None) -> None:
        self.expert.reset()

    def predict_poses(self, points_base, T_base_tcp, image=None):
        w = self.backend.world
        return np.stack([self.expert.act(w.robot.get_state(), w.participant.landmarks())] * 8)


@pytest.fixture
def sim():
    backend = SimBackend("fast")
    yield backend
    backend.close()


def _run(study, sim, method: str, adapters=adapter_for_scenario, **expert_kw):
    policy = ExpertAsPolicy(sim, **expert_kw)
    runner = TrialRunner(
        study,
        sim,
        lambda m: LoadedMethod(
            policy=policy, use_adaptation=m == "ours", checkpoint_sha256=None, execution_horizon=1
        ),
        adapters,
        operator="t",
    )
    trial = next(
        r.trial_id for r in schedule_rows(study, "P01") if r.method == method and r.status == "pending"
    )
    return runner.run_trial(trial)


def test_a_good_approach_dresses_through_the_whole_stack(canonical_study, sim) -> None:
    enrol(canonical_study, sex="m", height_cm=178, arm_length_cm=77, simulated=True, actor="t")
    res = _run(canonical_study, sim, "ours")
    assert res.termination_reason == "dressing_complete" and res.insertion_success
    assert res.dressing_ratio == 1.0  # complete is the shoulder line, where the ratio is 1
    with canonical_study.read() as s:
        path = canonical_study.path / s.get(Attempt, res.attempt_id).recording_path
    rec = read_recording(path)
    assert rec["sealed"] and rec["meta"]["tier"] == "fast"
    assert len(rec["streams"]["adaptation"]["t_s"]) > 10  # TA ran between chunks
    # every setting of the adaptation it ran with is in the recording
    from policies.adaptation import AdapterConfig

    assert rec["meta"]["adaptation"]["max_region_speed_m_s"] == AdapterConfig().max_region_speed_m_s
    assert rec["meta"]["adaptation"]["registration"]["max_rmse_m"] == AdapterConfig().registration.max_rmse_m
    assert rec["streams"]["clouds"]["points_base"].shape[1:] == (1024, 3)
    # T_a = 1 here: a chunk every action
    assert res.loop["sim"]["chunk_rate_hz"] == pytest.approx(15.0, rel=0.02)


def test_the_adaptation_in_its_own_process_adapts_every_trial(canonical_study, sim) -> None:
    """The real-time loop's asynchronous adapter (studyapp.runner.isolated.ProcessAdapter) through the runner:
    it is handed whole frames, its fresh corrections are recorded once each, and one child serves trials in
    turn. (Run here at lockstep pacing: the world stays on one thread; timing is `bench loop`'s business.)"""
    from studyapp.runner.registry import make_adapter_factory

    enrol(canonical_study, sex="m", height_cm=178, arm_length_cm=77, simulated=True, actor="t")
    adapters = make_adapter_factory(isolate=True)
    try:
        for _ in range(2):  # two of the participant's trials, through the same child
            res = _run(canonical_study, sim, "ours", adapters=adapters)
            assert res.termination_reason == "dressing_complete"
            # lockstep waits for each correction: a fresh one nearly every tick, however busy the machine is
            assert res.loop["sim"]["adaptation_rate_hz"] > 50 and res.loop["ta_age_ms_p50"] > 0
            with canonical_study.read() as s:
                path = canonical_study.path / s.get(Attempt, res.attempt_id).recording_path
            ta = read_recording(path)["streams"]["adaptation"]
            assert len(ta["t_s"]) > 10 and np.all(ta["fresh"]) and np.all(ta["async"])
            assert np.all(np.diff(ta["t_s"]) > 0)  # each correction recorded once
            assert np.all(ta["roi_size"] <= 96) and np.mean(ta["trusted"]) > 0.5
    finally:
        adapters.close()


def test_the_protocols_motion_delay_and_shoulder_line_reach_the_simulated_participant(tmp_path, sim) -> None:
    from pathlib import Path

    from studyapp.runner.trial import scenario_for_trial
    from studyapp.study.folders import create_study

    text = (
        Path(__file__).resolve().parents[3] / "protocols" / "builtin" / "canonical_motion.toml"
    ).read_text()
    assert "motion_delay_s = 3.0\n" in text  # the canonical protocol's count, set to another one here
    text = text.replace("motion_delay_s = 3.0\n", "motion_delay_s = 2.0\nmotion_ramp_s = 0.5\n")
    text = text.replace("insertion_success = true\n", "insertion_success = true\nshoulder_line_cm = 8.0\n")
    (tmp_path / "p.toml").write_text(text)
    study = create_study(tmp_path / "s", tmp_path / "p.toml", seed=3, actor="t")
    with study:
        enrol(study, sex="m", height_cm=178, arm_length_cm=77, simulated=True, actor="t")
        trial = next(r.trial_id for r in schedule_rows(study, "P01"))
        scenario, _ = scenario_for_trial(study, trial)
    assert (scenario.motion_delay_s, scenario.motion_ramp_s) == (2.0, 0.5)
    assert scenario.shoulder_line_m == pytest.approx(0.08)
    sim.prepare(scenario)
    w = sim.world
    assert (w.scenario.motion.delay_s, w.scenario.motion.ramp_s, w.scenario.shoulder_line_m) == (
        2.0,
        0.5,
        0.08,
    )
    # the participant waits out the count-down after the runner starts the motion, then moves
    q0 = w.participant.landmarks().joint_positions_rad.copy()
    sim.start_motion()
    for _ in range(25):  # 1.67 s
        sim.advance(1 / 15)
    assert np.allclose(w.participant.landmarks().joint_positions_rad, q0)
    for _ in range(15):  # to 2.67 s
        sim.advance(1 / 15)
    assert not np.allclose(w.participant.landmarks().joint_positions_rad, q0, atol=1e-3)


def test_a_misaligned_approach_does_not_dress(canonical_study, sim) -> None:
    enrol(canonical_study, sex="m", height_cm=178, arm_length_cm=77, simulated=True, actor="t")
    res = _run(canonical_study, sim, "dp3", lateral_offset_m=0.12)
    assert res.termination_reason != "dressing_complete"
    assert res.dressing_ratio is not None and res.dressing_ratio < 0.3


def test_diff_mpc_runs_a_simulated_trial_through_the_runner(canonical_study, sim) -> None:
    from studyapp.attempt import END_REASONS
    from studyapp.runner.methods import make_loader

    enrol(canonical_study, sex="f", height_cm=165, arm_length_cm=70, simulated=True, actor="t")
    loader = make_loader(canonical_study.path)
    loaded = loader("diff_mpc")
    assert loaded.execution_horizon == 1 and not loaded.use_adaptation  # re-plans every control step
    runner = TrialRunner(canonical_study, sim, loader, adapter_for_scenario, operator="t")
    trial = next(r.trial_id for r in schedule_rows(canonical_study, "P01") if r.method == "diff_mpc")
    res = runner.run_trial(trial)
    assert res.loop["sim"]["chunk_rate_hz"] == pytest.approx(15.0, rel=0.02)  # a plan every 15 Hz action
    with canonical_study.read() as s:
        a = s.get(Attempt, res.attempt_id)
        assert a.dressing_ratio is not None
        stored_end = a.termination_reason
        rec = read_recording(canonical_study.path / a.recording_path)
    assert rec["sealed"] and rec["meta"]["checkpoint_sha256"] == loaded.checkpoint_sha256
    assert rec["meta"]["method"] == "diff_mpc" and len(rec["streams"]["clouds"]["t_obs_s"]) > 10
    # The trial ended by the method's own doing (not a fault of the stack, not a stop nobody pressed), and the
    # recording bears that end out: naming any of END_REASONS is not enough.
    assert res.termination_reason == stored_end == rec["summary"]["termination_reason"]
    assert [e["reason"] for e in rec["events"] if e["kind"] == "trial_finished"] == [res.termination_reason]
    evidence = _end_evidence(canonical_study.protocol.spec, rec)
    assert set(evidence) < set(END_REASONS)
    end = res.termination_reason
    assert end in evidence, f"{end}: not an end a method's trial may have"
    shown = {k: v for k, v in rec["summary"].items() if k != "loop"}
    assert evidence[end], f"{end}, but the recording shows {shown}"


def _end_evidence(spec, rec) -> dict[str, bool]:
    """For each end a method's simulated trial may have: whether the recording shows what that end means."""
    from studyapp.runner.executor import COMPLETE_RATIO

    summary, tel = rec["summary"], rec["streams"]["telemetry"]
    over_force = summary["peak_force_n"] > spec.safety.max_tool_force_n
    over_momentum = float(np.max(tel["joint_momentum_kgms"])) > spec.safety.max_joint_momentum_kgms
    cap_s = spec.termination.sim_max_steps / spec.control.chunk_rate_hz
    return {
        "dressing_complete": summary["dressing_ratio_gt"] >= COMPLETE_RATIO,
        # the simulated controller's own stop, at the same 120 N / 20 kg m/s
        "protective_stop": over_force or over_momentum,
        "safety_force": over_force,
        "safety_momentum": over_momentum,
        "invalid_contact": summary["invalid_contacts"] > 0,
        "stall": float(tel["stall_s"][-1]) >= spec.termination.stall_timeout_s - 1 / 60,
        "step_cap": summary["duration_s"] >= cap_s - 1e-6,
        "garment_dislodged": summary["inserted"],
    }
