"""The fit (facepipe.fit, issue 11): recovery on small synthetic images from perturbed
starts and from 5 landmarks, numeric vs analytic agreement, crops reported in the original
image's pixels, the output files, and bad inputs (tiny/greyscale/unreadable images, wrong
point counts, landmarks outside the image, divergence)."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest
from scipy import ndimage

from facepipe import PROJECT_ROOT
from facepipe.errors import InputError
from facepipe.fit import FitConfig, fit_image, fit_model_from_ict
from facepipe.fit.fit import original_camera
from facepipe.fit.objective import Objective
from facepipe.render import Params, Renderer, procedural_texture

ICT = PROJECT_ROOT / "data" / "ict-face" / "ict_face_lite.npz"
CFG = FitConfig(size=128, levels=2, iterations=(6, 4, 4), max_sweeps=2)
SUBSET5 = [36, 45, 30, 48, 54]


@pytest.fixture(scope="module")
def fm():
    return fit_model_from_ict(ICT, texture=procedural_texture(128, 3, 2), n_identity=4, max_triangles=3000)


def truth_params(fm, cam, yaw=0.2, tx=5.0, ty=8.0, tz=600.0) -> Params:
    p = Params.default(cam, fm.render.n_shape, fm.render.n_texture)
    p.pose[:6] = [0.05, yaw, -0.04, tx, ty, tz]
    p.pose[6] = cam.fx
    p.light[:] = [0.5, 0.3, 0.4, 0.6, 0.15, 12.0, 0.05]
    p.shape[:] = [0.8, -0.6, 0.4, -0.3]
    p.texture[:] = [0.7, -0.5]
    return p


def synth(fm, width=128, height=128, seed=0, **kw):
    """(image (H,W,3), truth Params in the original camera, 68 landmarks 0-based dict)."""
    cam = original_camera(width, height, CFG.focal_factor)
    p = truth_params(fm, cam, **kw)
    out = Renderer(fm.render, cam).render(p)
    rng = np.random.default_rng(seed)
    bg = np.stack([ndimage.gaussian_filter(rng.standard_normal((height, width)), 6) for _ in range(3)], -1)
    bg = np.clip(0.45 + 2.0 * bg, 0, 1)
    img = np.clip(np.where(out.mask[..., None], out.image, bg) + rng.normal(0, 0.01, out.image.shape), 0, 1)
    obj = Objective(None, [], ("R", "G", "B"), cam, fm, np.zeros((68, 2)), np.arange(68))
    q = obj.landmark_residual(p)[0]
    return img.astype(np.float32), p, {str(k): q[k] - 0.5 for k in range(68)}


def rot_err_deg(a, b):
    from facepipe.render.geometry import euler

    R = euler(a.pose[:3])[0].T @ euler(b.pose[:3])[0]
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1))))


def landmark_err(res, pts):
    P = np.array([pts[str(k)] for k in range(68)])
    return float(np.linalg.norm(res.landmarks2d - 0.5 - P, axis=1).mean())


@pytest.mark.parametrize("dyaw,dtx,dty", [(np.radians(8), 10.0, -6.0), (np.radians(-8), -8.0, 8.0),
                                           (np.radians(18), 25.0, -20.0)])   # far: the global search
def test_recovers_pose_from_perturbed_start_without_landmarks(fm, dyaw, dtx, dty):
    img, truth, pts = synth(fm)
    start = Params(truth.pose.copy(), [0.0, 0.3, 0.4, 0.6, 0.1, 10.0, 0.0], np.zeros(4), np.zeros(2))
    start.pose[1] += dyaw
    start.pose[3] += dtx
    start.pose[4] += dty
    res = fit_image(img, fm, CFG, start=start)
    # at 128 px (1 px ~ 2 mm at 600 mm) ty trades against the pitch (the global search's start
    # ends 5.3 mm off in ty on the first case, < 1 px in the image): the image-space error is the sharp test
    assert landmark_err(res, pts) < 1.0
    assert rot_err_deg(res.params, truth) < 3.0
    assert np.abs(res.params.pose[3:5] - truth.pose[3:5]).max() < 6.0          # 3 px
    assert not res.flags


def test_five_landmarks_face_off_centre_in_a_larger_image(fm):
    """Crop around the face, resampled; everything reported in the original image's pixels."""
    img, truth, pts = synth(fm, width=480, height=360, yaw=-0.25, tx=-70.0, ty=25.0, tz=1500.0, seed=1)
    res = fit_image(img, fm, CFG, pts, SUBSET5)
    assert res.init.startswith("pose from 5 landmarks")
    assert res.crop.size == 128 and res.crop.side < 200           # a crop, not the whole image
    assert res.camera.width == 480 and res.camera.height == 360
    assert landmark_err(res, pts) < 2.0
    assert rot_err_deg(res.params, truth) < 3.0
    assert np.isclose(res.params.pose[6], res.camera.fx)         # focal in the original camera


