"""Dense non-rigid refinement of a registration (the project's addition to paper §3.1, step 1).

:func:`arap_refine` deforms the prototype onto the scan from an initial placement (the
landmark TPS warp, or the combined candidates): an as-rigid-as-possible (ARAP) deformation
of the prototype surface, alternated with closest surface points, in a coarse-to-fine
stiffness schedule. Energy (all lengths mm) over the deformed prototype vertices Y (P,3):

    E(Y, R) = Σ_i a_i ρ_i [ (n_i·(y_i − c_i))² + ε |y_i − c_i|² ]        closest points c_i
            + λ Σ_(i,j) w_ij |(y_i − y_j) − ½(R_i + R_j)(x_i − x_j)|²     ARAP on the rest shape x
            + μ Σ_l |y_l − L_l|²                                           landmarks, soft
            + Σ_k b_k ρ_k [ (m_k·(ŷ_k − q_k))² + ε |ŷ_k − q_k|² ]         scan samples q_k (symmetric)

a_i: the vertex's Voronoi area (``area_weights``; else 1) and w_ij the edge's intrinsic
Delaunay cotangent weight (``ArapSolver(weighting="cotan")``; else 1), both scaled to mean 1,
so the energy is a surface integral rather than a sum over the prototype's very uneven
vertices (Voronoi areas 0.06-195 mm²: the decimation kept the mesh fine around the
landmarks). n_i: the scan's normal at c_i (point-to-plane: the surface may slide tangentially under the
prototype, the prior decides where), ε: a small point-to-point share. ρ_i: robust weights
(Tukey biweight of |y_i − c_i| with scale ``robust_mm``, times 0 where the normals are
incompatible, where c_i is on the scan's border with y_i off it, or where the prototype
vertex is excluded from the data term, e.g. the prototype's inward-rolled inner lips). x:
the prototype similarity-aligned to the landmarks (scale included, so an identity of a
different size is not a stretch). The local step (R_i per vertex, SVD of the one-ring's
covariance) and the global step (one sparse 3P×3P solve, SuperLU) alternate; λ falls
through ``schedule``. Vertices with no data (no scan under them) are placed by the
deformation alone: ARAP carries them along with their registered neighbours.

The last line is the symmetric (scan-to-prototype) data term (``symmetric_weight`` > 0,
:class:`ScanToPrototype`): ŷ_k is the closest point of scan sample q_k on the deformed
prototype's surface (barycentric in its triangle, so linear in Y), m_k the scan's normal
there, b_k the sample's scan area on the prototype term's scale. With the one-sided term
alone a prototype that slid or shrank along the scan still lies on it; the scan samples
left uncovered then pull it back over them.
"""

from __future__ import annotations

from dataclasses import dataclass

import igl
import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from facepipe.geom.triangles import face_cross, face_normals
from facepipe.geom.surface import SurfaceQuery, beyond_boundary, on_surface


@dataclass
class RefineParams:
    """schedule: ARAP stiffnesses λ, coarse to fine (per edge, relative to a data vertex's weight 1);
    iterations: alternations per stiffness. landmark_weight: μ. robust_mm: Tukey scale of
    the closest-point distance. max_angle_deg: normal compatibility. point_weight: ε.
    area_weights: weight each vertex's closest-point term by its Voronoi area (a_i).
    symmetric_weight: weight of the scan-to-prototype term relative to the prototype-to-scan
    one (0: off); symmetric_samples: scan vertices used as its samples. stretch_limit: in the
    last ``stretch_levels`` stiffnesses of the schedule, the local step allows each vertex a
    principal stretch up to e^±stretch_limit (:meth:`ArapSolver.local_maps`; where
    :func:`arap_refine`'s ``stretch_mask`` says; 0: rotations only, plain ARAP)."""

    schedule: tuple[float, ...] = (30.0, 10.0, 4.0, 2.0, 1.0)
    iterations: int = 3
    landmark_weight: float = 5.0
    robust_mm: float = 10.0
    max_angle_deg: float = 60.0
    point_weight: float = 0.1
    prior_weight: float = 0.05
    area_weights: bool = False
    symmetric_weight: float = 0.0
    symmetric_samples: int = 2000
    stretch_limit: float = 0.0
    stretch_levels: int = 2


def edges_of(faces: np.ndarray) -> np.ndarray:
    """Unique undirected edges (E,2) of a triangle mesh (faces (T,3))."""
    F = np.asarray(faces, np.int64)
    e = np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]])
    e = np.sort(e, 1)
    return np.unique(e, axis=0)


