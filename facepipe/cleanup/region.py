"""Step 2 of the scan cleanup (paper, section 2: "surrounding points are deleted"): the face
region, defined from the scan's landmarks.

The region is the registration prototype's face (``data/prototype/``: the area the
registered shapes cover) warped onto the scan by its landmarks: a rigid alignment of the
prototype's landmarks to the scan's, then a regularised thin-plate spline for the rest,
then a few rounds of fitting that warp to the scan's own surface (:func:`fit_to_surface`),
where the 13 landmarks say nothing (the underside of the chin, the forehead's curve).
Everything is then expressed in the *face frame*: the scan's frame rotated and shifted so
that the face looks along +z with y up and x to the subject's left (the prototype's axes),
lengths still in mm. Selecting by landmarks rather than by the largest piece matters: in
many scans the chin shadow cuts the face off the neck, so the largest piece is the torso,
and the landmarks themselves may lie on several pieces.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from facepipe import DATA_DIR
from facepipe.errors import InputError
from facepipe.geom.align import similarity
from facepipe.geom.topology import connected_components, edge_length_graph
from facepipe.geom.triangles import face_areas, vertex_normals

DEFAULT_PROTOTYPE = DATA_DIR / "prototype" / "prototype.npz"
LEFT_RIGHT_PAIRS = (("36", "45"), ("39", "42"), ("31", "35"), ("48", "54"), ("0", "16"), ("17", "26"))
"""Landmark pairs (subject's right, subject's left) used for the handedness check."""

JAW_FREE = ("36", "39", "42", "45", "30", "31", "33", "35")
"""Landmarks that do not move with the jaw (eye corners, nose): the face's size without its
expression's jaw drop or mouth opening."""


@dataclass(frozen=True)
class Prototype:
    """The registration prototype: vertices (P,3) mm (x subject's left, y up, +z forward),
    faces (T,3) int32, landmarks68 (68,) vertex index per iBUG point, border (B,) the outer
    boundary loop (vertex indices in order)."""

    vertices: np.ndarray
    faces: np.ndarray
    landmarks68: np.ndarray
    border: np.ndarray


def load_prototype(path: str | Path = DEFAULT_PROTOTYPE) -> Prototype:
    """Read ``prototype.npz`` (see ``data/prototype/README.md``); InputError on a bad file."""
    import igl

    path = Path(path)
    try:
        d = np.load(path)
        V, F, L = d["vertices"].astype(np.float64), d["faces"].astype(np.int32), d["landmarks68"].astype(np.int64)
    except (OSError, KeyError, ValueError) as e:
        raise InputError(path, f"cannot read the prototype: {e}") from None
    loops = igl.boundary_loop_all(F)
    if not loops:
        raise InputError(path, "the prototype has no boundary loop")
    border = np.asarray(max(loops, key=lambda lp: np.linalg.norm(np.diff(V[lp], axis=0), axis=1).sum()))
    return Prototype(V, F, L, border)


