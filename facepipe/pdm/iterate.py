"""The iterated point distribution model (paper §3.1, steps 2–3).

Input: every scan registered onto the prototype (same N vertices, in the scan's frame, mm),
with a per-vertex mask of the vertices the registration trusts (``observed``: a scan
surface under them and the candidates agreed) and a per-scan registration quality.

0. **Trust**: a registered vertex counts as observed only when the registration did not
   flag it *and* :func:`placement_trusted` accepts it: not within ``rim_mm`` of the scan's
   rim and its triangles not squeezed below ``min_area_ratio`` of the prototype's (a part
   of the prototype with no scan under it is dragged onto the scan's border and piles up
   there; measured on the sample: such placements are 12–17 mm wrong against 2.5–3 mm for
   the rest, and the registration leaves most of them unflagged). Every untrusted vertex
   then starts from the **prototype** (rigidly fitted to the trusted vertices), bent by the
   harmonic extension of the trusted vertices' residual, not from where the registration
   put it — so parts that no scan sees (under the chin, behind the jaw) inherit the
   prototype's face shape instead of the registrations' common drag.
A. **Appearance** (``photometric``, with the scans' colours; the first
   ``photo_iterations`` iterations): before the PCA, every scan's trusted placements of the
   data term x₀ slide along its surface so that its lighting-normalised colours match the
   group's median texture at each vertex (:mod:`facepipe.pdm.photometric`: block matching
   of the vertex's 1-ring patch on a tangent-plane grid, confidence-weighted smoothing over
   the prototype, anchored at the registration's placement; the group's mean displacement
   per vertex is removed, since colours only compare the scans with each other). The
   shape PDM cannot see tangential sliding (slid shapes are still faces and its modes
   learn the sliding); the texture can.
1. **Crude PDM** from the ``subset_fraction`` of scans whose registration is best (lowest
   quality score): generalised Procrustes (rigid, :mod:`facepipe.pdm.procrustes`), then PCA
   (:mod:`facepipe.pdm.pca`) keeping ``variance_fraction`` of the variance. Vertices a
   member does not observe are filled by EM: fit b on the observed ones, take the model's
   value, refit the PCA (``em_rounds`` times).
2. **Fit** the model to every scan (``leave_one_out``: a member of the model is fitted by
   the PCA of the other members, so a scan's fill is predicted, not copied from itself;
   with more than ``leave_out_folds`` members they are dealt round-robin into that many
   folds and each fold is fitted by the PCA of the others, so an iteration costs at most
   that many PCAs instead of one per member):
   rigid pose on the observed vertices (Kabsch), then
   ``b = (ΦᵀΦ)⁻¹Φᵀ(x − x̄)`` over the observed coordinates, optionally with a Tikhonov prior
   ``prior`` (mm²) on b/√λ; pose and b alternate ``fit_rounds`` times (``robust`` > 0:
   Tukey re-weighting of the vertices by their distance to the fit).
3. **Re-register** each scan by closest surface points starting from the model, with the
   PDM constraining the result (:func:`_reregister`). The data term is always the
   **registration's own placement** x₀ (after step 0), never the previous iteration's
   result, so iterations do not compound: the target of a trusted vertex is
   ``(c·x₀ + μ_s·m)/(c + μ_s)`` — x₀ weighted by the registration's per-vertex confidence
   c ∈ [0, 1] (the record's ``confidence``; 1 where it has none; ``replace_outliers``:
   also times the robust fit's weight) against the fitted model shape m weighted by
   ``μ_s = model_weight × median(members' fit RMS²) / this scan's fit RMS²`` (inverse
   variance: a scan the PDM explains worse than its members is pulled less; in the crude
   PDM's iteration the scans outside it are fitted and filled but not pulled: μ_s = 0) —
   snapped along the normal of its closest scan triangle
   (``t + n nᵀ(p − t)``), kept when within ``max_distance_mm`` of the surface, off the
   rim, trusted by :func:`placement_trusted` and (``keep_flags``) trusted in step 0: a
   vertex step 0 did not trust stays filled (measured: placing those from the model
   made them worse). The rest are **filled from the model**: m plus the harmonic
   extension (over the prototype mesh) of the residual between the placed vertices and
   m, so the fill meets the scan without a step; ``fill_shrinkage`` pulls that fill
   towards step 0's prototype fill by a per-vertex Wiener gain (:func:`_shrunk_fill`).
   With a reference, the PCA's missing vertices start from step 0's fill every iteration
   (EM), so a model fill is never learned back as data. Each iteration is a function of
   (x₀, the PDM of the previous placements) only: a fixed-point iteration, not a drift
   towards the model. After convergence the placements may still move by a few µm–0.02 mm
   between iterations (a fixed-point iteration, not a descent).
4. Repeat 1–3 with the PDM of all scans until the mean vertex change between two
   iterations is below ``tol_mm``. A scan whose trusted vertices stay further than
   ``poor_rms_mm`` (RMS) from their fit by the final PDM of all scans is flagged as poorly
   registered and left out of the model (reported, not silently dropped).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import igl
import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from scipy.spatial import cKDTree

from facepipe.errors import InputError
from facepipe.geom.topology import graph_laplacian
from facepipe.geom.triangles import face_areas, face_normals
from facepipe.pdm.pca import PCAModel, fit_pca
from facepipe.pdm.photometric import ColourScan, patch_operator, photometric_step, reference_colours
from facepipe.pdm.procrustes import check_shapes, fit_similarity, generalized_procrustes

RIM_STEP_MM = 0.25


@dataclass
class PDMParams:
    """See the module docstring. Lengths in mm, ``prior`` in mm²."""

    subset_fraction: float = 0.5
    variance_fraction: float = 0.98
    prior: float = 0.0
    model_weight: float = 1.0
    max_distance_mm: float = 4.0
    tol_mm: float = 0.05
    max_iterations: int = 10
    poor_rms_mm: float = 3.0
    em_rounds: int = 3
    fit_rounds: int = 3
    leave_one_out: bool = True
    leave_out_folds: int = 64
    robust: float = 0.0
    rim_mm: float = 1.0
    min_area_ratio: float = 0.3
    keep_flags: bool = True
    replace_outliers: bool = False
    fill_shrinkage: bool = True
    photometric: bool = True
    photo_radius_mm: float = 2.0
    photo_grid_mm: float = 1.0
    photo_smooth: float = 3.0
    photo_anchor: float = 0.05
    photo_iterations: int = 3


@dataclass
class Scan:
    """A scan surface to re-register onto: vertices (V,3) mm, faces (F,3) int."""

    vertices: np.ndarray
    faces: np.ndarray
    rim: np.ndarray = field(init=False)   # (V,) bool: vertex on a boundary edge
    _tree: object = field(init=False, repr=False)

    def __post_init__(self):
        self.vertices = np.asarray(self.vertices, np.float64)
        self.faces = np.asarray(self.faces, np.int64)
        e = np.sort(np.concatenate([self.faces[:, [0, 1]], self.faces[:, [1, 2]], self.faces[:, [2, 0]]]), 1)
        n = len(self.vertices)
        keys, counts = np.unique(e[:, 0] * n + e[:, 1], return_counts=True)
        b = keys[counts == 1]
        self.rim = np.zeros(n, bool)
        self.rim[b // n] = True
        self.rim[b % n] = True
        self._tree = igl.AABB()          # built once, queried every iteration
        self._tree.init(self.vertices, self.faces)
        self._face_normals = face_normals(self.vertices, self.faces)
        # the rim's edges sampled every RIM_STEP_MM (distances to the rim within that step)
        a, c = self.vertices[b // n], self.vertices[b % n]
        k = np.maximum(np.ceil(np.linalg.norm(c - a, axis=1) / RIM_STEP_MM).astype(int), 1)
        t = np.concatenate([np.arange(m) / m for m in k]) if len(k) else np.zeros(0)
        rep = np.repeat(np.arange(len(b)), k)
        pts = a[rep] + t[:, None] * (c[rep] - a[rep])
        self._rim_tree = cKDTree(pts) if len(pts) else None

    def rim_distance(self, points: np.ndarray) -> np.ndarray:
        """(P,) mm: distance of each point to the scan's rim (its boundary edges, to within
        RIM_STEP_MM); inf for a closed scan."""
        if self._rim_tree is None:
            return np.full(len(points), np.inf)
        return self._rim_tree.query(np.asarray(points, np.float64))[0]

    def closest(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(closest surface points (P,3), distance (P,) mm, on_rim (P,) bool: the hit triangle touches the rim)."""
        d2, tri, c = self._tree.squared_distance(self.vertices, self.faces, np.asarray(points, np.float64))
        return c, np.sqrt(d2), self.rim[self.faces[tri]].any(1)

    def snap_normal(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Like :meth:`closest`, but each point (P,3) moves only along the normal of the hit
        triangle: ``p + n nᵀ(c − p)`` (no sliding along a curved surface). Returns (snapped
        points (P,3), distance to the closest surface point (P,) mm, on_rim (P,) bool)."""
        p = np.asarray(points, np.float64)
        d2, tri, c = self._tree.squared_distance(self.vertices, self.faces, p)
        n = self._face_normals[tri]
        return p + ((c - p) * n).sum(1)[:, None] * n, np.sqrt(d2), self.rim[self.faces[tri]].any(1)


@dataclass
class PDMResult:
    """shapes (S,N,3) mm, final, scan frames; observed (S,N) bool: placed on the scan (else
    filled from the model); filled (S,N) bool = ~observed; aligned (S,N,3): shapes in the
    model frame; model: the final PCA (of the accepted shapes); accepted (S,) bool;
    fit_rms_mm (S,): RMS distance of each scan's observed vertices to its model fit;
    subset: indices of the crude PDM's scans; changes: mean vertex change (mm) per iteration;
    n_modes: modes per iteration; converged: change < tol."""

    shapes: np.ndarray
    observed: np.ndarray
    aligned: np.ndarray
    model: PCAModel
    accepted: np.ndarray
    fit_rms_mm: np.ndarray
    subset: np.ndarray
    changes: list[float]
    n_modes: list[int]
    converged: bool

    @property
    def filled(self) -> np.ndarray:
        return ~self.observed


def _em_pca(aligned: np.ndarray, observed: np.ndarray, fraction: float, rounds: int) -> tuple[PCAModel, np.ndarray]:
    """PCA of (M,N,3) shapes with unobserved vertices filled by EM, starting from the values
    they hold; returns (model, filled shapes)."""
    M, N, _ = aligned.shape
    X = aligned.reshape(M, -1).copy()
    W = np.repeat(observed, 3, axis=1).astype(np.float64)
    # start: the unobserved coordinates as given (the previous iteration's fill, or the
    # registration's warp placement); only non-finite ones from the observed mean
    bad = ~np.isfinite(X)
    if bad.any():
        cnt = (W * ~bad).sum(0)
        mu = np.where(cnt > 0, np.nansum(np.where(W > 0, X, 0.0), 0) / np.maximum(cnt, 1), 0.0)
        X = np.where(bad, mu, X)
    model = fit_pca(X, fraction)
    for _ in range(rounds if (W == 0).any() else 0):
        for i in range(M):
            b = model.fit(X[i], W[i])
            X[i] = np.where(W[i] > 0, X[i], model.reconstruct(b))
        model = fit_pca(X, fraction)
    return model, X.reshape(M, N, 3)


def leave_out_models(flat: np.ndarray, params: PDMParams) -> dict[int, PCAModel]:
    """Per member row of ``flat`` (M,D) (the EM-filled, aligned members) the PCA it is
    fitted by: the PCA of the members outside its fold. Up to ``params.leave_out_folds``
    members each is its own fold (leave-one-out); beyond, member j is in fold
    j mod leave_out_folds. {} when ``params.leave_one_out`` is off."""
    if not params.leave_one_out:
        return {}
    M = len(flat)
    folds = min(M, params.leave_out_folds)
    out = {}
    for f in range(folds):
        rows = np.arange(f, M, folds)
        model = fit_pca(np.delete(flat, rows, 0), params.variance_fraction)
        out.update({int(j): model for j in rows})
    return out


def fit_to_shape(model: PCAModel, shape: np.ndarray, observed: np.ndarray, prior: float = 0.0,
                 rounds: int = 3, robust: float = 0.0) -> tuple[np.ndarray, np.ndarray, float, np.ndarray]:
    """Fit pose and b of ``model`` (frame of its mean) to ``shape`` (N,3) in its own frame.

    Returns (model shape m (N,3) in the shape's frame, b (K,), RMS distance (mm) over the
    observed vertices, weights (N,) in [0, 1] the fit used). The pose is rigid (Kabsch).
    ``robust`` > 0: after each round every observed vertex is re-weighted by a Tukey
    biweight of its distance to m with cut-off ``robust`` × 1.4826 × the median distance
    (at least 2 mm), so vertices the registration slid far along the surface (or placed on
    a surface that is not the face's) neither pull the pose nor b; 0: weights = observed.
    The RMS is over the observed vertices with positive final weight.
    """
    N = shape.shape[0]
    w0 = observed.astype(np.float64)
    w = w0.copy()
    m_model = model.mean.reshape(N, 3)
    b = np.zeros(model.n_modes)
    for r in range(rounds):
        T = fit_similarity(m_model, shape, w)          # model frame -> shape frame
        local = T.inverse().apply(shape)
        b = model.fit(local.reshape(-1), np.repeat(w, 3), prior)
        m_model = model.reconstruct(b).reshape(N, 3)
        if robust > 0 and r < rounds - 1:
            d = np.linalg.norm(T.apply(m_model) - shape, axis=1)
            c = max(robust * 1.4826 * float(np.median(d[w0 > 0])), 2.0)
            w_new = w0 * (1 - np.clip(d / c, 0, 1) ** 2) ** 2
            if (w_new > 0).sum() >= max(3, model.n_modes):
                w = w_new
    T = fit_similarity(m_model, shape, w)
    m = T.apply(m_model)
    used = w > 0
    rms = float(np.sqrt((((m - shape) ** 2).sum(1) * used).sum() / max(used.sum(), 1)))
    return m, b, rms, w


def _vertex_area(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(N,) mm²: the summed area of each vertex's incident triangles."""
    f = np.asarray(faces, np.int64)
    a = face_areas(vertices, f)
    out = np.zeros(len(vertices))
    for k in range(3):
        np.add.at(out, f[:, k], a)
    return out


def placement_trusted(shape: np.ndarray, scan: Scan, faces: np.ndarray, reference_area: np.ndarray | None,
                      rim_mm: float, min_area_ratio: float) -> np.ndarray:
    """(N,) bool: the vertices of ``shape`` (N,3) placed on ``scan`` that look genuinely placed.

    Untrusted: a vertex within ``rim_mm`` of the scan's rim (a prototype part with no scan
    under it gets dragged onto the scan's border, where it piles up), or whose incident
    triangles shrank below ``min_area_ratio`` of the reference's (``reference_area`` (N,),
    the prototype's; the ratio relative to the shape's median ratio, so a face's size does
    not count) — a region squeezed onto a thin strip of the scan. Everything else True.
    """
    ok = scan.rim_distance(shape) > rim_mm
    if reference_area is not None and min_area_ratio > 0:
        ratio = _vertex_area(shape, faces) / np.maximum(reference_area, 1e-12)
        ok &= ratio > min_area_ratio * np.median(ratio)
    return ok


def extend_residual(lap: sp.csr_matrix, residual: np.ndarray, known: np.ndarray) -> np.ndarray:
    """Harmonic extension of a per-vertex field (N,3) from the ``known`` vertices to the rest.

    Solves ``L u = 0`` on the unknown vertices with u = residual on the known ones, so a
    model-filled region meets the scan-placed region without a step. Unknown vertices in a
    component with no known vertex get 0. Returns (N,3) (= residual where known).
    """
    out = np.where(known[:, None], residual, 0.0)
    unk = np.nonzero(~known)[0]
    if len(unk) == 0 or known.sum() == 0:
        return out
    kn = np.nonzero(known)[0]
    Luu = lap[unk][:, unk] + sp.identity(len(unk)) * 1e-9
    rhs = -lap[unk][:, kn] @ residual[kn]
    out[unk] = spla.spsolve(Luu.tocsc(), rhs).reshape(len(unk), 3)
    return out


def _reregister(scan: Scan, x0: np.ndarray, obs0: np.ndarray, conf: np.ndarray,
                m: np.ndarray, w: np.ndarray, rms: float, ref_rms2: float, p: PDMParams) -> tuple[np.ndarray, np.ndarray]:
    """Step 3 for one scan: (new positions (N,3) mm, placed (N,) bool).

    x0 (N,3), obs0 (N,) the registration's trusted placement (step 0), conf (N,) its confidence, m (N,3) the fitted model shape, w (N,) the
    robust fit's weights, rms its RMS residual (mm) and ref_rms2 the median squared RMS of
    the model's members. The model weight of this scan is ``model_weight × ref_rms2 / rms²``
    (inverse-variance: a scan the PDM explains worse than its members, e.g. an expression
    the crude PDM has not seen, is pulled less); the target ``(c·x0 + μ·m)/(c + μ)`` is
    snapped along the normal of its closest scan triangle. Placed: within
    ``max_distance_mm``, off the rim and (``keep_flags``) trusted in step 0.
    """
    mu = p.model_weight * ref_rms2 / max(rms ** 2, 1e-12)
    c_data = np.where(obs0, conf * (w if p.replace_outliers else 1.0), 0.0)
    den = c_data + mu
    a = np.where(den > 0, mu / np.where(den > 0, den, 1.0), 1.0)
    target = x0 + a[:, None] * (m - x0)
    c, d, rim = scan.snap_normal(target)
    ok = (d <= p.max_distance_mm) & ~(rim & (d > 0.5))
    if p.keep_flags:
        ok &= obs0
    return np.where(ok[:, None], c, target), ok


def _shrunk_fill(fill: np.ndarray, m: np.ndarray, placed: np.ndarray, ok: np.ndarray, reference: np.ndarray,
                 lap: sp.csr_matrix) -> np.ndarray:
    """The model fill (N,3) shrunk towards the prototype fill, per vertex (a Wiener gain).

    The prototype fill is the step-0 fill of the placed vertices ``placed[ok]``: the
    reference rigidly fitted to them plus the harmonic extension of their residual. Per
    vertex the fill is ``base + g·(fill − base)``, ``g = |Δ|² / (|Δ|² + σ²)``, σ² (mm²) the
    model's mean squared misfit ``|m − placed|²`` over the placed vertices: where the model
    departs from the prototype by no more than its own error (a neutral face) the prototype
    fill stays; a departure far beyond it (an open jaw under the chin) is the model's.
    Measured on the sample: the model fill alone was worse than the prototype fill on the
    neutral and moderate scans' vertices the scanner saw but the registration could not place.
    """
    y = fit_similarity(reference, placed, ok.astype(float)).apply(reference)
    base = y + extend_residual(lap, placed - y, ok)
    delta = fill - base
    sig2 = float(((m - placed) ** 2).sum(1)[ok].mean())
    d2 = (delta ** 2).sum(1)
    return base + (d2 / (d2 + sig2 + 1e-12))[:, None] * delta


def _appearance_update(colour_scans: list[ColourScan], x: np.ndarray, x_reg: np.ndarray, placed: np.ndarray,
                       lap: sp.csr_matrix, patch: sp.csr_matrix, p: PDMParams,
                       reference: np.ndarray | None) -> np.ndarray:
    """One appearance step of every scan's placements x (S,N,3) (placed (S,N) bool), anchored at
    the registration's x_reg (S,N,3): the reference texture is the median over the scans of
    their lighting-normalised colours at x; each scan's placed vertices slide along its
    surface by :func:`facepipe.pdm.photometric.photometric_step`. With a ``reference`` shape
    (the prototype (N,3)) the mean displacement from x_reg over the scans, per vertex in the
    prototype's frame, is then removed: colours compare the scans with each other, they say
    nothing about where the whole group's correspondence lies, so the group's mean placement
    stays the registration's (measured: without this it drifts after 2–3 steps). The step
    runs in the first ``photo_iterations`` iterations only; after them the iteration is the
    shape PDM's fixed point (measured: with the step in every iteration the vertices kept
    moving ~0.2 mm per iteration, the 1 mm offset grid's jitter, and shrinking the grid let
    the anchor pull the gain back). Returns (S,N,3)."""
    S = len(x)
    grid, radius = p.photo_grid_mm, p.photo_radius_mm
    vals = np.array([colour_scans[s].sample(x[s])[1] for s in range(S)])
    ref, defined = reference_colours(vals, placed)
    new = np.array([photometric_step(colour_scans[s], x[s], placed[s], ref, defined, patch, lap,
                                     radius, grid, p.photo_smooth,
                                     anchor=x_reg[s], anchor_weight=p.photo_anchor)[0] for s in range(S)])
    if reference is not None:
        R = [fit_similarity(x_reg[s], reference, placed[s].astype(float)).R for s in range(S)]
        D = np.array([(new[s] - x_reg[s]) @ R[s].T for s in range(S)]) * placed[..., None]
        mean_d = D.sum(0) / np.maximum(placed.sum(0), 1)[:, None]
        for s in range(S):
            if colour_scans[s].has_colour:
                new[s] = np.where(placed[s][:, None], colour_scans[s].sample(new[s] - mean_d @ R[s])[0], new[s])
    return new


def iterate_pdm(shapes: np.ndarray, observed: np.ndarray, quality: np.ndarray, scans: list[Scan],
                faces: np.ndarray, params: PDMParams = PDMParams(), names: list[str] | None = None,
                on_iteration: Callable[[int, np.ndarray, np.ndarray], None] | None = None,
                log=None, reference: np.ndarray | None = None,
                confidence: np.ndarray | None = None, colour_scans: list[ColourScan] | None = None) -> PDMResult:
    """Run the iterated PDM (module docstring). shapes (S,N,3) mm in scan frames; observed
    (S,N) bool; quality (S,) lower = better registered; scans: the S surfaces; faces (T,3)
    the prototype's triangles (for the harmonic fill). names: item
    ids for messages. ``on_iteration(it, shapes, observed)`` is called with the initial
    shapes (it = 0) and after each iteration (for measurements outside this module).
    reference (N,3): the prototype's vertices, for the squeezed-triangle test of
    :func:`placement_trusted` (None: that test is off). Before the first iteration, and at
    every re-registration, a placement :func:`placement_trusted` rejects counts as not
    observed (filled from the model). confidence (S,N) in [0, 1]: the registration's
    per-vertex confidence, the weight of its placement against the model in step 3
    (None: 1 everywhere). colour_scans: the S scans with their colours
    (:class:`facepipe.pdm.photometric.ColourScan`); with ``params.photometric`` every
    iteration first slides the data term's trusted placements along their scans towards
    the group's texture (:func:`_appearance_update`); None: off."""
    names = names or [f"shape {i}" for i in range(len(scans))]
    X = check_shapes(shapes, "registered shapes")
    S, N, _ = X.shape
    obs = np.asarray(observed, bool)
    q = np.asarray(quality, np.float64)
    if obs.shape != (S, N) or q.shape != (S,) or len(scans) != S:
        raise InputError(None, f"{S} shapes need observed ({S},{N}), quality ({S},) and {S} scans; got "
                         f"{obs.shape}, {q.shape}, {len(scans)}", "iterate_pdm")
    if S < 3:
        raise InputError(None, f"the PDM needs at least 3 registered scans, got {S}", "iterate_pdm")
    few = obs.sum(1) < 3
    if few.any():
        raise InputError(None, f"fewer than 3 observed vertices in {[names[i] for i in np.nonzero(few)[0]]}",
                         "iterate_pdm")
    conf = np.ones((S, N)) if confidence is None else np.asarray(confidence, np.float64)
    if conf.shape != (S, N) or not np.isfinite(conf).all() or (conf < 0).any() or (conf > 1).any():
        raise InputError(None, f"confidence must be ({S},{N}) values in [0, 1], got shape {conf.shape}", "iterate_pdm")
    p = params
    if p.model_weight < 0:
        raise InputError(None, f"model_weight must be >= 0, got {p.model_weight}", "iterate_pdm")
    if p.leave_out_folds < 2:
        raise InputError(None, f"leave_out_folds must be >= 2, got {p.leave_out_folds}", "iterate_pdm")
    lap = graph_laplacian(faces, N)
    ref_area = None if reference is None else _vertex_area(check_shapes(reference[None], "reference", N)[0], faces)
    reg_obs = obs.copy()
    obs = np.array([obs[s] & placement_trusted(X[s], scans[s], faces, ref_area, p.rim_mm, p.min_area_ratio)
                    for s in range(S)])
    few = obs.sum(1) < 3
    if few.any():
        raise InputError(None, f"fewer than 3 trusted vertices in {[names[i] for i in np.nonzero(few)[0]]}",
                         "iterate_pdm")
    if reference is not None:       # untrusted vertices start from the prototype, bent to meet the trusted ones
        ref = np.asarray(reference, np.float64)
        X = X.copy()
        for s in range(S):
            y = fit_similarity(ref, X[s], obs[s].astype(float)).apply(ref)
            X[s] = np.where(obs[s][:, None], X[s], y + extend_residual(lap, X[s] - y, obs[s]))
    n_sub = min(S, max(3, int(round(p.subset_fraction * S))))
    subset = np.argsort(q, kind="stable")[:n_sub]
    accepted = np.ones(S, bool)
    members = subset
    cur, cur_obs = X.copy(), obs.copy()
    x0, obs0 = X, obs                    # the data term of every re-registration (step 3)
    changes, n_modes = [], []
    if on_iteration:
        on_iteration(0, cur.copy(), cur_obs.copy())
    converged = False
    rms = np.zeros(S)
    model = None
    photo = p.photometric and colour_scans is not None
    if photo and len(colour_scans) != S:
        raise InputError(None, f"{S} shapes need {S} colour scans, got {len(colour_scans)}", "iterate_pdm")
    x_reg = x0
    patch = patch_operator(faces, N) if photo else None
    for it in range(1, p.max_iterations + 1):
        if photo and it <= p.photo_iterations:       # the data term itself slides towards the group's texture (anchored at x_reg)
            x0 = _appearance_update(colour_scans, x0, x_reg, obs0, lap, patch, p,
                                    None if reference is None else np.asarray(reference, np.float64))
            cur = np.where(obs0[..., None] & cur_obs[..., None], x0, cur)
        # with a reference, the PCA's missing vertices start from the step-0 prototype fill
        # (x0) every iteration, not from the previous model fill: a fill is never learned
        # back as data (measured: the fills drifted a little every iteration); without one
        # x0 holds the registration's own untrusted placements, so EM goes on from the last fill
        src = np.where(cur_obs[..., None], cur, x0) if reference is not None else cur
        gpa = generalized_procrustes(src[members], cur_obs[members].astype(float))
        model, filled = _em_pca(gpa.aligned, cur_obs[members], p.variance_fraction, p.em_rounds)
        n_modes.append(model.n_modes)
        new, new_obs = cur.copy(), cur_obs.copy()
        row = {int(k): j for j, k in enumerate(members)}
        held_out = leave_out_models(filled.reshape(len(members), -1), p) if len(members) > 3 else {}
        fits = []
        for s in range(S):
            model_s = held_out.get(row[s], model) if s in row else model
            m, _, rms[s], w = fit_to_shape(model_s, cur[s], cur_obs[s], p.prior, p.fit_rounds, p.robust)
            fits.append((m, w))
        ref_rms2 = float(np.median(rms[members] ** 2))
        for s in range(S):
            m, w = fits[s]
            # the crude PDM pulls only its own members; the remaining scans are fitted and
            # filled by it, and pulled from the PDM of all scans on
            c, ok = _reregister(scans[s], x0[s], obs0[s], conf[s], m, w, rms[s], ref_rms2 if s in row else 0.0, p)
            ok &= placement_trusted(c, scans[s], faces, ref_area, p.rim_mm, p.min_area_ratio)
            fill = m + extend_residual(lap, c - m, ok)
            if p.fill_shrinkage and reference is not None and ok.sum() >= 3:
                fill = _shrunk_fill(fill, m, c, ok, ref, lap)
            new[s] = np.where(ok[:, None], c, fill)
            new_obs[s] = ok
        change = float(np.linalg.norm(new - cur, axis=2).mean())
        changes.append(change)
        cur, cur_obs = new, new_obs
        if on_iteration:
            on_iteration(it, cur.copy(), cur_obs.copy())
        if log:
            log.info("pdm iteration %d: %d modes from %d scans, fit RMS median %.3f mm (members %.3f, others %.3f), "
                     "mean vertex change %.4f mm", it, model.n_modes, len(members), float(np.median(rms)),
                     float(np.median(rms[members])), float(np.median(np.delete(rms, members))) if len(members) < S
                     else float("nan"), change)
        members = np.arange(S)              # after the crude PDM: the PDM of all scans
        if it > 1 and change < p.tol_mm:
            converged = True
            break
    # poorly registered: far (RMS over its trusted vertices) from the fit of the PDM of all
    # scans (itself included, modes truncated); the final model is of the others
    gpa = generalized_procrustes(cur, cur_obs.astype(float))
    model, _ = _em_pca(gpa.aligned, cur_obs, p.variance_fraction, p.em_rounds)
    for s in range(S):
        rms[s] = fit_to_shape(model, cur[s], cur_obs[s], p.prior, p.fit_rounds, p.robust)[2]
    accepted = rms <= p.poor_rms_mm
    if accepted.sum() < 3:
        accepted = np.zeros(S, bool)
        accepted[np.argsort(rms)[:3]] = True
    members = np.nonzero(accepted)[0]
    gpa = generalized_procrustes(cur[members], cur_obs[members].astype(float))
    model, _ = _em_pca(gpa.aligned, cur_obs[members], p.variance_fraction, p.em_rounds)
    aligned = np.empty_like(cur)
    mean = model.mean.reshape(N, 3)
    for s in range(S):
        aligned[s] = fit_similarity(cur[s], mean, cur_obs[s].astype(float)).apply(cur[s])
    if log and (~accepted).any():
        log.warning("poorly registered (fit RMS > %.1f mm), left out of the model: %s", p.poor_rms_mm,
                    ", ".join(names[i] for i in np.nonzero(~accepted)[0]))
    return PDMResult(cur, cur_obs, aligned, model, accepted, rms.copy(), subset, changes, n_modes, converged)
