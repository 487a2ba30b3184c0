"""Generalised Procrustes alignment of shapes in correspondence (paper §3.1, step 2).

Shapes are (S, N, 3) arrays in mm, all in the prototype's topology (vertex ``i`` of every
shape is the same anatomical point). Every shape is aligned to the running mean by a
weighted least-squares rigid motion (rotation + translation, Kabsch/Umeyama), the mean is
recomputed, and this repeats until the mean stops moving.

**Scale is not removed by default** (``scale=False``). The scans are metric (mm, from a
calibrated scanner), so a face's size is part of its identity and the identity model must
keep it; the expression model is a model of mm offsets, and removing scale per expression
scan would turn an open jaw (a longer face) into a uniformly shrunk neutral. With
``scale=True`` the alignment is a similarity and the mean's centroid size is held at that
of the first shape (the usual GPA normalisation), for data in arbitrary units.

Weights (S, N) in [0, 1] exclude vertices the registration flagged (weight 0) from every
fit. ``robust=True`` re-weights each vertex by a Tukey biweight of its residual after
alignment, so the parts that move with expression (jaw, lips) do not pull the rigid part
(forehead, nose bridge) off; this is what aligns an expression scan to its neutral.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from facepipe.errors import InputError
from facepipe.geom.align import similarity


@dataclass
class Similarity:
    """``x' = s · R @ x + t``: s scalar, R (3,3) rotation (det +1), t (3,) mm."""

    s: float
    R: np.ndarray
    t: np.ndarray

    def apply(self, x: np.ndarray) -> np.ndarray:
        """Transform points (..., 3)."""
        return self.s * x @ self.R.T + self.t

    def inverse(self) -> "Similarity":
        Ri = self.R.T
        return Similarity(1.0 / self.s, Ri, -(Ri @ self.t) / self.s)


def fit_similarity(src: np.ndarray, dst: np.ndarray, weights: np.ndarray | None = None,
                   scale: bool = False) -> Similarity:
    """Weighted least-squares ``dst ≈ s·R·src + t`` (Umeyama, ``facepipe.geom.align.similarity``; ``scale=False``: s = 1).

    src, dst (N,3) mm; weights (N,) ≥ 0 (None: all 1). At least 3 non-collinear points with
    positive weight are needed; otherwise an InputError.
    """
    src = np.asarray(src, np.float64)
    dst = np.asarray(dst, np.float64)
    w = np.ones(len(src)) if weights is None else np.asarray(weights, np.float64)
    if src.shape != dst.shape or src.ndim != 2 or src.shape[1] != 3 or w.shape != (len(src),):
        raise InputError(None, f"shapes disagree: src {src.shape}, dst {dst.shape}, weights {w.shape}",
                         "fit_similarity")
    if (w > 0).sum() < 3 or not np.isfinite(w).all() or (w < 0).any():
        raise InputError(None, f"needs at least 3 points with positive finite weight, got {(w > 0).sum()}",
                         "fit_similarity")
    if scale and (w[:, None] * (src - (w[:, None] * src).sum(0) / w.sum()) ** 2).sum() <= 0:
        raise InputError(None, "source points coincide: scale undefined", "fit_similarity")
    s, R, t = similarity(src, dst, w, scale)
    return Similarity(float(s), R, t)


def _tukey(r: np.ndarray, c: float) -> np.ndarray:
    """Tukey biweight of residual norms r (N,) with cut-off c (mm)."""
    u = np.clip(r / c, 0, 1)
    return (1 - u ** 2) ** 2


def robust_similarity(src: np.ndarray, dst: np.ndarray, weights: np.ndarray | None = None,
                      scale: bool = False, iterations: int = 8, c_factor: float = 4.685) -> tuple[Similarity, np.ndarray]:
    """Iteratively re-weighted :func:`fit_similarity` with Tukey biweights of the residuals.

    The cut-off is ``c_factor`` × 1.4826 × the weighted median residual (a MAD scale), at least
    1 mm. Returns (transform, final weights (N,) = prior weights × biweights).
    """
    w0 = np.ones(len(src)) if weights is None else np.asarray(weights, np.float64)
    w = w0.copy()
    T = fit_similarity(src, dst, w, scale)
    for _ in range(iterations):
        r = np.linalg.norm(T.apply(src) - dst, axis=1)
        med = np.median(r[w0 > 0])
        c = max(c_factor * 1.4826 * med, 1.0)
        w_new = w0 * _tukey(r, c)
        if (w_new > 0).sum() < 3:
            break
        w = w_new
        T = fit_similarity(src, dst, w, scale)
    return T, w


