"""Procrustes, PCA and the iterated PDM on small cases with known answers (issue 10)."""

from __future__ import annotations

import numpy as np
import pytest

from facepipe.errors import InputError
from facepipe.geom.frames import head_pose_rotation
from facepipe.geom.topology import graph_laplacian
from facepipe.pdm.iterate import (PDMParams, Scan, extend_residual, fit_to_shape, iterate_pdm,
                                  leave_out_models, placement_trusted)
from facepipe.pdm.pca import fit_pca, generalisation, n_modes_for_fraction, principal_angles, specificity
from facepipe.pdm.procrustes import fit_similarity, generalized_procrustes, robust_similarity
from tests.helpers import PROTO, ict, proto_shape  # noqa: F401  (ict: a module-scoped fixture)


def random_rotation(rng):
    return head_pose_rotation(*rng.uniform(-0.4, 0.4, 3))


# ---------------------------------------------------------------- Procrustes


def test_similarity_recovers_known_transform():
    rng = np.random.default_rng(1)
    src = rng.normal(size=(50, 3)) * 30
    R = random_rotation(rng)
    dst = 1.3 * src @ R.T + [5, -2, 700]
    T = fit_similarity(src, dst, scale=True)
    assert T.s == pytest.approx(1.3) and np.allclose(T.R, R) and np.allclose(T.apply(src), dst)
    rigid = fit_similarity(src, src @ R.T + 3.0)
    assert rigid.s == 1.0 and np.allclose(rigid.R, R)


def test_similarity_weights_ignore_outliers_and_bad_input():
    rng = np.random.default_rng(2)
    src = rng.normal(size=(40, 3)) * 20
    dst = src + [1.0, 2.0, 3.0]
    dst[:5] += 100.0
    w = np.ones(40)
    w[:5] = 0
    assert np.allclose(fit_similarity(src, dst, w).t, [1, 2, 3])
    T, wr = robust_similarity(src, dst)
    assert np.allclose(T.t, [1, 2, 3], atol=1e-6) and (wr[:5] == 0).all()
    with pytest.raises(InputError, match="at least 3"):
        fit_similarity(src, dst, np.r_[np.ones(2), np.zeros(38)])


def test_gpa_removes_pose_but_keeps_scale(ict):
    """Rigid GPA of posed copies of 3 shapes gives back the shapes (up to one common motion),
    and keeps a scaled face's size; with scale=True the size difference is removed."""
    rng = np.random.default_rng(3)
    base = [proto_shape(ict, rng.standard_normal(10)) for _ in range(3)]
    posed = np.array([b @ random_rotation(rng).T + rng.normal(0, 50, 3) for b in base])
    r = generalized_procrustes(posed)
    for k in range(3):
        T = fit_similarity(base[k], r.aligned[k])
        assert np.abs(T.apply(base[k]) - r.aligned[k]).max() < 1e-6
    # the pose (up to 50 mm, 23 degrees) is gone: aligned shapes differ at most as the unposed ones
    d_true = np.sqrt(((base[0] - base[1]) ** 2).sum(1).mean())
    d_al = np.sqrt(((r.aligned[0] - r.aligned[1]) ** 2).sum(1).mean())
    d_posed = np.sqrt(((posed[0] - posed[1]) ** 2).sum(1).mean())
    assert 0.5 * d_true < d_al <= d_true + 1e-9 < d_posed / 3
    big = np.array([base[0], 1.1 * base[0] @ random_rotation(rng).T])
    kept = generalized_procrustes(big)
    size = [np.sqrt(((a - a.mean(0)) ** 2).sum()) for a in kept.aligned]
    assert size[1] / size[0] == pytest.approx(1.1, rel=1e-6)
    removed = generalized_procrustes(big, scale=True)
    assert np.abs(removed.aligned[0] - removed.aligned[1]).max() < 1e-6


def test_gpa_bad_input():
    with pytest.raises(InputError, match="non-finite"):
        generalized_procrustes(np.full((3, 10, 3), np.nan))
    with pytest.raises(InputError, match=r"\(S,N,3\)"):
        generalized_procrustes(np.zeros((3, 10)))


# ---------------------------------------------------------------- PCA