def test_numeric_and_analytic_fits_agree(fm):
    img, truth, _ = synth(fm, seed=2)
    start = Params(truth.pose.copy(), truth.light.copy(), truth.shape.copy(), truth.texture.copy())
    start.pose[1] += np.radians(5)
    start.pose[3] += 5.0
    cfg = replace(CFG, levels=1, schedule=("pose", "light"), iterations=(10, 6), max_sweeps=1, light_search=False,
                  start_search=False, pose_rounds=0)
    a = fit_image(img, fm, cfg, start=start)
    n = fit_image(img, fm, replace(cfg, jacobian="numeric"), start=start)
    assert rot_err_deg(a.params, truth) < 1.0 and rot_err_deg(n.params, truth) < 2.0
    assert rot_err_deg(a.params, n.params) < 1.5
    assert np.abs(a.params.pose[3:5] - n.params.pose[3:5]).max() < 3.0      # 1.5 px at 128 px
    assert abs(a.cost - n.cost) < 0.1 * a.cost
    assert n.calls["render"] > 5 * a.calls["render"]              # numeric: two renders per column


def test_greyscale_image_fits_the_I_band(fm):
    img, truth, pts = synth(fm, seed=3)
    grey = img.mean(axis=2)
    res = fit_image(grey, fm, CFG, pts, SUBSET5)
    assert res.bands == ("I",)
    assert landmark_err(res, pts) < 2.0


def test_outputs_in_original_pixels(fm, tmp_path):
    from facepipe.fit.output import write_outputs
    from facepipe.io import read_exr, read_landmarks

    img, truth, pts = synth(fm, width=160, height=140, seed=4)
    res = fit_image(img, fm, replace(CFG, levels=1, max_sweeps=1), pts, SUBSET5)
    names = {"params": "params.json", "landmarks": "landmarks.pts", "overlay": "overlay.png",
             "render": "render.exr", "residual": "residual.exr", "cost_plot": "cost.png"}
    out = {k: tmp_path / v for k, v in names.items()}
    write_outputs(out, res, fm, img)
    d = json.loads(out["params"].read_text())
    lm = read_landmarks(out["landmarks"])                        # .pts: 1-based in the file
    P = np.array([lm[str(k)] for k in range(68)])
    assert np.allclose(np.array(d["landmarks2d"]) - 1, P, atol=1e-4)
    assert np.abs(P - np.array([pts[str(k)] for k in range(68)])).mean() < 2.0
    assert set(d["params"]) >= {"rx", "ry", "tz", "azimuth", "shininess", "shape0", "tex1"}
    assert d["camera"]["width"] == 160 and d["iterations"] > 0
    assert read_exr(out["render"])["R"].shape == (140, 160)
    assert all(p.stat().st_size > 0 for p in out.values())


def test_light_bounds_hold(fm):
    img, truth, pts = synth(fm, seed=5)
    res = fit_image(img, fm, replace(CFG, levels=1, max_sweeps=1), pts, SUBSET5)
    lt = res.params.light
    assert lt[5] >= 1.0 and (lt[2:5] >= 0).all()


def test_tiny_image_is_refused(fm):
    with pytest.raises(InputError, match="too small"):
        fit_image(np.zeros((20, 20, 3), np.float32), fm, CFG)


def test_landmarks_outside_the_image_are_refused(fm):
    img, _, pts = synth(fm, seed=6)
    pts = dict(pts)
    pts["30"] = np.array([500.0, 40.0])
    with pytest.raises(InputError, match="landmark 30 .* outside the 128x128 image"):
        fit_image(img, fm, CFG, pts, SUBSET5)


def test_missing_subset_points_are_refused(fm):
    img, _, pts = synth(fm, seed=6)
    few = {k: v for k, v in pts.items() if k in ("36", "45", "30")}
    with pytest.raises(InputError, match="lacks"):
        fit_image(img, fm, CFG, few, SUBSET5)


