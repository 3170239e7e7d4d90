"""The replay as a figure (matplotlib) and as a self-contained HTML page (the figure and the cloud frames inlined).

Both draw what :class:`studyapp.replay.Timeline` computes: its series against their limits, its marks, its end,
its words for what is not recorded and its integrity warning. matplotlib is loaded here only, and without pyplot
(no global backend: an Agg canvas per figure).
"""

from __future__ import annotations

import base64
import html
import io
import os
from pathlib import Path
from typing import Any

import numpy as np

from studyapp.replay.attempt import AttemptReplay
from studyapp.replay.timeline import CORRECTION_CODES, Timeline, shared_axis_s

STATE_COLOURS = {
    "fresh": "#2ca02c",
    "held": "#ffbf00",
    "repeated": "#9ecf9e",
    "off": "#bbbbbb",
    "stale": "#d62728",
}
LEVEL_ROWS = (
    ("ratio", "dressing ratio"),
    ("force", "tool force"),
    ("momentum", "joint momentum"),
    ("stall", "stall"),
)
SEVERITY_COLOURS = {"stop": "#b00000", "warn": "#e08000", "info": "#333333"}
MAX_FRAMES = 60  # cloud frames on a page (evenly spread, the last one always among them)


def _figure(replays: list[AttemptReplay], *, engineering: bool) -> Any:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    rows_each = len(LEVEL_ROWS) + 2 + (1 if engineering else 0)  # events, levels, [correction], loop
    fig = Figure(figsize=(11, 1.05 * rows_each * len(replays) + 0.8), layout="constrained")
    FigureCanvasAgg(fig)
    subfigs = fig.subfigures(len(replays), 1, squeeze=False)[:, 0]
    t_axis = shared_axis_s([r.timeline for r in replays])
    first_ax = None
    for sub, r in zip(subfigs, replays, strict=True):
        axes = sub.subplots(rows_each, 1, sharex=True, squeeze=False)[:, 0]
        if first_ax is None:
            first_ax = axes[0]
        else:
            axes[0].sharex(first_ax)
        _draw_attempt(sub, axes, r, t_axis, engineering=engineering)
    return fig


def _draw_attempt(sub: Any, axes: Any, r: AttemptReplay, t_axis: float, *, engineering: bool) -> None:
    tl = r.timeline
    title = r.title
    warning = r.integrity.warning
    sub.suptitle(
        title + (f"\n{warning}" if warning else ""), fontsize=10, color="#b00000" if warning else "black"
    )
    t = tl.t_s
    motion = tl.series["phase"].values
    ax_events, *rest = axes
    _events_axis(ax_events, tl, t_axis)
    level_axes = rest[: len(LEVEL_ROWS)]
    for ax, (key, name) in zip(level_axes, LEVEL_ROWS, strict=True):
        s = tl.series[key]
        ax.set_ylabel(f"{name}\n{s.unit}".strip(), fontsize=8)
        if s.values is None:
            ax.text(0.5, 0.5, s.note or "not recorded", transform=ax.transAxes, ha="center", va="center",
                    fontsize=8, color="#777777")  # fmt: skip
            ax.set_yticks([])
            continue
        ax.plot(t, s.values, lw=0.9, color="#1f77b4", drawstyle="steps-post")  # a value holds for its tick
        if s.limit:
            ax.axhline(s.limit, color="#d62728", lw=0.8, ls="--")
            ax.text(1.0, s.limit, f" limit {s.limit:g}", transform=ax.get_yaxis_transform(), fontsize=7,
                    color="#d62728", va="center", ha="left", clip_on=False)  # fmt: skip
            ax.set_ylim(0, max(s.limit * 1.1, float(np.nanmax(s.values)) * 1.05 if len(s.values) else 1))
        elif s.scale:
            ax.set_ylim(0, s.scale * 1.05)
    k = len(LEVEL_ROWS) + 1
    if engineering:
        _correction_axis(axes[k], tl)
        k += 1
    _loop_axis(axes[k], tl)
    for ax in axes:
        if motion is not None and len(t):
            ax.fill_between(t, 0, 1, where=motion.astype(bool), transform=ax.get_xaxis_transform(),
                            color="#f2e6ff", step="post", zorder=0, lw=0)  # fmt: skip
        ax.axvline(tl.end.t_s, color="#b00000", lw=1.2, ls="-" if tl.end.recorded else ":")
        ax.tick_params(labelsize=7)
    axes[-1].set_xlim(0, t_axis)
    axes[-1].set_xlabel("time since the trial started (s); shaded: the motion phase", fontsize=8)


