"""The trial runner end to end through the real controller, store and recorder, on the fake backend."""

from __future__ import annotations

import numpy as np
import pytest
from sqlalchemy import select

from studyapp.recording import read_recording, verify_recording
from studyapp.runner.executor import LoopSettings, PreflightError, StopRequest
from studyapp.runner.trial import TrialRunner
from studyapp.store.models import Attempt, SafetyEvent
from studyapp.study.handle import StudyHandle
from studyapp.study.participants import enrol
from studyapp.study.schedule import schedule_rows


@pytest.fixture
def study(canonical_study: StudyHandle) -> StudyHandle:
    enrol(canonical_study, sex="x", height_cm=170, arm_length_cm=70, simulated=True, actor="dry-run")
    return canonical_study


def first_trial(study: StudyHandle, method: str | None = None) -> int:
    rows = schedule_rows(study, "P01")
    return next(r.trial_id for r in rows if method is None or r.method == method)


def runner(study, world, fakes, policy=None, use_ta=True, **kw) -> TrialRunner:
    policy = policy or fakes["TowardShoulder"]()
    return TrialRunner(
        study,
        world,
        fakes["loader_for"](policy, use_ta),
        lambda scenario, backend, **kw: fakes["MeanShiftAdapter"](**kw),
        operator="tester",
        **kw,
    )


def test_a_good_trial_dresses_and_commits_with_a_sealed_recording(study, world, fakes) -> None:
    res = runner(study, world, fakes).run_trial(first_trial(study, "ours"))
    assert res.termination_reason == "dressing_complete" and res.committed
    assert (
        res.dressing_ratio >= 1 - 0.05 / 0.70 and res.insertion_success
    )  # within 5 cm of a 70 cm arm's shoulder
    with study.session() as s:
        a = s.get(Attempt, res.attempt_id)
        assert a.status == "completed" and a.accepted and a.recording_sha256
        assert {r.scale for r in a.ratings} == {"freedom_of_movement", "comfort"} and all(
            r.simulated for r in a.ratings
        )
        path = study.path / a.recording_path
    assert verify_recording(path) == a.recording_sha256
    data = read_recording(path)
    assert data["summary"]["termination_reason"] == "dressing_complete"
    # every completed tick is recorded, plus the tick the trial ended in
    assert len(data["streams"]["telemetry"]["t_s"]) in (
        data["summary"]["ticks"],
        data["summary"]["ticks"] + 1,
    )
    assert "clouds" in data["streams"] and "adaptation" in data["streams"]
    assert [e["kind"] for e in data["events"]][:1] == ["phase"]  # static insertion, then motion
    from studyapp.export import trial_table

    _, provenance = trial_table(study)
    assert provenance["checkpoints"]["ours"] == "f" * 64  # the store knows what each trial ran
    sim = res.loop["sim"]  # lockstep: the schedule in the backend's clock, whatever the machine's speed
    assert sim["control_rate_hz"] == pytest.approx(60.0, rel=0.02)  # adaptation >= 50 Hz
    assert sim["chunk_rate_hz"] == pytest.approx(15.0 / 4, rel=0.02)  # a chunk per T_a = 4 actions at 15 Hz
    assert sim["adaptation_rate_hz"] == pytest.approx(60.0, rel=0.02)  # TA at every tick, in-thread
    assert res.loop["clock"].startswith("wall") and res.loop["wall_s"] > 0