def rigid(src: np.ndarray, dst: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares rotation and translation with ``dst ≈ src @ R.T + t`` (src, dst (K,3),
    K >= 3): :func:`facepipe.geom.align.similarity` without scale. Returns R (3,3), t (3,)."""
    _, R, t = similarity(src, dst, scale=False)
    return R, t


@dataclass(frozen=True)
class Tps:
    """A 3D thin-plate spline (kernel |r|) with an affine part: f(x) = A x + b + Σ w_k |x - c_k|."""

    centres: np.ndarray   # (K,3)
    weights: np.ndarray   # (K,3)
    affine: np.ndarray    # (4,3): rows x, y, z, 1

    def __call__(self, x: np.ndarray) -> np.ndarray:
        """Warp points x (N,3) -> (N,3)."""
        x = np.asarray(x, np.float64)
        K = np.linalg.norm(x[:, None, :] - self.centres[None], axis=2)
        return K @ self.weights + np.c_[x, np.ones(len(x))] @ self.affine


def fit_tps(src: np.ndarray, dst: np.ndarray, smoothing: float = 5.0) -> Tps:
    """3D thin-plate spline (kernel |r|, the biharmonic kernel of R³) with f(src) ≈ dst (K,3)
    each; ``smoothing`` (mm) is added on the diagonal of the |r| kernel matrix. Note: that is
    SciPy's RBFInterpolator with kernel "linear" (-r) and smoothing = -``smoothing`` (the same
    warp to 1e-12 mm), so it does not regularise in SciPy's sense; the landmarks are not
    matched exactly (about 1.5 mm at 5). The shared :func:`facepipe.geom.tps.tps_warp`
    (r² log r) measured worse coverage with it (all 59 simulated scans, surface_tolerance_mm
    25: 97.72 -> 97.61 %, outside 1.07 -> 1.01 %), and "linear" with a proper smoothing of
    0.5-20 more outside on 15 scans, so the face region keeps this one. With fewer than 5 points only the
    rigid-plus-scale part can be trusted, so the kernel weights are zero."""
    K = len(src)
    P = np.c_[src, np.ones(K)]
    if K < 5:
        A, *_ = np.linalg.lstsq(P, dst, rcond=None)
        return Tps(src, np.zeros((K, 3)), A)
    G = np.linalg.norm(src[:, None] - src[None], axis=2) + smoothing * np.eye(K)
    M = np.zeros((K + 4, K + 4))
    M[:K, :K], M[:K, K:], M[K:, :K] = G, P, P.T
    rhs = np.zeros((K + 4, 3))
    rhs[:K] = dst
    sol = np.linalg.lstsq(M, rhs, rcond=None)[0]
    return Tps(src, sol[:K], sol[K:])


@dataclass(frozen=True)
class FaceFrame:
    """The face frame of one scan: ``face = (scan - t) @ R`` (scan = face @ R.T + t), mm.

    warped (P,3): the prototype warped onto the scan's landmarks, in the face frame;
    landmarks: the scan's landmarks in the face frame; used: the names used for the warp;
    jaw_turn_deg: the turn of the prototype's jaw before the warp (:func:`jaw_posed`; 0: none).
    """

    R: np.ndarray
    t: np.ndarray
    warped: np.ndarray
    landmarks: dict[str, np.ndarray]
    used: tuple[str, ...]
    jaw_turn_deg: float = 0.0

    def to_face(self, p: np.ndarray) -> np.ndarray:
        return (np.asarray(p, np.float64) - self.t) @ self.R

    def to_scan(self, q: np.ndarray) -> np.ndarray:
        return np.asarray(q, np.float64) @ self.R.T + self.t


def face_frame(landmarks: dict[str, np.ndarray], proto: Prototype, tps_smoothing: float = 5.0,
               path: str | Path | None = None, item: str | None = None, jaw_turn: float = 0.0) -> FaceFrame:
    """Align the prototype to the scan's landmarks (names = iBUG-68 indices, points in mm).

    Needs at least 4 landmarks that are not all on a line, one of them off the eye/mouth
    line (e.g. the nose tip 30). Raises InputError for too few landmarks and for left/right
    swapped landmarks (a reflection fits them better than any rotation). ``jaw_turn`` > 0: the
    prototype's jaw is first turned about its hinge, by this fraction of the turn that takes
    its chin to the scan's (:func:`jaw_posed`), then warped.
    """
    names = tuple(sorted((n for n in landmarks if n.isdigit() and 0 <= int(n) < 68), key=int))
    if len(names) < 4:
        raise InputError(path, f"the cleanup needs at least 4 iBUG-68 landmarks, got {sorted(landmarks)}", item)
    src = proto.vertices[proto.landmarks68[[int(n) for n in names]]]
    dst = np.array([landmarks[n] for n in names], np.float64)
    if np.linalg.svd(dst - dst.mean(0), compute_uv=False)[1] < 5.0:
        raise InputError(path, f"landmarks {list(names)} lie on a line: no face frame", item)
    _check_handedness(src, dst, names, path, item)
    base, turn_deg = jaw_posed(proto, dict(zip(names, dst)), jaw_turn) if jaw_turn > 0 else (proto.vertices, 0.0)
    src = base[proto.landmarks68[[int(n) for n in names]]]
    R, t = rigid(src, dst)
    local = (dst - t) @ R
    tps = fit_tps(src, local, tps_smoothing)
    warped = tps(base)
    return FaceFrame(R, t, warped, {n: local[i] for i, n in enumerate(names)}, names, turn_deg)


JAW_OPEN_MAX_DEG = 40.0
"""The jaw's turn (:func:`jaw_posed`) is held within +-this (degrees): beyond it the chin
landmark is taken for an error, not for a jaw."""


def jaw_hinge(proto: Prototype) -> np.ndarray:
    """The prototype's jaw hinge (3,) mm, on its midplane (x = 0): as far back as the jaw
    contour's upper ends (iBUG 0, 16, beside the ears) and as high as the nose tip (30),
    about where the jaw joints lie in front of the ears. The hinge axis is the prototype's x."""
    V, L = proto.vertices, proto.landmarks68
    return np.array([0.0, V[L[30], 1], 0.5 * (V[L[0], 2] + V[L[16], 2])])


