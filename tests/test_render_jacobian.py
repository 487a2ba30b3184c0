"""Analytic Jacobian (OpenCL) vs central differences, its residual column, device
reductions, Gauss-Newton recovery.

The finite differences run through the float64 NumPy reference renderer, which agrees
with the OpenCL renderer to ~3e-6 relative (test_render_shade.py): float32 renders would
need steps ~1e3 larger to rise above their rounding noise, and then the kinks of the
piecewise-linear interpolation dominate the difference. The comparison is per Jacobian
column, relative L2 error over interior pixels (fd.interior_mask: away from silhouettes,
shadow edges and the N.L = 0 terminator) whose triangle, shadow flag, side of the terminator
and texel cell do not change within the step (where one does, the image is not
differentiable). On those pixels the float32 kernel matches the float64 differences to
< 1e-5 in every column of every configuration below (worst measured 8e-6; before texel
cells and the terminator were left out, single pixels pushed columns to 2e-4), so the bound
is BOUND = 1e-4.

The configurations are chosen so that each deliberate mistake in the Jacobian code that the
earlier tests (8 shape coefficients, square pixels, 600 mm, bound 1e-3) let through fails
here (issue 7 §4; each was applied, seen to fail and reverted):
  * 20 shape coefficients: G = 7 + 20 geometric parameters span two of the kernel's
    16-parameter chunks (ignoring the chunk offset in jacobian.cl broke shape columns 9 and up);
  * fx != fy, the principal point off the image centre, a non-square image (dividing the
    focal-length column's y part by fy instead of fx);
  * a close camera (300 mm) beside 600 mm, and the 1e-4 bound (dropping or flipping the
    perspective-correction depth weight changed columns by 4e-4..9e-4 at 600 mm).
"""

import numpy as np
import pytest
from scipy.ndimage import binary_dilation, binary_erosion

from facepipe.fit import gauss_newton_step
from facepipe.render import Camera, Params, Renderer, face_model_from_ict
from facepipe.render import reference as ref
from facepipe.render.fd import default_steps, fd_jacobian, interior_mask

W, H = 104, 88                 # non-square image
N_SHAPE = 20                   # > 16: two 16-parameter chunks of geometric columns in the kernel
N_TEX = 2
BOUND = 1e-4                   # relative L2 error per column (see the module docstring)


def camera(distance_mm: float) -> Camera:
    """Pinhole with fy = 1.15 fx and the principal point off centre; the focal length scales
    with the distance, so the face fills the same ~60 % of the image at 600 and 300 mm."""
    fx = 0.5 * W / np.tan(np.radians(10.0)) * distance_mm / 600.0
    return Camera(W, H, fx, 1.15 * fx, 0.56 * W, 0.44 * H)


@pytest.fixture(scope="module")
def model():
    return face_model_from_ict(n_shape=N_SHAPE, max_triangles=3000, n_texture=N_TEX)


@pytest.fixture(scope="module")
def renderers(model):
    """Pinhole renderers at 600 and 300 mm."""
    return {d: Renderer(model, camera(d)) for d in (600.0, 300.0)}


@pytest.fixture(scope="module")
def pinhole(renderers):
    return renderers[600.0]


@pytest.fixture(scope="module")
def weak(model):
    cam = camera(600.0)
    return Renderer(model, Camera.weak(W, H, cam.fx / 600.0, 0.44 * W, 0.55 * H))


CONFIGS = {
    # pose rotation (rad), light (az, el, ambient, diffuse, specular, shininess, balance), shape, texture
    "frontal": ([0.0, 0.0, 0.0], [0.4, 0.3, 0.35, 0.65, 0.15, 12.0, 0.1], 0.0, [0.0, 0.0]),
    "turned_side_light": ([0.1, 0.35, 0.05], [0.9, 0.2, 0.2, 0.8, 0.3, 20.0, -0.2], 0.6, [0.5, -0.3]),
    "below_shape": ([-0.15, -0.2, -0.1], [-0.5, -0.4, 0.3, 0.6, 0.2, 8.0, 0.05], -0.8, [-0.4, 0.6]),
}