def test_no_face_where_the_landmarks_say(fm):
    img, _, pts = synth(fm, seed=6)
    flat = {k: np.array([64.0, 64.0]) + 1e-9 * int(k) for k in pts}
    with pytest.raises(InputError):
        fit_image(img, fm, CFG, flat, SUBSET5)


def test_divergence_is_caught_and_best_kept(fm, monkeypatch):
    """Renders turn NaN after a few calls: the fit ends, keeps its best parameters, is flagged."""
    img, truth, pts = synth(fm, seed=7)
    calls = {"n": 0}
    orig = Renderer.jacobian

    def poisoned(self, params, target=None, mask=None, full=False, columns=None):
        calls["n"] += 1
        ne = orig(self, params, target, mask, full, columns)
        if calls["n"] > 12:
            ne[0][:] = np.nan
            ne.rtr = float("nan")
        return ne

    monkeypatch.setattr(Renderer, "jacobian", poisoned)
    res = fit_image(img, fm, replace(CFG, light_search=False), pts, SUBSET5)
    assert res.flags and "non-finite" in res.flags[0]
    assert np.isfinite(res.params.to_vector()).all()
    assert rot_err_deg(res.params, truth) < 10.0


def test_stage_bad_files(fm, tmp_path):
    """Per-item errors name the file: unreadable image, a .pts with the wrong point count."""
    from facepipe.io import write_image, write_landmarks
    from facepipe.stages.fit import fit_one

    img, _, pts = synth(fm, seed=8)
    bad = tmp_path / "bad.png"
    bad.write_bytes(b"not an image")
    with pytest.raises(InputError) as e:
        fit_one(bad, None, ICT, None, {"landmark_subset": "none"}, {})
    assert "bad.png" in str(e.value)
    good = tmp_path / "good.png"
    write_image(good, img)
    five = tmp_path / "five.pts"
    write_landmarks(five, {str(i): pts[str(k)] for i, k in enumerate(SUBSET5)})
    with pytest.raises(InputError, match="68") as e:
        fit_one(good, five, ICT, None, {"landmark_subset": "all"}, {})
    assert "five.pts" in str(e.value)


def test_wrong_model_layout(tmp_path):
    from facepipe.fit import load_fit_model

    p = tmp_path / "m.npz"
    np.savez(p, mean=np.zeros((3, 3)))
    with pytest.raises(InputError, match="layout"):
        load_fit_model(p)


def test_read_only_target_stays_on_the_device(fm):
    """Renderer.jacobian skips re-uploading a read-only target passed again; a new or
    writable array is uploaded (the normal equations follow the target's values)."""
    img, truth, _ = synth(fm, seed=9)
    r = Renderer(fm.render, original_camera(128, 128, CFG.focal_factor))
    ro = img.copy()
    ro.flags.writeable = False
    a = r.jacobian(truth, ro)
    b = r.jacobian(truth, ro)                                   # cached upload
    assert np.array_equal(a[1], b[1]) and a.rtr == b.rtr
    w = img.copy()
    w += 0.1
    c = r.jacobian(truth, w)
    w -= 0.2                                                    # writable: changed in place, uploaded again
    d = r.jacobian(truth, w)
    assert c.rtr != d.rtr
    e = r.jacobian(truth, ro)
    assert np.allclose(e[1], a[1]) and np.isclose(e.rtr, a.rtr)


def test_both_fit_stage_files_share_their_parameters():
    """stages/fit.toml (synthetic photos) and fit_photos.toml (real photos) run the same fit."""
    from facepipe.config import load_stage

    a, b = (load_stage(PROJECT_ROOT / "stages" / f"{n}.toml") for n in ("fit", "fit_photos"))
    assert a.params == b.params and a.outputs == b.outputs and a.entry == b.entry


