"""A recording as a timeline: per-tick series, events as marks, the end where it happened, values at a cursor.

Everything a face draws is computed here: the series against their limits, the marks with their words, the value
of each series at any instant, the next and previous event, and text lanes (one character per time bin with a
style name) that the terminal face only colours. What the recording does not carry is said ("not recorded"),
never made up; the adaptation's details are flagged ``engineering`` so that a blinded face can keep them behind
its engineering panel (they tell a method with trajectory adaptation from one without).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from studyapp.replay.reader import LazyRecording
from studyapp.runner.events import CORRECTION_CODES  # telemetry's correction_state: an index of this tuple

_STATE_RANK = {"off": 0, "fresh": 1, "repeated": 2, "held": 3, "stale": 4}  # which one a time bin shows
SAFETY_REASONS = ("safety_force", "safety_momentum", "protective_stop", "stall", "device_fault")
BLOCKS = "▁▂▃▄▅▆▇█"
LABEL_WIDTH = 7  # the lanes' label column


@dataclass(frozen=True, kw_only=True)
class Series:
    """One per-tick series (aligned with :attr:`Timeline.t_s`), or the reason it is not there."""

    key: str
    label: str
    unit: str
    values: np.ndarray | None  # (N,) float / int codes / bool; None: not recorded
    limit: float | None = None  # a safety limit: the lane is drawn against it and coloured as it nears it
    scale: float | None = None  # a lane's full height where there is no limit (the ratio's 1.0)
    note: str = ""  # why it is missing, or how it was derived
    engineering: bool = False  # tells methods with and without the adaptation apart

    @property
    def recorded(self) -> bool:
        return self.values is not None


@dataclass(frozen=True, kw_only=True)
class Mark:
    """An event on the timeline."""

    t_s: float
    kind: str  # the recording's event kind, or "chunk" (a chunk's cloud)
    symbol: str  # one character on the events lane
    text: str
    severity: str  # info | warn | stop
    ends: bool = False  # the event that ended the trial


@dataclass(frozen=True, kw_only=True)
class End:
    """How and where the attempt ended: ``t_s`` the instant, ``tick`` the last recorded tick at or before it."""

    reason: str  # a termination reason, or "interrupted" (no end recorded)
    t_s: float
    tick: int  # -1 when no tick was recorded
    text: str  # the end in full: reason, instant, tick and what happened
    recorded: bool
    short: str = ""  # the same in fewer words, the instant first (a terminal line cuts the rest)


@dataclass(frozen=True, kw_only=True)
class Reading:
    """One value at the cursor, in words."""

    label: str
    text: str
    level: str = "ok"  # ok | warn | high | over | muted
    engineering: bool = False


@dataclass(frozen=True, kw_only=True)
class Lane:
    """A text row of the timeline: one character and one style name per time bin."""

    key: str
    label: str
    cells: str
    styles: tuple[str, ...]


def _level(share: float) -> str:
    return "over" if share >= 1.0 else "high" if share >= 0.8 else "warn" if share >= 0.5 else "ok"


def _f(x: Any) -> float | None:
    return float(x) if isinstance(x, int | float) and not isinstance(x, bool) and math.isfinite(x) else None


class Timeline:
    """The timeline of one recording. Reads the telemetry's small columns (never the clouds) when built."""

    def __init__(self, rec: LazyRecording) -> None:
        self.rec = rec
        meta = rec.meta
        self.t_s = rec.times("telemetry")  # (N,) the ticks
        rate = _f(meta.get("control_rate_hz"))
        if rate is None and len(self.t_s) > 1:
            rate = 1.0 / float(np.median(np.diff(self.t_s)))
        self.period_s = 1.0 / rate if rate else 1.0 / 60.0
        limits = meta.get("limits") if isinstance(meta.get("limits"), dict) else {}
        self.limits = {k: _f(v) for k, v in limits.items()}
        self.summary = rec.summary or {}
        self.use_adaptation = self._uses_adaptation()
        cols = rec.columns(
            "telemetry",
            ["phase", "tool_force_n", "joint_momentum_kgms", "stale", "dressing_ratio", "stall_s", "late",
             "correction_state", "correction"],
        )  # fmt: skip
        self.series: dict[str, Series] = {}
        self._build_series(cols)
        self.chunk_times = rec.times("clouds")
        self._end_event: dict[str, Any] | None = None  # the event that ended the trial, when it has one
        self.end = self._end()
        self.marks = self._marks()
        last = [self.end.t_s]
        if len(self.t_s):
            last.append(float(self.t_s[-1]))
        last += [e["t_s"] for e in rec.events if _f(e.get("t_s")) is not None]
        self.t_end_s = max(max(last), self.period_s)
        self._lane_cache: dict[tuple[int, float, bool], list[Lane]] = {}

    # -- building -----------------------------------------------------------------------------------------------
    def _uses_adaptation(self) -> bool:
        flag = self.rec.meta.get("use_adaptation")
        if isinstance(flag, bool):
            return flag
        return "adaptation" in self.rec.streams

    def _build_series(self, cols: dict[str, Any]) -> None:
        n = len(self.t_s)
        lim = self.limits
        phase = cols.get("phase")
        self.series["phase"] = Series(key="phase", label="phase", unit="",
                                      values=None if phase is None else np.asarray(phase, dtype=np.int64))  # fmt: skip
        ratio = cols.get("dressing_ratio")
        end_ratio = _f(self.summary.get("dressing_ratio_gt"))
        at_end = f" (end: {end_ratio:.2f}, simulator)" if end_ratio is not None else ""
        if ratio is None:
            self.series["ratio"] = Series(key="ratio", label="ratio", unit="", values=None,
                                          note=f"not recorded{at_end}")  # fmt: skip
        else:
            ratio = np.asarray(ratio, dtype=np.float64)
            measured = bool(np.isfinite(ratio).any())
            self.series["ratio"] = Series(key="ratio", label="ratio", unit="", values=ratio if measured else None,
                                          scale=1.0, note="" if measured else "not measured in the trial "
                                          "(the rig: measured afterwards)")  # fmt: skip
        force = cols.get("tool_force_n")
        if force is not None:
            force = np.asarray(force, dtype=np.float64)
            force = np.linalg.norm(force, axis=1) if force.ndim == 2 else force
        self.series["force"] = Series(key="force", label="force", unit="N", values=force,
                                      limit=lim.get("max_tool_force_n"), note="" if force is not None else "not recorded")  # fmt: skip
        mom = cols.get("joint_momentum_kgms")
        self.series["momentum"] = Series(key="momentum", label="moment", unit="kg·m/s",
                                         values=None if mom is None else np.asarray(mom, dtype=np.float64),
                                         limit=lim.get("max_joint_momentum_kgms"))  # fmt: skip
        stall = cols.get("stall_s")
        self.series["stall"] = Series(key="stall", label="stall", unit="s",
                                      values=None if stall is None else np.asarray(stall, dtype=np.float64),
                                      limit=lim.get("stall_timeout_s"), note="" if stall is not None else "not recorded")  # fmt: skip
        stale = cols.get("stale")
        stale = np.zeros(n, dtype=bool) if stale is None else np.asarray(stale, dtype=bool)
        self.series["stale"] = Series(key="stale", label="stale", unit="", values=stale)
        late = cols.get("late")
        total_late = (self.summary.get("loop") or {}).get("late_ticks")
        in_all = f" ({total_late} in all)" if isinstance(total_late, int) else ""
        self.series["late"] = Series(key="late", label="late", unit="",
                                     values=None if late is None else np.asarray(late, dtype=bool),
                                     note="" if late is not None else f"not recorded{in_all}")  # fmt: skip
        self.series["correction"] = self._correction_series(cols, stale)
        corr = cols.get("correction")
        mm = None
        if corr is not None and np.ndim(corr) == 3:
            mm = np.linalg.norm(np.asarray(corr)[:, :3, 3], axis=1) * 1000.0
        self.series["correction_mm"] = Series(key="correction_mm", label="corr.", unit="mm", values=mm,
                                              engineering=True, note="" if mm is not None else "not recorded")  # fmt: skip

    def _correction_series(self, cols: dict[str, Any], stale: np.ndarray) -> Series:
        codes = cols.get("correction_state")
        if codes is not None:
            return Series(key="correction", label="corr.", unit="", engineering=True,
                          values=np.asarray(codes, dtype=np.int64))  # fmt: skip
        n = len(self.t_s)
        if not self.use_adaptation:
            values = np.full(n, CORRECTION_CODES.index("off"))
            return Series(key="correction", label="corr.", unit="", values=values, engineering=True,
                          note="off: the method runs without trajectory adaptation")  # fmt: skip
        # Older recordings: the state follows from what the loop wrote. A row in the adaptation stream is written
        # exactly at the ticks whose correction was fresh or held (with its `held` flag); a stale tick is flagged
        # in telemetry; every other tick repeated the last result.
        values = np.full(n, CORRECTION_CODES.index("repeated"))
        t_ad = self.rec.times("adaptation")
        held = self.rec.column("adaptation", "held")
        if len(t_ad) and n:
            idx = np.clip(np.searchsorted(self.t_s, t_ad - 1e-9), 0, n - 1)
            same = np.abs(self.t_s[idx] - t_ad) < 1e-6
            h = np.zeros(len(t_ad), dtype=bool) if held is None else np.asarray(held, dtype=bool)
            values[idx[same & ~h]] = CORRECTION_CODES.index("fresh")
            values[idx[same & h]] = CORRECTION_CODES.index("held")
        values[stale] = CORRECTION_CODES.index("stale")
        return Series(key="correction", label="corr.", unit="", values=values, engineering=True,
                      note="derived from the adaptation stream (this recording has no per-tick state)")  # fmt: skip

    def _marks(self) -> list[Mark]:
        marks: list[Mark] = []
        for e in self.rec.events:
            t = _f(e.get("t_s"))
            kind = str(e.get("kind"))
            if t is None or kind == "trial_finished":
                continue
            marks.append(_mark(kind, t, e, ends=e is self._end_event))
        for k, t in enumerate(self.chunk_times):
            marks.append(Mark(t_s=float(t), kind="chunk", symbol="·", severity="info",
                              text=f"chunk {k + 1} of {len(self.chunk_times)}: its cloud observed"))  # fmt: skip
        marks.sort(key=lambda m: (m.t_s, m.kind == "chunk"))
        return marks

    def _end(self) -> End:
        finished = next((e for e in reversed(self.rec.events) if e.get("kind") == "trial_finished"), None)
        reason = (finished or {}).get("reason") or self.summary.get("termination_reason")
        last_t = float(self.t_s[-1]) if len(self.t_s) else 0.0
        if not reason:
            return End(reason="interrupted", t_s=last_t, tick=len(self.t_s) - 1, recorded=False,
                       text=f"no end recorded: the recording stops at {last_t:.2f} s (its last whole chunk)",
                       short=f"no end recorded: stops at {last_t:.2f} s (last whole chunk)")  # fmt: skip
        reason = str(reason)
        cause = None
        if reason in SAFETY_REASONS:
            cause = _last(self.rec.events, "safety", lambda e: e.get("safety_kind") == reason)
        elif reason == "invalid_contact":
            cause = _last(self.rec.events, "invalid_contact", lambda e: e.get("ends", True) is not False)
        elif reason in ("operator_stop", "simulator_fault", "garment_dislodged"):
            cause = _last(self.rec.events, reason)
        self._end_event = cause
        t = _f(cause.get("t_s")) if cause else None
        if t is None:  # the sleeve on, the step cap: the last tick recorded is the one that ended it
            t = last_t if len(self.t_s) else _f((finished or {}).get("t_s")) or 0.0
        tick = int(np.searchsorted(self.t_s, t + 1e-6, side="right")) - 1
        words = _mark(str(cause["kind"]), t, cause).text if cause else reason.replace("_", " ")
        if reason == "dressing_complete" and self.series["ratio"].recorded:
            words += f" (ratio {self.series['ratio'].values[tick]:.2f})"  # type: ignore[index]
        elif reason == "dressing_complete" and _f(self.summary.get("dressing_ratio_gt")) is not None:
            words += f" (ratio {self.summary['dressing_ratio_gt']:.2f})"
        return End(reason=reason, t_s=t, tick=tick, recorded=True,
                   text=f"ended: {reason} at {t:.2f} s ({f'tick {tick}' if tick >= 0 else 'no tick recorded'}): {words}",
                   short=f"ended at {t:.2f} s: {words}")  # fmt: skip

    # -- queries ------------------------------------------------------------------------------------------------
    @property
    def ticks(self) -> int:
        return len(self.t_s)

    def tick_at(self, t_s: float) -> int | None:
        """The last tick at or before `t_s` (None before the first)."""
        i = int(np.searchsorted(self.t_s, t_s + 1e-6, side="right")) - 1
        return i if i >= 0 else None

    def events(self) -> list[Mark]:
        """The marks one steps through with next/previous: every event but the chunk installs."""
        return [m for m in self.marks if m.kind != "chunk"]

    def next_event(self, t_s: float) -> Mark | None:
        return next((m for m in self.events() if m.t_s > t_s + 1e-6), None)

    def previous_event(self, t_s: float) -> Mark | None:
        return next((m for m in reversed(self.events()) if m.t_s < t_s - 1e-6), None)

    def readings(self, t_s: float, *, engineering: bool) -> list[Reading]:
        """Every value at `t_s`, in words; with ``engineering=False`` the adaptation's are left out."""
        i = self.tick_at(t_s)
        out = [Reading(label="time", text=self._time_text(t_s, i))]
        if i is None:
            return out
        s = self.series
        phase = s["phase"].values
        out.append(Reading(label="phase", text="–" if phase is None else
                           ("motion" if phase[i] else "static insertion")))  # fmt: skip
        ratio = s["ratio"]
        out.append(Reading(label="ratio", text=f"{ratio.values[i]:.2f}", level="ok") if ratio.values is not None
                   else Reading(label="ratio", text=ratio.note, level="muted"))  # fmt: skip
        for key in ("force", "momentum", "stall"):
            out.append(_vs_limit(s[key], i))
        stale, late = s["stale"].values, s["late"]
        stale_now = stale is not None and bool(stale[i])
        loop = "STALE: no action, the robot holds" if stale_now else "command sent"
        level = "over" if stale_now else "ok"
        if late.values is None:
            loop = f"{'STALE' if stale_now else 'sent'} · late {late.note}"
        elif late.values[i]:
            loop, level = loop + " · LATE", "warn" if level == "ok" else level
        else:
            loop += " · on time"
        out.append(Reading(label="loop", text=loop, level=level))
        if engineering:
            code = s["correction"].values
            state = (
                CORRECTION_CODES[int(code[i])]
                if code is not None and 0 <= code[i] < len(CORRECTION_CODES)
                else "?"
            )
            mm = s["correction_mm"].values
            text = _STATE_WORDS.get(state, state) + (
                f" · {mm[i]:.1f} mm" if mm is not None and state != "off" else ""
            )
            lvl = {"held": "warn", "stale": "over"}.get(state, "ok")
            out.append(Reading(label="corr.", text=text, level=lvl, engineering=True))
        last = next((m for m in reversed(self.events()) if m.t_s <= t_s + 1e-6), None)
        if last is not None:
            level = "over" if last.ends or last.severity == "stop" else _SEVERITY_LEVEL[last.severity]
            out.append(Reading(label="event", text=f"{last.t_s:.2f} s {last.text}", level=level))
        return out

    def _time_text(self, t_s: float, i: int | None) -> str:
        text = f"{t_s:6.2f} s"
        if i is not None:
            text += f" · tick {i} of {self.ticks - 1}"
        if t_s > self.end.t_s + 1e-6:
            text += f" · after the end ({self.end.t_s:.2f} s)"
        return text

    # -- text lanes -----------------------------------------------------------------------------------------------
    @staticmethod
    def column(t_s: float, width: int, t_axis_s: float) -> int:
        """The lane column (time bin) of an instant."""
        return int(min(max(t_s / t_axis_s * width, 0), width - 1)) if t_axis_s > 0 else 0

    def lanes(self, width: int, t_axis_s: float | None = None, *, engineering: bool) -> list[Lane]:
        """The timeline as text rows of `width` bins over [0, t_axis_s] (default: this attempt's end). Cached."""
        t_axis = self.t_end_s if t_axis_s is None else t_axis_s
        key = (width, round(t_axis, 9), engineering)
        hit = self._lane_cache.get(key)
        if hit is None:
            hit = self._lane_cache[key] = self._lanes(width, t_axis, engineering)
        return hit

    def _bins(self, width: int, t_axis: float) -> _Bins | None:
        """Which ticks fall in which time bin; a bin no tick starts in, inside a tick's period (a short trial
        on a wide lane), shows that tick."""
        if not len(self.t_s):
            return None
        cols = np.clip((self.t_s / t_axis * width).astype(np.int64), 0, width - 1)
        present = np.zeros(width, dtype=bool)
        present[cols] = True
        starts = np.arange(width) * t_axis / width
        src = np.searchsorted(self.t_s, starts + 1e-9, side="right") - 1
        fill = np.where(~present & (src >= 0) & (starts < self.t_s[-1] + self.period_s), src, -1)
        return _Bins(cols=cols, fill=fill, present=present | (fill >= 0), width=width)

    def _lanes(self, width: int, t_axis: float, engineering: bool) -> list[Lane]:
        cols = self._bins(width, t_axis)
        present = cols.present if cols is not None else np.zeros(width, dtype=bool)
        s = self.series
        out = [axis_lane(width, t_axis)]
        phase = s["phase"].values
        if phase is not None and cols is not None:
            m = _bin_max(phase.astype(np.float64), cols, width)
            cells = ["▓" if v >= 1 else "░" if p else " " for v, p in zip(m, present, strict=True)]
            out.append(Lane(key="phase", label="phase", cells="".join(cells),
                            styles=tuple("motion" if c == "▓" else "static" for c in cells)))  # fmt: skip
        else:
            out.append(_note_lane("phase", "not recorded", width))
        for key in ("ratio", "force", "momentum", "stall"):
            out.append(self._level_lane(s[key], cols, present, width))
        if engineering:
            out.append(self._state_lane(cols, present, width))
        else:
            out.append(_note_lane("corr.", "behind the engineering panel (e)", width))
        out.append(self._loop_lane(cols, present, width))
        out.append(self._events_lane(width, t_axis))
        return out

    def _level_lane(self, series: Series, cols: _Bins | None, present: np.ndarray, width: int) -> Lane:
        if series.values is None or cols is None:
            return _note_lane(series.label, series.note or "not recorded", width)
        v = np.nan_to_num(series.values.astype(np.float64), nan=0.0)
        m = _bin_max(v, cols, width)
        scale = series.limit or series.scale or (float(np.max(v)) if len(v) and np.max(v) > 0 else 1.0)
        cells, styles = [], []
        for value, p in zip(m, present, strict=True):
            if not p:
                cells.append(" ")
                styles.append("none")
                continue
            share = value / scale
            cells.append(BLOCKS[int(min(max(math.ceil(share * 8) - 1, 0), 7))])
            styles.append(_level(share) if series.limit else "ok")
        return Lane(key=series.key, label=series.label, cells="".join(cells), styles=tuple(styles))

    def _state_lane(self, cols: _Bins | None, present: np.ndarray, width: int) -> Lane:
        code = self.series["correction"].values
        if code is None or cols is None:
            return _note_lane("corr.", "not recorded", width)
        rank = np.array(
            [_STATE_RANK[CORRECTION_CODES[c]] if 0 <= c < len(CORRECTION_CODES) else 0 for c in code]
        )
        m = _bin_max(rank.astype(np.float64), cols, width)
        by_rank = {v: k for k, v in _STATE_RANK.items()}
        cells, styles = [], []
        for value, p in zip(m, present, strict=True):
            state = by_rank[int(value)] if p else None
            cells.append(_STATE_CELL.get(state, " "))
            styles.append(state or "none")
        return Lane(key="correction", label="corr.", cells="".join(cells), styles=tuple(styles))

    def _loop_lane(self, cols: _Bins | None, present: np.ndarray, width: int) -> Lane:
        if cols is None:
            return _note_lane("loop", "not recorded", width)
        stale = _bin_max(self.series["stale"].values.astype(np.float64), cols, width)  # type: ignore[union-attr]
        late_v = self.series["late"].values
        late = _bin_max(late_v.astype(np.float64), cols, width) if late_v is not None else np.zeros(width)
        cells, styles = [], []
        for st, lt, p in zip(stale, late, present, strict=True):
            if not p:
                cells.append(" ")
                styles.append("none")
            elif st:
                cells.append("×")
                styles.append("over")
            elif lt:
                cells.append("▴")
                styles.append("warn")
            else:
                cells.append("·")
                styles.append("muted")
        return Lane(key="loop", label="loop", cells="".join(cells), styles=tuple(styles))

    def _events_lane(self, width: int, t_axis: float) -> Lane:
        cells = [" "] * width
        styles = ["none"] * width
        rank = [0] * width
        for m in self.marks:
            c = self.column(m.t_s, width, t_axis)
            r = 5 if m.ends else _SEVERITY_RANK[m.severity] - (m.kind == "chunk")
            if r > rank[c]:
                rank[c], cells[c] = r, m.symbol
                styles[c] = "end" if m.ends else ("chunk" if m.kind == "chunk" else m.severity)
        if not self.end.recorded:  # where the interrupted recording stops
            c = self.column(self.end.t_s, width, t_axis)
            cells[c], styles[c] = "┆", "warn"
        elif not any(m.ends for m in self.marks):  # an end of no event of its own (the sleeve on, the cap)
            c = self.column(self.end.t_s, width, t_axis)
            cells[c], styles[c] = "■", "end"
        return Lane(key="events", label="events", cells="".join(cells), styles=tuple(styles))


