"""Identity/expression models, texture, the model file (npz + statismo HDF5) and the RenderModel converter (issue 10)."""

from __future__ import annotations

import json

import h5py
import numpy as np
import pytest

from facepipe.errors import InputError
from facepipe.pdm.model import FaceModel, expression_model, expression_offsets, identity_model, to_render_model
from facepipe.pdm.modelfile import load_model, save_h5, save_npz
from facepipe.pdm.pca import fit_pca, principal_angles
from facepipe.pdm.registered import read_registered
from facepipe.pdm.texture import TexturePCA, fit_shading, _shading, prototype_uv, rasterize_uv, texture_pca
from facepipe.io import Mesh, write_mesh
from tests.helpers import PROTO, ict, proto_shape  # noqa: F401  (ict: a module-scoped fixture)

N = len(PROTO["vertices"])


@pytest.fixture(scope="module")
def small_model(ict):
    """A model from 6 ICT people and 4 expressions of one of them, with a tiny texture PCA."""
    rng = np.random.default_rng(0)
    ids = [rng.standard_normal(8) for _ in range(6)]
    neutrals = np.array([proto_shape(ict, c) for c in ids])
    idm, _ = identity_model(neutrals)
    names = ["jawOpen", "mouthSmile_L", "eyeBlink_R", "browInnerUp_L"]
    ex = np.array([proto_shape(ict, ids[0], np.eye(53)[ict.expression_index(n)]) for n in names])
    exm = expression_model(expression_offsets(neutrals[0], ex))
    uv = prototype_uv(ict.uv.astype(float), ict.face_uv, PROTO["ict_tri"], PROTO["ict_bary"], PROTO["faces"])
    raster = rasterize_uv(uv, PROTO["faces"], 32)
    maps = rng.uniform(0.3, 0.7, (4, 32, 32, 3))
    tex = texture_pca(maps, np.ones((4, 32, 32), bool), raster.inside, 10)
    color = fit_pca(rng.uniform(0, 1, (5, 3 * N)))
    return FaceModel(PROTO["faces"].astype(np.int32), uv, PROTO["landmarks68"].astype(np.int32), idm, exm, color, tex,
                     {"identity_items": [f"id{k}" for k in range(6)]}), ids, names


def test_expression_model_spans_the_true_offsets(ict, small_model):
    """The expression shapes are ICT blend shapes: the learned modes span the true offsets
    exactly (principal angles ~0), b = 0 is the neutral, and the offsets transfer to another
    identity as the blend shapes do (linear model)."""
    model, ids, names = small_model
    assert model.expression.n_modes == 4 and np.allclose(model.expression.mean, 0)
    true = np.stack([(proto_shape(ict, ids[0], np.eye(53)[ict.expression_index(n)]) - proto_shape(ict, ids[0]))
                     [PROTO["ict_tri"] >= 0].ravel() for n in names], 1)
    on = np.repeat(PROTO["ict_tri"] >= 0, 3)
    B = model.expression.basis[on]
    resid = true - B @ np.linalg.lstsq(B, true, rcond=None)[0]
    rms = np.sqrt((resid ** 2).reshape(-1, 3, true.shape[1]).sum(1).mean(0))      # per offset, mm per vertex
    # with only 4 expressions the shared rigid region is loosely determined: a small rigid
    # part stays in the largest offsets (jawOpen ~0.6 mm RMS, the smile ~0.4 mm)
    assert rms.max() < 0.8 and np.sort(rms)[:2].max() < 0.15, rms
    assert np.degrees(principal_angles(B, true)).max() < 9.0
    assert model.expression.cumulative_fraction()[-1] == pytest.approx(1.0)
    np.testing.assert_allclose(model.shape(), model.identity.mean.reshape(-1, 3))


