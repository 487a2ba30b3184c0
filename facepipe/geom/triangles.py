"""Per-triangle quantities of a triangle mesh: normals, areas, vertex normals, orientation.

``vertices`` (N,3) float (mm in this project), ``faces`` (M,3) integer indices into it;
a face's normal follows its winding (counter-clockwise seen from the side it points to).
"""

from __future__ import annotations

import numpy as np


def _corners(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Corner positions (3 xyz, 3 corners, M): component-major 1-D gathers (fast)."""
    t = np.ascontiguousarray(np.asarray(faces, dtype=np.intp).T)
    return np.take(np.ascontiguousarray(np.asarray(vertices, dtype=np.float64).T), t, axis=1)


def face_cross(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Unnormalised face normals (M,3): ``(v1 - v0) x (v2 - v0)``; length = twice the area
    (mm² for mm input). Same floating-point operations as ``np.cross``."""
    P = _corners(vertices, faces)
    ax, ay, az = P[:, 1] - P[:, 0]
    bx, by, bz = P[:, 2] - P[:, 0]
    return np.stack([ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx], axis=-1)


def face_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Unit face normals (M,3) by winding; degenerate (zero-area) faces get (0,0,0)."""
    n = face_cross(vertices, faces)
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)


def face_areas(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Triangle areas (M,) in squared input units (mm²)."""
    return 0.5 * np.linalg.norm(face_cross(vertices, faces), axis=1)


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Unit area-weighted vertex normals (N,3): the normalised sum of the unnormalised
    normals of each vertex's faces; vertices in no face (or whose sum is 0) get (0,0,0)."""
    n_vertices = len(vertices)
    c = face_cross(vertices, faces)
    f = np.asarray(faces, dtype=np.intp)
    m = np.zeros((n_vertices, 3))
    for k in range(3):
        np.add.at(m, f[:, k], c)
    norm = np.linalg.norm(m, axis=1, keepdims=True)
    norm[norm == 0] = 1.0
    return m / norm


def orient_towards(vertices: np.ndarray, faces: np.ndarray, direction: np.ndarray) -> np.ndarray:
    """Faces (M,3) with the winding of every face whose normal points against
    ``direction`` (3,) reversed (``normal . direction < 0``); a new array, same dtype.
    Faces at right angles to ``direction`` are kept."""
    flip = face_cross(vertices, faces) @ np.asarray(direction, dtype=np.float64) < 0
    out = np.array(faces, copy=True)
    out[flip] = out[flip][:, ::-1]
    return out
