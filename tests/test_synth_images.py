"""Synthetic photographs: reproducible, and their JSON parameters re-render the image."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import ndimage

from facepipe import DATA_DIR
from facepipe.io import read_image, read_json, read_landmarks, write_image, write_json, write_landmarks
from facepipe.render import Camera, Params, Renderer, face_model_from_ict
from facepipe.synth.albedo import albedo_from_james, load_albedo, save_albedo
from facepipe.io.ict import load_ict
from facepipe.synth.images import SENSOR_NOISE, synth_image

ICT = DATA_DIR / "ict-face" / "ict_face_lite.npz"
SIZE = 128


@pytest.fixture(scope="module")
def albedo(tmp_path_factory):
    mean, modes, numbers = albedo_from_james(load_ict(ICT), DATA_DIR / "scans/james/james.obj",
                                             DATA_DIR / "scans/james/james.ljson", 128, 4, 1)
    assert numbers["covered_fraction"] > 0.4 and numbers["similarity_rms_mm"] < 12.0
    path = tmp_path_factory.mktemp("albedo") / "albedo.npz"
    save_albedo(path, mean, modes, numbers)
    return path


def _write(d, albedo, item, seed=3):
    img, pts, truth = synth_image(ICT, albedo, item, seed, SIZE, 6)
    d.mkdir()
    write_image(d / "i.jpg", img, quality=90)
    write_landmarks(d / "i.pts", pts)
    write_json(d / "i.json", truth)
    return d / "i.jpg", d / "i.pts", d / "i.json"


def test_reproducible_and_parameters_rerender(tmp_path, albedo):
    a = _write(tmp_path / "a", albedo, "img02")
    b = _write(tmp_path / "b", albedo, "img02")
    assert all(x.read_bytes() == y.read_bytes() for x, y in zip(a, b))
    truth = read_json(a[2])
    img = read_image(a[0])
    mean, modes = load_albedo(albedo)
    model = face_model_from_ict(ICT, n_shape=truth["model"]["n_shape"], texture=(mean, modes))
    c = truth["camera"]
    r = Renderer(model, Camera(c["width"], c["height"], c["fx"], c["fy"], c["cx"], c["cy"], c["model"]))
    out = r.render(Params(truth["pose"], truth["light"], truth["shape"], truth["texture"]))
    inner = out.mask & np.roll(out.mask, 2, 0) & np.roll(out.mask, -2, 0) & np.roll(out.mask, 2, 1) & np.roll(out.mask, -2, 1)
    assert inner.mean() > 0.15
    err = img[inner] - np.clip(out.image[inner], 0, 1)
    # sensor noise (0.012) plus JPEG at quality 90 (~0.01 rms on a noisy textured face)
    assert np.sqrt((err ** 2).mean()) < 2.5 * SENSOR_NOISE + 0.01
    # landmarks: inside the image, visible ones on the face
    lm = read_landmarks(a[1])
    P = np.array([lm[str(k)] for k in range(68)])
    vis = np.array(truth["landmarks_visible"])
    assert vis.sum() > 40
    ij = np.round(P[vis][:, ::-1]).astype(int)
    # eye corners and inner lips lie on the rim of the model's eye and mouth openings: within 2 px
    near_face = ndimage.binary_dilation(out.mask, iterations=2)
    assert ((ij >= 0) & (ij < SIZE)).all() and near_face[ij[:, 0], ij[:, 1]].all()


def test_different_items_differ(tmp_path, albedo):
    t0 = read_json(_write(tmp_path / "a", albedo, "img00")[2])
    t1 = read_json(_write(tmp_path / "b", albedo, "img01")[2])
    assert t0["pose"] != t1["pose"] and t0["shape"] != t1["shape"]