def test_jacobian_column_subset_matches_the_full_jacobian(fm):
    """Renderer.jacobian(columns=...) leaves out the shape/texture/light columns when none is
    asked for (the fit's pose, identity and light steps), and the pose columns when no pose or
    shape column is (light and texture steps: no geometric column in the kernel): the columns
    it computes equal the full ones bit for bit, the left-out ones are 0."""
    img, truth, _ = synth(fm, seed=10)
    r = Renderer(fm.render, original_camera(128, 128, CFG.focal_factor))
    full = r.jacobian(truth, img)
    K, L = truth.shape.size, truth.texture.size
    # (geometric columns alone are summed in the kernel, fused: checked below to rounding)
    for cols, kept in ((np.r_[0:7, 9, 14:14 + K], np.r_[0:14 + K]), (np.r_[0:7, 9], np.r_[0:14]),
                       (np.r_[7:14, 14 + K:14 + K + L], np.r_[7:14, 14 + K:14 + K + L]),
                       (np.array([9, 10, 11]), np.r_[7:14]), (np.r_[14 + K:14 + K + L], np.r_[14 + K:14 + K + L])):
        sub = r.jacobian(truth, img, columns=cols)
        keep = kept
        assert np.array_equal(sub[0][np.ix_(keep, keep)], full[0][np.ix_(keep, keep)])
        assert np.array_equal(sub[1][keep], full[1][keep]) and sub.rtr == full.rtr
        gone = np.setdiff1d(np.arange(full[1].size), keep)
        assert not sub[0][gone].any() and not sub[1][gone].any()
    # the pose alone, pose and shape, shape alone: the Gram matrix is summed inside the Jacobian
    # kernel (fused), in another order than the gram kernel's: equal to float32 rounding, the
    # other columns 0
    for cols, k7 in ((np.arange(7), np.arange(7)), (np.r_[0:7, 14:14 + K], np.r_[0:7, 14:14 + K]),
                     (np.r_[14:14 + K], np.r_[0:7, 14:14 + K])):
        sub = r.jacobian(truth, img, columns=cols)
        np.testing.assert_allclose(sub[0][np.ix_(k7, k7)], full[0][np.ix_(k7, k7)], rtol=1e-4,
                                   atol=1e-5 * np.abs(full[0][np.ix_(k7, k7)]).max())
        np.testing.assert_allclose(sub[1][k7], full[1][k7], rtol=1e-4, atol=1e-5 * np.abs(full[1][k7]).max())
        np.testing.assert_allclose(sub.rtr, full.rtr, rtol=1e-5)
        gone = np.setdiff1d(np.arange(full[1].size), k7)
        assert not sub[0][gone].any() and not sub[0][:, gone].any() and not sub[1][gone].any()
    a = r.jacobian(truth, img, full=True, columns=np.arange(7))
    b = r.jacobian(truth, img, full=True)
    assert np.array_equal(a[2][..., :7], b[2][..., :7]) and not a[2][..., 7:].any()
    c = r.jacobian(truth, img, full=True, columns=np.arange(7, 14))
    assert np.array_equal(c[2][..., 7:14], b[2][..., 7:14]) and not c[2][..., :7].any()
    assert np.array_equal(c.residual, b.residual) and not c[2][..., 14:].any()


def test_repeated_params_reuse_the_visibility_state(fm):
    """A render or Jacobian at the pose, light and shape of the call before reuses its raster
    and shadow passes (Renderer._forward_state): the results are bit-identical to a fresh
    renderer's, whatever the order, and a changed texture, light, shape or camera is seen."""
    img, truth, _ = synth(fm, seed=11)
    cam = original_camera(128, 128, CFG.focal_factor)
    r = Renderer(fm.render, cam)

    def fresh(p, kind, camera=cam):
        q = Renderer(fm.render, camera)
        return q.render(p) if kind == "render" else q.jacobian(p, img)

    def same(a, b):
        if isinstance(a, tuple):
            return np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1]) and a.rtr == b.rtr
        return all(np.array_equal(getattr(a, k), getattr(b, k)) for k in ("image", "mask", "tri_id", "depth", "lit"))

    other = Params(truth.pose, truth.light, truth.shape, truth.texture + 0.3)    # texture only
    lit = Params(truth.pose, truth.light + np.r_[0.1, 0, 0, 0, 0, 0, 0], truth.shape, truth.texture)
    shp = Params(truth.pose, truth.light, truth.shape + 0.2, truth.texture)
    for p, kind in ((truth, "render"), (truth, "jacobian"), (truth, "render"), (other, "render"),
                    (other, "jacobian"), (truth, "jacobian"), (truth, "render"), (lit, "render"),
                    (lit, "jacobian"), (shp, "jacobian"), (shp, "render")):
        before = r._forward_key
        got = r.render(p) if kind == "render" else r.jacobian(p, img)
        assert same(got, fresh(p, kind)), (kind, p.light, p.texture)
        if before is not None and before[0][1:4] == (p.pose.tobytes(), p.light.tobytes(), p.shape.tobytes()):
            assert r._forward_key[1] is before[1]                 # reused, not recomputed
    assert not same(r.render(truth), r.render(other))
    small = original_camera(96, 96, CFG.focal_factor)
    r.camera = small
    assert same(r.render(truth), fresh(truth, "render", small))


