"""Initialisation without hands (paper §3.3 fitted "in a handheld fashion" from a hand-set
pose and light; here it is automatic).

* **From 2D landmarks** (all 68 or any subset of at least 4): the pose that best projects
  the model's mean landmarks onto them (Levenberg-Marquardt on the landmark term from a
  frontal start at the distance the points' spread implies, best of yaw -35°, 0°, +35°),
  then pose and identity together (the identity with its Gaussian prior, so a few points
  move it little: a MAP estimate), for any number of points.
* **Without landmarks**: the start from the detected face's box (``facepipe.fit.detect``),
  searched around as a rough start is (below); with ``face_detect = "off"`` instead
  a coarse search at the lowest pyramid level over face position
  (5 x 5 grid over the image), size (3 distances) and yaw (-20°, 0°, +20°); each candidate is
  scored by the fraction of the sample's variance over the candidate's silhouette that the
  model leaves unexplained after the best non-negative light intensities (a flat or cluttered
  region explains badly, the face explains well), then the best is refined.
* **Around a rough start** (``fit_image(start=...)``, ``start_search = "global"``, the
  default): ``global_search`` on the lowest level of a wider crop (``search_margin``): a
  yaw x tx x ty grid (±20° by 10°, ±30 mm by 15 mm) scored by NCC, the best candidate of each
  yaw plus the next best refined by pose+light LM (light direction searched, intensities
  solved linearly), then seeds along the turn/shift ridge either side of the winner refined
  too; the lowest photometric cost per support pixel wins (each over its own silhouette, at
  the same level, light refitted); the best three distinct ones are then refined again one
  level finer, where the lowest such cost wins (a multi-start: the lowest level's cost has
  local minima). ``"cost"`` is the older single-grid local search.
* **Light**: for each direction of a 5 x 3 grid (azimuth -60°..60°, elevation -15°..45°) the
  ambient, diffuse and specular intensities enter the image linearly, so their best
  non-negative values come from one evaluation's 3 x 3 normal equations; the best direction
  wins. With ``optimizer = "nlopt"`` the direction is then refined by a bounded
  derivative-free search (NLopt BOBYQA) over (azimuth, elevation) with the same inner solve.
"""

from __future__ import annotations

import numpy as np

from facepipe.errors import InputError
from facepipe.fit.lm import levenberg_marquardt
from facepipe.fit.objective import Objective, bounds, typical_scales
from facepipe.render import Camera, Params
from facepipe.render.geometry import F_AXES, euler

POSE_COLS = np.arange(6)
INTENSITY_COLS = np.array([9, 10, 11])
POSE_LIGHT_COLS = np.array([0, 1, 2, 3, 4, 5, 7, 8, 9, 10, 11])


def frontal_guess(fm, obs: np.ndarray, idx: np.ndarray, camera: Camera, base: Params) -> Params:
    """A frontal pose whose mean landmarks ``idx`` have the centroid and spread of ``obs`` (n,2) px."""
    X = fm.landmarks_mean[idx] @ F_AXES.T
    c3, c2 = X.mean(axis=0), obs.mean(axis=0)
    s3 = np.sqrt(((X[:, :2] - c3[:2]) ** 2).sum(axis=1).mean())
    s2 = np.sqrt(((obs - c2) ** 2).sum(axis=1).mean())
    if s2 < 1e-6:
        raise InputError(None, "the landmarks all lie on one point", "landmarks")
    f = base.pose[6]
    if camera.is_weak:
        tz = 600.0
        f = s2 / s3
        tx, ty = (c2[0] - camera.cx) / f - c3[0], (c2[1] - camera.cy) / f - c3[1]
    else:
        zc = f * s3 / s2
        tx = (c2[0] - camera.cx) * zc / f - c3[0]
        ty = (c2[1] - camera.cy) * zc / (f * camera.fy / camera.fx) - c3[1]
        tz = zc - c3[2]
    pose = np.array([0.0, 0.0, 0.0, tx, ty, tz, f])
    return Params(pose, base.light.copy(), np.zeros_like(base.shape), np.zeros_like(base.texture))


