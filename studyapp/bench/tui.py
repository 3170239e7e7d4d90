"""`studyapp bench tui`: what the experimenter's app costs the control loop.

The same real-time simulated Ours trial (the same study seed, so the same scenario) runs through the same
``TrialSession`` the app uses, alternately without the app and inside it with the live trial view drawing
(Textual, headless, at the terminal size asked for), in this one process. The loop's wall-clock figures of
each run are printed side by side with their ratios, beside this process's machine reference, so the app's
cost is read as a ratio against a baseline measured minutes apart rather than against an old note.

Headless, Textual composes and renders every frame as it would on a terminal but does not write the escape
sequences out (in a real 80x24 terminal that writing was about a tenth of the app's drawing time); the
figures are therefore a lower bound on the app's cost, and the note that cites them says so.
"""

from __future__ import annotations

import argparse
import asyncio
import os
import tempfile
import time
from pathlib import Path
from typing import Any

from studyapp.bench.loop import STATIC_PROTOCOL, machine_reference_ms

DRAWING_BUDGET = 0.05  # of one core: what the live view may take from a two-core machine's control loop
FIGURES = (
    "control_rate_hz",
    "late_tick_fraction",
    "stale_fraction",
    "adaptation_rate_hz",
    "chunk_rate_hz",
    "tick_period_ms_p95",
    "inference_ms_p50",
    "ta_ms_p50",
)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--tier", choices=["fast", "cloth"], default="fast")
    parser.add_argument(
        "--seed", type=int, default=1, help="the bench study's seed (its schedule and scenario)"
    )
    parser.add_argument(
        "--repeats", type=int, default=1, help="pairs of runs (without the app, then with it); default 1"
    )
    parser.add_argument("--size", default="80x24", help="the app's terminal size, COLSxROWS (default 80x24)")


def _size(text: str) -> tuple[int, int]:
    from studyapp.errors import UserError

    try:
        cols, rows = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise UserError(f"--size: expected COLSxROWS such as 80x24, got {text!r}") from None
    if cols < 40 or rows < 12:
        raise UserError(f"--size: the app needs at least 40x12, got {text!r}")
    return cols, rows


def run(args: argparse.Namespace) -> dict[str, Any]:
    from studyapp.errors import UserError

    if args.repeats < 1:
        raise UserError(f"--repeats: expected >= 1, got {args.repeats}")
    size = _size(args.size)
    reference = machine_reference_ms()
    runs: list[dict[str, Any]] = []
    for _ in range(args.repeats):
        for with_app in (False, True):
            runs.append({"app": with_app, **_trial(args, with_app=with_app, size=size)})
    base = _mean([r for r in runs if not r["app"]])
    app = _mean([r for r in runs if r["app"]])
    return {
        "machine": {"cpus": os.cpu_count(), "reference_laplacian_1024_ms": reference},
        "method": "ours",
        "tier": args.tier,
        "size": f"{size[0]}x{size[1]}",
        "runs": runs,
        "mean_without_app": base,
        "mean_with_app": app,
        "ratio_app_to_without": {k: app[k] / base[k] if base.get(k) and k in app else None for k in FIGURES},
    }


def _mean(runs: list[dict[str, Any]]) -> dict[str, float]:
    out = {}
    for k in FIGURES:
        values = [r[k] for r in runs if r.get(k) is not None]
        if values:
            out[k] = sum(values) / len(values)
    return out


