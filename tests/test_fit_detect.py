"""The start without landmarks (facepipe.fit.detect, issue 11 "initialisation without hands"):
the face detector on a synthetic render placed off-centre in a larger image, the fit from no
landmarks recovering that position, a clear per-item error for an image without a face, the
flags of an implausible result, the grouping of detector hits, the start a box gives, and the
whole-image coarse search trying faces that fit the image."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from scipy import ndimage

from facepipe import PROJECT_ROOT
from facepipe.errors import InputError
from facepipe.fit import FitConfig, detect, fit_image, fit_model_from_ict
from facepipe.fit.fit import original_camera
from facepipe.fit.objective import Objective
from facepipe.render import Params, Renderer, procedural_texture

ICT = PROJECT_ROOT / "data" / "ict-face" / "ict_face_lite.npz"
CFG = FitConfig(size=128, levels=2, iterations=(6, 4, 4), max_sweeps=2)


def synth(fm, width=128, height=128, seed=0, tx=5.0, ty=8.0, tz=600.0):
    """(image (H,W,3) float32, true Params in the original camera, 68 landmarks 0-based dict):
    the model rendered over a smooth random background, with a little noise."""
    cam = original_camera(width, height, CFG.focal_factor)
    p = Params.default(cam, fm.render.n_shape, fm.render.n_texture)
    p.pose[:7] = [0.05, 0.2, -0.04, tx, ty, tz, cam.fx]
    p.light[:] = [0.5, 0.3, 0.4, 0.6, 0.15, 12.0, 0.05]
    p.shape[:] = [0.8, -0.6, 0.4, -0.3]
    p.texture[:] = [0.7, -0.5]
    out = Renderer(fm.render, cam).render(p)
    rng = np.random.default_rng(seed)
    bg = np.stack([ndimage.gaussian_filter(rng.standard_normal((height, width)), 6) for _ in range(3)], -1)
    bg = np.clip(0.45 + 2.0 * bg, 0, 1)
    img = np.clip(np.where(out.mask[..., None], out.image, bg) + rng.normal(0, 0.01, out.image.shape), 0, 1)
    q = Objective(None, [], ("R", "G", "B"), cam, fm, np.zeros((68, 2)), np.arange(68)).landmark_residual(p)[0]
    return img.astype(np.float32), p, {str(k): q[k] - 0.5 for k in range(68)}


def landmark_err(res, pts) -> float:
    """Mean distance (px) of the fit's 68 landmarks from ``pts``."""
    P = np.array([pts[str(k)] for k in range(68)])
    return float(np.linalg.norm(res.landmarks2d - 0.5 - P, axis=1).mean())


@pytest.fixture(scope="module")
def fm():
    return fit_model_from_ict(ICT, texture=procedural_texture(128, 3, 2), n_identity=4, max_triangles=3000)


@pytest.fixture(scope="module")
def shifted(fm):
    """A 256x224 image whose face sits low and left of the centre (about 120 px across)."""
    return synth(fm, 256, 224, tx=-45.0, ty=30.0, tz=700.0)


def lm_box(pts: dict) -> tuple[np.ndarray, float]:
    P = np.array([pts[str(k)] for k in range(68)]) + 0.5            # renderer convention
    lo, hi = P.min(axis=0), P.max(axis=0)
    return (lo + hi) / 2, float((hi - lo).max())


def test_detector_finds_the_face_off_centre(shifted):
    img, _, pts = shifted
    c, ext = lm_box(pts)
    assert np.hypot(*(c - [128, 112])) > 40                          # really off-centre
    faces = detect.detect_faces(img)
    assert faces, "no face detected"
    b = faces[0]
    assert b.votes >= 2
    # the cascades' box sits above the landmarks' box (brows to below the mouth)
    assert np.hypot(b.cx - c[0], b.cy + detect.BOX_LANDMARK_DROP * b.side - c[1]) < 0.25 * b.side
    assert 0.5 < ext / b.side < 1.6                                  # the same face, not a part of it


def test_fit_without_landmarks_recovers_the_position(fm, shifted, monkeypatch):
    """Detected face -> start -> search -> fit. The procedural texture (no eyes or brows)
    makes the cascades box a smaller part of this face than of a photographed one (landmarks
    ~1.35 box sides across, photos and the sample's renders 0.8-0.97): the start's
    calibration is set to it here, as a photo's is by BOX_LANDMARK_EXTENT."""
    monkeypatch.setattr(detect, "BOX_LANDMARK_EXTENT", 1.3)
    img, truth, pts = shifted
    res = fit_image(img, fm, CFG)
    assert "detected face" in res.init
    assert landmark_err(res, pts) < 2.0
    assert np.abs(res.params.pose[3:5] - truth.pose[3:5]).max() < 6.0      # mm, at 700 mm
    assert not res.flags, res.flags


