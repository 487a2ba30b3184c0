"""The scan cleanup (issue 8): each step, the bad inputs, and a real-scan-like case built here:
a merged multi-view mesh in metres with hair spikes, a shirt, duplicated vertices and
non-manifold edges, fused lips."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from facepipe import DATA_DIR, PROJECT_ROOT
from facepipe.cleanup import CleanupParams, clean_scan
from facepipe.cleanup import lips, region, repair, surface
from facepipe.errors import InputError
from facepipe.geom.topology import boundary_loops, connected_components, manifoldness
from facepipe.geom.triangles import face_areas
from facepipe.io import Mesh, read_landmarks, read_mesh, write_landmarks, write_mesh
from facepipe.io.ict import load_ict
from facepipe.synth.closure import Closure

CANON = ("36", "39", "42", "45", "30", "31", "35", "33", "48", "54", "51", "57", "8")
FAST = CleanupParams(grid_mm=1.5, target_vertices=4000, remesh_iterations=2)


def grid_mesh(n=30, h=1.0):
    """A flat n x n vertex grid (mm) in the xy plane, two triangles per cell."""
    x, y = np.meshgrid(np.arange(n) * h, np.arange(n) * h)
    V = np.c_[x.ravel(), y.ravel(), np.zeros(n * n)]
    g = np.arange(n * n).reshape(n, n)
    a, b, c, d = g[:-1, :-1].ravel(), g[:-1, 1:].ravel(), g[1:, :-1].ravel(), g[1:, 1:].ravel()
    return V, np.concatenate([np.c_[a, b, d], np.c_[a, d, c]]).astype(np.int32)


# ----------------------------------------------------------------------------- a real-scan-like case


@pytest.fixture(scope="module")
def real_like():
    """The ICT neutral face with eye caps and a mouth sheet fused to the lips, as two
    overlapping "views" (duplicated vertices along the seam), hair spikes on the forehead,
    a shirt below the chin, a few non-manifold edges, outlier specks; in metres."""
    model = load_ict(DATA_DIR / "ict-face" / "ict_face_lite.npz")
    closed = Closure(model).close(model.neutral)
    V, F = closed.vertices.copy(), closed.faces.astype(np.int64)
    keep = (closed.tri_kind > 0) | (model.region[np.minimum(F, model.n_vertices - 1)].max(1) == 0)
    F = F[keep]
    # a second view: the left half's faces again on duplicated vertices (merge must weld them)
    left = F[(V[F][:, :, 0] > 0).all(1)]
    dup_idx = np.unique(left)
    remap = np.full(len(V), -1)
    remap[dup_idx] = len(V) + np.arange(len(dup_idx))
    V = np.concatenate([V, V[dup_idx]])
    F = np.concatenate([F[~np.isin(np.arange(len(F)), np.flatnonzero((V[F][:, :, 0] > 0).all(1)))], remap[left]])
    rng = np.random.default_rng(0)
    lm = {n: model.neutral[model.landmarks68[int(n)]] for n in CANON}
    top = lm["30"] + np.array([0.0, 75.0, -5.0])
    # hair spikes: long thin triangles from forehead vertices
    fh = np.flatnonzero((np.linalg.norm(V - top, axis=1) < 25))[:30]
    tips = V[fh] + np.array([0.0, 40.0, 15.0]) + rng.normal(0, 3, (len(fh), 3))
    base = len(V)
    V = np.concatenate([V, tips])
    F = np.concatenate([F, np.c_[fh[:-1], fh[1:], base + np.arange(len(fh) - 1)]])
    # a shirt: a curved sheet below the chin
    sx, sy = np.meshgrid(np.linspace(-150, 150, 40), np.linspace(-230, -140, 15))
    S = np.c_[sx.ravel(), sy.ravel(), 60 - 0.004 * sx.ravel() ** 2]
    g = np.arange(15 * 40).reshape(15, 40)
    a, b, c, d = g[:-1, :-1].ravel(), g[:-1, 1:].ravel(), g[1:, :-1].ravel(), g[1:, 1:].ravel()
    base = len(V)
    V = np.concatenate([V, S])
    F = np.concatenate([F, base + np.concatenate([np.c_[a, b, d], np.c_[a, d, c]])])
    # non-manifold edges: a third triangle on some cheek edges
    cheek = F[np.linalg.norm(V[F].mean(1) - (lm["48"] + np.array([-25.0, 10, 0])), axis=1) < 8][:5]
    base = len(V)
    V = np.concatenate([V, V[cheek[:, 0]] + np.array([0.0, 0.0, 4.0])])
    F = np.concatenate([F, np.c_[cheek[:, 1], cheek[:, 2], base + np.arange(len(cheek))]])
    # outlier specks floating in front of the face
    base = len(V)
    V = np.concatenate([V, lm["30"] + np.array([0, 0, 40.0]) + rng.normal(0, 1, (3, 3))])
    F = np.concatenate([F, [[base, base + 1, base + 2]]])
    return Mesh(V / 1000.0, F.astype(np.int32)), {k: v / 1000.0 for k, v in lm.items()}


@pytest.fixture(scope="module")
def real_clean(real_like):
    mesh, lm = real_like
    return clean_scan(mesh, lm, CleanupParams(target_vertices=6000), item="real-like")


def test_real_like_scan_becomes_one_clean_surface_in_mm(real_like, real_clean):
    mesh, lm = real_like
    out = real_clean.mesh
    rep = real_clean.report
    assert rep["units_scale"] == 1000.0
    n = len(out.vertices)
    assert 4000 < n < 8000
    comps = connected_components(out.faces, n)
    assert len(np.unique(comps[np.unique(out.faces)])) == 1
    assert all(v == 0 for v in manifoldness(out.faces, n).values()), manifoldness(out.faces, n)
    loops = boundary_loops(out.faces, n)
    assert len(loops) == 2, [len(x) for x in loops]          # the border and the lip slit
    assert rep["mouth"] == "closed" and rep["lip_cut_length_mm"] > 30
    # in mm, in the scan's frame: snapped landmarks lie near the raw ones
    moved = [np.linalg.norm(p - lm[k] * 1000.0) for k, p in real_clean.landmarks.items()]
    assert np.median(moved) < 2.0 and max(moved) < 8.0, moved
    # spikes, shirt and specks are gone: nothing far above the forehead, below the chin, in front
    chin, top = lm["8"][1] * 1000, lm["30"][1] * 1000 + 75
    assert out.vertices[:, 1].min() > chin - 35 and out.vertices[:, 1].max() < top + 25
    assert out.vertices[:, 2].max() < lm["30"][2] * 1000 + 5
    assert rep["repaired"]["meshing_merge_close_vertices"] > 0
    assert rep["repaired"]["spike_faces"] > 0
    assert face_areas(out.vertices, out.faces).min() > 1e-3     # no triangle collapsed (the cut's snap)
    assert 0.0 < rep["cpu_seconds"] and 0.0 < rep["seconds"]     # the bench's speed reads cpu_seconds


def test_slit_follows_the_lip_contact(real_like, real_clean):
    """The cut runs where the lips meet (the closure's fused mouth sheet between the lip
    edges), not along the straight chord between the mouth corners."""
    out = real_clean.mesh
    n = len(out.vertices)
    loops = boundary_loops(out.faces, n)
    slit = min(loops, key=len)
    model = load_ict(DATA_DIR / "ict-face" / "ict_face_lite.npz")
    c = Closure(model)
    contact = 0.5 * (model.neutral[c.mouth_upper].mean(0) + model.neutral[c.mouth_lower].mean(0))
    assert np.abs(out.vertices[slit].mean(0)[1] - contact[1]) < 4.0
    # the slit ends at the prototype's inner mouth corners: inside the outer corners 48/54,
    # the lips stay joined at the corners of the mouth
    mm = 1000.0
    l48, l54 = real_like[1]["48"] * mm, real_like[1]["54"] * mm
    width = np.linalg.norm(l54 - l48)
    along = (out.vertices[slit] - l48) @ (l54 - l48) / width
    assert along.min() > 2.0 and along.max() < width - 2.0
    assert along.max() - along.min() > 0.75 * width


def test_slit_edges_go_below_the_seen_crease(real_like, real_clean):
    """cut_depth_mm pushes the slit's edges that far into the mouth along the rays (the
    crease's hidden bottom, where the lips touch): with 0 they stay on the seen crease; the
    surface keeps its two loops and no triangle collapses."""
    mesh, lm = real_like
    flat = clean_scan(mesh, lm, CleanupParams(target_vertices=6000, cut_depth_mm=0.0), item="real-like")
    deep_p = real_clean.report["params"]["cut_depth_mm"]
    assert deep_p >= 1.0
    z = []
    for res in (flat, real_clean):
        n = len(res.mesh.vertices)
        loops = boundary_loops(res.mesh.faces, n)
        assert len(loops) == 2
        assert face_areas(res.mesh.vertices, res.mesh.faces).min() > 1e-3
        z.append(np.median(res.mesh.vertices[min(loops, key=len), 2]))
    assert 0.4 * deep_p < z[0] - z[1] < 1.5 * deep_p, z     # the face looks along +z


def test_cut_edges_lie_on_the_crease_polyline():
    """onto_polyline moves points onto their closest point of the polyline (segments'
    insides and ends alike)."""
    poly = np.array([[0.0, 0, 0], [10, 0, 0], [20, 5, 0]])
    pts = np.array([[5.0, 2, 1], [-3, 1, 0], [15, 1, 3], [25, 9, 0]])
    out = lips.onto_polyline(pts, poly)
    assert np.allclose(out[0], [5, 0, 0]) and np.allclose(out[1], [0, 0, 0]) and np.allclose(out[3], [20, 5, 0])
    d = poly[2] - poly[1]
    t = (pts[2] - poly[1]) @ d / (d @ d)
    assert np.allclose(out[2], poly[1] + t * d)


def test_snapping_the_cut_never_collapses_a_triangle():
    """Two edge vertices that would land on the same crease point (past its end) keep the
    triangle between them: the move that would collapse or flip it is taken back."""
    V, F = grid_mesh(5, 1.0)                                     # 4 x 4 mm patch, vertices on a 1 mm grid
    path = np.array([5, 6, 7])                                   # three vertices of the row y = 1
    targets = np.array([[1.0, 1.3, 0.0], [1.0, 1.3, 0.0], [2.0, 1.3, 0.0]])  # 5 and 6 onto one point
    out = lips.move_keeping_triangles(V, F, path, targets)
    assert face_areas(out, F).min() > 0.05
    assert np.allclose(out[7], targets[2])                       # the harmless move is made
    assert not np.allclose(out[5], out[6])
    assert np.allclose(lips.move_keeping_triangles(V, F, path[2:], targets[2:])[7], targets[2])


# ----------------------------------------------------------------------------- steps


def test_repair_merges_drops_and_makes_manifold():
    V, F = grid_mesh(12)
    V = np.concatenate([V, V[:12] + 1e-5])                          # duplicated vertices
    F = np.concatenate([F, F[:3], [[0, 0, 1]], [[0, 1, len(V) - 1]]])  # duplicate + zero-area faces
    F = np.concatenate([F, [[0, 1, 50]], [[1, 0, 60]]])             # a third and fourth face on edge 0-1
    V = np.concatenate([V, [[5.0, 5.0, 500.0]]])                     # a spike
    F = np.concatenate([F, [[70, 71, len(V) - 1]]])
    V2, F2, _, counts = repair.repair(V, F)
    assert counts["spike_faces"] >= 1 and V2[:, 2].max() < 1.0
    assert counts["meshing_merge_close_vertices"] >= 12
    assert counts["meshing_remove_duplicate_faces"] >= 3
    assert all(v == 0 for k, v in manifoldness(F2, len(V2)).items() if k != "misoriented_edges")
    assert len(V2) == len(np.unique(F2))                              # no unreferenced vertices


def test_face_frame_warps_the_prototype_onto_the_landmarks():
    proto = region.load_prototype()
    R = np.array([[np.cos(0.3), 0, np.sin(0.3)], [0, 1, 0], [-np.sin(0.3), 0, np.cos(0.3)]])
    lm = {n: R @ proto.vertices[proto.landmarks68[int(n)]] * 1.05 + np.array([10, -20, -600.0]) for n in CANON}
    fr = region.face_frame(lm, proto)
    for n in CANON:
        assert np.linalg.norm(fr.warped[proto.landmarks68[int(n)]] - fr.landmarks[n]) < 1.5
    assert np.allclose(fr.to_scan(fr.to_face(lm["30"][None]))[0], lm["30"])


def test_region_tps_is_scipys_linear_kernel_with_the_smoothing_negated():
    """fit_tps (|r| kernel, smoothing on its diagonal) is SciPy's "linear" (-r) RBF warp with
    smoothing -s, as its doc says; at 0 both interpolate the landmarks."""
    from scipy.interpolate import RBFInterpolator

    rng = np.random.default_rng(3)
    src = rng.normal(0.0, 40.0, (13, 3))
    dst = src + rng.normal(0.0, 2.0, (13, 3))
    q = rng.normal(0.0, 50.0, (50, 3))
    ref = RBFInterpolator(src, dst, kernel="linear", smoothing=-5.0, degree=1)(q)
    assert np.abs(region.fit_tps(src, dst, 5.0)(q) - ref).max() < 1e-8
    assert np.abs(region.fit_tps(src, dst, 0.0)(src) - dst).max() < 1e-8


def test_surface_fit_follows_a_dropped_jaw_the_landmarks_miss():
    """The scan is the prototype with everything below the mouth turned 8 degrees down
    about a hinge behind the face; its landmarks are the prototype's except the chin (8),
    so the landmark warp leaves the jaw's underside where it was. Fitting to the surface
    brings the prototype's lower face onto the turned jaw; the landmarks stay put."""
    from facepipe.geom.triangles import vertex_normals

    P = region.load_prototype()
    V = P.vertices.copy()
    mouth_y = V[P.landmarks68[[48, 54]], 1].mean()
    hinge = np.array([0.0, mouth_y + 20.0, V[:, 2].min() - 40.0])
    a = np.radians(8.0)
    Rx = np.array([[1, 0, 0], [0, np.cos(a), np.sin(a)], [0, -np.sin(a), np.cos(a)]])
    w = np.clip((mouth_y - V[:, 1]) / 15.0, 0.0, 1.0)[:, None]          # 0 above the mouth, 1 below
    S = (1 - w) * V + w * ((V - hinge) @ Rx.T + hinge)
    names = [n for n in CANON if n != "8"]
    lm = {n: S[P.landmarks68[int(n)]] for n in names}
    fr = region.face_frame(lm, P)
    import igl

    low = (V[:, 1] < mouth_y - 25.0)

    def off_surface(W):                                  # distance (mm) to the scan's surface
        return np.sqrt(igl.point_mesh_squared_distance(W[low], S, P.faces.astype(np.int64))[0])

    before = off_surface(fr.warped)
    fitted, info = region.fit_to_surface(fr, P, S, vertex_normals(S, P.faces))
    after = off_surface(fitted.warped)
    assert before.mean() > 3.0
    assert after.mean() < 0.5 * before.mean()
    for n in names:
        k = P.landmarks68[int(n)]
        assert np.linalg.norm(fitted.warped[k] - fr.warped[k]) < 1.5
    assert len(info["surface_fit_matched"]) == 3
    # no surface near: nothing to fit, the landmark warp stays
    far, _ = region.fit_to_surface(fr, P, S + 100.0, vertex_normals(S, P.faces))
    assert np.array_equal(far.warped, fr.warped)


