"""The identity model, the expression model and the texture model (paper §3.2, §3.3's texture PCA).

- **Identity**: PCA of the neutral scans of the different people (the PDM's final shapes,
  Procrustes-aligned, rigid): ``x = x̄_ID + Φ_id b_id``.
- **Expression**: the one person's expression scans as offsets from that person's neutral
  scan (each expression scan aligned to the neutral by a robust rigid fit, so the moving
  jaw does not pull the alignment), then a PCA **about the neutral** (uncentred: the SVD of
  the offsets themselves, so ``b_expr = 0`` is the neutral face). Offsets are applied to
  any identity: ``x = x̄_ID + Φ_id b_id + Φ_expr b_expr`` (paper: "expressions are
  transferred to another ID"). The expression variances are second moments about 0.
- **Colour**: a per-vertex RGB PCA (the statismo colour model) and a texture-map PCA in the
  prototype's UV layout (for rendering), both of the lighting-normalised scans
  (:mod:`facepipe.pdm.texture`).

:func:`to_render_model` converts a :class:`FaceModel` into the renderer's
:class:`facepipe.render.RenderModel` (identity modes first, then expression modes, each
scaled by √variance so coefficients are ~N(0,1)).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from facepipe.errors import InputError
from facepipe.pdm.pca import PCAModel, fit_pca, kept_modes, thin_svd
from facepipe.pdm.procrustes import Similarity, check_shapes, fit_similarity, generalized_procrustes, robust_similarity
from facepipe.pdm.texture import TexturePCA
from facepipe.render import RenderModel


@dataclass
class FaceModel:
    """A trained face model in the prototype's topology (N vertices, T triangles).

    faces (T,3) int32; uv (N,2) per-vertex texture coordinates (v up); landmarks68 (68,)
    vertex of each iBUG-68 point; identity: PCA over 3N (vertex-major x,y,z; mm; mean =
    x̄_ID); expression: PCA over 3N of offsets (mm; mean 0); color: per-vertex RGB PCA over
    3N in [0,1] (or None); texture: texture-map PCA (or None); info: provenance (items used,
    left out, parameters), JSON-serialisable.
    """

    faces: np.ndarray
    uv: np.ndarray
    landmarks68: np.ndarray
    identity: PCAModel
    expression: PCAModel
    color: PCAModel | None = None
    texture: TexturePCA | None = None
    info: dict = field(default_factory=dict)

    @property
    def n_vertices(self) -> int:
        return self.uv.shape[0]

    def shape(self, b_id: np.ndarray | None = None, b_expr: np.ndarray | None = None) -> np.ndarray:
        """Vertices (N,3) mm of ``x̄_ID + Φ_id b_id + Φ_expr b_expr`` (b in mm along each
        orthonormal mode; leading modes when shorter)."""
        x = self.identity.mean.copy()
        if b_id is not None and len(b_id):
            x = self.identity.reconstruct(b_id)
        if b_expr is not None and len(b_expr):
            x = x + np.asarray(b_expr, np.float64) @ self.expression.basis[:, :len(b_expr)].T
        return x.reshape(-1, 3)


def identity_model(aligned_neutrals: np.ndarray, fraction: float = 1.0, max_modes: int | None = None) -> tuple[PCAModel, np.ndarray]:
    """Identity PCA of neutral shapes (S,N,3) mm (already in correspondence; aligned here by
    rigid GPA). Returns (model, the aligned shapes (S,N,3))."""
    X = check_shapes(aligned_neutrals, "neutral shapes")
    if len(X) < 2:
        raise InputError(None, f"the identity model needs at least 2 neutral scans, got {len(X)}", "identity")
    gpa = generalized_procrustes(X)
    return fit_pca(gpa.aligned.reshape(len(X), -1), fraction, max_modes, "identity"), gpa.aligned


def expression_offsets(neutral: np.ndarray, expressions: np.ndarray, observed: np.ndarray | None = None,
                       rigid_fraction: float | None = 0.2, rounds: int = 5) -> np.ndarray:
    """Offsets (E,N,3) mm of expression shapes (E,N,3) from the same person's ``neutral`` (N,3),
    in the neutral's frame, each expression rigidly aligned onto the neutral.

    ``rigid_fraction`` (default 0.2): the alignment uses one **rigid region shared by all
    expressions**, found from the data: align every expression on the current region, take
    each vertex's RMS displacement over the expressions, keep the ``rigid_fraction`` of the
    vertices that moved least (among those observed in at least half the scans) as the next
    region, ``rounds`` times (start: all vertices). With many expressions that move
    different parts of the face, what stays is the skull (forehead, nose bridge, temples),
    so an open jaw or a pursed mouth does not tilt the alignment. ``None``: each expression
    aligned on its own by a robust (Tukey-weighted) rigid fit — with a wide-open or sideways
    jaw a large part of the face moves and that fit tilts (measured on the sample's true
    shapes: 1.37 mm RMS offset error on average, 5.7 mm at worst, against 0.32 / 1.09 mm
    for the shared region). observed (E,N) bool restricts the alignment to placed vertices.
    """
    X = check_shapes(expressions, "expression shapes")
    nt = check_shapes(neutral[None], "neutral shape", X.shape[1])[0]
    E, N, _ = X.shape
    obs = np.ones((E, N)) if observed is None else np.asarray(observed, np.float64)
    out = np.empty_like(X)
    if rigid_fraction is None or E < 2:
        for e in range(E):
            T, _ = robust_similarity(X[e], nt, obs[e])
            out[e] = T.apply(X[e]) - nt
        return out
    if not 0 < rigid_fraction <= 1:
        raise InputError(None, f"rigid_fraction must be in (0, 1], got {rigid_fraction}", "expression_offsets")
    region = np.ones(N)
    enough = obs.sum(0) >= 0.5 * E
    for _ in range(max(1, rounds)):
        for e in range(E):
            out[e] = fit_similarity(X[e], nt, region * obs[e]).apply(X[e]) - nt
        d2 = (out ** 2).sum(2)
        rmsd = np.sqrt((d2 * obs).sum(0) / np.maximum(obs.sum(0), 1))
        rmsd[~enough] = np.inf
        finite = np.isfinite(rmsd)
        if finite.sum() < 3:
            break
        region = (rmsd <= np.quantile(rmsd[finite], rigid_fraction)).astype(np.float64)
    for e in range(E):        # final: robust within the region (a scan may move part of it)
        T, _ = robust_similarity(X[e], nt, region * obs[e])
        out[e] = T.apply(X[e]) - nt
    return out


def pooled_expression_offsets(shapes: np.ndarray, observed: np.ndarray, prototype: np.ndarray,
                              groups: dict[int, list[int]]) -> tuple[np.ndarray, dict[int, Similarity]]:
    """The expression model's training data: each person's expression scans as offsets from
    that person's neutral (:func:`expression_offsets`), all in the prototype's frame, pooled.

    shapes (S,N,3) mm, observed (S,N) bool, prototype (N,3); groups: {a person's neutral
    shape index: that person's expression shape indices}. Returns (offsets (E,N,3) in the
    order of the groups and their members; {neutral index: its similarity to the prototype})."""
    offsets, to_proto = [np.zeros((0,) + prototype.shape)], {}
    for neutral, members in groups.items():
        T = to_proto[neutral] = fit_similarity(shapes[neutral], prototype, observed[neutral].astype(float))
        offsets.append(expression_offsets(T.apply(shapes[neutral]), np.array([T.apply(shapes[e]) for e in members]),
                                          observed[list(members)]))
    return np.concatenate(offsets), to_proto


def expression_model(offsets: np.ndarray, fraction: float = 1.0, max_modes: int | None = None) -> PCAModel:
    """PCA about the neutral (uncentred) of offsets (E,N,3) mm: mean 0, modes = right singular
    vectors of the offset matrix, variance = σ²/E (second moment about 0); total_variance =
    the offsets' total second moment, so fractions are of the expressions' whole variability.
    No offsets ((0,N,3)): a model without modes."""
    D = np.asarray(offsets, np.float64)
    if D.ndim == 3 and len(D) == 0:          # no expression scans: a model without modes
        return PCAModel.empty(D.shape[1] * D.shape[2])
    D = check_shapes(D, "expression offsets")
    E = len(D)
    Xf = D.reshape(E, -1)
    sv, Vt = thin_svd(Xf)
    basis, var, total = kept_modes(sv ** 2 / E, Vt, fraction, max_modes)
    return PCAModel(np.zeros(Xf.shape[1]), basis, var, total, E)


def to_render_model(model: FaceModel, n_identity: int | None = None, n_expression: int | None = None,
                    n_texture: int | None = None) -> RenderModel:
    """The renderer's :class:`~facepipe.render.RenderModel` of a trained model.

    mean = x̄_ID (N,3) mm; shape_modes = the first ``n_identity`` identity modes then the first
    ``n_expression`` expression modes (None: all), each × √variance (mm per unit coefficient,
    so shape coefficients are ~N(0,1)); triangles = the prototype's (eye openings capped);
    uv = per-vertex UVs; texture mean/modes from the texture PCA (modes × √variance;
    ``n_texture`` None: all); without a texture PCA, the mean per-vertex colour is not
    renderable, so a model without texture raises InputError.
    """
    N = model.n_vertices
    ki = model.identity.n_modes if n_identity is None else min(n_identity, model.identity.n_modes)
    ke = model.expression.n_modes if n_expression is None else min(n_expression, model.expression.n_modes)
    modes = [model.identity.basis[:, :ki].T * np.sqrt(model.identity.variance[:ki])[:, None],
             model.expression.basis[:, :ke].T * np.sqrt(model.expression.variance[:ke])[:, None]]
    shape_modes = np.concatenate(modes, 0).reshape(ki + ke, N, 3)
    if model.texture is None:
        raise InputError(None, "the model has no texture map PCA: cannot make a render model", "to_render_model")
    tex = model.texture
    kt = tex.model.n_modes if n_texture is None else min(n_texture, tex.model.n_modes)
    return RenderModel(model.identity.mean.reshape(N, 3), shape_modes, model.faces, model.uv,
                       np.clip(tex.mean_image(), 0, 1), tex.mode_images(True)[:kt])
