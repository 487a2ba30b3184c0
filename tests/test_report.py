"""Report helpers: mesh topology numbers (geom.topology.mesh_summary) and the self-contained HTML page."""

import numpy as np

from facepipe.geom.topology import mesh_summary
from facepipe.report import Section, landmark_overlay, write_html

SQUARE_V = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], float)
SQUARE_F = np.array([[0, 1, 2], [0, 2, 3]])


def test_mesh_summary_counts_components_and_boundary_loops():
    s = mesh_summary(SQUARE_V, SQUARE_F)
    assert (s["components"], s["boundary_edges"], s["boundary_loops"]) == (1, 4, 1)
    assert np.isclose(s["bbox_diag_mm"], np.sqrt(2))

    two = mesh_summary(np.vstack([SQUARE_V, SQUARE_V + 5]), np.vstack([SQUARE_F, SQUARE_F + 4]))
    assert (two["components"], two["boundary_loops"]) == (2, 2)

    tet_v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], float)
    tet_f = np.array([[0, 2, 1], [0, 1, 3], [1, 2, 3], [0, 3, 2]])
    assert mesh_summary(tet_v, tet_f)["boundary_edges"] == 0

    # a 3x3 grid with its centre quad removed: one outer rim + one hole
    g = np.array([[x, y, 0] for y in range(4) for x in range(4)], float)
    quads = [(x + 4 * y) for y in range(3) for x in range(3) if (x, y) != (1, 1)]
    f = np.array([t for q in quads for t in ([q, q + 1, q + 5], [q, q + 5, q + 4])])
    assert mesh_summary(g, f)["boundary_loops"] == 2


def test_html_report_embeds_figures_and_tables(tmp_path):
    png = landmark_overlay(np.full((40, 60, 1), 0.5, np.float32), {"30": np.array([10.0, 20.0])}, width=120)
    assert png[:8] == b"\x89PNG\r\n\x1a\n"
    out = tmp_path / "r.html"
    write_html(out, "T", [Section("S", "txt", [("cap", png)], ["a", "b"], [["x", 1.23456]])])
    text = out.read_text()
    assert "data:image/png;base64," in text and "<td>1.235</td>" in text and "cap" in text
