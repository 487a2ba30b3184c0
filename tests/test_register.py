"""Registration (paper §3.1 step 1): known-answer cases, the geodesic solvers, bad input."""

from __future__ import annotations

import json
import subprocess
import sys

import igl
import numpy as np
import pytest

from facepipe import PROJECT_ROOT
from facepipe.errors import InputError
from facepipe.io import Mesh, read_mesh, write_landmarks, write_mesh
from facepipe.register import (FLAG_MISSING, Params, RegistrationError, load_prototype, params_from_dict, register,
                               register_scan)
from facepipe.register.geodesic import HeatGeodesics, exact_geodesics, geodesic_domain
from facepipe.geom.tps import DegenerateLandmarks, check_landmarks

PROTO = PROJECT_ROOT / "data" / "prototype"
CANON = ("36", "39", "42", "45", "30", "31", "35", "33", "48", "54", "51", "57", "8")


@pytest.fixture(scope="module")
def proto():
    return load_prototype(PROTO / "prototype.ply", PROTO / "prototype.pp", PROTO / "prototype.npz")


def deform(x: np.ndarray) -> np.ndarray:
    """A known smooth, expression-like deformation (mm): the lower face drops and turns
    (jaw opening, up to ~12 mm), the cheeks bulge, the whole face bends a little."""
    y = x.copy()
    lower = 1.0 / (1.0 + np.exp((x[:, 1] + 45.0) / 6.0))          # ~1 below the mouth, 0 above
    y[:, 1] -= 12.0 * lower
    y[:, 2] -= 5.0 * lower
    y[:, 2] += 4.0 * np.exp(-(((np.abs(x[:, 0]) - 45.0) / 15.0) ** 2 + ((x[:, 1] + 20.0) / 20.0) ** 2))
    y[:, 0] *= 1.0 + 0.04 * np.sin(x[:, 1] / 40.0)
    return y


@pytest.fixture(scope="module")
def deformed_scan(proto):
    """The prototype upsampled once (a different, finer mesh), with the mouth sheet closed
    like a fused-lips scan, deformed by :func:`deform`, plus a rigid motion."""
    V, F = igl.upsample(proto.vertices, proto.faces.astype(np.int64), 1)
    V = np.asarray(V)
    F = np.asarray(F, np.int64)
    ang = np.radians(12.0)
    R = np.array([[np.cos(ang), 0, np.sin(ang)], [0, 1, 0], [-np.sin(ang), 0, np.cos(ang)]])
    t = np.array([5.0, -3.0, -600.0])
    Vs = deform(V) @ R.T + t
    truth = deform(proto.vertices) @ R.T + t
    lm = {n: truth[proto.landmarks[n]] for n in CANON}
    return Vs, F, lm, truth


def test_self_registration_under_known_deformation_recovers_it(proto, deformed_scan):
    V, F, lm, truth = deformed_scan
    reg = register(V, F, lm, proto, Params(method="dense"))
    err = np.linalg.norm(reg.vertices - truth, axis=1)
    assert reg.vertices.shape == proto.vertices.shape
    # the same surface, smoothly deformed, exact landmarks: recovered to about the scan's
    # resolution (edges ~2.5 mm), the largest errors where the lower face slides 12 mm along
    # itself between the landmarks. Measured 1.19 / 4.29 mm mean / p95 with the refinement's
    # earlier pull towards the landmark warp (0.05) and rest shape aligned on all 13, 1.35 /
    # 5.44 with pull 0.01 and the rest on the stable landmarks, 1.26 / 5.16 with the cotangent
    # and area weights as well: this case, the prototype's own identity with a 12 mm drop over
    # a ~20 mm band, is where the weaker pull loses; on the 59 sample scans it gains (extreme
    # 2.88 -> 2.42 mm mean, neutral 1.94 -> 1.73)
    assert err.mean() < 1.5 and np.percentile(err, 95) < 6.0, (err.mean(), np.percentile(err, 95))
    assert reg.used == list(CANON) and reg.missing == []
    assert (reg.flags & FLAG_MISSING).sum() < 0.02 * len(err)      # the whole prototype is under the scan


def test_refinement_beats_the_landmark_warp_under_landmark_noise(proto, deformed_scan):
    """With annotation-like noise on the landmarks (1.5 mm RMS, as the simulated scans) the dense
    refinement must do better than the Euclidean TPS + closest point (which follows every
    landmark's error), and the paper's plain combination must not beat the project's method."""
    V, F, lm, truth = deformed_scan
    rng = np.random.default_rng(0)
    noisy = {n: p + rng.normal(0.0, 1.5 / np.sqrt(3), 3) for n, p in lm.items()}
    err = {m: np.linalg.norm(register(V, F, noisy, proto, Params(method=m)).vertices - truth, axis=1)
           for m in ("dense", "euclidean", "paper")}
    # measured: dense 1.48 mm, euclidean 1.58 mm, paper 1.96 mm (mean; dense 1.28 with the
    # earlier pull 0.05 and all-13 rest shape, 1.53 without the cotangent/area weights)
    assert err["dense"].mean() < 0.98 * err["euclidean"].mean(), {m: e.mean() for m, e in err.items()}
    assert err["dense"].mean() < err["paper"].mean()
    assert err["dense"].mean() < 1.6


def test_single_embeddings_and_paper_run_and_land_on_the_scan(proto, deformed_scan):
    V, F, lm, truth = deformed_scan
    for method in ("paper", "embedding:0", "rigid_icp"):
        reg = register(V, F, lm, proto, Params(method=method))
        assert np.isfinite(reg.vertices).all()
        ok = reg.flags == 0
        assert np.median(reg.distance[ok]) < 0.05, method          # candidates are scan surface points