def test_chin_floor_stays_under_the_chin_when_the_jaw_drops():
    """The region's floor under the chin: on the prototype's own landmarks it is the
    prototype's lowest point; with the chin (and lower lip) pulled 12 mm down, as on a
    dropped jaw, the warped prototype's underside moves down with the chin, but the floor
    moves much less (the skin under the chin turns with the jaw), and without the jaw-drop
    term it would follow the chin."""
    P = region.load_prototype()
    names = ["36", "39", "42", "45", "30", "31", "35", "33", "48", "54", "51", "57", "8"]
    lm = {n: P.vertices[P.landmarks68[int(n)]] for n in names}
    ymin = P.vertices[:, 1].min()
    assert region.chin_floor_mm(region.face_frame(lm, P), P) == pytest.approx(ymin, abs=0.05)
    dropped = dict(lm)
    dropped["8"] = lm["8"] + np.array([0.0, -12.0, 0.0])
    dropped["57"] = lm["57"] + np.array([0.0, -8.0, 0.0])
    fr = region.face_frame(dropped, P)
    floor = region.chin_floor_mm(fr, P)
    assert fr.warped[:, 1].min() < ymin - 9.0                  # the warp stretches down the neck
    assert abs(floor - ymin) < 4.0                              # the floor does not
    assert region.chin_floor_mm(fr, P, jaw_drop_factor=0.0) < floor - 7.0
    assert region.chin_floor_mm(fr, P, margin_mm=-200.0) is None


