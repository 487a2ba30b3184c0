"""Step 5 of the scan cleanup (paper, section 2): smooth and remesh the cleaned face to a
working resolution with well-shaped triangles.

pymeshlab's isotropic explicit remeshing (split, collapse, flip, relax, reproject onto the
input surface) to the edge length that gives about ``target_vertices`` vertices, then a
few steps of Taubin smoothing (shrink-free, so features and the face's size stay). The
input is the faired fit's grid mesh, already smooth and near the working resolution, so
every relaxed vertex is reprojected onto it but the costly per-operation check of the
distance to the input surface is left out (it doubled the time and changed nothing
measurable: fidelity and triangle quality within 0.01). The
paper's 1595 vertices are the registered prototype's resolution, not the cleaned scan's.
"""

from __future__ import annotations

import numpy as np


def edge_for_vertices(area_mm2: float, target_vertices: int) -> float:
    """Edge length (mm) of an equilateral mesh of ``area_mm2`` with ``target_vertices`` vertices
    (each vertex owns two triangles: area per vertex = √3/2 · e²)."""
    return float(np.sqrt(2.0 * area_mm2 / (np.sqrt(3.0) * max(target_vertices, 10))))


def remesh(vertices: np.ndarray, faces: np.ndarray, target_vertices: int, iterations: int = 4,
           taubin_steps: int = 4, feature_deg: float = 60.0) -> tuple[np.ndarray, np.ndarray]:
    """Isotropic remesh + Taubin smoothing. vertices (N,3) mm, faces (M,3). Returns
    (vertices (N',3) mm, faces (M',3) int32) with N' ≈ target_vertices."""
    import pymeshlab

    V = np.asarray(vertices, np.float64)
    F = np.asarray(faces, np.int32)
    area = 0.5 * np.linalg.norm(np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]]), axis=1).sum()
    edge = edge_for_vertices(area, target_vertices)
    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(vertex_matrix=V, face_matrix=F))
    if iterations > 0:
        ms.meshing_isotropic_explicit_remeshing(
            iterations=int(iterations), targetlen=pymeshlab.PureValue(edge), featuredeg=float(feature_deg),
            checksurfdist=False, reprojectflag=True)
    if taubin_steps > 0:
        ms.apply_coord_taubin_smoothing(lambda_=0.5, mu=-0.53, stepsmoothnum=int(taubin_steps))
    m = ms.current_mesh()
    return m.vertex_matrix().astype(np.float64), m.face_matrix().astype(np.int32)
