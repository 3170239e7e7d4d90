"""The robot's own safety configuration, read back and compared with the protocol's before a trial may start.

What the UR controller reports (over the dashboard server and RTDE): model, serial, PolyScope version, safety
status and mode, remote control, the step time. What it does not report: the numeric limits (force, momentum,
tool speed). Those come from the lab settings, where whoever configured the pendant copied them together with
the safety checksum the pendant shows; they must not be looser than the protocol's, so the controller enforces
the protocol's promise even if this software failed.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

# A controller limit this far below the protocol's would stop trials before the protocol's own rule does.
TOO_STRICT = 0.75


@dataclass(frozen=True, kw_only=True)
class ProtocolLimits:
    max_tool_force_n: float = 120.0  # the protocol schema's ceilings (protocols.schema.Safety)
    max_joint_momentum_kgms: float = 20.0

    @classmethod
    def of(cls, safety: Any) -> ProtocolLimits:
        return cls(
            max_tool_force_n=float(safety.max_tool_force_n),
            max_joint_momentum_kgms=float(safety.max_joint_momentum_kgms),
        )


@dataclass(frozen=True, kw_only=True)
class SafetyFinding:
    ok: bool  # False: a trial must not start
    what: str


def compare(
    lab_safety: Any, limits: ProtocolLimits, report: dict[str, Any] | None, *, max_tcp_speed_mps: float
):
    """Findings, blocking ones first. ``lab_safety``: studyapp.lab_settings.RobotSafetyConfig; ``report``: the
    controller's (URRtdeArm.controller_report), None when it could not be read."""
    out: list[SafetyFinding] = []
    for name, robot_v, proto_v, unit in (
        ("force", lab_safety.force_limit_n, limits.max_tool_force_n, "N"),
        ("momentum", lab_safety.momentum_limit_kgms, limits.max_joint_momentum_kgms, "kg m/s"),
    ):
        if robot_v > proto_v:
            out.append(SafetyFinding(ok=False, what=(
                f"the robot's {name} limit {robot_v:g} {unit} is above the protocol's {proto_v:g} {unit}: set it on "
                f"the pendant (Installation > Safety) to at most {proto_v:g} and update the lab settings"
            )))  # fmt: skip
        elif robot_v < TOO_STRICT * proto_v:
            out.append(SafetyFinding(ok=True, what=(
                f"note: the robot's {name} limit {robot_v:g} {unit} is well below the protocol's {proto_v:g} "
                f"{unit}; trials may end in protective stops before the protocol's own limit"
            )))  # fmt: skip
    if lab_safety.tcp_speed_limit_mps < max_tcp_speed_mps:
        out.append(SafetyFinding(ok=True, what=(
            f"note: the adapter's speed cap {max_tcp_speed_mps:g} m/s is above the robot's tool speed limit "
            f"{lab_safety.tcp_speed_limit_mps:g} m/s; the controller will slow or stop the arm first"
        )))  # fmt: skip
    if report is None:
        out.append(SafetyFinding(ok=False, what="the controller's safety state could not be read"))
        return sorted(out, key=lambda f: f.ok)
    if not str(report.get("model", "")).upper().startswith("UR10"):
        out.append(
            SafetyFinding(ok=False, what=f"the robot reports model {report.get('model')!r}, not a UR10e")
        )
    if "NORMAL" not in str(report.get("safety_status", "")).upper():
        out.append(
            SafetyFinding(ok=False, what=f"the controller's safety status is {report.get('safety_status')!r}")
        )
    if report.get("safety_mode") not in ("normal", None):
        out.append(
            SafetyFinding(ok=False, what=f"the controller's safety mode is {report.get('safety_mode')!r}")
        )
    if report.get("remote_control") is False:
        out.append(
            SafetyFinding(ok=False, what="the pendant is in local control: switch it to Remote Control")
        )
    step = report.get("step_time_s")
    if step is not None and abs(float(step) - 0.002) > 1e-4:
        out.append(
            SafetyFinding(ok=True, what=f"note: step time {step} s (an e-Series runs at 0.002 s, 500 Hz)")
        )
    return sorted(out, key=lambda f: f.ok)


def blocking(findings: list[SafetyFinding]) -> list[str]:
    return [f.what for f in findings if not f.ok]