def test_geodesics_on_the_grid_and_the_prototype_measure_along_the_surface():
    """On a sphere of radius 100 mm the grid's distance along the surface is the great
    circle's to within the 8-neighbour paths' few percent, a band cut out of the mask is
    walked around, and nodes it cuts off are unreachable; the mesh's edge distance on a flat
    grid is the plane distance to within the same bound (every edge counted once)."""
    g = surface.Grid(np.zeros(3), -0.5, -0.5, 0.01, (101, 101), 100.0)
    mask = np.ones(g.shape, bool)
    r = np.full(g.shape, 100.0)
    d = surface.grid_geodesic_mm(g, mask, r, (50, 50))
    I, J = np.mgrid[0:101, 0:101]
    P = g.points(I, J, r)
    great = 100.0 * np.arccos(np.clip((P * P[50, 50]).sum(-1) / 1e4, -1, 1))
    ratio = d[great > 10] / great[great > 10]
    assert ratio.min() >= 0.999 and ratio.max() < 1.09
    cut = mask.copy()
    cut[60, :90] = False                                   # a wall with a way round at its end
    d2 = surface.grid_geodesic_mm(g, cut, r, (50, 50))
    assert d2[70, 50] > d[70, 50] + 40.0
    cut[60, :] = False
    assert np.isinf(surface.grid_geodesic_mm(g, cut, r, (50, 50))[70, 50])
    V, F = grid_mesh(21, 2.0)
    dm = region.mesh_geodesic_mm(V, F, 0)
    plane = np.linalg.norm(V - V[0], axis=1)
    assert np.all(dm[1:] >= plane[1:] - 1e-9) and np.all(dm[1:] < 1.09 * plane[1:])


