"""Conversion of the bundled real scans and photos."""

from __future__ import annotations

import re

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


# ---------------------------------------------------------------- landmark sets that cannot be right (defects 3, 11)

DEMO = DATA_DIR / "scans/meshmonk-demoface"


def _james(tmp_path, change):
    """James's landmarks with ``change(dict)`` applied, written as .pp; returns its path."""
    from facepipe.io import read_landmarks

    lm = read_landmarks(DATA_DIR / "scans/james/james.ljson")
    change(lm)
    path = tmp_path / "james.pp"
    write_landmarks(path, lm)
    return path


def _swap(a, b):
    def change(lm):
        lm[a], lm[b] = lm[b].copy(), lm[a].copy()
    return change


def test_names_that_are_not_ibug_indices_are_refused_before_anything_is_read_further(tmp_path):
    # defect 3: name="p36" crashed import-scan with a traceback after X.ply and X.pp were written
    path = _james(tmp_path, lambda lm: lm.update({"p36": lm.pop("36")}))
    with pytest.raises(InputError) as e:
        import_scan(DATA_DIR / "scans/james/james.obj", path)
    assert "james.pp" in str(e.value) and "'p36'" in str(e.value) and "iBUG-68" in str(e.value)


def test_import_scan_command_writes_nothing_for_bad_names_and_keeps_an_earlier_output(tmp_path, capsys):
    from facepipe import cli

    good = tmp_path / "good.pp"
    write_landmarks(good, {k: v for k, v in import_scan(DEMO / "DemoFace_10K.obj", DEMO / "DemoFaceLandmarks.csv",
                                                            MESHMONK_NAMES).landmarks.items()})
    out = tmp_path / "x.ply"
    assert cli.main(["import-scan", str(DEMO / "DemoFace_10K.obj"), "--landmarks", str(good), "--out", str(out)]) == 0
    before = {p.name: p.read_bytes() for p in tmp_path.glob("x.*")}
    assert set(before) == {"x.ply", "x.pp", "x.json"}
    bad = tmp_path / "bad.pp"
    write_landmarks(bad, {("p" + k if k == "30" else k): v for k, v in
                          import_scan(DEMO / "DemoFace_10K.obj", good).landmarks.items()})
    assert cli.main(["import-scan", str(DEMO / "DemoFace_10K.obj"), "--landmarks", str(bad), "--out", str(out)]) == 2
    assert "'p30'" in capsys.readouterr().err
    assert {p.name: p.read_bytes() for p in tmp_path.glob("x.*")} == before       # the earlier set is untouched
    assert not list(tmp_path.glob(".tmp-*"))


def test_import_scan_command_is_all_or_nothing_when_a_write_fails(tmp_path, monkeypatch):
    from facepipe import cli
    from facepipe import io as fio

    out = tmp_path / "y.ply"

    def broken(path, obj):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(fio, "write_json", broken)      # the last of the three files fails
    with pytest.raises(OSError):
        cli.cmd_import_scan(type("A", (), {"mesh": DEMO / "DemoFace_10K.obj", "landmarks": DEMO / "DemoFaceLandmarks.csv",
                                           "names": MESHMONK_NAMES, "units": "mm", "out": str(out)})())
    assert not list(tmp_path.iterdir())                   # neither y.ply nor y.pp was left behind


@pytest.mark.parametrize("a,b", [("36", "45"), ("48", "54"), ("31", "35")])
def test_swapped_left_right_pair_is_an_error(tmp_path, a, b):
    with pytest.raises(InputError) as e:
        import_scan(DATA_DIR / "scans/james/james.obj", _james(tmp_path, _swap(a, b)))
    msg = str(e.value)
    assert "james.pp" in msg and "swapped" in msg and f"{a} (" in msg and f"{b} (" in msg


def test_swap_detected_on_a_mesh_wound_the_other_way_and_with_few_landmarks(tmp_path):
    from facepipe.io import Mesh, write_mesh

    src = read_mesh(DEMO / "DemoFace_10K.obj")
    flipped = tmp_path / "flipped.ply"
    write_mesh(flipped, Mesh(src.vertices, src.faces[:, ::-1].copy()))     # inward normals: the nose decides
    assert import_scan(flipped, DEMO / "DemoFaceLandmarks.csv", MESHMONK_NAMES).landmarks
    with pytest.raises(InputError, match="swapped"):
        import_scan(flipped, DEMO / "DemoFaceLandmarks.csv", ["42", "39", "30", "48", "54"])


def test_a_point_far_off_the_mesh_is_an_error_and_a_near_miss_a_warning(tmp_path):
    def far(lm):
        lm["8"] = lm["8"] + [0.0, 0.0, 500.0]           # half a metre in front of the chin
    with pytest.raises(InputError) as e:
        import_scan(DATA_DIR / "scans/james/james.obj", _james(tmp_path, far))
    m = re.search(r"8 \(jaw 8: chin \(menton\)\) (\d+) mm", str(e.value))
    assert "james.pp" in str(e.value) and m and 400 < int(m.group(1)) <= 500

    def near(lm):
        lm["30"] = lm["30"] + [0.0, 0.0, 25.0]          # 25 mm in front of the nose tip (the surface ~20 mm away)
    scan = import_scan(DATA_DIR / "scans/james/james.obj", _james(tmp_path, near))
    assert len(scan.warnings) == 1 and re.fullmatch(
        r"landmark 30 \(nose tip \(pronasale\)\) is (1\d|2\d)\.\d mm off the mesh surface", scan.warnings[0])


def test_fewer_landmarks_than_registration_needs_is_a_warning_in_the_item_record(tmp_path):
    scan = import_scan(DEMO / "DemoFace_10K.obj", DEMO / "DemoFaceLandmarks.csv", MESHMONK_NAMES)
    assert scan.warnings == ["registration needs the 13 canonical landmarks; lacks 8: 36, 45, 31, 35, 33, 51, 57, 8"]
    assert import_scan(DATA_DIR / "scans/james/james.obj", DATA_DIR / "scans/james/james.ljson").warnings == []
    from types import SimpleNamespace

    from facepipe.stages import import_scans
    import logging
    ctx = SimpleNamespace(item="demo", item_meta={"landmark_names": MESHMONK_NAMES, "units": "mm"}, dataset={},
                          inputs={"mesh": DEMO / "DemoFace_10K.obj", "landmarks": DEMO / "DemoFaceLandmarks.csv"},
                          outputs={"mesh": tmp_path / "d.ply", "landmarks": tmp_path / "d.pp"},
                          final_outputs={"mesh": tmp_path / "d.ply", "landmarks": tmp_path / "d.pp"},
                          log=logging.getLogger("test"))
    assert import_scans.run(ctx)["warnings"] == scan.warnings
