"""The shipped prototype: resolution, landmarks, exact place on the ICT neutral, reproducibility."""

from __future__ import annotations

import igl
import numpy as np

from facepipe import DATA_DIR
from facepipe.io import CANONICAL_13, read_landmarks, read_mesh
from facepipe.io.ict import load_ict
from facepipe.synth.prototype import make_prototype

PROTO = DATA_DIR / "prototype"


def test_shipped_prototype_matches_the_maker_and_the_model():
    model = load_ict(DATA_DIR / "ict-face" / "ict_face_lite.npz")
    d = dict(np.load(PROTO / "prototype.npz"))
    p = make_prototype(model)                                  # remade: same geometry
    assert np.array_equal(p.vertices, d["vertices"]) and np.array_equal(p.faces, d["faces"])
    V, F = d["vertices"], d["faces"]
    assert 1400 < len(V) < 1800 and 2700 < len(F) < 3300
    assert len(igl.boundary_loop_all(F)) == 2                 # outline + open mouth; eyes capped
    assert igl.connected_components(igl.adjacency_matrix(F))[0] == 1
    mesh = read_mesh(PROTO / "prototype.ply")
    assert np.allclose(mesh.vertices, V) and np.array_equal(mesh.faces, F)
    # each vertex lies on the ICT neutral where recorded
    on = d["ict_tri"] >= 0
    X = np.einsum("pk,pkd->pd", d["ict_bary"][on], model.neutral[model.faces[d["ict_tri"][on]]])
    assert np.abs(X - V[on]).max() < 1e-9
    assert (d["kind"][~on] == 1).all() and (~on).sum() > 20
    # landmarks are vertices at the ICT landmark vertices
    assert np.array_equal(d["ict_vertex"][d["landmarks68"]], model.landmarks68)
    lm = read_landmarks(PROTO / "prototype.pp")
    assert tuple(lm) == CANONICAL_13
    for n in CANONICAL_13:
        assert np.allclose(lm[n], V[d["landmarks68"][int(n)]])