def jaw_weights(proto: Prototype, vertices: np.ndarray | None = None) -> np.ndarray:
    """How much (P,) in [0, 1] each prototype vertex turns with the jaw: by its angle about the
    hinge (:func:`jaw_hinge`) in the midplane's y-z view, 0 at and above the upper lip (51),
    1 at and below the lower lip (57), a smooth step in between. The mouth corners lie
    farther back, at about the lower lip's angle, so they turn fully; the warp then puts
    them on their landmarks. vertices (P,3): others in the prototype's frame (default its own)."""
    V = proto.vertices if vertices is None else vertices
    H, L = jaw_hinge(proto), proto.landmarks68

    def ang(q: np.ndarray) -> np.ndarray:
        return np.arctan2(q[..., 1] - H[1], q[..., 2] - H[2])

    a_up, a_lo = ang(proto.vertices[L[51]]), ang(proto.vertices[L[57]])
    u = np.clip((a_up - ang(V)) / (a_up - a_lo), 0.0, 1.0)
    return u * u * (3.0 - 2.0 * u)


def jaw_free_similarity(proto: Prototype, landmarks: dict[str, np.ndarray]
                        ) -> tuple[float, np.ndarray, np.ndarray] | None:
    """The similarity (s, R (3,3), t (3,)) that takes the prototype's jaw-independent landmarks
    (:data:`JAW_FREE`: eye corners, nose) onto those of ``landmarks`` (names = iBUG-68
    indices, mm, any frame); None with fewer than 3 of them."""
    names = [n for n in JAW_FREE if n in landmarks]
    if len(names) < 3:
        return None
    src = proto.vertices[proto.landmarks68[[int(n) for n in names]]]
    return similarity(src, np.array([landmarks[n] for n in names]))


def jaw_posed(proto: Prototype, landmarks: dict[str, np.ndarray], fraction: float = 1.0
              ) -> tuple[np.ndarray, float]:
    """The prototype's vertices (P,3) mm with its jaw turned about the hinge to the scan's chin,
    and the angle turned (degrees, + = opened further than the prototype's).

    landmarks: the scan's (names = iBUG-68 indices, mm, any frame). The scan's chin 8 is
    brought into the prototype's frame by the similarity of the jaw-independent landmarks
    (:data:`JAW_FREE`: eye corners, nose), and the angle is the turn about the hinge's x
    axis that takes the prototype's chin there (held within +-:data:`JAW_OPEN_MAX_DEG`,
    times ``fraction``); each vertex turns by that angle times its :func:`jaw_weights`. A
    thin-plate warp on the landmarks alone stretches the prototype down to a dropped chin
    and drags the jaw's sides down the neck with it; the skin of the lower face turns with
    the jaw instead. Unchanged (angle 0) without the chin or with fewer than 3
    jaw-independent landmarks."""
    T = jaw_free_similarity(proto, landmarks)
    if "8" not in landmarks or T is None:
        return proto.vertices, 0.0
    L = proto.landmarks68
    s, R, t = T
    chin = (np.asarray(landmarks["8"], np.float64) - t) @ R / s      # the scan's chin, prototype frame
    H = jaw_hinge(proto)
    c0 = proto.vertices[L[8]] - H
    c1 = chin - H
    angle = float(np.arctan2(c0[1], c0[2]) - np.arctan2(c1[1], c1[2]))   # + : the chin turned down
    angle = float(np.clip(angle, -np.radians(JAW_OPEN_MAX_DEG), np.radians(JAW_OPEN_MAX_DEG)))
    angle *= fraction
    a = -angle * jaw_weights(proto)
    d = proto.vertices - H
    cy, sy = np.cos(a), np.sin(a)
    out = proto.vertices.copy()
    out[:, 1] = H[1] + cy * d[:, 1] + sy * d[:, 2]
    out[:, 2] = H[2] - sy * d[:, 1] + cy * d[:, 2]
    return out, float(np.degrees(angle))


