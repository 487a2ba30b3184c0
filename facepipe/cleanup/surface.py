"""Steps 2-3 of the scan cleanup (paper, section 2: "surrounding points are deleted, holes
filled"): the face surface as one piece, with holes and gaps filled by fairing.

In the face frame (see :mod:`facepipe.cleanup.region`) the face is a radial height field
seen from a centre inside the head: every ray from the centre meets the face once (the
region ends before the ears and under the jaw). The surface is sampled on a regular grid
of directions (azimuth θ, elevation φ) and its radius r(θ, φ) is the robust least-squares
fit of the scan's points with a thin-plate (squared Laplacian) fairing term:

    min_r  Σ_i w_i (B r - r_i)²  +  λ Σ_nodes (Δ r)²

where B interpolates the grid bilinearly at each scan point and w_i are Huber weights.
Where the scan has data the fit follows it (and smooths its noise); in holes and gaps,
where there is none, the fairing term alone decides, which continues the surrounding
curvature (a biharmonic fill, not a flat fan). Pieces of the face cut apart by a shadow
gap become one surface because the grid spans the gap. Which nodes carry surface: the
nodes with data, closed over gaps up to ``gap_mm`` and holes up to ``max_hole_mm2``,
inside the warped prototype's outline; the outer border stays open.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from matplotlib.path import Path as PolyPath
from scipy import ndimage, sparse
from scipy.interpolate import LinearNDInterpolator
from scipy.sparse.linalg import LinearOperator, cg, spsolve, splu


@dataclass
class Grid:
    """A grid of directions from ``centre`` (3,) in the face frame: rows φ (elevation,
    radians, ``phi0 + i*step``), columns θ (azimuth about +y from +z, ``theta0 + j*step``);
    ``rho`` (mm) the radius at which one ``step`` spans ``spacing`` mm."""

    centre: np.ndarray
    theta0: float
    phi0: float
    step: float
    shape: tuple[int, int]
    rho: float

    def angles(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Face-frame points q (N,3) -> (fractional row, fractional column, radius mm)."""
        d = np.asarray(q, np.float64) - self.centre
        th = np.arctan2(d[:, 0], d[:, 2])
        ph = np.arctan2(d[:, 1], np.hypot(d[:, 0], d[:, 2]))
        return (ph - self.phi0) / self.step, (th - self.theta0) / self.step, np.linalg.norm(d, axis=1)

    def points(self, rows: np.ndarray, cols: np.ndarray, r: np.ndarray) -> np.ndarray:
        """(row, column, radius) -> face-frame points (N,3)."""
        ph = self.phi0 + np.asarray(rows, np.float64) * self.step
        th = self.theta0 + np.asarray(cols, np.float64) * self.step
        dirs = np.stack([np.cos(ph) * np.sin(th), np.sin(ph), np.cos(ph) * np.cos(th)], -1)
        return self.centre + dirs * np.asarray(r, np.float64)[..., None]

    def node_area(self, r: np.ndarray) -> np.ndarray:
        """Surface area (mm²) a node stands for at radius r (array over rows, cols)."""
        ph = self.phi0 + np.arange(self.shape[0]) * self.step
        return (r * self.step) ** 2 * np.cos(ph)[:, None]


def make_grid(warped: np.ndarray, eye_mid: np.ndarray, eye_width: float, spacing_mm: float,
              depth_factor: float = 0.85, pad_mm: float = 20.0) -> Grid:
    """The grid for one scan: centre ``depth_factor * eye_width`` behind ``eye_mid`` (3,),
    spanning the warped prototype (P,3) plus ``pad_mm``; spacing ``spacing_mm`` at the
    prototype's median radius."""
    centre = np.asarray(eye_mid, np.float64) - np.array([0.0, 0.0, depth_factor * eye_width])
    d = warped - centre
    rho = float(np.median(np.linalg.norm(d, axis=1)))
    step = spacing_mm / rho
    th = np.arctan2(d[:, 0], d[:, 2])
    ph = np.arctan2(d[:, 1], np.hypot(d[:, 0], d[:, 2]))
    pad = pad_mm / rho
    t0, t1 = th.min() - pad, th.max() + pad
    p0, p1 = ph.min() - pad, ph.max() + pad
    shape = (int(np.ceil((p1 - p0) / step)) + 1, int(np.ceil((t1 - t0) / step)) + 1)
    return Grid(centre, float(t0), float(p0), float(step), shape, rho)