def test_pca_on_known_subspace():
    """Data on a known 3-D subspace with known variances: PCA finds them exactly."""
    rng = np.random.default_rng(4)
    D, S = 60, 200
    Q, _ = np.linalg.qr(rng.normal(size=(D, 3)))
    sd = np.array([5.0, 2.0, 0.5])
    b = rng.standard_normal((S, 3))
    b = (b - b.mean(0)) @ np.linalg.inv(np.linalg.cholesky(np.cov(b.T))).T * sd   # exact sample variances
    X = 7.0 + b @ Q.T
    m = fit_pca(X)
    assert m.n_modes == 3
    assert np.allclose(m.variance, sd ** 2, rtol=1e-8)
    assert np.allclose(m.basis.T @ m.basis, np.eye(3), atol=1e-10)
    assert np.degrees(principal_angles(m.basis, Q)).max() < 1e-5
    assert np.allclose(m.reconstruct(m.project(X)), X)
    assert m.cumulative_fraction()[-1] == pytest.approx(1.0)
    assert n_modes_for_fraction(m.variance, m.total_variance, 0.8) == 1     # 25/29.25 = 0.855
    assert n_modes_for_fraction(m.variance, m.total_variance, 0.95) == 2
    assert fit_pca(X, 0.95).n_modes == 2


def test_pca_weighted_fit_and_prior():
    rng = np.random.default_rng(5)
    Q, _ = np.linalg.qr(rng.normal(size=(30, 2)))
    X = rng.normal(size=(20, 2)) * [4, 1] @ Q.T
    m = fit_pca(X)
    b_true = np.array([3.0, -1.0])
    x = m.reconstruct(b_true)
    w = np.ones(30)
    w[::2] = 0
    x_bad = x.copy()
    x_bad[::2] = np.nan                     # unobserved coordinates may hold anything
    assert np.allclose(m.fit(x_bad, w), b_true)
    shrunk = m.fit(x, prior=1e3)
    assert np.linalg.norm(shrunk) < np.linalg.norm(b_true)


def test_pca_bad_input():
    with pytest.raises(InputError, match="at least 2"):
        fit_pca(np.zeros((1, 5)))
    with pytest.raises(InputError, match="non-finite"):
        fit_pca(np.array([[0.0, np.nan], [1.0, 2.0]]))


def test_generalisation_specificity_on_known_model():
    """Samples of a 2-mode model: with 2 modes the LOO error is ~0, with 0 modes it is the
    spread; specificity of the exact model is small relative to the data's spread."""
    rng = np.random.default_rng(6)
    Q, _ = np.linalg.qr(rng.normal(size=(30, 2)))
    X = rng.normal(size=(12, 2)) * [4, 2] @ Q.T
    g = generalisation(X, ks=[0, 1, 2], n_points=10)
    assert g[2] < 1e-9 < g[1] < g[0]
    m = fit_pca(X)
    s = specificity(m, X, [2], n_samples=50, n_points=10)
    assert 0 < s[2] < g[0] * 1.5


# ---------------------------------------------------------------- iterated PDM


def test_harmonic_fill_is_smooth_and_exact_on_known():
    faces = PROTO["faces"]
    n = len(PROTO["vertices"])
    lap = graph_laplacian(faces, n)
    known = np.ones(n, bool)
    known[::3] = False
    const = np.tile([1.0, -2.0, 0.5], (n, 1))
    assert np.allclose(extend_residual(lap, np.where(known[:, None], const, 99.0), known), const)


def test_iterated_pdm_fills_missing_vertices(ict):
    """Shapes on ICT scans: the registered shapes are exact where observed, a hidden patch
    (the left cheek) is displaced by 6 mm. The PDM fills the patch from the model far
    better than the displaced placement, and converges."""
    rng = np.random.default_rng(7)
    S = 10
    P = PROTO["vertices"]
    hidden = (P[:, 0] > 35) & (P[:, 1] < 0)
    shapes, obs, scans, truth = [], [], [], []
    ict_faces = ict.faces[ict.narrow_face[ict.faces].all(1)]
    for s in range(S):
        ident = rng.standard_normal(6) * 1.5
        v = ict.shape(ident)
        R, t = random_rotation(rng), rng.normal(0, 20, 3)
        x = proto_shape(ict, ident) @ R.T + t
        truth.append(x)
        reg = x.copy()
        o = np.ones(len(P), bool)
        if s >= 5:                                  # half the scans see no left cheek
            reg[hidden] += 6.0
            o = ~hidden
        shapes.append(reg)
        obs.append(o)
        scans.append(Scan(v @ R.T + t, ict_faces))
    shapes, obs = np.array(shapes), np.array(obs)
    r = iterate_pdm(shapes, obs, np.arange(S, dtype=float), scans, PROTO["faces"],
                    PDMParams(subset_fraction=0.5, variance_fraction=0.999, model_weight=0.0, max_iterations=4,
                              tol_mm=0.01))
    err_before = np.linalg.norm(shapes[5:, hidden] - np.array(truth)[5:, hidden], axis=2).mean()
    err_after = np.linalg.norm(r.shapes[5:, hidden] - np.array(truth)[5:, hidden], axis=2).mean()
    assert err_before > 10 and err_after < 2.0, (err_before, err_after)
    # (the prototype's border ring lies on the scan's rim: not trusted at step 0, filled, and
    # it stays filled: trust is decided once, from the registration's placement)
    assert not r.observed[5:, hidden].any() and r.observed[:5].mean() > 0.8
    assert r.changes[-1] < r.changes[0]
    assert r.accepted.all() and list(r.subset) == [0, 1, 2, 3, 4]


