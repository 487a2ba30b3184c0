"""Step 4 of the scan cleanup (paper, section 2: "the polygonal mesh between lips are
separated").

Where the mouth is closed the scanner joins the lips into one surface. The contact line
is a crease: along every vertical profile through the mouth between the corners (iBUG 48
and 54) it is the deepest valley of the radial height (see :mod:`facepipe.cleanup.surface`).
:func:`crease_path` finds it as the cheapest left-to-right path through the valley measure
(dynamic programming, one node per column, smooth from column to column); :func:`cut_mesh`
then splits the final mesh along the mesh edges that follow it, so that the upper and
lower lip become separate surfaces with a slit between them, and :func:`onto_polyline`
puts the slit's edges back onto the crease. The slit runs between the prototype's inner
mouth corners (60, 64) warped onto the scan, a little inside the outer corners 48 and 54. A mouth that is open (the
scan sees deep into it, or nothing between the lips) keeps its opening: :func:`mouth_opening`
finds it and the surface simply has no triangles there.
"""

from __future__ import annotations

import numpy as np
from matplotlib.path import Path as PolyPath
from scipy import ndimage, sparse
from scipy.sparse.csgraph import dijkstra
from scipy.spatial import cKDTree

OUTER_LIP = list(range(48, 60))
"""iBUG-68 outer lip contour, in order around the mouth."""