def _events_axis(ax: Any, tl: Timeline, t_axis: float) -> None:
    ax.set_yticks([])
    ax.set_ylabel("events", fontsize=8)
    for k, m in enumerate(tl.events()):
        colour = "#b00000" if m.ends or m.severity == "stop" else SEVERITY_COLOURS[m.severity]
        ax.axvline(m.t_s, color=colour, lw=0.9)
        right = m.t_s > 0.6 * t_axis  # a label late in the trial reads leftwards from its mark
        ax.text(m.t_s, 0.95 - 0.2 * (k % 3), f" {m.text} " , fontsize=7, color=colour, va="top",
                ha="right" if right else "left", clip_on=True)  # fmt: skip
    for t in tl.chunk_times:  # chunk installs: ticks along the bottom
        ax.plot([t, t], [0, 0.12], color="#999999", lw=0.6)
    ax.text(0.0, 0.25, f" {tl.end.text}", transform=ax.transAxes, fontsize=8, color="#b00000", va="center")
    ax.set_ylim(0, 1)


def _correction_axis(ax: Any, tl: Timeline) -> None:
    s = tl.series["correction"]
    ax.set_yticks([])
    ax.set_ylabel("correction\n(engineering)", fontsize=8)
    if s.values is None or not len(tl.t_s):
        ax.text(
            0.5, 0.5, s.note or "not recorded", transform=ax.transAxes, ha="center", va="center", fontsize=8
        )
        return
    dt = tl.period_s
    for code, name in enumerate(CORRECTION_CODES):
        on = tl.t_s[s.values == code]
        if len(on):
            ax.broken_barh([(x, dt) for x in on], (0.1, 0.8), color=STATE_COLOURS[name], label=name)
    ax.legend(fontsize=6, loc="upper right", ncols=5, frameon=False)
    if s.note:
        ax.text(0.0, 0.02, f" {s.note}", transform=ax.transAxes, fontsize=6, color="#555555", va="bottom")


def _loop_axis(ax: Any, tl: Timeline) -> None:
    ax.set_yticks([])
    ax.set_ylabel("loop", fontsize=8)
    stale = tl.series["stale"].values
    late = tl.series["late"]
    if stale is not None and stale.any():
        ax.vlines(tl.t_s[stale], 0.55, 0.95, color="#d62728", lw=0.8, label="stale command")
    if late.values is not None and late.values.any():
        ax.vlines(tl.t_s[late.values], 0.05, 0.45, color="#e08000", lw=0.8, label="late tick")
    words = []
    if late.values is None:
        words.append(f"late ticks {late.note}")
    if stale is not None and not stale.any():
        words.append("no stale command")
    if (stale is not None and stale.any()) or (late.values is not None and late.values.any()):
        ax.legend(fontsize=6, loc="upper right", ncols=2, frameon=False)
    if words:
        ax.text(
            0.0, 0.5, " " + "; ".join(words), transform=ax.transAxes, fontsize=7, color="#555555", va="center"
        )
    ax.set_ylim(0, 1)


def _png(fig: Any) -> bytes:
    bio = io.BytesIO()
    fig.savefig(bio, format="png", dpi=110)
    return bio.getvalue()


def _write_atomic(out: Path, data: bytes) -> None:
    tmp = out.with_name(f".{out.name}.tmp")
    try:
        tmp.write_bytes(data)
        os.replace(tmp, out)
    finally:
        if tmp.exists():
            tmp.unlink()


def timeline_png(replays: list[AttemptReplay], *, engineering: bool) -> bytes:
    """The timeline figure of one attempt, or of several one above the other on a shared time axis, as PNG."""
    return _png(_figure(replays, engineering=engineering))


def write_png(replays: list[AttemptReplay], out: Path, *, engineering: bool) -> None:
    _write_atomic(out, timeline_png(replays, engineering=engineering))


def _frame_times(r: AttemptReplay) -> list[float]:
    times = r.recording.times("clouds")
    if not len(times):
        return []
    picks = sorted(set(np.linspace(0, len(times) - 1, min(MAX_FRAMES, len(times))).round().astype(int)))
    return [float(times[i]) for i in picks]


def _png_of_array(img: np.ndarray) -> bytes:
    from PIL import Image

    bio = io.BytesIO()
    Image.fromarray(img).save(bio, format="PNG")
    return bio.getvalue()


