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

    keys = ("size", "levels", "bands", "schedule", "iterations", "max_sweeps", "fine_sweeps", "sweep_rtol", "optimizer",
            "jacobian", "focal_factor", "crop_margin", "support", "support_px", "trim", "blob_trim", "blob_px", "blob_keep", "pose_rounds", "sigma_landmarks_px", "landmark_guard_sigmas",
            "texture_min_ambient_ratio", "adaptive_sigma", "jaw_landmarks", "face_detect", "max_unexplained",
            "max_unexplained_start")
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


OUTPUT_NAMES = {"params": "params.json", "landmarks": "landmarks.pts", "overlay": "overlay.png",
                "render": "render.exr", "residual": "residual.exr", "cost_plot": "cost.png"}


def add_cli(sub) -> None:
    """``facepipe fit IMAGE [--model M] [--texture T] [--landmarks L.pts] [--landmark-subset ...]
    [--jacobian analytic|numeric] [--set fit.PARAM=VALUE] --out DIR``."""
    p = sub.add_parser("fit", help="fit the face model to one photograph (outputs in DIR); "
                                   "`facepipe run fit` runs the stage")
    p.add_argument("image", type=Path)
    p.add_argument("--model", type=Path, help="model file (default: the one the pipeline's fit stage uses)")
    p.add_argument("--texture", type=Path, help="texture .npz for an ICT model (default: the pipeline's synth_albedo)")
    p.add_argument("--landmarks", type=Path, help="iBUG .pts with the 68 points (default: none, coarse search)")
    p.add_argument("--landmark-subset", help="iBUG indices to use, e.g. 36,45,30,48,54, or 'all' (default: all)")
    p.add_argument("--jacobian", choices=["analytic", "numeric"], help="default: analytic")
    p.add_argument("--out", type=Path, required=True, help="output folder")
    p.set_defaults(func=cli_fit)


def cli_fit(args) -> int:
    """The ``facepipe fit`` command: the stage's parameters (pipeline overrides and --set
    included), the model and texture the pipeline's fit stage reads unless given."""
    from facepipe.cli import check_outputs, find_pipeline
    from facepipe.config import load_pipeline, parse_overrides
    from facepipe.errors import FacepipeError

    pl = load_pipeline(find_pipeline(args.pipeline), args.build_dir, parse_overrides(args.set or []))
    if "fit" not in pl.stages:
        raise FacepipeError(f"{pl.path}: the pipeline has no fit stage")
    spec, params = pl.stages["fit"], dict(pl.params["fit"])
    model, texture = args.model, args.texture
    if model is None:
        ref = spec.inputs["model"]
        model = (pl.entries[ref.ref].path if ref.kind == "dataset" else
                 pl.build_dir / pl.stages[ref.ref].outputs[ref.field].format(item="all")[len("build/"):])
        if not Path(model).is_file():
            raise FacepipeError(f"{model}: the pipeline's model is not built yet; run `make model` "
                                "(`facepipe run model`) or give --model")
        if texture is None and "texture" in spec.inputs:
            t = spec.inputs["texture"]
            texture = pl.build_dir / pl.stages[t.ref].outputs[t.field][len("build/"):]
            if not Path(texture).is_file():  # only an ICT model reads it; a trained model has its own texture
                texture = None
    if args.jacobian:
        params["jacobian"] = args.jacobian
    params["landmark_subset"] = args.landmark_subset or "all"
    if not args.image.is_file():
        raise FacepipeError(f"{args.image}: no such image file")
    if args.out.exists() and not args.out.is_dir():
        raise FacepipeError(f"{args.out}: is not a directory; --out names the output folder")
    outputs = {k: args.out / v for k, v in OUTPUT_NAMES.items()}
    check_outputs([args.image, args.landmarks, model, texture], list(outputs.values()))
    args.out.mkdir(parents=True, exist_ok=True)
    nums = fit_one(args.image, args.landmarks, model, texture, params, outputs)
    print(f"fit {args.image}: cost {nums['cost']:.4g}, {nums['iterations']} iterations, {nums['seconds']:.2f} s"
          f"{' (flagged: see params.json)' if nums['flagged'] else ''}; wrote {args.out}/")
    return 0
