"""The PDM's fit to a scan's surface (facepipe.pdm.reregister) on cases with a known answer."""

from __future__ import annotations

import numpy as np

from facepipe.geom.frames import head_pose_rotation
from facepipe.pdm.iterate import fit_to_shape
from facepipe.pdm.pca import fit_pca
from facepipe.pdm.reregister import FitScan, SurfaceFitParams, fit_to_surface
from facepipe.register.registration import Params, ScanSide
from tests.helpers import PROTO, ict, proto_shape  # noqa: F401  (ict: a module-scoped fixture)

LANDMARKS = ("36", "39", "42", "45", "30", "31", "35", "33", "48", "54", "51", "57", "8")


def _model_and_target(ict):
    """A PCA of 8 ICT faces (random identity and expression) in the prototype's topology, and a
    target in its span (0.8 x one member's coefficients), posed (rotation ~10 deg, mm shift)."""
    rng = np.random.default_rng(3)
    n_id, n_ex = ict.identity_modes.shape[0], ict.expression_deltas.shape[0]
    train = []
    for _ in range(8):
        ident = rng.normal(size=n_id) * 0.8
        expr = np.clip(rng.normal(size=n_ex) * 0.3, 0, 1)
        train.append(proto_shape(ict, ident, expr))
    flat = np.array(train).reshape(8, -1)
    model = fit_pca(flat, 1.0)
    b = 0.8 * model.project(flat[2])
    local = model.reconstruct(b).reshape(-1, 3)
    R = head_pose_rotation(0.1, -0.15, 0.05)
    target = local @ R.T + [4.0, -3.0, 20.0]
    return model, target


def _landmarks(target):
    lm68 = PROTO["landmarks68"]
    idx = np.array([int(lm68[int(n)]) for n in LANDMARKS])
    return idx, target[idx]


def test_surface_fit_recovers_a_posed_model_shape(ict):
    model, target = _model_and_target(ict)
    faces = PROTO["faces"].astype(np.int64)
    scan = FitScan(ScanSide(target, faces, Params()), 2000)
    li, lp = _landmarks(target)
    # start: the model's mean, 6 deg and ~4 mm off the target's pose
    mean = model.mean.reshape(-1, 3)
    R0 = head_pose_rotation(0.1 + 0.06, -0.15, 0.05 - 0.04)
    x_init = mean @ R0.T + [6.0, -1.0, 21.0]
    N = len(mean)
    err0 = np.linalg.norm(x_init - target, axis=1).mean()
    fit = fit_to_surface(model, scan, faces, li, lp, x_init, np.ones(N, bool), SurfaceFitParams(prior=0.0))
    err = np.linalg.norm(fit - target, axis=1).mean()
    assert err0 > 3.0
    assert err < 0.3, (err0, err)


def test_surface_fit_is_not_misled_by_a_slid_registration(ict):
    """The start is the target itself, its vertices slid 3 mm along the surface (a registration's
    tangential drift): a fit to those placements keeps the slide, the fit to the surface with the
    landmarks does not."""
    model, target = _model_and_target(ict)
    faces = PROTO["faces"].astype(np.int64)
    side = ScanSide(target, faces, Params())
    scan = FitScan(side, 2000)
    li, lp = _landmarks(target)
    # slide: a smooth tangential field (3 mm along the face's vertical), snapped back onto the surface
    up = target - target.mean(0)
    u = np.linalg.svd(up, full_matrices=False)[2][1]
    from facepipe.geom.surface import on_surface
    moved = target + 3.0 * u
    _, tri, bary = side.query.query(moved)
    slid = on_surface(side.V, side.F, tri, bary)
    N = len(target)
    obs = np.ones(N, bool)
    m_shape, _, _, _ = fit_to_shape(model, slid, obs)
    e_shape = np.linalg.norm(m_shape - target, axis=1).mean()
    fit = fit_to_surface(model, scan, faces, li, lp, slid, obs, SurfaceFitParams(prior=0.0))
    e_surf = np.linalg.norm(fit - target, axis=1).mean()
    assert e_shape > 1.0
    assert e_surf < 0.4 * e_shape, (e_shape, e_surf)