def test_heat_geodesics_match_exact_on_a_fine_plane_and_the_prototype(proto):
    n = 41
    x, y = np.meshgrid(np.linspace(0, 80, n), np.linspace(0, 80, n))
    V = np.stack([x.ravel(), y.ravel(), np.zeros(n * n)], 1)
    g = np.arange(n * n).reshape(n, n)
    F = np.concatenate([np.stack([g[:-1, :-1], g[:-1, 1:], g[1:, 1:]], -1).reshape(-1, 3),
                        np.stack([g[:-1, :-1], g[1:, 1:], g[1:, :-1]], -1).reshape(-1, 3)])
    src = g[20, 20]
    d_heat = HeatGeodesics(V, F).distances([src])
    d_true = np.linalg.norm(V - V[src], axis=1)
    assert np.abs(d_heat - d_true).mean() < 0.02 * d_true.max()
    d_exact = exact_geodesics(V, F, int(src))
    assert np.abs(d_exact - d_true).max() < 1e-6
    # on the (finer) upsampled prototype with the mouth bridged: heat within a few mm of exact
    Vu, Fu = igl.upsample(proto.vertices, proto.faces.astype(np.int64), 1)
    Vd, Fd = geodesic_domain(np.asarray(Vu), np.asarray(Fu), 200.0)
    s = proto.landmarks["30"]
    e = np.abs(HeatGeodesics(Vd, Fd).distances([s]) - exact_geodesics(Vd, Fd, s))
    assert e.mean() < 2.0 and np.percentile(e, 95) < 5.0, (e.mean(), np.percentile(e, 95))


def test_geodesic_domain_bridges_the_mouth_only(proto):
    corners = proto.vertices[[proto.landmarks["48"], proto.landmarks["54"]]]
    V, F = geodesic_domain(proto.vertices, proto.faces, 200.0, corners)
    assert len(V) == len(proto.vertices)                         # the mouth zipped, the outer rim left
    assert len(igl.boundary_loop_all(F.astype(np.int64))) == 1
    # across the bridged mouth the lips are close; around it (open mouth) far
    up, lo = proto.landmarks["62"], proto.landmarks["66"]
    bridged = exact_geodesics(V, F, up)[lo]
    opened = exact_geodesics(proto.vertices, proto.faces, up)[lo]
    assert bridged < 0.6 * opened, (bridged, opened)     # 27 vs 50 mm: the lips roll 10 mm inwards


def test_geodesic_embeddings_are_gated_by_conditioning(proto, deformed_scan):
    """Method ``geodesic`` uses an embedding's candidate only where its conditioning passes
    ``min_condition``: above every possible value (1) it reduces to ``dense`` exactly; at the
    default gate some embedding candidates count, the result differs and stays accurate."""
    from facepipe.register.registration import ScanSide

    V, F, lm, truth = deformed_scan
    scan = ScanSide(V, F, Params())
    dense = register(V, F, lm, proto, Params(method="dense"), scan=scan)
    shut = register(V, F, lm, proto, Params(method="geodesic", min_condition=1.01), scan=scan)
    assert {"36/45/8", "39/42/51", "48/54/30"} <= set(shut.candidates)       # computed, but gated out
    np.testing.assert_allclose(shut.vertices, dense.vertices, atol=1e-6)
    gated = register(V, F, lm, proto, Params(method="geodesic"), scan=scan)
    assert np.abs(gated.vertices - dense.vertices).max() > 1e-3
    assert np.linalg.norm(gated.vertices - truth, axis=1).mean() < 1.6


def test_missing_landmarks_are_reported_and_too_few_refused(proto, deformed_scan):
    V, F, lm, truth = deformed_scan
    partial = {k: v for k, v in lm.items() if k not in ("8", "48")}
    reg = register(V, F, partial, proto, Params())
    assert set(reg.missing) == {"8", "48"} and len(reg.used) == 11
    assert np.linalg.norm(reg.vertices - truth, axis=1).mean() < 2.0
    reg = register(V, F, partial, proto, Params(method="geodesic"))
    assert any("36/45/8" in n for n in reg.notes)                 # the triple with the chin is skipped
    assert np.linalg.norm(reg.vertices - truth, axis=1).mean() < 2.0
    few = register(V, F, {k: lm[k] for k in CANON[:7]}, proto, Params())     # 7: registered, with a note
    assert any("only 7 landmarks" in n for n in few.notes)
    with pytest.raises(RegistrationError, match="need at least 5"):
        register(V, F, {k: lm[k] for k in CANON[:4]}, proto, Params())
    with pytest.raises(RegistrationError, match="need at least 8"):
        register(V, F, {k: lm[k] for k in CANON[:7]}, proto, Params(min_landmarks=8))


def test_swapped_and_off_surface_landmarks_are_dropped(proto, deformed_scan):
    V, F, lm, truth = deformed_scan
    bad = dict(lm)
    bad["36"], bad["45"] = lm["45"], lm["36"]
    reg = register(V, F, bad, proto, Params())
    assert {"36", "45"} <= set(reg.missing) and any("swapped" in n for n in reg.notes)
    same = dict(lm)
    same["51"] = lm["33"] + np.array([0.0, 0.0, 0.1])            # two landmarks at one point
    reg = register(V, F, same, proto, Params())
    assert {"33", "51"} <= set(reg.missing) and any("coincide" in n for n in reg.notes)
    assert np.linalg.norm(reg.vertices - truth, axis=1).mean() < 2.0
    far = dict(lm)
    far["30"] = lm["30"] + np.array([0.0, 0.0, 40.0])
    reg = register(V, F, far, proto, Params())
    assert "30" in reg.missing and any("off the scan surface" in n for n in reg.notes)