_STATE_WORDS = {
    "fresh": "fresh, trusted",
    "held": "held (registration not trusted)",
    "repeated": "repeated (no new result)",
    "off": "off (no trajectory adaptation)",
    "stale": "stale (no action: the robot holds its target)",
}
_SEVERITY_LEVEL = {"stop": "over", "warn": "warn", "info": "ok"}
_SEVERITY_RANK = {"stop": 4, "warn": 3, "info": 2}
_STATE_CELL = {"fresh": "▬", "held": "▒", "repeated": "-", "off": "─", "stale": "×"}
_MARK_SYMBOLS = {
    "phase": ("I", "info"),
    "invalid_contact": ("C", "warn"),
    "safety": ("S", "stop"),
    "operator_stop": ("O", "stop"),
    "simulator_fault": ("F", "stop"),
    "garment_dislodged": ("D", "stop"),
}


def _mark(kind: str, t: float, e: dict[str, Any], *, ends: bool = False) -> Mark:
    symbol, severity = _MARK_SYMBOLS.get(kind, ("?", "info"))
    if kind == "phase":
        motion = e.get("phase") == "motion"
        text = "hand in the sleeve: the motion phase begins" if motion else f"phase {e.get('phase')}"
    elif kind == "invalid_contact":
        text = f"invalid contact: {str(e.get('contact') or 'kind not recorded').replace('_', ' ')}"
        if e.get("ends") is False:
            text += " (the protocol does not end on it)"
    elif kind == "safety":
        value, limit = _f(e.get("value")), _f(e.get("limit"))
        text = f"SAFETY STOP {e.get('safety_kind', '?')}: {e.get('message') or ''}".rstrip(": ")
        if value is not None and limit is not None and f"{value:.1f}" not in text:
            text += f" ({value:.1f} / {limit:g})"
    elif kind == "operator_stop":
        text = "operator stop"
    elif kind == "simulator_fault":
        text = f"simulator fault: {e.get('fault', '?')}"
    elif kind == "garment_dislodged":
        text = "garment off the arm"
    else:
        text = kind.replace("_", " ")
    return Mark(t_s=t, kind=kind, symbol=symbol, text=text, severity=severity, ends=ends)


