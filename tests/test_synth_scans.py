"""Simulated scans: determinism, ground truth, and the raw-scan defects (holes, outliers, fused lips)."""

from __future__ import annotations

import igl
import numpy as np
import pytest
import scipy.sparse as sp

from facepipe import DATA_DIR
from facepipe.io import read_landmarks, read_mesh
from facepipe.synth import scans
from facepipe.synth.albedo import albedo_from_james, save_albedo
from facepipe.synth.closure import KIND_MODEL, Closure
from facepipe.io.ict import load_ict
from facepipe.synth.scanner import ScannerConfig

ICT = DATA_DIR / "ict-face" / "ict_face_lite.npz"
JAMES = DATA_DIR / "scans" / "james"
SMALL = ScannerConfig().scaled(0.5)          # 320x240 range image: ~7k vertices


@pytest.fixture(scope="module")
def model():
    return load_ict(ICT)


@pytest.fixture(scope="module")
def albedo(tmp_path_factory, model):
    mean, modes, numbers = albedo_from_james(model, JAMES / "james.obj", JAMES / "james.ljson", 128, 4, 1)
    path = tmp_path_factory.mktemp("albedo") / "albedo.npz"
    save_albedo(path, mean, modes, numbers)
    return path


def _write(tmp, albedo, item, seed=7):
    r = scans.generate(ICT, albedo, item, seed, SMALL)
    paths = [tmp / f"{item}.ply", tmp / f"{item}.pp", tmp / f"{item}.truth.npz"]
    scans.write_scan(r, *paths)
    return r, paths


def test_pp_names_the_final_mesh_not_the_runners_temporary_file(tmp_path, albedo):
    """Defect 4: the stage wrote DataFileName=".tmp-XXXX-expr00.ply" (the temporary output),
    so the .pp bytes differed on every rerun; it names the final file now."""
    from types import SimpleNamespace

    from facepipe.stages import synth_scans

    params = {"seed": 7, "image_scale": 0.5, "n_expressions": 1, "n_identities": 0}
    pp = []
    for run in ("a", "b"):
        d = tmp_path / run
        d.mkdir()
        final = {k: d / f"expr00{ext}" for k, ext in (("mesh", ".ply"), ("landmarks", ".pp"), ("truth", ".truth.npz"))}
        tmp = {k: d / f".tmp-{run}{run}-{p.name}" for k, p in final.items()}
        ctx = SimpleNamespace(item="expr00", params=params, inputs={"model": ICT, "albedo": albedo},
                              outputs=tmp, final_outputs=final)
        synth_scans.run(ctx)
        pp.append(tmp["landmarks"].read_bytes())
    assert b'<DataFileName name="expr00.ply" />' in pp[0]
    assert pp[0] == pp[1]


def test_same_seed_same_bytes(tmp_path, albedo):
    (a, b) = tmp_path / "a", tmp_path / "b"
    a.mkdir(), b.mkdir()
    _, pa = _write(a, albedo, "expr01")
    _, pb = _write(b, albedo, "expr01")
    assert pa[0].read_bytes() == pb[0].read_bytes()
    assert pa[2].read_bytes() == pb[2].read_bytes()
    la, lb = read_landmarks(pa[1]), read_landmarks(pb[1])     # .pp carries a date stamp: compare values
    assert la.keys() == lb.keys() and all(np.array_equal(la[k], lb[k]) for k in la)
    c = tmp_path / "c"
    c.mkdir()
    _, pc = _write(c, albedo, "expr01", seed=8)
    assert pc[0].read_bytes() != pa[0].read_bytes()


