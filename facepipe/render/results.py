"""What the renderer returns: plain NumPy containers, no OpenCL.

Shared by the OpenCL renderer (``facepipe.render.renderer``) and its NumPy reference
(``facepipe.render.reference``), so the reference and code that only reads results
need not import the OpenCL renderer.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class DepthIds:
    """Visibility buffer: depth (H,W) float32 camera z in mm (inf where empty), tri_id (H,W)
    int32 (-1 where empty), bary (H,W,3) float32 perspective-correct barycentrics."""

    depth: np.ndarray
    tri_id: np.ndarray
    bary: np.ndarray


@dataclass
class RenderResult:
    """image (H,W,C) float32 (0 on background), mask (H,W) bool face pixels, tri_id (H,W)
    int32, depth (H,W) float32 mm, lit (H,W) int32 (1 lit, 0 self-shadowed, -1 empty)."""

    image: np.ndarray
    mask: np.ndarray
    tri_id: np.ndarray
    depth: np.ndarray
    lit: np.ndarray


class NormalEquations(tuple):
    """``(JtJ (P,P) float64, Jtr (P,) float64, J (H,W,C,P) float32 or None)``; also ``rtr``
    (sum of squared residuals over the rows), ``rows`` (pixels x channels used), ``used``
    (H,W) bool, the pixels the rows come from (face pixels inside the mask), and
    ``residual`` (H,W,C) float32 r = image - target on the used pixels (0 elsewhere; None
    unless the full Jacobian was asked for)."""

    def __new__(cls, JtJ, Jtr, J, rtr, rows, used, residual=None):
        obj = super().__new__(cls, (JtJ, Jtr, J))
        obj.rtr, obj.rows, obj.used, obj.residual = rtr, rows, used, residual
        return obj