@pytest.mark.parametrize(
    ("fault", "reason"),
    [
        ({"force_spike_at_s": 0.5}, "safety_force"),
        ({"momentum_spike_at_s": 0.5}, "safety_momentum"),
        ({"camera_freeze_at_s": 0.5}, "device_fault"),
        ({"robot_disconnect_at_s": 0.5}, "device_fault"),
        ({"invalid_contact_at_s": 0.5}, "invalid_contact"),
        ({"sim_fault_at_s": 0.5}, "simulator_fault"),
    ],
)
def test_each_fault_stops_the_robot_and_is_recorded(study, fakes, fault, reason) -> None:
    world = fakes["FakeWorld"](faults=fakes["Faults"](**fault))
    res = runner(study, world, fakes).run_trial(first_trial(study))
    assert res.termination_reason == reason
    at = next(iter(fault.values()))
    # Stopped within one control cycle of the fault (device faults: within the device timeout).
    limit = at + (0.5 + 1 / 60 if reason == "device_fault" else 1 / 60) + 1e-9
    assert world.stopped_at and world.stopped_at[0] <= limit
    with study.session() as s:
        a = s.get(Attempt, res.attempt_id)
        assert a.termination_reason == reason
        events = s.scalars(select(SafetyEvent).where(SafetyEvent.attempt_id == a.id)).all()
        if reason in ("safety_force", "safety_momentum", "device_fault"):
            assert [e.kind for e in events] == [reason]
        rec = read_recording(study.path / a.recording_path)
    assert rec["sealed"]
    assert any(e["kind"] in ("safety", reason) for e in rec["events"])
    if reason == "invalid_contact":  # which contact it was, where the backend knows
        assert [e["contact"] for e in rec["events"] if e["kind"] == "invalid_contact"] == ["gripper_body"]


def test_a_two_step_policy_gets_the_observation_one_action_earlier(study, world, fakes) -> None:
    # DP3 and DP-image condition on T_o = 2 steps 1/15 s apart, as their demonstrations were recorded: the
    # runner hands the frame of one action period before, not the one of the previous chunk request.
    policy = fakes["WithHistory"]()
    res = runner(study, world, fakes, policy=policy).run_trial(first_trial(study, "dp3"))
    assert res.termination_reason == "dressing_complete"
    with study.read() as s:
        tel = read_recording(study.path / s.get(Attempt, res.attempt_id).recording_path)["streams"][
            "telemetry"
        ]
    first, *later = policy.requests
    assert first[1] == []  # nothing earlier at the trial's start (the policy pads with the current frame)
    assert len(later) >= 5

    def tick_of(T: np.ndarray) -> float:  # the time of the (first) tick whose measured pose this is
        same = np.flatnonzero(np.all(np.isclose(tel["T_base_tcp"], T, rtol=0, atol=1e-12), axis=(1, 2)))
        return float(tel["t_s"][same[0]])

    for current, (earlier,) in later:
        assert tick_of(earlier) == pytest.approx(tick_of(current) - 1 / 15, abs=0.5 / 60)  # to the tick


def test_a_stalled_robot_ends_the_trial_after_the_stall_timeout(study, world, fakes) -> None:
    res = runner(study, world, fakes, policy=fakes["TowardShoulder"](stuck=True)).run_trial(
        first_trial(study)
    )
    assert res.termination_reason == "stall"
    assert 5.0 < world.stopped_at[0] <= 5.0 + 0.05


def test_operator_stop_at_any_moment(study, world, fakes) -> None:
    stop = StopRequest()
    events = []

    def on_event(e):
        events.append(e)
        if e.kind == "telemetry" and e.t_s > 0.3:
            stop.request()

    res = runner(study, world, fakes, on_event=on_event).run_trial(first_trial(study), stop)
    assert res.termination_reason == "operator_stop" and world.stopped_at[0] < 0.5
    assert events[0].kind == "trial_started" and events[-1].kind == "trial_finished"
    # faces get the blinded code to show (a participant may see the screen), never the method's key
    row = next(r for r in schedule_rows(study, "P01") if r.trial_id == first_trial(study))
    assert events[0].method_code == row.method_code and len(row.method_code) == 1
    assert not hasattr(events[0], "method")
    tel = [e for e in events if e.kind == "telemetry"]
    assert tel and all(e.limits.max_tool_force_n == 120.0 and e.correction in ("fresh", "held") for e in tel)
    assert events[-1].reason == "operator_stop" and events[-1].attempt_id == res.attempt_id