def _data_url(png: bytes) -> str:
    return "data:image/png;base64," + base64.b64encode(png).decode("ascii")


PAGE = """<!doctype html>
<html lang="en"><head><meta charset="utf-8"><title>{title}</title>
<style>
body {{ font-family: sans-serif; margin: 1.5em; max-width: 1250px; }}
.warning {{ color: #b00000; font-weight: bold; border: 2px solid #b00000; padding: .4em; }}
.end {{ color: #b00000; }}
#timeline {{ width: 100%; max-width: 1210px; }}
.frames figure {{ display: inline-block; margin: .3em; }}
.frames img {{ width: 360px; height: 240px; image-rendering: pixelated; }}
.frames.scrubbed figure {{ display: none; }} .frames.scrubbed figure.shown {{ display: inline-block; }}
figcaption {{ font-size: 80%; }}
table {{ border-collapse: collapse; font-size: 90%; }} td, th {{ padding: .15em .6em; border-bottom: 1px solid #ddd; }}
</style></head>
<body data-timeline="pending" data-cloud-frames="0">
<h1>Replay: {title}</h1>
{warning}
<p class="end">{end}</p>
<img id="timeline" alt="the attempt's timeline" src="{timeline}">
<h2>Cloud frames ({count} of {total}, at each chunk's observation)</h2>
<p>{legend}</p>
<p><input type="range" id="scrub" min="0" max="{last}" value="{last}" aria-label="cloud frame">
<span id="scrub-time"></span></p>
<div class="frames" id="frames">
{frames}
</div>
<h2>Events</h2>
<table><tr><th>t (s)</th><th>event</th></tr>
{events}
</table>
<script>
// One frame at a time under the slider (all of them without scripts); the body says what the browser drew.
const frames = Array.from(document.querySelectorAll('#frames figure'));
const scrub = document.getElementById('scrub');
function show(i) {{
  frames.forEach((f, k) => f.classList.toggle('shown', k === i));
  if (frames[i]) document.getElementById('scrub-time').textContent = frames[i].dataset.t + ' s';
}}
if (frames.length) {{ document.getElementById('frames').classList.add('scrubbed'); show(frames.length - 1); }}
scrub.addEventListener('input', () => show(Number(scrub.value)));
function drawn(img) {{ return img.complete && img.naturalWidth > 0; }}
window.addEventListener('load', () => {{
  document.body.dataset.timeline = drawn(document.getElementById('timeline')) ? 'drawn' : 'missing';
  document.body.dataset.cloudFrames = String(frames.filter(f => drawn(f.querySelector('img'))).length);
}});
</script>
</body></html>
"""


def page_html(r: AttemptReplay, *, engineering: bool) -> str:
    """A self-contained page: the timeline figure, the cloud frames and the events, nothing fetched."""
    esc = html.escape
    times = _frame_times(r)
    frames = []
    caption_legend = ""
    for t in times:
        img, caption = r.picture(t, 180, 120, engineering=engineering, dot_px=1)
        if img is None:
            continue
        caption_legend = caption.split(" · ", 1)[1] if " · " in caption else ""
        frames.append(
            f'<figure data-t="{t:.2f}"><img alt="cloud at {t:.2f} s" src="{_data_url(_png_of_array(img))}">'
            f"<figcaption>{esc(caption.split(' · ', 1)[0])}</figcaption></figure>"
        )
    events = "\n".join(
        f"<tr><td>{m.t_s:.2f}</td><td>{esc(m.text)}{' <b>(ended the trial)</b>' if m.ends else ''}</td></tr>"
        for m in r.timeline.events()
    )
    warning = r.integrity.warning
    return PAGE.format(
        title=esc(r.title),
        warning=f'<p class="warning">{esc(warning)}</p>' if warning else "",
        end=esc(r.timeline.end.text),
        timeline=_data_url(timeline_png([r], engineering=engineering)),
        count=len(frames),
        total=r.clouds,
        legend=esc(caption_legend) if frames else "no clouds in this recording",
        last=max(len(frames) - 1, 0),
        frames="\n".join(frames),
        events=events or '<tr><td colspan="2">none</td></tr>',
    )


def write_html(r: AttemptReplay, out: Path, *, engineering: bool) -> None:
    _write_atomic(out, page_html(r, engineering=engineering).encode("utf-8"))