def from_landmarks(obj: Objective, base: Params, fit_identity: bool = True, iterations: int = 30,
                   ambiguity: float = 3.0):
    """Pose, then pose and identity (when ``fit_identity`` and the model has identity modes;
    the identity with its prior, also from as few as 4-5 points: with the mean shape alone a
    face whose proportions differ from the mean's turns the pose to make up for them) from
    ``obj``'s landmark term alone, from yaw starts -35°, 0°, +35°. Returns a list of (Params,
    landmark-only cost), best first: the distinct solutions (yaw 5° or more apart) whose cost
    is within ``ambiguity`` x the best's plus 1 (a few nearly coplanar points leave the sign
    of a turn ambiguous; the photometric cost decides between them)."""
    fm, obs, idx = obj.fm, obj.lm_obs, obj.lm_idx
    if idx is None or idx.size < 4:
        raise InputError(None, f"pose from landmarks needs at least 4 points, got {0 if idx is None else idx.size}",
                         "landmarks")
    use_photo, use_guard = obj.use_photo, obj.use_guard
    obj.use_photo = obj.use_guard = False          # the points against the priors alone (no guard)
    try:
        start = frontal_guess(fm, obs, idx, obj.fine_camera, base)
        lo, hi = bounds(start, 3)
        found = []
        for yaw in (-0.6, 0.0, 0.6):
            p = Params(start.pose.copy(), start.light, start.shape, start.texture)
            p.pose[1] = yaw
            p, ev, _ = levenberg_marquardt(obj.evaluate, p, POSE_COLS, typical_scales(p), lo, hi, iterations,
                                           rtol=1e-7)
            if fit_identity and fm.n_identity > 0:
                cols = np.concatenate([POSE_COLS, 14 + np.arange(fm.n_identity)])
                p, ev, _ = levenberg_marquardt(obj.evaluate, p, cols, typical_scales(p), lo, hi, iterations,
                                               rtol=1e-7)
            found.append((p, ev.cost))
    finally:
        obj.use_photo, obj.use_guard = use_photo, use_guard
    found.sort(key=lambda pc: pc[1])
    out = []
    for p, c in found:
        if c <= ambiguity * found[0][1] + 1.0 and all(abs(p.pose[1] - q.pose[1]) > np.radians(5) for q, _ in out):
            out.append((p, c))
    return out


def solve_intensities(obj: Objective, params: Params):
    """The best non-negative (ambient, diffuse, specular) for the rest of ``params`` fixed
    (the image is linear in them): (Params, cost)."""
    ev = obj.evaluate(params, INTENSITY_COLS)
    x = params.to_vector()
    free = np.ones(3, bool)
    for _ in range(3):
        d = np.zeros(3)
        A, b = ev.A[np.ix_(free, free)], ev.b[free]
        d[free] = -np.linalg.lstsq(A + 1e-12 * np.eye(free.sum()) * max(np.trace(A), 1e-12), b, rcond=None)[0]
        new = x[INTENSITY_COLS] + d
        if (new >= 0).all():
            break
        free &= new > 0
        if not free.any():
            d = -x[INTENSITY_COLS]
            break
    new = np.maximum(x[INTENSITY_COLS] + d, 0.0)
    d = new - x[INTENSITY_COLS]
    cost = ev.cost + 2 * ev.b @ d + d @ ev.A @ d               # exact: E is quadratic in them
    x[INTENSITY_COLS] = new
    return params.from_vector(x), float(cost)


def search_light(obj: Objective, params: Params, use_nlopt: bool = False, max_eval: int = 30):
    """Light direction by grid (and optionally NLopt BOBYQA) with intensities solved inside:
    (Params, cost, evaluations)."""
    best, n = None, 0
    for az in np.radians([-60, -30, 0, 30, 60]):
        for el in np.radians([-15, 15, 45]):
            x = params.to_vector()
            x[7], x[8] = az, el
            p, c = solve_intensities(obj, params.from_vector(x))
            n += 1
            if best is None or c < best[1]:
                best = (p, c)
    if use_nlopt:
        import nlopt

        p0 = best[0]
        found = {"p": best[0], "c": best[1]}

        def f(z, grad):
            x = p0.to_vector()
            x[7], x[8] = z
            p, c = solve_intensities(obj, p0.from_vector(x))
            if c < found["c"]:
                found["p"], found["c"] = p, c
            return c if np.isfinite(c) else 1e30

        opt = nlopt.opt(nlopt.LN_BOBYQA, 2)
        opt.set_lower_bounds([-np.radians(85), -np.radians(60)])
        opt.set_upper_bounds([np.radians(85), np.radians(75)])
        opt.set_initial_step([np.radians(10), np.radians(10)])
        opt.set_min_objective(f)
        opt.set_maxeval(max_eval)
        opt.set_xtol_abs(np.radians(0.5))
        try:
            opt.optimize(p0.to_vector()[7:9])
        except (nlopt.RoundoffLimited, RuntimeError, ValueError):
            pass
        n += opt.get_numevals()
        best = (found["p"], found["c"])
    return best[0], best[1], n


