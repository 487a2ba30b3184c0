"""Bilinear image lookup.

Pixel coordinates ``xy`` (..., 2) are (x, y) = (column, row) in pixels with the centre of
pixel (row i, col j) at (j, i) — NumPy indexing, origin at the top-left pixel's centre.
Texture coordinates ``uv`` in [0,1] (OBJ convention, v up) map to pixel coordinates by
:func:`uv_to_xy`: ``x = u·W − 0.5``, ``y = (1 − v)·H − 0.5`` (texel centres at
``(j + 0.5)/W``).
"""

from __future__ import annotations

import numpy as np


def uv_to_xy(uv: np.ndarray, height: int, width: int) -> np.ndarray:
    """Texture coordinates (..., 2) in [0,1], v up -> pixel coordinates (..., 2) of an
    image with ``height`` rows and ``width`` columns (see the module doc)."""
    uv = np.asarray(uv)
    return np.stack([uv[..., 0] * width - 0.5, (1.0 - uv[..., 1]) * height - 0.5], axis=-1)


def bilinear(image: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """Bilinear value of ``image`` (H,W) or (H,W,C) at pixel coordinates ``xy`` (..., 2),
    clamped to the edge (points outside take the nearest edge value): (...) or (..., C).

    The image must be at least 2×2. Weights are applied as
    ``(I00 (1-fx) + I01 fx)(1-fy) + (I10 (1-fx) + I11 fx) fy``.
    """
    img = np.asarray(image)
    H, W = img.shape[:2]
    if H < 2 or W < 2:
        raise ValueError(f"bilinear lookup needs an image of at least 2x2 pixels, got {W}x{H}")
    xy = np.asarray(xy)
    lead = xy.shape[:-1]
    xy = xy.reshape(-1, 2)
    x = np.clip(xy[:, 0], 0, W - 1)
    y = np.clip(xy[:, 1], 0, H - 1)
    x0, y0 = np.minimum(x.astype(np.int64), W - 2), np.minimum(y.astype(np.int64), H - 2)
    fx, fy = x - x0, y - y0
    if img.ndim == 3:
        fx, fy = fx[:, None], fy[:, None]
    out = ((img[y0, x0] * (1 - fx) + img[y0, x0 + 1] * fx) * (1 - fy)
           + (img[y0 + 1, x0] * (1 - fx) + img[y0 + 1, x0 + 1] * fx) * fy)
    return out.reshape(lead + img.shape[2:])


def bilinear_uv(image: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Bilinear value of a texture ``image`` (H,W[,C]) at texture coordinates ``uv``
    (..., 2) in [0,1], v up (clamped to the edge): ``bilinear(image, uv_to_xy(uv, H, W))``."""
    H, W = np.shape(image)[:2]
    return bilinear(image, uv_to_xy(uv, H, W))