def test_a_garment_off_the_arm_ends_the_trial_after_the_grace_period(study, fakes) -> None:
    from studyapp.runner.loop import DISLODGED_GRACE_S

    world = fakes["FakeWorld"](faults=fakes["Faults"](dislodged_at_s=0.5))
    res = runner(study, world, fakes).run_trial(first_trial(study))
    assert res.termination_reason == "garment_dislodged"
    # stopped once it stayed off for the grace period, within a control cycle of it
    assert 0.5 + DISLODGED_GRACE_S - 1e-9 <= world.stopped_at[0] <= 0.5 + DISLODGED_GRACE_S + 2 / 60 + 1e-9
    with study.session() as s:
        rec = read_recording(study.path / s.get(Attempt, res.attempt_id).recording_path)
    ends = [e for e in rec["events"] if e["kind"] == "garment_dislodged"]
    assert len(ends) == 1 and ends[0]["off_since_s"] == pytest.approx(0.5, abs=1 / 60 + 1e-9)


def test_a_momentary_detection_of_the_garment_off_the_arm_does_not_end_the_trial(study, fakes) -> None:
    from studyapp.runner.loop import DISLODGED_GRACE_S

    world = fakes["FakeWorld"](
        faults=fakes["Faults"](dislodged_at_s=0.5, dislodged_for_s=DISLODGED_GRACE_S / 2)
    )
    res = runner(study, world, fakes).run_trial(first_trial(study))
    assert res.termination_reason == "dressing_complete"


def test_step_cap_in_simulation(study, fakes) -> None:
    world = fakes["FakeWorld"](speed_mps=0.003)  # steady (no stall) but far too slow to finish
    policy = fakes["TowardShoulder"](step_m=0.05)
    res = runner(study, world, fakes, policy=policy).run_trial(first_trial(study))
    assert res.termination_reason == "step_cap"
    assert world.t == pytest.approx(500 / 15, abs=0.05)


def test_missing_checkpoint_fails_preflight_and_writes_nothing(study, world, fakes, dump_store) -> None:
    def load(method):
        raise PreflightError(f"no checkpoint for {method}")

    r = TrialRunner(study, world, load, None, operator="t")
    before = dump_store(study.path)
    with pytest.raises(PreflightError, match="no checkpoint"):
        r.run_trial(first_trial(study))
    assert dump_store(study.path) == before
    assert not any(study.recordings_dir.iterdir())


def test_unreachable_device_fails_preflight(study, fakes, dump_store) -> None:
    world = fakes["FakeWorld"](faults=fakes["Faults"](connect_fails=True))
    before = dump_store(study.path)
    with pytest.raises(PreflightError, match="did not connect"):
        runner(study, world, fakes).run_trial(first_trial(study))
    assert dump_store(study.path) == before


def test_adaptation_follows_a_moving_arm(study, fakes) -> None:
    # After insertion the arm sways in y; with TA the opening follows it, without TA it lags behind.
    results = {}
    for use_ta in (True, False):
        world = fakes["FakeWorld"](arm_motion_amplitude_m=0.15)
        res = runner(study, world, fakes, use_ta=use_ta).run_trial(
            first_trial(study, "ours"), rerun=not use_ta
        )
        with study.session() as s:
            path = study.path / s.get(Attempt, res.attempt_id).recording_path
        tel = read_recording(path)["streams"]["telemetry"]
        moving = tel["phase"] == 1
        results[use_ta] = tel
        assert moving.any()
    import numpy as np

    def lag(tel):
        t = tel["t_s"][tel["phase"] == 1]
        target_y = tel["T_base_target"][tel["phase"] == 1][:, 1, 3]
        ok = ~np.isnan(target_y)
        arm_y = 0.15 * np.sin(2.0 * t[ok])  # the fake arm's sway, in the trial's clock
        return float(np.sqrt(np.mean((target_y[ok] - arm_y) ** 2)))

    assert lag(results[True]) < 0.5 * lag(results[False])


PERIOD_MS = 1000 / 60


