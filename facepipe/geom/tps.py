"""Thin-plate-spline warps in any space of dimension D (R³ and the registration's geodesic
embeddings): the registration's landmark warp (paper §3.1, step 1: "a thin plate spline warp
[9] to the prototype to align all landmarks") and the cleanup's face-region fit use them."""

from __future__ import annotations

import numpy as np
from scipy.interpolate import RBFInterpolator


class DegenerateLandmarks(ValueError):
    """The landmark configuration cannot define a warp (too few, repeated or collinear)."""


def check_landmarks(points: np.ndarray, min_spread: float, what: str) -> None:
    """Raise :class:`DegenerateLandmarks` unless ``points`` (K,D) are ≥ 4, distinct and not
    collinear/coplanar-degenerate: the second singular value of the centred points must
    exceed ``min_spread`` (same units as the points)."""
    P = np.asarray(points, np.float64)
    if len(P) < 4:
        raise DegenerateLandmarks(f"{what}: {len(P)} landmarks, a thin-plate spline needs at least 4")
    d = np.linalg.norm(P[:, None] - P[None], axis=2) + np.eye(len(P)) * 1e9
    i, j = np.unravel_index(np.argmin(d), d.shape)
    if d[i, j] < 1e-6 * max(1.0, float(np.abs(P).max())):
        raise DegenerateLandmarks(f"{what}: landmarks {i} and {j} coincide")
    s = np.linalg.svd(P - P.mean(0), compute_uv=False)
    if len(s) < 2 or s[1] < min_spread:
        raise DegenerateLandmarks(f"{what}: landmarks are (nearly) collinear "
                                  f"(second singular value {s[1] if len(s) > 1 else 0:.3g})")


def tps_warp(src: np.ndarray, dst: np.ndarray, smoothing: float = 0.0) -> RBFInterpolator:
    """A warp f with f(src) ≈ dst: src, dst (K,D); ``smoothing`` ≥ 0 is SciPy's regulariser
    (0 interpolates exactly; larger values trade landmark fit for a smoother warp, in the
    squared units of the points times the kernel's). Returns the callable (Q,D) → (Q,D)."""
    return RBFInterpolator(np.asarray(src, np.float64), np.asarray(dst, np.float64),
                           kernel="thin_plate_spline", smoothing=float(smoothing), degree=1)
