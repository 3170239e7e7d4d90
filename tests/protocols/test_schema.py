"""The protocol format: the built-ins encode the paper; bad files fail with errors naming file, key, expectation."""

from __future__ import annotations

from pathlib import Path

import pytest

from protocols.schema import ProtocolError, builtin_names, load_protocol, parse_protocol

CANONICAL = Path(__file__).parents[2] / "protocols" / "builtin" / "canonical_motion.toml"


def test_builtins_are_the_three_paper_protocols() -> None:
    assert builtin_names() == ["canonical_motion", "capability", "sim_benchmark"]


def test_canonical_protocol_encodes_the_paper() -> None:
    spec = load_protocol("canonical_motion").spec
    d = spec.design
    assert spec.kind == "human"
    assert d.participants == 9
    assert sorted(d.garments) == ["shirt", "vest", "windbreaker"] and d.garments_per_participant == 2
    assert len(d.motions) == 6 and d.motions_per_participant == 2
    assert len(d.methods) == 7 and "dp3_ta" in d.methods  # the seventh slot (docs/SPEC.md)
    assert d.participants * d.garments_per_participant * d.motions_per_participant * len(d.methods) == 252
    assert spec.phases.sequence == ["static_insertion", "motion"]
    assert spec.termination.stall_timeout_s == 5.0 and spec.termination.sim_max_steps == 500
    assert spec.safety.max_joint_momentum_kgms == 20.0 and spec.safety.max_tool_force_n == 120.0
    assert [r.key for r in spec.ratings] == ["freedom_of_movement", "comfort"]
    for r in spec.ratings:
        assert r.scores == [1.0, 0.8, 0.6, 0.4, 0.2, 0.0] and len(r.levels) == 6
    assert spec.outcomes.dressing_ratio and spec.outcomes.insertion_success
    assert (spec.control.prediction_horizon, spec.control.execution_horizon) == (8, 4)


def test_capability_and_sim_benchmark_sizes() -> None:
    cap = load_protocol("capability").spec.design
    cells = len(cap.motions) * len(cap.amplitudes_cm) * len(cap.frequencies_hz)
    assert cells == 50 and cap.participants * cells * cap.repetitions_per_participant == 150
    assert cap.amplitudes_cm == [20, 40, 60, 80, 100] and cap.frequencies_hz == [0.2, 0.4, 0.6, 0.8, 1.0]
    sim = load_protocol("sim_benchmark").spec.design
    assert (len(sim.body_models), len(sim.garments), len(sim.motions)) == (4, 3, 10)
    assert sim.speeds_rad_s == [0.0, 1.0, 2.0] and sim.trials_per_method_and_speed == 70
    assert len(sim.methods) * len(sim.speeds_rad_s) * sim.trials_per_method_and_speed == 1470


def test_protocol_hash_is_of_the_exact_text() -> None:
    a = load_protocol("canonical_motion")
    b = parse_protocol(a.text + "\n# a comment changes the frozen text\n", "x.toml")
    assert a.sha256 != b.sha256 and len(a.sha256) == 64


def _bad(old: str, new: str) -> str:
    text = CANONICAL.read_text()
    assert old in text
    return text.replace(old, new, 1)


@pytest.mark.parametrize(
    ("old", "new", "expected"),
    [
        ('"waving"', '"jumping"', "bad.toml: design.motions[3]: unknown motion 'jumping'"),
        ('"vest", "shirt"', '"vest", "cape"', "bad.toml: design.garments[1]: unknown garment 'cape'"),
        ('"dp3_ta"', '"dp4"', "bad.toml: design.methods[3]: unknown method 'dp4'"),
        ("max_tool_force_n = 120.0", "max_tool_force_n = 150.0", "bad.toml: safety.max_tool_force_n: "),
        ("stall_timeout_s = 5.0", "stall_timeout = 5.0", "bad.toml: termination.stall_timeout: unknown key"),
        ("participants = 9", 'participants = "nine"', "bad.toml: design.participants: "),
        ("motions_per_participant = 2", "motions_per_participant = 7", "motions_per_participant = 7 exceeds"),
        ("scores = [1.0, 0.8, 0.6, 0.4, 0.2, 0.0]", "scores = [1.0, 0.8]", "6 levels but 2 scores"),
        ('kind = "human"', 'kind = "humane"', "bad.toml: kind: "),
        ("motion_delay_s = 3.0", "motion_delay_s = 45.0", "bad.toml: phases.motion_delay_s: "),
        ('"motion"]\n', '"motion"]\nmotion_ramp_s = -0.1\n', "bad.toml: phases.motion_ramp_s: "),
        (
            "stall_timeout_s = 5.0",
            "stall_timeout_s = 5.0\ndevice_timeout_s = 0",
            "termination.device_timeout_s: ",
        ),
        (
            "stall_timeout_s = 5.0",
            "stall_timeout_s = 5.0\ndevice_timeout_s = 9",
            "termination.device_timeout_s: ",
        ),
        (
            "chunk_rate_hz = 15.0",
            'chunk_rate_hz = 15.0\non_adaptation_fault = "ignore"',
            "control.on_adaptation_fault: ",
        ),
        (
            "insertion_success = true",
            "insertion_success = true\nshoulder_line_cm = 40",
            "bad.toml: outcomes.shoulder_line_cm: ",
        ),
    ],
)
def test_bad_protocols_name_the_key(old: str, new: str, expected: str) -> None:
    with pytest.raises(ProtocolError) as exc:
        parse_protocol(_bad(old, new), "bad.toml")
    assert expected in str(exc.value)


