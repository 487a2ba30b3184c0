"""The mesh the renderer draws (``RenderModel``) and a builder from the ICT-FaceKit arrays."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from facepipe import DATA_DIR
from facepipe.errors import InputError
from facepipe.io.ict import load_ict

ICT_LITE = DATA_DIR / "ict-face" / "ict_face_lite.npz"


@dataclass
class RenderModel:
    """A linear shape + texture model on one triangle mesh.

    mean (N,3) mm; shape_modes (K,N,3) mm per unit coefficient; triangles (M,3) int32;
    uv (N,2) in [0,1] per vertex (OBJ convention, v up; seams split into separate
    vertices); texture_mean (Ht,Wt,C) in [0,1]; texture_modes (L,Ht,Wt,C).
    """

    mean: np.ndarray
    shape_modes: np.ndarray
    triangles: np.ndarray
    uv: np.ndarray
    texture_mean: np.ndarray
    texture_modes: np.ndarray

    def __post_init__(self):
        self.mean = np.asarray(self.mean, dtype=np.float64)
        n = self.mean.shape[0]
        # contiguous: the shape blend (tensordot) would copy a strided array on every call
        self.shape_modes = np.ascontiguousarray(np.asarray(self.shape_modes, dtype=np.float64).reshape(-1, n, 3))
        self.triangles = np.asarray(self.triangles, dtype=np.int32)
        self.uv = np.asarray(self.uv, dtype=np.float64)
        tex = np.asarray(self.texture_mean, dtype=np.float32)
        if tex.ndim == 2:
            tex = tex[:, :, None]
        self.texture_mean = tex
        self.texture_modes = np.asarray(self.texture_modes, dtype=np.float32).reshape((-1,) + tex.shape)
        checks = [
            (self.mean.ndim == 2 and self.mean.shape[1] == 3, "mean", "must be (N,3)"),
            (self.triangles.ndim == 2 and self.triangles.shape[1] == 3, "triangles", "must be (M,3)"),
            (self.triangles.size == 0 or (self.triangles.min() >= 0 and self.triangles.max() < n),
             "triangles", f"indices must lie in [0, {n})"),
            (self.uv.shape == (n, 2), "uv", f"must be ({n},2)"),
            (tex.ndim == 3 and tex.shape[2] in (1, 3), "texture_mean", "must be (Ht,Wt,C) with C = 1 or 3"),
            (tex.shape[0] >= 2 and tex.shape[1] >= 2, "texture_mean", "must be at least 2x2 texels"),
            (self.shape_modes.shape[1:] == (n, 3), "shape_modes", f"must be (K,{n},3)"),
        ]
        for ok, item, what in checks:
            if not ok:
                raise InputError(None, what, f"RenderModel.{item}")

    @property
    def n_shape(self) -> int:
        return self.shape_modes.shape[0]

    @property
    def n_texture(self) -> int:
        return self.texture_modes.shape[0]

    @property
    def channels(self) -> int:
        return self.texture_mean.shape[2]


def procedural_texture(size: int = 256, channels: int = 3, n_modes: int = 0):
    """A smooth skin-coloured albedo (Ht=Wt=size) and ``n_modes`` smooth texture modes.

    Low-frequency sinusoids in (u, v), so the texture gradient is non-zero everywhere
    (the Jacobian's texture-motion term is exercised) and bilinear lookup is accurate.
    Returns (texture_mean (size,size,C), texture_modes (L,size,size,C)), float32.
    """
    y, x = np.mgrid[0:size, 0:size] / size
    base = np.array([0.78, 0.58, 0.47])[:channels] if channels == 3 else np.array([0.62])
    pattern = (0.12 * np.sin(2 * np.pi * (2.0 * x + 0.5 * y)) + 0.08 * np.cos(2 * np.pi * (3.0 * y - x))
               + 0.05 * np.sin(2 * np.pi * 5.0 * x) * np.cos(2 * np.pi * 4.0 * y))
    tint = np.stack([np.ones_like(x), 0.8 + 0.2 * y, 0.7 + 0.3 * x], axis=-1)[..., :channels]
    mean = np.clip(base * (1 + pattern[..., None]) * tint if channels == 3 else base * (1 + pattern[..., None]),
                   0.02, 0.98)
    modes = []
    for m in range(n_modes):
        fx, fy = 1 + m % 3, 1 + (m // 3) % 3
        wave = np.cos(2 * np.pi * (fx * x + 0.3 * m)) * np.sin(2 * np.pi * (fy * y + 0.2 * m))
        weights = np.roll(np.array([1.0, 0.6, 0.3]), m)[:channels] if channels == 3 else np.ones(1)
        modes.append(0.05 * wave[..., None] * weights)
    return mean.astype(np.float32), np.array(modes, dtype=np.float32).reshape(n_modes, size, size, channels)


def _split_uv_seams(triangles, triangles_uv, uv):
    """Split vertices whose corners carry different UVs: returns (old_index (N'), triangles', uv')."""
    pairs = np.stack([triangles.ravel(), triangles_uv.ravel()], axis=1)
    uniq, inverse = np.unique(pairs, axis=0, return_inverse=True)
    return uniq[:, 0], inverse.reshape(-1, 3).astype(np.int32), uv[uniq[:, 1]]


def _decimate(vertices, triangles, max_triangles):
    """Quadric edge collapse to at most ``max_triangles`` without moving vertices.

    Deterministic (pymeshlab's collapse order is fixed). Vertices are kept at original
    positions (``optimalplacement=False``), so each maps back to one original vertex.
    Returns (kept original vertex index (N'), triangles (M',3)).
    """
    import pymeshlab

    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(vertex_matrix=vertices, face_matrix=triangles))
    ms.meshing_decimation_quadric_edge_collapse(
        targetfacenum=int(max_triangles), optimalplacement=False, preserveboundary=True,
        boundaryweight=2.0, preservenormal=True, preservetopology=True, planarquadric=True)
    ms.meshing_remove_unreferenced_vertices()
    m = ms.current_mesh()
    dec_v, dec_f = m.vertex_matrix(), m.face_matrix().astype(np.int64)
    from scipy.spatial import cKDTree

    dist, idx = cKDTree(vertices).query(dec_v)
    if dist.max() > 1e-6:
        raise InputError(None, f"decimation moved a vertex by {dist.max():.3g}", "decimate")
    return idx, dec_f


def face_model_from_ict(path: str | Path = ICT_LITE, n_shape: int = 8, max_triangles: int | None = None,
                        texture: tuple[np.ndarray, np.ndarray] | None = None, n_texture: int = 0,
                        channels: int = 3, region: str = "narrow") -> RenderModel:
    """A ``RenderModel`` of the ICT-FaceKit face (test and benchmark mesh).

    ``region="narrow"``: the ``narrow_face`` vertices (0–6705; forehead to chin, no ears or
    neck; 13,120 triangles, no UV seams); ``region="face"``: ``region == 0`` (vertices
    0–9408 with ears and the mouth/eye sockets; 18,461 triangles, 141 seam vertices split).
    Triangles with all three corners in the region are kept. Read by ``facepipe.io.ict.load_ict`` (mm). Shape modes =
    the first ``n_shape`` identity modes (already scaled by sqrt(eigenvalue), so c ~ N(0,1)).
    ``max_triangles`` (e.g. 3000, the paper's ~1.6k vertices / ~3k triangles) decimates
    deterministically with vertices kept in place, carrying modes and UVs by vertex.
    UV seams are split using ``triangles_uv``. ``texture`` = (mean (Ht,Wt,C), modes
    (L,Ht,Wt,C)); when None a smooth procedural albedo with ``n_texture`` modes is used.
    """
    ict = load_ict(path)
    if n_shape > ict.identity_modes.shape[0]:
        raise InputError(path, f"only {ict.identity_modes.shape[0]} identity modes, asked for {n_shape}",
                         "identity_modes")
    if region not in ("narrow", "face"):
        raise InputError(path, f"unknown region {region!r} (narrow or face)", "region")
    keep = ict.narrow_face if region == "narrow" else ict.region == 0
    tsel = keep[ict.faces].all(axis=1)
    tri, tri_uv = ict.faces[tsel], ict.face_uv[tsel]
    neutral = ict.neutral
    modes = ict.identity_modes[:n_shape].astype(np.float64)
    old, tri, uv = _split_uv_seams(tri, tri_uv, ict.uv.astype(np.float64))
    if max_triangles is not None and tri.shape[0] > max_triangles:
        sub, tri = _decimate(neutral[old], tri, max_triangles)
        old, uv = old[sub], uv[sub]
    if texture is None:
        texture = procedural_texture(256, channels, n_texture)
    return RenderModel(neutral[old], modes[:, old], tri.astype(np.int32), uv, texture[0], texture[1])