def vertex_normals(V: np.ndarray, F: np.ndarray) -> np.ndarray:
    """Area-weighted vertex normals (N,3), unit where the faces' normal sum is at least 1e-12
    long; a shorter sum (faces that cancel, collapsed faces) stays that short, so its
    point-to-plane rows carry almost no weight (``geom.triangles.vertex_normals`` would
    normalise it to a unit vector of rounding noise)."""
    fn = face_cross(V, F)
    n = np.zeros_like(V)
    for k in range(3):
        np.add.at(n, F[:, k], fn)
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)


def _polar(S: np.ndarray) -> np.ndarray:
    """The rotations (P,3,3) of the polar decompositions of S (P,3,3) (SVD, reflections flipped)."""
    U, _, Vt = np.linalg.svd(S)
    R = U @ Vt
    neg = np.linalg.det(R) < 0
    if neg.any():
        U[neg, :, -1] *= -1
        R[neg] = U[neg] @ Vt[neg]
    return R


class ArapSolver:
    """ARAP of a fixed mesh (rest vertices (P,3) mm, faces (T,3)): the edge structure and
    the weighted Laplacian built once (``weighting`` "uniform": every mesh edge 1; "cotan":
    intrinsic Delaunay cotangent weights, scaled to mean 1, edges of weight 0 dropped; ``area``
    (P,): Voronoi vertex areas scaled to mean 1); :meth:`solve` does the global step for given data
    weights/targets/normals, :meth:`rotations` the local step."""

    def __init__(self, rest: np.ndarray, faces: np.ndarray, weighting: str = "uniform"):
        self.X = np.asarray(rest, np.float64)
        self.F = np.asarray(faces, np.int64)
        self.P = len(self.X)
        P = self.P
        self.weighting = weighting
        if weighting == "cotan":
            # intrinsic Delaunay cotangent weights (never negative on slivers), scaled to mean 1
            C = igl.intrinsic_delaunay_cotmatrix(self.X, self.F)
            C = sp.triu(sp.csr_matrix(C[0] if isinstance(C, tuple) else C), k=1).tocoo()
            keep = C.data > 1e-9 * np.abs(C.data).max()        # a right angle's cotangent is 0
            self.E = np.stack([C.row[keep], C.col[keep]], 1).astype(np.int64)
            w = C.data[keep] / C.data[keep].mean()
        elif weighting == "uniform":
            self.E = edges_of(self.F)
            w = np.ones(len(self.E))
        else:
            raise ValueError(f"ARAP edge weighting must be uniform or cotan, got {weighting!r}")
        self.w = w
        i, j = self.E[:, 0], self.E[:, 1]
        # per-vertex area (Voronoi, scaled to mean 1): the data term's weight as a surface integral
        M = sp.csr_matrix(igl.massmatrix(self.X, self.F, igl.MASSMATRIX_TYPE_VORONOI)).diagonal()
        self.area = M / M.mean()
        A = sp.coo_matrix((w, (i, j)), shape=(P, P))
        A = (A + A.T).tocsr()
        self.L = (sp.diags(np.asarray(A.sum(1)).ravel()) - A).tocsr()      # graph Laplacian (P,P)
        self.L3 = sp.kron(self.L, sp.identity(3), format="csr")             # interleaved x,y,z
        self.e = self.X[i] - self.X[j]                                       # rest edges (E,3)
        self._rest_moments = None                                            # (P,3,3), :meth:`local_maps`
        # incidence (E,P): +1 at i, -1 at j
        self.B = sp.coo_matrix((np.concatenate([np.ones(len(i)), -np.ones(len(i))]),
                                (np.tile(np.arange(len(i)), 2), np.concatenate([i, j]))),
                               shape=(len(i), P)).tocsr()

    def with_rest(self, rest: np.ndarray) -> "ArapSolver":
        """A copy sharing the edge structure and Laplacian, with rest vertices ``rest`` (P,3)."""
        other = object.__new__(ArapSolver)
        other.__dict__.update(self.__dict__)
        other.X = np.asarray(rest, np.float64)
        other.e = other.X[self.E[:, 0]] - other.X[self.E[:, 1]]
        other._rest_moments = None
        return other

    def _one_ring_sum(self, C: np.ndarray) -> np.ndarray:
        """Per-vertex sums (P,3,3) of per-edge matrices C (E,3,3), each edge counted at both its ends."""
        S = np.zeros((self.P, 3, 3))
        np.add.at(S, self.E[:, 0], C)
        np.add.at(S, self.E[:, 1], C)
        return S

    def _covariance(self, Y: np.ndarray) -> np.ndarray:
        """Per-vertex one-ring covariances (P,3,3) Σ_e w_e d_e e_eᵀ of the deformed edges d (of Y
        (P,3)) against the rest edges e (every edge counted at both its ends)."""
        d = Y[self.E[:, 0]] - Y[self.E[:, 1]]
        return self._one_ring_sum(np.einsum("ea,eb->eab", d * self.w[:, None], self.e))   # w d e^T

    def rotations(self, Y: np.ndarray) -> np.ndarray:
        """Local step: per-vertex best rotations (P,3,3) mapping rest one-ring edges onto Y's."""
        return _polar(self._covariance(Y))

    def local_maps(self, Y: np.ndarray, stretch_limit: float = 0.0, mask: np.ndarray | None = None,
                   kappa: float = 0.1) -> np.ndarray:
        """Local step with stretch (P,3,3): where ``mask`` (P,) bool (None: everywhere) and
        ``stretch_limit`` > 0, each vertex's map is R·S, the polar decomposition of its one-ring's
        best linear map A = (Σ w d eᵀ + κ t R)(Σ w e eᵀ + κ t I)⁻¹ (t = trace(Σ w e eᵀ)/3: the
        one-ring is nearly flat, so its normal direction is held to the rotation R), with the
        principal stretches of S clamped to [e^-limit, e^limit] (``stretch_limit``: natural log);
        elsewhere ARAP's rotation R. A smooth stretch (an expression stretching the skin) then
        costs nothing locally: the energy penalises only its variation between neighbours."""
        Sc = self._covariance(Y)
        R = _polar(Sc)
        if stretch_limit <= 0:
            return R
        sel = np.ones(self.P, bool) if mask is None else np.asarray(mask, bool)
        if not sel.any():
            return R
        if self._rest_moments is None:       # Σ w e eᵀ of the rest edges: fixed for this rest shape
            self._rest_moments = self._one_ring_sum(np.einsum("ea,eb->eab", self.e * self.w[:, None], self.e))
        M, Sc, Rs = self._rest_moments[sel], Sc[sel], R[sel]
        t = kappa * np.trace(M, axis1=1, axis2=2)[:, None, None] / 3.0
        A = (Sc + t * Rs) @ np.linalg.inv(M + t * np.eye(3)[None])
        Rp = _polar(A)
        St = np.einsum("pba,pbc->pac", Rp, A)                                   # Rpᵀ A, symmetric stretch
        lam, Q = np.linalg.eigh(0.5 * (St + np.swapaxes(St, 1, 2)))
        lam = np.exp(np.clip(np.log(np.clip(lam, 1e-6, None)), -stretch_limit, stretch_limit))
        out = R.copy()
        out[sel] = Rp @ (Q * lam[:, None, :]) @ np.swapaxes(Q, 1, 2)
        return out

    def solve(self, R: np.ndarray, stiffness: float, data_w: np.ndarray, targets: np.ndarray,
              normals: np.ndarray, point_weight: float, lm_idx: np.ndarray, lm_pos: np.ndarray,
              lm_weight: float | np.ndarray, prior: np.ndarray | None = None, prior_weight: float = 0.0,
              x0: np.ndarray | None = None,
              extra: tuple[sp.spmatrix, np.ndarray] | None = None) -> np.ndarray:
        """Global step: the Y (P,3) minimising the energy for fixed rotations R (P,3,3);
        ``lm_weight``: one weight for every landmark or one per landmark (K,);
        ``prior`` (P,3) pulled towards with ``prior_weight``; ``x0`` (P,3): start of the
        iterative solve (None: a direct sparse solve)."""
        i, j = self.E[:, 0], self.E[:, 1]
        re = 0.5 * np.einsum("eab,eb->ea", R[i] + R[j], self.e)              # (E,3) rotated rest edges
        b = self.B.T @ (re * self.w[:, None])                                # (P,3)
        # data blocks ρ (n nᵀ + ε I) per vertex, interleaved
        N = normals
        blk = data_w[:, None, None] * (np.einsum("pa,pb->pab", N, N) + point_weight * np.eye(3)[None])
        rhs_d = np.einsum("pab,pb->pa", blk, targets)
        if prior is not None and prior_weight > 0:
            blk += prior_weight * np.eye(3)[None]
            rhs_d += prior_weight * prior
        lw = np.broadcast_to(np.asarray(lm_weight, np.float64), (len(lm_idx),))   # scalar or per landmark
        blk[lm_idx] += lw[:, None, None] * np.eye(3)[None]
        rhs_d[lm_idx] += lw[:, None] * lm_pos
        rows = (3 * np.arange(self.P)[:, None, None] + np.arange(3)[None, :, None]).repeat(3, 2)
        cols = (3 * np.arange(self.P)[:, None, None] + np.arange(3)[None, None, :]).repeat(3, 1)
        D = sp.coo_matrix((blk.ravel(), (rows.ravel(), cols.ravel())), shape=(3 * self.P, 3 * self.P))
        A = (stiffness * self.L3 + D + 1e-9 * sp.identity(3 * self.P)).tocsr()
        rhs = (stiffness * b + rhs_d).ravel()
        if extra is not None:
            A = (A + extra[0]).tocsr()
            rhs = rhs + extra[1]
        if x0 is None:
            return spla.spsolve(A.tocsc(), rhs).reshape(self.P, 3)
        # symmetric positive definite: conjugate gradients from the current shape (Jacobi
        # preconditioner), far cheaper than a fresh factorisation per alternation
        Minv = sp.diags(1.0 / A.diagonal())
        y, info = spla.cg(A, rhs, x0=np.asarray(x0, np.float64).ravel(), rtol=1e-8, maxiter=2000, M=Minv)
        if info != 0:
            y = spla.spsolve(A.tocsc(), rhs)
        return y.reshape(self.P, 3)