def forehead_outline(warped: np.ndarray, landmarks: dict[str, np.ndarray], proto: Prototype, weight: float,
                     ramp_mm: float = 10.0) -> np.ndarray:
    """The warped prototype ``warped`` (P,3) (face frame, mm; ``landmarks`` the scan's in
    the same frame) with its forehead moved toward the prototype placed by a similarity
    alone (scale, rotation, shift of the jaw-independent landmarks :data:`JAW_FREE`): for
    the face region's outline over the forehead (stage param forehead_similarity, off by
    default: measured no better than moving the margin).

    No landmark lies above the eyes, so above the brows the thin-plate warp and the fit to
    the scan's surface (which moves along the normal only, not along a smooth forehead)
    extrapolate; a similarity keeps the prototype's own proportion of forehead height to
    eye and nose size. Vertices more than ``ramp_mm`` above the prototype's brows (iBUG 19,
    24) take ``weight`` of the similarity's position (0: the warp, 1: the similarity), those
    below the brows none, a linear ramp between. Fewer than 3 jaw-independent landmarks:
    the warp unchanged."""
    T = jaw_free_similarity(proto, landmarks) if weight > 0.0 else None
    if T is None:
        return warped
    s, R, t = T
    placed = s * proto.vertices @ R.T + t
    w = weight * forehead_weights(proto, ramp_mm)
    return warped + w[:, None] * (placed - warped)


def forehead_weights(proto: Prototype, ramp_mm: float = 10.0) -> np.ndarray:
    """How much (P,) in [0, 1] each prototype vertex belongs to the forehead above the brows:
    0 at and below the prototype's brows (the mean height y of iBUG 19 and 24), 1 from
    ``ramp_mm`` (mm, prototype frame) above them on, linear between."""
    V, L = proto.vertices, proto.landmarks68
    brow = 0.5 * (V[L[19], 1] + V[L[24], 1])
    return np.clip((V[:, 1] - brow) / max(ramp_mm, 1e-9), 0.0, 1.0)


def brow_lift_mm(frame: FaceFrame, proto: Prototype, vertices: np.ndarray, faces: np.ndarray,
                 colors: np.ndarray | None, min_found: int = 2) -> tuple[float, int]:
    """How far (mm) the eyebrows seen in the scan's colour lie above where the warp puts them.

    The eyebrows' upper edge (iBUG 18-25, those not among the scan's own landmarks) is looked
    for near the prototype's brow points in ``frame.warped`` (:func:`facepipe.cues.brows.detect_brows`,
    the darkness of the brow on the skin, along lines walked up the surface); each found
    point's offset from its prototype point is taken along the face frame's up axis (y).
    vertices (N,3) mm and faces (M,3): the scan in its own frame (``frame.to_face`` maps it);
    colors (N,3) in [0, 1] or [0, 255], or None. Returns (the median offset, mm, + = the
    brows higher; 0.0 with fewer than ``min_found`` points found or without colour, the
    number of points found). The 13 landmarks have none above the eyes: the warp's
    forehead is extrapolated, and where it puts the brows too low or too high it puts the
    forehead's top edge so too (measured on the 59 simulated scans: the fitted warp's top
    edge minus the true one, -0.96 +- 2.65 mm over the forehead's width; with the brows'
    offset added, 0.12 +- 2.41 mm)."""
    from facepipe.cues.brows import BROW_NAMES, detect_brows, luminance
    from facepipe.geom.surface import SurfaceQuery

    names = [n for n in BROW_NAMES if n not in frame.landmarks]
    if colors is None or not names or len(faces) == 0:
        return 0.0, 0
    L = proto.landmarks68
    predicted = frame.warped[L[[int(n) for n in names]]]
    pts, _ = detect_brows(SurfaceQuery(vertices, faces), luminance(colors), frame.to_scan(predicted),
                          frame.R[:, 1], frame.R[:, 0])
    found = np.isfinite(pts).all(1)
    if found.sum() < max(min_found, 1):
        return 0.0, int(found.sum())
    up = frame.to_face(pts[found])[:, 1] - predicted[found, 1]
    return float(np.median(up)), int(found.sum())


