"""`studyapp bench replay`: how fast a long recording opens and scrubs in the replay screen.

Makes a 500-step recording with clouds (a seeded synthetic trial written with the runner's own Recorder: 2000
ticks at 60 Hz, a 1024-point cloud per chunk) in a throwaway study, or takes an attempt of a study
(``--study DIR --attempt N``), then measures, in this process:
- the replay layer alone: opening (index, verification, timeline) and the first draw's work (lanes, readout,
  cloud), then each step's work;
- the replay screen in the app (Textual, headless, at the terminal size asked for): from pushing the screen to
  its first paint with the timeline on it, then each arrow-key step from the key press to the end of the
  repaint after its action (Textual repaints from an update timer: that wait is in the figure).
Headless, Textual composes every frame but writes no escape sequences, so the screen's figures are a lower bound
on a real terminal's (issue #17's note: writing was about a tenth of drawing at 80x24). Load averages are
printed beside the figures: on a shared machine they are what the figures are read against.
"""

from __future__ import annotations

import argparse
import asyncio
import os
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

TARGET_FIRST_DRAW_S = 2.0
TARGET_STEP_MS = 50.0


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--steps", type=int, default=500, help="execution steps of the made recording (15 Hz)"
    )
    parser.add_argument("--study", type=Path, help="take an attempt of this study instead of making one")
    parser.add_argument("--attempt", help="the attempt id (with --study)")
    parser.add_argument(
        "--scrub", type=int, default=200, help="arrow-key steps to time in the app (default 200)"
    )
    parser.add_argument("--size", default="80x24", help="the app's terminal size, COLSxROWS (default 80x24)")
    parser.add_argument("--cloud", choices=["halfcell", "auto"], default="halfcell",
                        help="how the cloud is drawn: half-blocks (what a terminal without images gets; the "
                        "default) or textual-image's own choice for this terminal")  # fmt: skip


def _pct(values: list[float], q: float) -> float:
    return float(np.percentile(values, q)) if values else float("nan")


def _figures(ms: list[float]) -> dict[str, float]:
    return {"p50_ms": _pct(ms, 50), "p95_ms": _pct(ms, 95), "max_ms": max(ms) if ms else float("nan")}


def run(args: argparse.Namespace) -> dict[str, Any]:
    from studyapp.bench.tui import _size
    from studyapp.errors import UserError

    size = _size(args.size)
    if (args.study is None) != (args.attempt is None):
        raise UserError("--study and --attempt go together (or give neither: a recording is made)")
    if args.steps < 10:
        raise UserError(f"--steps: expected >= 10, got {args.steps}")
    load_before = os.getloadavg()
    with tempfile.TemporaryDirectory(prefix="bench-replay-") as tmp:
        if args.study is None:
            study_dir, attempt_id, made_s = _make(Path(tmp), args.steps)
        else:
            from studyapp.replay import check_attempt_id

            study_dir, attempt_id, made_s = args.study, check_attempt_id(args.attempt), None
        headless = _headless(study_dir, attempt_id)
        screen = asyncio.run(_screen(study_dir, attempt_id, size, args.scrub, args.cloud))
    return {
        "recording": headless.pop("recording"),
        "made_in_s": made_s,
        "size": f"{size[0]}x{size[1]}",
        "load_average_before": list(load_before),
        "load_average_after": list(os.getloadavg()),
        "cpus": os.cpu_count(),
        "replay_layer": headless,
        "screen": screen,
        "targets": {"first_draw_s": TARGET_FIRST_DRAW_S, "step_ms": TARGET_STEP_MS},
        "met": {
            "first_draw": screen["first_draw_s"] < TARGET_FIRST_DRAW_S,
            "step": screen["step"]["p95_ms"] < TARGET_STEP_MS,
        },
    }


def _make(folder: Path, steps: int) -> tuple[Path, int, float]:
    from studyapp.replay.synthetic import SyntheticTrial, add_synthetic_attempt
    from studyapp.study.folders import create_study
    from studyapp.study.participants import enrol
    from studyapp.study.schedule import schedule_rows

    t0 = time.perf_counter()
    study = create_study(folder / "study", "canonical_motion", seed=1, actor="bench")
    try:
        enrol(study, sex="f", height_cm=165, arm_length_cm=70, simulated=True, actor="bench")
        trial = schedule_rows(study, "P01")[0].trial_id
        attempt = add_synthetic_attempt(study, trial, SyntheticTrial(steps=steps, end="step_cap", seed=1))
    finally:
        study.close()
    return folder / "study", attempt, time.perf_counter() - t0


def _headless(study_dir: Path, attempt_id: int) -> dict[str, Any]:
    from studyapp.replay import open_attempt
    from studyapp.study.folders import open_study

    with open_study(study_dir) as study:
        t0 = time.perf_counter()
        r = open_attempt(study, attempt_id)
        t_open = time.perf_counter() - t0
        tl = r.timeline
        tl.lanes(73, engineering=True)
        tl.readings(tl.end.t_s, engineering=True)
        r.picture(tl.end.t_s, 32, 16, engineering=True)
        t_first = time.perf_counter() - t0
        steps: list[float] = []
        for t in np.arange(0.0, tl.t_end_s, 1 / 15):
            s = time.perf_counter()
            tl.lanes(73, engineering=True)
            tl.readings(float(t), engineering=True)
            r.picture(float(t), 32, 16, engineering=True)
            steps.append((time.perf_counter() - s) * 1e3)
        path = study_dir / (r.info.recording_path if r.info else "")
        size_mb = sum(f.stat().st_size for f in path.rglob("*") if f.is_file()) / 1e6
        return {
            "recording": {
                "ticks": tl.ticks,
                "clouds": r.clouds,
                "duration_s": round(tl.t_end_s, 3),
                "size_mb": round(size_mb, 2),
                "integrity": r.integrity.status,
            },
            "open_s": t_open,
            "first_draw_work_s": t_first,
            "step": _figures(steps),
            "chunks_read": r.recording.chunk_reads,
        }


