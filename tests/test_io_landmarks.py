"""Landmark files: the real .ljson/.csv/.pts files, round trips, bad input."""

from __future__ import annotations

import time

import numpy as np
import pytest
from scipy.spatial import cKDTree

from facepipe import DATA_DIR
from facepipe.errors import InputError
from facepipe.io import CANONICAL_13, IBUG68_NAMES, read_image, read_landmarks, read_mesh, write_landmarks
from tests.helpers import expect_input_error

JAMES = DATA_DIR / "scans/james"
DEMO_CSV = DATA_DIR / "scans/meshmonk-demoface/DemoFaceLandmarks.csv"
DEMO_NAMES = ("39", "42", "30", "48", "54")  # inner eye corners, nose tip, mouth corners (by plotting)


def _dist(lm, a, b):
    return float(np.linalg.norm(lm[a] - lm[b]))


def test_names_tables():
    assert len(IBUG68_NAMES) == 68 and len(set(IBUG68_NAMES)) == 68
    assert set(CANONICAL_13) <= {str(i) for i in range(68)} and len(set(CANONICAL_13)) == 13
    assert "outer corner" in IBUG68_NAMES[36] and "outer corner" in IBUG68_NAMES[45]
    assert "nose tip" in IBUG68_NAMES[30] and "chin" in IBUG68_NAMES[8]


def test_james_ljson_is_ibug_ordered_via_labels():
    """james.ljson stores its points group by group (chin, leye, reye, ...); the labels map
    them to iBUG indices. Check the geometry that mapping implies on the real scan."""
    lm = read_landmarks(JAMES / "james.ljson")
    assert sorted(lm, key=int) == [str(i) for i in range(68)]
    mesh = read_mesh(JAMES / "james.obj")
    d, _ = cKDTree(mesh.vertices).query(np.array(list(lm.values())))
    assert np.median(d) < 3.0  # mm: landmarks lie on the scan (vertex spacing is ~2-3 mm)
    outer, inner = _dist(lm, "36", "45"), _dist(lm, "39", "42")
    assert 80 < outer < 110 and 25 < inner < 45  # adult eye corner distances in mm
    assert _dist(lm, "36", "39") < _dist(lm, "36", "42")  # 36 and 39 are the same eye
    assert 40 < _dist(lm, "48", "54") < 65  # mouth width


def test_demoface_csv_needs_names():
    with pytest.raises(InputError, match="unnamed"):
        read_landmarks(DEMO_CSV)
    lm = read_landmarks(DEMO_CSV, names=DEMO_NAMES)
    np.testing.assert_array_equal(np.array([lm[n] for n in DEMO_NAMES]), np.loadtxt(DEMO_CSV, delimiter=","))
    assert 25 < _dist(lm, "39", "42") < 50 and 40 < _dist(lm, "48", "54") < 65
    with pytest.raises(InputError, match="5 points but 2 names"):
        read_landmarks(DEMO_CSV, names=["36", "45"])


@pytest.mark.parametrize("name,image", [("einstein", "einstein.jpg"), ("takeo", "takeo.ppm"), ("breakingbad", "breakingbad.jpg")])
def test_pts_are_one_based(name, image):
    path = DATA_DIR / "photos" / f"{name}.pts"
    lines = path.read_text().split("{")[1].split("}")[0].split("\n")
    raw = np.array([[float(t) for t in ln.split()] for ln in lines if ln.strip()])
    lm = read_landmarks(path)
    pts = np.array([lm[str(i)] for i in range(68)])
    np.testing.assert_array_equal(pts, raw - 1.0)
    h, w = read_image(DATA_DIR / "photos" / image).shape[:2]
    assert (pts >= 0).all() and (pts[:, 0] < w).all() and (pts[:, 1] < h).all()
    assert pts[36, 0] < pts[45, 0]  # subject's right eye is on the image left


def _lm3(rng, names):
    return {n: rng.normal(size=3) * 50.0 for n in names}


