"""Appearance-consistent correspondence: sliding registered vertices along the scan surface
so that each scan's colours agree with the group's texture at every prototype vertex.

The registration places the prototype's vertices on each scan's surface well along the
normal but lets them slide tangentially (the surface alone does not say where along a
smooth cheek or lip a vertex belongs). A point distribution model of the shapes cannot see
that sliding: the slid shapes are still faces and the modes learn the sliding as shape
variation. The scans' colours can: a vertex at the lip border or an eyebrow's edge should
see the same colour (up to lighting) on every scan. One step (:func:`photometric_step`):

1. **Lighting-normalised colour** per scan vertex (:class:`ColourScan`): ``log(rgb + ε)``
   minus its smooth version (``(I + t_low·L)⁻¹``, L the uniform graph Laplacian of the scan
   mesh, ``t_low`` ≈ a blur of ~15 mm on a 2 mm scan), so the scanner's shading, which
   varies slowly over the face, and a person's overall skin tone drop out and the features
   (lips, brows, eye corners, nostrils) stay; lightly blurred (``t_blur``) against noise.
2. **Reference** per prototype vertex: the median of that value over the scans that place
   the vertex (:func:`reference_colours`) — the texture model's robust mean.
3. **Block matching** per vertex: the patch (the vertex and its prototype 1-ring) shifted by
   each offset of a grid in the tangent plane of its closest scan triangle (±``radius_mm``,
   ``grid_mm`` apart), cost = Σ over the patch of the L1 colour difference to the reference;
   the best offset and a confidence ``(median cost − min cost) / median cost`` (a textureless
   patch has a flat cost and confidence ≈ 0).
4. **Smoothing**: the displacement field solves ``(C + λL_p) d = C d_best`` (C the
   confidences, L_p the prototype's graph Laplacian), so textured regions carry the
   textureless ones; its normal part is removed and the moved points are projected back onto
   the scan surface (closest point).
"""

from __future__ import annotations

import igl
import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from facepipe.geom.topology import graph_laplacian
from facepipe.geom.triangles import face_normals

COLOUR_EPS = 0.03