def unexplained(obj: Objective, params: Params) -> float:
    """1 - R^2 of the best non-negative light intensities over the silhouette at ``params``."""
    obj.choose_support(params)
    S = obj.support
    if S.sum() < 20:
        return np.inf
    _, c = solve_intensities(obj, params)
    lev = obj.levels[obj.level]
    t = lev.target[S] if obj.device_path else lev.target_bands[S]
    var = float(((t - t.mean(axis=0)) ** 2).sum())
    return (c / obj._norm) / max(var, 1e-12)


def coarse_search(obj: Objective, base: Params, camera: Camera, face_width_mm: float = 140.0):
    """Face position, size and yaw over the whole (coarsest-level) image: (Params, score)."""
    # the crop's edge in ``camera``'s (finest-level) pixels, the units of f = base.pose[6] and of
    # the grid's u, v (dividing by the level's scale 2^-l made every candidate face 2^l too big)
    side = max(camera.width, camera.height)
    f = base.pose[6]
    best = None
    for frac in (0.3, 0.45, 0.65):
        tz = f * face_width_mm / (frac * side)
        for gy in np.linspace(0.25, 0.75, 5):
            for gx in np.linspace(0.25, 0.75, 5):
                u, v = gx * camera.width, gy * camera.height
                tx = (u - camera.cx) * tz / f
                ty = (v - camera.cy) * tz / (f * camera.fy / camera.fx)
                for yaw in np.radians([-20, 0, 20]):
                    x = base.to_vector()
                    x[:6] = [0, yaw, 0, tx, ty + 15.0, tz]
                    p = base.from_vector(x)
                    s = unexplained(obj, p)
                    if best is None or s < best[1]:
                        best = (p, s)
    return best


def ncc_score(obj: Objective, params: Params, min_pixels: int = 30) -> float:
    """Normalised cross-correlation (all channels together) between the model and the sample
    over the model's silhouette eroded by 1 px, inside the photo; -1 when it covers fewer
    than ``min_pixels``. Invariant to the light's gain and offset."""
    from scipy.ndimage import binary_erosion as erode

    lev = obj.levels[obj.level]
    obj.r.camera = lev.camera
    out = obj.r.render(obj.level_params(params))
    obj.calls["render"] += 1
    S = erode(out.mask, np.ones((3, 3), bool)) & lev.valid
    if S.sum() < min_pixels:
        return -1.0
    m, t = out.image[S].astype(np.float64).ravel(), lev.target[S].astype(np.float64).ravel()
    m, t = m - m.mean(), t - t.mean()
    den = np.sqrt((m @ m) * (t @ t))
    return float(m @ t / den) if den > 0 else -1.0


def _pose_grid(params: Params, yaw_deg, shift_mm):
    """The poses of the grid yaw (deg) x ty (mm) x tx (mm) added to ``params`` (pose[1],
    pose[4], pose[3]), in that loop order (yaw outermost): a generator of Params."""
    for yaw in np.radians(yaw_deg):
        for dy in shift_mm:
            for dx in shift_mm:
                x = params.to_vector()
                x[1] += yaw
                x[3] += dx
                x[4] += dy
                yield params.from_vector(x)


def _grid_best(params: Params, yaw_deg, shift_mm, score, maximize: bool):
    """Best of the :func:`_pose_grid` poses by ``score(Params) -> float``, highest when
    ``maximize`` else lowest (the first of equal scores kept): (Params, score)."""
    best = None
    for p in _pose_grid(params, yaw_deg, shift_mm):
        c = score(p)
        if best is None or (c > best[1] if maximize else c < best[1]):
            best = (p, c)
    return best


def ncc_search(obj: Objective, params: Params, yaw_deg=(-20, -10, 0, 10, 20), shift_mm=(-30, -15, 0, 15, 30)):
    """Best pose on a grid around ``params`` (yaw, tx, ty) by ``ncc_score``: (Params, score)."""
    return _grid_best(params, yaw_deg, shift_mm, lambda p: ncc_score(obj, p), maximize=True)