@pytest.mark.parametrize("ext", [".pp", ".csv", ".ljson"])
def test_3d_round_trip(tmp_path, ext):
    lm = _lm3(np.random.default_rng(0), CANONICAL_13)
    write_landmarks(tmp_path / f"a{ext}", lm)
    back = read_landmarks(tmp_path / f"a{ext}")
    assert set(back) == set(lm)
    for k in lm:
        np.testing.assert_array_equal(back[k], lm[k])  # repr() floats round-trip exactly


def test_ljson_full_68_round_trip(tmp_path):
    lm = _lm3(np.random.default_rng(1), [str(i) for i in range(68)])
    del lm["60"]
    write_landmarks(tmp_path / "a.ljson", lm)
    back = read_landmarks(tmp_path / "a.ljson")
    assert set(back) == set(lm)
    np.testing.assert_array_equal(back["36"], lm["36"])


def test_pp_has_meshlab_header(tmp_path):
    write_landmarks(tmp_path / "x.pp", {"36": np.array([1.0, 2.0, 3.0])}, mesh_name="x.ply")
    text = (tmp_path / "x.pp").read_text()
    assert text.startswith("<!DOCTYPE PickedPoints>") and "<DocumentData>" in text
    assert '<DataFileName name="x.ply"' in text and 'active="1"' in text and 'name="36"' in text


def test_pp_bytes_are_deterministic(tmp_path):
    """Same points, same bytes: downstream stages hash landmark files by content."""
    lm = {"36": np.array([1.0, 2.0, 3.0]), "45": np.array([90.5, 2.0, 3.0])}
    write_landmarks(tmp_path / "a.pp", lm, mesh_name="x.ply")
    time.sleep(1.1)
    write_landmarks(tmp_path / "b.pp", lm, mesh_name="x.ply")
    assert (tmp_path / "a.pp").read_bytes() == (tmp_path / "b.pp").read_bytes()


def test_meshlab_pp_with_inactive_point(tmp_path):
    p = tmp_path / "m.pp"
    p.write_text('<!DOCTYPE PickedPoints>\n<PickedPoints>\n <DocumentData>\n  <DataFileName name="s.ply"/>\n'
                 ' </DocumentData>\n <point x="1.5" y="-2" z="3e1" active="1" name="30"/>\n'
                 ' <point x="0" y="0" z="0" active="0" name="8"/>\n</PickedPoints>\n')
    lm = read_landmarks(p)
    assert list(lm) == ["30"]
    np.testing.assert_array_equal(lm["30"], [1.5, -2.0, 30.0])


def test_pts_round_trip(tmp_path):
    src = DATA_DIR / "photos/takeo.pts"
    lm = read_landmarks(src)
    write_landmarks(tmp_path / "t.pts", lm)
    back = read_landmarks(tmp_path / "t.pts")
    for k in lm:
        np.testing.assert_allclose(back[k], lm[k], atol=5e-7)  # written with 6 decimals
    with pytest.raises(InputError, match="'0'..'n-1'"):
        write_landmarks(tmp_path / "s.pts", {"36": lm["36"]})


def _expect(path, *words):
    return expect_input_error(read_landmarks, path, *words)


def test_bad_landmark_files(tmp_path):
    (tmp_path / "empty.pp").write_text("")
    _expect(tmp_path / "empty.pp", "empty file")
    (tmp_path / "bad.pp").write_text("<PickedPoints><point x='1' y='2' z='3' name='36'></PickedPoints>")
    _expect(tmp_path / "bad.pp", "malformed XML")
    (tmp_path / "noz.pp").write_text("<PickedPoints><point x='1' y='2' name='36'/></PickedPoints>")
    _expect(tmp_path / "noz.pp", "point '36'", "missing coordinate 'z'")
    (tmp_path / "count.pts").write_text("version: 1\nn_points: 68\n{\n1 2\n3 4\n}\n")
    _expect(tmp_path / "count.pts", "n_points says 68 but 2 points")
    (tmp_path / "bad.csv").write_text("1,2,3\n4,x,6\n")
    _expect(tmp_path / "bad.csv", "line 2", "bad number")
    (tmp_path / "bad.ljson").write_text('{"groups": {}}')
    _expect(tmp_path / "bad.ljson", "not a menpo LJSON")