def test_chin_region_reaches_the_prototypes_length_down_the_throat_not_the_neck():
    """The ICT neutral with its head and neck, closed like a scan: the warped prototype's
    straight extrapolation stops short under the chin, while the surface within the
    prototype's own distance from the chin along it (chin_reach_mm) covers the face's
    underside down to the throat; the neck below stays off."""
    import igl

    model = load_ict(DATA_DIR / "ict-face" / "ict_face_lite.npz")
    closed = Closure(model).close(model.neutral)
    V, F = closed.vertices, closed.faces
    lm = {n: V[model.landmarks68[int(n)]] for n in CANON}
    nf, N0 = model.narrow_face, model.neutral
    under = np.flatnonzero(nf & (N0[:, 1] < N0[model.landmarks68[8], 1] - 12.0))
    neck = np.flatnonzero((model.region == 1) & (N0[:, 1] < N0[nf, 1].min() - 15.0) & (N0[:, 2] > -20.0))
    covered = {}
    for reach in (0.0, 25.0):
        p = CleanupParams(grid_mm=1.5, target_vertices=4000, remesh_iterations=2, chin_reach_mm=reach)
        out = clean_scan(Mesh(V, F), lm, p).mesh
        for name, idx in (("under", under), ("neck", neck)):
            d = np.sqrt(igl.point_mesh_squared_distance(V[idx], out.vertices, out.faces.astype(np.int64))[0])
            covered[name, reach] = float((d < 1.0).mean())
    assert covered["under", 0.0] < 0.8 and covered["under", 25.0] > 0.85
    assert covered["neck", 0.0] < 0.02 and covered["neck", 25.0] < 0.02


def test_fill_continues_the_curvature():
    """A hole in a sphere cap filled by the faired fit lies on the sphere, not on a flat patch."""
    g = surface.Grid(np.zeros(3), -0.5, -0.5, 0.01, (101, 101), 100.0)
    I, J = np.mgrid[0:101, 0:101]
    hole = (I - 50) ** 2 + (J - 50) ** 2 < 15 ** 2
    rows, cols = I[~hole].ravel().astype(float), J[~hole].ravel().astype(float)
    r = np.full(len(rows), 100.0)
    mask = np.ones((101, 101), bool)
    fit, _ = surface.fair_fit(g, mask, rows, cols, r, np.ones(len(r)), 0.3, 1.0)
    assert np.abs(fit[hole] - 100.0).max() < 0.05


def test_region_drops_points_beyond_the_prototype_border():
    """Points straight over the prototype's inside are kept whatever their height; points
    beside its border (the neck below the chin) are measured by how far beyond they lie."""
    from facepipe.cleanup.pipeline import beyond_border_mm

    V, F = grid_mesh(11, 2.0)                                     # a 20 x 20 mm patch
    pts = np.array([[10.0, 10.0, 15.0], [10.0, 10.0, -3.0], [10.0, -6.0, 0.0], [26.0, 10.0, -4.0]])
    d = beyond_border_mm(pts, V, F)
    assert np.allclose(d, [0.0, 0.0, 6.0, 6.0], atol=1e-6)


def test_landmark_snap_moves_along_the_normal_only():
    """A landmark beside a surface that bridges it (an eye corner under the smoothed surface)
    is moved onto the surface's plane, not slid sideways to the nearest edge; ``closest``
    is the closest surface point."""
    from facepipe.cleanup.pipeline import snap_landmarks

    V, F = grid_mesh(11, 2.0)                                     # a 20 x 20 mm patch at z = 0
    pts = np.array([[10.0, 10.0, 1.5], [24.0, 10.0, -1.0]])       # over the inside; 4 mm beside the border
    d, q = snap_landmarks(pts, V, F, "normal")
    assert np.allclose(q, [[10.0, 10.0, 0.0], [24.0, 10.0, 0.0]], atol=1e-9) and np.allclose(d, [1.5, 1.0])
    d, q = snap_landmarks(pts, V, F, "closest")
    assert np.allclose(q, [[10.0, 10.0, 0.0], [20.0, 10.0, 0.0]], atol=1e-9)
    with pytest.raises(ValueError, match="landmark_snap"):
        snap_landmarks(pts, V, F, "nearest")


