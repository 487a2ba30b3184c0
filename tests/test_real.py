"""Conversion of the bundled real scans and photos."""

from __future__ import annotations

import numpy as np
import pytest

from facepipe import DATA_DIR
from facepipe.errors import InputError
from facepipe.geom.sampling import bilinear_uv
from facepipe.io import read_mesh, write_landmarks
from facepipe.landmarks import CANONICAL_13
from facepipe.real import import_photo, import_scan

MESHMONK_NAMES = ["39", "42", "30", "48", "54"]   # eye inner corners, nose tip, mouth corners (checked by plot)


def test_james_colours_come_from_its_texture():
    scan = import_scan(DATA_DIR / "scans/james/james.obj", DATA_DIR / "scans/james/james.ljson")
    mesh, lm, scale = scan.mesh, scan.landmarks, scan.scale
    src = read_mesh(DATA_DIR / "scans/james/james.obj")
    assert scale == 1.0 and set(CANONICAL_13) <= set(lm)
    # a vertex whose corners all share one uv gets exactly the texel colour there
    cuv = src.corner_uv().reshape(-1, 2)
    idx = src.faces.reshape(-1)
    spread = np.zeros(len(src.vertices))
    np.maximum.at(spread, idx, np.abs(cuv - cuv[np.argsort(idx, kind="stable")][np.searchsorted(
        np.sort(idx, kind="stable"), idx)]).max(1))
    seamless = np.nonzero(spread == 0)[0][::500]
    assert len(seamless) > 5
    first = np.array([np.nonzero(idx == v)[0][0] for v in seamless])
    assert np.allclose(mesh.colors[seamless], bilinear_uv(src.texture, cuv[first]), atol=1e-5)
    assert mesh.colors.std(0).min() > 0.03                     # real texture, not a constant


def test_meshmonk_names_sit_where_the_ict_template_puts_them():
    scan = import_scan(DATA_DIR / "scans/meshmonk-demoface/DemoFace_10K.obj",
                       DATA_DIR / "scans/meshmonk-demoface/DemoFaceLandmarks.csv", MESHMONK_NAMES)
    lm = scan.landmarks
    assert list(lm) == MESHMONK_NAMES
    # anatomical order: inner eye corners ~30-45 mm apart, narrower than the mouth (~50-60 mm)
    eyes = np.linalg.norm(lm["39"] - lm["42"])
    mouth = np.linalg.norm(lm["48"] - lm["54"])
    assert 28 < eyes < 46 and eyes < mouth
    assert lm["39"][0] < lm["42"][0] and lm["48"][0] < lm["54"][0]   # subject's right is -x
    assert lm["30"][2] > max(lm[n][2] for n in ("39", "42", "48", "54"))  # nose tip in front


def test_photos_and_pts(tmp_path):
    img, lm, numbers = import_photo(DATA_DIR / "photos/takeo.ppm", DATA_DIR / "photos/takeo.pts")
    assert img.shape == (225, 150, 3) and len(lm) == 68
    assert numbers["edge_as_1_based"] > numbers["edge_as_0_based"]
    bad = tmp_path / "bad.pts"
    write_landmarks(bad, {"0": np.array([10.0, 10.0]), "1": np.array([500.0, 10.0])})
    with pytest.raises(InputError, match="outside"):
        import_photo(DATA_DIR / "photos/takeo.ppm", bad)