def test_leave_out_models_exclude_the_member_and_cap_the_pca_count():
    rng = np.random.default_rng(3)
    flat = rng.normal(size=(9, 12)) + np.arange(12)
    exact = leave_out_models(flat, PDMParams(leave_out_folds=64))   # 9 members <= 64: leave-one-out
    assert sorted(exact) == list(range(9)) and len({id(m) for m in exact.values()}) == 9
    for j, m in exact.items():
        assert m.n_samples == 8
        np.testing.assert_allclose(m.mean, np.delete(flat, j, 0).mean(0))
    folds = leave_out_models(flat, PDMParams(leave_out_folds=4))    # 9 members, 4 folds: j mod 4
    assert sorted(folds) == list(range(9)) and len({id(m) for m in folds.values()}) == 4
    for j, m in folds.items():
        fold = np.arange(j % 4, 9, 4)
        assert folds[int(fold[0])] is m and m.n_samples == 9 - len(fold)
        np.testing.assert_allclose(m.mean, np.delete(flat, fold, 0).mean(0))
    assert leave_out_models(flat, PDMParams(leave_one_out=False)) == {}


def test_iterated_pdm_bad_input():
    faces = PROTO["faces"]
    n = len(PROTO["vertices"])
    x = np.repeat(PROTO["vertices"][None], 2, 0)
    scan = Scan(PROTO["vertices"], faces)
    with pytest.raises(InputError, match="at least 3"):
        iterate_pdm(x, np.ones((2, n), bool), np.zeros(2), [scan, scan], faces)
    x3 = np.repeat(PROTO["vertices"][None], 3, 0)
    x3[1, 5] = np.nan
    with pytest.raises(InputError, match="non-finite"):
        iterate_pdm(x3, np.ones((3, n), bool), np.zeros(3), [scan] * 3, faces)
    with pytest.raises(InputError, match="leave_out_folds"):
        iterate_pdm(np.repeat(PROTO["vertices"][None], 3, 0), np.ones((3, n), bool), np.zeros(3), [scan] * 3,
                    faces, PDMParams(leave_out_folds=1))


def _cut_scan(ict, ident, keep):
    """An ICT face (narrow face) cut to the triangles whose vertices satisfy keep(vertices)."""
    v = ict.shape(ident)
    f = ict.faces[ict.narrow_face[ict.faces].all(1)]
    f = f[keep(v)[f].all(1)]
    return v, f


def test_placement_trusted_rejects_the_dragged_rim_and_squeezed_triangles(ict):
    """The prototype registered onto a scan without its lower face: the vertices below the cut
    pile up on the scan's rim (closest points) and are rejected; the rest are trusted."""
    P = PROTO["vertices"]
    v, f = _cut_scan(ict, None, lambda x: x[:, 1] > -30)
    scan = Scan(v, f)
    c, _, _ = scan.closest(P)
    below = P[:, 1] < -40
    ok = placement_trusted(c, scan, PROTO["faces"], None, 1.0, 0.0)
    assert not ok[below].any() and ok[P[:, 1] > -20].mean() > 0.8      # (the eye openings are rims too)
    # the squeezed-triangle test alone (no rim test) catches them as well: they collapse onto the rim
    from facepipe.pdm.iterate import _vertex_area
    ok_area = placement_trusted(c, scan, PROTO["faces"], _vertex_area(P, PROTO["faces"]), -1.0, 0.3)
    assert (~ok_area[below]).mean() > 0.8 and ok_area[(P[:, 1] > -20) & (PROTO["kind"] == 0)].mean() > 0.9