@dataclass
class GPAResult:
    """aligned (S,N,3) mm: each shape moved into the mean's frame; mean (N,3) mm;
    transforms: per shape the Similarity taking the original shape to ``aligned``;
    iterations: alignment rounds used; weights (S,N): the weights of the final fits."""

    aligned: np.ndarray
    mean: np.ndarray
    transforms: list[Similarity]
    iterations: int
    weights: np.ndarray


def check_shapes(shapes: np.ndarray, where: str = "shapes", n_vertices: int | None = None) -> np.ndarray:
    """(S,N,3) float64 shapes; InputError for another layout, another vertex count or NaN/inf."""
    X = np.asarray(shapes, np.float64)
    if X.ndim != 3 or X.shape[2] != 3:
        raise InputError(None, f"expected shapes (S,N,3), got {X.shape}", where)
    if n_vertices is not None and X.shape[1] != n_vertices:
        raise InputError(None, f"expected {n_vertices} vertices, got {X.shape[1]}", where)
    if not np.isfinite(X).all():
        bad = np.unique(np.nonzero(~np.isfinite(X))[0])
        raise InputError(None, f"non-finite coordinates in shape(s) {bad.tolist()}", where)
    return X


def generalized_procrustes(shapes: np.ndarray, weights: np.ndarray | None = None, scale: bool = False,
                           robust: bool = False, reference: np.ndarray | None = None, tol: float = 1e-4,
                           max_iter: int = 50) -> GPAResult:
    """Generalised Procrustes analysis (Gower 1975) of ``shapes`` (S,N,3) mm.

    weights (S,N) ≥ 0 (None: all 1): per-vertex weights of each shape in its fits (0 = the
    vertex is missing in that shape). The mean is the weighted per-vertex mean of the aligned
    shapes (a vertex missing everywhere takes the unweighted mean). The frame of the result is
    that of ``reference`` (N,3) when given, else the first shape's (the mean is aligned back
    onto it every round, so the result does not drift). Iterates until the mean moves less
    than ``tol`` mm RMS. ``scale``/``robust``: see the module docstring.
    """
    X = check_shapes(shapes)
    S, N, _ = X.shape
    if S < 1:
        raise InputError(None, "no shapes to align", "generalized_procrustes")
    W = np.ones((S, N)) if weights is None else np.asarray(weights, np.float64)
    if W.shape != (S, N):
        raise InputError(None, f"weights must be {(S, N)}, got {W.shape}", "generalized_procrustes")
    ref = X[0] if reference is None else check_shapes(reference[None], "reference", N)[0]
    mean = ref.copy()
    size0 = np.sqrt(((ref - ref.mean(0)) ** 2).sum())
    transforms = [Similarity(1.0, np.eye(3), np.zeros(3))] * S
    used = W.copy()
    aligned = X.copy()

    def fit_all(target):
        """Fit every shape onto ``target`` (N,3): fills transforms, aligned and (robust) used."""
        for k in range(S):
            if robust:
                T, used[k] = robust_similarity(X[k], target, W[k], scale)
            else:
                T = fit_similarity(X[k], target, W[k], scale)
            transforms[k] = T
            aligned[k] = T.apply(X[k])

    it = 0
    for it in range(1, max_iter + 1):
        fit_all(mean)
        wsum = W.sum(0)
        new = np.where(wsum[:, None] > 0, (W[:, :, None] * aligned).sum(0) / np.maximum(wsum, 1e-12)[:, None],
                       aligned.mean(0))
        # hold the mean in the reference frame (and at the reference's size when scaling)
        back = fit_similarity(new, ref, None, scale)
        new = back.apply(new)
        if scale:
            c = new.mean(0)
            new = c + (new - c) * size0 / np.sqrt(((new - c) ** 2).sum())
        moved = np.sqrt(((new - mean) ** 2).sum(1).mean())
        mean = new
        if moved < tol:
            break
    fit_all(mean)   # final fits onto the converged mean
    return GPAResult(aligned, mean, transforms, it, used)