def _stamp_paints(screen: Any) -> list[float]:
    """When each repaint of `screen` finished (perf_counter): Textual repaints from its update timer, through a
    compositor refresh or, after a layout change, a layout refresh; both are looked up on the screen."""
    paints: list[float] = []
    for name in ("_compositor_refresh", "_refresh_layout"):
        original = getattr(screen, name)

        def stamped(*a: Any, _original: Any = original, **kw: Any) -> Any:
            out = _original(*a, **kw)
            paints.append(time.perf_counter())
            return out

        setattr(screen, name, stamped)
    return paints


async def _screen(
    study_dir: Path, attempt_id: int, size: tuple[int, int], scrub: int, cloud: str
) -> dict[str, Any]:
    from textual.app import App

    from studyapp.errors import StateError
    from studyapp.study.folders import open_study
    from studyapp.tui.screens.replay import Readout, ReplayScreen

    class Host(App):
        pass

    async def key_to_paint(pilot: Any, key: str, paints: list[float], acted: list[float]) -> float | None:
        """From pressing `key` to the end of the first repaint after its action drew (ms); None when the key
        drew nothing (no later event, say)."""
        n_acted = len(acted)
        s = time.perf_counter()
        await pilot.press(key)
        for _ in range(1000):
            if len(acted) > n_acted and any(p > acted[n_acted] for p in paints):
                return (next(p for p in paints if p > acted[n_acted]) - s) * 1e3
            await asyncio.sleep(0.001)
        return None

    with open_study(study_dir) as study:
        app = Host()
        async with app.run_test(size=size) as pilot:
            await pilot.pause()
            t0 = time.perf_counter()
            screen = ReplayScreen(study, [attempt_id], blinded=False)
            if cloud == "halfcell":
                from textual_image.widget import HalfcellImage

                screen.cloud_widget = HalfcellImage
            paints = _stamp_paints(screen)
            app.push_screen(screen)
            while not (screen.replays and screen.query_one(Readout).lines) and not screen.error:
                await asyncio.sleep(0.001)
            drawn = time.perf_counter()
            while not any(p >= drawn for p in paints):  # the first paint with the timeline on it
                await asyncio.sleep(0.001)
            first = next(p for p in paints if p >= drawn) - t0
            if screen.error:
                raise StateError(f"the replay screen did not open: {screen.error}")
            acted: list[float] = []  # when each draw the keys asked for was done
            work: list[float] = []
            draw = screen._draw

            def timed_draw() -> None:
                s = time.perf_counter()
                draw()
                acted.append(time.perf_counter())
                work.append((acted[-1] - s) * 1e3)

            screen._draw = timed_draw
            await pilot.press("home")
            steps = [
                t
                for _ in range(scrub)
                if (t := await key_to_paint(pilot, "right", paints, acted)) is not None
            ]
            step_work = list(work[-len(steps) :])
            keys = ("end", "home", "n", "n", "p", "end")
            jumps = [t for k in keys if (t := await key_to_paint(pilot, k, paints, acted)) is not None]
            return {"first_draw_s": first, "step": _figures(steps), "step_work": _figures(step_work),
                    "steps_timed": len(steps), "jump": _figures(jumps),
                    "cloud_widget": screen.cloud_widget.__name__}  # fmt: skip


def format_text(r: dict[str, Any]) -> str:
    rec, lay, scr = r["recording"], r["replay_layer"], r["screen"]
    load = " ".join(f"{x:.2f}" for x in r["load_average_before"])
    after = " ".join(f"{x:.2f}" for x in r["load_average_after"])
    ok = {True: "meets", False: "MISSES"}
    lines = [
        f"recording: {rec['ticks']} ticks, {rec['clouds']} clouds, {rec['duration_s']:.1f} s, "
        f"{rec['size_mb']:.1f} MB, {rec['integrity']}",
        f"load average (1/5/15 min) before {load}, after {after}; {r['cpus']} CPUs",
        "replay layer (no screen):",
        f"  open (index, verify, timeline)  {lay['open_s'] * 1e3:7.1f} ms",
        f"  first draw's work, with open    {lay['first_draw_work_s'] * 1e3:7.1f} ms",
        f"  per step (lanes, readout, cloud) p50 {lay['step']['p50_ms']:.2f} ms  p95 {lay['step']['p95_ms']:.2f} ms"
        f"  max {lay['step']['max_ms']:.2f} ms; {lay['chunks_read']} whole chunks read",
        f"replay screen in the app ({r['size']}, headless, {scr['cloud_widget']}):",
        f"  time to first draw              {scr['first_draw_s'] * 1e3:7.1f} ms  "
        f"({ok[r['met']['first_draw']]} < {r['targets']['first_draw_s']:g} s)",
        f"  per arrow-key step, key to paint ({scr['steps_timed']})  p50 {scr['step']['p50_ms']:.1f} ms  "
        f"p95 {scr['step']['p95_ms']:.1f} ms  max {scr['step']['max_ms']:.1f} ms  "
        f"({ok[r['met']['step']]} < {r['targets']['step_ms']:g} ms at p95)",
        f"    of which the screen's own work  p50 {scr['step_work']['p50_ms']:.1f} ms  "
        f"p95 {scr['step_work']['p95_ms']:.1f} ms",
        f"  home/end/n/p jumps              p50 {scr['jump']['p50_ms']:.1f} ms  max {scr['jump']['max_ms']:.1f} ms",
    ]
    return "\n".join(lines)
