"""The protocol file format (TOML) and its validation: what a study is, checked before anything is created.

Errors name the file, the key and what was expected, e.g.
``canonical_motion.toml: design.motions[2]: unknown motion 'jumping' (expected one of up_and_down, ...)``.
"""

from __future__ import annotations

import hashlib
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from protocols import vocabulary as V

BUILTIN_DIR = Path(__file__).parent / "builtin"


class ProtocolError(ValueError):
    """A protocol file that cannot be used; the message names the file, the key and what was expected."""


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


def _check_levels(values: list[str], allowed: tuple[str, ...], what: str) -> list[str]:
    for i, value in enumerate(values):
        if value not in allowed:
            raise ValueError(f"[{i}]: unknown {what} {value!r} (expected one of {', '.join(allowed)})")
    if len(set(values)) != len(values):
        raise ValueError(f"lists a {what} twice: {values}")
    return values


def _methods(values: list[str]) -> list[str]:
    return _check_levels(values, tuple(V.METHODS), "method")


class HumanDesign(_Model):
    """Canonical motion test: each participant gets a subset of garments x a subset of motions, all methods each."""

    kind: Literal["human"] = "human"
    participants: int = Field(ge=1, le=999)
    garments: list[str] = Field(min_length=1)
    garments_per_participant: int = Field(ge=1)
    motions: list[str] = Field(min_length=1)
    motions_per_participant: int = Field(ge=1)
    methods: list[str] = Field(min_length=1)

    _g = field_validator("garments")(lambda v: _check_levels(v, V.GARMENTS, "garment"))
    _m = field_validator("motions")(lambda v: _check_levels(v, V.CANONICAL_MOTIONS, "motion"))
    _me = field_validator("methods")(_methods)

    @model_validator(mode="after")
    def _subset_sizes(self) -> HumanDesign:
        if self.garments_per_participant > len(self.garments):
            raise ValueError(
                f"garments_per_participant = {self.garments_per_participant} exceeds the {len(self.garments)} garments"
            )
        if self.motions_per_participant > len(self.motions):
            raise ValueError(
                f"motions_per_participant = {self.motions_per_participant} exceeds the {len(self.motions)} motions"
            )
        return self


class CapabilityDesign(_Model):
    """Capability test: swings by plane x amplitude x frequency, every cell once per participant."""

    kind: Literal["capability"] = "capability"
    participants: int = Field(ge=1, le=999)
    garment: str
    methods: list[str] = Field(min_length=1)
    motions: list[str] = Field(min_length=1)
    amplitudes_cm: list[float] = Field(min_length=1)
    frequencies_hz: list[float] = Field(min_length=1)
    repetitions_per_participant: int = Field(default=1, ge=1)

    _me = field_validator("methods")(_methods)
    _m = field_validator("motions")(lambda v: _check_levels(v, V.CAPABILITY_MOTIONS, "motion"))

    @field_validator("garment")
    @classmethod
    def _garment(cls, v: str) -> str:
        if v not in V.GARMENTS:
            raise ValueError(f"unknown garment {v!r} (expected one of {', '.join(V.GARMENTS)})")
        return v

    @field_validator("amplitudes_cm")
    @classmethod
    def _amps(cls, v: list[float]) -> list[float]:
        for i, a in enumerate(v):
            if not 0 < a <= 150:
                raise ValueError(f"[{i}]: amplitude {a} cm outside (0, 150]")
        return v

    @field_validator("frequencies_hz")
    @classmethod
    def _freqs(cls, v: list[float]) -> list[float]:
        for i, f in enumerate(v):
            if not 0 < f <= 3:
                raise ValueError(f"[{i}]: frequency {f} Hz outside (0, 3]")
        return v


class SimBenchmarkDesign(_Model):
    """Simulation benchmark: randomised scenarios per speed, the same scenarios for every method."""

    kind: Literal["sim_benchmark"] = "sim_benchmark"
    body_models: list[str] = Field(min_length=1)
    garments: list[str] = Field(min_length=1)
    motions: list[str] = Field(min_length=1)
    speeds_rad_s: list[float] = Field(min_length=1)
    trials_per_method_and_speed: int = Field(ge=1, le=10_000)
    methods: list[str] = Field(min_length=1)
    shoulder_range_deg: float = Field(default=45.0, gt=0, le=180)
    elbow_range_deg: float = Field(default=45.0, gt=0, le=180)

    _b = field_validator("body_models")(lambda v: _check_levels(v, V.BODY_MODELS, "body model"))
    _g = field_validator("garments")(lambda v: _check_levels(v, V.GARMENTS, "garment"))
    _m = field_validator("motions")(lambda v: _check_levels(v, V.SIM_PATTERNS, "motion pattern"))
    _me = field_validator("methods")(_methods)

    @field_validator("speeds_rad_s")
    @classmethod
    def _speeds(cls, v: list[float]) -> list[float]:
        for i, s in enumerate(v):
            if not 0 <= s <= 5:
                raise ValueError(f"[{i}]: joint speed {s} rad/s outside [0, 5]")
        return v