def test_five_landmarks_pose_fits_identity_with_its_prior(fm):
    """From 5 exact landmarks of a face that is not the mean, the landmark-only start fits
    the identity (with its prior) with the pose: the pose comes out closer than with the
    mean shape held, and the identity moves toward the face's."""
    from facepipe.fit import init as finit

    cam = original_camera(512, 512, CFG.focal_factor)
    p = truth_params(fm, cam, yaw=0.35)
    p.shape[:] = [2.0, -1.5, 1.0, -1.0]
    obj = Objective(None, [], ("R", "G", "B"), cam, fm, np.zeros((68, 2)), np.arange(68))
    q = obj.landmark_residual(p)[0][SUBSET5]
    obj = Objective(None, [], ("R", "G", "B"), cam, fm, q, np.array(SUBSET5))
    base = Params.default(cam, fm.render.n_shape, fm.render.n_texture)
    base.pose[6] = cam.fx
    with_id = finit.from_landmarks(obj, base)[0][0]
    mean_only = finit.from_landmarks(obj, base, fit_identity=False)[0][0]
    assert np.abs(mean_only.shape).max() == 0.0
    assert np.abs(with_id.shape).max() > 0.05
    assert rot_err_deg(with_id, p) < rot_err_deg(mean_only, p)


def test_global_search_multi_start_rescored_one_level_finer(fm, monkeypatch):
    """global_search's multi-start: the best distinct candidates of the lowest level are
    refined again one level finer and the lowest score there wins, even when another one
    scored lowest at the lowest level; the objective is left at its level. finer=0: the
    lowest level's winner."""
    from facepipe.fit import init as finit
    from facepipe.fit.crop import Crop, resample
    from facepipe.fit.fit import build_levels
    from facepipe.fit.objective import bounds

    img, truth, _ = synth(fm, seed=12)
    cam = original_camera(128, 128, CFG.focal_factor)
    r = Renderer(fm.render, cam)
    crop = Crop(0.0, 0.0, 128.0, 128)
    obj = Objective(r, build_levels(r, *resample(img, crop), cam, 2, ("R", "G", "B")), ("R", "G", "B"), cam, fm)
    obj.set_level(1, truth)
    lo, hi = bounds(truth, 3)
    seen = []

    def scripted(o, params, lo_, hi_, rounds=4, iterations=8):
        yaw = float(np.degrees(params.pose[1] - truth.pose[1]))
        seen.append((o.level, round(yaw)))
        # coarse: the -20 deg candidate scores lowest, the truth's second; one level finer: the
        # one nearest the truth
        coarse = 1.0 if abs(yaw + 20) < 1 else 2.0 if abs(yaw) < 1 else 5.0 + abs(yaw)
        return params, coarse if o.level == 1 else abs(yaw) + 1.0

    monkeypatch.setattr(finit, "refined_score", scripted)
    best, info = finit.global_search(obj, truth, lo, hi)
    assert obj.level == 1 and info["finer"] == 3
    assert sum(lv == 0 for lv, _ in seen) == 3 and abs(np.degrees(best.pose[1] - truth.pose[1])) < 1.0
    seen.clear()
    best0, info0 = finit.global_search(obj, truth, lo, hi, finer=0)
    assert "finer" not in info0 and all(lv == 1 for lv, _ in seen)
    assert abs(np.degrees(best0.pose[1] - truth.pose[1]) + 20) < 1.0


