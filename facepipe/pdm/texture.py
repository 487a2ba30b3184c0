"""Texture for the model (paper §3.3's texture PCA, built here): UVs, lighting normalisation,
per-scan texture maps and their PCA.

- **UVs** of the prototype vertices come from the ICT layout through the prototype's
  ``ict_tri``/``ict_bary`` (every ICT-surface prototype vertex is an ICT vertex; the narrow
  face has no UV seams). The eye-cap vertices have no ICT place: their UVs are the harmonic
  extension of their rim's UVs, which puts each cap into the eye opening of the layout.
- **Texture maps**: the prototype's triangles are rasterised in UV space (the renderer's
  rasteriser with a weak camera); each texel's point on a scan's final PDM shape is moved to
  the closest point of the scan surface, whose colour is interpolated from the scan's vertex
  colours. Texels over vertices the PDM filled (no scan there) are unobserved.
- **Lighting normalisation**: the scanner's colour is albedo × shading. Per scan we fit
  ``shading = k_a + k_d · max(0, n · L)`` (ambient + one directional Lambertian light, L a
  unit vector in the scan frame, normals from the PDM shape) with ``k_a + k_d = 1`` (the
  overall gain is not separable from the albedo), alternating with the albedo estimate =
  the per-texel median over scans of colour / shading. The albedo of each scan is its
  colour divided by its fitted shading. Specular highlights are not modelled (a soft-L1
  loss keeps them from pulling the fit); self-shadowing is not modelled either.
- **Texture PCA**: of the normalised maps (unobserved texels filled by EM), the first
  ``n_modes`` modes (paper: 10).
"""

from __future__ import annotations

from dataclasses import dataclass

import igl
import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from scipy import ndimage
from scipy.optimize import least_squares

from facepipe.errors import InputError
from facepipe.geom.triangles import vertex_normals
from facepipe.geom.topology import graph_laplacian
from facepipe.pdm.pca import PCAModel, fit_pca
from facepipe.render import Camera, depth_and_ids

LUMA = np.array([0.3, 0.59, 0.11])


def prototype_uv(ict_uv: np.ndarray, ict_face_uv: np.ndarray, ict_tri: np.ndarray, ict_bary: np.ndarray,
                 faces: np.ndarray) -> np.ndarray:
    """Per-vertex UVs (N,2) in [0,1] of the prototype (see the module docstring).

    ict_uv (T,2), ict_face_uv (M,3): the ICT layout; ict_tri (N,) (−1 on eye caps),
    ict_bary (N,3); faces (F,3) the prototype's triangles (for the caps' harmonic UVs).
    """
    n = len(ict_tri)
    on = ict_tri >= 0
    uv = np.zeros((n, 2))
    corners = ict_uv[ict_face_uv[ict_tri[on]]]                       # (n_on, 3, 2)
    uv[on] = np.einsum("pk,pkd->pd", ict_bary[on].astype(np.float64), corners)
    if (~on).any():
        lap = graph_laplacian(faces, n)
        unk, kn = np.nonzero(~on)[0], np.nonzero(on)[0]
        A = (lap[unk][:, unk] + sp.identity(len(unk)) * 1e-9).tocsc()
        uv[unk] = spla.spsolve(A, -lap[unk][:, kn] @ uv[kn]).reshape(len(unk), 2)
    return uv


@dataclass
class UVRaster:
    """Where each texel of a size×size map lies on the prototype: tri (H,W) int (−1 outside),
    bary (H,W,3); inside (H,W) bool. Row 0 is the top of the texture (v = 1)."""

    tri: np.ndarray
    bary: np.ndarray

    @property
    def inside(self) -> np.ndarray:
        return self.tri >= 0


def rasterize_uv(uv: np.ndarray, faces: np.ndarray, size: int) -> UVRaster:
    """Rasterise the triangles ``faces`` at per-vertex ``uv`` (N,2) into a size×size grid."""
    corners = np.stack([uv[:, 0] * size, (1.0 - uv[:, 1]) * size, np.ones(len(uv))], 1)
    hit = depth_and_ids(corners, np.asarray(faces, np.int32), Camera.weak(size, size, 1.0, 0.0, 0.0))
    return UVRaster(hit.tri_id.astype(np.int64), hit.bary.astype(np.float64))


