"""Whether a real-time trial held the protocol's rates ([timing]): one judgement for the live view (over the trial
so far) and for the attempt's record (over the whole trial), so a trial the machine could not run at its rates is
never taken for a trial of its method. Lockstep trials are not judged (the world waited for the computation)."""

from __future__ import annotations

from dataclasses import dataclass

from protocols.schema import ProtocolSpec


@dataclass(frozen=True, kw_only=True)
class TimingRules:
    max_late_tick_fraction: float
    max_stale_command_fraction: float
    min_fresh_correction_hz: float | None  # None: the method runs without trajectory adaptation

    @classmethod
    def of(cls, spec: ProtocolSpec, *, use_adaptation: bool) -> TimingRules:
        t = spec.timing
        fresh = t.min_fresh_correction_hz or spec.control.adaptation_rate_hz
        return cls(
            max_late_tick_fraction=t.max_late_tick_fraction,
            max_stale_command_fraction=t.max_stale_command_fraction,
            min_fresh_correction_hz=fresh if use_adaptation else None,
        )

    def problems(
        self, *, ticks: int, late_ticks: int, stale_commands: int, fresh_correction_hz: float | None
    ) -> tuple[str, ...]:
        """What the loop missed, each as a short phrase with its figure; () when it held every rate."""
        out = []
        if ticks > 0:
            late = late_ticks / ticks
            if late > self.max_late_tick_fraction:
                out.append(f"{late:.1%} late ticks (at most {self.max_late_tick_fraction:.0%})")
            stale = stale_commands / ticks
            if stale > self.max_stale_command_fraction:
                out.append(f"{stale:.1%} stale commands (at most {self.max_stale_command_fraction:.0%})")
        floor = self.min_fresh_correction_hz
        if floor is not None and fresh_correction_hz is not None and fresh_correction_hz < floor:
            out.append(f"{fresh_correction_hz:.1f} Hz fresh corrections (at least {floor:g})")
        return tuple(out)