def test_adaptive_sigma_is_the_residual_scale_with_a_floor(fm):
    """With adaptive_sigma the support choice sets sigma_I to the residual's robust scale when
    that exceeds Weights.sigma_image (a sample the model explains badly weighs less: the
    photometric cost of the same residual falls by the squared ratio), and keeps the floor
    for a sample it explains; off (the searches' default), sigma_I stays the floor."""
    img, truth, _ = synth(fm, seed=13)
    cam = original_camera(128, 128, CFG.focal_factor)
    r = Renderer(fm.render, cam)
    from facepipe.fit.crop import Crop, resample
    from facepipe.fit.fit import build_levels

    clean = r.render(truth).image
    noisy = np.clip(clean + np.random.default_rng(0).normal(0, 0.2, clean.shape), -1, 2).astype(np.float32)
    costs = {}
    for name, im in (("clean", clean), ("noisy", noisy)):
        levels = build_levels(r, *resample(im, Crop(0.0, 0.0, 128.0, 128)), cam, 1, ("R", "G", "B"))
        for adaptive in (False, True):
            obj = Objective(r, levels, ("R", "G", "B"), cam, fm)
            obj.adaptive_sigma = adaptive
            obj.set_level(0, truth)
            costs[name, adaptive] = (obj.sigma_image, obj.evaluate(truth, np.zeros(0, np.int64), jac=False).parts["photo"])
    assert costs["clean", True][0] == costs["clean", False][0] == 0.05
    assert costs["noisy", False][0] == 0.05 and 0.15 < costs["noisy", True][0] < 0.35     # noise 0.2
    ratio = costs["noisy", False][1] / costs["noisy", True][1]
    assert np.isclose(ratio, (costs["noisy", True][0] / 0.05) ** 2, rtol=1e-6)


def test_landmark_guard_only_beyond_three_sigma(fm):
    """The landmark guard (objective.Weights.landmark_guard) adds nothing while every given point
    lies within guard_sigmas x sigma of its model point, and beyond it adds
    w_guard / sigma^2 * (|d| - 3 sigma)^2 per point, whose normal equations (A, b) are those of
    its Gauss-Newton linearisation: b = grad/2 matches central differences of the cost."""
    from facepipe.fit.objective import Weights

    cam = original_camera(128, 128, CFG.focal_factor)
    p = truth_params(fm, cam)
    q = Objective(None, [], ("R", "G", "B"), cam, fm, np.zeros((68, 2)), np.arange(68)).landmark_residual(p)[0]
    idx = np.array(SUBSET5)
    cols = np.r_[0:6, 14:18]
    for shift, active in ((np.zeros(2), False), (np.array([4.0, -3.0]), False), (np.array([9.0, 7.0]), True)):
        obs = q[idx].copy()
        obs[0] += shift                                         # point 36 off by |shift| px (sigma 2: guard at 6)
        make = lambda g: Objective(None, [], ("R", "G", "B"), cam, fm, obs, idx,   # noqa: E731
                                   Weights(landmark_guard=g, guard_sigmas=3.0))
        on, off = make(100.0), make(0.0)
        on.use_photo = off.use_photo = False              # the guard stays on (use_guard)
        a, b = on.evaluate(p, cols), off.evaluate(p, cols)
        if not active:
            assert a.parts["landmark_guard"] == 0.0 and a.cost == b.cost
            assert np.array_equal(a.A, b.A) and np.array_equal(a.b, b.b)
            continue
        d = np.linalg.norm(shift)
        assert a.parts["landmark_guard"] == pytest.approx(100.0 / 4.0 * (d - 6.0) ** 2, rel=1e-6)
        x, h = p.to_vector(), 1e-4 * np.abs(p.to_vector()[cols]).clip(1e-2)
        grad = np.empty(cols.size)
        for j, c in enumerate(cols):
            xp, xm = x.copy(), x.copy()
            xp[c] += h[j]
            xm[c] -= h[j]
            grad[j] = (on.evaluate(p.from_vector(xp), cols, jac=False).cost
                       - on.evaluate(p.from_vector(xm), cols, jac=False).cost) / (2 * h[j])
        np.testing.assert_allclose(a.b, grad / 2, rtol=2e-3, atol=1e-6 * np.abs(grad).max())


def test_nlopt_generic_failure_keeps_the_start(monkeypatch):
    """NLopt's generic failure (nlopt.runtime_error, e.g. a stalled L-BFGS line search) is not a
    Python RuntimeError: nlopt_refine catches it and returns the best point so far (here the
    start, no evaluation having been made) with the reason in the trace."""
    import nlopt

    from facepipe.fit.fit import nlopt_refine
    from facepipe.fit.objective import Evaluation

    def evaluate(p, cols):
        x = p.to_vector()[cols]
        return Evaluation(float(x @ x), 2 * np.eye(cols.size), x, cols)

    def fail(self, x):
        raise nlopt.runtime_error("nlopt failure")

    monkeypatch.setattr(nlopt.opt, "optimize", fail)
    p = Params(np.zeros(7), np.zeros(7), np.array([0.5, -0.2]), np.zeros(0))
    cols = np.array([14, 15])
    q, ev, tr = nlopt_refine(evaluate, p, cols, np.ones(16), np.full(16, -5.0), np.full(16, 5.0), 10)
    assert np.array_equal(q.to_vector(), p.to_vector()) and ev.cost == pytest.approx(0.29)
    assert "runtime_error" in tr.stop