def test_texture_uv_in_layout_and_caps_inside_eye_openings(small_model):
    model, _, _ = small_model
    uv = model.uv
    assert uv.shape == (N, 2) and (uv >= 0).all() and (uv <= 1).all()
    cap = PROTO["kind"] == 1
    rim_uv = uv[~cap]
    # each cap's UVs lie within the bounding box of the UVs of the face vertices around it
    for side in (PROTO["vertices"][:, 0] < 0, PROTO["vertices"][:, 0] > 0):
        c = uv[cap & side]
        near = rim_uv[np.linalg.norm(rim_uv[:, None] - c.mean(0), axis=2).min(1) < 0.1] if len(c) else rim_uv
        assert len(c) and (c.min(0) >= near.min(0) - 1e-6).all() and (c.max(0) <= near.max(0) + 1e-6).all()


def test_shading_fit_recovers_a_known_light():
    rng = np.random.default_rng(1)
    n = rng.normal(size=(3000, 3))
    n[:, 2] = np.abs(n[:, 2]) + 0.5
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    albedo = rng.uniform(0.3, 0.8, 3000)
    truth = np.array([0.4, 0.3, 0.2])
    luma = 1.2 * albedo * _shading(truth, n)
    x = fit_shading(luma, albedo, n)
    np.testing.assert_allclose(x, [*truth, 1.2], atol=1e-3)


def test_npz_and_h5_round_trip(tmp_path, small_model):
    model, _, _ = small_model
    for name, save in (("m.npz", save_npz), ("m.h5", save_h5)):
        save(tmp_path / name, model)
        back = load_model(tmp_path / name)
        atol = 1e-9 if name.endswith("npz") else 1e-4 * np.abs(model.identity.mean).max()
        np.testing.assert_allclose(back.identity.mean, model.identity.mean, atol=atol)
        np.testing.assert_allclose(back.identity.basis, model.identity.basis, atol=1e-5)
        np.testing.assert_allclose(back.expression.variance, model.expression.variance, rtol=1e-5)
        np.testing.assert_allclose(back.color.basis, model.color.basis, atol=1e-5)
        np.testing.assert_allclose(back.texture.mean_image(), model.texture.mean_image(), atol=1e-6)
        np.testing.assert_array_equal(back.faces, model.faces)
        np.testing.assert_allclose(back.uv, model.uv)
        assert back.info == model.info and back.identity.n_samples == 6


def test_h5_has_the_statismo_layout(tmp_path, small_model):
    """Group and dataset names, shapes and dtypes of statismo 0.9 / scalismo-faces, and the
    orthonormal-basis convention (pcaBasis columns orthonormal, variances apart)."""
    model, _, _ = small_model
    save_h5(tmp_path / "m.h5", model)
    K = model.identity.n_modes
    with h5py.File(tmp_path / "m.h5", "r") as h5:
        assert int(h5["version/majorVersion"][()]) == 0 and int(h5["version/minorVersion"][()]) == 9
        for g in ("shape", "expression", "color"):
            assert h5[f"{g}/model/mean"].shape == (3 * N,) and h5[f"{g}/model/mean"].dtype == np.float32
            B = h5[f"{g}/model/pcaBasis"][()]
            assert B.shape[0] == 3 * N and B.dtype == np.float32
            np.testing.assert_allclose(B.T.astype(float) @ B, np.eye(B.shape[1]), atol=1e-4)
            assert h5[f"{g}/model/pcaVariance"].shape == (B.shape[1],)
            assert h5[f"{g}/model/noiseVariance"].shape == (1,)
            assert h5[f"{g}/representer/points"].shape == (3, N)
            assert h5[f"{g}/representer/cells"].shape == (3, len(model.faces))
            assert h5[f"{g}/representer"].attrs["datasetType"] == "POLYGON_MESH"
            assert h5[f"{g}/representer"].attrs["name"].startswith("gravis::Mesh")
            assert h5[f"catalog/MorphableModel.{g}/modelPath"][()].decode() == f"/{g}"
        assert h5["shape/model/pcaBasis"].shape == (3 * N, K)
        # points are rows x, y, z; mean is vertex-major x0 y0 z0 x1 ...
        np.testing.assert_allclose(h5["shape/representer/points"][()].T, model.identity.mean.reshape(N, 3), rtol=1e-6)
        lms = json.loads(h5["metadata/landmarks/json"][()])
        assert len(lms) == 68


