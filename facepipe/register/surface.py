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
