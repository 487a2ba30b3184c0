"""The bundled real inputs, converted for the pipeline: scans to PLY with per-vertex colour
and ``.pp`` landmarks; photographs to PNG with iBUG ``.pts`` landmarks."""

from __future__ import annotations


import numpy as np
from scipy import ndimage

from facepipe.errors import InputError
from facepipe.io import Mesh, detect_unit_scale, read_image, read_landmarks, read_mesh
from facepipe.synth.albedo import sample_bilinear


def vertex_colours(mesh: Mesh) -> np.ndarray | None:
    """Per-vertex colour (N,3) float32 from the mesh's texture (mean over each vertex's corners),
    its own vertex colours if it has no texture, or None."""
    if mesh.texture is None or mesh.uv is None:
        return None if mesh.colors is None else np.asarray(mesh.colors, np.float32)
    tex = mesh.texture[..., :3] if mesh.texture.shape[2] >= 3 else np.repeat(mesh.texture[..., :1], 3, 2)
    cuv = mesh.corner_uv().reshape(-1, 2)
    col = sample_bilinear(tex, cuv)
    idx = mesh.faces.reshape(-1)
    n = len(mesh.vertices)
    total = np.zeros((n, 3))
    np.add.at(total, idx, col)
    count = np.bincount(idx, minlength=n)[:, None]
    out = np.where(count > 0, total / np.maximum(count, 1), 0.5)
    return out.astype(np.float32)


def import_scan(mesh_path, landmarks_path, landmark_names=None, units: str = "mm",
                item: str | None = None) -> tuple[Mesh, dict[str, np.ndarray], float]:
    """Read a real scan and its landmarks; returns (coloured mesh in mm, landmarks in mm, scale).

    landmark_names: names (iBUG-68 indices as strings) for files with unnamed points (CSV).
    units: "mm", "cm", "m" or "auto" (see ``facepipe.io.detect_unit_scale``).
    """
    mesh = read_mesh(mesh_path)
    lm = read_landmarks(landmarks_path, names=landmark_names)
    bad = [k for k, v in lm.items() if v.shape != (3,)]
    if bad:
        raise InputError(landmarks_path, f"landmarks {bad} are not 3D points", item)
    scale = detect_unit_scale(lm, path=mesh_path, vertices=mesh.vertices, units=units)
    out = Mesh(mesh.vertices * scale, mesh.faces, vertex_colours(mesh))
    return out, {k: v * scale for k, v in lm.items()}, float(scale)


def pts_offset_evidence(image: np.ndarray, points: np.ndarray) -> dict[str, float]:
    """Mean image gradient at the landmarks read as 1-based (``as_1_based``: the iBUG rule that
    ``read_landmarks`` applies) and as 0-based (``as_0_based`` = one pixel further down-right).

    image (H,W,C) [0,1]; points (P,2) 0-based (x, y) as ``read_landmarks`` returns them.
    Landmarks sit on edges (lids, lips, jaw), so the reading with the larger value fits better.
    """
    grey = image[..., :3].mean(2) if image.shape[2] >= 3 else image[..., 0]
    g = ndimage.gaussian_gradient_magnitude(grey.astype(np.float64), 1.0)
    at = lambda p: float(ndimage.map_coordinates(g, [p[:, 1], p[:, 0]], order=1).mean())  # noqa: E731
    return {"as_1_based": at(points), "as_0_based": at(points + 1.0)}


def import_photo(image_path, pts_path, item: str | None = None) -> tuple[np.ndarray, dict[str, np.ndarray], dict]:
    """Read a photo (JPEG/PPM/PNG) and its iBUG ``.pts``; returns (image (H,W,C), points, numbers).

    Raises InputError when a landmark lies outside the image.
    """
    img = read_image(image_path)
    lm = read_landmarks(pts_path)
    P = np.array(list(lm.values()))
    if P.ndim != 2 or P.shape[1] != 2:
        raise InputError(pts_path, "expected 2D points", item)
    H, W = img.shape[:2]
    outside = (P[:, 0] < -0.5) | (P[:, 0] > W - 0.5) | (P[:, 1] < -0.5) | (P[:, 1] > H - 0.5)
    if outside.any():
        names = [n for n, o in zip(lm, outside) if o]
        raise InputError(pts_path, f"landmarks {names} lie outside the {W}x{H} image", item)
    numbers = {"width": W, "height": H, "channels": int(img.shape[2]), "landmarks": len(lm),
               **{f"edge_{k}": v for k, v in pts_offset_evidence(img, P).items()}}
    return img, lm, numbers