def test_given_landmarks_held_within_half_sigma_against_the_photometric_pull(fm):
    """Where the photo and the given points disagree (as on real photos, where the photometric
    term's pull is model mismatch), the default guard (FitConfig.landmark_guard_sigmas = 0.5)
    keeps the given points near where they were given; the old 3-sigma guard let the
    photometric term move them by the whole disagreement (here all 5 points given 3.5 px right
    of the face the image shows; sigma_landmarks_px 2 working px)."""
    img, truth, pts = synth(fm)
    shifted = {k: v + np.array([3.5, 0.0]) for k, v in pts.items()}
    given = np.array([shifted[str(k)] for k in SUBSET5])
    off = {}
    for g in (0.5, 3.0):
        res = fit_image(img, fm, replace(CFG, landmark_guard_sigmas=g), shifted, SUBSET5)
        off[g] = np.linalg.norm(res.landmarks2d[SUBSET5] - 0.5 - given, axis=1).max()
    assert off[0.5] < 2.0 and off[3.0] > 3.0          # measured: 1.70 and 3.47 px (the farthest of the 5)


def test_bench_scale_depth_separates_size_from_depth():
    """bench.fit.scale_depth: a face fitted s times too large and s times too far (the
    monocular scale-depth ambiguity) has depth error (s - 1) tz but a scale-corrected depth
    error and a scale-free shape error of 0; a wrong depth at the right size is not excused."""
    from types import SimpleNamespace

    from facepipe.bench.fit import scale_depth

    rng = np.random.default_rng(3)
    M = rng.normal(0, 40, (50, 3)) + [0, 0, 80]
    modes = np.stack([M - M.mean(axis=0), rng.normal(0, 5, (50, 3))])   # mode 0 scales about the centroid
    fm = SimpleNamespace(render=SimpleNamespace(mean=M, shape_modes=modes))
    true_pose, true_shape = np.array([0, 0, 0, 5, -3, 600.0]), np.array([0.0, 0.7])
    s = 1.05
    d = scale_depth(fm, np.r_[0, 0, 0, 5, -3, 600 * s], np.array([s - 1, 0.7 * s]), true_pose, true_shape)
    assert d["size_ratio"] == pytest.approx(s, rel=1e-9) and d["depth_err_mm"] == pytest.approx(30.0)
    assert d["depth_scaled_err_mm"] == pytest.approx(0.0, abs=1e-9) and d["shape_rms_scale_free_mm"] < 1e-9
    d = scale_depth(fm, np.r_[0, 0, 0, 5, -3, 630.0], true_shape, true_pose, true_shape)
    assert d["size_ratio"] == pytest.approx(1.0) and d["depth_scaled_err_mm"] == pytest.approx(30.0)


def test_global_search_seeds_the_nod_turned_about_the_face(fm, monkeypatch):
    """global_search refines seeds turned up and down (pitch +-nod_deg) about the face
    (init.turned_about_face: the mean landmarks' centroid stays put in the camera frame) from
    the winner so far: a start nodded 14 deg off (a nod traded against a vertical shift, as
    the synthetic bench's img00 start ended without it: 16 deg) comes back within 3 deg when
    the scripted score is lowest nearest the truth; nod_deg=0: it stays at 14 deg."""
    from facepipe.fit import init as finit
    from facepipe.fit.crop import Crop, resample
    from facepipe.fit.fit import build_levels
    from facepipe.fit.objective import bounds
    from facepipe.render.geometry import F_AXES, euler

    img, truth, _ = synth(fm, seed=12)
    cam = original_camera(128, 128, CFG.focal_factor)
    start = finit.turned_about_face(fm, truth, 0, np.radians(14.0))
    c = fm.landmarks_mean.mean(axis=0)
    at = lambda p: euler(p.pose[:3])[0] @ F_AXES @ c + p.pose[3:6]   # noqa: E731
    np.testing.assert_allclose(at(start), at(truth), atol=1e-9)
    assert abs(np.degrees(start.pose[0] - truth.pose[0]) - 14.0) < 1e-9 and abs(start.pose[4] - truth.pose[4]) > 5
    r = Renderer(fm.render, cam)
    crop = Crop(0.0, 0.0, 128.0, 128)
    obj = Objective(r, build_levels(r, *resample(img, crop), cam, 2, ("R", "G", "B")), ("R", "G", "B"), cam, fm)
    obj.set_level(1, truth)
    lo, hi = bounds(truth, 3)

    def scripted(o, params, lo_, hi_, rounds=4, iterations=8):
        return params, 1.0 + abs(np.degrees(params.pose[0] - truth.pose[0]))

    monkeypatch.setattr(finit, "refined_score", scripted)
    best, _ = finit.global_search(obj, start, lo, hi)
    assert abs(np.degrees(best.pose[0] - truth.pose[0])) < 3.0
    best0, _ = finit.global_search(obj, start, lo, hi, nod_deg=0.0)
    assert abs(np.degrees(best0.pose[0] - truth.pose[0]) - 14.0) < 1e-6


