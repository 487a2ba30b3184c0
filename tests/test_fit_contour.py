"""Contour jaw landmarks (facepipe.fit.contour, landmark marching): at a strong yaw the far
side's jaw points lie on the rendered silhouette (the fixed jaw vertices do not), the near
side's and a frontal face's stay the fixed vertices, the landmark term's Jacobian is that of
the chosen vertices, and ``jaw_landmarks="fixed"`` keeps the old definition."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.ndimage import binary_erosion, distance_transform_edt

from facepipe import PROJECT_ROOT
from facepipe.errors import InputError
from facepipe.fit import FitConfig, fit_model_from_ict
from facepipe.fit.contour import MARCH
from facepipe.fit.objective import Objective
from facepipe.render import Camera, Params, Renderer, procedural_texture

ICT = PROJECT_ROOT / "data" / "ict-face" / "ict_face_lite.npz"
SIZE = 256
CAM = Camera(SIZE, SIZE, 614.4, 614.4, SIZE / 2, SIZE / 2)
LEFT = [k for k in MARCH if k < 8]        # iBUG 0-6 (the subject's right: model x < 0)
RIGHT = [k for k in MARCH if k > 8]       # iBUG 10-16


@pytest.fixture(scope="module")
def fm():
    return fit_model_from_ict(ICT, texture=procedural_texture(64, 3, 1), n_identity=4, max_triangles=6000)


def params(fm, yaw_deg, pitch_deg=0.0):
    p = Params.default(CAM, fm.render.n_shape, fm.render.n_texture)
    p.pose[:] = [np.radians(pitch_deg), np.radians(yaw_deg), 0.03, 4.0, -3.0, 600.0, CAM.fx]
    p.shape[:] = [0.8, -0.6, 0.4, -0.3]
    return p


def projected(fm, p, jaw):
    obj = Objective(None, [], ("R", "G", "B"), CAM, fm, np.zeros((68, 2)), np.arange(68), jaw=jaw)
    return obj.landmark_residual(p)[0]                     # (68,2) renderer px


def silhouette_distance(fm, p, q):
    """Distance (px) of points q (n,2) renderer px to the rendered silhouette's edge pixels."""
    m = Renderer(fm.render, CAM).render(p).mask
    edge = m & ~binary_erosion(m)
    dist = distance_transform_edt(~edge)
    ij = np.clip(np.floor(q[:, ::-1]).astype(int), 0, SIZE - 1)
    return dist[ij[:, 0], ij[:, 1]]


@pytest.mark.parametrize("yaw,far", [(40.0, LEFT), (-40.0, RIGHT), (30.0, LEFT)])
def test_far_side_jaw_points_lie_on_the_silhouette(fm, yaw, far):
    p = params(fm, yaw, pitch_deg=5.0)
    march, fixed = projected(fm, p, "contour"), projected(fm, p, "fixed")
    d = silhouette_distance(fm, p, march[far])
    # within a pixel or two (edge pixels of the mask; the point's pixel by floor)
    assert d.mean() <= 1.0 and d.max() <= 3.0, d
    # the fixed vertices of the far side are hidden behind the cheek, well inside the outline
    assert silhouette_distance(fm, p, fixed[far]).mean() > 4.0
    ear = far[:3] if far[0] == 0 else far[-3:]              # the three points nearest the ear move most
    assert np.linalg.norm(march[ear] - fixed[ear], axis=1).min() > 5.0


@pytest.mark.parametrize("yaw,near", [(30.0, RIGHT), (-30.0, LEFT)])
def test_near_side_keeps_the_fixed_vertices(fm, yaw, near):
    p = params(fm, yaw)
    march, fixed = projected(fm, p, "contour"), projected(fm, p, "fixed")
    assert np.abs(march[near] - fixed[near]).max() < 1e-9
    assert np.abs(march[17:] - fixed[17:]).max() < 1e-9        # inner points never march


def test_frontal_contour_is_the_fixed_vertices(fm):
    p = params(fm, 0.0)
    march, fixed = projected(fm, p, "contour"), projected(fm, p, "fixed")
    assert np.linalg.norm(march - fixed, axis=1).max() < 1.0


def test_landmark_jacobian_is_the_chosen_vertices(fm):
    """The analytic landmark Jacobian with marched jaw points equals central differences
    (steps small enough to keep each line's choice)."""
    p = params(fm, 35.0)
    obs = projected(fm, p, "contour")[:17] + 1.5
    obj = Objective(None, [], ("R", "G", "B"), CAM, fm, obs, np.arange(17), jaw="contour")
    res, J = obj.landmark_residual(p, with_jacobian=True)
    x = p.to_vector()
    for i in [0, 1, 2, 3, 5, 14, 15]:
        h = 1e-6 * max(1.0, abs(x[i]))
        xp, xm = x.copy(), x.copy()
        xp[i] += h
        xm[i] -= h
        num = (obj.landmark_residual(p.from_vector(xp))[0] - obj.landmark_residual(p.from_vector(xm))[0]) / (2 * h)
        assert np.allclose(J[..., i], num, atol=1e-3 * max(1.0, np.abs(num).max())), i


def test_jaw_landmarks_config_is_checked():
    with pytest.raises(InputError):
        FitConfig(jaw_landmarks="outline")