def lip_polygon_mask(shape: tuple[int, int], rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
    """Nodes (rows, cols) bool inside the polygon with vertices (rows, cols) (fractional)."""
    I, J = np.mgrid[0:shape[0], 0:shape[1]]
    return PolyPath(np.c_[cols, rows]).contains_points(np.c_[J.ravel(), I.ravel()]).reshape(shape)


def mouth_opening(data_r: np.ndarray, lips: np.ndarray, depth_mm: float, min_height: int,
                  gap_height: int | None = None, min_width: int = 3) -> np.ndarray:
    """Nodes of an open mouth's opening (rows, cols) bool, empty when the mouth is closed.

    data_r (rows, cols): mean radius (mm) of the scan's samples at each node, NaN where
    none; lips: nodes inside the outer lip contour. Two kinds of evidence:

    * deep nodes: more than ``depth_mm`` below the lips' crest both above and below them in
      their column (a pit: the scanner sees teeth, tongue or the mouth's inside, not the
      contact crease of closed lips, which is shallower and only a node or two high), a
      connected set of them at least ``min_height`` rows high in some column;
    * a tall gap: in at least ``min_width`` columns, a run of nodes without data at least
      ``gap_height`` rows high (None: not used) with lip data above and below it in the
      lips' contour (the scanner sees nothing inside a wide-open mouth). Closed lips leave
      at most a low gap at the crease; a dark-lip dropout alone is no evidence either.

    The opening is the connected set of those nodes plus, in their columns, the nodes
    without data between the upper and the lower lip's crest (the steep inner lip walls
    and the shadowed part of the mouth that the scanner misses); a mouth has one opening,
    so only the largest connected set is kept, with its small enclosed islands of data.
    """
    shape = data_r.shape
    none = np.zeros(shape, bool)
    vals = np.where(lips, data_r, np.nan)
    enough = np.isfinite(vals).sum(0) >= 3
    if not enough.any():
        return none
    # the lips' crest above and below every node in its column: a node inside an open
    # mouth lies deep below both (a pit), not only below one (the chin-lip fold)
    v = np.where(np.isfinite(vals), vals, -np.inf)
    above = np.maximum.accumulate(v[::-1], axis=0)[::-1]
    below = np.maximum.accumulate(v, axis=0)
    crest = np.minimum(above, below)
    with np.errstate(invalid="ignore"):
        deep = lips & np.isfinite(data_r) & (crest - data_r > depth_mm)
    lab, n = ndimage.label(deep)
    keep = [c for c in range(1, n + 1) if (lab == c).sum(0).max() >= min_height]
    seeds = np.isin(lab, keep) if keep else np.zeros(shape, bool)
    missing = lips & ~np.isfinite(data_r)
    if gap_height is not None and gap_height > 0:
        has = np.isfinite(vals)
        data_above = np.cumsum(has[::-1], axis=0)[::-1] > 0     # lip data somewhere above (same column)
        data_below = np.cumsum(has, axis=0) > 0
        inner = missing & data_above & data_below
        gl, gn = ndimage.label(inner, structure=np.array([[0, 1, 0], [0, 1, 0], [0, 1, 0]]))  # vertical runs
        runs = np.bincount(gl.ravel(), minlength=gn + 1)
        tall = (runs >= gap_height)[gl] & (gl > 0)
        tl, tn = ndimage.label(tall)
        for c in range(1, tn + 1):
            if (tl == c).any(0).sum() >= min_width:
                seeds |= tl == c
    if not seeds.any():
        return none
    opening = seeds.copy()
    for j in np.flatnonzero(opening.any(0)):
        col = vals[:, j]
        rows = np.flatnonzero(opening[:, j])
        below_, above_ = col[:rows.min()], col[rows.max() + 1:]
        lo = int(np.nanargmax(below_)) if np.isfinite(below_).any() else 0
        hi = rows.max() + 1 + int(np.nanargmax(above_)) if np.isfinite(above_).any() else shape[0] - 1
        opening[lo + 1:hi, j] |= missing[lo + 1:hi, j]
    # one opening: the pieces joined over small bridges, the largest kept, its islands filled
    opening = ndimage.binary_closing(np.pad(opening, 3), iterations=2)[3:-3, 3:-3] & lips | opening
    lab2, n2 = ndimage.label(opening)
    if n2 > 1:
        sizes = np.bincount(lab2.ravel(), minlength=n2 + 1)[1:]
        opening = lab2 == int(np.argmax(sizes)) + 1
    return ndimage.binary_fill_holes(opening)


def crease_path(r: np.ndarray, lips: np.ndarray, start: tuple[float, float], end: tuple[float, float],
                probe_nodes: int = 3, slope_cost: float = 0.3, outside_cost: float = 5.0,
                chord_cost: float = 0.05) -> np.ndarray | None:
    """Rows (float) of the lip contact crease for columns ``start[1]..end[1]`` (ints), or None.

    r (rows, cols) fitted radius (NaN outside the surface); lips: nodes inside the outer
    lip contour; start/end (row, col): the mouth corners 48 and 54. The cost of a node is
    its valley measure, r minus the mean of r ``probe_nodes`` above and below (mm, negative
    in a crease), plus ``outside_cost`` outside the lips and ``chord_cost`` per squared node
    away from the straight corner-to-corner line (a weak prior where the surface is flat).
    The path moves at most two rows per column and pays ``slope_cost`` per row step; it
    starts and ends at the corners' rows; each row is then refined below the node spacing
    (a parabola through the valley measure at the node and its neighbours). Returns None
    when no node path joins the corners.
    """
    H, W = r.shape
    (s_row, s_col), (e_row, e_col) = (start, end) if start[1] <= end[1] else (end, start)
    c0, c1 = int(round(s_col)), int(round(e_col))
    if c1 - c0 < 3 or c0 < 0 or c1 >= W:
        return None
    k = probe_nodes
    up = np.full_like(r, np.nan)
    dn = np.full_like(r, np.nan)
    up[:-k] = r[k:]
    dn[k:] = r[:-k]
    valley = r - 0.5 * (up + dn)
    rows_idx = np.arange(H)[:, None]
    cols_idx = np.arange(W)[None, :]
    chord = s_row + (e_row - s_row) * (cols_idx - s_col) / max(e_col - s_col, 1e-9)
    cost = valley + np.where(lips, 0.0, outside_cost) + chord_cost * (rows_idx - chord) ** 2
    cost = np.where(np.isfinite(cost), cost, np.inf)
    steps = (-2, -1, 0, 1, 2)
    acc = np.full(H, np.inf)
    r0 = int(np.clip(round(s_row), 0, H - 1))
    acc[r0] = 0.0
    back = np.zeros((c1 - c0 + 1, H), np.int64)
    for t, col in enumerate(range(c0 + 1, c1 + 1), start=1):
        cand = np.full((len(steps), H), np.inf)
        for q, d in enumerate(steps):
            src = np.arange(H) - d
            ok = (src >= 0) & (src < H)
            cand[q, ok] = acc[src[ok]] + slope_cost * abs(d)
        choice = np.argmin(cand, 0)
        acc = cand[choice, np.arange(H)] + cost[:, col]
        back[t] = np.arange(H) - np.array(steps)[choice]
    r1 = int(np.clip(round(e_row), 0, H - 1))
    if not np.isfinite(acc[r1]):
        return None
    rows = np.zeros(c1 - c0 + 1, np.int64)
    rows[-1] = r1
    for t in range(c1 - c0, 0, -1):
        rows[t - 1] = back[t, rows[t]]
    # below the node spacing: the valley's bottom by a parabola through the chosen node and
    # its two neighbours in the column (ends stay at the corners)
    out = rows.astype(np.float64)
    cols = np.arange(c0, c1 + 1)
    inner = (rows > 0) & (rows < H - 1)
    inner[[0, -1]] = False
    rr, cc = rows[inner], cols[inner]
    vm, v0, vp = valley[rr - 1, cc], valley[rr, cc], valley[rr + 1, cc]
    curv = vm - 2.0 * v0 + vp
    with np.errstate(invalid="ignore", divide="ignore"):
        shift = np.where(np.isfinite(curv) & (curv > 1e-9), 0.5 * (vm - vp) / curv, 0.0)
    out[inner] += np.clip(np.nan_to_num(shift), -0.5, 0.5)
    return out


def onto_polyline(points: np.ndarray, polyline: np.ndarray) -> np.ndarray:
    """Each point (N,3) moved to its closest point on the polyline (P,3), P >= 2."""
    q = np.asarray(points, np.float64)
    a, b = polyline[:-1], polyline[1:]
    ab = b - a
    t = np.einsum("nsd,sd->ns", q[:, None] - a[None], ab) / np.maximum((ab * ab).sum(1), 1e-12)
    c = a[None] + np.clip(t, 0.0, 1.0)[..., None] * ab[None]          # (N, S, 3)
    k = np.argmin(((c - q[:, None]) ** 2).sum(2), axis=1)
    return c[np.arange(len(q)), k]


def move_keeping_triangles(vertices: np.ndarray, faces: np.ndarray, index: np.ndarray, targets: np.ndarray,
                           min_ratio: float = 0.1) -> np.ndarray:
    """``vertices`` (N,3) with ``vertices[index]`` moved to ``targets`` (K,3), except the moves
    that would collapse or flip a triangle of ``faces`` (M,3): a triangle whose area falls below
    ``min_ratio`` of its area before, or whose normal turns by more than 90°, gets its moved
    corners put back (repeated until none does). Two path vertices that snap onto the same
    point of the crease (past its end) would otherwise leave a zero-area triangle."""
    from facepipe.geom.triangles import face_cross

    before = face_cross(vertices, faces)
    area0 = np.linalg.norm(before, axis=1)
    moved = np.zeros(len(vertices), bool)
    moved[index] = True
    touched = moved[faces].any(1)
    out = vertices.copy()
    out[index] = targets
    while True:
        after = face_cross(out, faces)
        bad = touched & ((np.linalg.norm(after, axis=1) < min_ratio * area0)
                         | (np.einsum("ij,ij->i", after, before) <= 0.0))
        back = np.unique(faces[bad][moved[faces[bad]]])
        if not len(back):
            return out
        out[back] = vertices[back]
        moved[back] = False


def _edge_graph(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, sparse.csr_matrix]:
    e = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), 1)
    e = np.unique(e, axis=0)
    return e, sparse.csr_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(len(vertices),) * 2)