def fit_to_surface(frame: FaceFrame, proto: Prototype, points: np.ndarray, normals: np.ndarray,
                   reach_mm: tuple[float, ...] = (12.0, 8.0, 5.0), normal_dot: float = 0.6,
                   smoothing: float = 1e3, step: int = 3) -> tuple[FaceFrame, dict]:
    """The landmark warp of the prototype refined onto the scan's surface (a few rounds of
    non-rigid ICP): the prototype then follows a dropped jaw, the underside of the chin and
    the forehead's curve where the 13 landmarks say nothing.

    points (S,3), normals (S,3) (unit, either orientation): the scan's surface in the face
    frame (mm). Each round (one per entry of ``reach_mm``) every ``step``-th prototype vertex
    whose closest scan point lies within that many mm, with normals at least ``normal_dot``
    parallel (|cos|: a merged scan's orientation may flip), is moved onto that point's
    tangent plane (point-to-plane, so flat skin does not drag the prototype sideways); the
    prototype's landmark vertices stay where the landmark warp put them; a thin-plate spline
    through these moves (:func:`facepipe.geom.tps.tps_warp`, ``smoothing`` its
    regulariser, kernel units mm² log mm) carries all vertices along. Returns the frame with
    the refined ``warped`` (P,3) and a record (matched fraction per round, mean move mm).
    """
    from scipy.spatial import cKDTree

    from facepipe.geom.tps import tps_warp

    W0 = frame.warped
    W = W0.copy()
    lmv = np.unique(proto.landmarks68[[int(n) for n in frame.used]])
    ctrl = np.setdiff1d(np.arange(0, len(W), max(int(step), 1)), lmv)
    tree = cKDTree(np.asarray(points, np.float64))
    nrm = np.asarray(normals, np.float64)
    matched = []
    for reach in reach_mm:
        nW = vertex_normals(W, proto.faces)[ctrl]
        d, k = tree.query(W[ctrl], distance_upper_bound=float(reach))
        ok = np.isfinite(d)
        ok[ok] = np.abs((nW[ok] * nrm[k[ok]]).sum(1)) >= normal_dot
        matched.append(round(float(ok.mean()), 3) if len(ok) else 0.0)
        if ok.sum() < 10:
            break
        x, n = W[ctrl[ok]], nrm[k[ok]]
        target = x + ((points[k[ok]] - x) * n).sum(1, keepdims=True) * n
        f = tps_warp(np.r_[W[lmv], x], np.r_[W[lmv], target], smoothing)
        W = f(W)
    info = {"surface_fit_matched": matched,
            "surface_fit_mean_move_mm": round(float(np.linalg.norm(W - W0, axis=1).mean()), 2)}
    return replace(frame, warped=W), info


def _check_handedness(src: np.ndarray, dst: np.ndarray, names: tuple[str, ...], path, item) -> None:
    """Left/right swapped landmarks: a mirror image of the prototype fits them much better
    than the prototype itself (the face is not symmetric under a swap of the landmark names)."""
    def residual(s: np.ndarray) -> float:
        R, t = rigid(s, dst)
        return float(np.sqrt(((s @ R.T + t - dst) ** 2).sum(1).mean()))

    mirrored = src * np.array([-1.0, 1.0, 1.0])
    direct, mirror = residual(src), residual(mirrored)
    # a swap of a right/left pair moves points by a face width; mirror-fitting undoes it
    if mirror < 0.5 * direct and direct > 8.0:
        pairs = [f"{a}/{b}" for a, b in LEFT_RIGHT_PAIRS if a in names and b in names]
        raise InputError(path, f"landmarks look left/right swapped (handedness): the mirrored face fits them "
                         f"{direct / max(mirror, 1e-9):.1f}x better (rms {mirror:.1f} mm against {direct:.1f} mm); "
                         f"check the pairs {pairs}", item)


def pieces(faces: np.ndarray, n_vertices: int) -> np.ndarray:
    """Connected piece label of every face (M,) int (pieces joined by shared edges)."""
    return connected_components(faces, n_vertices)[np.asarray(faces)[:, 0]]


def drop_small_pieces(vertices: np.ndarray, faces: np.ndarray, min_faces: int, min_area_mm2: float
                      ) -> tuple[np.ndarray, dict]:
    """Mask (M,) of faces in pieces with at least ``min_faces`` faces and ``min_area_mm2`` area:
    outlier clusters, floating bits and hair tips are small pieces."""
    lab = pieces(faces, len(vertices))
    a = face_areas(vertices, faces)
    n = np.bincount(lab)
    area = np.bincount(lab, a)
    big = (n >= min_faces) & (area >= min_area_mm2)
    return big[lab], {"pieces": int(len(n)), "small_pieces_dropped": int((~big).sum())}


