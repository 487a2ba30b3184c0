"""The HTML report: figures (embedded PNGs) and tables of measured numbers, one file.

Build a list of :class:`Section` and call :func:`write_html`. Helpers make the pieces
the report shows: :func:`mesh_summary` (topology numbers of a mesh) and
:func:`landmark_overlay` (a photo with its 2D landmarks drawn on it).
"""

from __future__ import annotations

import base64
import html
import io
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components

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


def mesh_summary(vertices: np.ndarray, faces: np.ndarray) -> dict:
    """Topology numbers of a triangle mesh.

    vertices: (N,3) mm; faces: (M,3) int. Returns vertices, triangles, connected
    components (of the faces' vertices), boundary edges, boundary loops (holes and outer
    rims: components of the boundary-edge graph) and the bounding-box diagonal in mm.
    """
    faces = np.asarray(faces, dtype=np.int64)
    n = len(vertices)
    edges = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1)
    keys, counts = np.unique(edges[:, 0] * n + edges[:, 1], return_counts=True)  # 1-D: far faster than axis=0
    uniq = np.stack([keys // n, keys % n], axis=1)
    boundary = uniq[counts == 1]
    used = np.unique(faces)

    def n_components(e: np.ndarray, nodes: np.ndarray) -> int:
        if len(nodes) == 0:
            return 0
        graph = sp.coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(n, n))
        _, labels = connected_components(graph, directed=False)
        return len(np.unique(labels[nodes]))

    diag = float(np.linalg.norm(np.ptp(vertices[used], axis=0))) if len(used) else 0.0
    return {
        "vertices": n, "triangles": len(faces),
        "components": n_components(uniq, used),
        "boundary_edges": len(boundary),
        "boundary_loops": n_components(boundary, np.unique(boundary)),
        "bbox_diag_mm": diag,
    }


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
