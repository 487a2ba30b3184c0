"""The staged fit of one photograph (paper §3.3 and §4).

``fit_image(image, model, config, landmarks=None, start=None)``:

1. the original camera: pinhole, principal point at the image centre, focal length
   ``focal_factor`` x the image's longer edge (2.4: a ~24° field of view, a portrait lens);
2. initialisation (``facepipe.fit.init``): the pose from the 2D landmarks when given, else
   a rough start from the face box OpenCV's cascades find (``facepipe.fit.detect``; the
   best-scoring of a few box scales, of the weak detections and the whole image when no face
   is well detected; none that looks like a face: an ``InputError``), or with
   ``face_detect = "off"`` a coarse search at the lowest pyramid level of the whole image; a
   rough start is searched around (``start_search``, ``init.global_search``); a landmark-free
   result off the detected box or explaining the photo badly is flagged (``detect.check_fit``);
3. the working crop: a square ``crop_margin`` x the projected face's extent, resampled to
   ``size`` px (``facepipe.fit.crop``); a Gaussian pyramid of ``levels`` levels of it;
4. light direction and intensities by search at the lowest level;
5. coarse to fine, per level the schedule (default pose and identity together → light →
   texture and expression; the paper's pose → identity one after the other crawls along the
   valley where a larger face farther away looks the same: 8 synthetic images from 5
   landmarks, depth error 18.9 -> 2.7 mm, shape 2.29 -> 0.47 mm RMS, rotation 0.65 -> 0.39°), repeated while a sweep lowers the cost by more than ``sweep_rtol``; each
   step is Levenberg-Marquardt (``facepipe.fit.lm``) over its parameters, or NLopt's
   bounded L-BFGS with ``optimizer = "nlopt"``; texture is solved linearly given the rest,
   only when the sample is ambient-lit enough (``ambient_ratio``);
6. the result in the original image's pixel coordinates.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
from scipy.ndimage import binary_erosion

from facepipe.errors import InputError
from facepipe.fit import bands as bandlib
from facepipe.fit import detect as fdetect
from facepipe.fit import init as finit
from facepipe.fit.crop import Crop, box_crop, resample, whole_image_crop
from facepipe.fit.lm import LMTrace, levenberg_marquardt
from facepipe.fit.model import FitModel
from facepipe.fit.objective import Level, Objective, Weights, bounds, typical_scales
from facepipe.render import Camera, Params, Renderer
from facepipe.render.geometry import light_direction, vertex_data

STEPS = ("pose", "identity", "light", "texture", "expression")
MIN_SIDE = 32


@dataclass
class FitConfig:
    """The stage file's parameters (``stages/fit.toml`` documents each)."""

    size: int = 256
    levels: int = 3
    bands: str = "RGB"
    schedule: tuple = ("pose+identity", "light", "texture+expression")
    iterations: tuple = (8, 6, 6)
    max_sweeps: int = 2
    sweep_rtol: float = 0.01
    optimizer: str = "lm"
    jacobian: str = "analytic"
    focal_factor: float = 2.4
    fit_focal: bool = False
    crop_margin: float = 1.3
    support_px: int = 2
    support: str = "eroded"
    trim: float = 3.0
    blob_trim: float = 2.0           # wide outliers leave the support (the schedule; stages/fit.toml)
    blob_px: float = 8.0
    blob_keep: float = 1.5
    photo_weight: float = 1000.0
    sigma_image: float = 0.05
    landmark_weight: float = 1.0
    sigma_landmarks_px: float = 2.0
    landmark_guard_sigmas: float = 0.5   # given points move freely within this x sigma_landmarks_px (objective.Weights)
    prior_weight: float = 1.0
    texture_min_ambient_ratio: float = 0.5
    light_search: bool = True
    lm_rtol: float = 1e-3
    max_reject: int = 3
    pose_rounds: int = 4
    start_search: str = "global"
    search_margin: float = 1.8
    search_finer: int = 3            # global search: candidates refined again one level finer (0: off)
    adaptive_sigma: bool = True
    fine_sweeps: int = 1
    jaw_landmarks: str = "contour"   # jaw points 0-16: "contour" (marched to the outline) or "fixed" vertices
    face_detect: str = "auto"        # no landmarks: "auto" (search in a detected face's box, facepipe.fit.detect) or "off"
    max_unexplained: float = 0.6     # no landmarks: flag a fit above this 1 - NCC^2 over the face
    max_unexplained_start: float = 0.9   # no well-detected face: fail when the best start leaves more (1 - NCC^2)

    def __post_init__(self):
        self.schedule = tuple(self.schedule)
        self.iterations = tuple(int(i) for i in self.iterations)
        checks = [(self.size >= 32, "size must be >= 32"), (self.levels >= 1, "levels must be >= 1"),
                  (self.size >> (self.levels - 1) >= 16, "the lowest pyramid level must be >= 16 px"),
                  (len(self.iterations) == len(self.schedule), "iterations needs one count per schedule step"),
                  (self.optimizer in ("lm", "nlopt"), "optimizer must be lm or nlopt"),
                  (self.jacobian in ("analytic", "numeric"), "jacobian must be analytic or numeric"),
                  (self.jaw_landmarks in ("contour", "fixed"), "jaw_landmarks must be contour or fixed"),
                  (self.face_detect in ("auto", "off"), "face_detect must be auto or off")]
        for step in self.schedule:
            for s in step.split("+"):
                checks.append((s in STEPS, f"unknown schedule step {s!r} (one of {STEPS}, joined by +)"))
        for ok, what in checks:
            if not ok:
                raise InputError(None, what, "fit config")
        bandlib.parse_bands(self.bands)


