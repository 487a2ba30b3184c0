"""Stage model (per = "all"): identity, expression and texture models and the model file (paper §3.2).

From the PDM's final shapes (``build/pdm/shapes.npz``): the identity model of the neutral
scans of the different people (the items not matching ``expression_items``, plus the
expression person's ``neutral_item``), the expression model of that person's scans as
offsets from the neutral, texture PCA of the lighting-normalised colours of every accepted
scan that has per-vertex colour (scans without colour give shape only; listed), the model
file in both formats, and the figures. Scans the PDM flagged as poorly registered are left
out (and listed in the summary).
"""

from __future__ import annotations

import fnmatch

import numpy as np

from facepipe.errors import InputError
from facepipe.io import read_mesh, write_json
from facepipe.io.ict import load_ict
from facepipe.pdm import figures
from facepipe.pdm.model import FaceModel, expression_model, expression_offsets, identity_model
from facepipe.pdm.modelfile import load_model, save_h5, save_npz
from facepipe.pdm.pca import fit_pca
from facepipe.pdm.procrustes import fit_similarity
from facepipe.pdm.texture import (normalise_lighting, prototype_uv, rasterize_uv, scan_texture, texture_pca)
from facepipe.geom.sampling import bilinear_uv


def split_items(items: list[str], accepted: np.ndarray, pattern: str, neutral: str) -> tuple[list[str], list[str]]:
    """(identity items, expression items): neutral people and the expression person's scans."""
    ok = [it for it, a in zip(items, accepted) if a]
    expr = [it for it in ok if fnmatch.fnmatch(it, pattern) and it != neutral]
    ident = [it for it in ok if not fnmatch.fnmatch(it, pattern)] + ([neutral] if neutral in ok else [])
    return ident, expr