def region_mask(grid: Grid, warped: np.ndarray, border: np.ndarray, margin_mm: float,
                forehead_margin_mm: float, forehead_row: float) -> np.ndarray:
    """Nodes (rows, cols) bool inside the warped prototype's outer border (``border``: its
    vertex loop), grown by ``margin_mm`` (negative shrinks) and, above ``forehead_row``, by
    ``forehead_margin_mm`` more: the nodes whose distance from the border's polygon in the
    grid's angles (:func:`polygon_distance`, one grid step = ``grid.rho * grid.step`` mm) is
    less than the margin outside it (or more than minus the margin inside). The distance is
    the polygon's own, not the node-to-node distance transform, so that margins between
    multiples of the grid's spacing count (with the node-to-node distance, 0.5 and 1 mm
    grew the 1.5 mm grid's region by nothing, 2 and 3 mm by the same one or two nodes).
    Only the nodes within two steps more than the margin of the border (by the node-to-node
    distance, which is never less than the polygon's) are measured exactly."""
    rr, cc, _ = grid.angles(warped[border])
    poly = np.c_[cc, rr]
    I, J = np.mgrid[0:grid.shape[0], 0:grid.shape[1]]
    nodes = np.c_[J.ravel(), I.ravel()].astype(np.float64)
    inside = PolyPath(poly).contains_points(nodes).reshape(grid.shape)
    mm = grid.rho * grid.step
    dist = np.where(inside, ndimage.distance_transform_edt(inside), ndimage.distance_transform_edt(~inside))
    band = dist <= max(abs(margin_mm), abs(margin_mm + forehead_margin_mm)) / mm + 2.0
    dist[band] = polygon_distance(nodes[band.ravel()], poly)
    signed = np.where(inside, dist, -dist) * mm      # > 0 inside, mm
    margin = np.where(I > forehead_row, margin_mm + forehead_margin_mm, margin_mm)
    return signed > -margin


def polygon_distance(points: np.ndarray, polygon: np.ndarray, chunk: int = 4096) -> np.ndarray:
    """Distance (N,) from each of ``points`` (N,2) to the closed polygon ``polygon`` (K,2)
    (its K edges, the last back to the first), in the points' units."""
    a = np.asarray(polygon, np.float64)
    e = np.roll(a, -1, axis=0) - a                                   # (K,2) edges
    ee = np.maximum((e * e).sum(1), 1e-300)
    out = np.empty(len(points))
    for s in range(0, len(points), chunk):
        q = np.asarray(points[s:s + chunk], np.float64)[:, None, :] - a[None]     # (n,K,2)
        t = np.clip((q * e[None]).sum(2) / ee[None], 0.0, 1.0)
        d = q - t[..., None] * e[None]
        out[s:s + chunk] = np.sqrt((d * d).sum(2).min(1))
    return out


def prototype_radius(grid: Grid, warped: np.ndarray) -> np.ndarray:
    """Radius (rows, cols) mm of the warped prototype along each node's ray (NaN off it)."""
    rr, cc, r = grid.angles(warped)
    I, J = np.mgrid[0:grid.shape[0], 0:grid.shape[1]]
    f = LinearNDInterpolator(np.c_[rr, cc], r)
    out = f(I.ravel().astype(float), J.ravel().astype(float)).reshape(grid.shape)
    # extend beyond the prototype's outline by the nearest value (only used as a tolerance band)
    miss = np.isnan(out)
    if miss.any() and (~miss).any():
        idx = ndimage.distance_transform_edt(miss, return_distances=False, return_indices=True)
        out = out[tuple(idx)]
    return out