def _trial(args: argparse.Namespace, *, with_app: bool, size: tuple[int, int]) -> dict[str, Any]:
    from studyapp.overview import participant_record
    from studyapp.runner.session import enrol_virtual_participants
    from studyapp.study.folders import create_study
    from studyapp.study.schedule import schedule_rows

    with tempfile.TemporaryDirectory(prefix="bench-tui-") as tmp:
        study = create_study(Path(tmp) / "study", STATIC_PROTOCOL, args.seed, actor="bench")
        with study:
            enrol_virtual_participants(study, actor="bench")
            row = next(r for r in schedule_rows(study, "P01") if r.method == "ours")
            app_figures: dict[str, Any] = {"telemetry_drawn": None, "ui_cpu_share": None}
            if with_app:
                person = participant_record(study, "P01")
                result, app_figures = asyncio.run(_in_app(study, row, person, args.tier, size))
            else:
                result = _without_app(study, row, args.tier)
    loop = result.loop
    return {
        "trial_id": row.trial_id,
        "termination_reason": result.termination_reason,
        "ticks": loop.get("ticks"),
        "wall_s": loop.get("wall_s"),
        # samples the live view applied and drew, and the share of one core the app's own thread used while the
        # trial ran (drawing and handling events; None without the app)
        **app_figures,
        **{k: loop.get(k) for k in FIGURES},
    }


def _without_app(study: Any, row: dict[str, Any], tier: str) -> Any:
    from studyapp.live import EventThrottle, open_trial_session

    # the same session and the same event throttle as the app, its batches dropped instead of drawn
    session = open_trial_session(
        study, operator="bench", on_event=EventThrottle(lambda batch: None), tier=tier
    )
    try:
        return session.run_trial(row.trial_id)
    finally:
        session.close()


async def _in_app(
    study: Any, row: dict[str, Any], person: dict[str, Any], tier: str, size: tuple[int, int]
) -> Any:
    from studyapp.tui.app import StudyApp, session_factory_for
    from studyapp.tui.screens.live import LiveTrialScreen

    app = StudyApp(study, operator="bench", session_factory=session_factory_for("sim", tier))
    try:
        async with app.run_test(size=size):
            screen = LiveTrialScreen(row, person)
            ui0, t0 = _ui_cpu_s(), time.perf_counter()
            await app.push_screen(screen)
            # Poll with a plain sleep: Pilot.pause() first waits on every widget of the screen (a message to each)
            # and then forces a screen update, ten times a second here; that was the bench's own cost, counted
            # as the app's (measured: 95 compositor renders and ~7,300 dispatched messages in one trial).
            while not screen.done:
                await asyncio.sleep(0.1)
            drawing = (_ui_cpu_s() - ui0) / max(time.perf_counter() - t0, 1e-9)
            if screen.error:
                raise RuntimeError(f"the app's trial failed: {screen.error}")
            return screen.result, {"telemetry_drawn": screen.state.telemetry_samples, "ui_cpu_share": drawing}
    finally:
        app.close_session()


def _ui_cpu_s() -> float:
    """CPU seconds the app's own thread (Textual's, the main thread: composing, rendering, handling events) has
    used; the runner's worker thread and the child processes are not in it."""
    import threading

    import psutil

    me = threading.main_thread().native_id
    for t in psutil.Process().threads():
        if t.id == me:
            return t.user_time + t.system_time
    return 0.0


def _f(v: Any, fmt: str = ".2f") -> str:
    return "-" if v is None else format(v, fmt)


def format_text(r: dict[str, Any]) -> str:
    lines = [
        f"bench tui: a real-time simulated {r['method']} trial without the app and with its live view "
        f"({r['size']}, headless), {r['tier']} tier; machine reference "
        f"{r['machine']['reference_laplacian_1024_ms']:.1f} ms (robust_laplacian, 1024 points; docs/SPEC.md: 17 ms)",
        f"  {'figure':<22}{'without app':>14}{'with app':>14}{'ratio':>9}",
    ]
    for k in FIGURES:
        lines.append(
            f"  {k:<22}{_f(r['mean_without_app'].get(k)):>14}{_f(r['mean_with_app'].get(k)):>14}"
            f"{_f(r['ratio_app_to_without'].get(k)):>9}"
        )
    shares = [run["ui_cpu_share"] for run in r["runs"] if run.get("ui_cpu_share") is not None]
    if shares:
        lines.append(
            f"  the app's own thread (drawing, events) used {max(shares):.1%} of a core at most while the trial ran"
            f" (budget {DRAWING_BUDGET:.0%})"
        )
    lines.append(f"  ({len(r['runs']) // 2} pair(s) of runs, alternated; --json for each run)")
    return "\n".join(lines)
