"""Stages fit and fit_photos: the face model fitted to one photograph (facepipe.fit, paper §3.3-4)."""

from __future__ import annotations

import functools
from pathlib import Path

from facepipe.errors import InputError


def parse_subset(spec: str):
    """"all" -> None (all 68), "none" -> [] (no landmarks), "36,45,30" -> [36, 45, 30]."""
    s = str(spec).strip().lower()
    if s == "all":
        return None
    if s in ("none", ""):
        return []
    try:
        out = [int(t) for t in s.replace(" ", "").split(",") if t]
    except ValueError:
        raise InputError(None, f"landmark_subset must be 'all', 'none' or iBUG indices like 36,45,30, got {spec!r}",
                         "landmark_subset") from None
    bad = [k for k in out if not 0 <= k < 68]
    if bad or len(set(out)) != len(out):
        raise InputError(None, f"landmark_subset indices must be distinct, in 0..67, got {spec!r}", "landmark_subset")
    return out


def config(params: dict):
    from facepipe.fit import FitConfig

    keys = ("size", "levels", "bands", "schedule", "iterations", "max_sweeps", "fine_sweeps", "sweep_rtol", "optimizer", "jacobian",
            "focal_factor", "crop_margin", "support_erode", "sigma_landmarks_px", "texture_min_ambient_ratio")
    return FitConfig(**{k: params[k] for k in keys if k in params})


@functools.lru_cache(maxsize=2)
def _model(model_path: str, texture_path: str | None, n_identity: int, n_expression: int, n_texture: int,
           mtimes: tuple):
    from facepipe.fit import load_fit_model

    return load_fit_model(model_path, texture_path, n_identity, n_expression, None if n_texture < 0 else n_texture)


def model_for(model_path, texture_path, params: dict):
    mp = Path(model_path)
    tp = Path(texture_path) if texture_path else None
    mt = tuple(p.stat().st_mtime_ns if p.exists() else 0 for p in (mp, tp) if p is not None)
    return _model(str(mp), str(tp) if tp else None, params.get("n_identity", 8), params.get("n_expression", 0),
                  params.get("n_texture", -1), mt)


def fit_one(image_path, landmarks_path, model_path, texture_path, params: dict, outputs: dict, log=None) -> dict:
    """Fit one image file and write the outputs; returns the stage's numbers."""
    from facepipe.fit import fit_image
    from facepipe.fit.output import write_outputs
    from facepipe.io import read_image, read_landmarks

    cfg = config(params)
    fm = model_for(model_path, texture_path, params)
    image = read_image(image_path)
    subset = parse_subset(params.get("landmark_subset", "all"))
    landmarks = None
    if landmarks_path is not None and subset != []:
        landmarks = read_landmarks(landmarks_path)
        if len(landmarks) != 68:
            raise InputError(landmarks_path, f"expected the 68 iBUG points, the file has {len(landmarks)}")
    res = fit_image(image, fm, cfg, landmarks, subset if landmarks is not None else None,
                    where=Path(landmarks_path) if landmarks is not None else Path(image_path))
    extra = {"image": str(image_path), "landmarks_in": str(landmarks_path) if landmarks is not None else None,
             "landmark_subset": subset, "model": fm.source, "optimizer": cfg.optimizer, "jacobian": cfg.jacobian}
    write_outputs(outputs, res, fm, image, extra)
    if log is not None:
        for s in res.stages:
            log.info(f"level {s['level']} ({s['size']} px) sweep {s['sweep']} {s['step']}: cost {s['cost']:.4g}, "
                      f"{s.get('iterations', 0)} iterations, {s['seconds']:.3f} s {s.get('stop', '')}")
        for f in res.flags:
            log.warning(f"flag: {f}")
    return {"cost": res.cost, "iterations": res.iterations, "seconds": res.timings["total"],
            "flagged": int(bool(res.flags)), "texture_solved": int(res.texture_solved)}


def run(ctx):
    i = ctx.inputs
    return fit_one(i["image"], i.get("landmarks"), i["model"], i.get("texture"), ctx.params, ctx.outputs,
                   getattr(ctx, "log", None))
