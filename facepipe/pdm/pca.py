"""Principal component point distribution model by SVD (paper §3.1 step 2, §3.2).

``x = x̄ + Φ b`` with x the flattened shape (D = 3N values, vertex-major: x0,y0,z0,x1,…,
the statismo order), Φ (D,K) with orthonormal columns (ΦᵀΦ = I), b (K,) in mm along each
mode and variances λ (K,) mm² (the eigenvalues of the sample covariance, divisor S−1). The
modes come from the SVD of the centred data matrix, never from a D×D covariance.

Also here: fitting b to a (partly observed) shape, and the three standard measures of a
shape model (Davies et al.; Styner et al. 2003): compactness (cumulative variance),
generalisation (leave-one-out reconstruction error) and specificity (distance of random
model samples to the nearest training shape).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from facepipe.errors import InputError


@dataclass
class PCAModel:
    """mean (D,); basis (D,K) orthonormal columns; variance (K,) eigenvalues, descending;
    total_variance: the sum of all eigenvalues of the training data (for fractions);
    n_samples: training shapes. Units: whatever the data's (mm for shapes, [0,1] for colours)."""

    mean: np.ndarray
    basis: np.ndarray
    variance: np.ndarray
    total_variance: float
    n_samples: int

    @classmethod
    def empty(cls, dim: int) -> "PCAModel":
        """A model of ``dim`` values with no modes (mean 0): e.g. no expression scans."""
        return cls(np.zeros(dim), np.zeros((dim, 0)), np.zeros(0), 0.0, 0)

    @property
    def n_modes(self) -> int:
        return self.basis.shape[1]

    @property
    def dim(self) -> int:
        return self.mean.shape[0]

    def cumulative_fraction(self) -> np.ndarray:
        """(K,) fraction of the training data's total variance carried by the first k modes."""
        if self.total_variance <= 0:
            return np.ones(self.n_modes)
        return np.cumsum(self.variance) / self.total_variance

    def reconstruct(self, b: np.ndarray) -> np.ndarray:
        """``x̄ + Φ b``: b (K',) or (M,K') with K' ≤ K leading modes → (D,) or (M,D)."""
        b = np.asarray(b, np.float64)
        k = b.shape[-1]
        return self.mean + b @ self.basis[:, :k].T

    def project(self, x: np.ndarray, k: int | None = None) -> np.ndarray:
        """``b = Φᵀ (x − x̄)`` over the first k modes (all: None); x (D,) or (M,D)."""
        k = self.n_modes if k is None else k
        return (np.asarray(x, np.float64) - self.mean) @ self.basis[:, :k]

    def truncated(self, k: int) -> "PCAModel":
        """The model with its first k modes."""
        return PCAModel(self.mean, self.basis[:, :k], self.variance[:k], self.total_variance, self.n_samples)

    def fit(self, x: np.ndarray, weights: np.ndarray | None = None, prior: float = 0.0,
            k: int | None = None) -> np.ndarray:
        """Coefficients b (k,) of the shape x (D,) observed where ``weights`` (D,) > 0.

        Minimises ``Σ_d w_d (x̄ + Φb − x)_d² + prior · Σ_j b_j² / λ_j``: with ``prior = 0`` and
        all weights 1 this is the paper's ``b = (ΦᵀΦ)⁻¹Φᵀ(x − x̄)``; with weights it is the same
        over the observed coordinates only; ``prior`` > 0 (mm², the noise variance of one
        coordinate) is a Tikhonov (Gaussian) prior that keeps b plausible when few coordinates
        are seen. Unobserved coordinates may hold anything (NaN too).
        """
        k = self.n_modes if k is None else min(k, self.n_modes)
        x = np.asarray(x, np.float64)
        if x.shape != (self.dim,):
            raise InputError(None, f"shape vector must be ({self.dim},), got {x.shape}", "PCAModel.fit")
        w = np.ones(self.dim) if weights is None else np.asarray(weights, np.float64)
        if k == 0:
            return np.zeros(0)
        P = self.basis[:, :k]
        obs = w > 0
        r = np.where(obs, x - self.mean, 0.0)
        A = (P * w[:, None]).T @ P
        if prior > 0:
            A = A + np.diag(prior / np.maximum(self.variance[:k], 1e-12))
        rhs = P.T @ (w * r)
        return np.linalg.lstsq(A, rhs, rcond=None)[0]


def n_modes_for_fraction(variance: np.ndarray, total: float, fraction: float, max_modes: int | None = None) -> int:
    """Smallest k whose first k variances carry at least ``fraction`` of ``total`` (≥ 1 when any)."""
    if not 0 < fraction <= 1:
        raise InputError(None, f"variance fraction must be in (0, 1], got {fraction}", "pca")
    if len(variance) == 0 or total <= 0:
        return 0
    cum = np.cumsum(variance) / total
    k = int(np.searchsorted(cum, fraction - 1e-12) + 1)
    k = min(k, len(variance))
    return k if max_modes is None else min(k, max_modes)