def local_search(obj: Objective, params: Params, yaw_deg=(-20, -10, 0, 10, 20), shift_mm=(-30, -15, 0, 15, 30)):
    """Best pose on a grid around ``params`` (yaw, tx, ty) at the current level, for a start
    that is only roughly right: the support is the start's silhouette dilated by the largest
    shift, so every candidate is scored on the same pixels (off-face pixels count with the
    model's background 0, so a face over background that does not look like it loses).
    Returns (Params, cost)."""
    from scipy.ndimage import binary_dilation

    lev = obj.levels[obj.level]
    obj.r.camera = lev.camera
    mask = obj.r.render(obj.level_params(params)).mask
    reach = int(np.ceil(max(abs(s) for s in shift_mm) * lev.camera.fx / max(params.pose[5], 1.0)))
    obj.support = binary_dilation(mask, np.ones((3, 3), bool), iterations=max(reach, 1)) & lev.valid
    ring = obj.support & ~mask
    obj.set_background(np.median(lev.target[ring], axis=0) if ring.sum() >= 8 else obj.background)
    return _grid_best(params, yaw_deg, shift_mm, lambda p: obj.evaluate(p, np.zeros(0, np.int64), jac=False).cost,
                      maximize=False)


def _distinct(cands, yaw_sep: float, shift_sep_mm: float, keep: int):
    """The best ``keep`` of ``cands`` [(score, Params)] (higher first) at least ``yaw_sep`` rad
    or ``shift_sep_mm`` apart from every one kept before."""
    out = []
    for s, p in sorted(cands, key=lambda t: -t[0]):
        if all(abs(p.pose[1] - q.pose[1]) >= yaw_sep or np.abs(p.pose[3:5] - q.pose[3:5]).max() >= shift_sep_mm
               for _, q in out):
            out.append((s, p))
        if len(out) == keep:
            break
    return out


def refined_score(obj: Objective, params: Params, lo, hi, rounds: int = 4, iterations: int = 8):
    """Pose-only LM at the current level from ``params`` with the intensities solved
    linearly first and the support re-chosen each round; returns (Params, score) with score
    the photometric cost per support pixel over the refined pose's own (untrimmed)
    silhouette with its intensities solved again: the cost of trial steps compares within a
    candidate (fixed support per round) and the score across candidates (a mean over each
    one's own face pixels, all at the same level, light refitted)."""
    p = params
    for r in range(rounds):
        obj.choose_support(p)
        if r % 2 == 0:
            p, _, _ = search_light(obj, p)
        p, _, _ = levenberg_marquardt(obj.evaluate, p, POSE_LIGHT_COLS, typical_scales(p), lo, hi, iterations,
                                      1e-3, max_reject=3)
    trim, obj.trim = obj.trim, 0.0
    try:
        obj.choose_support(p)
    finally:
        obj.trim = trim
    if obj.support.sum() < 20:
        return p, np.inf
    p, c = solve_intensities(obj, p)
    return p, obj.evaluate(p, np.zeros(0, np.int64), jac=False).parts.get("photo", c)


def turned_about_face(fm, params: Params, axis: int, angle: float) -> Params:
    """``params`` with pose angle ``axis`` (0: pitch, the nod; 1: yaw) changed by ``angle``
    (rad) and the translation moved so that the centroid of the model's mean landmarks stays
    where it was in the camera frame: the head turned about its face instead of about the
    model's origin (which lies behind the face), the move a photo barely tells from a shift."""
    c = np.asarray(fm.landmarks_mean, np.float64).mean(axis=0)
    x = params.to_vector()
    R0 = euler(x[:3])[0] @ F_AXES
    x[axis] += angle
    R1 = euler(x[:3])[0] @ F_AXES
    x[3:6] += R0 @ c - R1 @ c
    return params.from_vector(x)