def run(ctx):
    p = ctx.params
    d = np.load(ctx.inputs["shapes"])
    items = [str(s) for s in d["items"]]
    shapes, observed, accepted = d["shapes"], d["observed"], d["accepted"].astype(bool)
    proto = np.load(ctx.inputs["prototype"])
    P, faces = proto["vertices"], proto["faces"].astype(np.int32)
    ident_items, expr_items = split_items(items, accepted, p["expression_items"], p["neutral_item"])
    if p["neutral_item"] not in items or not accepted[items.index(p["neutral_item"])]:
        raise InputError(ctx.inputs["shapes"], f"the expression person's neutral scan {p['neutral_item']!r} "
                         "is missing or poorly registered")
    if len(ident_items) < 2:
        raise InputError(ctx.inputs["shapes"], f"the identity model needs at least 2 neutral scans, got {ident_items}")
    if len(expr_items) < 1:
        raise InputError(ctx.inputs["shapes"], f"no expression scans match {p['expression_items']!r}")
    idx = {it: i for i, it in enumerate(items)}
    # identity: into the prototype's (frontal, ICT) frame
    to_proto = [fit_similarity(shapes[idx[it]], P, observed[idx[it]].astype(float)) for it in ident_items]
    neutrals = np.array([T.apply(shapes[idx[it]]) for T, it in zip(to_proto, ident_items)])
    id_model, _ = identity_model(neutrals, p["identity_fraction"])
    # expression offsets from the person's neutral, in the prototype frame
    nt = idx[p["neutral_item"]]
    Tn = fit_similarity(shapes[nt], P, observed[nt].astype(float))
    neutral = Tn.apply(shapes[nt])
    ex = np.array([Tn.apply(shapes[idx[it]]) for it in expr_items])
    offsets = expression_offsets(neutral, ex, observed[[idx[it] for it in expr_items]])
    ex_model = expression_model(offsets, p["expression_fraction"])
    # texture
    ict = load_ict(ctx.inputs["ict"])
    uv = prototype_uv(ict.uv.astype(np.float64), ict.face_uv, proto["ict_tri"], proto["ict_bary"], faces)
    raster = rasterize_uv(uv, faces, p["texture_size"])
    tex_items, no_colour = [], []
    cols, valid, nrms = [], [], []
    for it in ctx.progress([it for it in items if accepted[idx[it]]], desc="model: textures"):
        m = read_mesh(ctx.inputs["scan"][it])
        if m.colors is None:              # a scan without colour (meshmonk-demoface): shape only
            no_colour.append(it)
            ctx.log.info("%s: no per-vertex colour, left out of the texture model", it)
            continue
        c, v, n = scan_texture(raster, shapes[idx[it]], observed[idx[it]], faces, m.vertices, m.faces, m.colors)
        tex_items.append(it)
        cols.append(c), valid.append(v), nrms.append(n)
    if len(tex_items) < 2:
        raise InputError(ctx.inputs["shapes"], f"the texture model needs at least 2 scans with colour, got {tex_items}")
    albedo, light = normalise_lighting(np.array(cols), np.array(valid), np.array(nrms))
    tex = texture_pca(albedo, np.array(valid), raster.inside, p["n_texture_modes"])
    per_vertex = np.array([bilinear_uv(tex.model.reconstruct(tex.model.project(a.reshape(-1))).reshape(a.shape), uv)
                           for a in albedo])
    color = fit_pca(per_vertex.reshape(len(per_vertex), -1), 1.0, p["n_texture_modes"], "color")
    info = {"identity_items": ident_items, "expression_items": expr_items, "neutral_item": p["neutral_item"],
            "texture_items": tex_items, "texture_left_out_no_colour": no_colour,
            "left_out_poorly_registered": [it for it in items if not accepted[idx[it]]],
            "left_out_upstream": list(ctx.left_out),
            "lighting": {it: dict(zip(["ambient", "azimuth_rad", "elevation_rad", "gain"], map(float, l)))
                         for it, l in zip(tex_items, light)},
            "frame": "prototype (ICT axes: x to the subject's left, y up, face along +z), mm"}
    model = FaceModel(faces, uv, proto["landmarks68"].astype(np.int32), id_model, ex_model, color, tex, info)
    save_npz(ctx.outputs["model"], model)
    save_h5(ctx.outputs["model_h5"], model)
    back = load_model(ctx.outputs["model_h5"])          # read back: the file is usable
    assert np.allclose(back.identity.basis, id_model.basis, atol=1e-5)
    # figures
    figures.expression_modes_figure(ctx.outputs["expression_figure"], model, title="expression modes, mean identity")
    other = ident_items[0] if ident_items[0] != p["neutral_item"] else ident_items[-1]
    b = id_model.project(neutrals[ident_items.index(other)].reshape(-1)) / np.sqrt(id_model.variance)
    figures.expression_modes_figure(ctx.outputs["transfer_figure"], model, identity_sd=b,
                                    title=f"the same modes on {other}")
    cum = {"identity": id_model.cumulative_fraction(), "expression": ex_model.cumulative_fraction(),
           "texture": tex.model.cumulative_fraction()}
    figures.variance_figure(ctx.outputs["variance_figure"], cum)
    from facepipe.io import write_image

    write_image(ctx.outputs["texture"], np.clip(tex.mean_image(), 0, 1))
    summary = {"identity_modes": id_model.n_modes, "expression_modes": ex_model.n_modes,
               "texture_modes": tex.model.n_modes, "texture_size": tex.size,
               "cumulative_identity": cum["identity"].round(4).tolist(),
               "cumulative_expression": cum["expression"].round(4).tolist(),
               "cumulative_texture": cum["texture"].round(4).tolist(),
               "expression_var3_pct": float(100 * cum["expression"][min(2, ex_model.n_modes - 1)]), **info}
    write_json(ctx.outputs["summary"], summary)
    return {"identity_scans": len(ident_items), "expression_scans": len(expr_items),
            "identity_modes": id_model.n_modes, "expression_modes": ex_model.n_modes,
            "texture_modes": tex.model.n_modes, "expression_var3_pct": summary["expression_var3_pct"]}
