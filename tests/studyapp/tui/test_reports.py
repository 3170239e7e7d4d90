"""Reports: a report's figures are listed and the highlighted one is drawn (here in half-blocks, the fallback
of a terminal without a graphics protocol; the terminal's own choice varies, so the test pins it)."""

from __future__ import annotations

import asyncio

import numpy as np
from PIL import Image
from textual.widgets import OptionList
from textual_image.widget import HalfcellImage

from studyapp.tui.app import StudyApp
from studyapp.tui.screens.reports import ReportsScreen

from .conftest import wait_for


def _report(study_dir):
    folder = study_dir / "reports" / "20260101T000000Z"
    folder.mkdir(parents=True)
    (folder / "report.md").write_text("# report\n", encoding="utf-8")
    (folder / "BLINDED").write_text("codes\n", encoding="utf-8")  # the study blinds the experimenter
    (folder / "table_garments.md").write_text("| method | vest |\n|---|---|\n| A | 0.9 |\n", encoding="utf-8")
    ramp = np.linspace(0, 255, 64, dtype=np.uint8)
    red = np.zeros((48, 64, 3), np.uint8)
    red[..., 0] = ramp  # a left-to-right red ramp
    blue = np.zeros((48, 64, 3), np.uint8)
    blue[..., 2] = 255
    Image.fromarray(red).save(folder / "fig_ratio.png")
    Image.fromarray(blue).save(folder / "fig_speed.png")
    return folder


def _figure_drawn(screen, path) -> bool:
    """The reports screen is up with ``path`` in its figure widget, laid out (it has room to draw)."""
    if not isinstance(screen, ReportsScreen):
        return False
    image = screen.query_one("#figure", HalfcellImage)
    return image.image == path and image.region.height > 4 and image.region.width > 4


def test_a_reports_figures_are_listed_and_the_highlighted_one_is_drawn(study, monkeypatch) -> None:
    folder = _report(study.path)
    monkeypatch.setattr(ReportsScreen, "figure_widget", HalfcellImage)
    asyncio.run(_figures(study, folder))


async def _figures(study, folder) -> None:
    app = StudyApp(study, operator="JS", simulated_backend=False)
    async with app.run_test(size=(100, 40)) as pilot:
        await pilot.press("r")
        await wait_for(
            pilot, lambda: _figure_drawn(app.screen, folder / "fig_ratio.png"), what="the first figure"
        )
        screen = app.screen
        listed = screen.query_one("#figures", OptionList)
        names = [str(listed.get_option_at_index(i).prompt) for i in range(listed.option_count)]
        assert names == ["fig_ratio.png", "fig_speed.png"]
        image = screen.query_one("#figure", HalfcellImage)
        assert image.image == folder / "fig_ratio.png"
        assert image.region.height > 4 and image.region.width > 4

        def drawn() -> set[tuple[int, int, int]]:
            """The colours of the half-block cells the image widget draws."""
            colours = set()
            for strip in image.render_lines(image.region.reset_offset):
                for segment in strip:
                    for colour in (segment.style.color, segment.style.bgcolor) if segment.style else ():
                        if colour is not None and colour.triplet is not None:
                            colours.add(tuple(colour.triplet))
            return colours

        red = drawn()
        assert len(red) > 8 and all(g == b == 0 for _, g, b in red), red  # the ramp, in its reds
        await pilot.press("f")  # the next figure
        await wait_for(pilot, lambda: image.image == folder / "fig_speed.png", what="the next figure")
        assert drawn() == {(0, 0, 255)}


def test_a_blinded_study_lists_only_blinded_reports(study) -> None:
    from studyapp.reporting import BLINDED_MARKER

    shown = _report(study.path)
    hidden = study.path / "reports" / "20260102T000000Z"  # made by the CLI: names the methods
    hidden.mkdir()
    (hidden / "report.md").write_text("# Ours beats DP3\n", encoding="utf-8")
    assert (shown / BLINDED_MARKER).is_file() and not (hidden / BLINDED_MARKER).exists()

    async def go() -> list[str]:
        app = StudyApp(study, operator="JS", simulated_backend=False)
        async with app.run_test(size=(100, 40)) as pilot:
            await pilot.press("r")
            await wait_for(pilot, lambda: isinstance(app.screen, ReportsScreen), what="the reports screen")
            return [p.name for p in app.screen.reports]  # listed as the screen comes up

    assert asyncio.run(go()) == [shown.name]


def test_x_leaves_the_timing_degraded_trials_out_of_the_next_report(study, monkeypatch) -> None:
    from types import SimpleNamespace

    import studyapp.tui.screens.reports as reports

    folder = _report(study.path)
    asked: list[dict] = []

    def make(path, **kwargs):
        asked.append(kwargs)
        return SimpleNamespace(out_dir=folder, partial=())

    monkeypatch.setattr(reports, "make_study_report", make)

    async def go() -> list[str]:
        app = StudyApp(study, operator="JS", simulated_backend=False)
        hints = []
        async with app.run_test(size=(100, 40)) as pilot:
            await pilot.press("r")
            await wait_for(pilot, lambda: isinstance(app.screen, ReportsScreen), what="the reports screen")
            hint = app.screen.query_one("#hint")
            hints.append(str(hint.render()))
            await pilot.press("g")
            await wait_for(pilot, lambda: len(asked) == 1 and not app.screen.making, what="the first report")
            await pilot.press("x")
            hints.append(str(hint.render()))
            await pilot.press("g")
            await wait_for(pilot, lambda: len(asked) == 2 and not app.screen.making, what="the second report")
        return hints

    counted, left_out = asyncio.run(go())
    assert [a["exclude_timing_degraded"] for a in asked] == [False, True]
    assert "timing-degraded trials: counted" in counted and "timing-degraded trials: left out" in left_out
