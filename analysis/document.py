"""A tiny document model rendered both to Markdown and to self-contained HTML, so the two never disagree."""

from __future__ import annotations

import base64
import html
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path


@dataclass
class Document:
    """Blocks in order: ("h", level, text), ("p", text), ("ul", items), ("table", header, rows, bold, note),
    ("img", png_name, caption). Text is plain; renderers escape it."""

    title: str
    blocks: list[tuple] = field(default_factory=list)

    def heading(self, level: int, text: str) -> None:
        self.blocks.append(("h", level, text))

    def paragraph(self, text: str) -> None:
        self.blocks.append(("p", text))

    def bullets(self, items: Iterable[str]) -> None:
        items = list(items)
        if items:
            self.blocks.append(("ul", items))

    def table(
        self, header: Sequence[str], rows: Sequence[Sequence[str]], bold: Iterable[tuple[int, int]] = ()
    ) -> None:
        """``bold`` holds (row, column) positions, columns counted from 0 including the first."""
        self.blocks.append(("table", list(header), [list(r) for r in rows], set(bold)))

    def image(self, png_name: str, caption: str) -> None:
        self.blocks.append(("img", png_name, caption))

    # ------------------------------------------------------------------------------------- Markdown

    def to_markdown(self) -> str:
        out = [f"# {self.title}", ""]
        for block in self.blocks:
            kind = block[0]
            if kind == "h":
                out += ["#" * (block[1] + 1) + " " + block[2], ""]
            elif kind == "p":
                out += [block[1], ""]
            elif kind == "ul":
                out += [f"- {item}" for item in block[1]] + [""]
            elif kind == "table":
                _, header, rows, bold = block
                out.append(_md_row(header))
                out.append("|" + "---|" + "---:|" * (len(header) - 1))
                for i, row in enumerate(rows):
                    cells = [f"**{c}**" if (i, j) in bold else c for j, c in enumerate(row)]
                    out.append(_md_row(cells))
                out.append("")
            elif kind == "img":
                out += [f"![{block[2]}]({block[1]})", "", f"*{block[2]}*", ""]
        return "\n".join(out).rstrip() + "\n"

    # ------------------------------------------------------------------------------------- HTML

    def to_html(self, image_dir: Path, extra_images: Mapping[str, bytes] | None = None) -> str:
        """Self-contained HTML: every image inlined as a base64 PNG read from ``image_dir``."""
        esc = html.escape
        body: list[str] = [f"<h1>{esc(self.title)}</h1>"]
        for block in self.blocks:
            kind = block[0]
            if kind == "h":
                level = min(6, block[1] + 1)
                body.append(f"<h{level}>{esc(block[2])}</h{level}>")
            elif kind == "p":
                body.append(f"<p>{esc(block[1])}</p>")
            elif kind == "ul":
                body.append("<ul>" + "".join(f"<li>{esc(i)}</li>" for i in block[1]) + "</ul>")
            elif kind == "table":
                _, header, rows, bold = block
                parts = [
                    "<table>",
                    "<thead><tr>" + "".join(f"<th>{esc(h)}</th>" for h in header) + "</tr></thead>",
                ]
                parts.append("<tbody>")
                for i, row in enumerate(rows):
                    cells = []
                    for j, c in enumerate(row):
                        text = f"<strong>{esc(c)}</strong>" if (i, j) in bold else esc(c)
                        cells.append(f"<td>{text}</td>")
                    parts.append("<tr>" + "".join(cells) + "</tr>")
                parts.append("</tbody></table>")
                body.append("".join(parts))
            elif kind == "img":
                name, caption = block[1], block[2]
                data = (extra_images or {}).get(name)
                if data is None:
                    data = (image_dir / name).read_bytes()
                encoded = base64.b64encode(data).decode("ascii")
                body.append(
                    f'<figure><img alt="{esc(caption)}" src="data:image/png;base64,{encoded}">'
                    f"<figcaption>{esc(caption)}</figcaption></figure>"
                )
        return (
            '<!DOCTYPE html>\n<html lang="en"><head><meta charset="utf-8">'
            f"<title>{esc(self.title)}</title><style>{_CSS}</style></head>\n<body>\n"
            + "\n".join(body)
            + "\n</body></html>\n"
        )


def _md_row(cells: Sequence[str]) -> str:
    return "| " + " | ".join(str(c).replace("|", "\\|") for c in cells) + " |"


_CSS = (
    "body{font-family:system-ui,sans-serif;max-width:1100px;margin:2em auto;padding:0 1em;line-height:1.4}"
    "table{border-collapse:collapse;margin:0.6em 0 1.2em}th,td{border-bottom:1px solid #ccc;padding:2px 8px;"
    "text-align:right}th:first-child,td:first-child{text-align:left}thead th{border-bottom:2px solid #333}"
    "figure{margin:1em 0}img{max-width:100%}figcaption{font-style:italic;color:#444}"
)
