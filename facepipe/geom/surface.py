"""Closest surface points (paper §3.1, step 1: "closest surface point registration"), found to the
surface, not to vertices (libigl's AABB tree), in R³ or in an embedding space."""

from __future__ import annotations

import igl
import numpy as np


class SurfaceQuery:
    """Closest points on a triangle mesh whose vertices may live in any R³ (the scan itself,
    or the scan embedded by its geodesic distances), with the AABB tree built once.

    vertices (N,3), faces (M,3) int. :meth:`query` returns for Q points the squared distance
    (Q,), the triangle (Q,) and barycentric coordinates (Q,3) of the closest surface point.
    """

    def __init__(self, vertices: np.ndarray, faces: np.ndarray):
        self.V = np.ascontiguousarray(vertices, np.float64)
        self.F = np.ascontiguousarray(faces, np.int64)
        self.tree = igl.AABB()
        self.tree.init(self.V, self.F)

    def query(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        P = np.ascontiguousarray(points, np.float64)
        d2, tri, C = self.tree.squared_distance(self.V, self.F, P)
        tri = np.asarray(tri, np.int64).reshape(-1)
        C = np.asarray(C).reshape(-1, 3)
        bary = barycentric(C, self.V[self.F[tri]])
        return np.asarray(d2).reshape(-1), tri, bary


def barycentric(points: np.ndarray, corners: np.ndarray) -> np.ndarray:
    """Barycentric coordinates (Q,3) of ``points`` (Q,3) in triangles ``corners`` (Q,3,3),
    clipped to the triangle and renormalised (degenerate triangles: the nearest corner)."""
    a, b, c = corners[:, 0], corners[:, 1], corners[:, 2]
    v0, v1, v2 = b - a, c - a, points - a
    d00, d01, d11 = (v0 * v0).sum(1), (v0 * v1).sum(1), (v1 * v1).sum(1)
    d20, d21 = (v2 * v0).sum(1), (v2 * v1).sum(1)
    den = d00 * d11 - d01 * d01
    ok = np.abs(den) > 1e-18
    den = np.where(ok, den, 1.0)
    v = (d11 * d20 - d01 * d21) / den
    w = (d00 * d21 - d01 * d20) / den
    B = np.stack([1 - v - w, v, w], 1)
    if not ok.all():
        dist = np.linalg.norm(corners[~ok] - points[~ok, None], axis=2)
        B[~ok] = np.eye(3)[np.argmin(dist, 1)]
    B = np.clip(B, 0.0, None)
    return B / B.sum(1, keepdims=True)


def on_surface(vertices: np.ndarray, faces: np.ndarray, tri: np.ndarray, bary: np.ndarray) -> np.ndarray:
    """Points (Q,3) at barycentrics ``bary`` (Q,3) in triangles ``tri`` (Q,) of a mesh (N,3)/(M,3)."""
    return np.einsum("qk,qkd->qd", bary, np.asarray(vertices)[np.asarray(faces)[tri]])


def boundary_opposite(faces: np.ndarray) -> np.ndarray:
    """(M,3) bool: whether the edge opposite corner k of each triangle (faces (M,3)) is on the
    mesh boundary (no other triangle shares it)."""
    F = np.asarray(faces, np.int64)
    e = np.sort(np.stack([F[:, [1, 2]], F[:, [2, 0]], F[:, [0, 1]]], 1).reshape(-1, 2), 1)   # opposite corners 0,1,2
    _, inv, cnt = np.unique(e, axis=0, return_inverse=True, return_counts=True)
    return (cnt[inv.reshape(-1)] == 1).reshape(-1, 3)


def beyond_boundary(points: np.ndarray, closest: np.ndarray, tri: np.ndarray, bary: np.ndarray,
                    opposite: np.ndarray, face_normals: np.ndarray, tol_mm: float = 1e-3) -> np.ndarray:
    """(Q,) bool: the closest surface point of each of ``points`` (Q,3) lies on the mesh's
    boundary (``closest`` (Q,3) in triangles ``tri`` (Q,) at ``bary`` (Q,3); ``opposite``
    from :func:`boundary_opposite`) and the point is off that boundary sideways (its offset
    from the closest point has a component along the triangle's plane over ``tol_mm``): the
    point is beyond the end of the surface, where the surface does not continue, so the
    closest point is not its correspondence but an inward-biased clamp onto the border."""
    on_edge = ((bary <= 1e-7) & opposite[tri]).any(1)
    d = np.asarray(points, np.float64) - closest
    n = face_normals[tri]
    tang = d - (d * n).sum(1, keepdims=True) * n
    return on_edge & (np.linalg.norm(tang, axis=1) > tol_mm)
