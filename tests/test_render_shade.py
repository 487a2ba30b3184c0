"""Shading, interpolation, texture lookup, self-shadowing, image kernels, EXR output."""

import numpy as np
import pytest

from facepipe.render import Camera, Params, Renderer, RenderModel, face_model_from_ict, save_jacobian_exr
from facepipe.render import reference as ref


@pytest.fixture(scope="module")
def model():
    return face_model_from_ict(n_shape=8, max_triangles=3000, n_texture=3)


@pytest.fixture(scope="module")
def grey_model():
    return face_model_from_ict(n_shape=8, max_triangles=3000, n_texture=1, channels=1)


@pytest.fixture(scope="module")
def plain():
    return Renderer()


def params_for(cam, n_tex, rot=(0.1, 0.3, 0.05), light=(0.8, 0.3, 0.25, 0.7, 0.3, 15.0, 0.1)):
    p = Params.default(cam, 8, n_tex)
    p.pose[:3] = rot
    p.light[:] = light
    p.shape[:] = 0.5 * np.sin(np.arange(8) + 1)
    p.texture[:] = 0.5
    return p


@pytest.mark.parametrize("kind", ["pinhole", "weak", "grey"])
def test_render_matches_reference(model, grey_model, kind):
    cam = Camera.pinhole_fov(128, 96, 22.0)
    m = grey_model if kind == "grey" else model
    if kind == "weak":
        cam = Camera.weak(128, 96, cam.fx / 600.0)
    r = Renderer(m, cam)
    p = params_for(cam, m.n_texture)
    if kind == "weak":
        p.pose[6] = cam.fx
    got = r.render(p)
    want = ref.render(m, r.topology, p, cam)
    assert got.image.shape == (96, 128, m.channels) and got.image.dtype == np.float32
    assert (got.tri_id != want.tri_id).sum() <= 2
    assert (got.lit != want.lit).sum() <= 0.002 * want.mask.sum()
    assert (want.lit == 0).sum() > 20                    # the side light casts self-shadows
    same = (got.tri_id == want.tri_id) & (got.lit == want.lit) & want.mask
    np.testing.assert_allclose(got.image[same], want.image[same], rtol=1e-5, atol=1e-6)
    assert np.all(got.image[~got.mask] == 0)