def test_image_without_a_face_is_a_clear_error(fm):
    rng = np.random.default_rng(5)
    img = np.stack([ndimage.gaussian_filter(rng.random((160, 200)), 5) for _ in range(3)], -1)
    img = ((img - img.min()) / (img.max() - img.min())).astype(np.float32)
    assert not [b for b in detect.detect_faces(img) if b.votes >= 2]
    with pytest.raises(InputError, match="no face found in the 200x160 image"):
        fit_image(img, fm, CFG, where="noise.png")


def test_implausible_results_are_flagged():
    box = detect.FaceBox(100.0, 100.0, 80.0, 3)
    t = np.linspace(0, 2 * np.pi, 68)
    ok = np.stack([100 + 32 * np.cos(t), 110 + 32 * np.sin(t)], 1)      # 64 px across, 10 px low
    assert detect.check_fit(ok, box, 0.3) == []
    assert any("box sides from the detected face" in f for f in detect.check_fit(ok + [90, 0], box, 0.3))
    assert any("x the detected face's box" in f for f in detect.check_fit(100 + (ok - 100) * 4, box, 0.3))
    assert any("unexplained" in f for f in detect.check_fit(ok, box, 0.8))
    assert any("unexplained" in f for f in detect.check_fit(ok, None, float("inf")))


def test_hits_of_one_face_are_grouped_and_voted():
    hits = [("a turned +0", 50.0, 50.0, 40.0, 0.0), ("b turned +0", 55.0, 47.0, 44.0, 0.0),
            ("b turned +0", 52.0, 52.0, 38.0, 0.0),        # the same run twice: one vote
            ("a turned +20", 200.0, 60.0, 30.0, 20.0),
            ("c turned +0", 51.0, 50.0, 120.0, 0.0)]        # same centre, 3x the size: another face
    groups = detect.group(hits)
    assert [g.votes for g in groups] == [2, 1, 1]
    assert abs(groups[0].cx - 52.0) < 1e-9 and abs(groups[0].side - 40.0) < 1e-9
    # the starts: the detections in that order, then the whole image as the face
    boxes = detect.start_boxes(groups, 300, 200)
    assert boxes[:3] == groups and boxes[3].runs == ["whole image"] and boxes[3].side == 0.75 * 200
    assert detect.start_boxes([], 300, 200)[0].cx == 150


def test_box_start_fills_the_box(fm):
    cam = original_camera(400, 300, CFG.focal_factor)
    base = Params.default(cam, fm.render.n_shape, fm.render.n_texture)
    base.pose[6] = cam.fx
    box = detect.FaceBox(250.0, 120.0, 90.0, 3)
    p = detect.pose_from_box(fm, box, base, cam)
    obj = Objective(None, [], ("R", "G", "B"), cam, fm, np.zeros((68, 2)), np.arange(68), jaw="fixed")
    q = obj.landmark_residual(p)[0]
    lo, hi = q.min(axis=0), q.max(axis=0)
    assert abs((hi - lo).max() / box.side - detect.BOX_LANDMARK_EXTENT) < 0.05
    c = (lo + hi) / 2
    assert abs(c[0] - box.cx) < 3 and abs(c[1] - box.cy - detect.BOX_LANDMARK_DROP * box.side) < 3


def test_whole_image_coarse_search_tries_faces_that_fit_the_image(fm):
    """face_detect = "off": the coarse search's candidates are 0.3-0.65 of the image across
    (they were 2^(levels-1) times that: faces larger than the image)."""
    img, truth, pts = synth(fm)
    from facepipe.fit import init as finit

    seen = []
    orig = finit.unexplained

    def spy(obj, params):
        seen.append(params.pose[5])
        return orig(obj, params)

    finit.unexplained = spy
    try:
        res = fit_image(img, fm, replace(CFG, face_detect="off", max_sweeps=1, iterations=(2, 1, 1)))
    finally:
        finit.unexplained = orig
    f = original_camera(128, 128, CFG.focal_factor).fx
    widths = sorted({round(f * 140.0 / tz) for tz in seen})
    assert len(widths) == 3 and 0.25 * 128 <= widths[0] and widths[-1] <= 0.7 * 128, widths
    assert res.init.startswith("coarse search over the whole image")


def test_face_detect_value_is_checked():
    with pytest.raises(InputError, match="face_detect"):
        replace(CFG, face_detect="maybe")