def test_landmark_snap_tolerance_keeps_near_landmarks_and_brings_far_ones_close():
    """With a tolerance a landmark that near the surface stays put; one farther off moves
    along the normal to that distance from it (0: onto the surface)."""
    from facepipe.cleanup.pipeline import snap_landmarks

    V, F = grid_mesh(11, 2.0)                                     # the plane z = 0, 20 x 20 mm
    pts = np.array([[10.0, 10.0, 1.5], [10.0, 10.0, -5.0], [4.0, 6.0, 12.0]])
    moved, q = snap_landmarks(pts, V, F, "normal", 2.0)
    assert np.allclose(q, [[10.0, 10.0, 1.5], [10.0, 10.0, -2.0], [4.0, 6.0, 2.0]], atol=1e-9)
    assert np.allclose(moved, [0.0, 3.0, 10.0], atol=1e-9)
    moved0, q0 = snap_landmarks(pts, V, F, "normal", 0.0)
    assert np.allclose(q0[:, 2], 0.0, atol=1e-9) and np.allclose(q0[:, :2], pts[:, :2])


def test_crop_keeps_the_face_and_drops_what_is_far():
    from facepipe.cleanup.pipeline import CleanupParams as P, crop_mask, crop_reach_mm

    proto = region.load_prototype()
    lm = {n: proto.vertices[proto.landmarks68[int(n)]] for n in CANON}
    fr = region.face_frame(lm, proto)
    reach = crop_reach_mm(P())
    near = fr.warped + np.array([0.0, 0.0, reach - 5.0])          # in front of the face, within reach
    away = fr.warped[:1] + np.array([0.0, -400.0, 0.0])           # the torso far below
    keep = crop_mask(fr, fr.to_scan(np.concatenate([fr.warped, near, away])), reach)
    assert keep[:2 * len(fr.warped)].all() and not keep[-1]
    assert crop_reach_mm(P(region_margin_mm=5.0, chin_reach_mm=0.0)) == crop_reach_mm(P(chin_reach_mm=0.0)) + 5.0
    assert reach >= P().chin_reach_mm + P().chin_tolerance_mm + 10.0     # the throat under the chin is kept
    assert not crop_mask(fr, np.array([[np.nan, 0.0, 0.0]]), reach).any()


def test_fit_rejects_a_flap():
    """A flap of scan points 10 mm over the surface it overlaps (a merged view's flap at an
    eye) pulls the robust fit halfway at first; the refit without it lies on the surface."""
    g = surface.Grid(np.zeros(3), -0.3, -0.3, 0.01, (61, 61), 100.0)
    I, J = np.mgrid[0:61, 0:61]
    rows, cols = I.ravel().astype(float), J.ravel().astype(float)
    flap = (np.abs(rows - 30) < 3) & (np.abs(cols - 30) < 3)
    R, C = np.r_[rows, rows[flap]], np.r_[cols, cols[flap]]
    r = np.r_[np.full(len(rows), 100.0), np.full(flap.sum(), 110.0)]
    w = np.ones(len(r))
    mask = np.ones((61, 61), bool)
    kept, _ = surface.fair_fit(g, mask, R, C, r, w, 0.3, 0.8, reject_mm=None)
    fit, _ = surface.fair_fit(g, mask, R, C, r, w, 0.3, 0.8, reject_mm=4.0)
    assert kept[30, 30] > 103.0
    assert abs(fit[30, 30] - 100.0) < 0.1


def test_surface_mask_bridges_gaps_fills_holes_and_keeps_the_landmark_piece():
    support = np.zeros((60, 60), bool)
    support[5:55, 5:28] = True
    support[5:55, 31:55] = True          # a 3-node gap between two halves
    support[15:25, 10:20] = False        # a hole (wider than the gap closing)
    support[57:60, 0:3] = True           # a speck
    region_ = np.ones_like(support)
    keep = np.zeros_like(support)
    keep[30, 40] = True
    mask, holes = surface.surface_mask(support, region_, 2, 100, keep)
    assert mask[30, 29] and mask[20, 15] and not mask[58, 1]
    assert holes and max(holes) <= 100


def test_surface_mask_bridges_the_chin_shadow_to_a_large_piece_only():
    """The neck below a wide chin shadow joins the face (up/down bridge), a speck does not."""
    support = np.zeros((80, 40), bool)
    support[40:78, 5:35] = True          # the face
    support[5:20, 8:32] = True           # the neck, 20 rows below (wider than the gap closing)
    support[30:32, 1:3] = True           # a speck
    region_ = np.ones_like(support)
    keep = np.zeros_like(support)
    keep[60, 20] = True
    plain, _ = surface.surface_mask(support, region_, 2, 50, keep)
    assert not plain[10, 20] and not plain[30, 20]
    bridged, _ = surface.surface_mask(support, region_, 2, 50, keep, bridge_nodes=25, min_piece_nodes=100)
    assert bridged[10, 20] and bridged[30, 20] and not bridged[31, 2]
    short, _ = surface.surface_mask(support, region_, 2, 50, keep, bridge_nodes=10, min_piece_nodes=100)
    assert not short[10, 20]