def test_robust_fit_ignores_slid_vertices(ict):
    """A model shape with 5 % of its vertices slid 15 mm: the robust fit gives them no weight
    and recovers b; the plain fit is pulled off."""
    rng = np.random.default_rng(12)
    shapes = np.array([proto_shape(ict, rng.standard_normal(6)) for _ in range(12)])
    model = fit_pca(shapes.reshape(12, -1))
    b_true = model.project(shapes[3].reshape(-1))
    x = shapes[3].copy()
    bad = rng.choice(len(x), len(x) // 20, replace=False)
    x[bad] += [15.0, 0.0, 0.0]
    obs = np.ones(len(x), bool)
    m_r, b_r, _, w = fit_to_shape(model, x, obs, robust=4.0, rounds=5)
    m_p, b_p, _, _ = fit_to_shape(model, x, obs, robust=0.0, rounds=5)
    assert (w[bad] == 0).all() and (w > 0).mean() > 0.9
    err_r = np.linalg.norm(m_r - shapes[3], axis=1).mean()
    err_p = np.linalg.norm(m_p - shapes[3], axis=1).mean()
    assert err_r < 0.1 < err_p, (err_r, err_p)


def test_iterated_pdm_fills_the_dragged_region_from_the_prototype_and_the_model(ict):
    """Ten people; half the scans lack the lower face and their registration dragged those
    vertices onto the scan's rim without flagging them. With the prototype as reference the
    PDM distrusts them and fills them (prototype, then the model of the scans that see the
    region): far closer to the truth than the dragged placement."""
    rng = np.random.default_rng(13)
    P = PROTO["vertices"]
    S = 10
    low = P[:, 1] < -40
    shapes, obs, scans, truth = [], [], [], []
    for s in range(S):
        ident = rng.standard_normal(6)
        x = proto_shape(ict, ident)
        cut = s % 2 == 1
        v, f = _cut_scan(ict, ident, (lambda y: y[:, 1] > -30) if cut else (lambda y: np.ones(len(y), bool)))
        scan = Scan(v, f)
        reg = scan.closest(x)[0] if cut else x.copy()
        shapes.append(reg)
        obs.append(np.ones(len(P), bool))               # the registration flagged nothing
        scans.append(scan)
        truth.append(x)
    shapes, obs, truth = np.array(shapes), np.array(obs), np.array(truth)
    params = PDMParams(subset_fraction=0.5, variance_fraction=0.999, model_weight=1.0, max_iterations=3, tol_mm=0.01)
    r = iterate_pdm(shapes, obs, np.arange(S, dtype=float), scans, PROTO["faces"], params, reference=P)
    odd = np.arange(1, S, 2)
    before = np.linalg.norm(shapes[odd][:, low] - truth[odd][:, low], axis=2).mean()
    after = np.linalg.norm(r.shapes[odd][:, low] - truth[odd][:, low], axis=2).mean()
    assert before > 8 and after < 0.4 * before, (before, after)
    assert not r.observed[odd][:, low].any()
    # where every registration was exact, the pull towards the (leave-one-out) model costs
    # some exactness: measured 0.72 mm mean here; on the sample's real registrations the
    # same iterations lower the error (bench: model_pdm_iterations)
    seen = P[:, 1] > -20
    assert np.linalg.norm(r.shapes[:, seen] - truth[:, seen], axis=2).mean() < 1.0


def _slid_registrations(ict, rng, S, amplitude, n_expr=3):
    """S ICT faces (6 identity dims, ``n_expr`` random expression blendshapes) with their true prototype-topology
    shapes and a registration of each that slid every vertex along the surface by a smooth
    random field (``amplitude`` mm), snapped back onto the scan: (scans, registered, truth)."""
    P = PROTO["vertices"]
    f = ict.faces[ict.narrow_face[ict.faces].all(1)]
    scans, reg, truth = [], [], []
    for s in range(S):
        ident = rng.standard_normal(6)
        expr = np.zeros(ict.expression_deltas.shape[0])
        expr[rng.choice(len(expr), n_expr, replace=False)] = rng.uniform(0, 0.8, n_expr)
        v = ict.shape(ident, expr)
        x = proto_shape(ict, ident, expr)
        k, ph = rng.normal(0, 1 / 40, (3, 3)), rng.uniform(0, 2 * np.pi, 3)
        scan = Scan(v, f)
        slid = scan.closest(x + amplitude * np.sin(P @ k + ph))[0]
        scans.append(scan), reg.append(slid), truth.append(x)
    return scans, np.array(reg), np.array(truth)


def test_iterations_do_not_increase_the_correspondence_error(ict):
    """Known correspondence: every registration slid its vertices smoothly along the surface
    (~1.5 mm) and half of them also lost a patch (flagged). The iterations end well below
    step 0's error against the truth and do not drift back up (every iteration from the
    third on within 0.03 mm of the best), and converge with shrinking changes. (The earlier
    form, the previous iteration pulled half-way to the model, drifted here 1.49 -> 2.31 mm
    over 8 iterations without converging; this one ends at 1.40.)"""
    rng = np.random.default_rng(21)
    P = PROTO["vertices"]
    S = 10
    scans, reg, truth = _slid_registrations(ict, rng, S, 1.5)
    obs = np.ones((S, len(P)), bool)
    patch = (P[:, 0] > 30) & (P[:, 1] < -10)
    obs[1::2] &= ~patch
    reg[1::2][:, patch] += 5.0                         # where the registration put the flagged patch
    errors = []

    def keep(it, shapes, observed):
        errors.append(float(np.linalg.norm(shapes - truth, axis=2)[:, PROTO["kind"] == 0].mean()))

    params = PDMParams(subset_fraction=0.5, variance_fraction=0.98, max_iterations=10, tol_mm=0.05, robust=4.0)
    r = iterate_pdm(reg, obs, np.arange(S, dtype=float), scans, PROTO["faces"], params, on_iteration=keep,
                    reference=P)
    assert len(errors) == len(r.changes) + 1 >= 4
    assert errors[-1] < errors[0] - 0.05, errors
    assert all(e <= min(errors) + 0.03 for e in errors[3:]), errors
    assert r.converged and r.changes[-1] < 0.1 * max(r.changes), r.changes
    # the patch the registration lost is filled far better than it was placed
    e_patch = np.linalg.norm(r.shapes[1::2][:, patch] - truth[1::2][:, patch], axis=2).mean()
    assert e_patch < 0.5 * np.linalg.norm(reg[1::2][:, patch] - truth[1::2][:, patch], axis=2).mean()


def test_confidence_weights_the_registration_against_the_model(ict):
    """A patch of one scan slid 6 mm along the surface, unflagged: with the registration's
    confidence 1 there it stays near the slid place; with confidence 0 it goes to the model
    (the other scans' correspondence), far closer to the truth; model_weight 0 with
    confidence 1 leaves every trusted placement exactly where the registration put it."""
    rng = np.random.default_rng(5)
    P = PROTO["vertices"]
    S = 8
    scans, reg, truth = _slid_registrations(ict, rng, S, 0.0, n_expr=0)
    patch = (np.linalg.norm(P - P[PROTO["landmarks68"][48]], axis=1) < 15) & (PROTO["kind"] == 0)
    reg[0, patch] = scans[0].closest(truth[0, patch] + [6.0, 0.0, 0.0])[0]
    obs = np.ones((S, len(P)), bool)
    params = PDMParams(subset_fraction=1.0, variance_fraction=0.999, max_iterations=3, tol_mm=0.0)
    conf = np.ones((S, len(P)))
    r1 = iterate_pdm(reg, obs, np.arange(S, dtype=float), scans, PROTO["faces"], params, reference=P,
                     confidence=conf)
    conf[0, patch] = 0.0
    r0 = iterate_pdm(reg, obs, np.arange(S, dtype=float), scans, PROTO["faces"], params, reference=P,
                     confidence=conf)
    e1 = np.linalg.norm(r1.shapes[0, patch] - truth[0, patch], axis=1).mean()
    e0 = np.linalg.norm(r0.shapes[0, patch] - truth[0, patch], axis=1).mean()
    assert e0 < 0.5 * e1 and e1 > 2.0, (e0, e1)
    r = iterate_pdm(reg, obs, np.arange(S, dtype=float), scans, PROTO["faces"],
                    PDMParams(subset_fraction=1.0, model_weight=0.0, max_iterations=3), reference=P)
    np.testing.assert_allclose(r.shapes[r.observed], reg[r.observed], atol=1e-6)
    with pytest.raises(InputError, match="confidence"):
        iterate_pdm(reg, obs, np.arange(S, dtype=float), scans, PROTO["faces"], params, reference=P,
                    confidence=conf[:, :10])
