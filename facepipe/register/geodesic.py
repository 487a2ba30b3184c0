"""Geodesic distances on triangle meshes (paper §3.1, step 1: the geodesic distance representations).

Two solvers, both returning distances in mm (the mesh's units) at every vertex:

- :class:`HeatGeodesics`: the heat method (Crane et al. 2013) with its factorisations
  computed once per mesh and reused for every source. The Laplacian is the *intrinsic
  Delaunay* cotangent Laplacian (libigl ``intrinsic_delaunay_cotmatrix``), so slivers and
  very short edges (negative cotangent weights) do not upset it; the gradient and divergence
  use the mesh as it is. Used on the scans (about 10⁴ vertices).
- :func:`exact_geodesics`: exact polyhedral geodesics (libigl ``exact_geodesic``, the
  MMP/Surazhsky algorithm). Used on the coarse prototype, where the heat method is least
  accurate and the exact solver is cheap (1.6k vertices), and to measure the heat method.

:func:`geodesic_domain` makes the mesh the distances are computed on: small inner boundary
loops (the prototype's open mouth, a cleaned scan's separated lips, a left-over hole)
bridged by a fan of triangles, so paths cross the mouth on both meshes alike instead of
detouring around it on one of them.
"""

from __future__ import annotations

import igl
import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla


def geodesic_domain(vertices: np.ndarray, faces: np.ndarray, max_loop_mm: float,
                    mouth_corners: np.ndarray | None = None, corner_tol_mm: float = 12.0
                    ) -> tuple[np.ndarray, np.ndarray]:
    """The mesh with every boundary loop shorter than ``max_loop_mm`` bridged.

    vertices (N,3) mm, faces (M,3) int. The longest loop (the outer rim) is never bridged.
    ``mouth_corners`` (2,3) mm: a loop passing within ``corner_tol_mm`` of both is the mouth
    and is *zipped*: its two arcs between the corners are joined by a strip of triangles,
    so the upper lip meets the lower one at the lips' line however deep the opening goes
    (the prototype's lips roll inwards, a cleaned scan's cut is shallow: zipped, both give
    the distance across the closed lips). Other loops get a fan to one new vertex at their
    centroid, appended after the N originals. Returns (vertices (N+L,3), faces (M+K,3)
    int32); the first N vertices are unchanged.
    """
    V = np.asarray(vertices, np.float64)
    F = np.asarray(faces, np.int64)
    loops = [np.asarray(L, np.int64) for L in igl.boundary_loop_all(F.astype(np.int32))]
    if not loops:
        return V, F.astype(np.int32)
    lengths = [float(np.linalg.norm(V[L] - V[np.roll(L, -1)], axis=1).sum()) for L in loops]
    outer = int(np.argmax(lengths))
    new_v, new_f = [V], [F]
    n = len(V)
    for k, (L, length) in enumerate(zip(loops, lengths)):
        if k == outer or length > max_loop_mm or len(L) < 3:
            continue
        if mouth_corners is not None:
            da = np.linalg.norm(V[L] - mouth_corners[0], axis=1)
            db = np.linalg.norm(V[L] - mouth_corners[1], axis=1)
            ia, ib = int(np.argmin(da)), int(np.argmin(db))
            if da[ia] < corner_tol_mm and db[ib] < corner_tol_mm and ia != ib:
                new_f.append(_zip(V, np.roll(L, -ia), (ib - ia) % len(L)))
                continue
        c = n
        n += 1
        new_v.append(V[L].mean(0, keepdims=True))
        # boundary_loop_all orients loops like the faces' boundary edges; the fan reverses them
        new_f.append(np.stack([np.roll(L, -1), L, np.full(len(L), c)], 1))
    return np.concatenate(new_v), np.concatenate(new_f).astype(np.int32)


def _zip(V: np.ndarray, L: np.ndarray, k: int) -> np.ndarray:
    """Triangles joining the arc L[0..k] to the reversed arc L[k..len] (both from corner L[0]
    to corner L[k]) by advancing along whichever arc is behind in normalised arclength;
    their orientation follows the loop's (the loop runs one way on one arc, back on the other)."""
    a = L[: k + 1]
    b = np.concatenate([L[k:], L[:1]])[::-1]                 # also from L[0] to L[k]

    def arclen(x):
        s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(V[x], axis=0), axis=1))])
        return s / max(s[-1], 1e-12)

    sa, sb = arclen(a), arclen(b)
    i = j = 0
    tris = []
    while i < len(a) - 1 or j < len(b) - 1:
        if j == len(b) - 1 or (i < len(a) - 1 and sa[i + 1] <= sb[j + 1]):
            tris.append([a[i], a[i + 1], b[j]])
            i += 1
        else:
            tris.append([a[i], b[j + 1], b[j]])
            j += 1
    T = np.asarray(tris, np.int64)
    return T[(T[:, 0] != T[:, 1]) & (T[:, 1] != T[:, 2]) & (T[:, 0] != T[:, 2])][:, ::-1]


