"""The fit's files (issue 11): ``params.json``, ``landmarks.pts``, ``overlay.png`` (sample |
model | model over sample, like the paper's Figs. 5 and 6), ``render.exr``, ``residual.exr``
and ``cost.png`` (cost per accepted iteration), all in the original image's pixels.

``params.json`` holds every parameter by name, the camera (original image), the working
crop, the final cost and its parts, iterations, evaluations, time per schedule step, flags,
and ``landmarks2d``: the 68 model landmarks projected into the image in the iBUG ``.pts``
convention (1-based pixel coordinates), as in ``landmarks.pts``.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from facepipe.atomic import atomic_path, write_text
from facepipe.fit.crop import resample
from facepipe.fit.fit import FitResult
from facepipe.io import write_exr, write_image, write_landmarks


def _num(v):
    if isinstance(v, dict):
        return {k: _num(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_num(x) for x in v]
    if isinstance(v, (np.floating, float)):
        return float(v) if np.isfinite(v) else None
    if isinstance(v, np.integer):
        return int(v)
    if isinstance(v, np.ndarray):
        return _num(v.tolist())
    return v


def params_dict(res: FitResult, extra: dict | None = None) -> dict:
    p, c = res.params, res.camera
    names = p.names()
    return _num({
        "params": dict(zip(names, p.to_vector())), "param_names": names,
        "pose": p.pose, "light": p.light, "shape": p.shape, "texture": p.texture,
        "camera": {"width": c.width, "height": c.height, "fx": c.fx, "fy": c.fy, "cx": c.cx, "cy": c.cy,
                   "model": c.model},
        "crop": res.crop.as_dict(), "bands": "".join(res.bands), "init": getattr(res, "init", ""),
        "cost": res.cost, "cost_parts": getattr(res, "final_parts", {}), "iterations": res.iterations,
        "evaluations": res.evaluations, "seconds": res.timings, "stages": res.stages,
        "ambient_ratio": res.ambient_ratio, "texture_solved": res.texture_solved, "flags": res.flags,
        "notes": getattr(res, "notes", []),
        "flagged": bool(res.flags), "landmarks2d": res.landmarks2d + 0.5,   # renderer px -> iBUG 1-based
        "landmarks2d_convention": "iBUG .pts: 1-based pixel coordinates of the original image",
        "landmarks2d_jaw": getattr(res, "jaw_landmarks", "fixed"),   # contour: jaw 0-16 on the outline
        **(extra or {}),
    })


def render_original(res: FitResult, fm, image: np.ndarray):
    """(render (H,W,C), mask (H,W)) of the fitted model at the original resolution."""
    from facepipe.fit.fit import _Renderers

    r = _Renderers.get(fm if image.shape[2] == fm.render.channels else fm.grey(), res.camera)
    out = r.render(res.params)
    return out.image, out.mask


def cost_plot(path, res: FitResult):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.2), dpi=100)
    ax.plot(np.arange(len(res.costs)), res.costs, "-", lw=1.2, color="k")
    ax.set_yscale("log")
    ax.set_xlabel("accepted iteration")
    ax.set_ylabel("cost E")
    ax.set_title(f"cost per iteration ({''.join(res.bands)}, {res.iterations} iterations)", fontsize=9)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png")
    plt.close(fig)


def overlay(image: np.ndarray, render: np.ndarray, mask: np.ndarray, res: FitResult, panel: int = 256):
    """Three panels of the crop box: sample | model | model over sample (landmarks as dots)."""
    crop = type(res.crop)(res.crop.x0, res.crop.y0, res.crop.side, panel)
    s, _ = resample(image, crop)
    m, _ = resample(render, crop)
    k, _ = resample(mask[..., None].astype(np.float32), crop)
    if s.shape[2] == 1:
        s, m = np.repeat(s, 3, 2), np.repeat(m, 3, 2)
    over = np.where(k > 0.5, m, s)
    q = crop.to_crop(res.landmarks2d)
    for x, y in q:
        i, j = int(y), int(x)
        if 0 <= i < panel and 0 <= j < panel:
            over[max(0, i - 1):i + 2, max(0, j - 1):j + 2] = [0.1, 1.0, 0.2]
    return np.concatenate([s, m, over], axis=1)


def write_outputs(out: dict, res: FitResult, fm, image: np.ndarray, extra: dict | None = None):
    """Write the files named in ``out`` (keys params, landmarks, overlay, render, residual, cost_plot)."""
    img = image if image.ndim == 3 else image[..., None]
    if img.shape[2] == 4:
        img = img[..., :3]
    grey = img.shape[2] == 1 or "I" == "".join(res.bands)
    if grey and img.shape[2] == 3:
        img = img.mean(axis=2, keepdims=True)
    render, mask = render_original(res, fm, img)
    write_text(Path(out["params"]), json.dumps(params_dict(res, extra), indent=1))
    write_landmarks(out["landmarks"], {str(k): res.landmarks2d[k] - 0.5 for k in range(68)})
    names = ["R", "G", "B"] if render.shape[2] == 3 else ["Y"]
    write_exr(out["render"], {**{n: render[..., i] for i, n in enumerate(names)}, "A": mask.astype(np.float32)})
    resid = np.where(mask[..., None], render - img, 0.0)
    write_exr(out["residual"], {**{n: resid[..., i] for i, n in enumerate(names)}, "A": mask.astype(np.float32)})
    write_image(out["overlay"], overlay(img, render, mask, res))
    cost_plot(out["cost_plot"], res)
