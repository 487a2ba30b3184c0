"""The real (not simulated) inputs converted for the pipeline: scans to PLY with per-vertex
colour and ``.pp`` landmarks in mm, photographs to PNG with iBUG ``.pts`` landmarks.

Here, not in ``facepipe.io``: besides reading the files (``facepipe.io``) an import checks
that what it read can be right — units (``facepipe.io.units``), landmark names, and
landmark sets against the mesh's geometry (``facepipe.geom``), which the file layer below
the geometry does not know about. Not in ``facepipe.synth``: nothing here is simulated.

Every check runs before anything is written: :func:`import_scan` either returns a mesh and
landmarks that can be written, or raises InputError (the set cannot be right), with
:class:`ImportedScan.warnings` for what is suspicious but usable (recorded in the item's
JSON by the callers).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import igl
import numpy as np
from scipy import ndimage

from facepipe.errors import InputError
from facepipe.geom.sampling import bilinear, bilinear_uv
from facepipe.geom.triangles import face_cross
from facepipe.io import Mesh, detect_unit_scale, read_image, read_landmarks, read_mesh
from facepipe.landmarks import CANONICAL_13, IBUG68_NAMES, MIRROR_PAIRS, check_ibug_names, missing

OFF_MESH_WARN_MM = 10.0
"""A landmark farther than this from the mesh surface is reported as a warning (e.g. placed
over a hole)."""
OFF_MESH_ERROR_MM = 50.0
"""A landmark farther than this from the mesh surface cannot be right: an error."""
HANDEDNESS_MIN = 0.25
"""|cos| below which a mirror pair's left-right direction is too oblique to the face's
left-right axis to tell its handedness (a warning); below −HANDEDNESS_MIN it is swapped."""
FACE_NORMAL_RADIUS_MM = 60.0
"""Faces within this distance of the landmarks' centroid give the face's normal."""


@dataclass
class ImportedScan:
    """A converted scan: ``mesh`` (mm, per-vertex colour when the source has any),
    ``landmarks`` (mm, iBUG-68 names), ``scale`` (file units -> mm) and ``warnings``
    (messages about usable but suspicious landmarks)."""

    mesh: Mesh
    landmarks: dict[str, np.ndarray]
    scale: float
    warnings: list[str] = field(default_factory=list)


def vertex_colours(mesh: Mesh) -> np.ndarray | None:
    """Per-vertex colour (N,3) float32 from the mesh's texture (mean over each vertex's corners),
    its own vertex colours if it has no texture, or None."""
    if mesh.texture is None or mesh.uv is None:
        return None if mesh.colors is None else np.asarray(mesh.colors, np.float32)
    tex = mesh.texture[..., :3] if mesh.texture.shape[2] >= 3 else np.repeat(mesh.texture[..., :1], 3, 2)
    cuv = mesh.corner_uv().reshape(-1, 2)
    col = bilinear_uv(tex, cuv)
    idx = mesh.faces.reshape(-1)
    n = len(mesh.vertices)
    total = np.zeros((n, 3))
    np.add.at(total, idx, col)
    count = np.bincount(idx, minlength=n)[:, None]
    out = np.where(count > 0, total / np.maximum(count, 1), 0.5)
    return out.astype(np.float32)


def face_normal(vertices: np.ndarray, faces: np.ndarray, landmarks: dict[str, np.ndarray]) -> np.ndarray | None:
    """The face's outward normal (3,) unit: the area-weighted normal of the faces within
    ``FACE_NORMAL_RADIUS_MM`` of the landmarks' centroid, turned towards the nose tip ("30")
    when it is present (the nose stands out of the face, so a mesh wound inwards still
    gives the outward side). None when no face is near or the normals cancel."""
    P = np.array(list(landmarks.values()))
    c = P.mean(0)
    f = np.asarray(faces)
    near = (np.linalg.norm(vertices[f].mean(1) - c, axis=1) < FACE_NORMAL_RADIUS_MM)
    n = face_cross(vertices, f[near]).sum(0)
    if not np.linalg.norm(n) > 0:
        return None
    n = n / np.linalg.norm(n)
    if "30" in landmarks and len(landmarks) > 1:
        others = np.array([p for k, p in landmarks.items() if k != "30"]).mean(0)
        if (landmarks["30"] - others) @ n < 0:
            n = -n
    return n


def handedness(landmarks: dict[str, np.ndarray], normal: np.ndarray) -> dict[tuple[str, str], float]:
    """For each mirror pair (subject's right R, left L) of :data:`MIRROR_PAIRS` present:
    cos of the angle between ``L - R`` and the face's left-right axis ``up × normal``.

    ``up`` points from the mouth and chin to the eyes (means of the points present, so a
    left-right swap does not change it). In the model frame (x towards the subject's left,
    y up, face towards +z) a correct pair gives ≈ +1, a swapped pair ≈ −1. Empty when
    ``up`` cannot be formed (no eye point or no mouth/chin point)."""
    eyes = [landmarks[n] for n in ("36", "39", "42", "45") if n in landmarks]
    low = [landmarks[n] for n in ("48", "54", "51", "57", "8") if n in landmarks]
    if not eyes or not low:
        return {}
    up = np.mean(eyes, 0) - np.mean(low, 0)
    axis = np.cross(up, normal)
    if not np.linalg.norm(axis) > 0:
        return {}
    axis /= np.linalg.norm(axis)
    out = {}
    for r, l in MIRROR_PAIRS:
        if r in landmarks and l in landmarks:
            d = landmarks[l] - landmarks[r]
            if np.linalg.norm(d) > 0:
                out[(r, l)] = float(d @ axis / np.linalg.norm(d))
    return out


def check_landmarks(mesh: Mesh, landmarks: dict[str, np.ndarray], path=None, item: str | None = None) -> list[str]:
    """Check a landmark set (mm, iBUG names) against its mesh (mm); returns warnings.

    Errors (InputError naming ``path``): a landmark more than ``OFF_MESH_ERROR_MM`` from
    the surface; a mirror pair whose left and right are swapped (:func:`handedness`).
    Warnings: landmarks ``OFF_MESH_WARN_MM``–``OFF_MESH_ERROR_MM`` off the surface, mirror
    pairs whose handedness cannot be told, and a set lacking some of the 13 canonical
    landmarks that registration needs (the register stage refuses such a scan)."""
    warnings: list[str] = []
    names = list(landmarks)
    P = np.array([landmarks[n] for n in names])
    d2, _, _ = igl.point_mesh_squared_distance(P, np.ascontiguousarray(mesh.vertices, np.float64),
                                               np.ascontiguousarray(mesh.faces, np.int64))
    dist = np.sqrt(d2)
    far = [(n, d) for n, d in zip(names, dist) if d > OFF_MESH_ERROR_MM]
    if far:
        raise InputError(path, "landmarks far off the mesh surface cannot be right: " + ", ".join(
            f"{n} ({IBUG68_NAMES[int(n)]}) {d:.0f} mm" for n, d in far) + f" (more than {OFF_MESH_ERROR_MM:g} mm)", item)
    warnings += [f"landmark {n} ({IBUG68_NAMES[int(n)]}) is {d:.1f} mm off the mesh surface"
                 for n, d in zip(names, dist) if d > OFF_MESH_WARN_MM]
    normal = face_normal(mesh.vertices, mesh.faces, landmarks)
    if normal is not None:
        for (r, l), c in handedness(landmarks, normal).items():
            pair = f"{r} ({IBUG68_NAMES[int(r)]}) and {l} ({IBUG68_NAMES[int(l)]})"
            if c < -HANDEDNESS_MIN:
                raise InputError(path, f"landmarks {pair} are swapped: the subject's right point lies on the "
                                 f"subject's left of the face (cos {c:.2f} against the face's left-right axis)", item)
            if c < HANDEDNESS_MIN:
                warnings.append(f"landmarks {pair}: cannot tell left from right (cos {c:.2f} against the "
                                "face's left-right axis)")
    lack = missing(landmarks, CANONICAL_13)
    if lack:
        warnings.append(f"registration needs the 13 canonical landmarks; lacks {len(lack)}: {', '.join(lack)}")
    return warnings


def import_scan(mesh_path, landmarks_path, landmark_names=None, units: str = "mm",
                item: str | None = None) -> ImportedScan:
    """Read a real scan and its landmarks, check them, and convert to mm (nothing is written).

    landmark_names: names (iBUG-68 indices as strings) for files with unnamed points (CSV).
    units: "mm", "cm", "m" or "auto" (see ``facepipe.io.detect_unit_scale``; the mesh's
    extent must agree with the landmarks'). Raises InputError for names that are not
    iBUG-68 indices, landmarks that are not 3D, implausible units and landmark sets that
    cannot be right (:func:`check_landmarks`).
    """
    lm = read_landmarks(landmarks_path, names=landmark_names)
    check_ibug_names(lm, landmarks_path)
    bad = [k for k, v in lm.items() if v.shape != (3,)]
    if bad:
        raise InputError(landmarks_path, f"landmarks {bad} are not 3D points", item)
    mesh = read_mesh(mesh_path)
    scale = detect_unit_scale(lm, path=mesh_path, vertices=mesh.vertices, units=units)
    out = Mesh(mesh.vertices * scale, mesh.faces, vertex_colours(mesh))
    lm_mm = {k: v * scale for k, v in lm.items()}
    warnings = check_landmarks(out, lm_mm, landmarks_path, item)
    return ImportedScan(out, lm_mm, float(scale), warnings)


def pts_offset_evidence(image: np.ndarray, points: np.ndarray) -> dict[str, float]:
    """Mean image gradient at the landmarks read as 1-based (``as_1_based``: the iBUG rule that
    ``read_landmarks`` applies) and as 0-based (``as_0_based`` = one pixel further down-right).

    image (H,W,C) [0,1]; points (P,2) 0-based (x, y) as ``read_landmarks`` returns them.
    Landmarks sit on edges (lids, lips, jaw), so the reading with the larger value fits better.
    """
    grey = image[..., :3].mean(2) if image.shape[2] >= 3 else image[..., 0]
    g = ndimage.gaussian_gradient_magnitude(grey.astype(np.float64), 1.0)
    return {"as_1_based": float(bilinear(g, points).mean()), "as_0_based": float(bilinear(g, points + 1.0).mean())}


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
