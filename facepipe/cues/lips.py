"""The lips' outer (vermilion) border found in the scan's colour: extra soft landmarks.

Of the 20 iBUG lip points the canonical landmarks give four (the corners 48, 54 and the
middles 51, 57); between them the dense refinement's point-to-plane data term lets the lip's
outline slide along the surface. In almost every textured face scan the lips are redder than
the skin around them, and the iBUG outer-lip points (49-53 above, 55-59 below) lie on that
colour border. :func:`detect_lips` looks for it along a line walked on the surface through
each outer-lip point's predicted place (the refinement's), outwards from the mouth (up for
the upper lip, down for the lower), and returns the found points for use as landmarks of
lower weight than the annotated ones.

Per predicted point b (mm, scan frame) and outward direction o (the face's up axis, or its
negative): the redness r = R / (R + G + B) is sampled on the surface along o through b
(:func:`facepipe.geom.surface_lines.march`: 0.5 mm steps, so the lip's curvature is followed),
over the heights h in ``window_mm``, averaged over three lines ``strip_mm`` apart sideways
and smoothed over 1.5 mm. The border is the steepest fall of r within ``search_mm`` of the
predicted point; ``lip`` is the highest r within ``side_mm`` inside it, ``skin`` the lowest
within ``side_mm`` outside it; it counts when (lip − skin) / skin is at least
``min_contrast`` and the fall lies inside the stretch of the line that is on the scan. The
point returned is where r crosses the middle of lip and skin at that fall.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from facepipe.geom.surface import SurfaceQuery
from facepipe.geom.surface_lines import (inconsistent, line_profiles, march, on_scan_stretch,
                                            onto_surface)

UPPER_LIP = ("49", "50", "52", "53")   # outer border of the upper lip (51 is canonical)
LOWER_LIP = ("55", "56", "58", "59")   # outer border of the lower lip (57 is canonical)


@dataclass
class LipParams:
    """window_mm: the sampled heights (mm) along the outward direction around the predicted
    point; search_mm: the border (steepest fall of redness) is looked for within +-this of it;
    side_mm: how far inside / outside the border the lip and skin levels are taken;
    strip_mm: lateral offset of the two side lines averaged with the centre one;
    min_contrast: the least relative redness step (lip − skin) / skin; max_surface_mm: a
    sample farther than this from the scan surface is not used; consistency_mm: a found
    point whose shift along its line differs more than this from the median of the other
    points found on the same lip is dropped (with it a lone point)."""

    window_mm: tuple[float, float] = (-10.0, 10.0)
    search_mm: float = 4.0
    side_mm: float = 4.0
    strip_mm: float = 1.0
    min_contrast: float = 0.06
    max_surface_mm: float = 3.0
    consistency_mm: float = 3.0


def redness(colors: np.ndarray) -> np.ndarray:
    """Per-vertex redness (N,) R / (R + G + B) in [0, 1] (colours (N,>=3), any scale; 1/3 where
    a vertex is black)."""
    c = np.asarray(colors, np.float64)[:, :3]
    s = c.sum(1)
    return np.where(s > 1e-9, c[:, 0] / np.maximum(s, 1e-9), 1.0 / 3.0)


def _border(prof: np.ndarray, ok: np.ndarray, h: np.ndarray, lp: LipParams) -> tuple[float, float] | None:
    """The lip border on one profile: (height h (mm) of the mid crossing, contrast), or None.
    prof (H,) redness, ok (H,) on the scan, h (H,) heights (mm, 0.5 mm steps, outward)."""
    stretch = on_scan_stretch(ok, int(np.argmin(np.abs(h))))
    if stretch is None:
        return None
    lo, hi = stretch
    p = np.convolve(np.pad(prof[lo:hi + 1], 1, mode="edge"), np.ones(3) / 3, mode="valid")   # 1.5 mm box
    hh = h[lo:hi + 1]
    side = int(round(lp.side_mm / 0.5))
    slope = np.gradient(p)
    cand = np.flatnonzero((np.abs(hh) <= lp.search_mm) & (np.arange(len(p)) >= 1) & (np.arange(len(p)) < len(p) - 1))
    if len(cand) == 0:
        return None
    m = int(cand[np.argmin(slope[cand])])
    if slope[m] >= 0 or m - side < 0 or m + side >= len(p):
        return None                                    # no fall, or the line leaves the scan within side_mm
    lip, skin = float(p[m - side:m + 1].max()), float(p[m:m + side + 1].min())
    c = (lip - skin) / max(skin, 1e-6)
    if c < lp.min_contrast:
        return None
    mid = 0.5 * (lip + skin)
    # the crossing nearest the fall: walk out from m to where p passes mid
    j = m
    if p[m] > mid:
        while j < len(p) - 1 and p[j] > mid:
            j += 1
    else:
        while j > 0 and p[j - 1] <= mid:
            j -= 1
    a, b = p[j - 1], p[j]
    t = 0.0 if a == b else (a - mid) / (a - b)
    return float(hh[j - 1] + np.clip(t, 0.0, 1.0) * 0.5), c


def detect_lips(query: SurfaceQuery, red: np.ndarray, predicted: np.ndarray, outward: np.ndarray,
                lateral: np.ndarray, params: LipParams | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The lip border near ``predicted`` (K,3) mm on the scan (``query`` on its vertices and
    faces, per-vertex redness ``red`` (N,)), walking along ``outward`` (3,) unit (away from the
    mouth: the face's up axis for upper-lip points, its negative for lower-lip ones);
    ``lateral`` (3,) the face's sideways axis. Returns (points (K,3) mm on the scan surface,
    NaN where no border was found; contrast (K,), 0 where none). All points of one call are
    taken as one lip for the consistency test."""
    lp = params or LipParams()
    outward = np.asarray(outward, np.float64) / np.linalg.norm(outward)
    lateral = np.asarray(lateral, np.float64) / np.linalg.norm(lateral)
    h = np.arange(lp.window_mm[0], lp.window_mm[1] + 1e-9, 0.5)
    offs = np.array([-lp.strip_mm, 0.0, lp.strip_mm])
    K = len(predicted)
    out = np.full((K, 3), np.nan)
    contrast = np.zeros(K)
    shift = np.full(K, np.nan)
    lines, ok = march(query, np.asarray(predicted, np.float64), outward, lateral, h, offs, lp.max_surface_mm)
    profiles, n = line_profiles(query, red, lines, ok)
    for k in range(K):
        found = _border(profiles[k], n[k] > 0, h, lp)
        if found is None:
            continue
        hb, contrast[k] = found
        line = lines[k, :, 1]
        out[k] = np.array([np.interp(hb, h, line[:, a]) for a in range(3)])
        shift[k] = hb
    # a lip moves as one piece: a point whose shift along its line differs by more than
    # consistency_mm from the median of the others found on the lip is dropped
    drop = inconsistent(shift, lp.consistency_mm)
    out[drop] = np.nan
    contrast[drop] = 0.0
    return onto_surface(query, out), contrast
