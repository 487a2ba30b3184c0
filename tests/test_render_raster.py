"""Rasterizer: OpenCL vs NumPy reference, fill rule on shared edges, depth_and_ids contract."""

import numpy as np
import pytest

from facepipe.errors import InputError
from facepipe.render import Camera, Params, Renderer, depth_and_ids, face_model_from_ict
from facepipe.render import geometry as geo
from facepipe.render import reference as ref


@pytest.fixture(scope="module")
def renderer():
    return Renderer()


@pytest.fixture(scope="module")
def face():
    model = face_model_from_ict(n_shape=4)            # full-resolution narrow face, 13k triangles
    return model, geo.Topology(model.triangles, model.mean.shape[0])


def camera_frame(face, camera, rot):
    model, topo = face
    p = Params.default(camera, 4)
    p.pose[:3] = rot
    p.shape[:] = [0.5, -0.5, 1.0, 0.2]
    vd = geo.vertex_data(model, topo, p, camera)
    return vd.Y, model.triangles, vd.camera


@pytest.mark.parametrize("weak", [False, True])
@pytest.mark.parametrize("rot", [(0.0, 0.0, 0.0), (0.2, 0.7, -0.1), (-0.3, -1.2, 0.4)])
def test_matches_reference(renderer, face, weak, rot):
    cam = Camera.pinhole_fov(160, 120, 25.0)
    if weak:
        cam = Camera.weak(160, 120, cam.fx / 600.0)
    Y, tri, cam = camera_frame(face, cam, rot)
    got = renderer.depth_and_ids(Y, tri, cam)
    q, z = geo.project(Y, cam)
    want = ref.rasterize(q, z, tri, cam)
    differ = got.tri_id != want.tri_id
    # ids may differ only on depth ties (float32 vs float64 depth of two covering triangles)
    assert differ.sum() <= 2
    if differ.any():
        assert np.all(np.abs(got.depth[differ] - want.depth[differ]) < 1e-3 * np.abs(want.depth[differ]))
    same = ~differ & (want.tri_id >= 0)
    assert same.sum() > 3000
    np.testing.assert_allclose(got.depth[same], want.depth[same], rtol=1e-5)
    np.testing.assert_allclose(got.bary[same], want.bary[same], atol=2e-4)
    assert np.all(np.isinf(got.depth[want.tri_id < 0])) and np.all(got.tri_id[want.tri_id < 0] == -1)


def test_shared_edges_covered_exactly_once(renderer):
    """A jittered grid mesh with vertices on pixel centres, half pixels and integer corners
    (edge and vertex ties): rasterizing each triangle alone, every pixel centre inside the
    grid is covered by exactly one triangle."""
    cam = Camera.weak(24, 20, 1.0, 0.0, 0.0)
    rng = np.random.default_rng(3)
    n = 7
    gx, gy = np.meshgrid(np.linspace(2, 22, n), np.linspace(2, 18, n))
    pts = np.stack([gx, gy], -1).reshape(-1, 2)
    inner = ((gx > 2) & (gx < 22) & (gy > 2) & (gy < 18)).ravel()
    pts[inner] += rng.choice([0.0, 0.5, -0.5, 0.25], size=(inner.sum(), 2))
    pts = np.round(pts * 2) / 2                      # on half-pixel lattice: many exact ties
    tris = []
    for i in range(n - 1):
        for j in range(n - 1):
            a, b, c, d = i * n + j, i * n + j + 1, (i + 1) * n + j, (i + 1) * n + j + 1
            tris += [[a, b, d], [a, d, c]] if (i + j) % 2 else [[a, b, c], [b, d, c]]
    tris = np.array(tris)
    V = np.c_[pts, np.full(len(pts), 5.0)]
    count = np.zeros((20, 24), int)
    for t in tris:
        count += renderer.depth_and_ids(V, t[None], cam).tri_id >= 0
    jj, ii = np.meshgrid(np.arange(24) + 0.5, np.arange(20) + 0.5)
    strictly_inside = (jj > 2) & (jj < 22) & (ii > 2) & (ii < 18)
    assert np.all(count[strictly_inside] == 1)
    assert count.max() == 1
    whole = renderer.depth_and_ids(V, tris, cam)
    assert np.all(whole.tri_id[strictly_inside] >= 0)


def test_plane_depth_pinhole(renderer):
    """A plane z = 500 mm facing the camera: depth is 500 everywhere it covers and the
    perspective-correct barycentrics reproduce the 3D point under each pixel."""
    cam = Camera.pinhole_fov(64, 48, 40.0)
    V = np.array([[-300, -200, 500], [300, -200, 500], [300, 200, 500], [-300, 200, 500.0]])
    V[2, 2] = 700.0                                   # tilt one corner: depth varies
    T = np.array([[0, 1, 2], [0, 2, 3]])
    out = depth_and_ids(V, T, cam)                    # module-level default renderer
    assert out.depth.dtype == np.float32 and out.tri_id.dtype == np.int32 and out.bary.shape == (48, 64, 3)
    hit = out.tri_id >= 0
    assert hit.all()
    P = np.einsum("hwk,hwkd->hwd", out.bary, V[T[out.tri_id]])
    np.testing.assert_allclose(P[..., 2], out.depth, rtol=1e-5)
    u = cam.fx * P[..., 0] / P[..., 2] + cam.cx
    v = cam.fy * P[..., 1] / P[..., 2] + cam.cy
    jj, ii = np.meshgrid(np.arange(64) + 0.5, np.arange(48) + 0.5)
    np.testing.assert_allclose(u, jj, atol=1e-3)
    np.testing.assert_allclose(v, ii, atol=1e-3)


def test_behind_camera_is_dropped(renderer):
    cam = Camera.pinhole_fov(32, 32, 60.0)
    V = np.array([[-10, -10, -5], [10, -10, 50], [0, 10, 50.0]])
    out = renderer.depth_and_ids(V, np.array([[0, 1, 2]]), cam)
    assert np.all(out.tri_id == -1)


def test_bad_input(renderer):
    cam = Camera.pinhole_fov(8, 8, 60.0)
    with pytest.raises(InputError, match="vertices"):
        renderer.depth_and_ids(np.zeros((3, 2)), np.array([[0, 1, 2]]), cam)
    with pytest.raises(InputError, match="triangles"):
        renderer.depth_and_ids(np.zeros((3, 3)), np.array([[0, 1, 3]]), cam)
    with pytest.raises(InputError, match="camera model"):
        Camera(8, 8, 1, 1, 4, 4, model="fisheye")