def test_vertices_lie_on_their_model_triangles(tmp_path, albedo, model):
    r, paths = _write(tmp_path, albedo, "id03")
    mesh = read_mesh(paths[0])
    t = dict(np.load(paths[2]))
    assert len(t["model_tri"]) == len(mesh.vertices) and 10_000 // 4 < len(mesh.vertices) < 100_000
    X = model.shape(t["identity"], t["expression"]) @ t["rotation"].T + t["translation"]
    on = (t["model_tri"] >= 0) & ~t["outlier"]
    assert on.mean() > 0.5
    P = np.einsum("pk,pkd->pd", t["bary"][on].astype(np.float64), X[model.faces[t["model_tri"][on]]])
    d = np.linalg.norm(mesh.vertices[on] - P, axis=1)
    sigma = float(t["noise_sigma"])
    assert 0.1 <= sigma <= 0.3
    # noise is Gaussian along the ray: the max of ~10^4 draws stays below 5.5 sigma; + float32 bary
    assert d.max() < 5.5 * sigma + 0.01
    assert 0.7 * sigma < np.sqrt((d ** 2).mean()) < 1.3 * sigma
    # outliers are far off their surface
    Q = np.einsum("pk,pkd->pd", t["bary"][t["outlier"]].astype(np.float64),
                  np.concatenate([X, np.zeros((1, 3))])[np.where(t["model_tri"][t["outlier"], None] >= 0,
                                                                 model.faces[t["model_tri"][t["outlier"]]], -1)])
    far = np.linalg.norm(mesh.vertices[t["outlier"]] - Q, axis=1)[t["model_tri"][t["outlier"]] >= 0]
    assert t["outlier"].sum() > 0 and (far > 5.0).mean() > 0.9
    # landmarks: true model points with ~1.5 mm annotation noise, snapped onto the scan surface
    lm = read_landmarks(paths[1])
    err = np.array([np.linalg.norm(lm[n] - t["landmarks_true"][i]) for i, n in enumerate(t["landmark_names"])])
    assert np.median(err) < 4.0 and err.max() < 15.0


def test_scan_has_holes_outlier_pieces_and_surroundings(tmp_path, albedo):
    r, paths = _write(tmp_path, albedo, "expr05")
    mesh = read_mesh(paths[0])
    t = dict(np.load(paths[2]))
    loops = igl.boundary_loop_all(mesh.faces)
    assert len(loops) >= 10                                   # holes: shadows, grazing angles, dropouts
    n, labels, sizes = igl.connected_components(igl.adjacency_matrix(mesh.faces))
    small = np.isin(labels, np.nonzero(sizes < 60)[0])
    assert n >= 3 and t["outlier"][small].any()              # outlier clusters are separate small pieces
    assert (t["kind"] == scans.KIND_TORSO).sum() > 200        # shoulders to be deleted
    assert (t["kind"] != KIND_MODEL).any()


def _band_connected(V, F, a, b, width):
    """Are the vertices nearest ``a`` and ``b`` connected within ``width`` mm of segment a-b?"""
    ab = b - a
    s = np.clip((V - a) @ ab / (ab @ ab), 0, 1)
    near = np.linalg.norm(V - (a + s[:, None] * ab), axis=1) < width
    keep = near[F].all(1)
    e = F[keep][:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2)
    A = sp.coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(len(V), len(V)))
    _, lab = sp.csgraph.connected_components(A, directed=False)
    ia, ib = np.argmin(np.linalg.norm(V - a, axis=1)), np.argmin(np.linalg.norm(V - b, axis=1))
    return lab[ia] == lab[ib]


def test_closed_lips_are_fused(tmp_path, albedo, model):
    lm = model.neutral[model.landmarks68]
    a, b = lm[51], lm[57]                                     # upper lip top, lower lip bottom
    # the model itself has separate lips: the band through the lip centres is cut (control)
    assert not _band_connected(model.neutral, model.faces, a, b, 6.0)
    r, paths = _write(tmp_path, albedo, "expr00")             # neutral, mouth closed
    mesh = read_mesh(paths[0])
    t = dict(np.load(paths[2]))
    to_scan = lambda p: p @ t["rotation"].T + t["translation"]  # noqa: E731
    assert _band_connected(mesh.vertices, mesh.faces, to_scan(a), to_scan(b), 6.0)


def test_closure_caps_eyes_and_mouth(model):
    c = Closure(model)
    closed = c.close(model.neutral)
    # all three openings are spanned: each added surface's rim lies on its loop
    eye = closed.vertices[c.eye_loops[0]]
    assert closed.vertices.shape[0] == model.n_vertices + c.n_extra
    d, _, _ = igl.point_mesh_squared_distance(eye, closed.vertices, closed.faces[len(model.faces):])
    assert np.sqrt(d).max() < 1e-6
    open_mouth = c.close(model.shape(expression=np.eye(53)[model.expression_index("jawOpen")]))
    sheet = open_mouth.vertices[-c.n_extra:]
    lips = model.neutral[c.mouth_upper][:, 2].mean()
    assert sheet[:, 2].min() < lips - 15.0                    # the open mouth's interior is recessed


def test_items():
    ids = scans.items(35, 24)
    assert len(ids) == 59 and len(set(ids)) == 59 and ids[0] == "expr00" and ids[-1] == "id23"
    with pytest.raises(ValueError):
        scans.items(36, 0)