def test_disconnected_landmark_and_degenerate_landmarks(proto, deformed_scan):
    V, F, lm, truth = deformed_scan
    # a small separate piece under landmark 33: geodesics cannot reach it
    piece = np.array([[0, 0, 0], [2, 0, 0], [0, 2, 0]], float) + lm["33"] + np.array([0, 0, 3.0])
    V2 = np.concatenate([V, piece])
    F2 = np.concatenate([F, np.array([[0, 1, 2]]) + len(V)])
    lm2 = dict(lm)
    lm2["33"] = piece[0]
    reg = register(V2, F2, lm2, proto, Params())
    assert "33" in reg.missing and any("disconnected" in n for n in reg.notes)
    with pytest.raises(DegenerateLandmarks, match="collinear"):
        check_landmarks(np.stack([np.linspace(0, 1, 6)] * 3, 1) * 50.0, 5.0, "test")
    with pytest.raises(DegenerateLandmarks, match="coincide"):
        check_landmarks(np.array([[0, 0, 0], [0, 0, 0], [10, 0, 0], [0, 10, 0.0]]), 1.0, "test")
    collinear = {n: np.array([float(k) * 10.0, 0.0, -600.0]) for k, n in enumerate(CANON)}
    with pytest.raises(RegistrationError):
        register(V, F, collinear, proto, Params())