def scan_texture(raster: UVRaster, shape: np.ndarray, observed: np.ndarray, faces: np.ndarray,
                 scan_vertices: np.ndarray, scan_faces: np.ndarray, scan_colors: np.ndarray,
                 max_distance_mm: float = 2.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A scan's colour map in the prototype's UV layout.

    shape (N,3) the scan's final PDM shape (scan frame, mm); observed (N,) bool; faces the
    prototype's. Returns (colour (H,W,3) in [0,1], valid (H,W) bool, normal (H,W,3) unit,
    scan frame): valid where the texel is inside the layout, all three corners observed and
    the scan surface within ``max_distance_mm``.
    """
    H, W = raster.tri.shape
    inside = raster.inside
    t = raster.tri[inside]
    b = raster.bary[inside]
    f = np.asarray(faces, np.int64)
    pts = np.einsum("pk,pkd->pd", b, shape[f[t]])
    vn = vertex_normals(shape, f)
    nrm = np.einsum("pk,pkd->pd", b, vn[f[t]])
    nrm /= np.maximum(np.linalg.norm(nrm, axis=1, keepdims=True), 1e-12)
    d2, hit, c = igl.point_mesh_squared_distance(pts, scan_vertices, scan_faces)
    sf = np.asarray(scan_faces, np.int64)[hit]
    bc = igl.barycentric_coordinates(c, scan_vertices[sf[:, 0]], scan_vertices[sf[:, 1]],
                                         scan_vertices[sf[:, 2]])
    col = np.einsum("pk,pkd->pd", np.clip(bc, 0, 1), scan_colors[sf].astype(np.float64))
    ok = observed[f[t]].all(1) & (d2 <= max_distance_mm ** 2)
    colour = np.zeros((H, W, 3))
    valid = np.zeros((H, W), bool)
    normal = np.zeros((H, W, 3))
    colour[inside], valid[inside], normal[inside] = col, ok, nrm
    return colour, valid, normal


def _shading(params: np.ndarray, n: np.ndarray) -> np.ndarray:
    """k_a + (1 − k_a)·max(0, n·L), L from (azimuth, elevation) in the scan frame (y up, z to the scanner)."""
    ka, az, el = params
    L = np.array([np.sin(az) * np.cos(el), np.sin(el), np.cos(az) * np.cos(el)])
    return ka + (1.0 - ka) * np.clip(n @ L, 0.0, None)


def fit_shading(luma: np.ndarray, albedo_luma: np.ndarray, normals: np.ndarray) -> np.ndarray:
    """Light (k_a, azimuth, elevation) and gain g with ``luma ≈ g · albedo_luma · shading(n)``.

    luma, albedo_luma (P,), normals (P,3) of one scan's valid texels. Returns (4,) = (k_a, az, el, g).
    """
    def resid(x):
        return x[3] * albedo_luma * _shading(x[:3], normals) - luma

    x0 = np.array([0.5, 0.0, 0.2, 1.0])
    r = least_squares(resid, x0, bounds=([0.05, -1.5, -1.2, 0.05], [1.0, 1.5, 1.2, 5.0]), loss="soft_l1",
                      f_scale=0.05, max_nfev=200)
    return r.x


def normalise_lighting(colours: np.ndarray, valid: np.ndarray, normals: np.ndarray, rounds: int = 3,
                       max_texels: int = 4000, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Divide out each scan's fitted shading (module docstring).

    colours (S,H,W,3), valid (S,H,W), normals (S,H,W,3). Returns (albedo maps (S,H,W,3),
    light parameters (S,4) = k_a, azimuth, elevation (rad), gain). The fit uses at most
    ``max_texels`` random valid texels per scan.
    """
    S = colours.shape[0]
    rng = np.random.default_rng(seed)
    luma = colours @ LUMA
    seen = valid.any(0)
    albedo_luma = np.full(valid.shape[1:], np.nan)
    albedo_luma[seen] = np.nanmedian(np.where(valid[:, seen], luma[:, seen], np.nan), axis=0)
    albedo_luma = np.where(np.isfinite(albedo_luma), albedo_luma, np.nanmean(albedo_luma))
    light = np.tile([1.0, 0.0, 0.0, 1.0], (S, 1))
    shade = np.ones(valid.shape)
    for _ in range(rounds):
        for s in range(S):
            idx = np.flatnonzero(valid[s])
            if len(idx) < 50:
                continue
            pick = rng.choice(idx, min(len(idx), max_texels), replace=False)
            L, A, N = luma[s].ravel()[pick], albedo_luma.ravel()[pick], normals[s].reshape(-1, 3)[pick]
            light[s] = fit_shading(L, A, N)
            shade[s] = light[s, 3] * _shading(light[s, :3], normals[s].reshape(-1, 3)).reshape(valid.shape[1:])
        ratio = np.where(valid, luma / np.maximum(shade, 0.05), np.nan)
        new = np.full(valid.shape[1:], np.nan)
        new[seen] = np.nanmedian(ratio[:, seen], axis=0)
        albedo_luma = np.where(np.isfinite(new), new, albedo_luma)
    # fix the gain so the median scan gain is 1 (the albedo's level stays that of the data)
    g = np.median(light[:, 3])
    shade = shade / g
    light[:, 3] /= g
    albedo = np.clip(colours / np.maximum(shade, 0.05)[..., None], 0.0, 1.0)
    return np.where(valid[..., None], albedo, 0.0), light