@dataclass
class FitResult:
    """params: in the original image's camera (``camera``); crop: the working crop;
    crop_params: the same in the crop's camera; cost: final E; costs: E per accepted
    iteration; stages: per schedule step (level, name, iterations, cost, seconds (wall),
    cpu_seconds (this process's CPU time, the OpenCL CPU device's threads included), stop);
    landmarks2d (68,2): model landmarks in original pixels (renderer convention, +0.5 from
    0-based; with ``jaw_landmarks="contour"`` the jaw points 0-16 marched to the outline at the
    fitted pose, ``facepipe.fit.contour``); flags: what went wrong but was survived; timings (s); bands used."""

    params: Params
    camera: Camera
    crop: Crop
    crop_params: Params
    cost: float
    costs: list
    stages: list
    landmarks2d: np.ndarray
    flags: list = field(default_factory=list)
    timings: dict = field(default_factory=dict)
    bands: tuple = ()
    iterations: int = 0
    evaluations: int = 0
    ambient_ratio: float | None = None
    texture_solved: bool = False
    init_landmark_cost: float | None = None
    calls: dict = field(default_factory=dict)


def check_image(image: np.ndarray, where=None) -> tuple[np.ndarray, bool]:
    """(RGB or grey float32 image, is_grey). RGBA drops alpha; an RGB image whose channels are
    equal (within 1/255) is grey. InputError for tiny or malformed images."""
    im = np.asarray(image, np.float32)
    if im.ndim == 2:
        im = im[:, :, None]
    if im.ndim != 3 or im.shape[2] not in (1, 3, 4):
        raise InputError(where, f"image must be (H,W[,C]) with C in 1, 3, 4, got {im.shape}")
    if min(im.shape[:2]) < MIN_SIDE:
        raise InputError(where, f"image is {im.shape[1]}x{im.shape[0]} px: too small to fit a face "
                                f"(at least {MIN_SIDE} px each side)")
    if not np.isfinite(im).all():
        raise InputError(where, "image has non-finite pixels")
    if im.shape[2] == 4:
        im = im[:, :, :3]
    if im.shape[2] == 3 and float(np.abs(im - im.mean(axis=2, keepdims=True)).max()) < 1.0 / 255:
        return np.ascontiguousarray(im.mean(axis=2, keepdims=True)), True
    return np.ascontiguousarray(im), im.shape[2] == 1


def original_camera(width: int, height: int, focal_factor: float) -> Camera:
    f = focal_factor * max(width, height)
    return Camera(width, height, f, f, width / 2, height / 2)


