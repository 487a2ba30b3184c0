"""Stage model (per = "all"): identity, expression and texture models and the model file (paper §3.2).

From the PDM's final shapes (``build/pdm/shapes.npz``): the identity model of the neutral
scans of the different people, the expression model of the expression scans as offsets
from their own person's neutral scan (pooled over the people, :func:`split_items` says who
is who), texture PCA of the lighting-normalised colours of every accepted scan that has
per-vertex colour (scans without colour give shape only; listed), the model file in both
formats, and the figures. Scans the PDM flagged as poorly registered are left out (and
listed in the summary). A dataset without expression scans gives a model with no
expression modes (and says so).
"""

from __future__ import annotations

import fnmatch
import re

import numpy as np

from facepipe.errors import InputError
from facepipe.io import read_mesh, write_json
from facepipe.io.ict import load_ict
from facepipe.pdm import figures
from facepipe.pdm.model import FaceModel, expression_model, identity_model, pooled_expression_offsets
from facepipe.pdm.modelfile import load_model, save_h5, save_npz
from facepipe.pdm.pca import fit_pca
from facepipe.pdm.procrustes import fit_similarity
from facepipe.pdm.texture import (normalise_lighting, prototype_uv, rasterize_uv, scan_texture, texture_pca)
from facepipe.geom.sampling import bilinear_uv


def split_items(items: list[str], accepted: np.ndarray, expression_items: str, neutral_item: str,
                person_pattern: str = "", neutral_expression: str = "neutral"
                ) -> tuple[list[str], dict[str, list[str]], list[str]]:
    """Who is who among the accepted scans: (identity items, {a person's neutral item: that
    person's expression items}, notes on scans left out of the expression model).

    ``person_pattern`` "" (one expression person, the sample's layout): the ids matching the
    glob ``expression_items`` are that person's scans, ``neutral_item`` their neutral; the
    other ids are neutral scans of other people. ``person_pattern`` a regular expression with
    the groups ``person`` and ``expression`` (e.g. ``(?P<person>[^_]+)_(?P<expression>.+)``),
    matched against the whole id: a matching id is that person's scan, the neutral one when
    its expression is ``neutral_expression``; ids that do not match are neutral scans of
    people without expression scans. Every person's neutral joins the identity model; the
    expression scans of a person without an accepted neutral are left out (a note).
    """
    ok = [it for it, a in zip(items, accepted) if a]
    notes: list[str] = []
    if not person_pattern:
        expr = [it for it in ok if fnmatch.fnmatch(it, expression_items) and it != neutral_item]
        ident = [it for it in ok if not fnmatch.fnmatch(it, expression_items)] + ([neutral_item] if neutral_item in ok else [])
        if expr and neutral_item not in ok:
            notes.append(f"the expression person's neutral scan {neutral_item!r} is missing or poorly registered: "
                         f"their {len(expr)} expression scans are left out")
        return ident, ({neutral_item: expr} if expr and neutral_item in ok else {}), notes
    try:
        rx = re.compile(person_pattern)
    except re.error as exc:
        raise InputError(None, f"person_pattern {person_pattern!r} is not a regular expression: {exc}", "model")
    if not {"person", "expression"} <= set(rx.groupindex):
        raise InputError(None, f"person_pattern {person_pattern!r} needs the groups (?P<person>...) and (?P<expression>...)",
                         "model")
    ident, people = [], {}
    for it in ok:
        m = rx.fullmatch(it)
        if m is None:
            ident.append(it)
        else:
            person = people.setdefault(m["person"], {"neutral": None, "expr": []})
            if m["expression"] == neutral_expression:
                person["neutral"] = it
            else:
                person["expr"].append(it)
    groups = {}
    for name, person in sorted(people.items()):
        if person["neutral"] is None:
            notes.append(f"person {name!r} has no accepted {neutral_expression!r} scan: "
                         f"their {len(person['expr'])} expression scans are left out")
            continue
        ident.append(person["neutral"])
        if person["expr"]:
            groups[person["neutral"]] = person["expr"]
    return ident, groups, notes


def run(ctx):
    p = ctx.params
    d = np.load(ctx.inputs["shapes"])
    items = [str(s) for s in d["items"]]
    shapes, observed, accepted = d["shapes"], d["observed"], d["accepted"].astype(bool)
    proto = np.load(ctx.inputs["prototype"])
    P, faces = proto["vertices"], proto["faces"].astype(np.int32)
    ident_items, groups, notes = split_items(items, accepted, p["expression_items"], p["neutral_item"],
                                             p["person_pattern"], p["neutral_expression"])
    for note in notes:
        ctx.log.warning("%s", note)
    if len(ident_items) < 2:
        raise InputError(ctx.inputs["shapes"], f"the identity model needs at least 2 neutral scans, got {ident_items}")
    if notes and not groups:
        raise InputError(ctx.inputs["shapes"], "; ".join(notes))
    if not groups:
        ctx.log.warning("no expression scans (expression_items %r, person_pattern %r): the model has no expression modes",
                        p["expression_items"], p["person_pattern"])
    idx = {it: i for i, it in enumerate(items)}
    # identity: into the prototype's (frontal, ICT) frame
    to_proto = [fit_similarity(shapes[idx[it]], P, observed[idx[it]].astype(float)) for it in ident_items]
    neutrals = np.array([T.apply(shapes[idx[it]]) for T, it in zip(to_proto, ident_items)])
    id_model, _ = identity_model(neutrals, p["identity_fraction"])
    offsets, _ = pooled_expression_offsets(shapes, observed, P, {idx[n]: [idx[it] for it in g] for n, g in groups.items()})
    ex_model = expression_model(offsets, p["expression_fraction"])
    expr_items = [it for group in groups.values() for it in group]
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
    info = {"identity_items": ident_items, "expression_items": expr_items,
            "expression_people": groups, "expression_notes": notes,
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
    other = next((it for it in ident_items if it not in groups), ident_items[-1])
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
               "expression_var3_pct": float(100 * cum["expression"][min(2, ex_model.n_modes - 1)]) if ex_model.n_modes
               else 0.0, **info}
    write_json(ctx.outputs["summary"], summary)
    return {"identity_scans": len(ident_items), "expression_scans": len(expr_items),
            "identity_modes": id_model.n_modes, "expression_modes": ex_model.n_modes,
            "texture_modes": tex.model.n_modes, "expression_var3_pct": summary["expression_var3_pct"]}
