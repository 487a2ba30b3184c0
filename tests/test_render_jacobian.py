"""Analytic Jacobian (OpenCL) vs central differences, device reductions, Gauss-Newton recovery.

The finite differences run through the float64 NumPy reference renderer, which agrees
with the OpenCL renderer to ~3e-6 relative (test_render_shade.py): float32 renders would
need steps ~1e3 larger to rise above their rounding noise, and then the kinks of the
piecewise-linear interpolation dominate the difference. The comparison is per Jacobian
column, relative L2 error over interior pixels (fd.interior_mask) whose triangle and shadow
flag do not change within the step (those pixels are non-differentiable, as the spec says).
"""

import numpy as np
import pytest
from scipy.ndimage import binary_erosion

from facepipe.fit import gauss_newton_step
from facepipe.render import Camera, Params, Renderer, face_model_from_ict
from facepipe.render import reference as ref
from facepipe.render.fd import default_steps, fd_jacobian, interior_mask

SIZE = 96


@pytest.fixture(scope="module")
def model():
    return face_model_from_ict(n_shape=8, max_triangles=3000, n_texture=2)


@pytest.fixture(scope="module")
def pinhole(model):
    return Renderer(model, Camera.pinhole_fov(SIZE, SIZE, 20.0))


@pytest.fixture(scope="module")
def weak(model):
    cam = Camera.pinhole_fov(SIZE, SIZE, 20.0)
    return Renderer(model, Camera.weak(SIZE, SIZE, cam.fx / 600.0))


CONFIGS = {
    # pose rotation (rad), light (az, el, ambient, diffuse, specular, shininess, balance), shape, texture
    "frontal": ([0.0, 0.0, 0.0], [0.4, 0.3, 0.35, 0.65, 0.15, 12.0, 0.1], 0.0, [0.0, 0.0]),
    "turned_side_light": ([0.1, 0.35, 0.05], [0.9, 0.2, 0.2, 0.8, 0.3, 20.0, -0.2], 0.6, [0.5, -0.3]),
    "below_shape": ([-0.15, -0.2, -0.1], [-0.5, -0.4, 0.3, 0.6, 0.2, 8.0, 0.05], -0.8, [-0.4, 0.6]),
}


def make_params(renderer, config):
    rot, light, shape, tex = CONFIGS[config]
    p = Params.default(renderer.camera, 8, 2)
    p.pose[:3] = rot
    p.pose[3:6] += [3.0, -4.0, 20.0]
    p.light[:] = light
    p.shape[:] = shape * np.cos(np.arange(8))
    p.texture[:] = tex
    return p


def check_against_fd(renderer, params):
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
        a, f = J[..., i][m], fd[..., i][m]
        scale = np.linalg.norm(f)
        if scale < 1e-9:   # parameter without effect (tz in weak perspective): analytic must be 0 too
            errors[name] = np.linalg.norm(a)
        else:
            errors[name] = np.linalg.norm(a - f) / scale
    bad = {k: v for k, v in errors.items() if not v < 1e-3}
    assert not bad, f"Jacobian columns disagree with central differences: {bad}"
    return errors


@pytest.mark.parametrize("config", sorted(CONFIGS))
def test_jacobian_matches_fd_pinhole(pinhole, config):
    check_against_fd(pinhole, make_params(pinhole, config))


def test_jacobian_matches_fd_weak(weak):
    p = make_params(weak, "turned_side_light")
    p.pose[6] = weak.camera.fx
    errors = check_against_fd(weak, p)
    assert errors["tz"] < 1e-9  # depth does not move a weak-perspective image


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
    """Params with K < model.n_shape (here 0 and 3) use the first K modes: the columns they
    share with the full parameter set at equal values are the same (K = 0 used to fail)."""
    p = make_params(pinhole, "turned_side_light")
    for k in (0, 3):
        p.shape[k:] = 0.0
        part = pinhole.jacobian(Params(p.pose, p.light, p.shape[:k].copy(), p.texture), full=True)[2]
        full = pinhole.jacobian(p, full=True)[2]
        cols = list(range(14 + k)) + [22, 23]                      # pose, light, shape[:k], texture
        np.testing.assert_array_equal(part, full[..., cols])


def test_device_reductions_match_full_jacobian(pinhole):
    p = make_params(pinhole, "turned_side_light")
    target = pinhole.render(make_params(pinhole, "frontal")).image
    rng = np.random.default_rng(0)
    mask = rng.random((SIZE, SIZE)) < 0.7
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
