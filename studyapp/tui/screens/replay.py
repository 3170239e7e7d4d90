"""Replay of one attempt, or of a trial's attempts one above the other on a shared time axis: the timeline
(phase, dressing progress, force and momentum against their limits, stall, correction, loop timing, events),
a cursor that shows every value at its instant, and the camera's cloud there.

A face over studyapp/replay, which computes everything drawn here; this screen only colours its lanes and moves a
cursor. It reads the study and the recordings, never writes. Opening a recording runs in a thread worker.

Open it from anywhere in the app::

    app.push_screen(ReplayScreen(app.study, [attempt_id], blinded=True, open_engineering=ask))
    app.push_screen(ReplayScreen(app.study, trial_attempt_ids(...), ...))  # a stopped attempt and its re-run

``blinded``: the study's method codes only (always: no method name is shown here), and the adaptation's details
(correction trusted / held, its region on the cloud: what tells a method with trajectory adaptation from one
without) stay behind the engineering panel, which `e` opens only when ``open_engineering()`` says so (it may
ask, log and refuse; it may return an awaitable, which is awaited in a worker, so it can push a dialog and wait
for it). Without ``blinded`` they are shown from the start. The screen does not bind `space` (the app's stop).
"""

from __future__ import annotations

import inspect
import time
from collections.abc import Awaitable, Callable
from typing import Any, ClassVar

from rich.segment import Segment
from rich.style import Style
from rich.text import Text
from textual import work
from textual.app import ComposeResult
from textual.binding import Binding, BindingType
from textual.containers import Horizontal, Vertical, VerticalScroll
from textual.message import Message
from textual.screen import Screen
from textual.strip import Strip
from textual.widget import Widget
from textual.widgets import Footer, Header, Static
from textual_image.widget import Image as CloudImage  # imported before the app starts: it asks the terminal

from studyapp.replay import AttemptReplay, open_attempt, shared_axis_s
from studyapp.replay.timeline import LABEL_WIDTH, Timeline
from studyapp.tui.guard import describe

STEP_S = 1.0 / 15.0  # one execution step (an action at 15 Hz): what an arrow key moves
JUMP_S = 1.0
PLAY_INTERVAL_S = 0.05  # the cursor moves by the wall clock's time since the last draw: recorded pace
STYLES = {
    "ok": "green",
    "warn": "yellow",
    "high": "dark_orange",
    "over": "bold red",
    "muted": "grey50",
    "none": "",
    "axis": "grey50",
    "static": "grey35",
    "motion": "medium_purple",
    "fresh": "green",
    "held": "yellow",
    "repeated": "green4",
    "off": "grey50",
    "stale": "bold red",
    "info": "cyan",
    "chunk": "grey42",
    "stop": "bold red",
    "end": "bold white on red",
}
RICH_STYLES = {name: Style.parse(spec) if spec else Style() for name, spec in STYLES.items()}
PLAIN, BOLD, CURSOR = Style(), Style(bold=True), Style(reverse=True)
LABEL_STYLE, END_STYLE, UNSEALED_STYLE = Style(color="grey70"), Style(color="red"), Style(color="yellow")
Opener = Callable[[], "bool | Awaitable[bool]"]


class ReplayLoaded(Message):
    """The worker opened the attempts (or could not: the reason)."""

    def __init__(self, replays: list[AttemptReplay] | None = None, error: str | None = None,
                 skipped: list[str] | None = None) -> None:  # fmt: skip
        super().__init__()
        self.replays = replays or []
        self.error = error
        self.skipped = skipped or []  # attempts of several that could not be opened, each with its reason


