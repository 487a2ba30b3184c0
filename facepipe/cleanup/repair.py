"""Step 1 of the scan cleanup (paper, section 2: "Shapes acquired are edited"): sanity checks,
units to millimetres and mesh repair.

Real scans arrive as merged multi-view meshes with duplicated vertices, zero-area and
duplicated triangles, non-manifold edges and vertices, hair spikes (long thin triangles)
and in m, cm or mm. :func:`check_input` refuses what cannot be a face scan, naming the
file; :func:`repair` fixes the rest with pymeshlab and says what it did.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from facepipe.errors import InputError
from facepipe.io import Mesh, detect_unit_scale

MIN_FACES = 100
"""Fewer triangles than this cannot carry a face surface."""


def check_input(mesh: Mesh, landmarks: dict[str, np.ndarray], path: str | Path | None = None,
                item: str | None = None) -> None:
    """Refuse a mesh that is empty, non-finite or a point cloud, and landmarks that are not 3D.

    mesh: vertices (N,3), faces (M,3); landmarks: name -> (3,). Raises InputError naming
    ``path``/``item`` and what is wrong.
    """
    v = np.asarray(mesh.vertices, np.float64)
    f = np.asarray(mesh.faces)
    if v.ndim != 2 or v.shape[1] != 3 or len(v) == 0:
        raise InputError(path, f"no vertices (vertex array has shape {v.shape})", item)
    if f.ndim != 2 or f.shape[1] != 3 or len(f) == 0:
        raise InputError(path, "no triangles: a point cloud cannot be cleaned into a surface", item)
    finite = np.isfinite(v).all(1)
    if not finite.any():
        raise InputError(path, "every vertex coordinate is NaN or infinite", item)
    if f.min() < 0 or f.max() >= len(v):
        raise InputError(path, f"face indices outside 0..{len(v) - 1}", item)
    if len(f) < MIN_FACES:
        raise InputError(path, f"only {len(f)} triangles: too few for a face scan (at least {MIN_FACES})", item)
    if not landmarks:
        raise InputError(path, "no landmarks", item)
    bad = [k for k, p in landmarks.items() if np.asarray(p).shape != (3,) or not np.isfinite(p).all()]
    if bad:
        raise InputError(path, f"landmarks {bad} are not finite 3D points", item)


def unit_scale(mesh: Mesh, landmarks: dict[str, np.ndarray], units: str = "auto",
               path: str | Path | None = None, item: str | None = None) -> float:
    """Factor (1, 10 or 1000) that brings the scan and its landmarks to mm.

    ``units``: "auto" (the foundation's detection from landmark distances), "m", "cm", "mm".
    Also refuses landmarks in another unit than the mesh: the landmarks' spread must be a
    plausible part of the mesh's extent (between 1/30 and 2 times its bounding-box diagonal).
    """
    v = np.asarray(mesh.vertices, np.float64)
    v = v[np.isfinite(v).all(1)]
    P = np.array([np.asarray(p, np.float64) for p in landmarks.values()])
    diag = float(np.linalg.norm(np.ptp(v, axis=0)))
    if len(P) >= 2:
        spread = float(np.linalg.norm(np.ptp(P, axis=0)))
        if diag > 0 and not (diag / 30.0 <= spread <= 2.0 * diag):
            raise InputError(path, f"landmarks span {spread:.4g} units but the mesh {diag:.4g}: the landmarks "
                             "are in another unit than the mesh (or belong to another scan)", item)
    return float(detect_unit_scale(landmarks, path=path, vertices=v, units=units))


def _edges(faces: np.ndarray) -> np.ndarray:
    return np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])


def repair(vertices: np.ndarray, faces: np.ndarray, colors: np.ndarray | None = None,
           merge_mm: float = 1e-3, spike_factor: float = 8.0) -> tuple[np.ndarray, np.ndarray, np.ndarray | None, dict]:
    """Repair a triangle soup in mm: merge duplicate vertices, drop zero-area, duplicate and
    spike triangles, repair non-manifold edges and vertices, drop unreferenced vertices.

    vertices (N,3) mm (rows with NaN are dropped with their faces); faces (M,3); colors
    (N,3) or None. ``merge_mm``: vertices closer than this become one. ``spike_factor``:
    triangles with an edge longer than this many times the median edge length are dropped
    (hair spikes, triangles bridging the scanner's depth jumps). Returns (vertices (N',3),
    faces (M',3) int32, colors (N',3) or None, counts of what was done).
    """
    import pymeshlab

    V = np.asarray(vertices, np.float64)
    F = np.asarray(faces, np.int64)
    counts: dict[str, int] = {}
    good = np.isfinite(V).all(1)
    keep = good[F].all(1)
    counts["nonfinite_vertices"] = int((~good).sum())
    F = F[keep]
    # hair spikes and bridging triangles: edges far longer than the scan's sampling
    el = np.linalg.norm(V[F[:, [1, 2, 0]]] - V[F], axis=2)
    med = float(np.median(el)) if len(el) else 0.0
    spike = el.max(1) > spike_factor * med
    counts["spike_faces"] = int(spike.sum())
    F = F[~spike]
    ms = pymeshlab.MeshSet()
    if colors is not None:
        col = np.concatenate([np.clip(colors, 0, 1), np.ones((len(V), 1))], 1)
        m = pymeshlab.Mesh(vertex_matrix=np.where(good[:, None], V, 0.0), face_matrix=F.astype(np.int32),
                           v_color_matrix=col)
    else:
        m = pymeshlab.Mesh(vertex_matrix=np.where(good[:, None], V, 0.0), face_matrix=F.astype(np.int32))
    ms.add_mesh(m)

    def step(name: str, **kw) -> None:
        before = (ms.current_mesh().vertex_number(), ms.current_mesh().face_number())
        getattr(ms, name)(**kw)
        after = (ms.current_mesh().vertex_number(), ms.current_mesh().face_number())
        counts[name] = (before[0] - after[0]) + (before[1] - after[1])

    step("meshing_merge_close_vertices", threshold=pymeshlab.PureValue(merge_mm))
    step("meshing_remove_duplicate_faces")
    step("meshing_remove_null_faces")
    step("meshing_repair_non_manifold_edges", method="Remove Faces")
    step("meshing_repair_non_manifold_vertices", vertdispratio=0.0)
    step("meshing_remove_unreferenced_vertices")
    out = ms.current_mesh()
    V2 = out.vertex_matrix().astype(np.float64)
    F2 = out.face_matrix().astype(np.int32)
    C2 = out.vertex_color_matrix()[:, :3].astype(np.float32) if colors is not None else None
    return V2, F2, C2, counts
