"""Albedo for the synthetic people: the James scan's texture moved onto the ICT UV layout.

Transfer (once, :func:`transfer_texture`): James's 68 landmarks are aligned to the ICT
neutral's by a similarity, then a thin-plate spline on the same landmarks warps James
onto the ICT shape; every texel of the ICT UV layout (``uv``/``face_uv``) is mapped
to its 3D point on the ICT neutral, projected to the closest point of the warped James
surface, and coloured from James's texture there. Texels James does not cover (back of
the head, neck, James's holes) are filled with a smooth continuation of the covered
skin; the scalp above the forehead gets a dark hair colour (hair is what laser scanners
lose). Texture maps are (Ht,Wt,3) float32 in [0,1], row 0 = top (v = 1).

Per-person variation (:func:`texture_basis`, documented by its modes): a linear basis
around the James texture, so that a person's albedo is ``mean + Σ c_l mode_l`` with
``c_l ~ N(0,1)``: mode 0 lightness (±12 %), mode 1 melanin (darker and yellower),
mode 2 haemoglobin (redder), modes 3… smooth 3D patterns (wavelengths 40–110 mm:
blotchiness, tanned/pale areas), each ±7 % of the albedo. The synthetic photographs use
the same basis as their texture modes, so their texture coefficients are known.
"""

from __future__ import annotations

from dataclasses import dataclass

import igl
import numpy as np
from scipy import ndimage
from scipy.interpolate import RBFInterpolator

from facepipe.errors import InputError
from facepipe.geom.align import apply_similarity, similarity
from facepipe.geom.sampling import bilinear_uv
from facepipe.landmarks import stack
from facepipe.io.ict import IctModel
from facepipe.render import Camera, depth_and_ids

COVER_MM = 4.0            # a texel is covered by James when its closest James point is nearer
HAIR_COLOUR = np.array([0.10, 0.07, 0.05])
HAIR_Y_MM = 62.0          # scalp (uncovered, above this height on the ICT neutral) gets hair


@dataclass(frozen=True)
class UvLayout:
    """Where each texel lies on the model. tri (Ht,Wt) int32 model triangle (−1 outside the
    UV islands), bary (Ht,Wt,3), point (Ht,Wt,3) mm on the neutral (outside the islands:
    the nearest island texel's point)."""

    tri: np.ndarray
    bary: np.ndarray
    point: np.ndarray


def uv_layout(model: IctModel, size: int) -> UvLayout:
    """Rasterize the ICT UV layout into a ``size``×``size`` texture grid."""
    uv = model.uv.astype(np.float64)
    corners = np.stack([uv[:, 0] * size, (1.0 - uv[:, 1]) * size, np.ones(len(uv))], 1)
    hit = depth_and_ids(corners, model.face_uv, Camera.weak(size, size, 1.0, 0.0, 0.0))
    tri, bary = hit.tri_id, hit.bary.astype(np.float64)
    inside = tri >= 0
    pts = np.einsum("hwk,hwkd->hwd", bary, model.neutral[model.faces[np.maximum(tri, 0)]])
    _, (ri, ci) = ndimage.distance_transform_edt(~inside, return_indices=True)
    return UvLayout(tri, bary.astype(np.float32), pts[ri, ci])


def _fill(tex: np.ndarray, known: np.ndarray) -> np.ndarray:
    """Fill texels where ``known`` is False by normalised Gaussian convolution at growing scales."""
    out = tex.copy()
    have = known.copy()
    w = known.astype(np.float64)
    for sigma in (2, 4, 8, 16, 32, 64, 128):
        num = np.stack([ndimage.gaussian_filter(tex[..., c] * w, sigma) for c in range(tex.shape[2])], -1)
        den = ndimage.gaussian_filter(w, sigma)
        new = (~have) & (den > 1e-3)
        out[new] = num[new] / den[new, None]
        have |= new
    out[~have] = tex[known].mean(0)
    smooth = np.stack([ndimage.gaussian_filter(out[..., c], 6) for c in range(out.shape[2])], -1)
    blend = ndimage.gaussian_filter((~known).astype(np.float64), 2)[..., None]
    return out * (1 - blend) + smooth * blend