def test_pose_and_identity_solved_together_fix_the_size_and_depth(fm):
    """The default schedule solves pose and identity in one LM (``pose+identity``): the paper's
    pose-then-identity steps crawl along the valley where a larger face farther away looks the
    same and stop with the depth and the identity off (here 18 mm and a first identity
    coefficient 0.07 for 0.8); together they come within a few mm (measured: 0.0 mm, 0.72)."""
    img, truth, pts = synth(fm)
    assert CFG.schedule == ("pose+identity", "light", "texture+expression")
    errs = {}
    for sched, its in ((CFG.schedule, CFG.iterations), (("pose", "identity", "light", "texture+expression"), (6, 4, 4, 4))):
        res = fit_image(img, fm, replace(CFG, schedule=sched, iterations=its), pts, SUBSET5)
        errs[sched[0]] = (abs(res.params.pose[5] - truth.pose[5]), abs(res.params.shape[0] - truth.shape[0]))
    assert errs["pose+identity"][0] < 6.0 and errs["pose+identity"][1] < 0.3
    assert errs["pose"][0] > 12.0 and errs["pose"][1] > 0.5


def test_wide_outlier_patch_leaves_the_support_thin_misfit_stays(fm):
    """blob_trim (the fit's schedule): a wide patch of residuals between blob_trim and trim
    times the residual's scale (an occluder: a fringe of hair, a moustache, a beard; a hard
    3-sigma trim keeps it) leaves the support; a 2-px band of the same residual (a misfit
    edge, which the fit needs) and scattered noise stay."""
    cam = original_camera(128, 128, CFG.focal_factor)
    r = Renderer(fm.render, cam)
    from facepipe.fit.crop import Crop, resample
    from facepipe.fit.fit import build_levels

    _, truth, pts = synth(fm, seed=3)
    clean = r.render(truth).image
    rng = np.random.default_rng(5)
    target = clean + rng.normal(0, 0.02, clean.shape)
    P = np.array([pts[str(k)] for k in range(68)])
    yy, xx = np.mgrid[0:128, 0:128]
    c = P[27:36].mean(axis=0)
    patch = (np.abs(xx - c[0] + 12) <= 6) & (np.abs(yy - c[1]) <= 6)          # 13 x 13 px
    band = (np.abs(xx - c[0] - 10) <= 1) & (np.abs(yy - c[1]) <= 8)           # 3 x 17 px
    target[patch | band] -= 0.065                                             # ~2.5 x the scale (0.026)
    target = np.clip(target, 0, 1).astype(np.float32)
    levels = build_levels(r, *resample(target, Crop(0.0, 0.0, 128.0, 128)), cam, 1, ("R", "G", "B"))
    kept = {}
    for blob in (0.0, 2.0):
        obj = Objective(r, levels, ("R", "G", "B"), cam, fm, trim=3.0)
        obj.blob_trim, obj.blob_px, obj.blob_keep = blob, 4.0, 1.5
        obj.set_level(0, truth)
        S0, inside = obj.support, r.render(truth).mask
        kept[blob] = {k: float(S0[m & inside].mean()) for k, m in (("patch", patch), ("band", band),
                                                                   ("rest", inside & ~patch & ~band))}
    assert kept[0.0]["patch"] > 0.8                       # the hard 3-sigma trim keeps the occluder
    assert kept[2.0]["patch"] < 0.2
    assert kept[2.0]["band"] > 0.8 * kept[0.0]["band"]
    assert kept[2.0]["rest"] > 0.97 * kept[0.0]["rest"]