class ColourScan:
    """A scan surface (vertices (V,3) mm, faces (F,3)) with its lighting-normalised colour
    (V,3) (module docstring, step 1); ``colors`` (V,3) in [0, 1] or None (then ``has_colour``
    is False and every value is 0). ``t_low``, ``t_blur``: diffusion times (in units of the
    uniform Laplacian, i.e. squared edge lengths) of the removed low-pass and of the noise blur."""

    def __init__(self, vertices: np.ndarray, faces: np.ndarray, colors: np.ndarray | None,
                 t_low: float = 30.0, t_blur: float = 1.0):
        self.V = np.asarray(vertices, np.float64)
        self.F = np.asarray(faces, np.int64)
        self.has_colour = colors is not None and len(colors) == len(self.V)
        if self.has_colour:
            f = np.log(np.clip(np.asarray(colors, np.float64), 0.0, 1.0) + COLOUR_EPS)
            L = graph_laplacian(self.F, len(self.V))
            eye = sp.identity(len(self.V), format="csc")
            f = f - spla.splu((eye + t_low * L).tocsc()).solve(f)
            if t_blur > 0:
                f = spla.splu((eye + t_blur * L).tocsc()).solve(f)
            self.values = f
        else:
            self.values = np.zeros((len(self.V), 3))
        self.normals = face_normals(self.V, self.F)
        self._tree = igl.AABB()
        self._tree.init(self.V, self.F)

    def sample(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(closest surface points (P,3), their normalised colour (P,3), the hit triangles' unit normals (P,3))."""
        p = np.asarray(points, np.float64)
        _, tri, c = self._tree.squared_distance(self.V, self.F, p)
        f = self.F[tri]
        bc = igl.barycentric_coordinates(c, self.V[f[:, 0]], self.V[f[:, 1]], self.V[f[:, 2]])
        bc = np.nan_to_num(bc, nan=1.0 / 3)
        return c, np.einsum("pk,pkc->pc", bc, self.values[f]), self.normals[tri]


def reference_colours(values: np.ndarray, placed: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per vertex the median (over the scans that place it) of the normalised colours.

    values (S,N,3), placed (S,N) bool. Returns (reference (N,3), defined (N,) bool: at least
    one scan places the vertex; 0 elsewhere)."""
    v = np.where(placed[..., None], values, np.nan)
    defined = placed.any(0)
    ref = np.zeros(values.shape[1:])
    if defined.any():
        ref[defined] = np.nanmedian(v[:, defined], axis=0)
    return ref, defined


def patch_operator(faces: np.ndarray, n: int) -> sp.csr_matrix:
    """(N,N) 0/1 matrix summing each vertex's value with its 1-ring neighbours' (faces (T,3))."""
    L = graph_laplacian(faces, n)
    A = (sp.diags(L.diagonal()) - L).tocsr()
    return (A + sp.identity(n, format="csr")).tocsr()


def tangent_frames(normals: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit tangents (P,3) each, orthogonal to the unit ``normals`` (P,3) and to each other."""
    a = np.where(np.abs(normals[:, 2:3]) < 0.9, np.array([0.0, 0.0, 1.0]), np.array([1.0, 0.0, 0.0]))
    e1 = np.cross(normals, a)
    e1 /= np.maximum(np.linalg.norm(e1, axis=1, keepdims=True), 1e-300)
    return e1, np.cross(normals, e1)


def photometric_step(scan: ColourScan, points: np.ndarray, placed: np.ndarray, ref: np.ndarray,
                     ref_defined: np.ndarray, patch: sp.csr_matrix, lap: sp.csr_matrix,
                     radius_mm: float = 2.0, grid_mm: float = 1.0, smooth: float = 3.0,
                     max_step_mm: float = 2.0, anchor: np.ndarray | None = None,
                     anchor_weight: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """One appearance step for one scan (module docstring, steps 3–4).

    points (N,3) mm: the current placements on ``scan``; placed (N,) bool: the vertices the
    step may move and whose colours count; ref (N,3), ref_defined (N,): from
    :func:`reference_colours`; patch: :func:`patch_operator`; lap: the prototype's graph
    Laplacian (N,N). Returns (new points (N,3), on the scan surface where placed, unchanged
    elsewhere; confidence (N,) in [0, 1] of each vertex's match). A scan without colour, or
    with no confident match, is returned unchanged (projected onto the surface)."""
    P = np.asarray(points, np.float64)
    N = len(P)
    c, _, n = scan.sample(P)
    use = placed & ref_defined
    if not scan.has_colour or use.sum() < 3:
        return np.where(placed[:, None], c, P), np.zeros(N)
    e1, e2 = tangent_frames(n)
    k = int(np.floor(radius_mm / grid_mm + 1e-9))
    offs = np.array([(i * grid_mm, j * grid_mm) for i in range(-k, k + 1) for j in range(-k, k + 1)])
    w = use.astype(np.float64)
    costs = np.empty((len(offs), N))
    for o, (a, b) in enumerate(offs):
        _, val, _ = scan.sample(c + a * e1 + b * e2)
        costs[o] = patch @ (np.abs(val - ref).sum(1) * w)
    best = offs[costs.argmin(0)]
    med = np.median(costs, 0)
    conf = np.where(use, np.clip((med - costs.min(0)) / np.maximum(med, 1e-12), 0.0, 1.0), 0.0)
    if conf.sum() <= 0:
        return np.where(placed[:, None], c, P), conf
    d_best = best[:, :1] * e1 + best[:, 1:] * e2
    # the field D of displacements from the anchor (the registration's placement): data
    # D_cur + d_best where confident, smooth, pulled to 0 with anchor_weight
    D_cur = np.zeros((N, 3)) if anchor is None else c - np.asarray(anchor, np.float64)
    A = (sp.diags(conf) + smooth * lap + (anchor_weight + 1e-6) * sp.identity(N)).tocsc()
    d = spla.splu(A).solve(conf[:, None] * (D_cur + d_best)) - D_cur
    d -= (d * n).sum(1, keepdims=True) * n
    nd = np.linalg.norm(d, axis=1, keepdims=True)
    d *= np.minimum(1.0, max_step_mm / np.maximum(nd, 1e-12))
    moved, _, _ = scan.sample(c + d)
    return np.where(placed[:, None], moved, P), conf