def transfer_texture(model: IctModel, james_vertices: np.ndarray, james_faces: np.ndarray,
                     james_corner_uv: np.ndarray, james_texture: np.ndarray, james_landmarks68: np.ndarray,
                     size: int = 512, path: str | None = None) -> tuple[np.ndarray, UvLayout, dict]:
    """The James texture on the ICT UV layout: (texture (size,size,3), layout, numbers).

    james_vertices (V,3) mm, james_faces (F,3), james_corner_uv (F,3,2), james_texture
    (H,W,3) [0,1], james_landmarks68 (68,3) mm in iBUG order. ``numbers`` reports the
    landmark residuals after the similarity (mm) and the covered fraction.
    """
    if james_landmarks68.shape != (68, 3):
        raise InputError(path, f"need 68 3D landmarks, got shape {james_landmarks68.shape}")
    tex_src = james_texture[..., :3] if james_texture.shape[2] >= 3 else np.repeat(james_texture, 3, 2)
    target = model.neutral[model.landmarks68]
    s, R, t = similarity(james_landmarks68, target)
    lm_sim = apply_similarity(james_landmarks68, s, R, t)
    v_sim = apply_similarity(james_vertices, s, R, t)
    tps = RBFInterpolator(lm_sim, target - lm_sim, kernel="thin_plate_spline", smoothing=1.0)
    v_warp = v_sim + tps(v_sim)
    lay = uv_layout(model, size)
    inside = lay.tri >= 0
    P = lay.point[inside]
    d2, fi, C = igl.point_mesh_squared_distance(P, v_warp, james_faces)
    tri = james_faces[fi]
    bc = igl.barycentric_coordinates(C, v_warp[tri[:, 0]], v_warp[tri[:, 1]], v_warp[tri[:, 2]])
    uv = np.einsum("pk,pkd->pd", bc, james_corner_uv[fi])
    colour = np.zeros((size, size, 3))
    colour[inside] = bilinear_uv(tex_src, uv)
    known = np.zeros((size, size), bool)
    known[inside] = np.sqrt(d2) < COVER_MM
    filled = _fill(colour, known)
    hair = (~known) & (lay.point[..., 1] > HAIR_Y_MM)
    soft = ndimage.gaussian_filter(hair.astype(np.float64), 3)[..., None]
    filled = filled * (1 - soft) + HAIR_COLOUR * soft
    numbers = {"similarity_rms_mm": float(np.sqrt(((lm_sim - target) ** 2).sum(1).mean())),
               "similarity_scale": s, "covered_fraction": float(known[inside].mean())}
    return np.clip(filled, 0.0, 1.0).astype(np.float32), lay, numbers


def texture_basis(mean: np.ndarray, layout: UvLayout, n_modes: int, seed: int) -> np.ndarray:
    """Per-person variation modes (n_modes,Ht,Wt,3) float32 around ``mean`` (see module doc)."""
    rng = np.random.default_rng(seed)
    fixed = [0.12 * mean, mean * np.array([-0.10, -0.13, -0.18]), mean * np.array([0.07, -0.035, -0.035])]
    modes = fixed[:n_modes]
    X = layout.point
    while len(modes) < n_modes:
        field = np.zeros(X.shape[:2])
        for _ in range(4):
            k = rng.standard_normal(3)
            k /= np.linalg.norm(k) * rng.uniform(40.0, 110.0)
            field += np.cos(2 * np.pi * (X @ k) + rng.uniform(0, 2 * np.pi))
        tint = np.array([1.0, 0.75, 0.6]) * (1.0 + 0.25 * rng.standard_normal(3))
        modes.append(0.07 * 0.5 * field[..., None] * mean * tint)
    return np.array(modes, np.float32).reshape(n_modes, *mean.shape)


def person_texture(mean: np.ndarray, modes: np.ndarray, coeffs: np.ndarray) -> np.ndarray:
    """``clip(mean + Σ coeffs_l modes_l, 0, 1)`` (Ht,Wt,3) float32."""
    c = np.asarray(coeffs, np.float32)
    return np.clip(mean + np.tensordot(c, modes[: c.size], axes=1), 0.0, 1.0).astype(np.float32)


def save_albedo(path, mean: np.ndarray, modes: np.ndarray, numbers: dict) -> None:
    """Write the albedo model (``texture_mean`` (Ht,Wt,3), ``texture_modes`` (L,Ht,Wt,3) float16)."""
    from facepipe.synth.npz import save_npz

    save_npz(path, texture_mean=mean.astype(np.float32), texture_modes=modes.astype(np.float16),
             **{k: np.float64(v) for k, v in numbers.items()})


def load_albedo(path) -> tuple[np.ndarray, np.ndarray]:
    """(texture_mean (Ht,Wt,3) float32, texture_modes (L,Ht,Wt,3) float32) from :func:`save_albedo`."""
    from facepipe.synth.npz import load_npz

    d = load_npz(path, ("texture_mean", "texture_modes"))
    return d["texture_mean"].astype(np.float32), d["texture_modes"].astype(np.float32)


def albedo_from_james(model: IctModel, obj_path, landmarks_path, size: int = 512, n_modes: int = 6,
                      seed: int = 7) -> tuple[np.ndarray, np.ndarray, dict]:
    """Read the James scan (OBJ + texture, 68 landmarks) and build (mean, modes, numbers)."""
    from facepipe.io import read_landmarks, read_mesh

    james = read_mesh(obj_path)
    if james.texture is None or james.uv is None:
        raise InputError(obj_path, "needs texture coordinates and a texture image")
    L = stack(read_landmarks(landmarks_path), [str(i) for i in range(68)], path=landmarks_path)
    mean, layout, numbers = transfer_texture(model, james.vertices, james.faces, james.corner_uv(), james.texture,
                                             L, size=size, path=str(obj_path))
    return mean, texture_basis(mean, layout, n_modes, seed), numbers
