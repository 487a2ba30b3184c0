"""Registration of a scan onto the prototype (paper §3.1, step 1), several ways.

The paper's recipe (step 1 of §3.1): geodesic distances from landmarks on both meshes; for
each of 3 landmark triples an embedding of every surface point in R³ by its distances to
the triple; in each embedding and in plain Euclidean space a thin-plate-spline (TPS) warp
of the prototype onto the scan's landmarks followed by a closest-surface-point search; a
resistant mean of the 4 candidates per prototype vertex.

:func:`register` runs one of these methods (``Params.method``):

- ``"euclidean"``: Euclidean TPS + closest point only (the paper's Fig. 1e/1g).
- ``"embedding:K"``: the K-th geodesic embedding alone.
- ``"paper"``: the paper's combination exactly: 4 candidates, geometric median (Weiszfeld),
  then the closest scan point.
- ``"dense"``: the project's method and the stage's default (reported by the benchmark as
  the issue's ``geodesic`` row, "the project's method (the default of the stage)"). It
  computes **no geodesics**: the Euclidean TPS candidate, a TPS re-warp and closest points
  (steps 3-4 below with the Euclidean candidate alone), then the dense refinement (step 0).
- ``"geodesic"``: the paper's geodesic embeddings made to work, then the same refinement:
  steps 1-4 from the Euclidean candidate *and* the three embedding candidates, each
  embedding used only where it is well conditioned, then step 0. Measured on the sample
  scans it is not better than ``dense`` (the benchmark's ``geodesic_embeddings`` ablation
  row), so it is not the default:
  0. dense refinement (``refine = "arap"``, :mod:`facepipe.register.refine`): an
     as-rigid-as-possible deformation of the similarity-aligned prototype alternated with
     point-to-plane closest points (robust and normal-compatibility weights), landmarks
     as soft constraints, stiffness coarse to fine, from the result of steps 1-3; every
     vertex with the scan under it is then snapped onto the scan, the others (step 4)
     are placed by the deformation alone;
  1. conditioning gate: an embedding's candidate counts at a prototype vertex only where
     the embedding is well conditioned there on *both* meshes (the second singular value
     of the three unit geodesic gradients, normalised to 1 at its best: 1 where they
     spread, 0 where they are parallel and the embedded surface degenerates towards a
     curve, i.e. folds) of at least ``min_condition`` (``gate = "hard"``: weight 1 above,
     0 below; ``gate = "soft"``: weight conditioning², the earlier variant) instead of a
     blind resistant mean;
  2. the candidates are combined by a weighted Tukey-biweight M-estimate (scale
     ``agree_mm``) started at the Euclidean candidate (weight ``euclid_weight``);
  3. a TPS re-warp: the vertices where at least two candidates agree become anchors of
     a regularised TPS re-warp of the whole prototype (R³), followed by closest points;
     a few such rounds, the anchors taken from the previous round's agreeing points
     (with the Euclidean candidate alone, ``dense``: the landmarks only, regularised by
     ``refine_smoothing``);
  4. missing data: vertices whose warped position has no scan under it (too far, or the
     closest point on the scan's border) and those whose candidates disagree are flagged
     and placed by the warp alone.
- ``"rigid_icp"``: similarity from the landmarks, rigid point-to-surface ICP (closest points
  on libigl's AABB tree, Umeyama without scale, pairs within 10 mm), closest point.

Geodesics: heat method on the scan (:class:`~facepipe.register.geodesic.HeatGeodesics`),
exact on the prototype (:func:`~facepipe.register.geodesic.exact_geodesics`, cached per
prototype); on both, small boundary loops (the mouth) are bridged first, so the mouth is
treated the same way on both meshes.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field

import igl
import numpy as np
from scipy.spatial import cKDTree

from facepipe.register.geodesic import HeatGeodesics, exact_geodesics, geodesic_domain
from facepipe.geom.surface import SurfaceQuery, beyond_boundary, boundary_opposite, on_surface
from facepipe.geom.tps import DegenerateLandmarks, check_landmarks, tps_warp

FLAG_MISSING = 1        # no scan under the vertex: placed by the warp alone
FLAG_DISAGREE = 2       # the candidates disagree beyond ``disagree_mm``: placed by the warp alone
METHODS = ("dense", "geodesic", "paper", "euclidean", "rigid_icp")

log = logging.getLogger(__name__)


class RegistrationError(ValueError):
    """The inputs cannot be registered (too few usable landmarks, degenerate landmarks...)."""


@dataclass
class Params:
    """Registration parameters (the stage file's ``[params]``; lengths in mm).

    landmarks: the configured landmark set (iBUG names); those present in both landmark
    sets are used, at least ``min_landmarks``. triples: the embeddings' landmark triples.
    smoothing: TPS regulariser of the landmark warps (R³ and embeddings); refine_smoothing:
    of the dense re-warp. max_loop_mm: boundary loops shorter than this are bridged for the
    geodesics (the mouth). agree_mm: scale of the biweight (candidates farther apart count
    as disagreeing). min_condition / gate: the conditioning gate of method ``geodesic``
    (module doc, step 1).
    euclid_weight: the Euclidean candidate's weight (an embedding's is its conditioning²).
    disagree_mm: a vertex whose weighted candidate spread exceeds it is flagged.
    missing_mm: a vertex farther than this from the scan after the warp is flagged missing.
    refine_rounds / refine_anchors: dense re-warp rounds and anchors per round.
    landmark_tolerance_mm: a landmark farther than this from the scan surface, or from the
    similarity-aligned prototype landmark by more than ``outlier_landmark_mm``, is dropped;
    two landmarks closer than ``coincide_mm`` to each other are both dropped.
    heat_t_mm2: the heat method's time step t (mm²), the same on both meshes.
    proto_geodesics: "heat" (on the prototype upsampled once, errs like the scan's) or "exact".
    refine: "arap" (methods ``dense`` and ``geodesic``: the dense ARAP non-rigid refinement
    of :mod:`facepipe.register.refine` from the combined candidates) or "none". arap_*: :class:`RefineParams` (schedule
    of stiffnesses, alternations per stiffness, landmark weight, pull towards the start,
    robust scale in mm). rest_landmarks: the landmarks the refinement's rest shape is
    similarity-aligned on (:func:`rest_similarity`; those expressions move least).
    arap_weights: the ARAP edge weights, "cotan" (intrinsic Delaunay cotangents) or "uniform";
    arap_area_weights: each vertex's closest-point term weighted by its Voronoi area.
    border_confidence_mm: the confidence of a vertex whose scan point lies nearer than this to
    the scan's outer border falls linearly to 0.25 at the border (:func:`_confidence`; 0: off).
    arap_stretch_limit / arap_stretch_levels / arap_stretch_below: in the refinement's last
    ``arap_stretch_levels`` stiffnesses, the prototype vertices below landmark
    ``arap_stretch_below`` (:func:`_stretch_mask`) may stretch locally by up to
    e^±arap_stretch_limit in the ARAP local step
    (:meth:`~facepipe.register.refine.ArapSolver.local_maps`; 0: plain ARAP).
    arap_symmetric_weight / arap_symmetric_samples: the refinement's scan-to-prototype data
    term (:class:`~facepipe.register.refine.ScanToPrototype`; weight 0: off) and its number of scan samples.
    brow_weight: weight of each eyebrow point found in the scan's colour
    (:func:`~facepipe.cues.brows.detect_brows`, prototype landmarks 18-25) as an extra soft
    landmark of the dense refinement (the annotated landmarks have ``arap_landmark_weight``);
    0, or a scan without colour: none. brow_gate_mm > 0: the refinement runs first without
    them, the brows are searched near its result, and a brow (one half's points) is used, in a
    second refinement from the same start, only where its median shift along the face's up
    axis exceeds this (the search errs ~1.6 mm per point: a brow the geometry already placed
    is left alone); 0: the brows searched near the start and always used.
    lip_weight: weight of each outer-lip border point found in the scan's colour
    (:func:`~facepipe.cues.lips.detect_lips`, prototype landmarks 49-53, 55-59: lips redder
    than skin) as an extra soft landmark of the second refinement, and of the inner-contour
    points that then hold the lip's inner edge (:func:`_lips`); 0 or no colour: none.
    lip_gate_mm: a lip is used only where its found points' median shift along their lines
    (the face's up axis) from the first refinement's exceeds this (mm).
    """

    method: str = "dense"
    landmarks: tuple[str, ...] = ("36", "39", "42", "45", "30", "31", "35", "33", "48", "54", "51", "57", "8")
    triples: tuple[tuple[str, str, str], ...] = (("36", "45", "8"), ("39", "42", "51"), ("48", "54", "30"))
    min_landmarks: int = 5
    smoothing: float = 1.0
    refine_smoothing: float = 10.0
    max_loop_mm: float = 200.0
    agree_mm: float = 3.0
    min_condition: float = 0.85
    euclid_weight: float = 0.25
    disagree_mm: float = 6.0
    missing_mm: float = 5.0
    refine_rounds: int = 2
    refine_anchors: int = 300
    landmark_tolerance_mm: float = 10.0
    outlier_landmark_mm: float = 45.0
    coincide_mm: float = 1.0
    heat_t_mm2: float = 4.0
    proto_geodesics: str = "heat"
    refine: str = "arap"
    gate: str = "hard"
    arap_schedule: tuple[float, ...] = (30.0, 10.0, 4.0, 2.0, 1.0)
    arap_iterations: int = 3
    arap_landmark_weight: float = 20.0
    arap_prior_weight: float = 0.01
    arap_robust_mm: float = 10.0
    rest_landmarks: tuple[str, ...] = ("36", "39", "42", "45", "30", "31", "35", "33")
    arap_weights: str = "cotan"
    arap_area_weights: bool = True
    border: str = "beyond"
    arap_symmetric_weight: float = 2.0
    border_confidence_mm: float = 10.0
    arap_symmetric_samples: int = 2000
    arap_stretch_limit: float = 0.5
    arap_stretch_levels: int = 2
    arap_stretch_below: str = "33"
    brow_weight: float = 5.0
    brow_gate_mm: float = 2.0
    lip_weight: float = 0.0
    lip_gate_mm: float = 1.0


@dataclass
class Prototype:
    """The registration template: vertices (P,3) mm, faces (T,3), landmarks {name: vertex index}.

    ``output_landmarks`` {name: vertex index} are written at their registered positions
    (REG.pp); the geodesic domain and exact distances per landmark are computed once here.
    """

    vertices: np.ndarray
    faces: np.ndarray
    landmarks: dict[str, int]
    output_landmarks: dict[str, int]
    max_loop_mm: float = 200.0
    _dist: dict[str, np.ndarray] = field(default_factory=dict)
    _domain: tuple[np.ndarray, np.ndarray] | None = None
    _cond: dict[tuple, np.ndarray] = field(default_factory=dict)
    _heat: HeatGeodesics | None = None
    _arap: object = None

    def domain(self) -> tuple[np.ndarray, np.ndarray]:
        if self._domain is None:
            corners = None
            if "48" in self.landmarks and "54" in self.landmarks:
                corners = self.vertices[[self.landmarks["48"], self.landmarks["54"]]]
            self._domain = geodesic_domain(self.vertices, self.faces, self.max_loop_mm, corners)
        return self._domain

    def with_vertices(self, vertices: np.ndarray, arap_weighting: str) -> "Prototype":
        """A copy with other vertices (P,3) mm in the same topology (e.g. a per-scan rest
        shape): the landmarks and the ARAP edge structure (built on this prototype's vertices
        with ``arap_weighting``) shared, the geodesic caches not (they depend on the vertices)."""
        self.arap_solver(self.vertices, arap_weighting)
        other = Prototype(np.asarray(vertices, np.float64), self.faces, self.landmarks, self.output_landmarks,
                          self.max_loop_mm)
        other._arap = self._arap
        return other

    def arap_solver(self, rest: np.ndarray, weighting: str = "uniform"):
        """An :class:`~facepipe.register.refine.ArapSolver` on ``rest`` (the edge structure
        is the prototype's; built once, the rest shape replaced per scan)."""
        from facepipe.register.refine import ArapSolver
        if self._arap is None or self._arap.weighting != weighting:
            self._arap = ArapSolver(rest, self.faces, weighting)
        return self._arap.with_rest(rest)

    def distances(self, name: str, solver: str = "exact", t_mm2: float = 4.0) -> np.ndarray:
        """Geodesic distances (P,) mm from landmark ``name`` (cached): ``solver`` "exact", or
        "heat" on the prototype upsampled once (t = ``t_mm2``, as on the scan)."""
        key = (name, solver, t_mm2)
        if key not in self._dist:
            V, F = self.domain()
            if solver == "exact":
                self._dist[key] = exact_geodesics(V, F, self.landmarks[name])[: len(self.vertices)]
            else:
                if self._heat is None:
                    Vu, Fu = igl.upsample(V, F.astype(np.int64), 1)     # the first len(V) vertices are kept
                    self._heat = HeatGeodesics(np.asarray(Vu), np.asarray(Fu), t_mm2=t_mm2)
                self._dist[key] = self._heat.distances([self.landmarks[name]])[: len(self.vertices)]
        return self._dist[key]


@dataclass
class Registration:
    """The prototype registered onto a scan (scan frame, mm).

    vertices (P,3): the prototype's vertices at their corresponding scan positions.
    distance (P,): distance of each to the scan surface (0 where snapped). spread (P,): the
    weighted RMS distance of the candidates from the combined point (NaN for one-candidate
    methods). flags (P,) uint8: FLAG_MISSING | FLAG_DISAGREE. confidence (P,) in [0,1].
    used / missing: landmark names used / absent or dropped (with reasons in ``notes``).
    candidates: name -> (P,3) per-space candidates. seconds: wall time.
    """

    vertices: np.ndarray
    distance: np.ndarray
    spread: np.ndarray
    flags: np.ndarray
    confidence: np.ndarray
    used: list[str]
    missing: list[str]
    notes: list[str]
    candidates: dict[str, np.ndarray]
    seconds: float = 0.0


# ----------------------------------------------------------------------------- helpers


def similarity(src: np.ndarray, dst: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """Umeyama similarity (s, R, t) with dst ≈ s R src + t; src, dst (K,3)."""
    from facepipe.geom.align import similarity as _sim
    return _sim(src, dst)


def _rigid(src: np.ndarray, dst: np.ndarray):
    from facepipe.geom.align import similarity as _sim
    return _sim(src, dst, scale=False)


def vertex_average(values: np.ndarray, faces: np.ndarray, n: int, weights: np.ndarray) -> np.ndarray:
    """Per-vertex weighted average (n,) of per-face ``values`` (M,) with face ``weights`` (M,)."""
    num = np.zeros(n)
    den = np.zeros(n)
    for k in range(3):
        np.add.at(num, faces[:, k], values * weights)
        np.add.at(den, faces[:, k], weights)
    return num / np.maximum(den, 1e-300)


def conditioning(vertices: np.ndarray, faces: np.ndarray, dist: np.ndarray) -> np.ndarray:
    """Per-face conditioning (M,) of the embedding x ↦ dist(x) (dist (N,3) mm).

    The second singular value of the 3×3 matrix of the three unit geodesic gradients on the
    face: the embedding's smallest stretch of a tangent direction. 1 for orthogonal
    gradients, 0 when they are parallel (the embedding folds or degenerates to a curve).
    """
    G = igl.grad(np.asarray(vertices, np.float64), np.asarray(faces, np.int64))
    m = len(faces)
    g = np.stack([(G @ dist[:, k]).reshape(3, m).T for k in range(3)], 1)      # (M, 3 fields, 3)
    g /= np.maximum(np.linalg.norm(g, axis=2, keepdims=True), 1e-12)
    s = np.linalg.svd(g, compute_uv=False)
    return s[:, 1] / np.sqrt(1.5)         # three unit vectors in a plane: at best σ₂ = √1.5


def geometric_median(points: np.ndarray, iters: int = 30) -> np.ndarray:
    """Geometric median per row: points (P,C,3) → (P,3) (Weiszfeld iterations)."""
    x = points.mean(1)
    for _ in range(iters):
        d = np.linalg.norm(points - x[:, None], axis=2)
        w = 1.0 / np.maximum(d, 1e-6)
        x = (w[..., None] * points).sum(1) / w.sum(1, keepdims=True)
    return x


def biweight(points: np.ndarray, weights: np.ndarray, start: np.ndarray, scale: float,
             iters: int = 10) -> tuple[np.ndarray, np.ndarray]:
    """Weighted Tukey-biweight M-estimate of location per row.

    points (P,C,3), prior weights (P,C) ≥ 0, start (P,3), scale c (mm): a candidate's
    robustness weight is (1 − (d/c)²)² for d < c, else 0. Returns (location (P,3),
    final total weights (P,C)); rows with no weight left keep ``start``.
    """
    x = start.copy()
    w = weights
    for _ in range(iters):
        d = np.linalg.norm(points - x[:, None], axis=2)
        u = np.clip(1.0 - (d / scale) ** 2, 0.0, None) ** 2
        w = weights * u
        tot = w.sum(1)
        ok = tot > 1e-12
        x[ok] = (w[ok, :, None] * points[ok]).sum(1) / tot[ok, None]
    return x, w


def farthest_points(points: np.ndarray, k: int, first: np.ndarray) -> np.ndarray:
    """Indices of ≤ k points (Q,3) chosen by farthest-point sampling, starting from ``first``."""
    chosen = list(first)
    d = np.full(len(points), np.inf)
    for i in chosen:
        d = np.minimum(d, np.linalg.norm(points - points[i], axis=1))
    while len(chosen) < min(k, len(points)):
        i = int(np.argmax(d))
        if d[i] <= 0:
            break
        chosen.append(i)
        d = np.minimum(d, np.linalg.norm(points - points[i], axis=1))
    return np.asarray(chosen, np.int64)


# ----------------------------------------------------------------------------- scan side


class ScanSide:
    """What the registration needs of the scan, computed once: surface queries in R³,
    the geodesic domain and its heat-method solver, boundary faces."""

    def __init__(self, vertices: np.ndarray, faces: np.ndarray, params: Params):
        self.V = np.asarray(vertices, np.float64)
        self.F = np.asarray(faces, np.int64)
        self.params = params
        self.query = SurfaceQuery(self.V, self.F)
        self._heat: HeatGeodesics | None = None
        self.mouth_corners: np.ndarray | None = None    # (2,3): set from landmarks 48, 54 when given
        self._domain = None
        self._fn: np.ndarray | None = None
        bnd = igl.is_border_vertex(self.F) if hasattr(igl, "is_border_vertex") else None
        if bnd is None:
            edges = igl.boundary_facets(self.F)
            bnd = np.zeros(len(self.V), bool)
            bnd[np.asarray(edges).reshape(-1)] = True
        self.border_vertex = np.asarray(bnd, bool)
        self.border_face = self.border_vertex[self.F].any(1)
        self.boundary_opposite = boundary_opposite(self.F)
        self.components = np.asarray(igl.vertex_components(self.F), np.int64) if hasattr(igl, "vertex_components") \
            else _components(self.F, len(self.V))

    def outer_border_distance(self, points: np.ndarray) -> np.ndarray:
        """Distance (Q,) mm of ``points`` (Q,3) (points on the scan) to the scan's outer border,
        its longest boundary loop (the crop of the face; the mouth slit and any small loop
        left out); inf for a scan without boundary."""
        if not hasattr(self, "_outer_tree"):
            loops = [np.asarray(l, np.int64) for l in igl.boundary_loop_all(self.F)] if len(self.F) else []
            self._outer_tree = None
            if loops:
                def length(l):
                    return np.linalg.norm(self.V[l] - self.V[np.roll(l, 1)], axis=1).sum()
                l = max(loops, key=length)
                a, b = self.V[l], self.V[np.roll(l, -1)]
                n = np.maximum(1, np.ceil(np.linalg.norm(b - a, axis=1) / 0.5)).astype(int)   # 0.5 mm samples
                t = np.concatenate([np.arange(k) / k for k in n])
                e = np.repeat(np.arange(len(l)), n)
                self._outer_tree = cKDTree(a[e] + t[:, None] * (b[e] - a[e]))
        if self._outer_tree is None:
            return np.full(len(points), np.inf)
        return self._outer_tree.query(np.asarray(points, np.float64))[0]

    def face_normals(self) -> np.ndarray:
        """Unit face normals (M,3) of the scan (cached)."""
        if self._fn is None:
            e1 = self.V[self.F[:, 1]] - self.V[self.F[:, 0]]
            e2 = self.V[self.F[:, 2]] - self.V[self.F[:, 0]]
            n = np.cross(e1, e2)
            self._fn = n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
        return self._fn

    def heat(self) -> HeatGeodesics:
        if self._heat is None:
            V, F = geodesic_domain(self.V, self.F, self.params.max_loop_mm, self.mouth_corners)
            self._domain = (V, F)
            self._heat = HeatGeodesics(V, F, t_mm2=self.params.heat_t_mm2)
        return self._heat

    def distances(self, vertex: int) -> np.ndarray:
        return self.heat().distances([vertex])[: len(self.V)]


def _components(F: np.ndarray, n: int) -> np.ndarray:
    from scipy.sparse.csgraph import connected_components
    import scipy.sparse as sp
    A = sp.coo_matrix((np.ones(len(F) * 3), (F.reshape(-1), np.roll(F, 1, 1).reshape(-1))), shape=(n, n))
    return connected_components(A, directed=False)[1]


# ----------------------------------------------------------------------------- landmarks


def select_landmarks(scan: ScanSide, scan_lm: dict[str, np.ndarray], proto: Prototype, params: Params,
                     notes: list[str]) -> tuple[list[str], list[str]]:
    """The configured landmarks usable for this scan: present on both, on the scan surface,
    in the scan's main connected piece, consistent with a similarity of the prototype's
    (worst offenders dropped one by one). Returns (used, missing) names; RegistrationError
    below ``params.min_landmarks``."""
    missing = []
    used = []
    for n in params.landmarks:
        if n not in proto.landmarks:
            missing.append(n)
            notes.append(f"landmark {n}: not on the prototype")
        elif n not in scan_lm:
            missing.append(n)
            notes.append(f"landmark {n}: absent from the scan's landmarks")
        else:
            used.append(n)
    if used:
        P = np.array([scan_lm[n] for n in used])
        d2, tri, _ = scan.query.query(P)
        comp = scan.components[scan.F[tri, 0]]
        main = np.bincount(comp).argmax()
        keep = []
        for n, d, c in zip(used, np.sqrt(d2), comp):
            if d > params.landmark_tolerance_mm:
                missing.append(n)
                notes.append(f"landmark {n}: {d:.1f} mm off the scan surface, dropped")
            elif c != main:
                missing.append(n)
                notes.append(f"landmark {n}: on a piece of the scan disconnected from the others, dropped")
            else:
                keep.append(n)
        used = keep
    if len(used) >= 2:
        # two landmarks at (nearly) the same point (a landmarker or snapping slip): which one is
        # right is unknown, both dropped
        P = np.array([scan_lm[n] for n in used])
        dd = np.linalg.norm(P[:, None] - P[None], axis=2) + np.eye(len(used)) * 1e9
        bad = set()
        for i, j in zip(*np.nonzero(np.triu(dd < params.coincide_mm))):
            bad |= {used[i], used[j]}
            notes.append(f"landmarks {used[i]} and {used[j]} coincide ({dd[i, j]:.2f} mm apart), both dropped")
        missing.extend(n for n in used if n in bad)
        used = [n for n in used if n not in bad]
    if len(used) >= 4:
        # two landmarks swapped (left/right mix-up): exchanging them fits a similarity far better
        src = proto.vertices[[proto.landmarks[n] for n in used]]
        dst = np.array([scan_lm[n] for n in used])

        def rms(d):
            s, R, t = similarity(src, d)
            return float(np.sqrt(((src @ R.T * s + t - d) ** 2).sum(1).mean()))

        base = rms(dst)
        best, pair = base, None
        for i in range(len(used)):
            for j in range(i + 1, len(used)):
                d = dst.copy()
                d[[i, j]] = d[[j, i]]
                r = rms(d)
                if r < best:
                    best, pair = r, (i, j)
        if pair is not None and best < 0.5 * base and base > 4.0:
            names = [used[pair[0]], used[pair[1]]]
            notes.append(f"landmarks {names[0]} and {names[1]} look swapped (a similarity fits with RMS "
                         f"{best:.1f} mm swapped, {base:.1f} mm as given), both dropped")
            missing.extend(names)
            used = [n for n in used if n not in names]
    while len(used) >= max(params.min_landmarks, 4):
        src = proto.vertices[[proto.landmarks[n] for n in used]]
        dst = np.array([scan_lm[n] for n in used])
        s, R, t = similarity(src, dst)
        res = np.linalg.norm(src @ R.T * s + t - dst, axis=1)
        worst = int(np.argmax(res))
        if res[worst] <= params.outlier_landmark_mm:
            break
        notes.append(f"landmark {used[worst]}: {res[worst]:.1f} mm from the similarity-aligned prototype's "
                     "(contradicts the others), dropped")
        missing.append(used.pop(worst))
    if params.min_landmarks <= len(used) < 8:
        notes.append(f"registered from only {len(used)} landmarks: the landmark warp is weakly constrained, "
                     "the dense refinement does the rest; check the result")
    if len(used) < params.min_landmarks:
        raise RegistrationError(f"only {len(used)} usable landmarks ({', '.join(used) or 'none'}), "
                                f"need at least {params.min_landmarks}; " + "; ".join(notes))
    return used, missing


# ----------------------------------------------------------------------------- candidates


def euclidean_candidate(scan: ScanSide, proto: Prototype, used, scan_lm, params: Params):
    """Euclidean TPS warp of the prototype onto the landmarks; closest points.
    Returns (warped (P,3), closest (P,3), squared distance (P,), triangle (P,))."""
    src = proto.vertices[[proto.landmarks[n] for n in used]]
    dst = np.array([scan_lm[n] for n in used])
    check_landmarks(dst, 5.0, "scan landmarks")
    check_landmarks(src, 5.0, "prototype landmarks")
    W = tps_warp(src, dst, params.smoothing)(proto.vertices)
    d2, tri, bary = scan.query.query(W)
    return W, on_surface(scan.V, scan.F, tri, bary), d2, tri


def embedding_candidate(scan: ScanSide, proto: Prototype, triple, used, scan_lm, params: Params,
                        cache: dict):
    """One geodesic embedding: TPS in the embedding, closest point there, mapped back to R³.

    Returns (candidate (P,3), conditioning (P,) = min over the two meshes, triangle (P,))."""
    lm_vertex = {}
    Ds = []
    for n in triple:
        if n not in cache:
            v = int(scan.query.query(np.asarray(scan_lm[n])[None])[1][0])
            # source: the nearest vertex of the landmark's triangle
            corners = scan.F[v]
            j = corners[np.argmin(np.linalg.norm(scan.V[corners] - scan_lm[n], axis=1))]
            cache[n] = scan.distances(int(j))
        Ds.append(cache[n])
        lm_vertex[n] = True
    Ds = np.stack(Ds, 1)                                    # (N,3)
    Dp = np.stack([proto.distances(n, params.proto_geodesics, params.heat_t_mm2) for n in triple], 1)  # (P,3)
    if not np.isfinite(Ds).all():
        raise RegistrationError(f"geodesics from landmarks {triple} do not reach the whole scan")
    # landmarks in embedding space: scan side interpolated at the landmark's surface point
    pts = np.array([scan_lm[n] for n in used])
    _, tri, bary = scan.query.query(pts)
    dst = on_surface(Ds, scan.F, tri, bary)
    src = Dp[[proto.landmarks[n] for n in used]]
    check_landmarks(dst, 2.0, f"scan landmarks in the embedding {triple}")
    Q = tps_warp(src, dst, params.smoothing)(Dp)
    emb = SurfaceQuery(Ds, scan.F)
    _, etri, ebary = emb.query(Q)
    cand = on_surface(scan.V, scan.F, etri, ebary)
    key = (tuple(triple), params.proto_geodesics, params.heat_t_mm2)
    if key not in proto._cond:
        cf = conditioning(proto.vertices, proto.faces, Dp)
        area = np.linalg.norm(np.cross(*(proto.vertices[proto.faces[:, 1:]] - proto.vertices[proto.faces[:, :1]]).transpose(1, 0, 2)), axis=1)
        proto._cond[key] = vertex_average(cf, proto.faces, len(proto.vertices), area)
    cs = conditioning(scan.V, scan.F, Ds)
    return cand, np.minimum(proto._cond[key], cs[etri]), etri


# ----------------------------------------------------------------------------- the methods


def register(scan_vertices: np.ndarray, scan_faces: np.ndarray, scan_landmarks: dict[str, np.ndarray],
             proto: Prototype, params: Params | None = None, scan: ScanSide | None = None,
             start: np.ndarray | None = None, scan_colors: np.ndarray | None = None) -> Registration:
    """Register ``proto`` onto the scan (vertices (N,3) mm, faces (M,3), landmarks {name: (3,)}).

    ``scan_colors`` (N,3) per-vertex RGB in [0, 1] (or [0, 255]), optional: with
    ``params.brow_weight`` > 0 the dense refinement also holds the eyebrows found in it
    (:mod:`facepipe.cues.brows`).

    ``params.method`` picks the method (module doc). ``start`` (P,3) mm, methods ``dense``
    and ``geodesic`` with ``refine = "arap"``: the dense refinement starts from this placement
    (e.g. an earlier registration of the same scan) instead of the method's candidates; its rows
    that are not finite keep the candidates'. Raises RegistrationError when the landmarks
    cannot define a registration (too few usable, degenerate).
    """
    params = params or Params()
    t0 = time.perf_counter()
    scan = scan or ScanSide(scan_vertices, scan_faces, params)
    notes: list[str] = []
    used, missing = select_landmarks(scan, scan_landmarks, proto, params, notes)
    if scan._heat is None and "48" in used and "54" in used:
        scan.mouth_corners = np.array([scan_landmarks["48"], scan_landmarks["54"]], np.float64)
    P = len(proto.vertices)
    try:
        W, Ce, d2e, trie = euclidean_candidate(scan, proto, used, scan_landmarks, params)
    except DegenerateLandmarks as e:
        raise RegistrationError(str(e)) from None
    cands = {"euclidean": Ce}
    method = params.method
    nan = np.full(P, np.nan)

    def triples():
        out = []
        for tr in params.triples:
            if all(n in used for n in tr):
                out.append(tuple(tr))
            else:
                notes.append(f"embedding {'/'.join(tr)}: a landmark is missing, embedding skipped")
        return out

    cache: dict = {}
    if method == "euclidean":
        X, spread, d2, tri = Ce, nan, d2e, trie
        flags = _missing_flags(scan, d2, tri, params)
        X = np.where(flags[:, None] > 0, W, X)
    elif method.startswith("embedding:"):
        k = int(method.split(":")[1])
        tr = tuple(params.triples[k])
        if not all(n in used for n in tr):
            raise RegistrationError(f"embedding {'/'.join(tr)}: a landmark is missing")
        X, _, tri = embedding_candidate(scan, proto, tr, used, scan_landmarks, params, cache)
        cands["/".join(tr)] = X
        spread = nan
        flags = _missing_flags(scan, d2e, trie, params)
    elif method == "paper":
        C = [Ce]
        for tr in triples():
            c, _, _ = embedding_candidate(scan, proto, tr, used, scan_landmarks, params, cache)
            cands["/".join(tr)] = c
            C.append(c)
        C = np.stack(C, 1)
        M = geometric_median(C)
        d2, tri, bary = scan.query.query(M)
        X = on_surface(scan.V, scan.F, tri, bary)
        spread = np.sqrt((np.linalg.norm(C - M[:, None], axis=2) ** 2).mean(1))
        flags = _missing_flags(scan, d2e, trie, params)
    elif method in ("dense", "geodesic"):
        trs = triples() if method == "geodesic" else []
        X, spread, flags, W = _geodesic(scan, proto, used, scan_landmarks, params, W, Ce, cands, cache, trs)
        if start is not None:
            start = np.asarray(start, np.float64)
            if start.shape != X.shape:
                raise ValueError(f"start must be ({P}, 3) like the prototype's vertices, got {start.shape}")
            X = np.where(np.isfinite(start).all(1)[:, None], start, X)
        if params.refine == "arap":
            if params.brow_gate_mm > 0:
                # the refinement without the brows; the brows searched near its result and used
                # (a second refinement from the same start) only where a brow as a whole sits
                # more than brow_gate_mm off along the face's up axis
                X1, flags1 = _arap(scan, proto, used, scan_landmarks, params, X, flags)
                extra = _colour_cues(scan, proto, used, scan_landmarks, params, X1, scan_colors, notes,
                                     params.brow_gate_mm)
                X, flags = _arap(scan, proto, used, scan_landmarks, params, X, flags, extra) if extra else (X1, flags1)
            else:
                extra = _colour_cues(scan, proto, used, scan_landmarks, params, X, scan_colors, notes, 0.0)
                X, flags = _arap(scan, proto, used, scan_landmarks, params, X, flags, extra)
        d2 = np.zeros(P)
    elif method == "rigid_icp":
        src = proto.vertices[[proto.landmarks[n] for n in used]]
        dst = np.array([scan_landmarks[n] for n in used])
        s, R, t = similarity(src, dst)
        V0 = proto.vertices @ R.T * s + t
        V1 = V0
        for _ in range(30):        # point-to-surface rigid ICP; pairs farther than 10 mm ignored
            d2, tri, bary = scan.query.query(V1)
            near = d2 < 100.0
            if near.sum() < 10:
                break
            _, R2, t2 = _rigid(V1[near], on_surface(scan.V, scan.F, tri[near], bary[near]))
            V1 = V1 @ R2.T + t2
        d2, tri, bary = scan.query.query(V1)
        X = on_surface(scan.V, scan.F, tri, bary)
        flags = _missing_flags(scan, d2, tri, params)
        X = np.where(flags[:, None] > 0, V1, X)
        spread = nan
    else:
        raise ValueError(f"unknown registration method {method!r} (expected one of {METHODS} or embedding:K)")
    d2x, trix, baryx = scan.query.query(X)
    dist = np.sqrt(d2x)
    conf = _confidence(flags, spread, params, scan.outer_border_distance(on_surface(scan.V, scan.F, trix, baryx)))
    return Registration(X, dist, spread, flags, conf, used, missing, notes, cands, time.perf_counter() - t0)


def _missing_flags(scan: ScanSide, d2: np.ndarray, tri: np.ndarray, params: Params) -> np.ndarray:
    """FLAG_MISSING where the warped vertex is farther than ``missing_mm`` from the scan or
    its closest point lies on a border triangle (the scan ends there) more than
    ``missing_mm / 2`` away."""
    far = np.sqrt(d2) > params.missing_mm
    edge = scan.border_face[tri] & (np.sqrt(d2) > 0.5 * params.missing_mm)
    return np.where(far | edge, FLAG_MISSING, 0).astype(np.uint8)


def _beyond(scan: ScanSide, points: np.ndarray, tri: np.ndarray, bary: np.ndarray, params: Params) -> np.ndarray:
    """(P,) bool, ``params.border == "beyond"``: the vertices ``points`` (P,3) whose closest
    scan point (``tri``, ``bary``) is clamped onto the scan's boundary with the vertex off it
    sideways (:func:`~facepipe.geom.surface.beyond_boundary`). Their closest point is
    no correspondence (the true point lies where the scan does not reach, or the vertex is
    a little off along the surface): snapping them pulls them inwards, towards the scan's
    middle, so they are not snapped, and carry no data term in the refinement. All False
    for ``border = "face"`` (before: they were snapped)."""
    if params.border != "beyond":
        return np.zeros(len(points), bool)
    C = on_surface(scan.V, scan.F, tri, bary)
    return beyond_boundary(points, C, tri, bary, scan.boundary_opposite, scan.face_normals())


def _confidence(flags: np.ndarray, spread: np.ndarray, params: Params,
                border_mm: np.ndarray | None = None) -> np.ndarray:
    """Per-vertex confidence (P,) in [0, 1]: 0 flagged; else exp(−(spread/agree_mm)²) (1 for
    one-candidate methods) times the border factor min(1, 0.25 + 0.75 d/border_confidence_mm),
    d (``border_mm`` (P,)) the distance (mm) of the vertex's scan point to the scan's outer
    border: near the crop the closest points are clamp-biased and the scanned face may go on
    past the cleaned one (8 sample scans, the stage default scored by the bench: mean error
    1.6 mm farther than 20 mm from the border, 2.4 at 10-20 mm, 3.0-3.5 mm within 6 mm)."""
    s = np.nan_to_num(spread, nan=0.0)
    c = np.exp(-(s / params.agree_mm) ** 2)
    if border_mm is not None and params.border_confidence_mm > 0:
        c = c * np.minimum(1.0, 0.25 + 0.75 * np.asarray(border_mm) / params.border_confidence_mm)
    return np.where(flags > 0, 0.0, c).astype(np.float32)


def rest_similarity(proto: Prototype, used, scan_lm, params: Params) -> tuple[float, np.ndarray, np.ndarray]:
    """The similarity (s, R, t) placing the prototype as the refinement's rest shape: Umeyama
    on the used landmarks that are also in ``params.rest_landmarks`` (the eye corners and the
    nose, which expressions move least), on all used landmarks when fewer than 4 of those are
    present. Aligning on all 13 lets the expression into the scale: a wide-open jaw (chin and
    lower lip 20-40 mm down) inflated it by up to 13 % on the sample scans (1.13 against ~1.02
    over the whole true surface), and the ARAP refinement then kept the whole face that much
    too large (cheeks and forehead pushed outwards)."""
    stable = [n for n in used if n in params.rest_landmarks]
    names = stable if len(stable) >= 4 else list(used)
    return similarity(proto.vertices[[proto.landmarks[n] for n in names]], np.array([scan_lm[n] for n in names]))


def _vertex_colours(scan: ScanSide, colors: np.ndarray | None, notes: list[str], cue: str) -> np.ndarray | None:
    """The scan's per-vertex colours (V,>=3) for a colour cue, or None (no colour, or colours
    that do not match the scan's vertices: noted in ``notes`` under the cue's name)."""
    if colors is None:
        return None
    colors = np.asarray(colors)
    if colors.ndim != 2 or len(colors) != len(scan.V) or colors.shape[1] < 3:
        notes.append(f"{cue}: scan colours of shape {colors.shape} do not match its {len(scan.V)} vertices, not used")
        return None
    return colors


def _colour_cues(scan: ScanSide, proto: Prototype, used, scan_lm, params: Params, X: np.ndarray,
                 colors: np.ndarray | None, notes: list[str], gate_mm: float) -> dict[str, tuple[np.ndarray, float]]:
    """The extra soft landmarks found in the scan's colour near their places in ``X`` (P,3):
    the eyebrows (:func:`_brows`, with its ``gate_mm``) and the lips' outer border
    (:func:`_lips`), {name: (position (3,) mm, weight)}."""
    extra = _brows(scan, proto, used, scan_lm, params, X, colors, notes, gate_mm=gate_mm)
    extra.update(_lips(scan, proto, used, scan_lm, params, X, colors, notes))
    return extra


def _brows(scan: ScanSide, proto: Prototype, used, scan_lm, params: Params, X: np.ndarray,
           colors: np.ndarray | None, notes: list[str], gate_mm: float = 0.0) -> dict[str, tuple[np.ndarray, float]]:
    """The eyebrow points found in the scan's colour near their places in ``X`` (P,3) (the
    refinement's start), as extra landmarks {name: (position (3,) mm, weight)}; empty without
    colour, with ``brow_weight`` 0, or where the prototype has no brow landmarks. The names
    already among the used (annotated) landmarks are not searched."""
    from facepipe.cues.brows import BROW_NAMES, detect_brows, luminance

    names = [n for n in BROW_NAMES if n in proto.landmarks and n not in used]
    if params.brow_weight <= 0 or not names:
        return {}
    colors = _vertex_colours(scan, colors, notes, "brows")
    if colors is None:
        return {}
    _, R, _ = rest_similarity(proto, used, scan_lm, params)        # the prototype's axes: x left, y up
    pts, contrast = detect_brows(scan.query, luminance(colors), X[[proto.landmarks[n] for n in names]],
                                 R[:, 1], R[:, 0])
    n_found = int(np.isfinite(pts).all(1).sum())
    gated = ""
    if gate_mm > 0:                  # per brow (the points of one half): keep it only if it sits off as a whole
        X_b = X[[proto.landmarks[n] for n in names]]
        shift = ((pts - X_b) * R[:, 1]).sum(1)
        half = np.arange(len(names)) < len(names) // 2
        for h in (half, ~half):
            f = h & np.isfinite(shift)
            if f.any() and abs(float(np.median(shift[f]))) < gate_mm:
                pts[h] = np.nan
        gated = f"; a brow within {gate_mm:g} mm of the refinement's along the face's up axis is not used"
    found = {n: (p, params.brow_weight) for n, p in zip(names, pts) if np.isfinite(p).all()}
    notes.append(f"brows from the scan's colour: {n_found} of {len(names)} points found, used "
                 f"{', '.join(found) or 'none'}{gated}")
    return found


def _lips(scan: ScanSide, proto: Prototype, used, scan_lm, params: Params, X: np.ndarray,
          colors: np.ndarray | None, notes: list[str]) -> dict[str, tuple[np.ndarray, float]]:
    """The lips' outer border points (prototype landmarks 49-53, 55-59 that are not among the
    used ones) found in the scan's colour near their places in ``X`` (P,3) (the refinement's
    result; :func:`facepipe.cues.lips.detect_lips`), as extra landmarks {name: (position
    (3,) mm, ``lip_weight``)}. A lip (upper or lower) is used only where the median shift of
    its found points along their lines exceeds ``lip_gate_mm`` (the search errs ~1.7 mm per
    point: a lip the geometry already placed is left alone); the used lip's inner contour
    (61-63 above, 65-67 below) is then held at its place in ``X`` with the same weight. Empty
    without colour, with ``lip_weight`` 0, or where the prototype has no such landmarks."""
    from facepipe.cues.lips import LOWER_LIP, UPPER_LIP, detect_lips, redness

    if params.lip_weight <= 0:
        return {}
    colors = _vertex_colours(scan, colors, notes, "lips")
    if colors is None:
        return {}
    _, R, _ = rest_similarity(proto, used, scan_lm, params)        # the prototype's axes: x left, y up
    red = redness(colors)
    found, n_found, n_all = {}, 0, 0
    inner_of = {UPPER_LIP: ("61", "62", "63"), LOWER_LIP: ("65", "66", "67")}
    for lip, sign in ((UPPER_LIP, 1.0), (LOWER_LIP, -1.0)):
        names = [n for n in lip if n in proto.landmarks and n not in used]
        if not names:
            continue
        pred = X[[proto.landmarks[n] for n in names]]
        pts, _ = detect_lips(scan.query, red, pred, sign * R[:, 1], R[:, 0])
        ok = np.isfinite(pts).all(1)
        n_found += int(ok.sum())
        n_all += len(names)
        if ok.any() and abs(float(np.median(((pts[ok] - pred[ok]) * (sign * R[:, 1])).sum(1)))) > params.lip_gate_mm:
            found.update({n: (p, params.lip_weight) for n, p, o in zip(names, pts, ok) if o})
            # the lip's inner contour held where the refinement put it: the colour border moves
            # the outer edge, not the whole lip (on james the inner points followed it, 2-4 mm off)
            inner = [n for n in inner_of[lip] if n in proto.landmarks and n not in used]
            found.update({n: (X[proto.landmarks[n]], params.lip_weight) for n in inner})
    notes.append(f"lips from the scan's colour: {n_found} of {n_all} points found, used {', '.join(found) or 'none'}"
                 f" (a lip within {params.lip_gate_mm:g} mm of the refinement's along its lines is not used)")
    return found


def _stretch_mask(proto: Prototype, params: Params) -> np.ndarray | None:
    """(P,) bool: the prototype vertices whose ARAP local step may stretch
    (``arap_stretch_limit``): those below the prototype landmark ``arap_stretch_below`` along
    the prototype's up axis (y; "33", the nose's base: the mouth, cheeks and jaw, which
    expressions stretch); "" : every vertex. A name the prototype lacks: ValueError."""
    name = params.arap_stretch_below
    if not name:
        return None
    v = proto.output_landmarks.get(name, proto.landmarks.get(name))
    if v is None:
        raise ValueError(f"arap_stretch_below: the prototype has no landmark {name!r}")
    return proto.vertices[:, 1] < proto.vertices[v, 1]


def _arap(scan: ScanSide, proto: Prototype, used, scan_lm, params: Params, start: np.ndarray, flags: np.ndarray,
          extra: dict[str, tuple[np.ndarray, float]] | None = None):
    """Dense ARAP refinement (:func:`facepipe.register.refine.arap_refine`) from ``start``
    (P,3), the rest shape the prototype similarity-aligned to the stable landmarks
    (:func:`rest_similarity`); then every
    vertex with the scan under it snapped onto the scan surface, the others (FLAG_MISSING:
    farther than ``missing_mm`` from the scan, or off its border) placed by the deformation
    alone. ``extra`` {name: (position (3,), weight)}: further soft landmarks (the brows found in
    the colour), beside the used ones of weight ``arap_landmark_weight``. Returns (X (P,3),
    flags (P,) with FLAG_MISSING recomputed, FLAG_DISAGREE kept)."""
    from facepipe.register.refine import RefineParams, arap_refine
    extra = extra or {}
    li = np.array([proto.landmarks[n] for n in used] + [proto.landmarks[n] for n in extra])
    lp = np.array([scan_lm[n] for n in used] + [p for p, _ in extra.values()]).reshape(-1, 3)
    lw = np.array([params.arap_landmark_weight] * len(used) + [w for _, w in extra.values()])
    s, R, t = rest_similarity(proto, used, scan_lm, params)
    rest = proto.vertices @ R.T * s + t
    rp = RefineParams(schedule=tuple(params.arap_schedule), iterations=params.arap_iterations,
                      landmark_weight=params.arap_landmark_weight, prior_weight=params.arap_prior_weight,
                      robust_mm=params.arap_robust_mm, area_weights=params.arap_area_weights,
                      symmetric_weight=params.arap_symmetric_weight,
                      symmetric_samples=params.arap_symmetric_samples,
                      stretch_limit=params.arap_stretch_limit, stretch_levels=params.arap_stretch_levels)
    beyond = params.border == "beyond"
    Y, _, C, tri = arap_refine(scan.query, scan.face_normals(), scan.border_face, rest, proto.faces, start, li, lp,
                               rp, solver=proto.arap_solver(rest, params.arap_weights),
                               boundary_opposite=scan.boundary_opposite if beyond else None, lm_weight=lw,
                               stretch_mask=_stretch_mask(proto, params))
    d2, tri, bary = scan.query.query(Y)
    C = on_surface(scan.V, scan.F, tri, bary)
    miss = _missing_flags(scan, d2, tri, params)
    flags = (flags & FLAG_DISAGREE) | miss
    X = np.where(((flags > 0) | _beyond(scan, Y, tri, bary, params))[:, None], Y, C)
    return X, flags


def _geodesic(scan, proto, used, scan_lm, params: Params, W, Ce, cands, cache, triples):
    """Methods ``dense`` (``triples`` empty) and ``geodesic`` before the refinement (module
    doc, steps 1-4). Returns (X, spread, flags, final warp)."""
    P = len(proto.vertices)
    C = [Ce]
    w = [np.full(P, params.euclid_weight)]
    for tr in triples:
        c, cond, _ = embedding_candidate(scan, proto, tr, used, scan_lm, params, cache)
        cands["/".join(tr)] = c
        C.append(c)
        if params.gate == "hard":
            w.append(np.where(cond >= params.min_condition, 1.0, 0.0))
        else:
            w.append(np.where(cond >= params.min_condition, cond ** 2, 0.0))
    C = np.stack(C, 1)
    w = np.stack(w, 1)
    X, wf = biweight(C, w, Ce.copy(), params.agree_mm)
    tot = np.maximum(wf.sum(1), 1e-12)
    spread = np.sqrt((wf * np.linalg.norm(C - X[:, None], axis=2) ** 2).sum(1) / tot)
    n_agree = (wf > 1e-3 * w.max()).sum(1)
    lm_idx = np.array([proto.landmarks[n] for n in used])
    lm_dst = np.array([scan_lm[n] for n in used])
    good = (n_agree >= 2) & (spread < params.agree_mm)
    Y = X
    for _ in range(params.refine_rounds):
        cand_idx = np.flatnonzero(good)
        cand_idx = cand_idx[~np.isin(cand_idx, lm_idx)]
        sel = cand_idx[farthest_points(proto.vertices[cand_idx], params.refine_anchors, [0])] if len(cand_idx) else cand_idx
        src = np.concatenate([proto.vertices[lm_idx], proto.vertices[sel]])
        dst = np.concatenate([lm_dst, Y[sel]])
        W = tps_warp(src, dst, params.refine_smoothing)(proto.vertices)
        d2, tri, bary = scan.query.query(W)
        off = _beyond(scan, W, tri, bary, params)
        Y = np.where(off[:, None], W, on_surface(scan.V, scan.F, tri, bary))
        flags = _missing_flags(scan, d2, tri, params)
        good = ~off & ((flags == 0) & (np.linalg.norm(Y - X, axis=1) < params.agree_mm) | ((flags == 0) & (n_agree == 0)))
    flags = flags | np.where(spread > params.disagree_mm, FLAG_DISAGREE, 0).astype(np.uint8)
    Y = np.where((flags & FLAG_MISSING)[:, None] > 0, W, Y)
    return Y, spread, flags, W