def subdivide(vertices: np.ndarray, faces: np.ndarray, max_edge: float, max_levels: int = 4
              ) -> tuple[np.ndarray, np.ndarray]:
    """Sample points on the triangles: the vertices plus midpoints of triangles split 1-to-4
    until no edge is longer than ``max_edge`` (mm). Returns (points (S,3), weights (S,) mm²)."""
    V, F = vertices, faces
    pts = [V]
    area = 0.5 * np.linalg.norm(np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]]), axis=1)
    w = np.bincount(F.ravel(), np.repeat(area / 3.0, 3), minlength=len(V))
    wts = [w]
    tri = V[F]                                             # (M,3,3)
    for _ in range(max_levels):
        el = np.linalg.norm(tri[:, [1, 2, 0]] - tri, axis=2).max(1)
        tri = tri[el > max_edge]
        if not len(tri):
            break
        m01, m12, m20 = (tri[:, 0] + tri[:, 1]) / 2, (tri[:, 1] + tri[:, 2]) / 2, (tri[:, 2] + tri[:, 0]) / 2
        a = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
        new = np.concatenate([m01, m12, m20])
        pts.append(new)
        wts.append(np.tile(a / 4.0, 3))
        tri = np.concatenate([np.stack([tri[:, 0], m01, m20], 1), np.stack([m01, tri[:, 1], m12], 1),
                              np.stack([m20, m12, tri[:, 2]], 1), np.stack([m01, m12, m20], 1)])
    return np.concatenate(pts), np.concatenate(wts)


