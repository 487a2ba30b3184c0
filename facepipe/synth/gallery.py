"""Figure of raw scans (like the paper's Fig. 1a/1b): shaded renders that show holes,
surroundings, outliers and fused lips."""

from __future__ import annotations

import numpy as np

from facepipe.geom.frames import head_pose_rotation, model_to_opencv
from facepipe.geom.triangles import face_normals
from facepipe.render import Camera, depth_and_ids

BACKGROUND = np.array([0.12, 0.13, 0.16])
BACKFACE = np.array([0.55, 0.25, 0.2])


def render_scan(vertices: np.ndarray, faces: np.ndarray, colors: np.ndarray | None, yaw_deg: float = 35.0,
                pitch_deg: float = -15.0, size: int = 320, centre: np.ndarray | None = None,
                span_mm: float = 300.0, colour_weight: float = 0.6) -> np.ndarray:
    """A (size,size,3) view of a mesh (scan frame: y up, facing +z) turned by yaw/pitch.

    Shaded by a light from the upper left; per-vertex colour (if given) is blended in by ``colour_weight``;
    back faces (seen through holes) are tinted red-brown, empty pixels are dark.
    ``centre`` (3,) mm is the look-at point (default: the median vertex), ``span_mm`` the
    width of the field of view there.
    """
    c = np.median(vertices, axis=0) if centre is None else np.asarray(centre, np.float64)
    R = head_pose_rotation(np.radians(yaw_deg), np.radians(pitch_deg), 0.0)
    X = (vertices - c) @ R.T
    dist = 1500.0
    Y = model_to_opencv(X) + np.array([0.0, 0.0, dist])
    f = size * dist / span_mm
    hit = depth_and_ids(Y, faces, Camera(size, size, f, f, size / 2, size / 2))
    img = np.tile(BACKGROUND, (size, size, 1))
    m = hit.tri_id >= 0
    t = faces[hit.tri_id[m]]
    n = face_normals(Y, t)
    P = np.einsum("pk,pkd->pd", hit.bary[m], Y[t])
    cosv = -(n * P).sum(1) / np.linalg.norm(P, axis=1)
    front = cosv > 0
    light = np.array([-0.35, -0.45, -1.0]) / np.linalg.norm([-0.35, -0.45, -1.0])   # upper left, camera frame
    shade = 0.1 + 0.9 * np.abs(n @ light)
    base = np.where(front[:, None], 0.8, 1.0) * np.where(front[:, None], np.ones(3), BACKFACE)
    if colors is not None:
        col = np.einsum("pk,pkd->pd", hit.bary[m], colors[t])
        base = np.where(front[:, None], (1 - colour_weight) * base + colour_weight * col, base)
    img[m] = np.clip(base * shade[:, None], 0, 1)
    return img.astype(np.float32)


def pick(items: list[str], n: int) -> list[str]:
    """Up to ``n`` items spread evenly over ``items`` (sorted), so both groups of people show."""
    items = sorted(items)
    if len(items) <= n:
        return items
    return [items[int(round(k))] for k in np.linspace(0, len(items) - 1, n)]


def raw_scans_figure(path, scans: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray | None, np.ndarray]],
                     columns: int = 6, cell: int = 300) -> None:
    """Write a PNG grid of raw scans: per scan a coloured three-quarter view (holes, shoulders,
    outliers) and below it an uncoloured close-up of nose and mouth seen from below (shadows
    under the nose and chin, fused or open lips).

    scans: item -> (vertices (V,3), faces (F,3), colours (V,3) or None, centre (3,) = nose tip), mm.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from facepipe.atomic import atomic_path

    names = list(scans)
    rows = (len(names) + columns - 1) // columns
    fig, axes = plt.subplots(2 * rows, columns, figsize=(columns * 2.2, rows * 4.6), squeeze=False)
    for ax in axes.ravel():
        ax.set_axis_off()
    for k, name in enumerate(names):
        V, F, C, nose = scans[name]
        r, c = divmod(k, columns)
        head = np.median(V[np.linalg.norm(V - nose, axis=1) < 140.0], axis=0)      # centre of the scanned head
        wide = render_scan(V, F, C, yaw_deg=30.0, pitch_deg=-10.0, size=cell, centre=head + [0, -20, 0], span_mm=330,
                           colour_weight=0.8)
        close = render_scan(V, F, None, yaw_deg=-20.0, pitch_deg=25.0, size=cell, centre=nose + [0, -25, 0], span_mm=110)
        axes[2 * r, c].imshow(wide)
        axes[2 * r, c].set_title(f"{name}: {len(V) // 1000}k vertices", fontsize=8)
        axes[2 * r + 1, c].imshow(close)
        axes[2 * r + 1, c].set_title("nose and mouth from below", fontsize=7)
    fig.suptitle("Simulated raw laser scans (holes, shadows, dropouts, outliers, shoulders; lips fused when closed)",
                 fontsize=10)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110, format="png")
    plt.close(fig)
