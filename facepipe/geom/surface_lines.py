"""Lines walked on the scan surface and per-vertex values sampled along them: the search the
colour cues share (:mod:`facepipe.cues.brows`, :mod:`facepipe.cues.lips`).

A cue walks a few parallel lines on the surface through each predicted point (:func:`march`),
averages a per-vertex value (luminance, redness) over them (:func:`line_profiles`), looks for
its edge on the stretch of the profile that lies on the scan (:func:`on_scan_stretch`), drops
found points that do not move with the others of their group (:func:`inconsistent`) and puts
the rest onto the surface (:func:`onto_surface`).
"""

from __future__ import annotations

import numpy as np

from facepipe.geom.triangles import face_normals
from facepipe.geom.surface import SurfaceQuery, on_surface


def march(query: SurfaceQuery, start: np.ndarray, up: np.ndarray, lateral: np.ndarray, h: np.ndarray,
          offs: np.ndarray, max_off_mm: float) -> tuple[np.ndarray, np.ndarray]:
    """Lines on the scan surface: from each start (K,3) offset sideways by ``offs`` (L,) mm along
    ``lateral`` and snapped, walk along the surface in steps of ``h``'s spacing towards ``up``
    (projected onto the tangent plane of the triangle under the point), down to ``h[0]`` and up
    to ``h[-1]`` mm. Returns (points (K,H,L,3) mm on the surface, ok (K,H,L) bool: False from
    where a step leaves the scan: the snapped point is more than ``max_off_mm`` from the stepped
    one, or did not advance by half a step, i.e. the walk hit the border)."""
    F, V = query.F, query.V
    fn = face_normals(V, F)
    K, L, H = len(start), len(offs), len(h)
    step = float(h[1] - h[0]) if H > 1 else 0.5
    i0 = int(np.argmin(np.abs(h)))
    pts = np.zeros((K, H, L, 3))
    ok = np.zeros((K, H, L), bool)
    p0 = (start[:, None, :] + offs[None, :, None] * lateral).reshape(-1, 3)
    d2, tri, bary = query.query(p0)
    cur = on_surface(V, F, tri, bary)
    alive = np.sqrt(d2) <= max_off_mm + np.abs(np.repeat(offs[None], K, 0).reshape(-1))
    pts[:, i0] = cur.reshape(K, L, 3)
    ok[:, i0] = alive.reshape(K, L)
    for direction, idx in ((1.0, range(i0 + 1, H)), (-1.0, range(i0 - 1, -1, -1))):
        c, t, a = cur.copy(), tri.copy(), alive.copy()
        for i in idx:
            n = fn[t]
            g = direction * (up[None] - (n @ up)[:, None] * n)
            g /= np.maximum(np.linalg.norm(g, axis=1, keepdims=True), 1e-12)
            q = c + step * g
            d2, t2, b2 = query.query(q)
            nxt = on_surface(V, F, t2, b2)
            a = a & (np.sqrt(d2) <= max_off_mm) & (np.linalg.norm(nxt - c, axis=1) >= 0.5 * step)
            c = np.where(a[:, None], nxt, c)
            t = np.where(a, t2, t)
            pts[:, i] = c.reshape(K, L, 3)
            ok[:, i] = a.reshape(K, L)
    return pts, ok


def line_profiles(query: SurfaceQuery, values: np.ndarray, lines: np.ndarray,
                  ok: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The per-vertex ``values`` (N,) sampled on the surface at the :func:`march` lines' points
    (K,H,L,3) and averaged over the L lines where ``ok`` (K,H,L). Returns (profiles (K,H), 0
    where no line is on the scan; the number of lines on the scan (K,H))."""
    _, tri, bary = query.query(lines.reshape(-1, 3))
    vals = on_surface(np.asarray(values, np.float64)[:, None], query.F, tri, bary)[:, 0].reshape(lines.shape[:3])
    n = ok.sum(2)
    return np.where(ok, vals, 0.0).sum(2) / np.maximum(n, 1), n


def on_scan_stretch(on: np.ndarray, i0: int) -> tuple[int, int] | None:
    """The run (lo, hi) of True samples of ``on`` (H,) bool around sample ``i0`` (both ends
    included), or None where ``on[i0]`` is False: the stretch of a profile that lies on the
    scan around the predicted point (the scan may end before the window does: a crop, a hole,
    a fringe of hair the scanner lost)."""
    if not on[i0]:
        return None
    lo, hi = i0, i0
    while lo > 0 and on[lo - 1]:
        lo -= 1
    while hi < len(on) - 1 and on[hi + 1]:
        hi += 1
    return lo, hi


def inconsistent(shift: np.ndarray, tol: float) -> np.ndarray:
    """(K,) bool: the found points (finite ``shift`` (K,), each one's offset along its line)
    whose shift differs by more than ``tol`` from the median of the others' (a brow or lip
    moves as one piece), and a lone found point."""
    idx = np.flatnonzero(np.isfinite(shift))
    bad = np.zeros(len(shift), bool)
    for i in idx:
        others = shift[idx[idx != i]]
        bad[i] = len(others) == 0 or abs(shift[i] - np.median(others)) > tol
    return bad


def onto_surface(query: SurfaceQuery, points: np.ndarray) -> np.ndarray:
    """``points`` (K,3) with each finite one moved to its closest point on the surface (NaN rows kept)."""
    f = np.isfinite(points).all(1)
    if f.any():
        _, tri, bary = query.query(points[f])
        points[f] = on_surface(query.V, query.F, tri, bary)
    return points
