import numpy as np

from facepipe.geom.triangles import face_areas, face_cross, face_normals, orient_towards, vertex_normals

# unit square in the xy plane, two counter-clockwise triangles (normals +z), and a tetrahedron
SQ_V = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], float)
SQ_F = np.array([[0, 1, 2], [0, 2, 3]])
TET_V = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], float)
TET_F = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])     # outward


def test_square_normals_and_areas():
    assert np.allclose(face_normals(SQ_V, SQ_F), [[0, 0, 1], [0, 0, 1]])
    assert np.allclose(face_areas(SQ_V, SQ_F), [0.5, 0.5])
    assert np.allclose(face_normals(SQ_V, SQ_F[:, ::-1]), [[0, 0, -1], [0, 0, -1]])


def test_cross_matches_numpy_bit_for_bit():
    rng = np.random.default_rng(1)
    v, f = rng.normal(size=(50, 3)) * 100, rng.integers(0, 50, (80, 3))
    ref = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    assert np.array_equal(face_cross(v, f), ref)


def test_degenerate_face_has_zero_normal():
    v = np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0]], float)
    assert np.array_equal(face_normals(v, [[0, 1, 2]]), [[0.0, 0.0, 0.0]])
    assert face_areas(v, [[0, 1, 2]])[0] == 0


def test_tetrahedron_vertex_normals_point_outwards():
    n = vertex_normals(TET_V, TET_F)
    assert np.allclose(np.linalg.norm(n, axis=1), 1)
    assert np.allclose(n[0], -np.ones(3) / np.sqrt(3))              # the origin corner: equal areas on 3 faces
    centre = TET_V.mean(0)
    assert ((n * (TET_V - centre)).sum(1) > 0).all()
    assert np.isclose(face_areas(TET_V, TET_F).sum(), 1.5 + np.sqrt(3) / 2)


def test_unused_vertex_gets_zero_normal():
    n = vertex_normals(np.vstack([SQ_V, [[5, 5, 5]]]), SQ_F)
    assert np.allclose(n[:4], [0, 0, 1]) and np.array_equal(n[4], np.zeros(3))


def test_orient_towards_flips_only_the_faces_pointing_away():
    f = np.array([[0, 1, 2], [0, 3, 2]], np.int32)                 # second one faces -z
    out = orient_towards(SQ_V, f, [0, 0, 1])
    assert out.dtype == np.int32 and np.array_equal(out, [[0, 1, 2], [2, 3, 0]])
    assert np.array_equal(f, [[0, 1, 2], [0, 3, 2]])               # input untouched
    assert np.allclose(face_normals(SQ_V, out), [[0, 0, 1], [0, 0, 1]])
