"""Unit detection on the real scans' landmarks, rescaled to m and cm; side files."""

from __future__ import annotations

import json

import numpy as np
import pytest

from facepipe import DATA_DIR
from facepipe.errors import InputError
from facepipe.io import detect_unit_scale, read_json, read_landmarks, read_mesh, side_paths, write_json

JAMES = read_landmarks(DATA_DIR / "scans/james/james.ljson")
DEMO = read_landmarks(DATA_DIR / "scans/meshmonk-demoface/DemoFaceLandmarks.csv", names=["39", "42", "30", "48", "54"])


def _scaled(lm, s, keep=None):
    return {k: v * s for k, v in lm.items() if keep is None or k in keep}


@pytest.mark.parametrize("unit,s", [("mm", 1.0), ("cm", 0.1), ("m", 0.001)])
def test_detects_unit_from_each_cue(unit, s):
    expect = 1.0 / s
    assert detect_unit_scale(_scaled(JAMES, s)) == expect  # outer eye corners
    assert detect_unit_scale(_scaled(DEMO, s)) == expect  # inner eye corners
    assert detect_unit_scale(_scaled(JAMES, s, {"48", "54", "30"})) == expect  # mouth corners
    assert detect_unit_scale(_scaled(JAMES, s, {"31", "35"})) == expect  # alar
    assert detect_unit_scale(_scaled(JAMES, s, {"30", "8"})) == expect  # nose tip to chin
    for mesh in ("james/james.obj", "meshmonk-demoface/DemoFace_10K.obj"):  # bounding box
        v = read_mesh(DATA_DIR / "scans" / mesh).vertices
        assert detect_unit_scale({}, vertices=v * s) == expect


def test_explicit_units_win_within_slack():
    # eyes 95 mm * 0.05 = 4.8 cm: too narrow for "auto" (75-125 mm) but accepted when the unit is given
    with pytest.raises(InputError, match="implausible"):
        detect_unit_scale(_scaled(JAMES, 0.05))
    assert detect_unit_scale(_scaled(JAMES, 0.05), units="cm") == 10.0
    assert detect_unit_scale(None, units="m") == 1000.0
    with pytest.raises(InputError, match="unknown units 'inch'"):
        detect_unit_scale(JAMES, "s.ply", units="inch")


def test_implausible_scale_is_refused():
    with pytest.raises(InputError) as e:
        detect_unit_scale(_scaled(JAMES, 0.03), path="scan7.ply")  # 95 mm * 0.03 = 2.8 units
    msg = str(e.value)
    assert "scan7.ply" in msg and "implausible" in msg and "outer eye corners" in msg and "2.8" in msg
    with pytest.raises(InputError, match="scan7.ply.*no landmark pair"):
        detect_unit_scale({"17": np.zeros(3)}, path="scan7.ply")


def test_explicit_unit_giving_an_implausible_face_is_refused():
    # defect 9: `--units m` on a mm scan made a 95 m eye distance (a 250 m face) and was accepted
    v = read_mesh(DATA_DIR / "scans/james/james.obj").vertices
    with pytest.raises(InputError) as e:
        detect_unit_scale(JAMES, "james.obj", vertices=v, units="m")
    assert "james.obj" in str(e.value) and "outer eye corners" in str(e.value) and "units = 'm'" in str(e.value)
    with pytest.raises(InputError, match="bounding-box diagonal"):
        detect_unit_scale({}, "james.obj", vertices=v, units="m")          # the mesh alone says so too
    assert detect_unit_scale(JAMES, vertices=v, units="mm") == 1.0


def test_mesh_and_landmarks_in_different_units_are_refused():
    # defect 9: a metre mesh with mm landmarks was "detected" as mm from the landmarks and stayed in metres
    v = read_mesh(DATA_DIR / "scans/james/james.obj").vertices
    with pytest.raises(InputError) as e:
        detect_unit_scale(JAMES, "scan.ply", vertices=v * 0.001)
    msg = str(e.value)
    assert "scan.ply" in msg and "disagree on units" in msg and "bounding-box" in msg
    with pytest.raises(InputError, match="disagree on units"):
        detect_unit_scale(_scaled(JAMES, 0.1), "scan.ply", vertices=v)     # cm landmarks on a mm mesh
    assert detect_unit_scale(_scaled(JAMES, 0.001), vertices=v * 0.001) == 1000.0   # both in metres


def test_side_paths_and_json(tmp_path):
    sp = side_paths(tmp_path / "out" / "scan.ply")
    assert sp.landmarks == tmp_path / "out/scan.pp" and sp.json == tmp_path / "out/scan.json"
    lm_path, json_path = sp
    obj = {"b": np.float32(1.5), "a": np.arange(3), "n": np.int64(7), "p": tmp_path}
    write_json(json_path, obj)
    text = json_path.read_text()
    assert text.index('"a"') < text.index('"b"') < text.index('"n"')
    assert json.loads(text) == {"a": [0, 1, 2], "b": 1.5, "n": 7, "p": str(tmp_path)}
    assert read_json(json_path) == json.loads(text)
    with pytest.raises(ValueError):
        write_json(json_path, {"x": float("nan")})
    assert read_json(json_path)["n"] == 7  # the failed write left the old file
    (tmp_path / "bad.json").write_text("{nope")
    with pytest.raises(InputError, match="bad.json.*malformed JSON"):
        read_json(tmp_path / "bad.json")