def paced_at_60_hz(loop: dict) -> list[str]:
    """What is wrong with a real-time loop's wall-clock figures (empty: it kept 60 Hz). Loose enough for a
    loaded 2-core machine (one tick in five may be late, the median period within 20 %), tight enough that a
    loop that never sleeps (thousands of Hz) or sleeps a period too long (30 Hz) fails."""
    wrong = []
    if not 0.8 * PERIOD_MS <= loop["tick_period_ms_p50"] <= 1.2 * PERIOD_MS:
        wrong.append(f"median tick period {loop['tick_period_ms_p50']:.2f} ms")
    if not 48.0 <= loop["control_rate_hz"] <= 63.0:
        wrong.append(f"control rate {loop['control_rate_hz']:.1f} Hz")
    if loop["adaptation_rate_hz"] is not None and loop["adaptation_rate_hz"] < 45.0:
        wrong.append(f"fresh corrections {loop['adaptation_rate_hz']:.1f} Hz")
    if loop["late_tick_fraction"] > 0.2:
        wrong.append(f"{loop['late_tick_fraction']:.0%} late ticks")
    return wrong


def test_realtime_pacing_holds_its_rates_by_the_wall_clock(study, world, fakes) -> None:
    r = runner(study, world, fakes, settings=LoopSettings(pacing="realtime"))
    res = r.run_trial(first_trial(study, "ours"))
    assert res.termination_reason == "dressing_complete"
    loop = res.loop
    assert paced_at_60_hz(loop) == []
    # the wall clock and the backend's agree on how long a real-time trial took (a second's slack)
    assert loop["wall_s"] == pytest.approx(loop["sim"]["duration_s"], abs=1.0)
    assert loop["chunks"] >= 10
    # the default hand-over bridges: a chunk per T_a = 4 actions (nothing asked early), and no hold
    assert loop["request_lead_ms_p50"] is None
    assert loop["chunk_rate_hz"] <= 15 / 4 * 1.2
    with study.read() as s:
        path = study.path / s.get(Attempt, res.attempt_id).recording_path
    assert read_recording(path)["meta"]["controller"]["handover"] == "bridge"


@pytest.mark.parametrize("broken", ["never_sleeps", "sleeps_twice_as_long"])
def test_the_rate_check_fails_a_broken_pacer(study, world, fakes, monkeypatch, broken) -> None:
    # The check above must be able to fail: a pacer that never sleeps, or one that sleeps a period too long.
    import time

    from studyapp.runner import loop as loop_module

    def never_sleeps(self) -> None:
        pass

    def sleeps_twice_as_long(self) -> None:
        time.sleep(2 * self.period_ns / 1e9)

    monkeypatch.setattr(
        loop_module.Pacer,
        "wait",
        {"never_sleeps": never_sleeps, "sleeps_twice_as_long": sleeps_twice_as_long}[broken],
    )
    res = runner(study, world, fakes, settings=LoopSettings(pacing="realtime")).run_trial(
        first_trial(study, "ours")
    )
    assert paced_at_60_hz(res.loop) != []


def test_realtime_can_ask_early_or_hold_instead(study, world, fakes) -> None:
    early = runner(study, world, fakes, settings=LoopSettings(pacing="realtime", handover="early"))
    res = early.run_trial(first_trial(study, "ours"))
    assert res.termination_reason == "dressing_complete"
    # chunks are asked for early, by the measured latency: at least an action, at most half a chunk
    assert 1000 / 15 <= res.loop["request_lead_ms_p50"] <= 0.5 * 4000 / 15 + 1e-6

    r = runner(study, fakes["FakeWorld"](), fakes, settings=LoopSettings(pacing="realtime", handover="hold"))
    res = r.run_trial(first_trial(study, "ours"), rerun=True)
    assert res.termination_reason == "dressing_complete" and res.loop["request_lead_ms_p50"] is None
    with study.read() as s:
        path = study.path / s.get(Attempt, res.attempt_id).recording_path
    meta = read_recording(path)["meta"]["controller"]
    assert meta["request_lead"] == 0.0 and meta["handover"] == "hold"
    # a chunk per T_a = 4 actions at most (nothing asked early)
    assert res.loop["sim"]["chunk_rate_hz"] <= 15 / 4 + 0.05
    with pytest.raises(ValueError, match="handover"):
        LoopSettings(handover="soon")