def chin_floor_mm(frame: FaceFrame, proto: Prototype, margin_mm: float = 0.0, jaw_drop_factor: float = 1.0
                  ) -> float | None:
    """The lowest face-frame height y (mm) the face region may reach under the chin, or None
    (no chin landmark 8, or ``margin_mm`` < -100: off).

    The warp extrapolates below the chin landmark: on a dropped jaw it stretches the
    prototype's underside of the chin down the neck, while the skin there turns with the jaw
    (about its hinge near the ears) and reaches less far down. So the face ends no lower
    below the chin (8) than the prototype's own face does below its chin, scaled to the
    scan's size (the rms spread of the landmarks used, over the prototype's), less
    ``jaw_drop_factor`` times the jaw's drop (how much farther the chin lies below the
    subnasale 33 than on the scaled prototype; 0 when it lies less far), plus ``margin_mm``.
    """
    if margin_mm < -100.0 or "8" not in frame.landmarks:
        return None
    names = [n for n in frame.used if n in frame.landmarks]
    q = np.array([frame.landmarks[n] for n in names])
    P0 = proto.vertices[proto.landmarks68[[int(n) for n in names]]]
    size = float(np.sqrt(((q - q.mean(0)) ** 2).sum() / max(((P0 - P0.mean(0)) ** 2).sum(), 1e-12)))
    y8 = proto.vertices[proto.landmarks68[8], 1]
    depth = size * float(y8 - proto.vertices[:, 1].min())
    if "33" in frame.landmarks:
        drop = (frame.landmarks["33"][1] - frame.landmarks["8"][1]) - size * float(
            proto.vertices[proto.landmarks68[33], 1] - y8)
        depth -= jaw_drop_factor * max(drop, 0.0)
    return float(frame.landmarks["8"][1] - depth - margin_mm)


def size_ratio(frame: FaceFrame, proto: Prototype, names: tuple[str, ...] | None = JAW_FREE) -> float:
    """The scan's face size over the prototype's (dimensionless): the rms spread of the
    landmarks ``names`` (default :data:`JAW_FREE`: eye corners and nose, which do not move
    with the jaw), in the face frame, over the spread of the same landmarks on the prototype.
    With fewer than 3 of them on the scan, or ``names`` None, all the landmarks used: a
    dropped jaw (chin 8, lower lip 57 lower) then reads as a larger face, by 10-20 % on
    the simulated dropped-jaw scans."""
    avail = [n for n in (names or ()) if n in frame.landmarks]
    if len(avail) < 3:
        avail = [n for n in frame.used if n in frame.landmarks]
    q = np.array([frame.landmarks[n] for n in avail])
    P0 = proto.vertices[proto.landmarks68[[int(n) for n in avail]]]
    return float(np.sqrt(((q - q.mean(0)) ** 2).sum() / max(((P0 - P0.mean(0)) ** 2).sum(), 1e-12)))


def mesh_geodesic_mm(vertices: np.ndarray, faces: np.ndarray, source: int) -> np.ndarray:
    """Distance (N,) mm along the edges of the mesh (vertices (N,3) mm, faces (M,3)) from
    vertex ``source`` (Dijkstra; inf where not connected). Edge paths overestimate the true
    geodesic by a few percent, as the grid's 8-neighbour paths (:func:`facepipe.cleanup.surface.grid_geodesic_mm`)
    it is compared with do."""
    from scipy.sparse.csgraph import dijkstra

    return dijkstra(edge_length_graph(vertices, faces), indices=int(source))


def lower_border(proto: Prototype, below_chin_mm: float = 5.0) -> np.ndarray:
    """Positions (into ``proto.border``) of the border vertices under the chin: more than
    ``below_chin_mm`` below the prototype's chin landmark 8 (its y, mm). The face ends there
    on the throat, where neither the landmarks nor the scan's edges say where (5 mm: the
    border along the jaw's sides, above, is left to the warp; on 12 simulated scans
    +10/-5/-12 mm gave coverage 98.24/98.07/97.98 % and outside 2.98/2.06/1.99 %)."""
    y8 = proto.vertices[proto.landmarks68[8], 1]
    return np.flatnonzero(proto.vertices[proto.border, 1] < y8 - below_chin_mm)