def check_landmarks(landmarks: dict, width: int, height: int, subset=None, where=None):
    """(points (n,2) renderer px, iBUG indices (n,)) from ``read_landmarks`` output (0-based).
    Needs iBUG-68 names; ``subset`` keeps those indices. InputError naming bad points."""
    names = sorted(landmarks, key=lambda k: int(k) if str(k).isdigit() else 1 << 30)
    bad = [n for n in names if not str(n).isdigit() or not 0 <= int(n) < 68]
    if bad:
        raise InputError(where, f"landmarks must be iBUG-68 indices 0..67, got {bad[:5]}")
    if len(landmarks) not in (68,) and subset is None:
        raise InputError(where, f"expected 68 iBUG landmarks, got {len(landmarks)} (or give a subset)")
    keep = [int(n) for n in names] if subset is None else [int(s) for s in subset]
    missing = [k for k in keep if str(k) not in landmarks]
    if missing:
        raise InputError(where, f"the landmark subset needs points {missing}, which the file lacks")
    pts = np.array([landmarks[str(k)] for k in keep], np.float64).reshape(-1, 2)
    for k, (x, y) in zip(keep, pts):
        if not (-0.5 <= x <= width - 0.5 and -0.5 <= y <= height - 0.5):
            raise InputError(where, f"landmark {k} at ({x + 1:.1f}, {y + 1:.1f}) (1-based) lies outside the "
                                    f"{width}x{height} image")
    return pts + 0.5, np.array(keep, np.int64)


def project_vertices(fm: FitModel, params: Params, camera: Camera) -> np.ndarray:
    from facepipe.render.geometry import Topology

    topo = Topology(fm.render.triangles, fm.render.mean.shape[0])
    vd = vertex_data(fm.render, topo, params, camera)
    return vd.q[np.isfinite(vd.q).all(axis=1)]


class _Renderers:
    """One Renderer per channel count of the fit model, created on first use (process-wide)."""

    cache: dict = {}

    @classmethod
    def get(cls, fm: FitModel, camera: Camera) -> Renderer:
        key = id(fm.render)
        r = cls.cache.get(key)
        if r is None or r.model is not fm.render:
            r = Renderer(fm.render, camera)
            if len(cls.cache) >= 4:                      # a few models per process (colour, grey, ...)
                cls.cache.pop(next(iter(cls.cache)))
            cls.cache[key] = r
        r.camera = camera
        return r


def build_levels(renderer: Renderer, crop_image: np.ndarray, valid: np.ndarray, camera: Camera, n: int,
                 bands: tuple[str, ...]) -> list[Level]:
    imgs = renderer.pyramid(crop_image, n)
    out, v = [], valid
    for l, im in enumerate(imgs):
        s = 0.5 ** l
        if l:
            h, w = im.shape[:2]
            v = v[: 2 * h, : 2 * w].reshape(h, 2, w, 2).all(axis=(1, 3))
        cam = Camera(im.shape[1], im.shape[0], camera.fx * s, camera.fy * s, camera.cx * s, camera.cy * s,
                     camera.model)
        tb = bandlib.compute(im, bands)
        im = np.ascontiguousarray(im, np.float32)
        im.flags.writeable = False                     # read-only: the renderer keeps it on the device
        out.append(Level(cam, s, im, tb,
                         (im.astype(np.float64) ** 2).sum(axis=2), (tb.astype(np.float64) ** 2).sum(axis=2), v))
    return out


def ambient_ratio(obj: Objective, params: Params) -> float:
    """How evenly the sample is lit by the fitted light: the 10th over the 90th percentile,
    over the support, of the light image ``ambient + visible * diffuse * max(N.L, 0)`` (N the
    triangle's mean vertex normal, visible = not self-shadowed). 1 = ambient only; side light
    with deep attached or cast shadows gives values near ambient / (ambient + diffuse)."""
    r = obj.r
    lev = obj.levels[obj.level]
    r.camera = lev.camera
    pl = obj.level_params(params)
    res = r.render(pl)
    vd = vertex_data(r.model, r.topology, pl, lev.camera)
    S = obj.support & res.mask
    if S.sum() < 10:
        return 0.0
    tri = r.model.triangles[res.tri_id[S]]
    n = vd.normals[tri].mean(axis=1)
    L, _, _ = light_direction(params.light[0], params.light[1])
    shade = params.light[2] + (res.lit[S] == 1) * params.light[3] * np.maximum(n @ L, 0.0)
    lo, hi = np.percentile(shade, [10, 90])
    return float(lo / hi) if hi > 0 else 0.0