def make_params(renderer, config, distance_mm: float = 600.0):
    rot, light, shape, tex = CONFIGS[config]
    p = Params.default(renderer.camera, N_SHAPE, N_TEX, distance_mm=distance_mm)
    p.pose[:3] = rot
    p.pose[3:6] += [3.0, -4.0, 20.0 * distance_mm / 600.0]
    p.light[:] = light
    p.shape[:] = shape * np.cos(np.arange(N_SHAPE))
    p.texture[:] = tex
    return p


def column_errors(renderer, params):
    """Relative L2 error of each analytic Jacobian column against central differences of the
    float64 reference over the differentiable interior pixels (name -> error)."""
    ne = renderer.jacobian(params, full=True)
    J = ne[2].astype(np.float64)
    fd, stable = fd_jacobian(lambda q: ref.render(renderer.model, renderer.topology, q, renderer.camera),
                             params, default_steps(params, renderer.camera))
    base = ref.render(renderer.model, renderer.topology, params, renderer.camera)
    interior = interior_mask(base)
    assert interior.sum() > 0.3 * base.mask.sum()
    errors = {}
    for i, name in enumerate(params.names()):
        m = interior & stable[..., i]
        assert m.sum() > 0.9 * interior.sum(), name
        a, f = J[..., i][m], fd[..., i][m]
        scale = np.linalg.norm(f)
        if scale < 1e-9:   # parameter without effect (tz in weak perspective): analytic must be 0 too
            errors[name] = np.linalg.norm(a)
        else:
            errors[name] = np.linalg.norm(a - f) / scale
    return errors


def check_against_fd(renderer, params):
    errors = column_errors(renderer, params)
    bad = {k: f"{v:.2e}" for k, v in errors.items() if not v < BOUND}
    assert not bad, f"Jacobian columns disagree with central differences: {bad}"
    return errors


@pytest.mark.parametrize("distance", [600.0, 300.0])
@pytest.mark.parametrize("config", sorted(CONFIGS))
def test_jacobian_matches_fd_pinhole(renderers, config, distance):
    r = renderers[distance]
    check_against_fd(r, make_params(r, config, distance))


def test_jacobian_matches_fd_weak(weak):
    p = make_params(weak, "turned_side_light")
    p.pose[6] = weak.camera.fx
    errors = check_against_fd(weak, p)
    assert errors["tz"] < 1e-9  # depth does not move a weak-perspective image


def test_fd_mask_leaves_out_the_terminator(pinhole):
    """The side light puts the N.L = 0 terminator on the face: no pixel next to it is in the
    comparison mask (the diffuse term has a kink there and the specular term a step)."""
    p = make_params(pinhole, "turned_side_light")
    base = ref.render(pinhole.model, pinhole.topology, p, pinhole.camera)
    front = base.ndotl > 0
    box = np.ones((3, 3), bool)
    terminator = base.mask & (binary_dilation(front, box) & binary_dilation(~front & base.mask, box))
    assert terminator.sum() > 10
    assert not (interior_mask(base) & terminator).any()