def test_register_scan_writes_confidence_and_record(tmp_path, proto, deformed_scan):
    V, F, lm, truth = deformed_scan
    scan, lmp = tmp_path / "s.ply", tmp_path / "s.pp"
    write_mesh(scan, Mesh(V, F.astype(np.int32)))
    write_landmarks(lmp, lm)
    out = tmp_path / "reg.ply"
    r = subprocess.run([sys.executable, "-m", "facepipe", "register", str(scan), "--landmarks", str(lmp),
                        "--out", str(out)], capture_output=True, text=True, cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    m = read_mesh(out)
    assert m.vertices.shape == proto.vertices.shape and (m.faces == proto.faces).all()
    assert set(m.vertex_data) >= {"confidence", "flags", "distance_mm", "spread_mm"}
    rec = json.loads(out.with_suffix(".json").read_text())
    assert len(rec["confidence"]) == len(proto.vertices) and rec["landmarks_missing"] == []
    assert params_from_dict(rec["params"]) == Params()        # the params it ran with, read back (pdm re-registers)
    assert np.linalg.norm(m.vertices - truth, axis=1).mean() < 1.5     # 1.26 measured (the first test's case)
    lm_out = out.with_suffix(".pp").read_text()
    assert lm_out.count("<point ") == 68
    # bad input: a landmark file with 3 points -> a clear error naming the scan
    write_landmarks(lmp, {k: lm[k] for k in CANON[:3]})
    with pytest.raises(InputError, match="s.ply"):
        register_scan(scan, lmp, proto, Params())


def test_arap_refinement_pulls_a_perturbed_start_back_onto_the_surface(proto):
    """Known answer: the scan is the prototype under a rigid motion, the start is that motion
    plus a smooth 4 mm bump; the refinement removes the bump (normal and tangential)."""
    from facepipe.register.refine import RefineParams, arap_refine
    from facepipe.register.registration import ScanSide
    ang = np.radians(20.0)
    R = np.array([[1, 0, 0], [0, np.cos(ang), -np.sin(ang)], [0, np.sin(ang), np.cos(ang)]])
    truth = proto.vertices @ R.T + np.array([1.0, 2.0, 3.0])
    scan = ScanSide(truth, proto.faces, Params())
    bump = 4.0 * np.exp(-((proto.vertices[:, 0] - 20.0) ** 2 + proto.vertices[:, 1] ** 2) / 800.0)
    start = truth + bump[:, None] * np.array([0.6, 0.0, 0.8])
    li = np.array([proto.landmarks[n] for n in CANON])
    Y, w, C, _ = arap_refine(scan.query, scan.face_normals(), scan.border_face, truth, proto.faces, start, li,
                             truth[li], RefineParams(prior_weight=0.0))
    err0 = np.linalg.norm(start - truth, axis=1)
    err = np.linalg.norm(Y - truth, axis=1)
    assert err0.max() > 3.9 and err.max() < 0.3 and err.mean() < 0.05, (err.mean(), err.max())


def test_rest_shape_scale_ignores_a_dropped_jaw(proto):
    """Known answer: the scan is the prototype (true scale 1) with the jaw dropped 25 mm. The
    refinement's rest shape is aligned on the stable landmarks (eyes, nose): scale ~1, while
    a similarity on all 13 lets the chin and lower lip inflate it; and the registration from
    the stable rest beats the one from the all-13 rest."""
    from facepipe.register.registration import rest_similarity

    def jaw(x):
        y = x.copy()
        lower = 1.0 / (1.0 + np.exp((x[:, 1] + 45.0) / 5.0))
        y[:, 1] -= 25.0 * lower
        y[:, 2] -= 6.0 * lower
        return y

    V, F = igl.upsample(proto.vertices, proto.faces.astype(np.int64), 1)
    V, F = jaw(np.asarray(V)), np.asarray(F, np.int64)
    truth = jaw(proto.vertices)
    lm = {n: truth[proto.landmarks[n]] for n in CANON}
    s_stable, _, _ = rest_similarity(proto, list(CANON), lm, Params())
    s_all, _, _ = rest_similarity(proto, list(CANON), lm, Params(rest_landmarks=CANON))
    assert abs(s_stable - 1.0) < 0.01 and s_all > 1.03, (s_stable, s_all)
    few = [n for n in CANON if n not in ("36", "39", "42", "45", "30")]       # 3 stable left: all used
    assert rest_similarity(proto, few, lm, Params())[0] == pytest.approx(
        rest_similarity(proto, few, lm, Params(rest_landmarks=CANON))[0])
    err = {k: np.linalg.norm(register(V, F, lm, proto, Params(rest_landmarks=r)).vertices - truth, axis=1).mean()
           for k, r in (("stable", Params().rest_landmarks), ("all", CANON))}
    assert err["stable"] < 0.9 * err["all"], err


def test_cotan_and_area_weights_on_a_regular_grid():
    """Known answer: on a flat grid of right triangles the cotangent weight of every diagonal
    is 0 (cot 90°, dropped), an inner axis edge (two triangles) weighs twice a border one;
    Voronoi areas: inner vertices equal, border ones half, corners a quarter."""
    from facepipe.register.refine import ArapSolver

    n = 6
    x, y = np.meshgrid(np.arange(n) * 3.0, np.arange(n) * 3.0)
    V = np.stack([x.ravel(), y.ravel(), np.zeros(n * n)], 1)
    g = np.arange(n * n).reshape(n, n)
    F = np.concatenate([np.stack([g[:-1, :-1], g[:-1, 1:], g[1:, 1:]], -1).reshape(-1, 3),
                        np.stack([g[:-1, :-1], g[1:, 1:], g[1:, :-1]], -1).reshape(-1, 3)])
    uni = ArapSolver(V, F, "uniform")
    cot = ArapSolver(V, F, "cotan")
    axis = 2 * n * (n - 1)
    assert len(uni.E) == axis + (n - 1) ** 2 and np.allclose(uni.w, 1.0)
    assert len(cot.E) == axis, len(cot.E)
    d = np.abs(V[cot.E[:, 0]] - V[cot.E[:, 1]])
    assert np.allclose(d.max(1), 3.0) and np.allclose(d.min(1), 0.0)       # axis edges only
    xy = V[cot.E][:, :, :2]                                                 # (E, 2 ends, x/y)
    edge = 3.0 * (n - 1)
    on_border = np.zeros(len(cot.E), bool)
    for k in (0, 1):                                   # both ends on the same side of the grid
        on_border |= (xy[:, 0, k] == xy[:, 1, k]) & np.isin(xy[:, 0, k], [0.0, edge])
    assert on_border.sum() == 4 * (n - 1)
    assert np.allclose(cot.w[~on_border], cot.w[~on_border][0])
    assert np.allclose(cot.w[on_border], cot.w[~on_border][0] / 2)
    a = cot.area.reshape(n, n)
    assert np.allclose(a[1:-1, 1:-1], a[2, 2]) and np.allclose(a[0, 1:-1], a[2, 2] / 2)
    assert np.allclose(a[[0, 0, -1, -1], [0, -1, 0, -1]], a[2, 2] / 4)
    with pytest.raises(ValueError, match="uniform or cotan"):
        ArapSolver(V, F, "mean")


@pytest.mark.parametrize("weighting", ["uniform", "cotan"])
def test_arap_refinement_recovers_a_bump_with_either_weighting(proto, weighting):
    """The bump case below with the stage's weighting (cotan edges, area-weighted data) too."""
    from facepipe.register.refine import ArapSolver, RefineParams, arap_refine
    from facepipe.register.registration import ScanSide
    truth = proto.vertices + np.array([1.0, 2.0, 3.0])
    scan = ScanSide(truth, proto.faces, Params())
    bump = 4.0 * np.exp(-((proto.vertices[:, 0] - 20.0) ** 2 + proto.vertices[:, 1] ** 2) / 800.0)
    start = truth + bump[:, None] * np.array([0.6, 0.0, 0.8])
    li = np.array([proto.landmarks[n] for n in CANON])
    Y, _, _, _ = arap_refine(scan.query, scan.face_normals(), scan.border_face, truth, proto.faces, start, li,
                             truth[li], RefineParams(prior_weight=0.0, area_weights=weighting == "cotan"),
                             solver=ArapSolver(truth, proto.faces, weighting))
    err = np.linalg.norm(Y - truth, axis=1)
    assert err.max() < 0.3 and err.mean() < 0.05, (err.mean(), err.max())


def test_prototype_on_its_own_cut_surface_is_not_pulled_onto_the_cut(proto):
    """The prototype's own surface (upsampled once), its far cheek cut off like a
    single-view scan's, under a similarity, exact landmarks: every vertex must come back
    (the ones beyond the cut not snapped onto it but carried by the deformation, those well
    beyond it flagged missing). The earlier
    border rule snapped the vertices within 2.5 mm beyond the cut onto the cut edge,
    up to 2.5 mm inwards (and that inward pull spread into the refinement)."""
    V, F = igl.upsample(proto.vertices, proto.faces.astype(np.int64), 1)
    V, F = np.asarray(V), np.asarray(F, np.int64)
    xcut = max(proto.vertices[proto.landmarks[n], 0] for n in CANON) + 10.0
    F = F[(V[F, 0] < xcut).all(1)]
    used = np.unique(F)
    remap = -np.ones(len(V), np.int64)
    remap[used] = np.arange(len(used))
    ang = np.radians(20.0)
    R = np.array([[np.cos(ang), 0, np.sin(ang)], [0, 1, 0], [-np.sin(ang), 0, np.cos(ang)]])
    s, t = 1.08, np.array([4.0, -7.0, 300.0])
    truth = proto.vertices @ R.T * s + t
    lm = {n: truth[proto.landmarks[n]] for n in CANON}
    beyond = proto.vertices[:, 0] > xcut + 3.0       # over missing_mm / 2 beyond the cut (scale 1.08)
    reg = register(V[used] @ R.T * s + t, remap[F], lm, proto, Params(method="dense"))
    err = np.linalg.norm(reg.vertices - truth, axis=1)
    assert err.max() < 0.2, err.max()
    assert ((reg.flags & FLAG_MISSING) > 0)[beyond].all()
    # confidence: 0 where flagged, lowered near the cut (the scan's outer border), 1 well inside
    from facepipe.register.registration import ScanSide
    side = ScanSide(V[used] @ R.T * s + t, remap[F], Params())
    d = side.outer_border_distance(reg.vertices)
    ok = reg.flags == 0
    assert np.all(reg.confidence[~ok] == 0)
    assert np.all(reg.confidence[ok & (d > 10.5)] == pytest.approx(1.0))
    near = ok & (d < 2.0)
    assert near.sum() > 5 and np.all(reg.confidence[near] < 0.45), reg.confidence[near].max()
    old = register(V[used] @ R.T * s + t, remap[F], lm, proto, Params(method="dense", border="face"))
    assert np.linalg.norm(old.vertices - truth, axis=1).max() > 1.0      # the case separates the rules


def test_beyond_boundary_on_a_flat_square():
    """Closest points clamped onto the boundary count only for points off it sideways."""
    from facepipe.geom.surface import SurfaceQuery, beyond_boundary, boundary_opposite, on_surface
    V = np.array([[0, 0, 0], [10, 0, 0], [10, 10, 0], [0, 10, 0]], float)
    F = np.array([[0, 1, 2], [0, 2, 3]])
    opp = boundary_opposite(F)
    assert opp.sum() == 4 and not opp[0, 1] and not opp[1, 2]        # the diagonal is shared
    q = SurfaceQuery(V, F)
    P = np.array([[5, 5, 2.0], [12, 5, 0.5], [5, -3, 0.0], [10, 5, 1.0], [2, 9.5, -1.0]])
    _, tri, bary = q.query(P)
    C = on_surface(V, F, tri, bary)
    n = np.tile([0, 0, 1.0], (len(F), 1))
    assert beyond_boundary(P, C, tri, bary, opp, n).tolist() == [False, True, True, False, False]


def _grid(n: int, h: float) -> tuple[np.ndarray, np.ndarray]:
    """A flat n×n vertex grid (spacing h mm) of right triangles."""
    x, y = np.meshgrid(np.arange(n) * h, np.arange(n) * h)
    V = np.stack([x.ravel(), y.ravel(), np.zeros(n * n)], 1)
    g = np.arange(n * n).reshape(n, n)
    F = np.concatenate([np.stack([g[:-1, :-1], g[:-1, 1:], g[1:, 1:]], -1).reshape(-1, 3),
                        np.stack([g[:-1, :-1], g[1:, 1:], g[1:, :-1]], -1).reshape(-1, 3)])
    return V, F


def test_scan_to_prototype_term_assembles_its_energy():
    """The symmetric term's sparse system (A, rhs) is the quadratic of its energy at the
    current correspondences: xᵀAx − 2 rhs·x + c equals Σ_k b_k [(m·(ŷ − q))² + ε|ŷ − q|²]
    for any shape x (samples beyond the prototype's border left out)."""
    from facepipe.register.refine import ScanToPrototype
    from facepipe.geom.surface import SurfaceQuery, beyond_boundary, boundary_opposite, on_surface

    PV, PF = _grid(6, 5.0)
    SV, SF = _grid(13, 2.5)                  # reaches 5 mm beyond the prototype on two sides
    SV[:, 2] = 0.3 * np.sin(SV[:, 0] / 7.0)
    term = ScanToPrototype(SV, SF, PF, proto_mean_area=25.0, samples=60, weight=1.0)
    Y = PV + np.array([0.0, 0.0, 0.5])
    A, rhs = term.system(Y, robust_mm=1e6, cos_max=-1.0, point_weight=0.1)
    # the correspondences the system was built on
    _, tri, bary = SurfaceQuery(Y, PF).query(term.Q)
    fn = np.tile([0, 0, 1.0], (len(PF), 1))
    keep = ~beyond_boundary(term.Q, on_surface(Y, PF, tri, bary), tri, bary, boundary_opposite(PF), fn)
    Q0 = (term.b * keep * ((term.Q * term.N).sum(1) ** 2 + 0.1 * (term.Q ** 2).sum(1))).sum()
    rng = np.random.default_rng(0)
    for _ in range(3):
        X = Y + rng.normal(0, 0.3, Y.shape)
        C = on_surface(X, PF, tri, bary)
        d = C - term.Q
        E = (term.b * keep * ((d * term.N).sum(1) ** 2 + 0.1 * (d ** 2).sum(1))).sum()
        x = X.ravel()
        quad = x @ (A @ x) - 2 * rhs @ x
        assert quad + Q0 == pytest.approx(E, rel=1e-9, abs=1e-9)
    assert 10 < keep.sum() < len(keep)          # samples inside the prototype, and some beyond its border


def test_symmetric_term_covers_a_ridge_the_prototype_vertices_straddle():
    """A narrow ridge (4 mm high) on a flat scan runs between two vertex columns of a coarse
    prototype grid (5 mm spacing): with the one-sided term the prototype's vertices sit on
    the ridge's flanks and its edges cut under the crest; the scan-to-prototype term pulls the
    surface up over the crest (the crest's distance to the deformed prototype falls)."""
    from facepipe.register.refine import ArapSolver, RefineParams, arap_refine
    from facepipe.geom.surface import SurfaceQuery, boundary_opposite

    PV, PF = _grid(13, 5.0)
    SV, SF = _grid(61, 1.0)
    SV[:, 2] = 4.0 * np.exp(-((SV[:, 0] - 32.5) ** 2) / (2 * 2.5 ** 2))
    fn = np.cross(SV[SF[:, 1]] - SV[SF[:, 0]], SV[SF[:, 2]] - SV[SF[:, 0]])
    fn /= np.linalg.norm(fn, axis=1, keepdims=True)
    q = SurfaceQuery(SV, SF)
    li = np.array([0, 12, 156, 168])                     # the corners, where they are
    crest = (np.abs(SV[:, 0] - 32.5) < 1.01) & (np.abs(SV[:, 1] - 30.0) < 20.0)
    gap = {}
    for sym in (0.0, 1.0):
        Y, *_ = arap_refine(q, fn, np.zeros(len(SF), bool), PV, PF, PV.copy(), li, PV[li],
                            RefineParams(prior_weight=0.0, area_weights=True, symmetric_weight=sym),
                            solver=ArapSolver(PV, PF, "cotan"), boundary_opposite=boundary_opposite(SF))
        gap[sym] = float(np.sqrt(SurfaceQuery(Y, PF).query(SV[crest])[0]).mean())
    assert gap[1.0] < 0.85 * gap[0.0], gap


def test_refinement_from_a_given_start(proto, deformed_scan):
    """``register(start=...)``: the dense refinement starts from the given placement (the bench
    starts it at the true correspondence to measure where the refinement's energy has its
    minimum). From the known answer it ends nearer to it than from the landmark warp, and it
    does drift: measured 1.20 mm mean from the answer against 1.26 from the landmark warp (the
    energy's minimum is not the known deformation: ARAP holds the prototype's local shape
    against the 12 mm jaw drop and the 4 % widening). A start of NaN rows keeps the method's
    own candidates (same result as no start); a start of the wrong shape is refused."""
    V, F, lm, truth = deformed_scan
    base = register(V, F, lm, proto, Params(method="dense"))
    near = register(V, F, lm, proto, Params(method="dense"), start=truth)
    e_base = np.linalg.norm(base.vertices - truth, axis=1).mean()
    e_near = np.linalg.norm(near.vertices - truth, axis=1).mean()
    assert e_near < e_base - 0.03, (e_near, e_base)
    assert np.abs(near.vertices - base.vertices).max() > 0.2      # measured 0.42 mm
    none = register(V, F, lm, proto, Params(method="dense"), start=np.full_like(truth, np.nan))
    np.testing.assert_allclose(none.vertices, base.vertices, atol=1e-9)
    with pytest.raises(ValueError, match="start must be"):
        register(V, F, lm, proto, Params(method="dense"), start=truth[:10])


def test_bench_noise_free_landmarks_are_the_true_points_of_the_prototype_landmarks(proto):
    """The bench's diagnostic rows ``geodesic_true_landmarks`` / ``geodesic_from_truth_true_landmarks``
    give the stage the noise-free landmarks: each name of the scan's landmark set placed at the
    true point of its prototype vertex; names the prototype lacks, or whose true point does not
    exist (NaN: the eye caps), are left out; the rows run the stage's own parameters."""
    from facepipe.bench.register import DIAGNOSTICS, method_params, stage_params, true_landmarks

    rng = np.random.default_rng(0)
    X = rng.normal(size=(len(proto.vertices), 3)) * 50.0
    X[proto.landmarks["8"]] = np.nan
    noisy = {n: X[proto.landmarks[n]] + 1.5 for n in CANON}
    noisy["not_a_landmark"] = np.zeros(3)
    got = true_landmarks(noisy, X, proto)
    assert set(got) == set(CANON) - {"8"}
    for n, p in got.items():
        np.testing.assert_array_equal(p, X[proto.landmarks[n]])
    assert {"geodesic_true_landmarks", "geodesic_from_truth_true_landmarks"} <= set(DIAGNOSTICS)
    assert method_params("geodesic_true_landmarks") == stage_params()


def _band_sheet(edge_mm: float, dark: float = 0.15, skin: float = 0.6, width_mm: float = 8.0):
    """A flat sheet (x lateral, y up, mm, 0.5 mm grid) with a dark horizontal band, ``width_mm``
    wide, darkest in its middle (a cos² dip from ``skin`` to ``dark``), whose upper half-way
    crossing (its upper edge) is at y = ``edge_mm``; skin elsewhere."""
    xs = np.arange(-30.0, 30.01, 0.5)
    ys = np.arange(-30.0, 40.01, 0.5)
    gx, gy = np.meshgrid(xs, ys)
    V = np.stack([gx.ravel(), gy.ravel(), np.zeros(gx.size)], 1)
    nx = len(xs)
    i = np.arange(len(ys) - 1)[:, None] * nx + np.arange(nx - 1)[None]
    i = i.ravel()
    F = np.concatenate([np.stack([i, i + 1, i + nx], 1), np.stack([i + 1, i + nx + 1, i + nx], 1)])
    c = edge_mm - width_mm / 4.0
    u = (V[:, 1] - c) / width_mm
    lum = np.where(np.abs(u) < 0.5, skin - (skin - dark) * np.cos(np.pi * u) ** 2, skin)
    return V, F, lum


def test_brow_detector_finds_the_bands_upper_edge_and_refuses_faint_or_lone_ones():
    """detect_brows on a sheet with a dark band (upper edge at y = 10 mm): from predictions
    6 mm too low and 5 mm too high it returns points on the edge (within 0.5 mm: the 2 mm
    smoothing is symmetric about it); a band of 10 % contrast (below min_contrast) gives
    nothing; a point whose shift disagrees with the rest of its brow is dropped."""
    from facepipe.cues.brows import detect_brows
    from facepipe.geom.surface import SurfaceQuery

    V, F, lum = _band_sheet(10.0)
    q = SurfaceQuery(V, F)
    pred = np.array([[-10.0, 4.0, 0.0], [0.0, 4.0, 0.0], [10.0, 15.0, 0.0], [12.0, 15.0, 0.0]])
    pts, c = detect_brows(q, lum, pred, np.array([0.0, 1.0, 0.0]), np.array([1.0, 0.0, 0.0]))
    assert np.isfinite(pts).all()
    np.testing.assert_allclose(pts[:, 1], 10.0, atol=0.5)
    np.testing.assert_allclose(pts[:, 0], pred[:, 0], atol=1e-6)     # searched along the up axis only
    assert (c > 0.6).all()
    faint = np.where(lum < 0.5, 0.55, 0.6)
    pts, c = detect_brows(q, faint, pred, np.array([0.0, 1.0, 0.0]), np.array([1.0, 0.0, 0.0]))
    assert np.isnan(pts).all() and (c == 0).all()
    # one point of the second brow on a band raised 8 mm: it disagrees with its brow's other point
    V2, F2, lum2 = _band_sheet(10.0)
    V3, _, lum3 = _band_sheet(18.0)
    lum2[V2[:, 0] > 11.0] = lum3[V2[:, 0] > 11.0]
    pts, _ = detect_brows(SurfaceQuery(V2, F2), lum2, pred, np.array([0.0, 1.0, 0.0]), np.array([1.0, 0.0, 0.0]))
    assert np.isfinite(pts[:2]).all() and np.isnan(pts[2:]).all()


def test_per_landmark_weights_in_the_arap_solve(proto):
    """ArapSolver.solve takes one landmark weight or one per landmark: equal per-landmark weights
    give the scalar's solution; a landmark of weight 0 has no pull (the same as leaving it out)."""
    from facepipe.register.refine import ArapSolver

    S = ArapSolver(proto.vertices, proto.faces, "cotan")
    R = np.repeat(np.eye(3)[None], len(proto.vertices), 0)
    P = len(proto.vertices)
    w = np.zeros(P)
    N = np.tile([0.0, 0.0, 1.0], (P, 1))
    li = np.array([proto.landmarks[n] for n in ("36", "45", "8")])
    lp = proto.vertices[li] + np.array([[0, 3.0, 0], [0, 3.0, 0], [0, -5.0, 0]])
    kw = dict(prior=proto.vertices, prior_weight=0.01)
    a = S.solve(R, 1.0, w, proto.vertices, N, 0.1, li, lp, 20.0, **kw)
    b = S.solve(R, 1.0, w, proto.vertices, N, 0.1, li, lp, np.full(3, 20.0), **kw)
    np.testing.assert_allclose(a, b, atol=1e-9)
    c = S.solve(R, 1.0, w, proto.vertices, N, 0.1, li, lp, np.array([20.0, 20.0, 0.0]), **kw)
    d = S.solve(R, 1.0, w, proto.vertices, N, 0.1, li[:2], lp[:2], 20.0, **kw)
    np.testing.assert_allclose(c, d, atol=1e-9)
    assert np.abs(c - a).max() > 1.0


def test_brows_in_the_colour_pull_the_brow_vertices(proto, deformed_scan):
    """The whole path (search near the refinement's result, the gate, the second refinement):
    the scan coloured with a dark brow band whose upper edge lies 6 mm above the brows' place
    on the geometry (a raised brow) - registered with the colours, the prototype's brow
    vertices 18-25 end within 2 mm (median, along up) of that edge, and a note says which
    were used; without colours (or brow_weight 0) they stay where the geometry puts them
    (measured shift ~0)."""
    V, F, lm, truth = deformed_scan
    names = [str(i) for i in range(17, 27)]
    bp = truth[[proto.landmarks[n] for n in names]]
    order = np.argsort(bp[:, 0])
    edge = np.interp(V[:, 0], bp[order, 0], bp[order, 1]) + 6.0            # the fixture's y is up
    u = (V[:, 1] - (edge - 2.0)) / 8.0
    inside = (np.abs(u) < 0.5) & (V[:, 0] > bp[:, 0].min() - 3) & (V[:, 0] < bp[:, 0].max() + 3) & (V[:, 2] > -650)
    lum = np.where(inside, 0.6 - 0.45 * np.cos(np.pi * u) ** 2, 0.6)
    colors = np.repeat(lum[:, None], 3, 1)
    idx = [proto.landmarks[str(i)] for i in range(18, 26)]
    target = np.interp(truth[idx, 0], bp[order, 0], bp[order, 1]) + 6.0
    with_c = register(V, F, lm, proto, Params(method="dense"), scan_colors=colors)
    without = register(V, F, lm, proto, Params(method="dense"))
    off = register(V, F, lm, proto, Params(method="dense", brow_weight=0.0), scan_colors=colors)
    np.testing.assert_allclose(off.vertices, without.vertices, atol=1e-9)
    got = np.median(with_c.vertices[idx, 1] - target)
    before = np.median(without.vertices[idx, 1] - target)
    assert abs(got) < 2.0, (got, before, with_c.notes)
    assert before < -4.0, before
    assert any("brows from the scan's colour" in n and "used 18" in n for n in with_c.notes), with_c.notes


def _lip_colours(V: np.ndarray, border_y: np.ndarray, ramp_mm: float = 2.0, lip=(0.6, 0.35, 0.35),
                 skin=(0.6, 0.45, 0.4)) -> np.ndarray:
    """Per-vertex RGB (N,3): ``lip`` below ``border_y`` (N,) mm (the vertex's own border height),
    ``skin`` above, a linear ramp ``ramp_mm`` wide centred on the border (its mid crossing)."""
    u = np.clip((V[:, 1] - border_y) / ramp_mm + 0.5, 0.0, 1.0)[:, None]
    return (1 - u) * np.asarray(lip) + u * np.asarray(skin)


def test_lip_detector_finds_the_red_border_and_refuses_faint_or_lone_ones():
    """detect_lips on a sheet whose lower part is redder (border at y = 5 mm): from predictions
    3 mm too low and 3.5 mm too high, walking up, it returns points on the border (within
    0.3 mm), moved along the walk only; a redness step of 3 % (below min_contrast) gives
    nothing; a point whose shift disagrees with the rest of its lip is dropped."""
    from facepipe.cues.lips import detect_lips, redness
    from facepipe.geom.surface import SurfaceQuery

    V, F, _ = _band_sheet(10.0)
    q = SurfaceQuery(V, F)
    up, lat = np.array([0.0, 1.0, 0.0]), np.array([1.0, 0.0, 0.0])
    pred = np.array([[-10.0, 2.0, 0.0], [0.0, 2.0, 0.0], [10.0, 2.0, 0.0], [14.0, 2.0, 0.0]])
    red = redness(_lip_colours(V, np.full(len(V), 5.0)))
    for dy in (0.0, 6.5):                          # 3 mm too low, 3.5 mm too high
        pts, c = detect_lips(q, red, pred + [0.0, dy, 0.0], up, lat)
        assert np.isfinite(pts).all(), (dy, pts)
        np.testing.assert_allclose(pts[:, 1], 5.0, atol=0.3)
        np.testing.assert_allclose(pts[:, 0], pred[:, 0], atol=1e-6)
        assert (c > 0.06).all()
    faint = redness(_lip_colours(V, np.full(len(V), 5.0), lip=(0.6, 0.43, 0.39)))
    pts, c = detect_lips(q, faint, pred, up, lat)
    assert np.isnan(pts).all() and (c == 0).all()
    # the border 3.5 mm higher under the last point only: it disagrees with the other three
    red2 = redness(_lip_colours(V, np.where(V[:, 0] > 12.0, 5.5, 2.0)))
    pts, _ = detect_lips(q, red2, pred, up, lat)
    assert np.isfinite(pts[:3]).all() and np.isnan(pts[3]).all()


def test_lips_in_the_colour_pull_the_lip_border_vertices(proto, deformed_scan):
    """The whole path: the scan coloured with a red upper lip whose border lies 3 mm above the
    upper-lip points 49-53's true places - registered with the colours and lip_weight 5, the
    prototype's vertices 49, 50, 52, 53 end within 1 mm (median, along up) of that border, and a
    note says which were used, while the inner contour 61-63 stays within 0.25 mm of where the
    geometry puts it; with lip_weight 0 the outer points stay there too (~3 mm below the border)."""
    V, F, lm, truth = deformed_scan
    names = ["48", "49", "50", "51", "52", "53", "54"]
    bp = truth[[proto.landmarks[n] for n in names]]
    order = np.argsort(bp[:, 0])
    border = np.interp(V[:, 0], bp[order, 0], bp[order, 1]) + 3.0               # the fixture's y is up
    near = (np.abs(V[:, 0] - bp[:, 0].mean()) < 40) & (V[:, 1] > bp[:, 1].min() - 12) & (V[:, 2] > -650)
    colors = np.where(near[:, None], _lip_colours(V, border), np.array([0.6, 0.45, 0.4]))
    idx = [proto.landmarks[n] for n in ("49", "50", "52", "53")]
    target = np.interp(truth[idx, 0], bp[order, 0], bp[order, 1]) + 3.0
    with_c = register(V, F, lm, proto, Params(method="dense", lip_weight=5.0), scan_colors=colors)
    off = register(V, F, lm, proto, Params(method="dense", lip_weight=0.0), scan_colors=colors)
    got = np.median(with_c.vertices[idx, 1] - target)
    before = np.median(off.vertices[idx, 1] - target)
    assert abs(got) < 1.0, (got, before, with_c.notes)
    assert before < -2.0, before
    assert any("lips from the scan's colour" in n and "used 49" in n for n in with_c.notes), with_c.notes
    # the inner contour of the upper lip is held where the first refinement put it (~ the
    # geometry's place): the colour moves the outer edge only
    inner = [proto.landmarks[n] for n in ("61", "62", "63")]
    moved = np.median(np.abs(with_c.vertices[inner, 1] - off.vertices[inner, 1]))
    assert moved < 0.25, moved                 # measured 0.11 (0.44 without the hold)


def test_symmetric_term_pulls_a_shrunk_border_back_over_the_scan(proto):
    """The prototype's own surface (upsampled once) under a similarity, exact landmarks, the
    refinement started with the prototype's outer 20 mm shrunk towards the landmarks' centre
    (by 10 % at its border: the scan's rim left uncovered, as where the chin or the face's side
    starts too high or too far in). The prototype-to-scan term alone lets the border stay on
    the scan where it is; the scan-to-prototype term pulls it back out over the uncovered
    samples, and the stage's weight (2) more than weight 1. Measured border vertices (within
    8 mm of the prototype's outer boundary), mean mm: weight 0 1.46, 1 1.13, 2 0.95, 4 0.77."""
    from scipy.spatial import cKDTree

    V, F = igl.upsample(proto.vertices, proto.faces.astype(np.int64), 1)
    V, F = np.asarray(V), np.asarray(F, np.int64)
    ang = np.radians(15.0)
    R = np.array([[np.cos(ang), 0, np.sin(ang)], [0, 1, 0], [-np.sin(ang), 0, np.cos(ang)]])
    s, t = 1.05, np.array([3.0, -5.0, 400.0])
    truth = proto.vertices @ R.T * s + t
    lm = {n: truth[proto.landmarks[n]] for n in CANON}
    outer = np.asarray(max(igl.boundary_loop_all(np.asarray(proto.faces, np.int64)), key=len))
    db = cKDTree(proto.vertices[outer]).query(proto.vertices)[0]
    c = proto.vertices[[proto.landmarks[n] for n in CANON]].mean(0)
    f = np.where(db < 20.0, 0.9 + 0.1 * db / 20.0, 1.0)[:, None]
    start = (c + (proto.vertices - c) * f) @ R.T * s + t
    assert Params().arap_symmetric_weight == 2.0
    border = {}
    for w in (0.0, 1.0, 2.0):
        reg = register(V @ R.T * s + t, F, lm, proto, Params(method="dense", arap_symmetric_weight=w), start=start)
        border[w] = float(np.linalg.norm(reg.vertices - truth, axis=1)[db < 8.0].mean())
    assert border[1.0] < 0.85 * border[0.0], border
    assert border[2.0] < 0.9 * border[1.0] and border[2.0] < 1.05, border