class Phases(_Model):
    """``motion_delay_s``: once the hand is through the opening the participant is cued to start the motion
    and starts it this long later (the cue counts it down; the simulated participant does the same);
    ``motion_ramp_s``: the motion comes up to speed over this long. Left out: the motion starts in the tick
    the hand is through, with the simulator's 0.4 s ramp."""

    sequence: list[Literal["static_insertion", "motion"]] = Field(min_length=1)
    motion_delay_s: float | None = Field(default=None, ge=0, le=30)
    motion_ramp_s: float | None = Field(default=None, ge=0, le=5)


class Termination(_Model):
    stall_timeout_s: float = Field(gt=0, le=60)
    sim_max_steps: int = Field(ge=1, le=100_000)
    end_on_invalid_contact: bool = True
    # How long the camera or the robot may stay silent before the trial ends as a device fault (left out: the
    # runner's 0.5 s, studyapp.runner.safety.SafetyLimits).
    device_timeout_s: float | None = Field(default=None, gt=0, le=5)


class Safety(_Model):
    max_joint_momentum_kgms: float = Field(gt=0, le=20.0)  # never above the UR e-Series limit the paper uses
    max_tool_force_n: float = Field(gt=0, le=120.0)


class Adaptation(_Model):
    """The trajectory adaptation's bound and trust gate for this protocol's trials; a key left out keeps the
    adapter's own default (policies.adaptation.AdapterConfig). ``rho``: the bound on one correction's
    ||Log T|| (metres and radians together); ``max_region_speed_m_s`` and ``speed_slack_m``: a registration
    implying a faster arm region than this (plus the slack) is not trusted (0: no check)."""

    rho: float | None = Field(default=None, ge=0, le=100)
    max_region_speed_m_s: float | None = Field(default=None, ge=0, le=100)
    speed_slack_m: float | None = Field(default=None, ge=0, le=1)
    chosen_by: str | None = None  # where the values came from (the sweep, its seed), for the reader

    def overrides(self) -> dict[str, float]:
        """The keys set, as AdapterConfig fields."""
        keys = ("rho", "max_region_speed_m_s", "speed_slack_m")
        return {k: float(getattr(self, k)) for k in keys if getattr(self, k) is not None}


class Control(_Model):
    chunk_rate_hz: float = Field(gt=0, le=100)
    adaptation_rate_hz: float = Field(gt=0, le=1000)
    prediction_horizon: int = Field(ge=1, le=64)
    execution_horizon: int = Field(ge=1, le=64)
    adaptation: Adaptation = Adaptation()
    # When the adaptation's process dies mid-trial: "end" the trial as a device fault (the robot held), or
    # "continue" with the correction in force held and later chunks uncorrected (the event is recorded).
    on_adaptation_fault: Literal["end", "continue"] = "end"

    @model_validator(mode="after")
    def _horizons(self) -> Control:
        if self.execution_horizon > self.prediction_horizon:
            raise ValueError("execution_horizon exceeds prediction_horizon")
        if self.adaptation_rate_hz < self.chunk_rate_hz:
            raise ValueError("adaptation_rate_hz is below chunk_rate_hz")
        return self


class Rating(_Model):
    key: str
    label: str
    levels: list[str] = Field(min_length=2)
    scores: list[float] = Field(min_length=2)

    @field_validator("key")
    @classmethod
    def _key(cls, v: str) -> str:
        if v not in V.RATINGS:
            raise ValueError(f"unknown rating {v!r} (expected one of {', '.join(V.RATINGS)})")
        return v

    @model_validator(mode="after")
    def _levels(self) -> Rating:
        if len(self.levels) != len(self.scores):
            raise ValueError(f"{len(self.levels)} levels but {len(self.scores)} scores")
        if any(not 0.0 <= s <= 1.0 for s in self.scores):
            raise ValueError(f"scores must lie in [0, 1], got {self.scores}")
        if any(a <= b for a, b in zip(self.scores, self.scores[1:], strict=False)):
            raise ValueError(f"scores must fall strictly from the best level to the worst, got {self.scores}")
        return self


class Outcomes(_Model):
    """``shoulder_line_cm``: where the sleeve counts as fully on, this far from the shoulder joint along the
    arm (the acromion, where a measured arm length ends). The simulator's dressing ratio is the covered length
    over hand tip to this line, so it reaches 1 exactly when dressing is complete."""

    dressing_ratio: bool = True
    insertion_success: bool = True
    shoulder_line_cm: float = Field(default=5.0, ge=0, le=15)


class Consent(_Model):
    form_version: str = Field(min_length=1)


OPERATOR_STOP_RULES = ("ask", "counts", "rerun")


class Trials(_Model):
    """What an operator stop means for the trial. ``ask``: the operator decides after each stop whether the
    stopped attempt counts as the trial's result or the trial runs again (a new attempt; the stopped one is kept);
    ``counts`` / ``rerun``: the protocol decides. Either way the operator is asked why the robot was stopped."""

    operator_stop: Literal["ask", "counts", "rerun"] = "ask"


BLINDABLE = ("participant", "experimenter")