def _last(events: list[dict[str, Any]], kind: str, where: Any = None) -> dict[str, Any] | None:
    return next((e for e in reversed(events) if e.get("kind") == kind and (where is None or where(e))), None)


def _vs_limit(series: Series, i: int) -> Reading:
    if series.values is None:
        return Reading(label=series.label, text=series.note or "not recorded", level="muted")
    v = float(series.values[i])
    if series.limit:
        return Reading(label=series.label, text=f"{v:6.1f} / {series.limit:g} {series.unit}",
                       level=_level(v / series.limit))  # fmt: skip
    return Reading(label=series.label, text=f"{v:6.1f} {series.unit}")


@dataclass(frozen=True)
class _Bins:
    cols: np.ndarray  # (N,) each tick's bin
    fill: np.ndarray  # (width,) the tick an empty bin shows, or -1
    present: np.ndarray  # (width,) bool: the bin shows something
    width: int


def _bin_max(values: np.ndarray, bins: _Bins, width: int) -> np.ndarray:
    """The largest value of each bin's ticks (the bin's tick for a filled one; 0 for an empty one)."""
    out = np.full(width, -np.inf)
    np.maximum.at(out, bins.cols, values)
    filled = bins.fill >= 0
    out[filled] = values[bins.fill[filled]]
    out[~np.isfinite(out)] = 0.0
    return out


def _note_lane(label: str, note: str, width: int) -> Lane:
    text = note[:width].ljust(width)
    return Lane(key=label, label=label, cells=text, styles=("muted",) * width)


def axis_lane(width: int, t_axis_s: float) -> Lane:
    """Seconds along the lanes: a label every few columns, at a round step."""
    step = next((s for s in (0.5, 1, 2, 5, 10, 20, 30, 60, 120, 300) if s / t_axis_s * width >= 8), 600)
    cells = [" "] * width
    t = 0.0
    while t <= t_axis_s + 1e-9:
        c = Timeline.column(t, width, t_axis_s)
        label = f"{t:g}s"
        if c + len(label) <= width and all(ch == " " for ch in cells[c : c + len(label) + 1]):
            cells[c : c + len(label)] = list(label)
        t += step
    return Lane(key="axis", label="t", cells="".join(cells), styles=("axis",) * width)


def shared_axis_s(timelines: list[Timeline]) -> float:
    """One time axis for attempts shown one above the other: the longest of them."""
    return max((t.t_end_s for t in timelines), default=1.0)