@pytest.mark.parametrize("kind", ["pinhole_shadow", "pinhole_grey", "weak_no_shadow"])
def test_residual_is_render_minus_target_exactly(model, kind):
    """The Jacobian kernel shades with the render's own functions on the render's
    barycentrics: its residual column equals render().image - target bit for bit on the used
    pixels; rtr (a float32 reduction on the device) equals its float64 sum of squares to 1e-6."""
    m = face_model_from_ict(n_shape=4, max_triangles=3000, channels=1) if kind == "pinhole_grey" else model
    cam = camera(600.0)
    if kind.startswith("weak"):
        cam = Camera.weak(W, H, cam.fx / 600.0)
    r = Renderer(m, cam, shadow_size=0 if kind.endswith("no_shadow") else 256)
    p = Params.default(cam, 4, 0)
    p.pose[:3] = [0.1, 0.35, 0.05]
    if kind.startswith("weak"):
        p.pose[6] = cam.fx
    p.light[:] = [0.9, 0.2, 0.2, 0.8, 0.3, 20.0, -0.2]
    p.shape[:] = [0.5, -0.4, 0.3, 0.6]
    rng = np.random.default_rng(4)
    target = rng.random((H, W, m.channels)).astype(np.float32)
    mask = rng.random((H, W)) < 0.8
    res = r.render(p)
    ne = r.jacobian(p, target, mask, full=True)
    used = ne.used
    assert used.sum() > 1000 and np.array_equal(used, res.mask & mask)
    if kind == "pinhole_shadow":
        assert (res.lit[used] == 0).sum() > 20                 # shadowed pixels are in it too
    np.testing.assert_array_equal(ne.residual[used], (res.image - target)[used])
    assert np.all(ne.residual[~used] == 0)
    r64 = ne.residual[used].astype(np.float64)
    np.testing.assert_allclose(ne.rtr, np.sum(r64 ** 2), rtol=1e-6)


def test_shadowed_pixels_are_excluded_not_wrong(pinhole):
    """The side-light configuration has self-shadowed face pixels; their Jacobian is the
    ambient-only one (light direction has no effect there)."""
    p = make_params(pinhole, "turned_side_light")
    res = pinhole.render(p)
    assert (res.lit == 0).sum() > 20
    J = pinhole.jacobian(p, full=True)[2]
    shadowed = res.lit == 0
    assert np.abs(J[shadowed][..., 7:9]).max() == 0.0
    assert np.abs(J[shadowed][..., 9]).min() > 0.0


def test_jacobian_with_fewer_shape_coefficients(pinhole):
    """Params with K < model.n_shape (here 0, 3 and 17: one and two 16-parameter chunks)
    use the first K modes: the columns they share with the full parameter set at equal values
    are the same (K = 0 used to fail)."""
    p = make_params(pinhole, "turned_side_light")
    for k in (0, 3, 17):
        p.shape[k:] = 0.0
        part = pinhole.jacobian(Params(p.pose, p.light, p.shape[:k].copy(), p.texture), full=True)[2]
        full = pinhole.jacobian(p, full=True)[2]
        cols = list(range(14 + k)) + list(range(14 + N_SHAPE, 14 + N_SHAPE + N_TEX))   # pose, light, shape[:k], texture
        np.testing.assert_array_equal(part, full[..., cols])


def test_device_reductions_match_full_jacobian(pinhole):
    p = make_params(pinhole, "turned_side_light")
    target = pinhole.render(make_params(pinhole, "frontal")).image
    rng = np.random.default_rng(0)
    mask = rng.random((H, W)) < 0.7
    JtJ, Jtr, J = ne = pinhole.jacobian(p, target, mask, full=True)
    res = pinhole.render(p)
    sel = mask & res.mask
    rows = J[sel].reshape(-1, J.shape[-1])
    r = (res.image - target)[sel].ravel()
    A, b = ref.gram(rows, r)
    assert ne.rows == rows.shape[0]
    assert np.abs(J[~sel]).max() == 0.0
    np.testing.assert_allclose(JtJ, A, rtol=2e-4, atol=1e-5 * np.abs(A).max())
    np.testing.assert_allclose(Jtr, b, rtol=2e-4, atol=1e-5 * np.abs(b).max())
    np.testing.assert_allclose(ne.rtr, r @ r, rtol=1e-4)