def _columns(step: str, p: Params, fm: FitModel, cfg: FitConfig, channels: int) -> np.ndarray:
    cols = []
    for s in step.split("+"):
        if s == "pose":
            cols += [0, 1, 2, 3, 4, 5] + ([6] if cfg.fit_focal else [])
        elif s == "light":
            cols += [7, 8, 9, 10, 11, 12] + ([13] if channels == 3 else [])
        elif s == "identity":
            cols += list(14 + np.arange(min(fm.n_identity, p.shape.size)))
        elif s == "expression":
            cols += list(14 + np.arange(fm.n_identity, p.shape.size))
        elif s == "texture":
            cols += list(14 + p.shape.size + np.arange(p.texture.size))
    return np.array(cols, np.int64)


def nlopt_refine(evaluate, params: Params, cols: np.ndarray, scales, lo, hi, max_eval: int):
    """Bounded L-BFGS (NLopt LD_LBFGS) on the scaled parameters with the gradient 2 b of the
    same normal equations: (Params, Evaluation, LMTrace)."""
    import nlopt

    t0 = time.perf_counter()
    tr = LMTrace()
    x0 = params.to_vector()
    d = scales[cols]
    best = {"ev": None, "x": x0.copy()}

    def f(z, grad):
        x = x0.copy()
        x[cols] = z * d
        ev = evaluate(params.from_vector(x), cols)
        tr.evaluations += 1
        if not np.isfinite(ev.cost) or not np.isfinite(ev.b).all():
            tr.nonfinite += 1
            if grad.size:
                grad[:] = 0.0
            return 1e30
        if best["ev"] is None or ev.cost < best["ev"].cost:
            best["ev"], best["x"] = ev, x
            tr.costs.append(ev.cost)
        if grad.size:
            grad[:] = 2 * ev.b * d
        return ev.cost

    opt = nlopt.opt(nlopt.LD_LBFGS, cols.size)
    opt.set_lower_bounds(np.where(np.isfinite(lo[cols]), lo[cols] / d, -1e30))
    opt.set_upper_bounds(np.where(np.isfinite(hi[cols]), hi[cols] / d, 1e30))
    opt.set_min_objective(f)
    opt.set_maxeval(max_eval)
    opt.set_ftol_rel(1e-5)
    try:
        opt.optimize(np.clip(x0[cols] / d, opt.get_lower_bounds(), opt.get_upper_bounds()))
        tr.stop = f"nlopt result {opt.last_optimize_result()}"
    except (nlopt.RoundoffLimited, nlopt.exception, RuntimeError, ValueError) as e:   # nlopt.runtime_error
        # (its generic failure, e.g. an L-BFGS line search that rounding stalls) is not a RuntimeError
        tr.stop = f"nlopt stopped: {type(e).__name__}"
    tr.seconds = time.perf_counter() - t0
    if best["ev"] is None:
        return params, evaluate(params, cols), tr
    return params.from_vector(best["x"]), best["ev"], tr