def test_h5_and_npz_are_byte_identical_across_builds(tmp_path, small_model, monkeypatch):
    """Two writes of the same model, seconds apart, give the same bytes (no wall-clock
    build-time); SOURCE_DATE_EPOCH sets the statismo build-time; a bad one is refused."""
    import time

    model, _, _ = small_model
    monkeypatch.delenv("SOURCE_DATE_EPOCH", raising=False)
    for name, save in (("m.h5", save_h5), ("m.npz", save_npz)):
        save(tmp_path / f"a_{name}", model)
        time.sleep(1.1)
        save(tmp_path / f"b_{name}", model)
        assert (tmp_path / f"a_{name}").read_bytes() == (tmp_path / f"b_{name}").read_bytes(), name
    with h5py.File(tmp_path / "a_m.h5", "r") as h5:
        assert h5["shape/modelinfo/build-time"][()].decode() == "1970-01-01 00:00:00"
    monkeypatch.setenv("SOURCE_DATE_EPOCH", "1700000000")
    save_h5(tmp_path / "c.h5", model)
    with h5py.File(tmp_path / "c.h5", "r") as h5:
        assert h5["expression/modelinfo/build-time"][()].decode() == "2023-11-14 22:13:20"
    monkeypatch.setenv("SOURCE_DATE_EPOCH", "yesterday")
    with pytest.raises(InputError, match="SOURCE_DATE_EPOCH"):
        save_h5(tmp_path / "d.h5", model)


def test_loader_refuses_foreign_and_broken_files(tmp_path, small_model):
    model, _, _ = small_model
    foreign = tmp_path / "foreign.h5"
    with h5py.File(foreign, "w") as h5:
        h5.create_dataset("model/mean", data=np.zeros(9, np.float32))       # a root-level statismo model
    with pytest.raises(InputError, match=r"foreign.h5.*/shape/model/mean"):
        load_model(foreign)
    bad = tmp_path / "bad.h5"
    save_h5(bad, model)
    with h5py.File(bad, "a") as h5:
        del h5["shape/model/pcaBasis"]
        h5.create_dataset("shape/model/pcaBasis", data=np.zeros((10, 2), np.float32))
    with pytest.raises(InputError, match="do not fit"):
        load_model(bad)
    (tmp_path / "x.npz").write_bytes(b"not a zip")
    with pytest.raises(InputError, match="x.npz"):
        load_model(tmp_path / "x.npz")
    with pytest.raises(InputError, match="not found"):
        load_model(tmp_path / "missing.h5")


def test_render_model_converter(small_model):
    model, _, _ = small_model
    rm = to_render_model(model, 3, 2, 2)
    assert rm.n_shape == 5 and rm.mean.shape == (N, 3) and rm.n_texture == 2
    d = rm.shape_modes[3].reshape(-1)
    np.testing.assert_allclose(d, model.expression.basis[:, 0] * np.sqrt(model.expression.variance[0]))
    assert rm.texture_mean.shape == (32, 32, 3)
    with pytest.raises(InputError, match="texture"):
        to_render_model(FaceModel(model.faces, model.uv, model.landmarks68, model.identity, model.expression))


def test_models_need_enough_scans(ict):
    x = proto_shape(ict)[None]
    with pytest.raises(InputError, match="at least 2 neutral"):
        identity_model(x)
    with pytest.raises(InputError, match="non-finite"):
        identity_model(np.array([proto_shape(ict), np.full((N, 3), np.nan)]))