def fill_outside(image: np.ndarray, known: np.ndarray) -> np.ndarray:
    """Copy the nearest known texel into every unknown one (so bilinear lookup near a UV
    island's edge never mixes in undefined texels). image (H,W,C), known (H,W)."""
    if known.all() or not known.any():
        return image
    _, (ri, ci) = ndimage.distance_transform_edt(~known, return_indices=True)
    return image[ri, ci]


@dataclass
class TexturePCA:
    """model: PCA of the flattened (H·W·3) albedo maps; size; inside (H,W) bool: texels of
    the layout (others are copies of the nearest inside texel)."""

    model: PCAModel
    size: int
    inside: np.ndarray

    def mean_image(self) -> np.ndarray:
        return self.model.mean.reshape(self.size, self.size, 3)

    def mode_images(self, scaled: bool = True) -> np.ndarray:
        """(K,H,W,3): modes, each × √variance when ``scaled`` (coefficients ~ N(0,1))."""
        B = self.model.basis.T * (np.sqrt(self.model.variance)[:, None] if scaled else 1.0)
        return B.reshape(-1, self.size, self.size, 3)


def texture_pca(albedo: np.ndarray, valid: np.ndarray, inside: np.ndarray, n_modes: int = 10,
                em_rounds: int = 3) -> TexturePCA:
    """PCA of albedo maps (S,H,W,3) observed where ``valid`` (S,H,W); texels inside the
    layout that a scan did not see are filled by EM (fit b on the seen texels, take the
    model's value). At most ``n_modes`` modes (fewer with fewer scans)."""
    S, H, W, _ = albedo.shape
    if S < 2:
        raise InputError(None, f"texture PCA needs at least 2 scans, got {S}", "texture_pca")
    v = valid & inside[None]
    cnt = v.sum(0)
    mean = np.where(cnt[..., None] > 0, (albedo * v[..., None]).sum(0) / np.maximum(cnt, 1)[..., None], np.nan)
    known = cnt > 0
    mean = fill_outside(np.nan_to_num(mean), known)
    X = np.where(v[..., None], albedo, mean[None]).reshape(S, -1)
    Wt = np.repeat(v.reshape(S, -1), 3, axis=1).astype(np.float64)
    k = min(n_modes, S - 1)
    model = fit_pca(X, 1.0, k, "texture")
    for _ in range(em_rounds):
        for i in range(S):
            b = model.fit(X[i], Wt[i])
            X[i] = np.where(Wt[i] > 0, X[i], model.reconstruct(b))
        model = fit_pca(X, 1.0, k, "texture")
    # texels outside the layout: copies of the nearest inside texel, in the mean and the modes
    out_idx = ndimage.distance_transform_edt(~inside, return_indices=True)[1]
    ri, ci = out_idx

    def spread(vec):
        return vec.reshape(H, W, 3)[ri, ci].reshape(-1)

    model.mean = spread(model.mean)
    model.basis = np.stack([spread(model.basis[:, j]) for j in range(model.n_modes)], 1)
    return TexturePCA(model, H, inside)