def global_search(obj: Objective, params: Params, lo, hi, yaw_deg=(-20, -10, 0, 10, 20),
                  shift_mm=(-30, -15, 0, 15, 30), keep: int = 4, rounds: int = 4, iterations: int = 8,
                  ridge_deg: float = 8.0, ridge_mm_per_deg: float = 2.2, finer: int = 3, finer_rounds: int = 3,
                  nod_deg: float = 12.0):
    """Coarse-to-fine pose search around a rough ``params`` at the current (lowest) level.

    1. every yaw offset x tx offset x ty offset of the grid is scored by ``ncc_score`` (one
       render each; invariant to the light's gain and offset, over the candidate's own
       eroded silhouette, so no assumption about the background);
    2. the ``keep`` best distinct candidates (10° or 10 mm apart) are refined by
       ``refined_score`` (pose LM with the light's intensities solved linearly);
    3. seeds either side of the winner along the two ridges where a turn trades against a
       shift are refined too: yaw +-``ridge_deg`` with tx -+``ridge_mm_per_deg`` per degree,
       and the nod +-``nod_deg`` turned about the face (``turned_about_face``; 0: off); the
       lowest refined score wins (ties to the better NCC);
    4. multi-start (``finer`` > 0, when the objective has a finer level): the ``finer`` best
       distinct refined candidates (5° or 5 mm apart) are refined again by ``refined_score``
       one pyramid level finer (``finer_rounds`` rounds; the lowest level's cost has local
       minima where a wrong turn and shift explain the blurred face about as well), and the
       lowest score there wins; the objective is left at the level it came at.
    Scale (tz) is not gridded: the refinement moves it. Returns (Params, info dict)."""
    cands = [(ncc_score(obj, p), p) for p in _pose_grid(params, yaw_deg, shift_mm)]
    # the best of each yaw (a wrong yaw with a compensating shift scores nearly as well as the
    # right one, so the plain top few tend to lie along that ridge), then the best others
    top = []
    for yaw in np.radians(yaw_deg):
        row = [c for c in cands if abs(c[1].pose[1] - params.pose[1] - yaw) < 1e-9]
        top.append(max(row, key=lambda t: t[0]))
    rest = [c for c in cands if not any(c[1] is t[1] for t in top)]
    top += _distinct(rest, np.radians(10) - 1e-9, 10.0, keep)[:max(0, keep - len(top))]
    refined = []
    for s, p in top:
        q, c = refined_score(obj, p, lo, hi, rounds, iterations)
        refined.append((c, -s, q))
    refined.sort(key=lambda t: (t[0], t[1]))
    # a turn and a sideways shift trade against each other (about ridge_mm_per_deg): the winner
    # may sit on the ridge short of the face; seeds along the ridge either side of it, refined
    c, s, best = refined[0]
    for sgn in (-1.0, 1.0):
        x = best.to_vector()
        x[1] += sgn * np.radians(ridge_deg)
        x[3] += sgn * ridge_deg * ridge_mm_per_deg * (1 if x[5] > 0 else -1)
        q, cq = refined_score(obj, best.from_vector(x), lo, hi, rounds, iterations)
        refined.append((cq, -s, q))
    # the grid holds the nod (pitch) at the start's, and a nod traded against a vertical shift
    # explains the blurred face about as well: seeds turned up and down about the face from the
    # winner so far (the yaw ridge's seeds included); the better one replaces the winner (so the
    # finer multi-start still gets distinct turns and shifts, not three nods of one candidate)
    refined.sort(key=lambda t: (t[0], t[1]))
    c, s, best = refined[0]
    for sgn in ((-1.0, 1.0) if nod_deg else ()):
        q, cq = refined_score(obj, turned_about_face(obj.fm, best, 0, sgn * np.radians(nod_deg)), lo, hi, rounds,
                              iterations)
        if cq < refined[0][0]:
            refined[0] = (cq, -s, q)
    refined.sort(key=lambda t: (t[0], t[1]))
    c, s, best = refined[0]
    info = {"candidates": len(cands), "refined": len(refined), "ncc": -s, "score": c,
            "scores": [float(r[0]) for r in refined]}
    level = obj.level
    if finer > 0 and level > 0:
        tops = _distinct([(-r[0], r[2]) for r in refined if np.isfinite(r[0])], np.radians(5), 5.0, finer)
        obj.set_level(level - 1, best)
        try:
            fine = sorted((refined_score(obj, q, lo, hi, finer_rounds, iterations) for _, q in tops),
                          key=lambda t: t[1])
        finally:
            obj.set_level(level, best)
        best, c = fine[0]
        info.update(finer=len(fine), finer_scores=[float(f[1]) for f in fine], score=c)
    return best, info