def test_toml_syntax_error_names_the_file(tmp_path: Path) -> None:
    f = tmp_path / "broken.toml"
    f.write_text("name = [unclosed\n")
    with pytest.raises(ProtocolError, match=r"broken.toml: not valid TOML"):
        load_protocol(f)


def test_unknown_protocol_lists_the_builtins() -> None:
    with pytest.raises(ProtocolError, match="built-ins: canonical_motion, capability, sim_benchmark"):
        load_protocol("canonical")


def test_example_protocols_validate() -> None:
    examples = sorted((CANONICAL.parents[1] / "examples").glob("*.toml"))
    assert examples, "protocols/examples/ should hold at least one example"
    for path in examples:
        proto = load_protocol(path)
        assert proto.name == path.stem


def test_a_protocol_may_set_the_adaptations_bound_and_trust_gate() -> None:
    text = load_protocol("sim_benchmark").text
    assert load_protocol("capability").spec.control.adaptation.overrides() == {}  # the adapter's defaults
    table = '\n[control.adaptation]\nrho = 0.25\nmax_region_speed_m_s = 0\nchosen_by = "a sweep"\n'
    spec = parse_protocol(_without_adaptation(text) + table).spec
    assert spec.control.adaptation.overrides() == {"rho": 0.25, "max_region_speed_m_s": 0.0}
    with pytest.raises(ProtocolError, match=r"control\.adaptation\.lambda"):
        parse_protocol(_without_adaptation(text) + "\n[control.adaptation]\nlambda = 1.0\n")
    with pytest.raises(ProtocolError, match=r"control\.adaptation\.rho"):
        parse_protocol(_without_adaptation(text) + "\n[control.adaptation]\nrho = -0.1\n")


def test_the_canonical_protocol_counts_the_participant_in_and_bounds_ta_as_the_sweep_chose() -> None:
    spec = load_protocol("canonical_motion").spec
    assert spec.phases.motion_delay_s == 3.0
    assert spec.control.adaptation.overrides() == {"rho": 0.25}
    assert "seed 101" in spec.control.adaptation.chosen_by  # chosen on tuning scenarios, not the evaluation's
    assert spec.termination.end_on_invalid_contact  # the human study still ends on a contact


def test_the_sim_benchmark_carries_the_ta_sweeps_choice() -> None:
    from policies.adaptation import AdapterConfig

    a = load_protocol("sim_benchmark").spec.control.adaptation
    assert a.chosen_by and "seed 101" in a.chosen_by  # chosen on scenarios kept apart from the evaluation
    chosen, default = AdapterConfig().with_overrides(a.overrides()), AdapterConfig()
    assert chosen.rho > default.rho  # the sweep's finding: 0.08 cannot follow a hand at 1 rad/s
    assert (chosen.max_region_speed_m_s, chosen.speed_slack_m) == (
        default.max_region_speed_m_s,
        default.speed_slack_m,
    )


def _without_adaptation(text: str) -> str:
    import re

    m = re.search(r"^\[control\.adaptation\]", text, re.MULTILINE)
    if m is None:
        return text
    nxt = re.search(r"^\[", text[m.start() + 1 :], re.MULTILINE)
    return text[: m.start()] + ("" if nxt is None else text[m.start() + 1 + nxt.start() :])


def test_the_shoulder_line_defaults_to_the_simulators_and_a_protocol_may_set_the_motion_cue() -> None:
    from hardware.sim.ground_truth import SHOULDER_LINE_M

    spec = load_protocol("sim_benchmark").spec
    assert spec.outcomes.shoulder_line_cm / 100.0 == SHOULDER_LINE_M  # one line: the demonstrations end there
    assert spec.phases.motion_delay_s is None and spec.phases.motion_ramp_s is None


def test_a_protocol_may_set_the_device_timeout_and_going_on_without_the_adaptation() -> None:
    from studyapp.runner.executor import TrialExecutor

    silent = load_protocol("canonical_motion")
    assert (
        silent.spec.termination.device_timeout_s is None and silent.spec.control.on_adaptation_fault == "end"
    )
    text = _bad("stall_timeout_s = 5.0", "stall_timeout_s = 5.0\ndevice_timeout_s = 1.5")
    text = text.replace("chunk_rate_hz = 15.0", 'chunk_rate_hz = 15.0\non_adaptation_fault = "continue"', 1)
    said = parse_protocol(text, "said.toml")
    # The executor takes both from the protocol (the runner's own 0.5 s where it is silent)
    quiet = TrialExecutor(silent, backend=None, load_method=None, adapter_factory=None)  # type: ignore[arg-type]
    loud = TrialExecutor(said, backend=None, load_method=None, adapter_factory=None)  # type: ignore[arg-type]
    assert (quiet.limits.device_timeout_s, quiet.on_adaptation_fault) == (0.5, "end")
    assert (loud.limits.device_timeout_s, loud.on_adaptation_fault) == (1.5, "continue")
