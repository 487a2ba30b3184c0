"""Eyebrows found in the scan's colour: extra soft landmarks for the dense refinement.

The 13 canonical landmarks say nothing about the forehead: on a brow-raise the skin above
the eyes moves 5-10 mm up and the refinement (point-to-plane data, free to slide along the
surface) leaves it where the prototype's shape puts it. The eyebrow is a dark band of hair on
lighter skin in almost every textured face scan, and the iBUG brow points (17-26) lie on its
upper edge. :func:`detect_brows` looks for that edge along a vertical line through each
brow point's predicted place (the landmark warp of the prototype) and returns the found
points, with their contrast, for use as landmarks of lower weight than the annotated ones.

Per predicted point b (mm, scan frame) with the face's up axis u and lateral axis x (the
prototype's y and x axes carried by the landmark similarity): the scan's colour is sampled
along three lines walked on the surface (:func:`_march`: 0.5 mm steps along u projected onto
the surface, so a forehead sloping back is followed), from b and from b ± ``strip_mm`` x, over
the heights h in ``window_mm``; the luminance (mean of R, G, B in [0, 1]) is averaged
over l and smoothed over 2 mm. The darkest h is the band; ``skin`` is the brightest value
within ``above_mm`` above it; the band counts when its contrast (skin − dark) / skin is at
least ``min_contrast``, it does not sit on the window's ends, and the luminance above it
rises back to skin (so a hairline or a hole's shadow running out of the window does not
count); only the stretch of the line that lies on the scan around the predicted point is
searched. The point returned is the surface point where the luminance first crosses the
middle of dark and skin above the band (the band's upper edge).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from facepipe.register.surface import SurfaceQuery, on_surface

BROW_NAMES = tuple(str(i) for i in range(18, 26))   # the brows' ends (17, 26) fade out: not searched


@dataclass
class BrowParams:
    """window_mm: the searched heights (mm) around the predicted point along the face's up
    axis; strip_mm: lateral offset of the two side lines averaged with the centre one;
    above_mm: how far above the band the skin level is taken; min_contrast: the band's
    least relative darkness; max_surface_mm: a sample farther than this from the scan
    surface (off the scan, in a hole) is not used; consistency_mm: a found point whose shift
    along the up axis differs more than this from the median of the other points found on
    the same brow is dropped (a brow moves as one piece; a lone point found alone on its
    brow is dropped too); min_run_mm: the least length of the searched line that lies on the
    scan (around the predicted point) for a decision."""

    window_mm: tuple[float, float] = (-12.0, 22.0)
    strip_mm: float = 2.0
    above_mm: float = 10.0
    min_contrast: float = 0.3
    max_surface_mm: float = 3.0
    consistency_mm: float = 4.0
    min_run_mm: float = 10.0


def luminance(colors: np.ndarray) -> np.ndarray:
    """Per-vertex luminance (N,) in [0, 1]: the mean of R, G, B (colours (N,>=3) in [0, 1], or
    in [0, 255] when any exceeds 1.5)."""
    c = np.asarray(colors, np.float64)[:, :3]
    if c.size and c.max() > 1.5:
        c = c / 255.0
    return c.mean(1)


def _march(query: SurfaceQuery, start: np.ndarray, up: np.ndarray, lateral: np.ndarray, h: np.ndarray,
           offs: np.ndarray, max_off_mm: float) -> tuple[np.ndarray, np.ndarray]:
    """Lines on the scan surface: from each start (K,3) offset sideways by ``offs`` (L,) mm along
    ``lateral`` and snapped, walk along the surface in steps of ``h``'s spacing towards ``up``
    (projected onto the tangent plane of the triangle under the point), down to ``h[0]`` and up
    to ``h[-1]`` mm. Returns (points (K,H,L,3) mm on the surface, ok (K,H,L) bool: False from
    where a step leaves the scan: the snapped point is more than ``max_off_mm`` from the stepped
    one, or did not advance by half a step, i.e. the walk hit the border)."""
    F, V = query.F, query.V
    fn = np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])
    fn /= np.maximum(np.linalg.norm(fn, axis=1, keepdims=True), 1e-12)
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


def detect_brows(query: SurfaceQuery, lum: np.ndarray, predicted: np.ndarray, up: np.ndarray,
                 lateral: np.ndarray, params: BrowParams | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The eyebrows' upper edge near ``predicted`` (K,3) mm on the scan (``query`` on its
    vertices and faces, per-vertex luminance ``lum`` (N,)); ``up``, ``lateral`` (3,) unit axes
    of the face. Returns (points (K,3) mm on the scan surface, NaN where no band was found;
    contrast (K,), 0 where none)."""
    bp = params or BrowParams()
    up = np.asarray(up, np.float64) / np.linalg.norm(up)
    lateral = np.asarray(lateral, np.float64) / np.linalg.norm(lateral)
    h = np.arange(bp.window_mm[0], bp.window_mm[1] + 1e-9, 0.5)
    offs = np.array([-bp.strip_mm, 0.0, bp.strip_mm])
    K = len(predicted)
    out = np.full((K, 3), np.nan)
    contrast = np.zeros(K)
    lines, ok = _march(query, np.asarray(predicted, np.float64), up, lateral, h, offs, bp.max_surface_mm)
    _, tri, bary = query.query(lines.reshape(-1, 3))
    vals = on_surface(lum[:, None], query.F, tri, bary)[:, 0].reshape(lines.shape[:3])        # (K,H,3)
    for k in range(K):
        val, surf = vals[k], lines[k]
        n = ok[k].sum(1)
        # the stretch of the line on the scan around the predicted point (the scan may end
        # above the brows: a crop, a fringe of hair the scanner lost)
        i0 = int(np.argmin(np.abs(h)))
        if n[i0] == 0:
            continue
        lo, hi = i0, i0
        while lo > 0 and n[lo - 1] > 0:
            lo -= 1
        while hi < len(h) - 1 and n[hi + 1] > 0:
            hi += 1
        if (hi - lo) * 0.5 < bp.min_run_mm:
            continue
        prof = np.where(ok[k], val, 0.0).sum(1)[lo:hi + 1] / n[lo:hi + 1]
        prof = np.convolve(np.pad(prof, 2, mode="edge"), np.ones(5) / 5, mode="valid")   # 2 mm box
        L = len(prof)
        m = int(np.argmin(prof))
        if m < 2 or m > L - 3:
            continue                                   # darkest at the stretch's end: not a band
        top = min(L, m + int(round(bp.above_mm / 0.5)) + 1)
        skin = float(prof[m:top].max())
        dark = float(prof[m])
        c = (skin - dark) / max(skin, 1e-6)
        if c < bp.min_contrast or int(np.argmax(prof[m:top])) + m == L - 1:
            continue                                   # too faint, or still rising at the stretch's top
        mid = 0.5 * (dark + skin)
        j = m + int(np.argmax(prof[m:top] >= mid))
        # linear interpolation between the samples j-1 and j
        t = 0.0 if j == m else (mid - prof[j - 1]) / max(prof[j] - prof[j - 1], 1e-9)
        line = surf[lo:hi + 1, 1]
        p = line[j - 1] + t * (line[j] - line[j - 1]) if j > m else line[j]
        out[k] = p
        contrast[k] = c
    # a brow moves as one piece: a point whose shift along ``up`` from its prediction differs by
    # more than ``consistency_mm`` from the median shift of the others found on the same
    # brow (the points of one half, by their order) is dropped
    shift = ((out - np.asarray(predicted, np.float64)) * up).sum(1)
    for half in (np.arange(K) < K // 2, np.arange(K) >= K // 2):
        idx = np.flatnonzero(half & np.isfinite(shift))
        for i in idx:
            others = shift[idx[idx != i]]
            if len(others) == 0 or abs(shift[i] - np.median(others)) > bp.consistency_mm:
                out[i] = np.nan
                contrast[i] = 0.0
    if np.isfinite(out).all(1).any():                  # onto the surface
        f = np.isfinite(out).all(1)
        _, tri, bary = query.query(out[f])
        out[f] = on_surface(query.V, query.F, tri, bary)
    return out, contrast