def trace_on_mesh(vertices: np.ndarray, faces: np.ndarray, polyline: np.ndarray, sigma_mm: float = 0.6
                  ) -> np.ndarray:
    """Vertex path (K,) along mesh edges from the vertex nearest ``polyline[0]`` to the one
    nearest ``polyline[-1]`` that follows the polyline (P,3): Dijkstra with edge cost
    length × (1 + (distance of the edge midpoint to the polyline / sigma)²)."""
    seg = np.concatenate([np.linspace(polyline[i], polyline[i + 1], 8, endpoint=False)
                          for i in range(len(polyline) - 1)] + [polyline[-1:]])
    tree = cKDTree(seg)
    e, _ = _edge_graph(vertices, faces)
    mid = 0.5 * (vertices[e[:, 0]] + vertices[e[:, 1]])
    d, _ = tree.query(mid)
    near = d < 6.0 * sigma_mm + 3.0
    e, d = e[near], d[near]
    length = np.linalg.norm(vertices[e[:, 0]] - vertices[e[:, 1]], axis=1)
    cost = length * (1.0 + (d / sigma_mm) ** 2) + 1e-9
    G = sparse.csr_matrix((np.r_[cost, cost], (np.r_[e[:, 0], e[:, 1]], np.r_[e[:, 1], e[:, 0]])),
                          shape=(len(vertices),) * 2)
    vt = cKDTree(vertices)
    a = int(vt.query(polyline[0])[1])
    b = int(vt.query(polyline[-1])[1])
    dist, pred = dijkstra(G, indices=a, return_predecessors=True)
    if not np.isfinite(dist[b]) or a == b:
        return np.zeros(0, np.int64)
    path = [b]
    while path[-1] != a:
        path.append(int(pred[path[-1]]))
    return np.array(path[::-1], np.int64)