def test_gauss_newton_recovers_parameters(model):
    """From pose off by 2 deg / 6 mm, light off and shape off by 0.3 sd, damped Gauss-Newton
    (Levenberg-Marquardt schedule) on 21 parameters (6 pose + 7 light + 8 shape; the focal
    length is the known camera's: with it free, f, tz and the face-size mode are nearly
    degenerate) recovers the rendering parameters. The residual is taken over the target's
    interior pixels minus a 2-px band: silhouettes, occlusion edges and shadow edges move
    discretely and are not in the Jacobian (as in the paper), so they would trap the step."""
    cam = Camera.pinhole_fov(128, 128, 20.0)
    r = Renderer(model, cam)
    truth = Params.default(cam, 8, 0)
    truth.pose[:6] = [0.05, 0.2, -0.03, 4.0, -3.0, 610.0]
    truth.light[:] = [0.6, 0.25, 0.3, 0.7, 0.2, 10.0, 0.1]
    truth.shape[:] = np.array([0.8, -0.5, 0.3, 0.6, -0.9, 0.2, -0.4, 0.5])
    rendered = r.render(truth)
    target, face = rendered.image, binary_erosion(interior_mask(rendered), np.ones((5, 5), bool))
    rng = np.random.default_rng(1)
    x = truth.to_vector()
    x[:3] += np.radians(2.0) * rng.choice([-1, 1], 3)
    x[3:6] += [3.0, -2.0, 6.0]
    x[7:14] += [0.1, -0.1, 0.05, -0.05, 0.05, 2.0, 0.05]
    x[14:] += 0.3 * rng.choice([-1, 1], 8)
    p = truth.from_vector(x)
    active = np.r_[0:6, 7:22]
    damping = 1e-3
    proposal, cost = gauss_newton_step(r, p, target, face, active, damping)
    for _ in range(30):
        following, new_cost = gauss_newton_step(r, proposal, target, face, active, damping)
        if new_cost < cost:
            p, cost, proposal, damping = proposal, new_cost, following, max(damping / 3, 1e-7)
        else:
            damping *= 10
            proposal, _ = gauss_newton_step(r, p, target, face, active, damping)
        if cost < 1e-9:
            break
    err = p.to_vector() - truth.to_vector()
    assert np.degrees(np.abs(err[:3])).max() < 0.5, np.degrees(err[:3])
    assert np.abs(err[14:]).max() < 0.02, err[14:]


@pytest.mark.parametrize("kind", ["pinhole", "weak"])
def test_device_derivative_table_matches_numpy(kind, pinhole, weak):
    """The Jacobian's per-vertex derivative table built on the device (kernels/deriv.cl) equals
    its float64 NumPy twin geometry.vertex_derivatives to float32 rounding, for all 20 shape
    modes (two 16-parameter chunks), a subset of them (k = 3) and the pose alone (8 wide),
    on a subset of the vertices in any order; the zero padding past G is written."""
    from facepipe.render import geometry as geo

    r = pinhole if kind == "pinhole" else weak
    p = make_params(r, "turned_side_light")
    rows = np.random.default_rng(3).permutation(r.model.mean.shape[0])[:500]
    vd = geo.vertex_data(r.model, r.topology, p, r.camera)
    for k in (N_SHAPE, 3, 0):
        r._buf("deriv", 4 * rows.size * 8 * 32)
        r.cl.enqueue_fill_buffer(r.queue, r._pool["deriv"], np.float32(np.nan), 0, r._pool["deriv"].size)
        got = r.derivative_table(p, rows, k)
        want = geo.vertex_derivatives(r.model, r.topology, Params(p.pose, p.light, p.shape[:k], p.texture), vd, rows)
        assert got.shape == want.shape and np.isfinite(got).all()
        scale = np.abs(want).max(axis=0) + 1e-12                   # per entry and parameter
        assert (np.abs(got - want) / scale).max() < 1e-5
        assert not got[:, :, 7 + k:].any()


