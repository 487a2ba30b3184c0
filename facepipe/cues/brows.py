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
along three lines walked on the surface (:func:`facepipe.geom.surface_lines.march`: 0.5 mm steps along u projected onto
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

from facepipe.geom.surface import SurfaceQuery
from facepipe.geom.surface_lines import (inconsistent, line_profiles, march, on_scan_stretch,
                                            onto_surface)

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
    lines, ok = march(query, np.asarray(predicted, np.float64), up, lateral, h, offs, bp.max_surface_mm)
    profiles, n = line_profiles(query, lum, lines, ok)
    i0 = int(np.argmin(np.abs(h)))
    for k in range(K):
        stretch = on_scan_stretch(n[k] > 0, i0)
        if stretch is None or (stretch[1] - stretch[0]) * 0.5 < bp.min_run_mm:
            continue
        lo, hi = stretch
        prof = np.convolve(np.pad(profiles[k, lo:hi + 1], 2, mode="edge"), np.ones(5) / 5, mode="valid")   # 2 mm box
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
        line = lines[k, lo:hi + 1, 1]
        p = line[j - 1] + t * (line[j] - line[j - 1]) if j > m else line[j]
        out[k] = p
        contrast[k] = c
    # a brow moves as one piece: a point whose shift along ``up`` from its prediction differs by
    # more than ``consistency_mm`` from the median shift of the others found on the same
    # brow (the points of one half, by their order) is dropped
    shift = ((out - np.asarray(predicted, np.float64)) * up).sum(1)
    for half in (np.arange(K) < K // 2, np.arange(K) >= K // 2):
        drop = inconsistent(np.where(half, shift, np.nan), bp.consistency_mm)
        out[drop] = np.nan
        contrast[drop] = 0.0
    return onto_surface(query, out), contrast
