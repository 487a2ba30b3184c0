"""Similarity alignment of corresponding point sets (Umeyama 1991).

``src``, ``dst`` (K,D) corresponding points (D = 2 or 3, any length unit); a similarity
maps ``x -> s * R @ x + t`` with scale s > 0, rotation R (D,D) (det +1, no reflection)
and translation t (D,).
"""

from __future__ import annotations

import numpy as np


def similarity(src: np.ndarray, dst: np.ndarray, weights: np.ndarray | None = None,
               scale: bool = True) -> tuple[float, np.ndarray, np.ndarray]:
    """Least-squares similarity ``dst ≈ s·R·src + t`` (Umeyama): returns (s, R (D,D), t (D,)).

    weights (K,) >= 0, not all 0: minimise ``Σ w_k |s R src_k + t - dst_k|²`` (None: all 1).
    scale=False: a rigid motion (s = 1). Needs at least D points not all on one line
    (D = 3) for R to be unique; with fewer the returned R is one of the minimisers.
    """
    src = np.asarray(src, dtype=np.float64)
    dst = np.asarray(dst, dtype=np.float64)
    if src.shape != dst.shape or src.ndim != 2:
        raise ValueError(f"src and dst must be (K,D) of the same shape, got {src.shape} and {dst.shape}")
    d = src.shape[1]
    if weights is None:
        ms, md = src.mean(0), dst.mean(0)
        a, b = src - ms, dst - md
        cov, var = b.T @ a, (a ** 2).sum()
    else:
        w = np.asarray(weights, dtype=np.float64).reshape(-1)
        if w.shape != (len(src),) or (w < 0).any() or w.sum() <= 0:
            raise ValueError(f"weights must be ({len(src)},), >= 0 and not all 0")
        w = w / w.sum()
        ms, md = w @ src, w @ dst
        a, b = src - ms, dst - md
        cov, var = b.T @ (a * w[:, None]), (w[:, None] * a ** 2).sum()
    U, S, Vt = np.linalg.svd(cov)
    D = np.diag([1.0] * (d - 1) + [float(np.sign(np.linalg.det(U @ Vt)) or 1.0)])
    R = U @ D @ Vt
    s = float((S * np.diag(D)).sum() / var) if scale else 1.0
    return s, R, md - s * R @ ms


def apply_similarity(points: np.ndarray, s: float, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """``s·R·x + t`` for every row x of ``points`` (K,D)."""
    return np.asarray(points) @ (s * np.asarray(R)).T + t
