"""Stage pdm (per = "all"): the iterated point distribution model (paper §3.1 steps 2–3).

Reads every registered scan (``build/register/ITEM.ply`` in the prototype's topology and
``ITEM.json`` with the per-vertex ``flags``), the cleaned scans they lie on, runs
:func:`facepipe.pdm.iterate.iterate_pdm` and writes the final shapes, every iteration's
shapes (``history.npz``: shapes (I+1,S,N,3) float32 mm, iteration 0 = after the trust test
and the prototype fill, before any PCA; the registration's input beside them), the figures
of the iterations and a summary. Items are named by their registration item ids.
"""

from __future__ import annotations

import numpy as np

from facepipe.errors import InputError
from facepipe.io import read_landmarks, read_mesh, write_json
from facepipe.pdm import figures
from facepipe.pdm.iterate import PDMParams, Scan, iterate_pdm
from facepipe.pdm.photometric import ColourScan
from facepipe.pdm.registered import QUALITY_FLAG_WEIGHT_MM, read_registered
from facepipe.pdm.reregister import model_rest_registrations


def params_of(p: dict) -> PDMParams:
    return PDMParams(subset_fraction=p["subset_fraction"], variance_fraction=p["variance_fraction"],
                     prior=p["prior_mm2"], model_weight=p["model_weight"], max_distance_mm=p["max_distance_mm"],
                     tol_mm=p["tol_mm"], max_iterations=p["max_iterations"], poor_rms_mm=p["poor_rms_mm"],
                     leave_one_out=p["leave_one_out"], leave_out_folds=p["leave_out_folds"], robust=p["robust"], rim_mm=p["rim_mm"],
                     min_area_ratio=p["min_area_ratio"], keep_flags=p["keep_flags"],
                     replace_outliers=p["replace_outliers"], fill_shrinkage=p["fill_shrinkage"],
                     photometric=p["photometric"], photo_radius_mm=p["photo_radius_mm"],
                     photo_grid_mm=p["photo_grid_mm"], photo_smooth=p["photo_smooth"],
                     photo_anchor=p["photo_anchor"], photo_iterations=p["photo_iterations"])