def cut_mesh(vertices: np.ndarray, faces: np.ndarray, path: np.ndarray, up: np.ndarray
             ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Split the mesh along the vertex path (K,) (interior vertices of the mesh, the ends
    excepted): every interior path vertex is duplicated and the faces on the lower side
    (against ``up`` (3,)) take the copy. The ends stay shared, so the slit becomes one
    boundary loop. Returns (vertices (N+K-2,3), faces, index (K-2,) of the original of
    each new vertex)."""
    V, F = vertices.copy(), faces.copy()
    if len(path) < 3:
        return V, F, np.zeros(0, np.int64)
    path_edges = {tuple(sorted((int(path[i]), int(path[i + 1])))) for i in range(len(path) - 1)}
    # vertex -> incident faces
    order = np.argsort(F.ravel(), kind="stable")
    fid = order // 3
    starts = np.searchsorted(F.ravel()[order], np.arange(len(V) + 1))
    new_vertices, originals = [], []
    lower_faces_all: list[tuple[int, int]] = []
    for k in range(1, len(path) - 1):
        v = int(path[k])
        inc = fid[starts[v]:starts[v + 1]]
        # group the fan around v by adjacency through edges (v, x) that are not on the path
        groups: dict[int, int] = {int(f): int(f) for f in inc}

        def find(x: int) -> int:
            while groups[x] != x:
                groups[x] = groups[groups[x]]
                x = groups[x]
            return x
        by_other: dict[int, list[int]] = {}
        for f in inc:
            for x in F[f]:
                x = int(x)
                if x != v and tuple(sorted((v, x))) not in path_edges:
                    by_other.setdefault(x, []).append(int(f))
        for fl in by_other.values():
            for f2 in fl[1:]:
                ra, rb = find(fl[0]), find(f2)
                if ra != rb:
                    groups[ra] = rb
        roots: dict[int, list[int]] = {}
        for f in inc:
            roots.setdefault(find(int(f)), []).append(int(f))
        if len(roots) != 2:
            continue
        sides = list(roots.values())
        height = [float((V[F[s]].mean((0, 1)) - V[v]) @ up) for s in sides]
        lower = sides[int(np.argmin(height))]
        new_vertices.append(V[v])
        originals.append(v)
        lower_faces_all.append((v, len(V) + len(new_vertices) - 1))
        for f in lower:
            F[f][F[f] == v] = -(len(new_vertices))          # placeholder, replaced below
    if not new_vertices:
        return V, F, np.zeros(0, np.int64)
    for n_new, (v, new_idx) in enumerate(lower_faces_all, start=1):
        F[F == -n_new] = new_idx
    return np.concatenate([V, np.array(new_vertices)]), F, np.array(originals, np.int64)
