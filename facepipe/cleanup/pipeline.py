"""The scan cleanup of the paper's section 2, end to end, for one scan.

"Shapes acquired are edited, surrounding points are deleted, holes filled, and the polygonal
mesh between lips are separated." The paper did this by hand; :func:`clean_scan` does it
from the scan and its landmarks:

1. sanity and repair (:mod:`facepipe.cleanup.repair`): units to mm, duplicates, zero-area
   faces, non-manifold edges and vertices, spikes, unreferenced vertices;
2. face region (:mod:`facepipe.cleanup.region`): the prototype's face warped onto the
   landmarks and refined onto the scan's own surface (:func:`~facepipe.cleanup.region.fit_to_surface`),
   its outline from the prototype with its jaw turned to the scan's chin first
   (:func:`~facepipe.cleanup.region.jaw_posed`) and, over the forehead, moved with the
   eyebrows seen in the scan's colour (:func:`~facepipe.cleanup.region.brow_lift_mm`);
   small pieces, outliers, surroundings dropped;
3. holes and gaps filled by a faired radial fit (:mod:`facepipe.cleanup.surface`): one surface,
   trimmed under the chin where the prototype's face ends (:func:`~facepipe.cleanup.region.chin_floor_mm`);
4. lips separated along the contact crease between the prototype's inner mouth corners
   (:mod:`facepipe.cleanup.lips`);
5. smoothing and isotropic remeshing (:mod:`facepipe.cleanup.remesh`);
6. landmarks snapped to the cleaned surface (along its normal, those more than a tolerance off
   it), and a record of what was done.

The output stays in the scan's coordinate frame, only scaled to millimetres.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np
from scipy import ndimage
from scipy.spatial import cKDTree

from facepipe.cleanup import lips as lipsmod
from facepipe.cleanup.region import (Prototype, brow_lift_mm, chin_floor_mm, drop_small_pieces, face_frame,
                                     fit_to_surface, forehead_outline, forehead_weights, jaw_weights,
                                     load_prototype, lower_border, mesh_geodesic_mm, size_ratio)
from facepipe.cleanup.remesh import remesh
from facepipe.cleanup.repair import check_input, repair, unit_scale
from facepipe.cleanup.surface import (cell_faces, fair_fit, fix_pinches, grid_geodesic_mm, make_grid,
                                      prototype_radius, region_mask, subdivide, support_mask, surface_mask)
from facepipe.errors import InputError
from facepipe.io import Mesh
from facepipe.geom.topology import mesh_summary
from facepipe.geom.triangles import face_normals, vertex_normals


@dataclass(frozen=True)
class CleanupParams:
    """Parameters of the cleanup (the same names as in ``stages/cleanup.toml``; lengths mm)."""

    units: str = "auto"                 # scan units: auto, m, cm, mm
    merge_mm: float = 1e-3              # vertices closer than this are merged
    spike_factor: float = 8.0           # drop triangles with an edge > this x the median edge
    min_piece_faces: int = 40           # pieces with fewer faces are dropped (outliers, bits)
    min_piece_area_mm2: float = 40.0    # ... or less area
    landmark_max_mm: float = 10.0       # a landmark farther than this from the surface is an error
    tps_smoothing: float = 5.0          # on the |r| kernel diagonal of the prototype warp (mm; see region.fit_tps)
    jaw_turn: float = 1.0               # the outline: the prototype's jaw turned by this share of the chin's turn (0: off)
    region_margin_mm: float = 0.0       # grow (+) or shrink (-) the prototype's outline
    forehead_margin_mm: float = 0.15    # extra growth above the brows (mm, to the outline polygon)
    forehead_similarity: float = 0.0    # ... over the forehead this share from a similarity of eyes/nose (0: off)
    brow_follow: float = 1.0            # the outline above the brows moves up this share of the brows' lift seen in the colour (0: off)
    chin_margin_mm: float = 0.0         # the fitted face ends this far (mm) below the prototype's own depth under the chin (8), scaled; < -100: off
    chin_reach_mm: float = 25.0         # under the chin the region may reach this far (mm) beyond the warped prototype's border ...
    chin_tolerance_mm: float = 25.0     # ... with this radial band (mm) there ...
    chin_geodesic_margin_mm: float = 0.0  # ... and ends where the surface lies farther from the chin (8), along the surface, than the prototype's border (scaled) plus this (mm); chin_reach_mm 0: off
    jaw_drop_factor: float = 1.0        # ... less this times the jaw's drop (chin 8 below subnasale 33, beyond the prototype's, mm)
    surface_fit_rounds: int = 3         # rounds of fitting the warped prototype onto the scan's surface (0: landmarks only)
    surface_fit_reach_mm: float = 12.0  # ... first round's reach (mm), down to 0.4 x this in the last
    surface_fit_normal_dot: float = 0.6  # ... matched normals at least this parallel (|cos|)
    surface_fit_smoothing: float = 1000.0  # ... thin-plate regulariser of the fit's warp
    surface_tolerance_mm: float = 12.0  # data farther than this (along the rays) from the fitted prototype is dropped
    mouth_tolerance_mm: float = 25.0    # ... over the mouth (lips + mouth_margin_mm) this far
    border_slack_mm: float = 3.0        # data sideways beyond the warped prototype's border by more is dropped
    grid_mm: float = 1.5                # spacing of the radial fit's grid
    centre_drop: float = 0.5            # the rays' centre: from eye level (0) toward the mouth (1)
    smoothness: float = 0.3             # fairing weight of the first fit (relative to the data weight per node)
    final_smoothness: float = 0.05      # ... of the refit, with the robust weights from the first fit
    huber_mm: float = 0.8               # robust fit: residuals beyond this are down-weighted
    reject_mm: float = 4.0              # ... and beyond this left out of the refit (flaps, spikes); 0: never
    gap_mm: float = 12.0                # shadow gaps up to this width are bridged
    bridge_mm: float = 40.0             # up/down gaps up to this to large pieces are bridged (0: off)
    bridge_piece_mm2: float = 400.0     # ... pieces of at least this area (the neck below the chin shadow)
    max_hole_mm2: float = 3000.0        # holes up to this area are filled
    mouth_open_depth_mm: float = 9.0    # deeper than this below the lips' crest = inside an open mouth
    mouth_open_min_mm: float = 3.0      # ... over at least this height
    mouth_open_gap_mm: float = 10.0     # or no data over this height between the lips: open
    crease_probe_mm: float = 3.0        # the crease's valley measure looks this far up and down
    cut_at_inner_corners: bool = True   # the slit ends at the warped prototype's inner mouth corners (60, 64), not at 48/54
    snap_cut: bool = True               # the cut's edges are moved onto the crease polyline
    cut_depth_mm: float = 1.5           # ... pushed this far (mm) deeper along the rays (the hidden bottom of the crease)
    landmark_snap: str = "normal"       # landmarks onto the cleaned surface: along its normal only, or "closest" point
    landmark_snap_tolerance_mm: float = 2.0  # ... a landmark within this of the surface stays; farther ones come to this distance
    mouth_margin_mm: float = 4.0        # the lips and this margin around them always carry surface
    target_vertices: int = 10000        # working resolution of the cleaned mesh
    remesh_iterations: int = 3          # isotropic remeshing iterations
    taubin_steps: int = 4               # Taubin smoothing steps after the remesh

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "CleanupParams":
        """From a dict (a stage's params); unknown keys are ignored (the runner checks them)."""
        names = {f.name for f in fields(cls)}
        return cls(**{k: v for k, v in d.items() if k in names})


@dataclass
class CleanResult:
    """The cleaned scan: mesh (mm, the scan's frame), landmarks (snapped, mm) and the record."""

    mesh: Mesh
    landmarks: dict[str, np.ndarray]
    report: dict[str, Any] = field(default_factory=dict)


def _closest(points: np.ndarray, V: np.ndarray, F: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Closest surface points of ``points`` (K,3) on the mesh V (N,3), F (M,3): distances (K,),
    the points (K,3) and the unit normals (K,3) of their triangles (zero-area: (0,0,0))."""
    import igl

    q = np.asarray(points, np.float64)
    d2, tri, c = igl.point_mesh_squared_distance(q, np.asarray(V, np.float64), np.asarray(F, np.int64))
    return np.sqrt(d2), c, face_normals(V, np.asarray(F)[tri])


def snap_landmarks(points: np.ndarray, V: np.ndarray, F: np.ndarray, how: str, tolerance_mm: float = 0.0
                   ) -> tuple[np.ndarray, np.ndarray]:
    """Landmarks (K,3) mm onto the surface (V (N,3), F (M,3)): ``"closest"`` surface point, or
    ``"normal"``: only the closest point's offset along its triangle's normal, so a landmark on
    a concave feature the smoothed surface bridges (an eye corner) moves onto the surface's
    tangent plane instead of sliding sideways to where the bridge is nearest.
    ``tolerance_mm`` > 0: a landmark within that distance of the surface stays where it is,
    one farther away moves only by its distance beyond it, toward the snapped point (the
    cleaned surface is smoothed and bridges concave corners by about a millimetre, so it is
    no better a guide than that; a landmark well off it, e.g. lifted from a photo, still
    comes close). Returns the distances moved (K,) mm and the snapped points (K,3)."""
    if how not in ("closest", "normal"):
        raise ValueError(f"landmark_snap must be 'normal' or 'closest', not {how!r}")
    p = np.asarray(points, np.float64)
    d, c, n = _closest(p, V, F)
    if how == "closest":
        snapped = c
    else:
        snapped = p + np.einsum("ij,ij->i", c - p, n)[:, None] * n   # a zero-area triangle: left in place
    off = snapped - p
    dist = np.linalg.norm(off, axis=1)
    if tolerance_mm > 0.0:
        keep = np.clip(dist - tolerance_mm, 0.0, None) / np.maximum(dist, 1e-12)
        snapped = p + keep[:, None] * off
    return np.linalg.norm(snapped - p, axis=1), snapped


def beyond_border_mm(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Sideways distance (N,) mm of face-frame points (N,3) beyond the border of the surface
    (vertices (P,3), faces (T,3)): the part of each point's offset from its closest surface
    point that lies in that triangle's plane (zero for a point straight over the inside)."""
    q = np.asarray(points, np.float64)
    if not len(q):
        return np.zeros(0)
    _, c, n = _closest(q, vertices, faces)
    off = q - c
    return np.linalg.norm(off - (off * n).sum(1, keepdims=True) * n, axis=1)


def crop_reach_mm(p: CleanupParams) -> float:
    """Distance (mm) from the warped prototype within which scan vertices are kept before
    repair: the radial tolerance plus the region's largest growth (under the chin: its band
    plus its reach, chin_reach_mm) plus a slack for the prototype's sampling (a superset of
    what the face region keeps)."""
    face = max(p.surface_tolerance_mm, p.mouth_tolerance_mm) + max(0.0, p.region_margin_mm,
                                                                   p.region_margin_mm + p.forehead_margin_mm)
    chin = max(p.chin_tolerance_mm, p.surface_tolerance_mm) + p.chin_reach_mm if p.chin_reach_mm > 0 else 0.0
    return float(max(face, chin) + 10.0)


def crop_mask(frame, vertices: np.ndarray, reach_mm: float) -> np.ndarray:
    """Vertices (N,) bool of the scan (mm, scan frame; NaN rows are False) within ``reach_mm``
    of the prototype warped onto the landmarks (``frame.warped``, face frame)."""
    Q = frame.to_face(np.nan_to_num(vertices, nan=1e12, posinf=1e12, neginf=-1e12))
    lo, hi = frame.warped.min(0) - reach_mm, frame.warped.max(0) + reach_mm
    box = (Q >= lo).all(1) & (Q <= hi).all(1) & np.isfinite(vertices).all(1)
    out = np.zeros(len(vertices), bool)
    if box.any():
        d, _ = cKDTree(frame.warped).query(Q[box], distance_upper_bound=reach_mm)
        out[np.flatnonzero(box)] = np.isfinite(d)
    return out


def clean_scan(mesh: Mesh, landmarks: dict[str, np.ndarray], params: CleanupParams | None = None,
               prototype: Prototype | None = None, path: str | Path | None = None,
               item: str | None = None) -> CleanResult:
    """Clean one raw scan (see the module doc). mesh: the raw scan in its file units;
    landmarks: name (iBUG-68 index) -> (3,) in the same units. Raises InputError naming
    ``path``/``item`` for what cannot be cleaned."""
    p = params or CleanupParams()
    t_start = time.perf_counter()
    cpu_start = time.process_time()
    times: dict[str, float] = {}
    warnings: list[str] = []

    def lap(name: str, t: list[float] = [t_start]) -> None:  # noqa: B006 - a running clock
        now = time.perf_counter()
        times[name] = round(now - t[0], 4)
        t[0] = now

    # 1. sanity, units, repair
    check_input(mesh, landmarks, path, item)
    scale = unit_scale(mesh, landmarks, p.units, path, item)
    lm = {k: np.asarray(v, np.float64) * scale for k, v in landmarks.items()}
    proto = prototype if prototype is not None else load_prototype()
    frame = face_frame(lm, proto, p.tps_smoothing, path, item, 0.0)
    # the face region's outline comes from the prototype with its jaw turned to the scan's
    # chin (region.jaw_posed), warped and fitted like the plain warp; the rays, their prior
    # and the region's band stay with the plain warp
    jaw_frame = face_frame(lm, proto, p.tps_smoothing, path, item, p.jaw_turn) if p.jaw_turn > 0 else None
    # crop to the face's neighbourhood first (the region test below needs no more), so that
    # repair and fitting work on the face only, not on the torso and background
    V0 = np.asarray(mesh.vertices, np.float64) * scale
    F0 = np.asarray(mesh.faces)
    reach = crop_reach_mm(p)
    near = crop_mask(frame, V0, reach)
    F0 = F0[near[F0].all(1)]
    cropped = int(len(mesh.faces) - len(F0))
    if len(F0) < 100:
        raise InputError(path, f"no surface near the landmarks: only {len(F0)} triangles of the scan lie "
                         f"within {reach:g} mm of the face the landmarks describe (wrong landmark file, "
                         "or other units)", item)
    keepv = np.unique(F0)
    remap0 = np.full(len(V0), -1, np.int64)
    remap0[keepv] = np.arange(len(keepv))
    C0 = None if mesh.colors is None else np.asarray(mesh.colors)[keepv]
    V, F, C, repaired = repair(V0[keepv], remap0[F0], C0, p.merge_mm, p.spike_factor)
    repaired = {"faces_cropped": cropped, **repaired}
    if len(F) < 100:
        raise InputError(path, f"only {len(F)} triangles left after repair: nothing to clean", item)
    lap("repair")

    # 2. face region
    keepf, piece_counts = drop_small_pieces(V, F, p.min_piece_faces, p.min_piece_area_mm2)
    Fk = F[keepf]
    if len(Fk) == 0:
        raise InputError(path, "no piece of the scan is large enough to be a face", item)
    names = list(lm)
    d_lm, _, _ = _closest(np.array([lm[n] for n in names]), V, Fk)
    before = {n: float(d) for n, d in zip(names, d_lm)}
    if np.median(d_lm) > p.landmark_max_mm:
        raise InputError(path, f"no surface near the landmarks (median distance {np.median(d_lm):.1f} mm, "
                         f"more than {p.landmark_max_mm:g} mm): wrong landmark file, or other units", item)
    for n in ("48", "54"):
        if n in before and before[n] > p.landmark_max_mm:
            raise InputError(path, f"mouth-corner landmark {n} lies {before[n]:.1f} mm off the surface "
                             f"(at most {p.landmark_max_mm:g} mm)", item)
    far = [n for n in names if before[n] > p.landmark_max_mm]
    if far:
        warnings.append(f"landmarks {far} lie more than {p.landmark_max_mm:g} mm off the surface")
    fit_info: dict = {}
    if p.surface_fit_rounds > 0:
        used_v = np.unique(Fk)
        rm = np.full(len(V), -1, np.int64)
        rm[used_v] = np.arange(len(used_v))
        reaches = tuple(np.linspace(p.surface_fit_reach_mm, 0.4 * p.surface_fit_reach_mm, p.surface_fit_rounds))
        Qs = frame.to_face(V[used_v])
        frame, fit_info = fit_to_surface(frame, proto, Qs, vertex_normals(Qs, rm[Fk]), reaches,
                                         p.surface_fit_normal_dot, p.surface_fit_smoothing)
        if jaw_frame is not None:
            Qj = jaw_frame.to_face(V[used_v])
            jaw_frame, _ = fit_to_surface(jaw_frame, proto, Qj, vertex_normals(Qj, rm[Fk]), reaches,
                                          p.surface_fit_normal_dot, p.surface_fit_smoothing)
    W = frame.warped
    L = proto.landmarks68
    eye_mid = 0.5 * (W[L[36]] + W[L[45]])
    eye_width = float(np.linalg.norm(W[L[36]] - W[L[45]]))
    mouth_mid = 0.5 * (W[L[48]] + W[L[54]])
    grid = make_grid(W, eye_mid + p.centre_drop * (mouth_mid - eye_mid), eye_width, p.grid_mm)
    brow_row = grid.angles(0.5 * (W[L[19]] + W[L[24]])[None])[0][0]
    # the outline (and the sideways border test below): the jaw-turned warp, and over the
    # forehead, where no landmark is, partly the prototype placed by a similarity
    # (the jaw-turned warp only where the prototype turns with the jaw, region.jaw_weights:
    # above the mouth the two warps differ only by how the thin-plate spline extrapolates)
    outline = W
    if jaw_frame is not None:
        outline = W + jaw_weights(proto)[:, None] * (frame.to_face(jaw_frame.to_scan(jaw_frame.warped)) - W)
    outline = forehead_outline(outline, frame.landmarks, proto, p.forehead_similarity)
    # ... and moved up or down with the eyebrows seen in the scan's colour (where the warp,
    # extrapolating above the eyes, puts the brows off, it puts the forehead's top off too)
    brow_lift, brows_found = brow_lift_mm(frame, proto, V, Fk, C) if p.brow_follow > 0 else (0.0, 0)
    if brow_lift:
        outline = outline + np.outer(p.brow_follow * brow_lift * forehead_weights(proto), [0.0, 1.0, 0.0])
    region = region_mask(grid, outline, proto.border, p.region_margin_mm, p.forehead_margin_mm, brow_row)
    cell_mm = grid.rho * grid.step
    # under the chin the face ends on the neck, where neither the landmarks nor the scan say
    # where (the warp's extrapolation below the chin depends on the head's pitch and the
    # jaw): there the region reaches chin_reach_mm beyond the warped border, and is trimmed
    # after the fit by the distance from the chin along the fitted surface (below)
    lower_zone = np.zeros(grid.shape, bool)
    chin_ext = np.zeros(grid.shape, bool)
    br, bc, _ = grid.angles(W[proto.border])
    I0, J0 = np.mgrid[0:grid.shape[0], 0:grid.shape[1]]
    _, nearest_b = cKDTree(np.c_[br, bc]).query(np.c_[I0.ravel(), J0.ravel()])
    nearest_b = nearest_b.reshape(grid.shape)           # the closest border vertex of each node (grid angles)
    out_mm = ndimage.distance_transform_edt(~region) * cell_mm
    if p.chin_reach_mm > 0 and "8" in frame.landmarks:
        # below the chin (8) only, on rays whose closest border vertex is one under the chin
        row8 = grid.angles(frame.landmarks["8"][None])[0][0]
        lower_zone = np.isin(nearest_b, lower_border(proto)) & (I0 < row8)
        chin_ext = lower_zone & ~region & (out_mm <= p.chin_reach_mm)
    region_all = region | chin_ext
    rproto = prototype_radius(grid, W)
    Q = frame.to_face(V)
    vr, vc, vrad = grid.angles(Q)
    H, Wd = grid.shape
    vi, vj = np.clip(np.rint(vr).astype(int), 0, H - 1), np.clip(np.rint(vc).astype(int), 0, Wd - 1)
    inb = (vr > -0.5) & (vr < H - 0.5) & (vc > -0.5) & (vc < Wd - 0.5)
    # the mouth keeps the wider band: the inside of an open mouth, or lips fused over a
    # recessed sheet, is what tells an open mouth from a closed one (below)
    mouth_zone = lipsmod.lip_polygon_mask(grid.shape, *grid.angles(W[L[lipsmod.OUTER_LIP]])[:2])
    zone_nodes = max(int(round(p.mouth_margin_mm / (grid.rho * grid.step))), 0)
    if zone_nodes:
        mouth_zone = ndimage.binary_dilation(mouth_zone, iterations=zone_nodes)
    tol = np.where(mouth_zone[vi, vj], max(p.mouth_tolerance_mm, p.surface_tolerance_mm), p.surface_tolerance_mm)
    tol = np.where(chin_ext[vi, vj], max(p.chin_tolerance_mm, p.surface_tolerance_mm), tol)
    vin = inb & region_all[vi, vj] & (np.abs(vrad - rproto[vi, vj]) < tol)
    # ... and over the warped prototype in 3D: a point whose closest prototype point lies on
    # its border, sideways of it by more than the margin, is beyond the face (the neck below
    # a dropped jaw lies on the rays through the prototype's chin, within the radial band);
    # not under the chin's extension, which the distance along the surface trims instead
    side = vin & ~chin_ext[vi, vj]
    vin[side] = beyond_border_mm(Q[side], outline, proto.faces) <= max(p.region_margin_mm, 0.0) + p.border_slack_mm
    # outward-facing only: the rays leave the face through its outside
    Fr = Fk[vin[Fk].all(1)]
    if len(Fr) < 100:
        raise InputError(path, f"only {len(Fr)} triangles of the scan lie in the face region around the "
                         "landmarks", item)
    used = np.unique(Fr)
    remap = np.full(len(V), -1, np.int64)
    remap[used] = np.arange(len(used))
    S, sw = subdivide(Q[used], remap[Fr], max_edge=p.grid_mm)
    sr, sc, srad = grid.angles(S)
    support = support_mask(grid.shape, sr, sc)
    lap("region")

    # 3. one surface: holes and gaps filled by the faired fit
    lm_nodes = np.zeros(grid.shape, bool)
    lr, lc, _ = grid.angles(np.array(list(frame.landmarks.values())))
    ok = (lr >= 0) & (lr < H) & (lc >= 0) & (lc < Wd)
    lm_nodes[np.rint(lr[ok]).astype(int).clip(0, H - 1), np.rint(lc[ok]).astype(int).clip(0, Wd - 1)] = True
    gap_nodes = max(int(round(0.5 * p.gap_mm / cell_mm)), 1)
    lip_r, lip_c, _ = grid.angles(W[L[lipsmod.OUTER_LIP]])
    lipmask = lipsmod.lip_polygon_mask(grid.shape, lip_r, lip_c)
    # the mouth and a margin around it always carry surface (filled where the scanner missed
    # it, e.g. a dropout reaching the border over a mouth corner), so that the lips can be cut
    mouth_nodes = lipmask.copy()
    for n in ("48", "54"):
        if n in frame.landmarks:
            cr, cc, _ = grid.angles(frame.landmarks[n][None])
            mouth_nodes[int(np.clip(round(cr[0]), 0, H - 1)), int(np.clip(round(cc[0]), 0, Wd - 1))] = True
    margin_nodes = max(int(round(p.mouth_margin_mm / cell_mm)), 0)
    if margin_nodes:
        mouth_nodes = ndimage.binary_dilation(mouth_nodes, iterations=margin_nodes)
    mask, holes = surface_mask(support, region_all, gap_nodes, int(p.max_hole_mm2 / cell_mm ** 2), lm_nodes,
                               force=mouth_nodes, bridge_nodes=int(round(p.bridge_mm / cell_mm)),
                               min_piece_nodes=max(int(p.bridge_piece_mm2 / cell_mm ** 2), 1))
    mouth_filled = mouth_nodes & region_all & ~ndimage.binary_dilation(support)
    if mouth_filled.any():
        warnings.append(f"no scan data over {mouth_filled.sum() * cell_mm ** 2:.0f} mm² around the mouth: "
                        "filled by fairing")
    # mouth: open (keep the opening) or closed (cut later)
    si, sj = np.rint(sr).astype(int), np.rint(sc).astype(int)
    okn = (si >= 0) & (si < H) & (sj >= 0) & (sj < Wd)
    flat = si[okn] * Wd + sj[okn]
    cnt = np.bincount(flat, minlength=H * Wd)
    data_r = (np.bincount(flat, srad[okn], minlength=H * Wd) / np.maximum(cnt, 1)).reshape(grid.shape)
    data_r[cnt.reshape(grid.shape) == 0] = np.nan
    opening = lipsmod.mouth_opening(data_r, lipmask, p.mouth_open_depth_mm,
                                    max(int(round(p.mouth_open_min_mm / cell_mm)), 1),
                                    gap_height=max(int(round(p.mouth_open_gap_mm / cell_mm)), 2))
    mouth_open = bool(opening.any())
    mask &= ~opening

    def face_cells(m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The face's cells (rows-1, cols-1) and their nodes (rows, cols) from a node mask."""
        cells = fix_pinches(m)
        lab, n_lab = ndimage.label(cells)            # cells joined by edges: keep the face's piece
        if n_lab > 1:
            score = np.bincount(lab[lm_nodes[:-1, :-1]], minlength=n_lab + 1)[1:]
            size = np.bincount(lab.ravel(), minlength=n_lab + 1)[1:]
            cells = lab == (int(np.argmax(score * 1e9 + size)) + 1)
        nodes = np.zeros(grid.shape, bool)
        for di in (0, 1):
            for dj in (0, 1):
                nodes[di:H - 1 + di, dj:Wd - 1 + dj] |= cells
        return cells, nodes

    cells, nodes = face_cells(mask)
    rfit, _ = fair_fit(grid, nodes, sr, sc, srad, sw, p.smoothness, p.huber_mm, iterations=2, prior=rproto,
                       reject_mm=p.reject_mm if p.reject_mm > 0 else None, final_smoothness=p.final_smoothness,
                       keep_stiff=mouth_nodes)
    # the face ends under the chin where the prototype's face would (:func:`chin_floor_mm`),
    # measured on the fitted surface itself (the mouth and its margin always stay)
    floor = chin_floor_mm(frame, proto, p.chin_margin_mm, p.jaw_drop_factor)
    chin_trimmed = 0
    if floor is not None:
        I, J = np.mgrid[0:H, 0:Wd]
        below = nodes & (grid.points(I, J, np.where(nodes, rfit, grid.rho))[..., 1] < floor) & ~mouth_nodes
        if below.any():
            n_before = int(nodes.sum())
            cells, nodes = face_cells(nodes & ~below)
            chin_trimmed = n_before - int(nodes.sum())
    # ... and, under the chin, where it lies farther from the chin (8) along the fitted surface
    # than the prototype's border does on the prototype (scaled to the scan): the skin under
    # the chin keeps its length when the head tilts or the jaw drops, the warp's straight
    # extrapolation does not (the chin's shadow: measured across it over the warped prototype)
    geo_trimmed = 0
    if lower_zone.any():
        cr, cc, _ = grid.angles(frame.landmarks["8"][None])
        seed = (int(np.clip(round(cr[0]), 0, H - 1)), int(np.clip(round(cc[0]), 0, Wd - 1)))
        if not nodes[seed]:
            ii, jj = np.nonzero(nodes)
            k = int(np.argmin((ii - cr[0]) ** 2 + (jj - cc[0]) ** 2))
            seed = (int(ii[k]), int(jj[k]))
        # along the fitted surface, and over the warped prototype where the scanner left a
        # gap (the chin's shadow between the chin and the throat)
        along = grid_geodesic_mm(grid, nodes | region_all, np.where(nodes, rfit, rproto), seed)
        limit = size_ratio(frame, proto) * mesh_geodesic_mm(proto.vertices, proto.faces, proto.landmarks68[8])[
            proto.border] + p.chin_geodesic_margin_mm
        far = nodes & lower_zone & (along > limit[nearest_b]) & ~mouth_nodes
        far &= ~ndimage.binary_fill_holes(nodes & ~far)     # trimmed from the border inwards only: no new holes
        if far.any():
            n_before = int(nodes.sum())
            cells, nodes = face_cells(nodes & ~far)
            geo_trimmed = n_before - int(nodes.sum())
    gap = nodes & ~np.isfinite(rfit)
    if gap.any():   # a node the pinch repair (fix_pinches) added after a trim was not fitted: its nearest fitted radius
        idx = ndimage.distance_transform_edt(~np.isfinite(rfit), return_distances=False, return_indices=True)
        rfit = np.where(gap, rfit[tuple(idx)], rfit)
    node_index = -np.ones(grid.shape, np.int64)
    ni, nj = np.nonzero(nodes)
    node_index[ni, nj] = np.arange(len(ni))
    GV = grid.points(ni, nj, rfit[ni, nj])
    GF = cell_faces(cells, node_index)
    filled_nodes = nodes & ~ndimage.binary_dilation(support)
    lap("fill")

    # 4a. the lip crease on the fitted grid (the cut itself is made on the final mesh)
    polyline = None
    if not mouth_open and "48" in frame.landmarks and "54" in frame.landmarks:
        # the slit ends where the prototype's lips part: its inner mouth corners (60, 64),
        # warped onto the scan, a few mm inside the outer corners 48 and 54 (the lips stay
        # joined at the corners of the mouth)
        ends = (W[L[60]], W[L[64]]) if p.cut_at_inner_corners else (frame.landmarks["48"], frame.landmarks["54"])
        a = grid.angles(ends[0][None])
        b = grid.angles(ends[1][None])
        probe = max(int(round(p.crease_probe_mm / cell_mm)), 1)
        rows = lipsmod.crease_path(rfit, lipmask, (a[0][0], a[1][0]), (b[0][0], b[1][0]), probe)
        if rows is None:
            warnings.append("no lip crease found between the mouth corners: lips not separated")
        else:
            c0 = int(round(min(a[1][0], b[1][0])))
            cols = np.arange(c0, c0 + len(rows))
            lo = np.clip(np.floor(rows).astype(int), 0, H - 2)
            fr = rows - lo
            rr = (1.0 - fr) * rfit[lo, cols] + fr * rfit[lo + 1, cols]
            rr = np.where(np.isfinite(rr), rr, rfit[np.clip(np.rint(rows).astype(int), 0, H - 1), cols])
            good = np.isfinite(rr)
            polyline = grid.points(rows[good], cols[good], rr[good])
            # the contact line lies behind the crease the scanner saw (its bottom, where the
            # lips touch, is hidden): the slit's edges go that much deeper along the rays
            contact_line = grid.points(rows[good], cols[good], rr[good] - p.cut_depth_mm)

    # 5. smooth and remesh
    RV, RF = remesh(GV, GF, p.target_vertices, p.remesh_iterations, p.taubin_steps)
    lap("remesh")

    # 4b. cut the lips apart along the crease
    cut_len = 0.0
    if polyline is not None and len(polyline) >= 3:
        vpath = lipsmod.trace_on_mesh(RV, RF, polyline)
        if len(vpath) >= 3:
            n_before = len(RV)
            RV, RF, orig = lipsmod.cut_mesh(RV, RF, vpath, np.array([0.0, 1.0, 0.0]))
            if p.snap_cut:
                # the cut's edges onto the crease itself (the mesh path zigzags along edges
                # about it, and smoothing has lifted the mesh out of the crease's bottom)
                # (the slit's twin vertices move with theirs; no move may collapse a triangle)
                goal = RV.copy()
                goal[vpath] = lipsmod.onto_polyline(RV[vpath], contact_line)
                dup = np.arange(n_before, len(RV))
                goal[dup] = goal[orig]
                moved = np.concatenate([vpath, dup])
                while True:
                    new = lipsmod.move_keeping_triangles(RV, RF, moved, goal[moved])
                    apart = ~(new[orig] == new[dup]).all(1)   # one twin moved, the other taken back
                    if not apart.any():
                        break
                    moved = np.setdiff1d(moved, np.concatenate([orig[apart], dup[apart]]))
                RV = new
            cut_len = float(np.linalg.norm(np.diff(RV[vpath], axis=0), axis=1).sum())
        else:
            warnings.append("the lip crease could not be traced on the mesh: lips not separated")
    lap("lips")

    # 6. back to the scan frame, colours, landmarks snapped
    out_V = frame.to_scan(RV)
    colors = None
    if C is not None:
        _, k = cKDTree(V[used]).query(out_V)
        colors = C[used][k]
    d_after, snapped = snap_landmarks(np.array([lm[n] for n in names]), out_V, RF, p.landmark_snap,
                                     p.landmark_snap_tolerance_mm)
    out_lm = {n: snapped[i] for i, n in enumerate(names)}
    summary = mesh_summary(out_V, RF)
    if summary["components"] != 1:
        warnings.append(f"cleaned surface has {summary['components']} pieces")
    lap("write")
    seconds = time.perf_counter() - t_start
    cpu_seconds = time.process_time() - cpu_start
    report = {
        "item": item, "units_scale": scale, "units": p.units,
        "vertices_in": int(len(mesh.vertices)), "faces_in": int(len(mesh.faces)),
        "vertices_out": int(len(out_V)), "faces_out": int(len(RF)),
        "repaired": repaired, **piece_counts,
        "faces_in_region": int(len(Fr)), **fit_info,
        "jaw_turn_deg": round(jaw_frame.jaw_turn_deg, 2) if jaw_frame is not None else 0.0,
        "brow_lift_mm": round(brow_lift, 2), "brow_points_found": brows_found,
        "holes_filled_mm2": [round(h * cell_mm ** 2, 1) for h in holes],
        "filled_area_mm2": round(float(filled_nodes.sum()) * cell_mm ** 2, 1),
        "chin_trimmed_mm2": round(chin_trimmed * cell_mm ** 2, 1),
        "chin_geodesic_trimmed_mm2": round(geo_trimmed * cell_mm ** 2, 1),
        "mouth_area_filled_mm2": round(float(mouth_filled.sum()) * cell_mm ** 2, 1),
        "mouth": "open" if mouth_open else "closed",
        "lip_cut_length_mm": round(cut_len, 2),
        "components": summary["components"], "boundary_loops": summary["boundary_loops"],
        "landmark_distance_before_mm": before,
        "landmark_distance_after_mm": {n: float(d) for n, d in zip(names, d_after)},
        "warnings": warnings, "seconds": round(seconds, 3),
        "cpu_seconds": round(cpu_seconds, 3), "step_seconds": times,
        "params": asdict(p),
    }
    return CleanResult(Mesh(out_V, RF, colors), out_lm, report)