def test_registered_reader_bad_inputs(tmp_path):
    faces = PROTO["faces"]
    good = tmp_path / "a.ply"
    write_mesh(good, Mesh(PROTO["vertices"], faces))
    (tmp_path / "a.json").write_text(json.dumps({"flags": [0] * N, "spread_mm": [0.1] * N}))
    r = read_registered(["a"], {"a": good}, {"a": tmp_path / "a.json"}, N)
    assert r.shapes.shape == (1, N, 3) and r.observed.all() and r.quality[0] == pytest.approx(0.1)
    short = tmp_path / "b.ply"
    write_mesh(short, Mesh(PROTO["vertices"][:100], faces[(faces < 100).all(1)]))
    with pytest.raises(InputError, match=r"b.ply.*100 vertices"):
        read_registered(["b"], {"b": short}, {"b": tmp_path / "a.json"}, N)
    (tmp_path / "c.json").write_text(json.dumps({"spread_mm": [0.1] * N}))
    with pytest.raises(InputError, match=r"c.json.*flags"):
        read_registered(["a"], {"a": good}, {"a": tmp_path / "c.json"}, N)
    assert (r.confidence == 1).all()                       # no 'confidence' in the record: 1
    conf = [0.5] * N
    conf[3] = None                                          # null: 1
    (tmp_path / "d.json").write_text(json.dumps({"flags": [0] * N, "confidence": conf}))
    r = read_registered(["a"], {"a": good}, {"a": tmp_path / "d.json"}, N)
    assert r.confidence[0, 3] == 1 and r.confidence[0, 4] == 0.5
    for bad in ([0.5] * 7, [1.5] * N):
        (tmp_path / "e.json").write_text(json.dumps({"flags": [0] * N, "confidence": bad}))
        with pytest.raises(InputError, match=r"e.json.*confidence"):
            read_registered(["a"], {"a": good}, {"a": tmp_path / "e.json"}, N)


def test_expression_offsets_shared_rigid_region_beats_per_scan_fit(ict):
    """Eight ICT expressions of one person, each moved by a known rigid motion (a head pose):
    the offsets from the shared rigid region come back close to the true blend-shape offsets,
    far closer than each scan aligned on its own (a wide or sideways jaw tilts that fit)."""
    rng = np.random.default_rng(11)
    ident = rng.standard_normal(8)
    neutral = proto_shape(ict, ident)
    combos = [{"jawOpen": 1.0}, {"jawOpen": 0.8, "jawLeft": 0.6, "mouthLeft": 1.0}, {"mouthSmile_L": 1.0, "mouthSmile_R": 1.0},
              {"eyeBlink_L": 1.0, "eyeBlink_R": 1.0}, {"browInnerUp_L": 1.0, "browInnerUp_R": 1.0},
              {"cheekPuff_L": 1.0, "cheekPuff_R": 1.0}, {"mouthPucker": 1.0}, {"jawForward": 1.0, "jawOpen": 0.3}]
    true, posed = [], []
    for c in combos:
        w = np.zeros(53)
        for k, v in c.items():
            w[ict.expression_index(k)] = v
        x = proto_shape(ict, ident, w)
        true.append(x - neutral)
        a = rng.uniform(-0.2, 0.2, 3)
        R = np.linalg.qr(np.eye(3) + np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]]))[0]
        R *= np.sign(np.diag(R))
        posed.append(x @ R.T + rng.normal(0, 30, 3))
    true, posed = np.array(true), np.array(posed)
    on = PROTO["ict_tri"] >= 0

    def rms(off):
        return np.sqrt((np.linalg.norm(off - true, axis=2)[:, on] ** 2).mean(1))

    shared = rms(expression_offsets(neutral, posed))
    alone = rms(expression_offsets(neutral, posed, rigid_fraction=None))
    assert shared.max() < 0.6, shared
    assert alone.max() > 2 * shared.max(), (alone, shared)
    with pytest.raises(InputError, match="rigid_fraction"):
        expression_offsets(neutral, posed, rigid_fraction=1.5)


