"""The HTML report: figures (embedded PNGs) and tables of measured numbers, one file.

Build a list of :class:`Section` and call :func:`write_html`. Helpers make the pieces
the report shows: :func:`landmark_overlay` (a photo with its 2D landmarks drawn on it);
the topology numbers of a mesh are ``facepipe.geom.topology.mesh_summary``.
"""

from __future__ import annotations

import base64
import html
import io
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from facepipe.atomic import write_text


@dataclass
class Section:
    """A report section: a title, a paragraph, PNG figures (paths or PNG bytes) and a table."""

    title: str
    text: str = ""
    figures: list[tuple[str, Path | bytes]] = field(default_factory=list)  # (caption, png)
    header: list[str] = field(default_factory=list)
    rows: list[list] = field(default_factory=list)


def _cell(value) -> str:
    if isinstance(value, float):
        return f"{value:.4g}"
    return html.escape(str(value))


def _img(png: Path | bytes) -> str:
    data = png if isinstance(png, bytes) else Path(png).read_bytes()
    return f'<img src="data:image/png;base64,{base64.b64encode(data).decode()}">'


STYLE = """body{font-family:sans-serif;max-width:1200px;margin:2em auto;color:#222}
table{border-collapse:collapse;margin:1em 0}td,th{border:1px solid #ccc;padding:3px 8px;text-align:right}
th{background:#eee}td:first-child{text-align:left}figure{display:inline-block;margin:0.5em}
img{max-width:100%}figcaption{font-size:90%;color:#555}"""


def write_html(path: Path, title: str, sections: list[Section]) -> None:
    """Write one self-contained HTML page (figures embedded as base64 PNG)."""
    parts = [f"<!doctype html><html><head><meta charset='utf-8'><title>{html.escape(title)}</title>",
             f"<style>{STYLE}</style></head><body><h1>{html.escape(title)}</h1>"]
    for s in sections:
        parts.append(f"<h2>{html.escape(s.title)}</h2>")
        if s.text:
            parts.append(f"<p>{html.escape(s.text)}</p>")
        for caption, png in s.figures:
            parts.append(f"<figure>{_img(png)}<figcaption>{html.escape(caption)}</figcaption></figure>")
        if s.rows:
            parts.append("<table><tr>" + "".join(f"<th>{html.escape(h)}</th>" for h in s.header) + "</tr>")
            parts += ["<tr>" + "".join(f"<td>{_cell(v)}</td>" for v in row) + "</tr>" for row in s.rows]
            parts.append("</table>")
    parts.append("</body></html>")
    write_text(path, "\n".join(parts))


def landmark_overlay(image: np.ndarray, points: dict[str, np.ndarray], width: int = 320) -> bytes:
    """PNG bytes of ``image`` (H,W,C) in [0,1] scaled to ``width`` px with its 2D landmarks as dots.

    points: name -> (2,) 0-based pixel coordinates (x right, y down, origin top-left).
    """
    from PIL import Image, ImageDraw

    img = np.clip(image, 0, 1)
    if img.shape[2] == 1:
        img = np.repeat(img, 3, axis=2)
    pil = Image.fromarray((img[..., :3] * 255).round().astype(np.uint8))
    scale = width / pil.width
    pil = pil.resize((width, max(1, round(pil.height * scale))), Image.LANCZOS)
    draw = ImageDraw.Draw(pil)
    for xy in points.values():
        x, y = (np.asarray(xy[:2]) + 0.5) * scale
        draw.ellipse([x - 2, y - 2, x + 2, y + 2], fill=(255, 40, 40))
    buf = io.BytesIO()
    pil.save(buf, format="PNG")
    return buf.getvalue()