class ScanToPrototype:
    """The symmetric data term of the refinement: scan points pulling the deformed prototype.

    The prototype-to-scan term alone lets the prototype slide along the scan and leave parts
    of it uncovered (a shrunk prototype still lies on the scan); this term asks every scan
    sample (``samples`` scan vertices, evenly spread over the vertex list) to have the deformed
    prototype's surface near it: Σ_k b_k [(m_k·(Σ_a β_ka y_a − q_k))² + ε |Σ_a β_ka y_a − q_k|²],
    q_k the scan sample (mm), m_k its unit normal, β_k the barycentrics of its closest point
    on the deformed prototype's triangle. b_k: the sample's Voronoi area in units of the
    prototype's mean vertex area (so both data terms are surface integrals on one scale),
    times ``weight``, a Tukey weight of the distance and 0 where the normals are incompatible
    or where the closest point is clamped onto the prototype's boundary with the sample
    beyond it (the scan reaches farther than the prototype: no correspondence there)."""

    def __init__(self, scan_V: np.ndarray, scan_F: np.ndarray, proto_F: np.ndarray, proto_mean_area: float,
                 samples: int, weight: float):
        from facepipe.geom.surface import boundary_opposite
        V = np.asarray(scan_V, np.float64)
        F = np.asarray(scan_F, np.int64)
        area = sp.csr_matrix(igl.massmatrix(V, F, igl.MASSMATRIX_TYPE_VORONOI)).diagonal()
        used = np.zeros(len(V), bool)
        used[F.reshape(-1)] = True
        idx = np.flatnonzero(used)
        step = max(1, len(idx) // max(1, samples))
        keep = idx[::step]
        # each kept sample stands for the area of the `step` vertices around it in the list
        self.Q = V[keep]
        self.N = vertex_normals(V, F)[keep]
        self.b = weight * area[keep] * (area[idx].sum() / area[keep].sum()) / proto_mean_area
        self.PF = np.asarray(proto_F, np.int64)
        self.opposite = boundary_opposite(self.PF)

    def system(self, Y: np.ndarray, robust_mm: float, cos_max: float, point_weight: float):
        """(A (3P,3P) sparse, rhs (3P,)) of the term at the current deformed prototype Y (P,3),
        in the interleaved x,y,z layout of :meth:`ArapSolver.solve`."""
        P = len(Y)
        q = SurfaceQuery(Y, self.PF)
        d2, tri, bary = q.query(self.Q)
        C = on_surface(Y, self.PF, tri, bary)
        fn = face_normals(Y, self.PF)
        w = self.b * tukey(np.sqrt(d2), robust_mm)
        w[(fn[tri] * self.N).sum(1) < cos_max] = 0.0
        w[beyond_boundary(self.Q, C, tri, bary, self.opposite, fn)] = 0.0
        k = np.flatnonzero(w > 0)
        v, be, n, wk, qk = self.PF[tri[k]], bary[k], self.N[k], w[k], self.Q[k]
        blk = wk[:, None, None] * (np.einsum("ka,kb->kab", n, n) + point_weight * np.eye(3)[None])   # (K,3,3)
        bb = np.einsum("ka,kc->kac", be, be)                                                         # (K,3,3)
        vals = np.einsum("kac,krs->kacrs", bb, blk)                                                  # (K,a,c,r,s)
        r_idx = 3 * v[:, :, None, None, None] + np.arange(3)[None, None, None, :, None]
        c_idx = 3 * v[:, None, :, None, None] + np.arange(3)[None, None, None, None, :]
        r_idx, c_idx = np.broadcast_arrays(r_idx, c_idx, vals)[:2]
        A = sp.coo_matrix((vals.ravel(), (r_idx.ravel(), c_idx.ravel())), shape=(3 * P, 3 * P)).tocsr()
        bq = np.einsum("krs,ks->kr", blk, qk)                                                        # (K,3)
        rhs = np.zeros((P, 3))
        for a in range(3):
            np.add.at(rhs, v[:, a], be[:, a:a + 1] * bq)
        return A, rhs.ravel()


def tukey(r: np.ndarray, c: float) -> np.ndarray:
    """Tukey biweight (1 − (r/c)²)² for |r| < c, else 0."""
    return np.clip(1.0 - (r / c) ** 2, 0.0, None) ** 2


def arap_refine(scan_query: SurfaceQuery, scan_face_normals: np.ndarray, scan_border_face: np.ndarray,
                rest: np.ndarray, faces: np.ndarray, Y0: np.ndarray, lm_idx: np.ndarray, lm_pos: np.ndarray,
                params: RefineParams, exclude: np.ndarray | None = None, solver: ArapSolver | None = None,
                boundary_opposite: np.ndarray | None = None,
                lm_weight: np.ndarray | None = None,
                stretch_mask: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Deform the prototype (rest (P,3) mm, faces (T,3)) from ``Y0`` (P,3) onto the scan.

    scan_query: the scan's surface queries; scan_face_normals (M,3) unit; scan_border_face
    (M,) bool. lm_idx (K,) prototype vertices with scan positions lm_pos (K,3) (soft), each of
    weight ``lm_weight`` (K,) when given, else ``params.landmark_weight``.
    exclude (P,) bool: vertices never given a data term. boundary_opposite (M,3) bool
    (:func:`~facepipe.geom.surface.boundary_opposite` of the scan): when given, a vertex
    has no data term where its closest point is clamped onto the scan's boundary with the
    vertex beyond it (:func:`~facepipe.geom.surface.beyond_boundary`: the surface ends
    there, and the clamped point would pull the vertex inwards, towards the scan's middle);
    when None, where the closest point is on a border triangle more than 1 mm away.
    stretch_mask (P,) bool: the vertices whose local step may stretch (``params.stretch_limit``;
    None: all). Returns (Y (P,3) the deformed
    prototype (not snapped), final data weights (P,), closest points (P,3), their
    triangles (P,)).
    """
    S = solver or ArapSolver(rest, faces)
    Y = np.asarray(Y0, np.float64).copy()
    cos_max = np.cos(np.radians(params.max_angle_deg))
    excl = np.zeros(len(Y), bool) if exclude is None else np.asarray(exclude, bool)
    w = np.zeros(len(Y))
    sym = None
    if params.symmetric_weight > 0:
        pa = sp.csr_matrix(igl.massmatrix(S.X, S.F, igl.MASSMATRIX_TYPE_VORONOI)).diagonal().mean()
        sym = ScanToPrototype(scan_query.V, scan_query.F, S.F, pa, params.symmetric_samples, params.symmetric_weight)
    first_stretch = len(params.schedule) - params.stretch_levels
    for level, lam in enumerate(params.schedule):
        stretch = params.stretch_limit if level >= first_stretch else 0.0
        for _ in range(params.iterations):
            d2, tri, bary = scan_query.query(Y)
            C = on_surface(scan_query.V, scan_query.F, tri, bary)
            n_s = scan_face_normals[tri]
            n_p = vertex_normals(Y, S.F)
            d = np.sqrt(d2)
            w = tukey(d, params.robust_mm)
            w[(n_s * n_p).sum(1) < cos_max] = 0.0
            if boundary_opposite is not None:
                w[beyond_boundary(Y, C, tri, bary, boundary_opposite, scan_face_normals)] = 0.0
            else:
                w[scan_border_face[tri] & (d > 1.0)] = 0.0
            w[excl] = 0.0
            if params.area_weights:
                w = w * S.area
            R = S.local_maps(Y, stretch, stretch_mask) if stretch > 0 else S.rotations(Y)
            extra = sym.system(Y, params.robust_mm, cos_max, params.point_weight) if sym is not None else None
            Y = S.solve(R, lam, w, C, n_s, params.point_weight, lm_idx, lm_pos,
                        params.landmark_weight if lm_weight is None else lm_weight,
                        Y0, params.prior_weight, x0=Y, extra=extra)
    d2, tri, bary = scan_query.query(Y)
    C = on_surface(scan_query.V, scan_query.F, tri, bary)
    return Y, w, C, tri