@pytest.fixture
def tuned_study(tmp_path):
    """The canonical protocol with its adaptation's bound and trust gate set."""
    from protocols.schema import load_protocol
    from studyapp.study.folders import create_study

    path = tmp_path / "tuned.toml"
    text = load_protocol("canonical_motion").text
    table = "[control.adaptation]\nrho = 0.25\n"  # the canonical protocol's own, set to other values here
    assert table in text
    path.write_text(text.replace(table, "[control.adaptation]\nrho = 0.3\nmax_region_speed_m_s = 2.0\n"))
    study = create_study(tmp_path / "study", path, 7, actor="t")
    enrol(study, sex="x", height_cm=170, arm_length_cm=70, simulated=True, actor="dry-run")
    yield study
    study.close()


def test_the_protocols_adaptation_settings_reach_the_adapter(tuned_study, world, fakes) -> None:
    seen = []

    def factory(scenario, backend, config=None):
        seen.append(config)
        adapter = fakes["MeanShiftAdapter"]()
        adapter.config = config
        return adapter

    load = fakes["loader_for"](fakes["TowardShoulder"](), True)
    res = TrialRunner(tuned_study, world, load, factory, operator="t").run_trial(
        first_trial(tuned_study, "ours")
    )
    assert len(seen) == 1 and (seen[0].rho, seen[0].max_region_speed_m_s) == (0.3, 2.0)
    with tuned_study.session() as s:
        meta = read_recording(tuned_study.path / s.get(Attempt, res.attempt_id).recording_path)["meta"]
    assert meta["adaptation"]["rho"] == 0.3  # recorded with the trial


def test_an_adapter_that_ignores_the_protocols_settings_does_not_start(tuned_study, world, fakes) -> None:
    def factory(scenario, backend, config=None):
        from policies.adaptation import AdapterConfig

        adapter = fakes["MeanShiftAdapter"]()
        adapter.config = AdapterConfig()  # the defaults, whatever the protocol says
        return adapter

    load = fakes["loader_for"](fakes["TowardShoulder"](), True)
    with pytest.raises(PreflightError, match=r"control\.adaptation"):
        TrialRunner(tuned_study, world, load, factory, operator="t").run_trial(
            first_trial(tuned_study, "ours")
        )


class StopsWhileCommanding:
    """A world whose contact is due at ``contact_at_s``; at that tick the operator's stop arrives while the loop
    commands (after its first stop check, before it reads the ground truth that shows the contact)."""

    def __init__(self, world, stop: StopRequest, contact_at_s: float) -> None:
        self.world, self.stop, self.contact_at_s = world, stop, contact_at_s
        world.faults.invalid_contact_at_s = contact_at_s

    def __getattr__(self, name):
        return getattr(self.world, name)

    def send_target(self, T):
        if self.world.t >= self.contact_at_s:
            self.stop.request()
        return self.world.send_target(T)


def test_a_stop_requested_before_the_loop_sees_a_contact_wins_the_end_reason(study, world, fakes) -> None:
    stop = StopRequest()
    backend = StopsWhileCommanding(world, stop, contact_at_s=0.5)
    res = runner(study, backend, fakes).run_trial(first_trial(study), stop)
    assert res.termination_reason == "operator_stop"
    with study.read() as s:
        path = study.path / s.get(Attempt, res.attempt_id).recording_path
    rec = read_recording(path)
    kinds = [e["kind"] for e in rec["events"]]
    assert "operator_stop" in kinds and "invalid_contact" not in kinds
    # the robot was stopped in the tick the request arrived in: no tick started after it
    stop_event = next(e for e in rec["events"] if e["kind"] == "operator_stop")
    assert stop_event["ticks_after_request"] == 0


