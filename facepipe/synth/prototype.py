"""The registration prototype: the ICT neutral face at the paper's resolution.

:func:`make_prototype` takes the narrow face area of the ICT neutral (vertices 0–6705),
caps the eye openings with the eyeball surfaces of :class:`~facepipe.synth.closure.Closure`
(the mouth stays open: lips separated), and reduces it by quadric edge collapse
(pymeshlab, vertices kept at their original positions, boundaries preserved) to about
3000 triangles / 1600 vertices (paper: 3049 / 1595). The faces around the 68 landmark vertices are excluded
from the collapse, so every landmark is a prototype vertex. Every other prototype vertex
is an ICT vertex too (or an eye-cap vertex), so its place on the ICT neutral is exact.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from facepipe.synth.closure import KIND_EYE, KIND_MODEL, Closure
from facepipe.io.ict import IctModel

COLLAPSE_TARGET = 2600   # quadric collapse target; with the kept landmark faces: ~3000 triangles, ~1600 vertices


@dataclass
class Prototype:
    """vertices (P,3) mm; faces (T,3) int32; landmarks68 (68,) prototype vertex per iBUG point;
    ict_vertex (P,) ICT vertex index (−1 on eye caps); ict_tri (P,) ICT triangle and
    ict_bary (P,3) the vertex's place on the ICT neutral (−1 / 0 on eye caps); kind (P,) uint8."""

    vertices: np.ndarray
    faces: np.ndarray
    landmarks68: np.ndarray
    ict_vertex: np.ndarray
    ict_tri: np.ndarray
    ict_bary: np.ndarray
    kind: np.ndarray


def make_prototype(model: IctModel, collapse_target: int = COLLAPSE_TARGET) -> Prototype:
    """Build the prototype (deterministic: pymeshlab's collapse order is fixed)."""
    import pymeshlab

    closure = Closure(model)
    closed = closure.close(model.neutral)
    keep_tri = (closed.tri_kind == KIND_EYE) | (
        (closed.tri_kind == KIND_MODEL) & model.narrow_face[np.minimum(closed.faces, model.n_vertices - 1)].all(1)
        & (closed.faces < model.n_vertices).all(1))
    T = closed.faces[keep_tri]
    used = np.unique(T)
    remap = np.full(len(closed.vertices), -1, np.int64)
    remap[used] = np.arange(len(used))
    V, T = closed.vertices[used], remap[T]
    pinned = np.isin(used, model.landmarks68)
    free = (~pinned[T]).all(1).astype(np.float64)          # faces touching a landmark stay
    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(vertex_matrix=V, face_matrix=T.astype(np.int32), f_scalar_array=free))
    ms.compute_selection_by_condition_per_face(condselect="fq > 0.5")
    ms.meshing_decimation_quadric_edge_collapse(
        targetfacenum=int(collapse_target), optimalplacement=False, preserveboundary=True, boundaryweight=2.0,
        preservenormal=True, preservetopology=True, planarquadric=True, selected=True, qualitythr=0.4)
    ms.meshing_remove_unreferenced_vertices()
    m = ms.current_mesh()
    PV, PF = m.vertex_matrix().astype(np.float64), m.face_matrix().astype(np.int32)
    d, j = cKDTree(V).query(PV)
    if d.max() > 1e-6:
        raise RuntimeError("decimation moved vertices; expected them kept in place")
    src = used[j]                                          # index into the closed mesh
    ict_vertex = np.where(src < model.n_vertices, src, -1)
    tri_of = np.full(model.n_vertices, -1, np.int64)
    tri_of[model.faces[:, 0]] = np.arange(len(model.faces))
    tri_of[model.faces[:, 1]] = np.arange(len(model.faces))
    tri_of[model.faces[:, 2]] = np.arange(len(model.faces))
    ict_tri = np.where(ict_vertex >= 0, tri_of[np.maximum(ict_vertex, 0)], -1)
    bary = np.zeros((len(PV), 3))
    on = ict_vertex >= 0
    corner = (model.faces[ict_tri[on]] == ict_vertex[on, None]).argmax(1)
    bary[np.nonzero(on)[0], corner] = 1.0
    where = {int(v): k for k, v in enumerate(src)}
    lm = np.array([where[int(v)] for v in model.landmarks68], np.int32)
    kind = np.where(on, KIND_MODEL, KIND_EYE).astype(np.uint8)
    return Prototype(PV, PF, lm, ict_vertex.astype(np.int32), ict_tri.astype(np.int32), bary.astype(np.float32), kind)