def fit_image(image: np.ndarray, fm: FitModel, cfg: FitConfig | None = None, landmarks: dict | None = None,
              landmark_subset=None, start: Params | None = None, where=None) -> FitResult:
    """Fit ``fm`` to ``image`` (H,W[,C]) float in [0,1] (see module docstring).

    ``landmarks``: ``read_landmarks`` output of a ``.pts`` (0-based pixels, iBUG-68 names),
    ``landmark_subset``: the indices to use; ``start``: initial Params in the original
    camera (skips the landmark/coarse-search pose initialisation; tests and benchmarks).
    """
    cfg = cfg or FitConfig()
    t_all = time.perf_counter()
    timings = {}
    img, grey = check_image(image, where)
    H, W = img.shape[:2]
    bands = bandlib.parse_bands(cfg.bands)
    flags, notes = [], []
    if grey:
        if bands != ("I",):
            notes.append(f"greyscale image: fitted the I band instead of {''.join(bands)}")
        bands = ("I",)
        fm = fm.grey()
    elif fm.render.channels == 1:
        bands = ("I",)
        img = img.mean(axis=2, keepdims=True)
    cam0 = original_camera(W, H, cfg.focal_factor)
    lm_pts = lm_idx = None
    if landmarks is not None:
        lm_pts, lm_idx = check_landmarks(landmarks, W, H, landmark_subset, where)
    K, L = fm.render.n_shape, fm.render.n_texture
    base = Params.default(cam0, K, L)
    base.pose[6] = cam0.fx
    weights = Weights(cfg.photo_weight, cfg.sigma_image, cfg.landmark_weight, cfg.sigma_landmarks_px,
                      cfg.prior_weight, guard_sigmas=cfg.landmark_guard_sigmas)
    channels = fm.render.channels
    lo, hi = bounds(base, channels)

    def make_objective(crop: Crop, with_landmarks=True):
        ccam = crop.camera(cam0)
        r = _Renderers.get(fm, ccam)
        cimg, valid = resample(img, crop)
        levels = build_levels(r, cimg, valid, ccam, cfg.levels, bands)
        pts = None if lm_pts is None or not with_landmarks else crop.to_crop(lm_pts)
        return Objective(r, levels, bands, ccam, fm, pts, lm_idx if with_landmarks else None, weights,
                         cfg.jacobian, cfg.support_px, cfg.support, cfg.trim, cfg.jaw_landmarks), ccam

    def to_crop(p: Params, crop: Crop) -> Params:
        q = Params(p.pose.copy(), p.light.copy(), p.shape.copy(), p.texture.copy())
        q.pose[6] *= crop.scale
        return q

    def to_original(p: Params, crop: Crop) -> Params:
        q = Params(p.pose.copy(), p.light.copy(), p.shape.copy(), p.texture.copy())
        q.pose[6] /= crop.scale
        return q

    # ---- initialisation -------------------------------------------------------------------
    t0 = time.perf_counter()
    init_lm_cost = None
    face = None                      # the detected face's box (facepipe.fit.detect), no-landmark starts only
    fallback = None                  # the next start, tried when the fit from the first is flagged
    candidates = []
    no_landmarks = start is None and lm_pts is None
    if no_landmarks and cfg.face_detect == "auto":
        # the face's box from the detector gives a rough start (the model's known size gives the
        # distance), searched around as a given start is; no face detected: the whole-image search
        faces = fdetect.detect_faces(img)
        boxes = fdetect.start_boxes(faces, W, H)
        if len(faces) > 1:
            notes.append(f"{len(faces)} faces detected (the largest well-detected first): "
                         + "; ".join(str(b) for b in faces[:6]))
        amb = fdetect.ambiguity_note(faces)
        if amb:
            notes.append(amb)

        def start_score(s0: Params) -> float:   # the best NCC of the start search's grid around s0
            q = project_vertices(fm, s0, cam0)
            if q.shape[0] < 3:
                return -1.0
            scrop = box_crop(q, cfg.size, cfg.search_margin)
            sobj, _ = make_objective(scrop, with_landmarks=False)
            sp = to_crop(s0, scrop)
            sobj.set_level(cfg.levels - 1, sp)
            return fdetect.grid_ncc(sobj, sp)

        ranked = fdetect.rank_starts(fm, boxes, base, cam0, start_score)
        notes.append("starts ranked by the best NCC of their search grid (box, its side x scale): "
                     + "; ".join(f"{b} x {k:g}: {c:.3f}" for c, b, k, _ in ranked[:6]))
        if not 1 - max(ranked[0][0], 0) ** 2 <= cfg.max_unexplained_start:
            raise fdetect.no_face_error(where, img.shape, ranked, cfg.max_unexplained_start)
        (_, face, _, start), fallback = fdetect.choose_start(ranked, faces)
    if start is not None:
        p0 = Params(start.pose.copy(), start.light.copy(), start.shape.copy(), start.texture.copy())
        init_how = (f"start from {'the detected face (' if face.votes else ''}{face}{')' if face.votes else ''}"
                    if face is not None else "given start")
        if cfg.start_search == "global":
            # a rough start: search around it on the lowest level of a wider crop (the face may
            # lie up to the grid's reach away), then crop again around what was found
            q = project_vertices(fm, p0, cam0)
            if q.shape[0] < 3:
                raise InputError(where, "the start pose puts the face outside the image")
            scrop = box_crop(q, cfg.size, cfg.search_margin)
            sobj, _ = make_objective(scrop, with_landmarks=False)
            sp = to_crop(p0, scrop)
            sobj.set_level(cfg.levels - 1, sp)
            sp, ginfo = finit.global_search(sobj, sp, lo, hi, finer=cfg.search_finer)
            p0 = to_original(sp, scrop)
            init_how = (f"{init_how}, global search ({ginfo['candidates']} candidates by NCC, "
                        f"{ginfo['refined']} refined, {ginfo.get('finer', 0)} again one level finer, "
                        f"score {ginfo['score']:.3g})")
    elif lm_pts is not None:
        whole = Crop(0.0, 0.0, float(max(W, H)), max(W, H))          # scale 1: original pixels
        lobj = Objective(None, [], bands, cam0, fm, lm_pts, lm_idx, weights, jaw=cfg.jaw_landmarks)
        lobj.use_photo = False
        candidates = finit.from_landmarks(lobj, base)
        p0, init_lm_cost = candidates[0]
        init_how = f"pose from {lm_idx.size} landmarks"
        del whole
    else:
        # face_detect = "off": a face that fills the image is searched for
        crop = whole_image_crop(W, H, cfg.size)
        obj, ccam = make_objective(crop, with_landmarks=False)
        obj.set_level(cfg.levels - 1, to_crop(base, crop))
        pc, score = finit.coarse_search(obj, to_crop(base, crop), ccam)
        if cfg.light_search:
            pc, _, _ = finit.search_light(obj, pc, cfg.optimizer == "nlopt")
        obj.choose_support(pc)
        pc, _, _ = levenberg_marquardt(obj.evaluate, pc, finit.POSE_COLS, typical_scales(pc), lo, hi, 10)
        p0 = to_original(pc, crop)
        init_how = f"coarse search over the whole image (unexplained variance {score:.3f})"
    timings["init"] = time.perf_counter() - t0

    # ---- crop and pyramid -----------------------------------------------------------------
    t0 = time.perf_counter()
    q = project_vertices(fm, p0, cam0)
    if q.shape[0] < 3:
        raise InputError(where, "the initial pose puts the face outside the image")
    crop = box_crop(q, cfg.size, cfg.crop_margin)
    obj, ccam = make_objective(crop)
    p = to_crop(p0, crop)
    timings["crop"] = time.perf_counter() - t0

    # ---- light ----------------------------------------------------------------------------
    t0 = time.perf_counter()
    obj.set_level(cfg.levels - 1, p)
    if obj.support.sum() < 20:
        raise InputError(where, "no face where the landmarks say: the initial model covers no photo pixels")
    if cfg.light_search:
        p, _, _ = finit.search_light(obj, p, cfg.optimizer == "nlopt")
    if start is None and lm_pts is not None and len(candidates) > 1 and cfg.light_search:
        # mirror-ambiguous landmark poses: the one the photo explains best (after its own light search)
        scored = []
        for k, (pk, _) in enumerate(candidates):
            if k == 0:
                pk = p
            else:
                pk = to_crop(pk, crop)
                obj.choose_support(pk)
                pk, _, _ = finit.search_light(obj, pk, cfg.optimizer == "nlopt")
            obj.choose_support(pk)
            scored.append((obj.evaluate(pk, np.zeros(0, np.int64), jac=False).parts["photo"], k, pk))
        _, k, p = min(scored, key=lambda t: t[0])
        init_how += f" (landmark solution {k + 1} of {len(candidates)}, by the photometric cost)"
    if start is not None and cfg.start_search in ("cost", "ncc"):
        p, _ = finit.ncc_search(obj, p) if cfg.start_search == "ncc" else finit.local_search(obj, p)
        if cfg.light_search:
            obj.choose_support(p)
            p, _, _ = finit.search_light(obj, p, cfg.optimizer == "nlopt")
    timings["light_search"] = time.perf_counter() - t0

    # ---- schedule, coarse to fine -----------------------------------------------------------
    obj.adaptive_sigma = cfg.adaptive_sigma
    obj.blob_px, obj.blob_keep = cfg.blob_px, cfg.blob_keep
    stages, costs = [], []
    n_iter = n_eval = 0
    amb, tex_solved = None, False
    best = (np.inf, p)
    for level in range(cfg.levels - 1, -1, -1):
        # the wide-outlier trim (objective.py) once the lowest level has placed the face: the
        # start searches and the lowest level's misfit (a wrong turn or shift) is a wide patch
        # by construction, and the pose's signal
        obj.blob_trim = cfg.blob_trim if level < cfg.levels - 1 or cfg.levels == 1 else 0.0
        obj.set_level(level, p)
        if level == cfg.levels - 1 and cfg.pose_rounds:
            # the basin: pose alone, the support re-chosen each round, until the pose settles
            cols = _columns("pose", p, fm, cfg, channels)
            for rnd in range(cfg.pose_rounds):
                ts = time.perf_counter()
                tc = time.process_time()
                obj.choose_support(p)
                x_before = p.to_vector()
                p, ev, tr = levenberg_marquardt(obj.evaluate, p, cols, typical_scales(p), lo, hi, 8, cfg.lm_rtol,
                                                max_reject=cfg.max_reject)
                n_iter += len(tr.costs) - 1 + tr.rejected
                n_eval += tr.evaluations
                costs += tr.costs[1:]
                moved = np.abs((p.to_vector() - x_before) / typical_scales(p))[cols].max()
                stages.append({"level": level, "size": obj.levels[level].camera.width, "sweep": -1,
                               "step": f"pose round {rnd}", "iterations": len(tr.costs) - 1 + tr.rejected,
                               "evaluations": tr.evaluations, "stop": tr.stop, "cost": ev.cost,
                               "seconds": time.perf_counter() - ts, "cpu_seconds": time.process_time() - tc})
                if moved < 0.2:
                    break
        prev_sweep = None
        for sweep in range(cfg.max_sweeps if level else min(cfg.max_sweeps, cfg.fine_sweeps)):
            for step, iters in zip(cfg.schedule, cfg.iterations):
                ts, tc = time.perf_counter(), time.process_time()
                obj.choose_support(p)
                parts = step.split("+")
                info = {"level": level, "size": obj.levels[level].camera.width, "sweep": sweep, "step": step}
                if "texture" in parts and L:
                    amb = ambient_ratio(obj, p)
                    info["ambient_ratio"] = amb
                    if amb >= cfg.texture_min_ambient_ratio:
                        tcols = _columns("texture", p, fm, cfg, channels)
                        ev = obj.evaluate(p, tcols)
                        n_eval += 1
                        # E is quadratic in the texture coefficients: one exact solve (no damping)
                        x = p.to_vector()
                        x[tcols] = np.clip(x[tcols] - np.linalg.solve(ev.A, ev.b), lo[tcols], hi[tcols])
                        pt = p.from_vector(x)
                        et = obj.evaluate(pt, tcols, jac=False)
                        n_eval += 1
                        if np.isfinite(et.cost) and et.cost < ev.cost:
                            p, tex_solved = pt, True
                            costs.append(et.cost)
                        info["texture"] = "solved" if tex_solved else "solve did not lower the cost"
                    else:
                        info["texture"] = f"skipped (ambient ratio {amb:.2f} < {cfg.texture_min_ambient_ratio})"
                    parts = [s for s in parts if s != "texture"]
                cols = _columns("+".join(parts), p, fm, cfg, channels) if parts else np.zeros(0, np.int64)
                if cols.size:
                    sc = typical_scales(p)
                    if cfg.optimizer == "nlopt":
                        p, ev, tr = nlopt_refine(obj.evaluate, p, cols, sc, lo, hi, 3 * iters)
                    else:
                        p, ev, tr = levenberg_marquardt(obj.evaluate, p, cols, sc, lo, hi, iters, cfg.lm_rtol,
                                                                max_reject=cfg.max_reject)
                    n_iter += len(tr.costs) - 1 + tr.rejected
                    n_eval += tr.evaluations
                    costs += tr.costs[1:] if cfg.optimizer == "lm" else tr.costs
                    info.update(iterations=len(tr.costs) - 1 + tr.rejected, rejected=tr.rejected,
                                evaluations=tr.evaluations, stop=tr.stop, cost=ev.cost, parts=ev.parts)
                    if tr.nonfinite:
                        flags.append(f"level {level} {step}: {tr.nonfinite} non-finite or exploding trial "
                                     "cost(s) (steps rejected, best parameters kept)")
                    cost_now = ev.cost
                else:
                    cost_now = obj.evaluate(p, np.zeros(0, np.int64), jac=False).cost
                    info["cost"] = cost_now
                info["seconds"] = time.perf_counter() - ts
                info["cpu_seconds"] = time.process_time() - tc
                stages.append(info)
            if prev_sweep is not None and prev_sweep - cost_now < cfg.sweep_rtol * abs(prev_sweep):
                break
            prev_sweep = cost_now
        if level == 0:
            best = (cost_now, p)
    timings["schedule"] = sum(s["seconds"] for s in stages)
    p = best[1]
    final = obj.evaluate(p, np.zeros(0, np.int64), jac=False)
    if not np.isfinite(final.cost):
        flags.append("final cost is not finite")
    orig = to_original(p, crop)
    lm_obj = Objective(None, [], bands, cam0, fm, np.zeros((68, 2)), np.arange(68), weights, jaw=cfg.jaw_landmarks)
    lm2d = lm_obj.landmark_residual(orig)[0]
    if no_landmarks:                        # no landmarks: is the result a face where the detector saw one?
        unexplained = fdetect.unexplained_variance(obj, p)
        notes.append(f"the fitted face leaves {unexplained:.3f} of the photo's variance over it unexplained "
                     f"(1 - NCC² at {obj.levels[obj.level].camera.width} px; flagged above {cfg.max_unexplained})")
        found = fdetect.check_fit(lm2d, face if face is not None and face.votes else None, unexplained,
                                  max_unexplained=cfg.max_unexplained)
        flags += found
        if found and fallback is not None and not (face is not None and face.votes >= fdetect.MIN_VOTES):
            # flagged, from a weak start: the fit from the next start replaces it when that passes the
            # checks (never a well-detected face's: on real photos the photometric fit explains the
            # photo better from wrong starts too, e.g. takeo padded: the whole image's fit, NME 343 %)
            alt = fit_image(image, fm, cfg, start=fallback[3], where=where)
            aobj, _ = make_objective(alt.crop, with_landmarks=False)
            aobj.set_level(0, alt.crop_params)
            au = fdetect.unexplained_variance(aobj, alt.crop_params)
            fb = fallback[1]
            if not alt.flags and not fdetect.check_fit(alt.landmarks2d, fb if fb.votes else None, au,
                                                       max_unexplained=cfg.max_unexplained):
                alt.init = f"start from {fb} (the fit from {face} was flagged: {'; '.join(found)}), " + \
                    alt.init.replace("given start, ", "")
                alt.notes = notes + alt.notes + [f"the fitted face leaves {au:.3f} of the photo's variance over it "
                                                 f"unexplained (1 - NCC² at {cfg.size} px)"]
                alt.timings["total"] = time.perf_counter() - t_all
                return alt
            notes.append(f"the retry from {fb} was flagged too (1 - NCC² {au:.3f}); kept the first fit")
    timings["total"] = time.perf_counter() - t_all
    res = FitResult(orig, cam0, crop, p, final.cost, costs, stages, lm2d, flags, timings, bands, n_iter, n_eval,
                    amb, tex_solved, init_lm_cost, dict(obj.calls))
    res.init, res.notes = init_how, notes
    res.jaw_landmarks = cfg.jaw_landmarks
    res.final_parts = final.parts
    return res