@pytest.mark.parametrize("rz", [-0.4, 0.4])
def test_rolled_face_is_found_and_gives_the_roll(fm, rz):
    """A face rolled by 23° is found in the image turned the same way; a start can take that roll."""
    cam = original_camera(200, 200, CFG.focal_factor)
    p = Params.default(cam, fm.render.n_shape, fm.render.n_texture)
    p.pose[:7] = [0.0, 0.0, rz, 0.0, 10.0, 650.0, cam.fx]
    p.light[:] = [0.5, 0.3, 0.4, 0.6, 0.15, 12.0, 0.05]
    out = Renderer(fm.render, cam).render(p)
    img = np.where(out.mask[..., None], out.image, 0.5).astype(np.float32)
    faces = detect.detect_faces(img)
    assert faces and np.sign(faces[0].roll_deg) == np.sign(rz) and abs(faces[0].roll_deg) >= 10
    base = Params.default(cam, fm.render.n_shape, fm.render.n_texture)
    base.pose[6] = cam.fx
    start = detect.pose_from_box(fm, faces[0], base, cam, roll=True)
    assert abs(start.pose[2] - rz) < np.radians(15)
    assert detect.pose_from_box(fm, faces[0], base, cam).pose[2] == 0.0


def test_flagged_fit_from_a_weak_start_is_retried_from_the_next_start(fm, monkeypatch):
    """A weakly detected 'face' that is clutter (a corner of the smooth background), ranked
    first: the tiny face fitted there explains the smooth patch fairly (1 - NCC² ~0.4, a
    weakness of the check: flagged here by a stricter max_unexplained), the retry from the
    next start (the whole image: the face fills it) passes the same check and replaces it."""
    img, truth, pts = synth(fm)
    clutter = detect.FaceBox(20.0, 20.0, 30.0, 1, 0.0, ["planted"])
    monkeypatch.setattr(detect, "detect_faces", lambda image, cfg=None: [clutter])
    rank = detect.rank_starts
    monkeypatch.setattr(detect, "rank_starts", lambda *a, **k: sorted(rank(*a, **k), key=lambda t: t[1] is not clutter))
    res = fit_image(img, fm, replace(CFG, max_unexplained=0.3))
    assert "was flagged" in res.init and "whole image" in res.init
    assert not res.flags
    assert landmark_err(res, pts) < 2.0


def test_the_larger_tilted_face_beside_an_upright_one_is_chosen(fm):
    """A small upright face and, beside it, one twice as large turned 25° in plane: the upright
    runs find only the small one (well, >= 2 votes), the turned runs the large one; they always
    run, and the largest well-detected face is chosen (before: the turned runs ran only when the
    upright ones agreed on nothing, and the small face was chosen)."""
    small, _, _ = synth(fm, 160, 160, seed=2, tx=0.0, ty=0.0, tz=900.0)
    big, _, _ = synth(fm, 160, 160, seed=1, tx=0.0, ty=0.0, tz=500.0)
    canvas = np.full((200, 360, 3), 0.45, np.float32)
    canvas[20:180, 10:170] = small
    canvas[20:180, 190:350] = ndimage.rotate(big, 25, reshape=False, order=1, mode="nearest")
    upright = detect.group(detect.raw_detections(canvas, detect.DetectConfig(rolls_deg=(0.0,))))
    assert all(np.hypot(b.cx - 270, b.cy - 100) > 60 for b in upright if b.votes >= 2)   # only the small one
    assert any(b.votes >= 2 and np.hypot(b.cx - 90, b.cy - 100) < 30 for b in upright)
    faces = detect.detect_faces(canvas)
    assert faces[0].votes >= 2 and np.hypot(faces[0].cx - 270, faces[0].cy - 100) < 0.3 * faces[0].side
    assert faces[0].side > 1.5 * min(b.side for b in faces if np.hypot(b.cx - 90, b.cy - 100) < 30)
    assert detect.ambiguity_note(faces) is None                      # 2x the size: no doubt


def test_ambiguity_note_for_two_faces_of_similar_size():
    a = detect.FaceBox(100, 100, 120, 3)
    b = detect.FaceBox(300, 100, 110, 2)
    weak = detect.FaceBox(500, 100, 118, 1)
    small = detect.FaceBox(500, 300, 60, 4)
    note = detect.ambiguity_note([a, b, small])
    assert note and "ambiguous" in note and "(300, 100)" in note
    assert detect.ambiguity_note([a, weak, small]) is None           # a single run's hit is no rival
    assert detect.ambiguity_note([a, small]) is None
    assert detect.ambiguity_note([weak, a]) is None                   # the chosen one weak: no claim