def support_mask(shape: tuple[int, int], rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
    """Nodes (rows, cols) bool with a sample within half a cell."""
    m = np.zeros(shape, bool)
    i, j = np.rint(rows).astype(int), np.rint(cols).astype(int)
    ok = (i >= 0) & (i < shape[0]) & (j >= 0) & (j < shape[1])
    m[i[ok], j[ok]] = True
    return m


def bridge_pieces(face: np.ndarray, lab: np.ndarray, best: int, bridge_nodes: int, min_piece_nodes: int
                  ) -> np.ndarray:
    """The face piece (rows, cols) bool joined to the other large pieces of ``lab`` (labels,
    ``best`` the face's) across gaps up to ``bridge_nodes`` along the rows of a column (the
    chin's shadow between the face and the neck runs across the columns): in every column
    where a piece of at least ``min_piece_nodes`` nodes lies within that many nodes above or
    below the face, the nodes between them are added, with that piece."""
    out = face.copy()
    sizes = np.bincount(lab.ravel())
    for c in np.flatnonzero(sizes >= min_piece_nodes):
        if c == 0 or c == best:
            continue
        other = lab == c
        added = np.zeros_like(face)
        for j in np.flatnonzero(other.any(0) & face.any(0)):
            fr, orr = np.flatnonzero(face[:, j]), np.flatnonzero(other[:, j])
            if orr.max() < fr.min() and fr.min() - orr.max() - 1 <= bridge_nodes:
                added[orr.max() + 1:fr.min(), j] = True
            elif orr.min() > fr.max() and orr.min() - fr.max() - 1 <= bridge_nodes:
                added[fr.max() + 1:orr.min(), j] = True
        if added.sum(0).astype(bool).sum() >= 3:              # a bridge, not a touch in one column
            out |= added | other
    return out


def surface_mask(support: np.ndarray, region: np.ndarray, gap_nodes: int, max_hole_nodes: int,
                 keep: np.ndarray | None = None, force: np.ndarray | None = None,
                 bridge_nodes: int = 0, min_piece_nodes: int = 1 << 30) -> tuple[np.ndarray, list[int]]:
    """Nodes that carry the cleaned surface: the data support within the region, closed
    over gaps (``gap_nodes`` radius), the ``force`` nodes (e.g. the mouth, which must carry
    surface for the lips to be cut even where the scanner missed it), holes of at most
    ``max_hole_nodes`` filled, and the one connected piece that holds the most ``keep``
    nodes (landmark nodes) or else the largest, joined to the pieces of at least
    ``min_piece_nodes`` within ``bridge_nodes`` above or below it (:func:`bridge_pieces`).
    All masks (rows, cols) bool.
    Returns (mask, sizes in nodes of the holes that were filled)."""
    s = support & region
    st = ndimage.generate_binary_structure(2, 1)
    closed = ndimage.binary_closing(np.pad(s, gap_nodes + 1), st, iterations=gap_nodes)[
        gap_nodes + 1:-gap_nodes - 1, gap_nodes + 1:-gap_nodes - 1]
    closed &= region
    closed |= s
    if force is not None:
        closed |= force & region
    lab, n = ndimage.label(closed, st)
    if n == 0:
        return closed, []
    if keep is not None and keep.any():
        score = np.bincount(lab[keep], minlength=n + 1)[1:]
        best = int(np.argmax(score)) + 1 if score.max() > 0 else int(np.argmax(np.bincount(lab.ravel())[1:])) + 1
    else:
        best = int(np.argmax(np.bincount(lab.ravel())[1:])) + 1
    face = lab == best
    if bridge_nodes > gap_nodes:
        face = bridge_pieces(face, lab, best, bridge_nodes, min_piece_nodes) & (region | face)
    holes, nh = ndimage.label(~face, st)
    border = np.unique(np.concatenate([holes[0], holes[-1], holes[:, 0], holes[:, -1]]))
    sizes = np.bincount(holes.ravel(), minlength=nh + 1)
    filled = []
    for h in range(1, nh + 1):
        if h in border:
            continue
        if sizes[h] <= max_hole_nodes:
            face |= holes == h
            filled.append(int(sizes[h]))
    return face, filled


def fair_fit(grid: Grid, mask: np.ndarray, rows: np.ndarray, cols: np.ndarray, r: np.ndarray,
             w: np.ndarray, smoothness: float, huber_mm: float, iterations: int = 2,
             prior: np.ndarray | None = None, reject_mm: float | None = 4.0,
             final_smoothness: float | None = None, keep_stiff: np.ndarray | None = None
             ) -> tuple[np.ndarray, np.ndarray]:
    """Robust faired fit of r over the ``mask`` nodes (see the module doc).

    rows, cols (S,) fractional grid coordinates of the samples, r (S,) mm, w (S,) weights
    (mm² of surface each stands for). ``smoothness``: λ relative to the mean data weight per
    node. ``huber_mm``: residuals beyond it are down-weighted (outliers, spikes);
    ``reject_mm`` (None: never): residuals beyond it get no weight in the refit (a flap or
    spike of large triangles still pulls a Huber fit by its area). ``prior``
    (rows, cols) a radius used with a tiny weight so that every node is determined.
    ``final_smoothness`` (None: ``smoothness``): λ of the refits after the first fit. The
    robust weights are judged against the first, stiffer fit (what lies off a smooth face:
    the neck behind a dropped jaw on the same rays, flaps, spikes), and the data kept are
    then followed more closely (the eyelids' and the nose's creases, which a stiff fairing
    bridges by more than a millimetre). ``keep_stiff`` (rows, cols) bool: nodes whose
    squared Laplacian keeps ``smoothness`` in the refits too (the lips: the slit is cut
    along the fitted crease and pushed below it, which a sharper crease made zigzag).
    Returns (r on the grid (rows, cols), NaN outside the mask; per-sample final weights).
    """
    H, W = grid.shape
    idx = -np.ones((H, W), np.int64)
    nodes = np.flatnonzero(mask.ravel())
    idx.ravel()[nodes] = np.arange(len(nodes))
    n = len(nodes)
    i0, j0 = np.floor(rows).astype(int), np.floor(cols).astype(int)
    inb = (i0 >= 0) & (i0 < H - 1) & (j0 >= 0) & (j0 < W - 1)
    i0, j0, fr, fc, r, w = i0[inb], j0[inb], rows[inb] - i0[inb], cols[inb] - j0[inb], r[inb], w[inb]
    corner = np.stack([idx[i0, j0], idx[i0, j0 + 1], idx[i0 + 1, j0], idx[i0 + 1, j0 + 1]], 1)
    bw = np.stack([(1 - fr) * (1 - fc), (1 - fr) * fc, fr * (1 - fc), fr * fc], 1)
    ok = (corner >= 0).all(1)
    corner, bw, r, w = corner[ok], bw[ok], r[ok], w[ok]
    S = len(r)
    B = sparse.csr_matrix((bw.ravel(), (np.repeat(np.arange(S), 4), corner.ravel())), shape=(S, n))
    # graph Laplacian over the mask's 4-neighbours (natural boundary at the mask's edge)
    ii, jj = np.divmod(nodes, W)
    e_src, e_dst = [], []
    for di, dj in ((0, 1), (1, 0)):
        a, b = ii + di, jj + dj
        okn = (a < H) & (b < W)
        nb = np.full(n, -1)
        nb[okn] = idx[a[okn], b[okn]]
        sel = nb >= 0
        e_src.append(np.arange(n)[sel])
        e_dst.append(nb[sel])
    es, ed = np.concatenate(e_src), np.concatenate(e_dst)
    Adj = sparse.csr_matrix((np.ones(len(es)), (es, ed)), shape=(n, n))
    Adj = Adj + Adj.T
    L = sparse.diags(np.asarray(Adj.sum(1)).ravel()) - Adj
    per_node = max(float(w.sum()) / max(n, 1), 1e-12)
    stiff = np.zeros(n, bool) if keep_stiff is None else np.asarray(keep_stiff, bool).ravel()[nodes]
    if prior is None:
        prior_vec = np.full(n, float(np.median(r)) if S else grid.rho)
    else:
        prior_vec = prior.ravel()[nodes]
    eps = 1e-6 * per_node
    weights = w.copy()
    sol = prior_vec.copy()
    lu, lu_lam = None, None
    for it in range(max(iterations, 1)):
        Wd = sparse.diags(weights)
        lam = smoothness if it == 0 or final_smoothness is None else final_smoothness
        lam_nodes = np.where(stiff, smoothness, lam) * per_node
        A = (B.T @ Wd @ B + L.T @ sparse.diags(lam_nodes) @ L + eps * sparse.eye(n)).tocsc()
        rhs = B.T @ (weights * r) + eps * prior_vec
        if lu is None or lam != lu_lam:
            # the system factorised once per fairing weight (symmetric positive definite: a
            # symmetric ordering, no pivoting); the reweighted refits with the same weight are
            # solved by conjugate gradients preconditioned with it, from the previous solution
            # (a few iterations, not a new factorisation; with another fairing weight the old
            # factor preconditions badly: twice the time)
            lu, lu_lam = splu(A, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0,
                              options={"SymmetricMode": True}), lam
            sol = lu.solve(rhs)
        else:
            M = LinearOperator((n, n), matvec=lu.solve, dtype=np.float64)
            sol, info = cg(A, rhs, x0=sol, M=M, rtol=1e-10, maxiter=200)
            if info != 0:
                sol = spsolve(A, rhs)
        if it + 1 < iterations:
            res = np.abs(B @ sol - r)
            weights = w * np.where(res <= huber_mm, 1.0, huber_mm / np.maximum(res, 1e-12))
            if reject_mm is not None:
                weights = np.where(res <= reject_mm, weights, 0.0)
    out = np.full((H, W), np.nan)
    out.ravel()[nodes] = sol
    full_w = np.zeros(len(rows))
    full_w[np.flatnonzero(inb)[ok]] = weights
    return out, full_w


def fix_pinches(mask: np.ndarray) -> np.ndarray:
    """The cells (2x2 node blocks with all corners in ``mask`` (rows, cols) bool) that carry
    triangles, with every corner-only contact removed: two cells that touch only at a corner
    would make a non-manifold vertex, so one of the two empty cells between them is added.
    Returns the cell mask (rows-1, cols-1) bool; its cells' nodes are the surface's nodes."""
    cells = mask[:-1, :-1] & mask[:-1, 1:] & mask[1:, :-1] & mask[1:, 1:]
    for _ in range(50):
        a, b, c, d = cells[:-1, :-1], cells[:-1, 1:], cells[1:, :-1], cells[1:, 1:]
        pinch1 = a & d & ~b & ~c
        pinch2 = b & c & ~a & ~d
        if not (pinch1.any() or pinch2.any()):
            break
        # fill one of the two empty cells of the pinch (it lies between surface on two sides)
        ys, xs = np.nonzero(pinch1)
        cells[ys, xs + 1] = True
        ys, xs = np.nonzero(pinch2)
        cells[ys, xs] = True
    return cells


def cell_faces(cells: np.ndarray, node_index: np.ndarray) -> np.ndarray:
    """Two triangles per cell (rows-1, cols-1) bool, oriented with normals pointing away from
    the grid centre (outwards); node_index (rows, cols) vertex index of each node."""
    ys, xs = np.nonzero(cells)
    a = node_index[ys, xs]
    b = node_index[ys, xs + 1]
    c = node_index[ys + 1, xs]
    d = node_index[ys + 1, xs + 1]
    # rows go up (φ), columns go to the subject's left (θ about +y from +z): (a, b, d) is
    # counter-clockwise seen from outside
    return np.concatenate([np.stack([a, b, d], 1), np.stack([a, d, c], 1)]).astype(np.int32)


def node_area_sum(grid: Grid, mask: np.ndarray, r: np.ndarray) -> float:
    """Area (mm²) covered by ``mask`` nodes at the fitted radius r."""
    a = grid.node_area(np.where(mask, np.nan_to_num(r), 0.0))
    return float(a[mask].sum())


def grid_geodesic_mm(grid: Grid, mask: np.ndarray, r: np.ndarray, seed: tuple[int, int]) -> np.ndarray:
    """Distance (rows, cols) mm along the fitted surface from node ``seed`` (row, col): the
    shortest path through ``mask`` nodes (rows, cols) bool, 8-neighbour steps, each as long
    as the straight line between the two nodes' surface points at radius r (rows, cols) mm
    (Dijkstra; inf off the mask or where not connected, and everywhere if the seed is off it)."""
    from scipy.sparse.csgraph import dijkstra

    H, W = grid.shape
    out = np.full((H, W), np.inf)
    if not mask[seed]:
        return out
    I, J = np.mgrid[0:H, 0:W]
    P = grid.points(I, J, np.where(mask, r, grid.rho))
    idx = np.arange(H * W).reshape(H, W)
    a, b, w = [], [], []
    for di, dj in ((0, 1), (1, 0), (1, 1), (1, -1)):
        i0, i1 = max(0, -di), H - max(0, di)
        j0, j1 = max(0, -dj), W - max(0, dj)
        m = mask[i0:i1, j0:j1] & mask[i0 + di:i1 + di, j0 + dj:j1 + dj]
        a.append(idx[i0:i1, j0:j1][m])
        b.append(idx[i0 + di:i1 + di, j0 + dj:j1 + dj][m])
        w.append(np.linalg.norm(P[i0:i1, j0:j1][m] - P[i0 + di:i1 + di, j0 + dj:j1 + dj][m], axis=1))
    a, b, w = np.concatenate(a), np.concatenate(b), np.concatenate(w)
    A = sparse.csr_matrix((np.r_[w, w] + 1e-9, (np.r_[a, b], np.r_[b, a])), shape=(H * W, H * W))
    d = dijkstra(A, indices=int(idx[seed]))
    return np.where(mask.ravel(), d, np.inf).reshape(H, W)