class HeatGeodesics:
    """Heat-method geodesic distances from any vertex set, factorised once.

    vertices (N,3) mm, faces (M,3) int. ``t_factor`` scales the time step t = factor · h²
    (h: mean edge length; 1 is Crane et al.'s choice), or ``t_mm2`` fixes t in mm² (the same
    smoothing on two meshes of different resolution, so their distances err alike). Build cost: two sparse Cholesky-like
    factorisations (SuperLU); each :meth:`distances` call: two triangular solves.
    """

    def __init__(self, vertices: np.ndarray, faces: np.ndarray, t_factor: float = 1.0, t_mm2: float | None = None):
        V = np.asarray(vertices, np.float64)
        F = np.asarray(faces, np.int64)
        e = V[F[:, [1, 2, 0]]] - V[F]
        F = F[np.linalg.norm(np.cross(e[:, 0], -e[:, 2]), axis=1) > 1e-10]   # zero-area triangles carry no metric
        self.n = len(V)
        self.intrinsic = True
        try:
            L = igl.intrinsic_delaunay_cotmatrix(V, F)
        except (MemoryError, RuntimeError, ValueError):
            # the edge flips need an edge-manifold mesh; otherwise the plain cotangent Laplacian
            self.intrinsic = False
            L = igl.cotmatrix(V, F)
        if isinstance(L, tuple):
            L = L[0]
        L = sp.csc_matrix(L)
        M = sp.csc_matrix(igl.massmatrix(V, F, igl.MASSMATRIX_TYPE_VORONOI))
        e = V[F[:, [1, 2, 0]]] - V[F]
        h = float(np.linalg.norm(e, axis=2).mean())
        t = t_factor * h * h if t_mm2 is None else float(t_mm2)
        self._G = sp.csr_matrix(igl.grad(V, F))          # (3M, N), rows x-block, y-block, z-block
        dblA = np.linalg.norm(np.cross(e[:, 0], -e[:, 2]), axis=1)
        self._area = np.tile(dblA / 2.0, 3)
        self._m = len(F)
        # small shift keeps the Neumann Poisson problem definite; the mean is removed afterwards
        # (unreferenced vertices would make both systems singular: a tiny diagonal keeps them solvable)
        I = sp.identity(self.n, format="csc")
        eps = 1e-8 * float(M.diagonal().mean())
        self._heat = spla.splu((M - t * L + eps * I).tocsc())
        self._poisson = spla.splu((-L + eps * M + eps * I).tocsc())
        self._M = M

    def distances(self, sources: np.ndarray | list[int]) -> np.ndarray:
        """Distances (N,) mm from the vertex set ``sources`` (distance 0 there)."""
        src = np.atleast_1d(np.asarray(sources, np.int64))
        delta = np.zeros(self.n)
        delta[src] = 1.0
        u = self._heat.solve(self._M @ delta)
        g = (self._G @ u).reshape(3, self._m).T
        norm = np.linalg.norm(g, axis=1, keepdims=True)
        X = -g / np.maximum(norm, 1e-300)
        div = -(self._G.T @ (self._area * X.T.reshape(-1)))   # integrated divergence at vertices
        phi = self._poisson.solve(-div)
        phi = phi - phi[src].mean()
        return np.maximum(phi, 0.0)


def exact_geodesics(vertices: np.ndarray, faces: np.ndarray, source: int) -> np.ndarray:
    """Exact polyhedral geodesic distances (N,) mm from vertex ``source`` to every vertex."""
    V = np.asarray(vertices, np.float64)
    F = np.asarray(faces, np.int64)
    vs = np.array([source], np.int64)
    empty = np.array([], np.int64)
    return np.asarray(igl.exact_geodesic(V, F, vs, empty, np.arange(len(V), dtype=np.int64), empty), np.float64)
