"""Reports: generate the study's report in the background (as `studyapp report --study DIR`), read every table it
made, list its figures and show the one highlighted (the terminal's graphics protocol where it has one, Sixel or
Kitty's, else half-blocks: textual-image picks).

While the protocol blinds the experimenter, the report made here is a blinded one (methods by their codes, in
code order; studyapp/reporting.py) and only blinded reports are listed. Unblinding (``u``) takes a typed reason
and a confirmation and is recorded; afterwards every showing of a report that names the methods is recorded as a
view of the key."""

from __future__ import annotations

from pathlib import Path
from typing import ClassVar

from textual import work
from textual.app import ComposeResult
from textual.binding import Binding, BindingType
from textual.containers import Horizontal, Vertical, VerticalScroll
from textual.screen import ModalScreen, Screen
from textual.widgets import Button, Header, Input, Label, LoadingIndicator, Markdown, OptionList, Static
from textual_image.widget import Image as FigureImage  # imported before the app starts: it asks the terminal

from studyapp.reporting import list_reports, make_study_report, report_is_blinded
from studyapp.tui.guard import describe
from studyapp.tui.messages import ReportMade
from studyapp.tui.widgets import StopBar, StudyFooter


class ReportsScreen(Screen):
    CSS_PATH = "reports.tcss"
    HELP_NAME = "reports"
    BINDINGS: ClassVar[list[BindingType]] = [
        Binding("g", "make_report", "Generate"),
        Binding("f", "next_figure", "Next figure"),
        Binding("u", "unblind", "Unblind"),
        Binding("x", "toggle_timing", "Degraded"),
    ]
    figure_widget: ClassVar[type] = FigureImage  # the tests pin one rendering (the terminal's choice varies)

    def __init__(self) -> None:
        super().__init__()
        self.making = False
        self.reports: list[Path] = []
        self.figures: list[Path] = []
        self._logged: set[Path] = set()  # unblinded reports whose showing this visit was recorded
        self.exclude_timing_degraded = (
            False  # `x`: the next report leaves out trials whose loop missed the rates
        )

    def compose(self) -> ComposeResult:
        yield Header()
        yield Static(id="hint")
        yield LoadingIndicator(id="busy")
        with Horizontal():
            yield OptionList(id="list")
            with VerticalScroll(id="view"):
                yield Markdown(id="tables")
                yield Static(id="figures-title")
                yield OptionList(id="figures")
                yield self.figure_widget(id="figure")
        yield StopBar()
        yield StudyFooter()

    def on_mount(self) -> None:
        self.query_one("#busy").display = False

    def on_screen_resume(self) -> None:
        self._logged.clear()
        self._load()

    def _hint(self) -> str:
        timing = (
            "[b]x[/b] timing-degraded trials: [b]left out[/b]"
            if self.exclude_timing_degraded
            else "[b]x[/b] timing-degraded trials: counted (flagged in the notes)"
        )
        if self.app.blinded:
            return ("Reports · [b]blinded[/b]: methods by their codes · [b]g[/b] generates one from the store · "
                    f"[b]u[/b] unblinds the study (a typed reason, recorded) · {timing}")  # fmt: skip
        return f"Reports · [b]g[/b] generates one from the store (tables, figures, statistics) · {timing}"

    def action_toggle_timing(self) -> None:
        self.exclude_timing_degraded = not self.exclude_timing_degraded
        self.query_one("#hint", Static).update(self._hint())

    def _load(self, select: Path | None = None) -> None:
        self.query_one("#hint", Static).update(self._hint())
        blinded = self.app.blinded
        self.reports = [p for p in list_reports(self.app.study.path) if report_is_blinded(p) or not blinded]
        ol = self.query_one("#list", OptionList)
        ol.clear_options()
        ol.add_options([p.name for p in self.reports] or ["(no report yet)"])
        if self.reports:
            ol.highlighted = self.reports.index(select) if select in self.reports else 0
            self._show(self.reports[ol.highlighted])
        else:
            self._show(None)

    def on_option_list_option_highlighted(self, event: OptionList.OptionHighlighted) -> None:
        if event.option_list.id == "figures":
            if event.option_index < len(self.figures):
                self.query_one("#figure", self.figure_widget).image = self.figures[event.option_index]
        elif self.reports and event.option_index < len(self.reports):
            self._show(self.reports[event.option_index])

    def _show(self, folder: Path | None) -> None:
        if folder is None:
            self.query_one("#tables", Markdown).update("No report yet: **g** generates one.")
            self.figures = []
        else:
            if not report_is_blinded(folder) and folder not in self._logged:
                from studyapp.blinding import method_key

                method_key(
                    self.app.study, actor=self.app.operator or "operator", why=f"report {folder.name} shown"
                )
                self._logged.add(folder)
            parts = [f"# {folder.name}" + (" (blinded)" if report_is_blinded(folder) else "")]
            parts += [f.read_text(encoding="utf-8") for f in sorted(folder.glob("table_*.md"))]
            self.query_one("#tables", Markdown).update("\n\n".join(parts))
            self.figures = sorted(folder.glob("*.png"))
        self.query_one("#figures-title", Static).update(
            "[b]Figures[/b] (PNG and PDF beside; report.html shows them all)"
            + ("" if self.figures else ": none")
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

    def refusal(self, action: str, parameters: tuple[object, ...]) -> str | None:
        if action == "make_report" and self.making:
            return "a report is being made now"
        if action == "next_figure" and len(self.figures) < 2:
            return "this report has fewer than two figures"
        if action == "unblind":
            if not self.app.study.protocol.spec.blinding.experimenter:
                return "this study's protocol does not blind the experimenter"
            if not self.app.blinded:
                return "the study is unblinded already"
            if self.app.busy:
                return "not while the robot moves"
        return None

    def check_action(self, action: str, parameters: tuple[object, ...]) -> bool | None:
        return None if self.refusal(action, parameters) else True

    def action_next_figure(self) -> None:
        figures = self.query_one("#figures", OptionList)
        if self.figures:
            figures.highlighted = ((figures.highlighted or 0) + 1) % len(self.figures)

    def action_make_report(self) -> None:
        if self.making:
            return
        self.making = True
        self.query_one("#busy").display = True
        self.refresh_bindings()
        self._make(self.app.blinded, self.exclude_timing_degraded)

    @work(thread=True, exclusive=True, group="report", exit_on_error=False)
    def _make(self, blinded: bool, exclude_timing_degraded: bool) -> None:
        try:
            report = make_study_report(
                self.app.study.path, blinded=blinded, exclude_timing_degraded=exclude_timing_degraded
            )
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

    def action_unblind(self) -> None:
        if self.refusal("unblind", ()) is None:
            self.app.push_screen(UnblindScreen(), lambda done: self._load() if done else None)


class UnblindScreen(ModalScreen[bool]):
    """Unblinding the study for the experimenter: a typed reason and a typed confirmation, recorded."""

    CSS_PATH = "forms.tcss"
    AUTO_FOCUS = "#reason"
    BINDINGS: ClassVar[list[BindingType]] = [Binding("escape", "cancel", "Cancel")]

    def compose(self) -> ComposeResult:
        with Vertical(classes="dialog compact"):
            yield Static("Unblind the study", classes="title")
            yield Static(
                "Every screen of the app will name the methods, and what tells them apart becomes visible. This is "
                "recorded with your name, the time and your reason, and every later view of the method key is "
                "recorded too. Keep the participant away from the screen.",
                classes="hint",
            )
            yield Input(id="reason", placeholder="why the study is unblinded (required)")
            yield Input(id="confirm", placeholder="type UNBLIND to confirm")
            yield Label("", id="error", classes="error")
            with Horizontal(classes="buttons"):
                yield Button("Cancel", id="cancel")
                yield Button("Unblind", id="unblind", variant="error")
        yield StopBar()

    def on_button_pressed(self, event: Button.Pressed) -> None:
        self._unblind() if event.button.id == "unblind" else self.action_cancel()

    def on_input_submitted(self, event: Input.Submitted) -> None:
        if event.input.id == "reason":
            self.query_one("#confirm", Input).focus()
        else:
            self._unblind()

    def _unblind(self) -> None:
        from studyapp.blinding import unblind

        error = self.query_one("#error", Label)
        if self.query_one("#confirm", Input).value.strip() != "UNBLIND":
            error.update("type UNBLIND in the second field to confirm")
            return
        try:
            u = unblind(
                self.app.study, self.query_one("#reason", Input).value, actor=self.app.operator or "operator"
            )
        except Exception as exc:
            error.update(f"not unblinded: {describe(exc)}")
            return
        self.app.blinding_changed()
        self.app.notify(f"the study is unblinded (recorded: {u.actor}, {u.at:%Y-%m-%d %H:%M})", timeout=8)
        self.dismiss(True)

    def action_cancel(self) -> None:
        self.dismiss(False)