def test_who_is_who_one_expression_person_or_several():
    from facepipe.stages.model import split_items

    items = ["expr00", "expr01", "expr02", "id00", "id01"]
    ident, groups, notes = split_items(items, np.ones(5, bool), "expr*", "expr00")
    assert ident == ["id00", "id01", "expr00"] and groups == {"expr00": ["expr01", "expr02"]} and not notes
    ident, groups, notes = split_items(items, np.array([0, 1, 1, 1, 1], bool), "expr*", "expr00")
    assert groups == {} and "expr00" in notes[0] and "2 expression scans" in notes[0]
    # several people: each person's expressions belong to their own neutral; a person without one is left out
    items = ["ann_neutral", "ann_smile", "ann_jaw", "bob_smile", "cy_neutral", "dee", "ann_blink"]
    pattern = r"(?P<person>[a-z]+)_(?P<expression>[a-z]+)"
    ident, groups, notes = split_items(items, np.array([1, 1, 1, 1, 1, 1, 0], bool), "expr*", "expr00", pattern)
    assert ident == ["dee", "ann_neutral", "cy_neutral"]
    assert groups == {"ann_neutral": ["ann_smile", "ann_jaw"]}
    assert len(notes) == 1 and "'bob'" in notes[0] and "1 expression scans" in notes[0]
    for bad, words in (("(?P<person>[a-z]+", "not a regular expression"), (r"(?P<who>\w+)_(\w+)", "needs the groups")):
        with pytest.raises(InputError, match=words):
            split_items(items, np.ones(7, bool), "expr*", "expr00", bad)


def test_pooled_offsets_are_each_persons_own(ict):
    """Two people with the same expression: pooled offsets from each one's own neutral are the
    same expression twice (up to the shared-region alignment), not one person's identity."""
    from facepipe.pdm.model import pooled_expression_offsets

    rng = np.random.default_rng(3)
    ids = [rng.standard_normal(8) for _ in range(2)]
    jaw = np.eye(53)[ict.expression_index("jawOpen")]
    smile = np.eye(53)[ict.expression_index("mouthSmile_L")]
    shapes = np.array([proto_shape(ict, ids[0]), proto_shape(ict, ids[0], jaw), proto_shape(ict, ids[0], smile),
                       proto_shape(ict, ids[1]), proto_shape(ict, ids[1], jaw), proto_shape(ict, ids[1], smile)])
    offsets, to_proto = pooled_expression_offsets(shapes, np.ones((6, N), bool), PROTO["vertices"], {0: [1, 2], 3: [4, 5]})
    assert offsets.shape == (4, N, 3) and sorted(to_proto) == [0, 3]
    jaw_size = np.linalg.norm(offsets[0], axis=1).max()
    assert jaw_size > 5.0
    assert np.linalg.norm(offsets[0] - offsets[2], axis=1).max() < 0.25 * jaw_size
    mixed = shapes[4] - shapes[0]                      # the other person's jaw from the first one's neutral
    assert np.linalg.norm(mixed, axis=1).max() > 2 * np.linalg.norm(offsets[0] - offsets[2], axis=1).max()


def test_model_without_expression_scans(tmp_path, small_model):
    model, _, _ = small_model
    none = expression_model(np.zeros((0, N, 3)))
    assert none.n_modes == 0 and none.dim == 3 * N
    m = FaceModel(model.faces, model.uv, model.landmarks68, model.identity, none, model.color, model.texture, model.info)
    for name, save in (("m.npz", save_npz), ("m.h5", save_h5)):
        save(tmp_path / name, m)
        assert load_model(tmp_path / name).expression.n_modes == 0
    rm = to_render_model(m, 3, None, 2)
    assert rm.n_shape == 3