class TimelineView(Widget):
    """One attempt's lanes with the cursor's column picked out, drawn line by line (Textual's line API) from the
    lanes the replay layer computed (cached per width). A cursor move within the same column asks for nothing."""

    DEFAULT_CSS = "TimelineView { height: 10; }"

    def __init__(self, replay: AttemptReplay, *, number: int) -> None:
        super().__init__()
        self.replay = replay
        self.number = number
        self.cursor_s = 0.0
        self.t_axis_s = replay.timeline.t_end_s
        self.engineering = False
        self.selected = False
        self.several = False  # attempts shown one above the other: each head names its attempt
        self._shown: tuple | None = None

    def show(
        self, *, cursor_s: float, t_axis_s: float, engineering: bool, selected: bool, several: bool
    ) -> None:
        """What to draw; refreshed only when what is drawn changes."""
        self.cursor_s, self.t_axis_s, self.engineering = cursor_s, t_axis_s, engineering
        self.selected, self.several = selected, several
        key = (self._column(), t_axis_s, engineering, selected, several, self.size.width)
        if key != self._shown:
            self._shown = key
            self.refresh()

    def _width(self) -> int:
        return max(self.size.width - LABEL_WIDTH, 10)

    def _column(self) -> int:
        return Timeline.column(self.cursor_s, self._width(), self.t_axis_s)

    def render_line(self, y: int) -> Strip:
        width = self.size.width
        if y == 0:
            return Strip(self._head()).adjust_cell_length(width)
        lanes = self.replay.timeline.lanes(self._width(), self.t_axis_s, engineering=self.engineering)
        if y > len(lanes):
            return Strip.blank(width)
        lane = lanes[y - 1]
        col = self._column()
        segments = [Segment(f"{lane.label:>{LABEL_WIDTH - 1}} ", LABEL_STYLE)]
        run_text, run_style = "", None
        for k, (ch, name) in enumerate(zip(lane.cells, lane.styles, strict=True)):
            style = RICH_STYLES.get(name, PLAIN) + CURSOR if k == col else RICH_STYLES.get(name, PLAIN)
            if style != run_style and run_text:
                segments.append(Segment(run_text, run_style))
                run_text = ""
            run_text, run_style = run_text + ch, style
        if run_text:
            segments.append(Segment(run_text, run_style))
        return Strip(segments).adjust_cell_length(width)

    def _head(self) -> list[Segment]:
        tl = self.replay.timeline
        info = self.replay.info
        out = [Segment("▶ " if self.selected else "  ", BOLD)]
        if self.several:
            name = f"attempt {info.number} (id {info.attempt_id})" if info else self.replay.title
            out.append(Segment(f"{name} · ", BOLD if self.selected else PLAIN))
        out.append(Segment(tl.end.short, END_STYLE if tl.end.recorded else UNSEALED_STYLE))
        return out

    def plain(self) -> str:
        """The view as text, one line per row (tests read it)."""
        return "\n".join(self.render_line(y).text for y in range(10))


class Readout(Widget):
    """The values at the cursor, in the replay layer's words (a plain render: a move asks for no layout)."""

    DEFAULT_CSS = "Readout { height: 100%; }"

    def __init__(self) -> None:
        super().__init__(id="readout")
        self.lines: list[tuple[str, str, str]] = []

    def show(self, lines: list[tuple[str, str, str]]) -> None:
        if lines != self.lines:
            self.lines = lines
            self.refresh()

    def render(self) -> Text:
        out = Text()
        for k, (label, text, level) in enumerate(self.lines):
            if k:
                out.append("\n")
            out.append(f"{label:>7} ", style="grey70")
            out.append(text, style=STYLES.get(level, ""))
        return out