class Blinding(_Model):
    """Who must not learn which method runs: the participant always (a trial is named by its code on every
    screen a participant may see); the experimenter too where listed, until someone unblinds the study with a
    typed reason (recorded, with every later view of the key)."""

    blinded: list[Literal["participant", "experimenter"]] = Field(default_factory=lambda: ["participant"])

    @field_validator("blinded")
    @classmethod
    def _participant_always(cls, v: list[str]) -> list[str]:
        if "participant" not in v:
            raise ValueError(
                "the participant is always blinded; list 'participant' (and 'experimenter' if so)"
            )
        if len(set(v)) != len(v):
            raise ValueError(f"lists someone twice: {v}")
        return v

    @property
    def experimenter(self) -> bool:
        return "experimenter" in self.blinded


class Timing(_Model):
    """The rates a real-time trial must hold to count as a valid trial of its method (the loop's own wall-clock
    figures): at most this share of late control ticks and of stale commands (no action to command), and at
    least this many fresh adaptation corrections a second for a method with trajectory adaptation (default:
    ``control.adaptation_rate_hz``). An attempt that misses them is flagged; the report can leave it out."""

    max_late_tick_fraction: float = Field(default=0.01, ge=0, le=1)
    max_stale_command_fraction: float = Field(default=0.01, ge=0, le=1)
    min_fresh_correction_hz: float | None = Field(default=None, gt=0, le=1000)


class ProtocolSpec(_Model):
    schema_version: Literal[1]
    name: Annotated[str, Field(pattern=r"^[a-z][a-z0-9_]*$")]
    title: str
    kind: Literal["human", "capability", "sim_benchmark"]
    backend: Literal["real", "sim"]
    design: Annotated[HumanDesign | CapabilityDesign | SimBenchmarkDesign, Field(discriminator="kind")]
    phases: Phases
    termination: Termination
    safety: Safety
    control: Control
    outcomes: Outcomes = Outcomes()
    ratings: list[Rating] = Field(default_factory=list)
    consent: Consent | None = None
    trials: Trials = Trials()
    blinding: Blinding = Blinding()
    timing: Timing = Timing()

    @model_validator(mode="before")
    @classmethod
    def _design_by_kind(cls, data: object) -> object:
        # The design's shape follows the protocol's `kind`; the tag is copied in so errors name the right keys.
        if isinstance(data, dict) and isinstance(data.get("design"), dict) and "kind" in data:
            data = {**data, "design": {**data["design"], "kind": data["kind"]}}
        return data

    @property
    def methods(self) -> list[str]:
        return list(self.design.methods)

    def rating(self, key: str) -> Rating:
        for r in self.ratings:
            if r.key == key:
                return r
        raise KeyError(key)


@dataclass(frozen=True, kw_only=True)
class Protocol:
    """A validated protocol with the exact text it came from; the text and its sha256 are frozen into a study."""

    spec: ProtocolSpec
    text: str
    source: str

    @property
    def sha256(self) -> str:
        return hashlib.sha256(self.text.encode("utf-8")).hexdigest()

    @property
    def name(self) -> str:
        return self.spec.name


def _format_loc(loc: tuple[object, ...]) -> str:
    out = ""
    for part in loc:
        if isinstance(part, int):
            out += f"[{part}]"
        elif part in ("human", "capability", "sim_benchmark") and out == "design":
            continue
        else:
            out += ("." if out else "") + str(part)
    return out or "(top level)"


def parse_protocol(text: str, source: str = "<string>") -> Protocol:
    """Validate protocol TOML text; raise ProtocolError naming `source`, the key and what was expected."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ProtocolError(f"{source}: not valid TOML: {exc}") from None
    try:
        spec = ProtocolSpec.model_validate(data)
    except ValidationError as exc:
        lines = []
        for err in exc.errors():
            msg = str(err["msg"]).removeprefix("Value error, ")
            loc = _format_loc(tuple(err["loc"]))
            if err["type"] == "extra_forbidden":
                msg = "unknown key (not part of the protocol format)"
            # Validators report list positions as a "[i]: ..." prefix; glue it to the key.
            lines.append(f"{source}: {loc}{msg}" if msg.startswith("[") else f"{source}: {loc}: {msg}")
        raise ProtocolError("\n".join(lines)) from None
    return Protocol(spec=spec, text=text, source=source)


def builtin_names() -> list[str]:
    return sorted(p.stem for p in BUILTIN_DIR.glob("*.toml"))


def load_protocol(name_or_path: str | Path) -> Protocol:
    """Load a built-in protocol by name (e.g. ``canonical_motion``) or a protocol file by path."""
    path = Path(name_or_path)
    if path.suffix != ".toml" and not path.exists():
        candidate = BUILTIN_DIR / f"{name_or_path}.toml"
        if not candidate.exists():
            raise ProtocolError(
                f"no protocol named {str(name_or_path)!r}: not a file, and not a built-in "
                f"(built-ins: {', '.join(builtin_names())})"
            )
        path = candidate
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ProtocolError(f"{path}: no such protocol file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ProtocolError(f"{path}: cannot read protocol file: {exc}") from None
    return parse_protocol(text, source=str(path))