@pytest.mark.parametrize("kind", ["pinhole", "weak"])
@pytest.mark.parametrize("k,cols", [(N_SHAPE, np.arange(7)), (8, np.r_[0:7, 14:22]), (5, np.r_[14:19])])
def test_fused_gram_matches_the_full_jacobian(kind, k, cols, pinhole, weak):
    """With geometric columns alone and a free slot in the derivative rows (the pose alone:
    G = 7, 8 wide; pose and up to 8 shape modes: G <= 15, 16 wide) the kernel sums J^T J,
    J^T r and r^T r itself (no J written, kernels/jacobian.cl ``fused``): they equal the float64
    products of the full Jacobian and residual that the same columns read back (``full=True``,
    not fused), over a random mask, with odd pixel counts (lanes past npix must add nothing)."""
    r = pinhole if kind == "pinhole" else weak
    p0 = make_params(r, "below_shape")
    p = Params(p0.pose, p0.light, p0.shape[:k].copy(), p0.texture)
    target = r.render(make_params(r, "frontal")).image
    rng = np.random.default_rng(5)
    kept = np.r_[0:7, 14:14 + k] if (cols >= 14).any() else np.arange(7)
    for frac in (0.7, 0.013):
        mask = rng.random((H, W)) < frac
        face = np.flatnonzero(mask & r.render(p).mask)
        if face.size % 8 == 0:                                   # a part-filled last block of 8
            mask.flat[face[0]] = False
        ne = r.jacobian(p, target, mask, columns=cols)
        full = r.jacobian(p, target, mask, full=True, columns=cols)
        assert ne.rows == full.rows and (ne.rows // r.model.channels) % 8
        J = full[2][full.used].reshape(-1, full[2].shape[-1])[:, kept].astype(np.float64)
        res = full.residual[full.used].ravel().astype(np.float64)
        A, b = J.T @ J, J.T @ res
        np.testing.assert_allclose(ne[0][np.ix_(kept, kept)], A, rtol=1e-4, atol=1e-6 * np.abs(A).max())
        np.testing.assert_allclose(ne[1][kept], b, rtol=1e-4, atol=1e-6 * np.abs(b).max())
        np.testing.assert_allclose(ne.rtr, res @ res, rtol=1e-5)
        gone = np.setdiff1d(np.arange(ne[1].size), kept)
        assert not ne[0][gone].any() and not ne[0][:, gone].any() and not ne[1][gone].any()


@pytest.mark.parametrize("kind", ["pinhole", "weak"])
def test_device_pixel_and_vertex_lists_match_numpy(kind, pinhole, weak):
    """The Jacobian's pixel and vertex lists built on the device (kernels/compact.cl) equal the
    NumPy ones: the face pixels of the mask in raster order (flatnonzero), their count, the
    sorted vertices of their triangles and each one's row, for random masks (a chunk boundary
    crossed mid-run, an empty mask, no mask); the used-pixel mask and count of the result agree."""
    r = pinhole if kind == "pinhole" else weak
    p = make_params(r, "turned_side_light")
    tri = r.render(p).tri_id
    rng = np.random.default_rng(11)
    tris = r.model.triangles
    for mask in (rng.random((H, W)) < 0.6, np.zeros((H, W), bool), None, rng.random((H, W)) < 0.03):
        sel = (tri >= 0) if mask is None else (tri >= 0) & mask
        r._list_pixels(mask, H * W, True)
        n = int(r._download("npix", (1,), np.int32)[0])
        want_pix = np.flatnonzero(sel)
        assert n == want_pix.size
        assert np.array_equal(r._download("pix", (n,), np.int32), want_pix)
        want_rows = np.unique(tris[tri.ravel()[want_pix]])
        nv = int(r._download("nrows", (1,), np.int32)[0])
        assert nv == want_rows.size
        assert np.array_equal(r._download("drows", (nv,), np.int32), want_rows)
        vrow = r._download("vrow", (r.model.mean.shape[0],), np.int32)
        assert np.array_equal(vrow[want_rows], np.arange(nv))
        ne = r.jacobian(p, None, mask, columns=np.arange(7))
        assert np.array_equal(ne.used, sel) and ne.rows == r.model.channels * want_pix.size