def fit_pca(data: np.ndarray, fraction: float = 1.0, max_modes: int | None = None,
            where: str = "pca") -> PCAModel:
    """PCA of ``data`` (S,D) by SVD of the centred matrix; keep modes by variance ``fraction``.

    Modes with (numerically) zero variance are never kept, so at most S−1. Each mode's sign
    is fixed so its largest-magnitude component is positive (deterministic output).
    InputError for fewer than 2 samples or non-finite values.
    """
    X = np.asarray(data, np.float64)
    if X.ndim != 2:
        raise InputError(None, f"expected a data matrix (S,D), got {X.shape}", where)
    if X.shape[0] < 2:
        raise InputError(None, f"PCA needs at least 2 samples, got {X.shape[0]}", where)
    if not np.isfinite(X).all():
        raise InputError(None, "non-finite values in the data", where)
    S = X.shape[0]
    mean = X.mean(0)
    sv, Vt = thin_svd(X - mean)
    basis, var, total = kept_modes(sv ** 2 / (S - 1), Vt, fraction, max_modes)
    return PCAModel(mean, basis, var, total, S)


def kept_modes(var: np.ndarray, Vt: np.ndarray, fraction: float = 1.0,
               max_modes: int | None = None) -> tuple[np.ndarray, np.ndarray, float]:
    """The modes a PCA keeps from per-mode variances ``var`` (r,) (mm² for shapes) and right
    singular vectors ``Vt`` (r,D): (basis (D,k), variance (k,), total variance = var's sum).

    Modes with (numerically) zero variance (≤ 1e-12 of the total) are dropped, then the first
    k by :func:`n_modes_for_fraction` are kept; each mode's sign is fixed so its
    largest-magnitude component is positive (deterministic output).
    """
    total = float(var.sum())
    keep = var > max(total, 1e-300) * 1e-12
    var, Vt = var[keep], Vt[keep]
    k = n_modes_for_fraction(var, total, fraction, max_modes)
    basis = Vt[:k].T.copy()
    idx = np.abs(basis).argmax(0)
    sign = np.sign(basis[idx, np.arange(k)])
    basis *= np.where(sign == 0, 1.0, sign)
    return basis, var[:k].copy(), total


def thin_svd(Xc: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Singular values (r,) and right singular vectors (r,D) of an (S,D) matrix.

    For S ≪ D (shapes: a few dozen samples of thousands of coordinates) through the S×S Gram
    matrix ``Xc Xcᵀ = U Σ² Uᵀ``, ``V = Xcᵀ U Σ⁻¹`` (same result, far cheaper than LAPACK's SVD
    of the wide matrix); otherwise NumPy's SVD.
    """
    S, D = Xc.shape
    if D <= 4 * S:
        _, sv, Vt = np.linalg.svd(Xc, full_matrices=False)
        return sv, Vt
    w, U = np.linalg.eigh(Xc @ Xc.T)
    order = np.argsort(w)[::-1]
    w, U = np.clip(w[order], 0, None), U[:, order]
    sv = np.sqrt(w)
    keep = sv > max(sv[0] if len(sv) else 0.0, 1e-300) * 1e-9
    Vt = (U[:, keep].T @ Xc) / sv[keep, None]
    return sv[keep], Vt


def generalisation(data: np.ndarray, ks: list[int] | None = None, n_points: int | None = None) -> dict[int, float]:
    """Leave-one-out generalisation: mean per-point distance (data units) of each held-out
    sample (S,D) to its reconstruction by the first k modes of the PCA of the others.

    ``n_points``: points per sample (D = 3·n_points for shapes) — the error is the mean
    Euclidean distance per point; None: RMS per coordinate. ks: mode counts (default 1..S−2
    and 'all' = S−1 of the others' model, capped by available modes). Returns {k: error}.
    """
    X = np.asarray(data, np.float64)
    S = X.shape[0]
    if S < 3:
        raise InputError(None, f"leave-one-out needs at least 3 samples, got {S}", "generalisation")
    ks = list(range(0, S - 1)) if ks is None else ks
    err = {k: [] for k in ks}
    for i in range(S):
        m = fit_pca(np.delete(X, i, 0))
        for k in ks:
            kk = min(k, m.n_modes)
            rec = m.reconstruct(m.project(X[i], kk))
            err[k].append(_distance(rec, X[i], n_points))
    return {k: float(np.mean(v)) for k, v in err.items()}


def specificity(model: PCAModel, training: np.ndarray, ks: list[int], n_samples: int = 200, seed: int = 0,
                n_points: int | None = None) -> dict[int, float]:
    """Mean distance from ``n_samples`` random shapes of the first k modes (b_j ~ N(0, λ_j))
    to the nearest of the ``training`` shapes (S,D). Distance as in :func:`generalisation`."""
    rng = np.random.default_rng(seed)
    T = np.asarray(training, np.float64)
    out = {}
    for k in ks:
        kk = min(k, model.n_modes)
        b = rng.standard_normal((n_samples, kk)) * np.sqrt(model.variance[:kk])
        Y = model.reconstruct(b) if kk else np.repeat(model.mean[None], n_samples, 0)
        d = np.array([[_distance(y, t, n_points) for t in T] for y in Y])
        out[k] = float(d.min(1).mean())
    return out


def _distance(a: np.ndarray, b: np.ndarray, n_points: int | None) -> float:
    if n_points:
        return float(np.linalg.norm((a - b).reshape(n_points, -1), axis=1).mean())
    return float(np.sqrt(((a - b) ** 2).mean()))


def principal_angles(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """Principal angles (radians, ascending) between the column spaces of A (D,p) and B (D,q)."""
    Qa, _ = np.linalg.qr(np.asarray(A, np.float64))
    Qb, _ = np.linalg.qr(np.asarray(B, np.float64))
    s = np.linalg.svd(Qa.T @ Qb, compute_uv=False)
    return np.arccos(np.clip(s, -1.0, 1.0))