def test_interpolate_and_texture_lookup(model, plain):
    cam = Camera.pinhole_fov(96, 96, 22.0)
    r = Renderer(model, cam)
    p = params_for(cam, 3)
    from facepipe.render import geometry as geo

    vd = geo.vertex_data(model, r.topology, p, cam)
    vis = r.depth_and_ids(vd.Y, model.triangles, vd.camera)
    attr = np.c_[model.uv, vd.normals, vd.Y]
    got = plain.interpolate(vis.tri_id, vis.bary, model.triangles, attr)
    want = ref.interpolate(vis.tri_id, vis.bary.astype(np.float64), model.triangles, attr)
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-4)
    s = got[vis.tri_id >= 0][:, :2]
    val, grad = plain.texture_lookup(s, model.texture_mean)
    wval, wgrad = ref.texture_lookup(s.astype(np.float64), model.texture_mean)
    np.testing.assert_allclose(val, wval, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(grad, wgrad, rtol=1e-4, atol=1e-4)
    # the gradient is the derivative of the bilinear interpolant (central difference well inside a texel)
    rng = np.random.default_rng(0)
    th, tw, _ = model.texture_mean.shape
    cells = rng.integers(5, 200, size=(50, 2))
    x, y = cells[:, 0] + 0.3 + 0.4 * rng.random(50), cells[:, 1] + 0.3 + 0.4 * rng.random(50)   # texel coords
    s0 = np.c_[(x + 0.5) / tw, 1 - (y + 0.5) / th]
    h = 1e-3 / tw
    _, g = ref.texture_lookup(s0, model.texture_mean)
    for axis in (0, 1):
        e = np.zeros(2)
        e[axis] = h
        fd = (ref.texture_lookup(s0 + e, model.texture_mean)[0] - ref.texture_lookup(s0 - e, model.texture_mean)[0]) / (2 * h)
        np.testing.assert_allclose(g[..., axis], fd, rtol=1e-6, atol=1e-8)


def test_shadow_of_an_occluder():
    """A 40 mm square 100 mm in front of a plane, lit at 30 deg: the plane is dark (ambient
    only) exactly inside the occluder's shadow, which is offset by 100 tan(30 deg) = 57.7 mm."""
    plane = np.array([[-150, -150, 0], [150, -150, 0], [150, 150, 0], [-150, 150, 0.0]])
    square = np.array([[-20, -20, 100], [20, -20, 100], [20, 20, 100], [-20, 20, 100.0]])
    V = np.r_[plane, square]
    T = np.array([[0, 1, 2], [0, 2, 3], [4, 5, 6], [4, 6, 7]])
    tex = np.full((4, 4, 1), 0.5, np.float32)
    m = RenderModel(V, np.zeros((0, 8, 3)), T, np.full((8, 2), 0.5), tex, np.zeros((0, 4, 4, 1)))
    cam = Camera.weak(128, 128, 128 / 320.0)
    r = Renderer(m, cam, shadow_size=512)
    p = Params([0, 0, 0, 0, 0, 1000.0, cam.fx], [np.radians(30.0), 0.0, 0.2, 0.8, 0.0, 10.0, 0.0])
    out = r.render(p)
    jj, ii = np.meshgrid(np.arange(128) + 0.5, np.arange(128) + 0.5)
    x, y = (jj - cam.cx) / cam.fx, (ii - cam.cy) / cam.fy        # camera frame = model (x, -y)
    # light towards +x in the camera frame (azimuth 30 deg): shadow of the square shifts by -57.7 mm in x
    sx = x + 100 * np.tan(np.radians(30.0))
    in_shadow = (np.abs(sx) < 20 - 2) & (np.abs(y) < 20 - 2)
    lit_plane = ((np.abs(sx) > 20 + 2) | (np.abs(y) > 20 + 2)) & ((np.abs(x) > 22) | (np.abs(y) > 22))
    lit_plane &= (np.abs(x) < 145) & (np.abs(y) < 145)
    assert in_shadow.sum() > 100 and lit_plane.sum() > 5000
    assert np.all(out.lit[in_shadow] == 0)
    assert np.all(out.lit[lit_plane] == 1)
    np.testing.assert_allclose(out.image[in_shadow], 0.2 * 0.5, rtol=1e-5)
    no_shadow = Renderer(m, cam, shadow_size=0).render(p)
    assert np.all(no_shadow.lit[in_shadow] == 1)


def test_image_kernels(plain):
    rng = np.random.default_rng(2)
    im = rng.random((37, 50, 3)).astype(np.float32)
    np.testing.assert_allclose(plain.blur(im), ref.blur5(im.astype(np.float64)), atol=1e-6)
    levels = plain.pyramid(im, 3)
    assert [lv.shape for lv in levels] == [(37, 50, 3), (18, 25, 3), (9, 12, 3)]
    np.testing.assert_allclose(levels[1], ref.pyr_down(im.astype(np.float64)), atol=1e-6)
    np.testing.assert_allclose(levels[2], ref.pyr_down(ref.pyr_down(im.astype(np.float64))), atol=1e-5)
    flat = np.full((16, 16), 0.3, np.float32)
    np.testing.assert_allclose(plain.pyramid(flat, 2)[1], 0.3, atol=1e-6)   # weights sum to 1
    im[0, 0] = [0.5, 0.5, 0.5]                                              # grey: hue and saturation 0
    im[0, 1] = 0.0
    np.testing.assert_allclose(plain.bands(im), ref.bands(im.astype(np.float64)), atol=2e-6)


def test_jacobian_exr_round_trip(model, tmp_path):
    import OpenEXR

    cam = Camera.pinhole_fov(40, 32, 22.0)
    r = Renderer(model, cam)
    p = params_for(cam, 3)
    J = r.jacobian(p, full=True)[2]
    path = tmp_path / "jac.exr"
    save_jacobian_exr(path, J, 32, 40, p.names())
    with OpenEXR.File(str(path)) as f:
        ch = f.channels()       # OpenEXR groups "name.R/G/B" layers into one (H,W,3) channel
        assert sorted(ch) == sorted(p.names())
        np.testing.assert_array_equal(ch["ry"].pixels, J[:, :, :, 1])
        np.testing.assert_array_equal(ch["shape3"].pixels, J[:, :, :, 17])


def test_bad_model_and_params(model):
    from facepipe.errors import InputError

    with pytest.raises(InputError, match="texture_mean"):
        RenderModel(model.mean, model.shape_modes, model.triangles, model.uv, np.zeros((1, 1, 3)),
                    np.zeros((0, 1, 1, 3)))
    with pytest.raises(InputError, match="triangles"):
        RenderModel(model.mean, model.shape_modes, model.triangles + 10_000, model.uv, model.texture_mean,
                    model.texture_modes)
    cam = Camera.pinhole_fov(16, 16, 22.0)
    r = Renderer(model, cam)
    with pytest.raises(InputError, match="shape"):
        r.render(Params.default(cam, 9, 0))
    with pytest.raises(InputError, match="pose"):
        Params([0, 0, 0], np.zeros(7))
    with pytest.raises(InputError, match="target"):
        r.jacobian(Params.default(cam, 8, 0), np.zeros((16, 16, 1)))