def test_mouth_opening_tells_a_pit_from_a_crease():
    H, W = 40, 60
    I, J = np.mgrid[0:H, 0:W]
    lipmask = ((I - 20) / 12.0) ** 2 + ((J - 30) / 25.0) ** 2 < 1
    lips_r = 100 + 6 * np.exp(-((np.abs(I - 20) - 5) / 3.0) ** 2)       # two lips, a crease between
    crease = lips_r.copy()
    assert not lips.mouth_opening(crease, lipmask, 9.0, 3).any()
    pit = lips_r.copy()
    pit[(np.abs(I - 20) < 3) & (np.abs(J - 30) < 15)] = 85.0            # the inside of an open mouth
    op = lips.mouth_opening(pit, lipmask, 9.0, 3)
    assert op[20, 30] and not op[20, 5]
    dark = lips_r.copy()
    dark[19:22, 10:50] = np.nan                                          # a dropout is no opening
    assert not lips.mouth_opening(dark, lipmask, 9.0, 3).any()
    assert not lips.mouth_opening(dark, lipmask, 9.0, 3, gap_height=7).any()   # nor a low gap at the crease
    wide = lips_r.copy()
    wide[14:27, 12:48] = np.nan                          # nothing seen inside a wide-open mouth, lips around
    assert not lips.mouth_opening(wide, lipmask, 9.0, 3).any()
    op = lips.mouth_opening(wide, lipmask, 9.0, 3, gap_height=7)
    assert op[20, 30] and op[15, 20] and not op[10, 30] and not op[20, 5]
    two = pit.copy()
    two[(np.abs(I - 20) < 3) & (np.abs(J - 8) < 2)] = 85.0               # a second, separate pit
    op = lips.mouth_opening(two, lipmask, 9.0, 3)
    assert op[20, 30] and not op[20, 8]                                  # one opening: the largest


def test_crease_path_follows_the_valley_not_the_chord():
    H, W = 40, 60
    I, J = np.mgrid[0:H, 0:W]
    valley_row = 20 + 4 * np.sin(np.pi * (J - 5) / 50.0)
    r = 100 - 3 * np.exp(-((I - valley_row) / 1.5) ** 2)
    rows = lips.crease_path(r, np.ones((H, W), bool), (20, 5), (20, 55))
    assert np.abs(rows - valley_row[0, 5:56]).max() <= 1.0


def test_cut_mesh_makes_a_slit_loop():
    V, F = grid_mesh(20)
    path = np.arange(5, 15) + 10 * 20                   # a row of interior vertices
    V2, F2, orig = lips.cut_mesh(V, F, path, np.array([0.0, 1.0, 0.0]))
    assert len(orig) == len(path) - 2
    assert len(boundary_loops(F2, len(V2))) == 2
    assert all(v == 0 for v in manifoldness(F2, len(V2)).values())


# ----------------------------------------------------------------------------- bad inputs


@pytest.fixture(scope="module")
def small_scan(real_like):
    mesh, lm = real_like
    return Mesh(mesh.vertices * 1000.0, mesh.faces), {k: v * 1000.0 for k, v in lm.items()}


def expect(mesh, lm, *words):
    with pytest.raises(InputError) as e:
        clean_scan(mesh, lm, FAST, path="scan.ply", item="x")
    msg = str(e.value)
    assert "scan.ply" in msg, msg
    for w in words:
        assert w in msg, msg


def test_bad_inputs_are_clear_errors(small_scan):
    mesh, lm = small_scan
    expect(Mesh(np.zeros((0, 3)), np.zeros((0, 3), np.int32)), lm, "no vertices")
    expect(Mesh(np.full((10, 3), np.nan), np.array([[0, 1, 2]] * 200, np.int32)), lm, "NaN")
    expect(Mesh(mesh.vertices, np.zeros((0, 3), np.int32)), lm, "point cloud")
    expect(Mesh(mesh.vertices / 1000.0, mesh.faces), lm, "another unit")              # mesh m, landmarks mm
    far = {k: v + np.array([0, 0, 200.0]) for k, v in lm.items()}
    expect(mesh, far, "no surface near")
    swapped = dict(lm)
    for a, b in (("36", "45"), ("39", "42"), ("31", "35"), ("48", "54")):
        swapped[a], swapped[b] = lm[b], lm[a]
    expect(mesh, swapped, "left/right swapped")
    off = dict(lm)
    off["48"] = lm["48"] + np.array([0, 0, 30.0])
    expect(mesh, off, "mouth-corner landmark 48")


