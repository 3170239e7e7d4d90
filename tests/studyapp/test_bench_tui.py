"""`studyapp bench tui`: it refuses a bad terminal size or repeat count before it starts any trial, and it runs
for real in a short form (3 s trials, the step cap cut from 500 to 45): a run without the app and one inside it
with the live view drawing, the same figures for each, their means and ratios, all by the wall clock."""

from __future__ import annotations

import contextlib
import io
import json
import time

import pytest

from studyapp.attempt import END_REASONS
from studyapp.bench import tui as bench_tui
from studyapp.cli import main

CAP_STEPS = 45  # at 15 Hz: a 3 s trial
OWN_ENDS = set(END_REASONS) - {"device_fault", "simulator_fault", "operator_stop"}


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--size", "80by24"], "--size: expected COLSxROWS such as 80x24, got '80by24'"),
        (["--size", "30x10"], "--size: the app needs at least 40x12, got '30x10'"),
        (["--repeats", "0"], "--repeats: expected >= 1, got 0"),
    ],
)
def test_bench_tui_refuses_bad_arguments_before_any_trial(capsys, argv, message) -> None:
    assert main(["bench", "tui", *argv]) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err


@pytest.fixture(scope="module")
def short_bench(tmp_path_factory) -> tuple[dict, list[float]]:
    """One pair of real runs of `bench tui --json` on 3 s trials, and each run's own stopwatch time."""
    folder = tmp_path_factory.mktemp("bench-tui")
    text = bench_tui.STATIC_PROTOCOL.read_text(encoding="utf-8")
    assert "sim_max_steps = 500" in text
    short = folder / "sim_static_eval_short.toml"
    short.write_text(text.replace("sim_max_steps = 500", f"sim_max_steps = {CAP_STEPS}"), encoding="utf-8")
    elapsed: list[float] = []
    trial = bench_tui._trial

    def timed(*args, **kwargs):
        t0 = time.perf_counter()
        try:
            return trial(*args, **kwargs)
        finally:
            elapsed.append(time.perf_counter() - t0)

    out = io.StringIO()
    with pytest.MonkeyPatch.context() as mp, contextlib.redirect_stdout(out):
        mp.setattr(bench_tui, "STATIC_PROTOCOL", short)
        mp.setattr(bench_tui, "_trial", timed)
        assert main(["bench", "tui", "--json", "--size", "80x24"]) == 0
    return json.loads(out.getvalue()), elapsed


def test_bench_tui_runs_without_and_with_the_app_and_reports_wall_clock_figures(short_bench) -> None:
    r, elapsed = short_bench
    assert (r["method"], r["tier"], r["size"]) == ("ours", "fast", "80x24")
    assert r["machine"]["reference_laplacian_1024_ms"] > 0
    runs = r["runs"]
    assert [run["app"] for run in runs] == [False, True] and len(elapsed) == 2
    assert runs[0]["trial_id"] == runs[1]["trial_id"]  # the same trial, the same scenario
    for run, run_s in zip(runs, elapsed, strict=True):
        # a real-time trial's own end (a 3 s still-arm trial is capped, dressed, or now and then force-stopped)
        assert run["termination_reason"] in OWN_ENDS, run
        assert set(bench_tui.FIGURES) <= set(run)
        ticks, wall_s = run["ticks"], run["wall_s"]
        # real time at 60 Hz by the wall clock: no faster than the simulated time, within the run's own time
        assert 0.98 * ticks / 60 <= wall_s <= run_s, (ticks, wall_s, run_s)
        assert ticks >= 0.9 * CAP_STEPS * 4 or run["termination_reason"] != "step_cap"  # 4 ticks a step
        assert run["control_rate_hz"] == pytest.approx(ticks / wall_s)  # ticks over the wall time
        assert run["tick_period_ms_p95"] >= 0.9 * 1000 / 60
        assert 0 <= run["late_tick_fraction"] <= 1 and 0 <= run["stale_fraction"] <= 1
        assert 0 < run["chunk_rate_hz"] <= 60 and run["inference_ms_p50"] > 0
    assert runs[0]["telemetry_drawn"] is None and runs[1]["telemetry_drawn"] > 0  # the live view drew
    # the same scenario's simulated figures would be equal in both runs (60 Hz, 15 Hz, ticks / 60): the wall
    # clock's differ, by the app's cost and the machine's jitter
    assert (
        runs[0]["wall_s"] != runs[1]["wall_s"]
        and runs[0]["tick_period_ms_p95"] != runs[1]["tick_period_ms_p95"]
    )
    for k in bench_tui.FIGURES:  # one pair: the means are the runs, the ratio theirs
        base, app = runs[0][k], runs[1][k]
        assert r["mean_without_app"].get(k) == base and r["mean_with_app"].get(k) == app
        assert r["ratio_app_to_without"][k] == (
            pytest.approx(app / base) if base and app is not None else None
        )


def test_bench_tui_prints_every_figure_side_by_side(short_bench) -> None:
    r, _ = short_bench
    text = bench_tui.format_text(r)
    assert text.startswith("bench tui: a real-time simulated ours trial")
    for k in bench_tui.FIGURES:
        assert any(line.split()[:1] == [k] for line in text.splitlines()), k
