"""Benchmarks of the fit (issue 11): speed at 256², analytic vs numeric Jacobian, recovery on
the synthetic photographs (their truth JSON), NME on the real photos from 5 landmarks, and
the band/pyramid study.

Records: fit_s_256, fit_iteration_ms_256, fit_speedup_analytic_vs_numeric (and _cpu: by CPU time),
fit_synth_pose_err_deg, fit_synth_trans_err_mm, fit_synth_light_err_deg,
fit_synth_shape_rms_mm, fit_synth_success_pct, fit_synth_trans_xy_err_mm, fit_synth_depth_err_mm,
fit_synth_size_err_pct, fit_synth_depth_scaled_err_mm, fit_synth_shape_rms_scale_free_mm (the
translation error is almost all depth, the scale-depth ambiguity: ``scale_depth``),
fit_synth_occluded_{trans_err_mm,shape_rms_mm,light_err_deg,pose_err_deg} (the same fits with a dark
fringe of hair pasted over the brows, ``fringe_occluder``; context: the same without the
wide-outlier trim), fit_real_nme_pct,
fit_real_nme_landmark_only_pct (with the fit stages' model, the trained one of build/model; the
same two with the ICT-derived model: fit_real_nme_ict_pct, fit_real_nme_landmark_only_ict_pct),
fit_nlopt_* and fit_study_* (per band set and pyramid). The synthetic records fit the ICT-derived
model the synthetic images were rendered from (in-model).
Landmark errors use the fit's own landmark definition (``FitConfig.jaw_landmarks``): with
"contour" the synthetic images' true jaw points are marched at their true parameters
(``true_landmarks``), not the fixed vertices of their .pts.
The inputs are a build's synth_images/ and photos/ (:func:`facepipe.bench.build_dir`) and
the synth_albedo texture there.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path

import numpy as np

from facepipe import PROJECT_ROOT
from facepipe.bench import build_dir
from facepipe.fit.contour import MARCH

SUBSET5 = [36, 45, 30, 48, 54]
ICT = PROJECT_ROOT / "data" / "ict-face" / "ict_face_lite.npz"


def load_model(build: Path, n_identity: int = 8):
    from facepipe.fit import load_fit_model

    tex = build / "synth" / "albedo.npz"
    return load_fit_model(ICT, tex if tex.exists() else None, n_identity)


def stage_model(build: Path):
    """The model the fit stages use by default (build/model/model.npz, the model stage's
    trained identity/expression/texture model, loaded as ``facepipe.stages.fit`` does with the
    stage's default counts), or None when the model stage has not run in ``build``."""
    from facepipe.stages.fit import model_for

    path = build / "model" / "model.npz"
    return model_for(path, None, {}) if path.is_file() else None


def rotation_error_deg(a, b) -> float:
    from facepipe.render.geometry import euler

    Ra, Rb = euler(np.asarray(a[:3]))[0], euler(np.asarray(b[:3]))[0]
    c = (np.trace(Ra.T @ Rb) - 1) / 2
    return float(np.degrees(np.arccos(np.clip(c, -1, 1))))


def light_error_deg(a, b) -> float:
    from facepipe.render.geometry import light_direction

    la, lb = light_direction(a[0], a[1])[0], light_direction(b[0], b[1])[0]
    return float(np.degrees(np.arccos(np.clip(la @ lb, -1, 1))))


def shape_rms_mm(fm, a, b) -> float:
    """RMS (mm) over the rendered face's vertices of the shape difference (model frame)."""
    d = np.tensordot(np.asarray(a) - np.asarray(b), fm.render.shape_modes[:len(a)], axes=1)
    return float(np.sqrt((d ** 2).sum(axis=1).mean()))


def face_size_mm(fm, shape) -> float:
    """RMS distance (mm) of the face's vertices (model frame, identity ``shape``) from their centroid."""
    X = fm.render.mean + np.tensordot(np.asarray(shape, float), fm.render.shape_modes[:len(shape)], axes=1)
    return float(np.sqrt(((X - X.mean(axis=0)) ** 2).sum(axis=1).mean()))


def scale_depth(fm, fitted_pose, fitted_shape, true_pose, true_shape) -> dict:
    """The monocular scale-depth ambiguity: a face s times larger and s times farther gives
    nearly the same image (s X + s t = the same camera rays; only perspective cues differ).
    size_ratio s = fitted / true face size (``face_size_mm``); depth_err_mm: tz_fit - tz_true
    (signed); depth_scaled_err_mm: |tz_fit / s - tz_true|, the depth error a correctly sized
    face would have; shape_rms_scale_free_mm: the shape error (RMS over the vertices, model
    frame) with both centroids at the origin and the fitted face scaled by 1/s."""
    s = face_size_mm(fm, fitted_shape) / face_size_mm(fm, true_shape)
    A = fm.render.mean + np.tensordot(np.asarray(fitted_shape, float), fm.render.shape_modes[:len(fitted_shape)], 1)
    B = fm.render.mean + np.tensordot(np.asarray(true_shape, float), fm.render.shape_modes[:len(true_shape)], 1)
    A, B = (A - A.mean(axis=0)) / s, B - B.mean(axis=0)
    return {"size_ratio": s, "depth_err_mm": float(fitted_pose[5] - true_pose[5]),
            "depth_scaled_err_mm": float(abs(fitted_pose[5] / s - true_pose[5])),
            "shape_rms_scale_free_mm": float(np.sqrt(((A - B) ** 2).sum(axis=1).mean()))}


def synth_items(build: Path, n: int | None = None):
    items = sorted(p.stem for p in (build / "synth_images").glob("*.json"))
    return items[:n] if n else items


def true_landmarks(fm, truth: dict, jaw: str = "contour") -> np.ndarray:
    """The 68 landmarks (68,2) 0-based px of a synthetic image at its true parameters, by the
    fit's landmark definition ``jaw``: "fixed" (the model's landmark vertices, = the image's
    .pts) or "contour" (the jaw points marched to the outline, ``facepipe.fit.contour``)."""
    from facepipe.fit.objective import Objective
    from facepipe.render import Camera, Params

    c = truth["camera"]
    cam = Camera(int(c["width"]), int(c["height"]), float(c["fx"]), float(c["fy"]), float(c["cx"]), float(c["cy"]),
                 c.get("model", "pinhole"))
    p = Params(np.array(truth["pose"], float), np.array(truth["light"], float), np.array(truth["shape"], float),
               np.zeros(fm.render.n_texture))
    obj = Objective(None, [], ("R", "G", "B"), cam, fm, np.zeros((68, 2)), np.arange(68), jaw=jaw)
    return obj.landmark_residual(p)[0] - 0.5


def synth_errors(fm, res, truth: dict, pts68: np.ndarray, jaw: str = "contour") -> dict:
    """Recovery errors of one fit; the landmark error against the true landmarks of the fit's
    own definition ``jaw`` (marched contour jaw points are visible by construction)."""
    p = res.params
    vis = np.array(truth.get("landmarks_visible", [True] * 68))
    if jaw == "contour":
        pts68 = true_landmarks(fm, truth, jaw)
        vis = vis.copy()
        vis[list(MARCH)] = True
    lm_err = np.linalg.norm(res.landmarks2d - 0.5 - pts68, axis=1)[vis]
    return {"rot_deg": rotation_error_deg(p.pose, truth["pose"]),
            "trans_mm": float(np.linalg.norm(p.pose[3:6] - np.array(truth["pose"][3:6]))),
            "trans_xy_mm": float(np.linalg.norm(p.pose[3:5] - np.array(truth["pose"][3:5]))),
            "light_deg": light_error_deg(p.light, truth["light"]),
            "shape_rms_mm": shape_rms_mm(fm, p.shape, truth["shape"]),
            "texture_rms": float(np.sqrt(np.mean((p.texture - np.array(truth["texture"][:p.texture.size])) ** 2)))
            if p.texture.size else 0.0,
            "landmark_px": float(lm_err.mean()), "seconds": res.timings["total"], "cost": res.cost,
            **scale_depth(fm, p.pose, p.shape, np.asarray(truth["pose"], float), np.asarray(truth["shape"], float))}


def fringe_occluder(img: np.ndarray, pts68: np.ndarray) -> np.ndarray:
    """``img`` (H,W,C) with a dark fringe of hair pasted over the brows and forehead (from just
    below the brows up 0.6 outer-eye-corner distances, the brows' width + 10 % each side; grey
    0.08 +- 0.04 in stripes): an occluder over a fifth to a quarter of the face; pts68 (68,2)
    0-based px."""
    iod = np.linalg.norm(pts68[36] - pts68[45])
    out = np.array(img, np.float32, copy=True)
    yy, xx = np.mgrid[0:out.shape[0], 0:out.shape[1]]
    y1 = pts68[17:27, 1].mean() + 0.05 * iod
    m = (xx >= pts68[17:27, 0].min() - 0.1 * iod) & (xx <= pts68[17:27, 0].max() + 0.1 * iod) & \
        (yy <= y1) & (yy >= y1 - 0.6 * iod)
    out[m] = (0.08 + 0.04 * np.sin(xx[m] * 1.3))[:, None]
    return out


def run_synth(fm, build: Path, items, cfg, subset=SUBSET5, start_offsets=None, occluder=None):
    """Fit each item; ``start_offsets`` (yaw rad, tx mm, ty mm) per item: start from the truth
    moved by it with no landmarks; ``occluder(img, pts68)``: the image is fitted with it pasted
    (e.g. ``fringe_occluder``). Returns a list of per-item error dicts."""
    from facepipe.fit import fit_image
    from facepipe.io import read_image, read_landmarks
    from facepipe.render import Params

    out = []
    for k, item in enumerate(items):
        d = build / "synth_images"
        truth = json.loads((d / f"{item}.json").read_text())
        img = read_image(d / f"{item}.jpg")
        lm = read_landmarks(d / f"{item}.pts")
        pts68 = np.array([lm[str(i)] for i in range(68)])
        if occluder is not None:
            img = occluder(img, pts68)
        if start_offsets is None:
            res = fit_image(img, fm, cfg, lm, subset)
        else:
            yaw, tx, ty = start_offsets[k]
            pose = np.array(truth["pose"], float)
            pose[1] += yaw
            pose[3] += tx
            pose[4] += ty
            start = Params(pose, fm_default_light(), np.zeros(fm.render.n_shape), np.zeros(fm.render.n_texture))
            res = fit_image(img, fm, cfg, None, None, start=start)
        e = synth_errors(fm, res, truth, pts68, cfg.jaw_landmarks)
        e["item"], e["result"] = item, res
        out.append(e)
    return out


def fm_default_light():
    return np.array([0.0, 0.3, 0.4, 0.6, 0.1, 10.0, 0.0])


def finest_iteration_ms(res, clock: str = "seconds") -> float:
    """ms per objective evaluation of the finest level's schedule steps, by the wall clock
    (``clock="seconds"``) or the process's CPU time (``"cpu_seconds"``: on a shared machine
    other processes' load slows the wall clock of the analytic fit's many short steps more)."""
    st = [s for s in res.stages if s["level"] == 0 and s.get("evaluations")]
    ev = sum(s["evaluations"] for s in st)
    return 1e3 * sum(s[clock] for s in st) / max(ev, 1)


def point_nme_pct(fitted: np.ndarray, annotated: np.ndarray) -> np.ndarray:
    """Per point (68,) the error of ``fitted`` (68,2; the fit's 0.5-offset pixel convention)
    against ``annotated`` (68,2; the .pts file's) in % of the annotated outer-eye-corner distance."""
    iod = np.linalg.norm(annotated[36] - annotated[45])
    return 100 * np.linalg.norm(fitted - 0.5 - annotated, axis=1) / iod


def real_nme(fm, build: Path, cfg, landmark_only: bool, detail: dict | None = None):
    """NME (% of the outer-eye-corner distance) of the 63 points not given, per photo, with the
    fit's jaw definition (``cfg.jaw_landmarks``). ``detail`` (a dict) receives, per photo, the
    NME of the jaw points (0-16 less the given) and of the inner points, and the same three for
    the other jaw definition from the same fit (``fixed`` <-> ``contour``)."""
    from facepipe.fit import fit_image
    from facepipe.fit.objective import Objective
    from facepipe.io import read_image, read_landmarks

    out = {}
    others = [i for i in range(68) if i not in SUBSET5]
    jaw = [i for i in others if i < 17]
    inner = [i for i in others if i >= 17]
    other_def = "fixed" if cfg.jaw_landmarks == "contour" else "contour"
    for pts in sorted((build / "photos").glob("*.pts")):
        img = read_image(pts.with_suffix(".png"))
        lm = read_landmarks(pts)
        P = np.array([lm[str(i)] for i in range(68)])
        c = replace(cfg, levels=1, schedule=("pose",), iterations=(0,), pose_rounds=0) if landmark_only else cfg
        if landmark_only:
            res = fit_image(img, fm, replace(c, light_search=False), lm, SUBSET5)
        else:
            res = fit_image(img, fm, cfg, lm, SUBSET5)
        e = point_nme_pct(res.landmarks2d, P)
        out[pts.stem] = float(e[others].mean())
        if detail is not None:
            o = Objective(None, [], res.bands, res.camera, fm, np.zeros((68, 2)), np.arange(68), jaw=other_def)
            e2 = point_nme_pct(o.landmark_residual(res.params)[0], P)
            detail[pts.stem] = {"jaw": float(e[jaw].mean()), "inner": float(e[inner].mean()),
                                f"{other_def}_jaw_nme": float(e2[others].mean()),
                                f"{other_def}_jaw_jaw": float(e2[jaw].mean())}
    return out


def real_nme_no_landmarks(fm, build: Path, cfg) -> dict:
    """The record ``fit_real_nme_no_landmarks_pct``: NME (% of the outer-eye-corner distance)
    of all 68 points of the fit given no landmarks (the start from the detected face,
    ``facepipe.fit.detect``), mean over the photos that fitted; per photo its NME, whether the
    fit was flagged and the item's error (``InputError``: no face found), if any."""
    from facepipe.errors import InputError
    from facepipe.fit import fit_image
    from facepipe.io import read_image, read_landmarks

    per, flagged, errors, seconds = {}, {}, {}, {}
    for pts in sorted((build / "photos").glob("*.pts")):
        lm = read_landmarks(pts)
        P = np.array([lm[str(i)] for i in range(68)])
        t0 = time.perf_counter()
        try:
            res = fit_image(read_image(pts.with_suffix(".png")), fm, cfg, None, None, where=pts.with_suffix(".png"))
        except InputError as e:
            errors[pts.stem] = str(e)
            continue
        seconds[pts.stem] = time.perf_counter() - t0
        e = point_nme_pct(res.landmarks2d, P)
        per[pts.stem], flagged[pts.stem] = float(e.mean()), bool(res.flags)
    return rec("fit_real_nme_no_landmarks_pct", np.mean(list(per.values())) if per else float("nan"), "%", "lower",
               per_photo=per, flagged=flagged, errors=errors, seconds=seconds, given="no landmarks (68 points scored)",
               face_detect=cfg.face_detect, jaw_landmarks=cfg.jaw_landmarks)


def full_jacobian_speedup(fm, build: Path, item: str, repeats: int = 5) -> dict:
    """One evaluation of the objective with all columns (pose, light, shape, texture) at
    256², analytic vs central differences through the same renderer (median ms)."""
    from facepipe.fit import FitConfig
    from facepipe.fit.crop import Crop, resample
    from facepipe.fit.fit import _Renderers, build_levels, original_camera
    from facepipe.fit.objective import Objective
    from facepipe.io import read_image
    from facepipe.render import Params

    d = build / "synth_images"
    truth = json.loads((d / f"{item}.json").read_text())
    img = read_image(d / f"{item}.jpg")
    cam0 = original_camera(img.shape[1], img.shape[0], FitConfig().focal_factor)
    crop = Crop(0.0, 0.0, float(img.shape[1]), img.shape[1])
    ccam = crop.camera(cam0)
    r = _Renderers.get(fm, ccam)
    levels = build_levels(r, *resample(img, crop), ccam, 1, ("R", "G", "B"))
    p = Params(truth["pose"], truth["light"], truth["shape"], truth["texture"][:fm.render.n_texture])
    times = {}
    for mode in ("analytic", "numeric"):
        obj = Objective(r, levels, ("R", "G", "B"), ccam, fm, jacobian=mode)
        obj.set_level(0, p)
        obj.evaluate(p)
        ts = []
        for _ in range(repeats if mode == "analytic" else 2):
            t0 = time.perf_counter()
            obj.evaluate(p)
            ts.append(time.perf_counter() - t0)
        times[mode] = 1e3 * float(np.median(ts))
    return rec("fit_speedup_full_jacobian_256", times["numeric"] / times["analytic"], "x", "higher",
               analytic_ms=times["analytic"], numeric_ms=times["numeric"], columns=p.to_vector().size, item=item)


def rec(name, value, unit, better, **context):
    return {"name": name, "value": float(value), "unit": unit, "better": better, "context": context}


def benchmarks(quick: bool = False) -> Iterator[dict]:
    """The fit records, each yielded as soon as it is measured."""
    from facepipe.fit import FitConfig

    build = build_dir()
    if not (build / "synth_images").is_dir():
        raise FileNotFoundError(f"{build}/synth_images: run `make synth` (or set FACEPIPE_BENCH_BUILD)")
    fm = load_model(build)
    cfg = FitConfig()
    items = synth_items(build, 3 if quick else None)
    run_synth(fm, build, items[:1], cfg)                              # warm-up: kernels, caches
    synth = run_synth(fm, build, items, cfg)
    ctx = {"images": len(items), "size": 256, "landmarks": "5 (36,45,30,48,54)", "bands": cfg.bands,
           "levels": cfg.levels}
    yield rec("fit_s_256", np.mean([e["seconds"] for e in synth]), "s", "lower", **ctx)
    it_ms = np.mean([finest_iteration_ms(e["result"]) for e in synth])
    yield rec("fit_iteration_ms_256", it_ms, "ms", "lower", **ctx)
    for key, name, unit in (("rot_deg", "fit_synth_pose_err_deg", "deg"), ("trans_mm", "fit_synth_trans_err_mm", "mm"),
                            ("light_deg", "fit_synth_light_err_deg", "deg"),
                            ("shape_rms_mm", "fit_synth_shape_rms_mm", "mm"),
                            ("texture_rms", "fit_synth_texture_rms", "coefficient"),
                            ("landmark_px", "fit_synth_landmark_err_px", "px")):
        yield rec(name, np.mean([e[key] for e in synth]), unit, "lower", **ctx,
                  median=float(np.median([e[key] for e in synth])))
    # the translation error is almost all depth: the scale-depth ambiguity (``scale_depth``)
    size_err = [100 * abs(e["size_ratio"] - 1) for e in synth]
    yield rec("fit_synth_trans_xy_err_mm", np.mean([e["trans_xy_mm"] for e in synth]), "mm", "lower", **ctx)
    yield rec("fit_synth_depth_err_mm", np.mean([abs(e["depth_err_mm"]) for e in synth]), "mm", "lower", **ctx,
              signed=[round(e["depth_err_mm"], 1) for e in synth])
    yield rec("fit_synth_size_err_pct", np.mean(size_err), "%", "lower", **ctx,
              note="|fitted / true face size - 1| (RMS radius of the vertices): the monocular scale-depth "
                   "ambiguity, a face s times larger s times farther gives nearly the same image")
    yield rec("fit_synth_depth_scaled_err_mm", np.mean([e["depth_scaled_err_mm"] for e in synth]), "mm",
              "lower", **ctx, note="|tz_fit / size ratio - tz_true|: the depth error of a correctly sized face")
    yield rec("fit_synth_shape_rms_scale_free_mm", np.mean([e["shape_rms_scale_free_mm"] for e in synth]),
              "mm", "lower", **ctx, note="shape RMS after the fitted face is scaled to the true size")
    # an occluder: the same fits with a dark fringe of hair over the brows (fringe_occluder), with
    # the fit's wide-outlier trim (cfg.blob_trim) and without it (blob_trim 0: the hard trim alone)
    occ = {b: run_synth(fm, build, items, replace(cfg, blob_trim=b), occluder=fringe_occluder)
           for b in sorted({cfg.blob_trim, 0.0}, reverse=True)}
    for key, name, unit in (("trans_mm", "fit_synth_occluded_trans_err_mm", "mm"),
                            ("shape_rms_mm", "fit_synth_occluded_shape_rms_mm", "mm"),
                            ("light_deg", "fit_synth_occluded_light_err_deg", "deg"),
                            ("rot_deg", "fit_synth_occluded_pose_err_deg", "deg")):
        yield rec(name, np.mean([e[key] for e in occ[cfg.blob_trim]]), unit, "lower", **ctx,
                  occluder="dark fringe over the brows and forehead (bench.fit.fringe_occluder)",
                  blob_trim=cfg.blob_trim, without_blob_trim=float(np.mean([e[key] for e in occ[0.0]])))
    # numeric vs analytic: the same fit (one level, one sweep) side by side
    # per iteration = the schedule's seconds / its objective evaluations (normal equations or a
    # trial), the same staged fit (one level, one sweep) from the same 5 landmarks, for both
    # repeated in interleaved pairs (order alternating): on this shared machine one pair's ratio
    # moves by +-15 % with the other sessions' load; the records are the median pair's ratio
    one = replace(cfg, levels=1, max_sweeps=1)
    pairs, loads = [], []
    for k in range(1 if quick else 3):
        modes = ("analytic", "numeric") if k % 2 == 0 else ("numeric", "analytic")
        got = {m: run_synth(fm, build, items[:1], replace(one, jacobian=m))[0] for m in modes}
        pairs.append((got["analytic"], got["numeric"]))
        loads.append(round(os.getloadavg()[0], 2))
    per = [{c: (finest_iteration_ms(a["result"], c), finest_iteration_ms(n["result"], c))
            for c in ("seconds", "cpu_seconds")} for a, n in pairs]
    ratios = {c: [q[c][1] / q[c][0] for q in per] for c in ("seconds", "cpu_seconds")}
    # each pair's two sides (ms per evaluation) and the 1-min load after it: which side moved
    sides = {c: {"pair_analytic_ms": [round(q[c][0], 3) for q in per],
                 "pair_numeric_ms": [round(q[c][1], 2) for q in per], "pair_load_1min": loads}
             for c in ("seconds", "cpu_seconds")}
    mid = {c: int(np.argsort(ratios[c])[len(pairs) // 2]) for c in ratios}
    a, n = pairs[mid["seconds"]]
    ra, rn = per[mid["seconds"]]["seconds"]
    yield rec("fit_speedup_analytic_vs_numeric", rn / ra, "x", "higher", analytic_ms=ra, numeric_ms=rn,
              pair_ratios=ratios["seconds"], pairs=len(pairs), **sides["seconds"],
              analytic_evaluations=a["result"].evaluations, numeric_evaluations=n["result"].evaluations,
              analytic_s=a["seconds"], numeric_s=n["seconds"],
              analytic_rot_err=a["rot_deg"], numeric_rot_err=n["rot_deg"], item=items[0], levels=1,
              note="median of interleaved analytic/numeric pairs; numeric differentiates only each "
                   "step's active columns (6-8 in the pose and light steps); the analytic Jacobian "
                   "skips shape/texture columns a step does not use")
    ca, cn = per[mid["cpu_seconds"]]["cpu_seconds"]
    yield rec("fit_speedup_analytic_vs_numeric_cpu", cn / ca, "x", "higher", analytic_cpu_ms=ca,
              numeric_cpu_ms=cn, pair_ratios=ratios["cpu_seconds"], pairs=len(pairs), **sides["cpu_seconds"],
              item=items[0],
              levels=1, load_1min=os.getloadavg()[0],
              note="the same fits as fit_speedup_analytic_vs_numeric (median pair), per evaluation by "
                   "this process's CPU time (OpenCL CPU device threads included) instead of the wall clock")
    yield full_jacobian_speedup(fm, build, items[0])
    # success from perturbed starts, no landmarks
    # two random starts per image (the first draw is the one of earlier benches)
    rng = np.random.default_rng(11)
    starts = [(np.radians(rng.uniform(-20, 20)), rng.uniform(-30, 30), rng.uniform(-30, 30)) for _ in items]
    rng = np.random.default_rng(101)
    starts += [(np.radians(rng.uniform(-20, 20)), rng.uniform(-30, 30), rng.uniform(-30, 30)) for _ in items]
    pitems = list(items) * 2
    pert = run_synth(fm, build, pitems, cfg, start_offsets=starts)
    ok = [e["rot_deg"] < 3 and e["landmark_px"] < 3 for e in pert]
    loc = run_synth(fm, build, pitems, replace(cfg, start_search="cost"), start_offsets=starts)
    yield rec("fit_synth_success_pct_local_search", 100 * np.mean(
        [e["rot_deg"] < 3 and e["landmark_px"] < 3 for e in loc]), "%", "higher", starts=len(pitems),
        search="cost: 125-point yaw x tx x ty grid scored on the start's dilated silhouette, default light",
        seconds=float(np.mean([e["seconds"] for e in loc])),
        mean_rot_err=float(np.mean([e["rot_deg"] for e in loc])))
    yield rec("fit_synth_success_pct", 100 * np.mean(ok), "%", "higher", images=len(items), starts_n=len(pitems),
              search=cfg.start_search, seconds=float(np.mean([e["seconds"] for e in pert])),
              starts="truth + yaw U(-20,20) deg, tx, ty U(-30,30) mm, default light, no landmarks",
              success="rotation error < 3 deg and mean landmark error < 3 px",
              mean_rot_err=float(np.mean([e["rot_deg"] for e in pert])))
    band = run_synth(fm, build, pitems, replace(cfg, support="band", support_px=3), start_offsets=starts)
    yield rec("fit_synth_success_pct_band_support", 100 * np.mean(
        [e["rot_deg"] < 3 and e["landmark_px"] < 3 for e in band]), "%", "higher", images=len(items),
        support="silhouette dilated by 3 px, background colour off the face",
        mean_rot_err=float(np.mean([e["rot_deg"] for e in band])))
    # nlopt alternative
    nl = run_synth(fm, build, items[:3], replace(cfg, optimizer="nlopt"))
    yield rec("fit_nlopt_s_256", np.mean([e["seconds"] for e in nl]), "s", "lower", images=len(nl))
    yield rec("fit_nlopt_pose_err_deg", np.mean([e["rot_deg"] for e in nl]), "deg", "lower", images=len(nl),
              lm_pose_err_deg=float(np.mean([e["rot_deg"] for e in synth[:3]])))
    yield rec("fit_nlopt_landmark_err_px", np.mean([e["landmark_px"] for e in nl]), "px", "lower",
              images=len(nl), lm_landmark_err_px=float(np.mean([e["landmark_px"] for e in synth[:3]])))
    # real photos: with the model the fit stages use (the trained one: fit_real_nme_pct, what
    # `make fit` does) and with the ICT-derived model the synthetic images were made with (_ict)
    if (build / "photos").is_dir():
        def regions(d):
            return {k: float(np.mean([v[k] for v in d.values()])) for k in next(iter(d.values()))} if d else {}
        trained = stage_model(build)
        for suffix, model, what in (("", trained, "trained: build/model/model.npz, the fit stages' default"),
                                    ("_ict", fm, "ICT-derived (data/ict-face), as the synthetic images")):
            if model is None:
                continue
            dfull, dlmo = {}, {}
            full = real_nme(model, build, cfg, False, dfull)
            lmo = real_nme(model, build, cfg, True, dlmo)
            yield rec(f"fit_real_nme{suffix}_pct", np.mean(list(full.values())), "%", "lower", per_photo=full,
                      given="5 landmarks", jaw_landmarks=cfg.jaw_landmarks, model=what, **regions(dfull))
            yield rec(f"fit_real_nme_landmark_only{suffix}_pct", np.mean(list(lmo.values())), "%", "lower",
                      per_photo=lmo, given="5 landmarks, pose from landmarks only",
                      jaw_landmarks=cfg.jaw_landmarks, model=what, **regions(dlmo))
        if trained is not None:
            yield real_nme_no_landmarks(trained, build, cfg)
    # band and pyramid study
    study_items = items[:2] if quick else items[:4]
    for bands in ("I", "RGB", "HSV", "ISV", "RGBS"):
        for levels in (1, 3):
            c = replace(cfg, bands=bands, levels=levels)
            t0 = time.perf_counter()
            es = run_synth(fm, build, study_items, c)
            dt = (time.perf_counter() - t0) / len(study_items)
            tag = f"{bands}_L{levels}"
            yield rec(f"fit_study_{tag}_landmark_err_px", np.mean([e["landmark_px"] for e in es]), "px",
                      "lower", bands=bands, levels=levels, images=len(es), seconds=dt,
                      rot_err_deg=float(np.mean([e["rot_deg"] for e in es])),
                      shape_rms_mm=float(np.mean([e["shape_rms_mm"] for e in es])),
                      light_err_deg=float(np.mean([e["light_deg"] for e in es])))