def test_cli_cleans_one_file_and_refuses_overwriting_the_input(tmp_path, small_scan):
    mesh, lm = small_scan
    raw, pp = tmp_path / "raw.ply", tmp_path / "raw.pp"
    write_mesh(raw, Mesh(mesh.vertices / 1000.0, mesh.faces))
    write_landmarks(pp, {k: v / 1000.0 for k, v in lm.items()})
    out = tmp_path / "clean.ply"
    cmd = [sys.executable, "-m", "facepipe", "cleanup", str(raw), "--landmarks", str(pp), "--units", "m",
           "--out", str(out)]
    p = subprocess.run(cmd, cwd=PROJECT_ROOT, capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    clean = read_mesh(out)
    assert len(read_landmarks(out.with_suffix(".pp"))) == len(CANON)
    assert out.with_suffix(".json").is_file() and np.ptp(clean.vertices[:, 0]) > 80      # mm
    bad = subprocess.run(cmd[:-1] + [str(raw)], cwd=PROJECT_ROOT, capture_output=True, text=True, timeout=60)
    assert bad.returncode != 0 and "Traceback" not in bad.stderr


# ----------------------------------------------------------------------------- jaw and forehead


def _proto_landmarks(P, names=CANON):
    return {n: P.vertices[P.landmarks68[int(n)]].copy() for n in names}


def _turn_about(P, pts, deg):
    """Points (K,3) of the prototype turned by ``deg`` about its jaw hinge's x axis (+: down)."""
    H = region.jaw_hinge(P)
    a = -np.radians(deg)
    d = pts - H
    out = pts.copy()
    out[:, 1] = H[1] + np.cos(a) * d[:, 1] + np.sin(a) * d[:, 2]
    out[:, 2] = H[2] - np.sin(a) * d[:, 1] + np.cos(a) * d[:, 2]
    return out


def test_size_ratio_does_not_grow_with_a_dropped_jaw():
    """The chin trim's radius is scaled by the face's size: from the eye corners and the nose,
    so that a dropped jaw (chin 8 and lower lip 57 lower) does not read as a larger face and
    keep more throat. With all 13 landmarks the same scan reads 10 % larger or more."""
    P = region.load_prototype()
    lm = {n: 1.1 * v for n, v in _proto_landmarks(P).items()}
    dropped = dict(lm)
    dropped["8"] = lm["8"] + np.array([0.0, -30.0, -8.0])
    dropped["57"] = lm["57"] + np.array([0.0, -20.0, -4.0])
    fr, frd = region.face_frame(lm, P), region.face_frame(dropped, P)
    assert region.size_ratio(fr, P) == pytest.approx(1.1, abs=0.01)
    assert region.size_ratio(frd, P) == pytest.approx(1.1, abs=0.01)
    assert region.size_ratio(frd, P, names=None) > 1.1 * 1.08          # the old scaling
    few = {n: v for n, v in dropped.items() if n in ("36", "45", "8", "57")}   # < 3 jaw-free: all used
    assert region.size_ratio(region.face_frame(few, P), P) > 1.1 * 1.05


def test_jaw_turns_about_its_hinge_to_the_scans_chin():
    """A scan whose chin, lower lip and mouth corners are the prototype's turned 20 degrees
    about the jaw hinge, the whole face scaled 1.05 and moved: jaw_posed finds the 20 degrees, puts the
    prototype's chin on the scan's (in the prototype's frame), turns the lower lip by the
    full angle and leaves the eyes, the nose and the upper lip where they were; the region's
    outline from it (face_frame with jaw_turn 1) follows the jaw's side back, where the
    plain warp stretches it down."""
    P = region.load_prototype()
    L = P.landmarks68
    lm = _proto_landmarks(P)
    for n in ("8", "57", "48", "54"):
        lm[n] = _turn_about(P, lm[n][None], 20.0)[0]
    Rz = np.array([[np.cos(0.2), -np.sin(0.2), 0.0], [np.sin(0.2), np.cos(0.2), 0.0], [0.0, 0.0, 1.0]])
    moved = {n: 1.05 * v @ Rz.T + np.array([3.0, -40.0, 500.0]) for n, v in lm.items()}
    posed, deg = region.jaw_posed(P, moved)
    assert deg == pytest.approx(20.0, abs=0.2)
    assert np.linalg.norm(posed[L[8]] - lm["8"]) < 0.5
    assert np.linalg.norm(posed[L[57]] - lm["57"]) < 0.5
    for n in (36, 45, 30, 33, 51, 27):
        assert np.linalg.norm(posed[L[n]] - P.vertices[L[n]]) < 1e-9
    assert region.jaw_posed(P, {n: v for n, v in moved.items() if n != "8"})[1] == 0.0
    assert region.jaw_posed(P, _proto_landmarks(P))[1] == pytest.approx(0.0, abs=1e-6)
    # the jaw's side (iBUG 4, 12: above the jaw's angle) turns back, not straight down
    plain = region.face_frame(lm, P)
    turned = region.face_frame(lm, P, jaw_turn=1.0)
    truth = _turn_about(P, P.vertices[L[[4, 12]]], 20.0)
    err_plain = np.linalg.norm(plain.to_scan(plain.warped[L[[4, 12]]]) - truth, axis=1)
    err_turned = np.linalg.norm(turned.to_scan(turned.warped[L[[4, 12]]]) - truth, axis=1)
    assert (err_turned < 0.5 * err_plain).all() and (err_plain > 5.0).all()


def test_forehead_outline_keeps_the_prototypes_proportion_above_the_brows():
    """Above the brows the outline moves to the prototype placed by the similarity of the eye
    and nose landmarks (here the prototype scaled 1.1): the forehead's top where the
    landmarks say the face's size puts it, whatever the warp extrapolated; below the brows
    the warp stays; weight 0 changes nothing."""
    P = region.load_prototype()
    V, L = P.vertices, P.landmarks68
    lm = {n: 1.1 * v for n, v in _proto_landmarks(P).items()}
    warped = 1.1 * V + np.where(V[:, 1:2] > 50.0, np.array([0.0, 9.0, 0.0]), 0.0)   # a warp 9 mm too high up top
    out = region.forehead_outline(warped, lm, P, 1.0)
    brow = 0.5 * (V[L[19], 1] + V[L[24], 1])
    top = V[:, 1] > brow + 10.0
    assert np.abs(out[top] - 1.1 * V[top]).max() < 1e-6
    low = V[:, 1] < brow
    assert np.array_equal(out[low], warped[low])
    half = region.forehead_outline(warped, lm, P, 0.5)
    assert np.allclose(half[top & (V[:, 1] > 50.0), 1], 1.1 * V[top & (V[:, 1] > 50.0), 1] + 4.5)
    assert region.forehead_outline(warped, lm, P, 0.0) is warped


def _browed_prototype(P, edge_mm):
    """The prototype upsampled once (a finer mesh than the prototype the warp moves), turned
    10 degrees about y and moved, coloured skin with a dark band (cos² dip, 8 mm high) over the
    brows whose upper edge lies ``edge_mm`` above the prototype's brow points (iBUG 17-26,
    interpolated across x); returns (vertices, faces, colours (N,3), the 13 landmarks)."""
    import igl

    V, F = igl.upsample(P.vertices, P.faces.astype(np.int64), 1)
    V, F = np.asarray(V), np.asarray(F, np.int64)
    bp = P.vertices[P.landmarks68[17:27]]
    order = np.argsort(bp[:, 0])
    edge = np.interp(V[:, 0], bp[order, 0], bp[order, 1]) + edge_mm
    u = (V[:, 1] - (edge - 2.0)) / 8.0
    inside = (np.abs(u) < 0.5) & (V[:, 0] > bp[:, 0].min() - 3) & (V[:, 0] < bp[:, 0].max() + 3) & (V[:, 2] > 0)
    lum = np.where(inside, 0.6 - 0.45 * np.cos(np.pi * u) ** 2, 0.6)
    a = np.radians(10.0)
    R = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    t = np.array([4.0, -20.0, 300.0])
    lm = {n: P.vertices[P.landmarks68[int(n)]] @ R.T + t for n in CANON}
    return V @ R.T + t, F, np.repeat(lum[:, None], 3, 1), lm


def test_brow_lift_reads_how_far_the_brows_lie_above_the_warps():
    """brow_lift_mm on the prototype's own surface (landmarks exact, so the warp puts the
    brows where the prototype has them) with the brow band's upper edge 5 mm above them, or
    3 mm below: the lift read is +5 / -3 mm (within 1 mm), from several of the 8 points;
    without colours, or with the brows among the scan's landmarks (not searched), 0 and none."""
    P = region.load_prototype()
    for edge in (5.0, -3.0):
        V, F, C, lm = _browed_prototype(P, edge)
        fr = region.face_frame(lm, P)
        lift, n = region.brow_lift_mm(fr, P, V, F, C)
        assert lift == pytest.approx(edge, abs=1.0) and n >= 4, (edge, lift, n)
    assert region.brow_lift_mm(fr, P, V, F, None) == (0.0, 0)
    browed = {str(i): fr.warped[P.landmarks68[i]] for i in range(17, 27)}
    annotated = region.FaceFrame(fr.R, fr.t, fr.warped, {**fr.landmarks, **browed}, fr.used)
    assert region.brow_lift_mm(annotated, P, V, F, C) == (0.0, 0)
    w = region.forehead_weights(P)
    brow = 0.5 * (P.vertices[P.landmarks68[19], 1] + P.vertices[P.landmarks68[24], 1])
    assert (w[P.vertices[:, 1] <= brow] == 0).all() and (w[P.vertices[:, 1] >= brow + 10.0] == 1).all()


def test_region_margin_counts_between_grid_steps():
    """The region's margin is measured to the outline's polygon, not node to node: on the
    1.5 mm grid margins of 0, 0.5, 1 and 1.5 mm give ever larger regions (node to node, the
    first three were the same), a shrinking margin a smaller one; polygon_distance is the
    distance to the nearest edge."""
    P = region.load_prototype()
    W, L = P.vertices, P.landmarks68
    g = surface.make_grid(W, 0.5 * (W[L[36]] + W[L[45]]), float(np.linalg.norm(W[L[36]] - W[L[45]])), 1.5)
    sizes = [int(surface.region_mask(g, W, P.border, m, 0.0, 1e9).sum()) for m in (-1.0, 0.0, 0.5, 1.0, 1.5)]
    assert all(a < b for a, b in zip(sizes, sizes[1:])), sizes
    top = surface.region_mask(g, W, P.border, 0.0, 2.0, g.shape[0] / 2)     # the extra margin above a row only
    base = surface.region_mask(g, W, P.border, 0.0, 0.0, 1e9)
    assert (top[: g.shape[0] // 2] == base[: g.shape[0] // 2]).all() and top.sum() > base.sum()
    square = np.array([[0.0, 0.0], [2.0, 0.0], [2.0, 2.0], [0.0, 2.0]])
    np.testing.assert_allclose(surface.polygon_distance(np.array([[1.0, 1.0], [3.0, 1.0], [1.0, -0.5], [3.0, 3.0]]),
                                                        square), [1.0, 1.0, 0.5, np.sqrt(2.0)])


def test_refit_with_less_fairing_follows_a_crease_and_still_drops_a_flap():
    """final_smoothness: the robust weights come from the first fit, the refit is faired less.
    A V-groove 3 mm deep and 6 nodes wide (an eyelid's crease): the stiff fit (0.3) bridges
    its bottom by 0.4 mm, the refit at 0.05 by less than half that; a 10 mm flap elsewhere is
    left out of the refit all the same; None refits with the first fit's weight."""
    g = surface.Grid(np.zeros(3), -0.3, -0.3, 0.01, (61, 61), 100.0)
    I, J = np.mgrid[0:61, 0:61]
    rows, cols = I.ravel().astype(float), J.ravel().astype(float)
    groove = 100.0 - 3.0 * np.clip(1 - np.abs(cols - 40) / 3.0, 0, None)
    flap = (np.abs(rows - 30) < 3) & (np.abs(cols - 15) < 3)
    R, C = np.r_[rows, rows[flap]], np.r_[cols, cols[flap]]
    r = np.r_[groove, np.full(flap.sum(), 110.0)]
    w, mask = np.ones(len(r)), np.ones((61, 61), bool)
    stiff, _ = surface.fair_fit(g, mask, R, C, r, w, 0.3, 0.8, reject_mm=4.0)
    same, _ = surface.fair_fit(g, mask, R, C, r, w, 0.3, 0.8, reject_mm=4.0, final_smoothness=0.3)
    soft, _ = surface.fair_fit(g, mask, R, C, r, w, 0.3, 0.8, reject_mm=4.0, final_smoothness=0.05)
    np.testing.assert_allclose(same, stiff, atol=1e-6)
    assert stiff[30, 40] - 97.0 > 0.3 and soft[30, 40] - 97.0 < 0.5 * (stiff[30, 40] - 97.0)
    assert abs(soft[30, 15] - 100.0) < 0.1