def run(ctx):
    items = sorted(ctx.inputs["registered"])
    proto = np.load(ctx.inputs["prototype"])
    faces = proto["faces"]
    reg = read_registered(items, ctx.inputs["registered"], ctx.inputs["record"], len(proto["vertices"]))
    mix = float(ctx.params["model_rest_mix"])
    if not 0.0 <= mix <= 1.0:
        raise InputError(None, f"model_rest_mix must be in [0, 1], got {mix}", "params.model_rest_mix")
    scans, colour_scans, meshes = [], [], []
    for it in ctx.progress(items, desc="pdm: scans"):
        m = read_mesh(ctx.inputs["scan"][it])
        scans.append(Scan(m.vertices, m.faces))
        if ctx.params["photometric"]:
            colour_scans.append(ColourScan(m.vertices, m.faces, m.colors))
        if mix > 0:
            meshes.append(m)
    no_colour = [it for it, c in zip(items, colour_scans) if not c.has_colour]
    if no_colour:
        ctx.log.info("no per-vertex colour (kept where the registration put them, no appearance step): %s",
                     ", ".join(no_colour))
    history, history_observed = [], []

    def keep(it, shapes, observed):          # every iteration's shapes, for the bench's per-iteration error
        history.append(shapes.astype(np.float32))
        history_observed.append(observed)

    pdm_params = params_of(ctx.params)
    result = iterate_pdm(reg.shapes, reg.observed, reg.quality, scans, faces, pdm_params, items,
                         on_iteration=keep, log=ctx.log, reference=proto["vertices"],
                         confidence=reg.confidence, colour_scans=colour_scans or None)
    rounds = int(ctx.params["model_rest_rounds"]) if mix > 0 else 0
    if mix > 0 and rounds < 1:
        raise InputError(None, f"model_rest_rounds must be >= 1, got {rounds}", "params.model_rest_rounds")
    earlier = []
    if rounds:
        landmarks = [read_landmarks(ctx.inputs["landmarks"][it]) for it in items]
        reg_proto, reg_params = _registration_prototype(ctx), _registration_params(ctx, items)
    for _ in range(rounds):
        # model-based re-registration (facepipe.pdm.reregister): the PDM's surface fit of every scan as its
        # ARAP rest shape and start; then the iterated PDM again on the mixed data term
        failed: list = []
        x_model, placed, conf, _ = model_rest_registrations(
            result.shapes, result.observed, scans, meshes, landmarks, reg_proto, reg_params, pdm_params,
            progress=lambda r: ctx.progress(r, desc="pdm: model-based re-registration"), failed=failed)
        for s, msg in failed:
            ctx.log.warning("model-based re-registration of %s refused (its PDM placement kept): %s", items[s], msg)
        earlier.append({"changes_mm": result.changes, "n_modes": result.n_modes})     # the pass this round starts from
        x0 = (1.0 - mix) * reg.shapes + mix * x_model
        obs = reg.observed & placed
        quality = reg.quality + QUALITY_FLAG_WEIGHT_MM * ((~obs).mean(1) - (~reg.observed).mean(1))
        history.clear()
        history_observed.clear()
        result = iterate_pdm(x0, obs, quality, scans, faces, pdm_params, items, on_iteration=keep, log=ctx.log,
                             reference=proto["vertices"], confidence=np.minimum(reg.confidence, conf),
                             colour_scans=colour_scans or None)
    np.savez_compressed(ctx.outputs["history"], items=np.array(items), shapes=np.array(history),
                        observed=np.array(history_observed), registered=reg.shapes.astype(np.float32),
                        registered_observed=reg.observed, changes=np.array(result.changes))
    np.savez_compressed(ctx.outputs["shapes"], items=np.array(items), shapes=result.shapes,
                        observed=result.observed, registered=reg.shapes, registered_observed=reg.observed,
                        aligned=result.aligned, accepted=result.accepted, fit_rms_mm=result.fit_rms_mm,
                        subset=result.subset, changes=np.array(result.changes), n_modes=np.array(result.n_modes),
                        faces=faces)
    figures.iterations_figure(ctx.outputs["iterations_figure"], result.changes)
    show = [items[i] for i in np.linspace(0, len(items) - 1, min(5, len(items))).round().astype(int)]
    figures.shapes_figure(ctx.outputs["shapes_figure"], {
        it: (result.shapes[items.index(it)], (~result.observed[items.index(it)]).astype(float),
             _frontal(result.shapes[items.index(it)], proto["vertices"])) for it in show},
        faces, label="filled from the model (1) / placed on the scan (0)", vmax=1.0)
    poor = [items[i] for i in np.nonzero(~result.accepted)[0]]
    summary = {"items": items, "iterations": len(result.changes), "changes_mm": result.changes,
               "n_modes": result.n_modes, "converged": result.converged,
               "subset": [items[i] for i in result.subset], "poorly_registered": poor,
               "fit_rms_mm": dict(zip(items, result.fit_rms_mm.round(4).tolist())),
               "filled_fraction": dict(zip(items, (~result.observed).mean(1).round(4).tolist())),
               "left_out_upstream": list(ctx.left_out), "no_colour": no_colour,
               "model_rest_mix": mix, "model_rest_rounds": rounds, "earlier_passes": earlier}
    write_json(ctx.outputs["summary"], summary)
    return {"scans": len(items), "iterations": len(result.changes), "final_change_mm": result.changes[-1],
            "poorly_registered": len(poor), "converged": result.converged}


def _registration_prototype(ctx):
    """The register stage's prototype (its mesh, landmarks and 68 landmark vertices)."""
    from facepipe.register import load_prototype

    return load_prototype(ctx.inputs["prototype_mesh"], ctx.inputs["prototype_landmarks"], ctx.inputs["prototype"])


def _registration_params(ctx, items: list[str]):
    """The registration's parameters as the register stage ran them (pipeline overrides
    included): the ``params`` every registration record carries, which must all agree."""
    from facepipe.io import read_json
    from facepipe.register import params_from_dict

    found = {}
    for it in items:
        path = ctx.inputs["record"][it]
        p = read_json(path).get("params")
        if not isinstance(p, dict):
            raise InputError(path, "the registration record has no params (written before they were recorded): "
                             "rerun the register stage", it)
        found.setdefault(repr(sorted(p.items())), (it, p))
    if len(found) > 1:
        raise InputError(None, "the registrations were made with different params ("
                         + ", ".join(it for it, _ in found.values()) + " differ); rerun the register stage",
                         "params.model_rest_mix")
    return params_from_dict(next(iter(found.values()))[1])


def _frontal(shape: np.ndarray, prototype: np.ndarray) -> np.ndarray:
    """Rotation (3,3) that turns ``shape`` into the prototype's (frontal) orientation."""
    from facepipe.pdm.procrustes import fit_similarity

    return fit_similarity(shape, prototype).R