def test_a_stop_reaches_the_real_time_loop_within_one_control_cycle(study, world, fakes) -> None:
    import threading
    import time

    stop = StopRequest()
    r = runner(study, world, fakes, settings=LoopSettings(pacing="realtime"))
    timer = threading.Timer(1.3, stop.request)  # from another thread, at no particular moment of a tick
    timer.start()
    t0 = time.perf_counter()
    res = r.run_trial(first_trial(study, "ours"), stop)
    timer.join()
    assert (
        res.termination_reason == "operator_stop" and res.awaiting == "decision"
    )  # the canonical protocol asks
    with study.read() as s:
        rec = read_recording(study.path / s.get(Attempt, res.attempt_id).recording_path)
    stop_event = next(e for e in rec["events"] if e["kind"] == "operator_stop")
    # seen at the top of the first tick that started after the request (1) or in the tick it arrived in (0)
    assert stop_event["ticks_after_request"] in (0, 1), stop_event
    assert rec["summary"]["operator_stop"]["ticks_after_request"] == stop_event["ticks_after_request"]
    assert time.perf_counter() - t0 < 30


class Starved:
    """A machine too busy for the loop: every tick's sensing takes longer than a control period."""

    def __init__(self, world, busy_s: float) -> None:
        self.world, self.busy_s = world, busy_s

    def __getattr__(self, name):
        return getattr(self.world, name)

    def robot_state(self):
        import time

        time.sleep(self.busy_s)
        return self.world.robot_state()


def test_a_starved_real_time_loop_says_so_live_and_flags_the_attempt(study, world, fakes) -> None:
    import json

    telemetry = []
    r = runner(
        study, Starved(world, busy_s=0.025), fakes, settings=LoopSettings(pacing="realtime"),
        on_event=lambda e: telemetry.append(e) if e.kind == "telemetry" else None,
    )  # fmt: skip
    res = r.run_trial(first_trial(study, "ours"))
    live = [e.rates.timing_problems for e in telemetry]
    assert live[0] == () and any("late ticks" in " ".join(p) for p in live[1:])  # judged after a second
    with study.read() as s:
        a = s.get(Attempt, res.attempt_id)
        assert a.timing_degraded is True
        judged = json.loads(a.timing_json)
    assert any("late ticks" in p for p in judged["problems"]) and judged["late_ticks"] > 0.5 * judged["ticks"]


def test_a_real_time_trial_that_holds_its_rates_is_not_flagged_and_lockstep_is_not_judged(
    study, world, fakes
) -> None:
    rt = runner(study, world, fakes, settings=LoopSettings(pacing="realtime")).run_trial(
        first_trial(study, "ours")
    )
    ls = runner(study, fakes["FakeWorld"](), fakes).run_trial(first_trial(study, "ours_no_ta"))
    with study.read() as s:
        assert s.get(Attempt, rt.attempt_id).timing_degraded is False
        assert s.get(Attempt, ls.attempt_id).timing_degraded is None


@pytest.mark.parametrize("fault", ["force_spike_at_s", "momentum_spike_at_s"])
def test_a_protective_stop_is_a_failed_trial_that_scores_the_ratio_it_reached(study, fakes, fault) -> None:
    # The simulation benchmark keeps the 120 N / 20 kg m/s stops (issue 31, item 4): the trial ends there, is
    # committed as the trial's result (not re-run), and scores the dressing ratio the sleeve had reached.
    world = fakes["FakeWorld"](faults=fakes["Faults"](**{fault: 1.6}))
    res = runner(study, world, fakes).run_trial(first_trial(study, "ours"))
    assert res.termination_reason == fault.replace("_spike_at_s", "").replace(
        "force", "safety_force"
    ).replace("momentum", "safety_momentum")
    assert res.committed and res.insertion_success
    with study.read() as s:
        a = s.get(Attempt, res.attempt_id)
        tel = read_recording(study.path / a.recording_path)["streams"]["telemetry"]
        assert a.status == "completed" and a.accepted
    reached = float(tel["dressing_ratio"][-1])  # the ground truth at the last recorded tick
    assert 0.05 < reached < 0.95  # stopped part-way up the arm
    # scored at the stop: the last recorded tick's ratio, or the stop tick's (at most one tick of the robot's
    # 0.3 m/s along the fake's 0.6 m arm further)
    assert reached - 1e-9 <= res.dressing_ratio <= reached + 0.3 / 60 / 0.6 + 1e-9
