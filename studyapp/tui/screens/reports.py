"""Reports: generate the study's report in the background (as `studyapp report --study DIR`), read its tables
here, list its figures and show the one highlighted (with the terminal's graphics protocol where it has one,
Sixel or Kitty's, else in unicode half-blocks: textual-image picks). Method names appear in reports (they are
for the analysis, not the participant)."""

from __future__ import annotations

from pathlib import Path
from typing import ClassVar

from textual import work
from textual.app import ComposeResult
from textual.binding import Binding, BindingType
from textual.containers import Horizontal, VerticalScroll
from textual.screen import Screen
from textual.widgets import Footer, Header, LoadingIndicator, Markdown, OptionList, Static
from textual_image.widget import Image as FigureImage  # imported before the app starts: it asks the terminal

from studyapp.reporting import list_reports, make_study_report
from studyapp.tui.guard import describe
from studyapp.tui.messages import ReportMade


class ReportsScreen(Screen):
    CSS_PATH = "reports.tcss"
    BINDINGS: ClassVar[list[BindingType]] = [
        Binding("g", "make_report", "Generate"),
        Binding("f", "next_figure", "Next figure"),
    ]
    figure_widget: ClassVar[type] = FigureImage  # the tests pin one rendering (the terminal's choice varies)

    def __init__(self) -> None:
        super().__init__()
        self.making = False
        self.reports: list[Path] = []
        self.figures: list[Path] = []

    def compose(self) -> ComposeResult:
        yield Header()
        yield Static(
            "Reports: [b]g[/b] generates one from the store (tables, figures, statistics)", id="hint"
        )
        yield LoadingIndicator(id="busy")
        with Horizontal():
            yield OptionList(id="list")
            with VerticalScroll(id="view"):
                yield Markdown(id="tables")
                yield Static(id="figures-title")
                yield OptionList(id="figures")
                yield self.figure_widget(id="figure")
        yield Footer()

    def on_mount(self) -> None:
        self.query_one("#busy").display = False

    def on_screen_resume(self) -> None:
        self._load()

    def _load(self, select: Path | None = None) -> None:
        self.reports = list_reports(self.app.study.path)
        ol = self.query_one(OptionList)
        ol.clear_options()
        ol.add_options([p.name for p in self.reports] or ["(no report yet)"])
        if self.reports:
            ol.highlighted = self.reports.index(select) if select in self.reports else 0
            self._show(self.reports[ol.highlighted])

    def on_option_list_option_highlighted(self, event: OptionList.OptionHighlighted) -> None:
        if event.option_list.id == "figures":
            if event.option_index < len(self.figures):
                self.query_one("#figure", self.figure_widget).image = self.figures[event.option_index]
        elif self.reports and event.option_index < len(self.reports):
            self._show(self.reports[event.option_index])

    def action_next_figure(self) -> None:
        figures = self.query_one("#figures", OptionList)
        if self.figures:
            figures.highlighted = ((figures.highlighted or 0) + 1) % len(self.figures)

    def _show(self, folder: Path) -> None:
        parts = [f"# {folder.name}"]
        for name in ("table_garments.md", "table_motions.md"):
            f = folder / name
            if f.is_file():
                parts.append(f.read_text(encoding="utf-8"))
        self.query_one("#tables", Markdown).update("\n\n".join(parts))
        self.figures = sorted(folder.glob("*.png"))
        self.query_one("#figures-title", Static).update(
            f"[b]Figures[/b] in {folder} (PNG and PDF; report.html shows them all)"
            + ("" if self.figures else ": none in this report")
        )
        listed = self.query_one("#figures", OptionList)
        listed.clear_options()
        listed.add_options([p.name for p in self.figures])
        listed.display = bool(self.figures)
        image = self.query_one("#figure", self.figure_widget)
        image.display = bool(self.figures)
        image.image = self.figures[0] if self.figures else None
        if self.figures:
            listed.highlighted = 0

    def check_action(self, action: str, parameters: tuple[object, ...]) -> bool | None:
        if action == "make_report" and self.making:
            return None
        if action == "next_figure" and len(self.figures) < 2:
            return None
        return True

    def action_make_report(self) -> None:
        if self.making:
            return
        self.making = True
        self.query_one("#busy").display = True
        self.refresh_bindings()
        self._make()

    @work(thread=True, exclusive=True, group="report", exit_on_error=False)
    def _make(self) -> None:
        try:
            report = make_study_report(self.app.study.path)
        except Exception as exc:
            self.post_message(ReportMade(error=describe(exc)))
            return
        partial = report.partial[0] if report.partial else None
        self.post_message(ReportMade(path=report.out_dir, partial=partial))

    def on_report_made(self, message: ReportMade) -> None:
        self.making = False
        self.query_one("#busy").display = False
        self.refresh_bindings()
        if message.error:
            self.notify(message.error, title="report not made", severity="error", timeout=10)
            return
        self.notify(f"report written to {message.path}" + (f" (PARTIAL: {message.partial})" if message.partial else ""),
                    timeout=8)  # fmt: skip
        self._load(select=Path(message.path))