class ReplayScreen(Screen):
    CSS_PATH = "replay.tcss"
    BINDINGS: ClassVar[list[BindingType]] = [
        Binding("left", "step(-1)", "Step back", show=False),
        Binding("right", "step(1)", "Step"),
        Binding("shift+left,j", "jump(-1)", "-1 s", show=False),
        Binding("shift+right,l", "jump(1)", "+1 s", show=False),
        Binding("home", "home", "Start", show=False),
        Binding("end", "end", "End", show=False),
        Binding("n", "next_event", "Next event"),
        Binding("p", "previous_event", "Prev event"),
        Binding("k", "play", "Play"),
        Binding("up", "select(-1)", "Attempt above", show=False),
        Binding("down", "select(1)", "Attempt below", show=False),
        Binding("e", "engineering", "Engineering"),
        Binding("escape", "back", "Back"),
    ]
    cloud_widget: ClassVar[type] = CloudImage  # the tests pin one rendering (the terminal's choice varies)

    def __init__(self, study: Any, attempt_ids: list[int], *, blinded: bool,
                 open_engineering: Opener | None = None) -> None:  # fmt: skip
        super().__init__()
        if not attempt_ids:
            raise ValueError("ReplayScreen: expected at least one attempt id")
        self.study = study
        self.attempt_ids = list(attempt_ids)
        self.blinded = blinded
        self.open_engineering = open_engineering
        self.engineering = not blinded
        self.replays: list[AttemptReplay] = []
        self.error: str | None = None
        self.cursor_s = 0.0
        self.selected = 0
        self.t_axis_s = 1.0
        self.playing = False
        self._play_wall = 0.0
        self._shown_picture: tuple | None = None
        self._shown_pixels: bytes | None = None
        self._shown_caption = ""

    # -- layout -------------------------------------------------------------------------------------------------
    def compose(self) -> ComposeResult:
        yield Header()
        yield Static("opening the recording ...", id="status")
        yield Static(id="warnings")
        with VerticalScroll(id="timelines", can_focus=False):
            pass
        with Horizontal(id="bottom"):
            yield Readout()
            with Vertical(id="cloud-box"):
                yield self.cloud_widget(id="cloud")
                yield Static(id="caption")
        yield Footer()

    def on_mount(self) -> None:
        self.title = f"{self.app.title} replay"  # the header keeps the app's study and operator beside it
        self.query_one("#warnings").display = False
        self._load()

    @work(thread=True, exclusive=True, group="replay", exit_on_error=False)
    def _load(self) -> None:
        replays, skipped = [], []
        for a in self.attempt_ids:
            try:
                replays.append(open_attempt(self.study, a))
            except Exception as exc:  # a bad id, a missing recording: said on the screen
                skipped.append(describe(exc))
        if not replays:
            self.post_message(ReplayLoaded(error="; ".join(skipped)))
            return
        self.post_message(ReplayLoaded(replays, skipped=skipped))  # the others shown, these said

    def on_replay_loaded(self, message: ReplayLoaded) -> None:
        if message.error:
            self.error = message.error
            self.query_one("#status", Static).update(f"[b red]cannot replay:[/] {message.error}")
            self.notify(message.error, title="Not replayed", severity="error", timeout=10)
            return
        self.replays = message.replays
        self.t_axis_s = shared_axis_s([r.timeline for r in self.replays])
        box = self.query_one("#timelines", VerticalScroll)
        box.mount_all([TimelineView(r, number=k) for k, r in enumerate(self.replays)])
        warnings = [
            f"[b red]⚠ attempt {r.info.number if r.info else k + 1}: {r.integrity.warning}[/]"
            for k, r in enumerate(self.replays)
            if r.integrity.warning
        ]
        warnings += [f"[b yellow]⚠ not shown: {why}[/]" for why in message.skipped]
        w = self.query_one("#warnings", Static)
        w.update("\n".join(warnings))
        w.display = bool(warnings)
        self.cursor_s = self.replays[0].timeline.end.t_s  # opens where the first attempt ended
        self._status()
        self.call_after_refresh(self._draw)

    # -- drawing ------------------------------------------------------------------------------------------------
    def _status(self) -> None:
        r = self.replays[self.selected]
        title = r.title
        if len(self.replays) > 1:  # one trial: its attempt numbers are in each timeline's head
            title = title.split(" · attempt ")[0] + f" · {len(self.replays)} attempts"
        panel = "[b black on yellow] ENGINEERING [/] " if self.engineering and self.blinded else ""
        self.query_one("#status", Static).update(f"{panel}{title}")

    def _draw(self) -> None:
        if not self.replays:
            return
        several = len(self.replays) > 1
        for k, view in enumerate(self.query(TimelineView)):
            view.show(cursor_s=self.cursor_s, t_axis_s=self.t_axis_s, engineering=self.engineering,
                      selected=several and k == self.selected, several=several)  # fmt: skip
        r = self.replays[self.selected]
        readings = r.timeline.readings(self.cursor_s, engineering=self.engineering)
        lines = [(rd.label, rd.text, rd.level) for rd in readings]
        if not self.engineering:
            lines.insert(
                -1 if lines[-1][0] == "event" else len(lines), ("corr.", "engineering panel: e", "muted")
            )
        self.query_one(Readout).show(lines)
        self._draw_cloud(r)

    def _draw_cloud(self, r: AttemptReplay) -> None:
        image = self.query_one("#cloud", self.cloud_widget)
        cols, rows = image.size.width or 30, image.size.height or 8
        per_cell = _pixels_per_cell(image)
        tick = r.timeline.tick_at(self.cursor_s)
        key = (id(r), r.cloud_index(self.cursor_s), tick, self.engineering, cols, rows)
        if key == self._shown_picture:
            return
        self._shown_picture = key
        img, caption = r.picture(
            self.cursor_s, cols * per_cell[0], rows * per_cell[1], engineering=self.engineering
        )
        # the picture changes only when the cloud, the region or a marker's pixel does: a new image asks
        # textual-image for a layout pass, so an unchanged one is not set again
        pixels = None if img is None else img.tobytes()
        if pixels != self._shown_pixels:
            self._shown_pixels = pixels
            if img is None:
                image.image = None
            else:
                from PIL import Image

                image.image = Image.fromarray(img)
        if caption != self._shown_caption:
            self._shown_caption = caption
            self.query_one("#caption", Static).update(caption)

    # -- the cursor -----------------------------------------------------------------------------------------------
    def _move(self, t_s: float) -> None:
        self.cursor_s = min(max(t_s, 0.0), self.t_axis_s)
        self._draw()

    def _ready(self) -> bool:
        if self.replays:
            return True
        self.notify(
            self.error or "still opening the recording", severity="warning" if not self.error else "error"
        )
        return False

    def action_step(self, direction: int) -> None:
        if self._ready():
            self._move(self.cursor_s + direction * STEP_S)

    def action_jump(self, direction: int) -> None:
        if self._ready():
            self._move(self.cursor_s + direction * JUMP_S)

    def action_home(self) -> None:
        if self._ready():
            self._move(0.0)

    def action_end(self) -> None:
        """To where the selected attempt ended (its end marker)."""
        if self._ready():
            self._move(self.replays[self.selected].timeline.end.t_s)

    def _event(self, later: bool) -> None:
        if not self._ready():
            return
        found = [
            (r.timeline.next_event if later else r.timeline.previous_event)(self.cursor_s)
            for r in self.replays
        ]
        found = [m for m in found if m is not None]
        if not found:
            self.notify(f"no {'later' if later else 'earlier'} event", timeout=3)
            return
        mark = min(found, key=lambda m: m.t_s) if later else max(found, key=lambda m: m.t_s)
        self._move(mark.t_s)

    def action_next_event(self) -> None:
        self._event(later=True)

    def action_previous_event(self) -> None:
        self._event(later=False)

    def action_select(self, direction: int) -> None:
        if not self._ready():
            return
        if len(self.replays) < 2:
            self.notify("one attempt shown: up/down choose between the attempts of a trial", timeout=3)
            return
        self.selected = (self.selected + direction) % len(self.replays)
        self._status()
        self._draw()
        view = list(self.query(TimelineView))[self.selected]
        self.query_one("#timelines", VerticalScroll).scroll_to_widget(view, animate=False)

    def action_play(self) -> None:
        if not self._ready():
            return
        self.playing = not self.playing
        if self.playing:
            if self.cursor_s >= self.t_axis_s - 1e-6:
                self.cursor_s = 0.0  # played to the end: again from the start
            self._play_wall = time.monotonic()
            self._timer = self.set_interval(PLAY_INTERVAL_S, self._play_tick)
        else:
            self._timer.stop()

    def _play_tick(self) -> None:
        now = time.monotonic()
        self._move(self.cursor_s + (now - self._play_wall))
        self._play_wall = now
        if self.cursor_s >= self.t_axis_s - 1e-6:
            self.playing = False
            self._timer.stop()

    # -- the engineering panel --------------------------------------------------------------------------------
    def action_engineering(self) -> None:
        if not self.blinded:
            self.notify("this study is not blinded: the adaptation's details are shown", timeout=4)
            return
        if self.engineering:  # closed again: back to what a participant may see
            self.engineering = False
            self._refresh_all()
            return
        if self.open_engineering is None:
            self.notify(
                "the engineering panel cannot be opened here: this study is blinded", severity="warning"
            )
            return
        self._ask_engineering()

    @work(exclusive=True, group="engineering", exit_on_error=False)
    async def _ask_engineering(self) -> None:
        assert self.open_engineering is not None
        try:
            answer = self.open_engineering()
            if inspect.isawaitable(answer):
                answer = await answer
        except Exception as exc:
            self.notify(describe(exc), title="Engineering panel not opened", severity="error")
            return
        if not answer:
            self.notify("the engineering panel stays closed", timeout=4)
            return
        self.engineering = True
        self._refresh_all()

    def _refresh_all(self) -> None:
        self._shown_picture = self._shown_pixels = None
        if self.replays:
            self._status()
        self._draw()

    def action_back(self) -> None:
        self.dismiss()

    def on_resize(self) -> None:
        self._shown_picture = self._shown_pixels = None
        self.call_after_refresh(self._draw)


def _pixels_per_cell(image: Widget) -> tuple[int, int]:
    """Pixels of the picture per terminal cell: 1 x 2 for half-blocks (and unicode), the cell's size in pixels
    where the terminal draws images (Sixel, Kitty's protocol)."""
    from textual_image.renderable.halfcell import Image as Halfcell
    from textual_image.renderable.unicode import Image as Unicode

    renderable = getattr(type(image), "_Renderable", None)
    if renderable in (Halfcell, Unicode) or renderable is None:
        return 1, 2
    from textual_image._terminal import get_cell_size

    cell = get_cell_size()
    return max(int(cell.width), 1), max(int(cell.height), 1)
