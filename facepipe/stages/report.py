"""Stage report: one HTML page with the figures and tables of everything the chain made."""

from __future__ import annotations

import json

import numpy as np

from facepipe.geom.topology import mesh_summary
from facepipe.io import read_image, read_json, read_landmarks, read_mesh
from facepipe.report import Section, landmark_overlay, write_html
from facepipe.synth.gallery import render_scan

SUMMARY_COLUMNS = ["vertices", "faces", "components", "boundary_loops", "bbox_diag_mm"]


def _png(image: np.ndarray) -> bytes:
    return landmark_overlay(image, {}, width=image.shape[1])


def _mesh_rows(meshes: dict, progress) -> list[list]:
    rows = []
    for item, path in progress(sorted(meshes.items()), total=len(meshes), desc="report: meshes"):
        mesh = read_mesh(path)
        s = mesh_summary(mesh.vertices, mesh.faces)
        rows.append([item] + [s[c] for c in SUMMARY_COLUMNS])
    return rows


def _scans_section(ctx) -> Section:
    rows = _mesh_rows(ctx.inputs["scans"], ctx.progress)
    loops = [r[4] for r in rows]
    return Section(
        "Simulated raw scans",
        f"{len(rows)} scans from the virtual triangulation scanner: holes where the surface is shadowed, "
        f"grazing or dark ({min(loops)}-{max(loops)} boundary loops per scan), surroundings (neck, shoulders), "
        "outliers, and lips fused where they touch. Numbers measured on the written PLY files.",
        [("raw scans (synth_gallery)", ctx.inputs["gallery"]),
         ("albedo transferred from the james scan onto the model's texture layout", ctx.inputs["albedo_preview"])],
        ["scan"] + SUMMARY_COLUMNS, rows)


def _images_section(ctx) -> Section:
    figures, rows = [], []
    for item, path in sorted(ctx.inputs["images"].items()):
        truth = read_json(ctx.inputs["image_truth"][item])
        lm = read_landmarks(ctx.inputs["image_landmarks"][item])
        visible = truth.get("landmarks_visible")
        if visible is not None:
            lm = {k: v for k, v in lm.items() if visible[int(k)]}
        figures.append((item, landmark_overlay(read_image(path), lm, width=192)))
        rx, ry, rz = np.degrees(truth["pose"][:3])
        rows.append([item, rx, ry, rz, truth["pose"][5], truth["pose"][6], len(truth["shape"]), len(truth["texture"])])
    return Section(
        "Synthetic photographs with known parameters",
        "Rendered by the OpenCL renderer from the model with known pose, light, shape and texture coefficients, "
        "with background clutter, sensor noise and JPEG compression; visible 2D landmarks in red.",
        figures, ["image", "rot x (deg)", "rot y (deg)", "rot z (deg)", "t z (mm)", "focal (px)", "shape coeffs",
                  "texture coeffs"], rows)


def _real_scans_section(ctx) -> Section:
    figures, rows = [], []
    for item, path in sorted(ctx.inputs["real_meshes"].items()):
        mesh = read_mesh(path)
        lm = read_landmarks(ctx.inputs["real_landmarks"][item])
        span = 1.3 * float(np.linalg.norm(np.ptp(mesh.vertices, axis=0))) / np.sqrt(3)
        centre = lm["30"] if "30" in lm else None
        figures.append((item, _png(render_scan(mesh.vertices, mesh.faces, mesh.colors, yaw_deg=20, pitch_deg=-5,
                                               size=256, centre=centre, span_mm=span))))
        s = mesh_summary(mesh.vertices, mesh.faces)
        rows.append([item] + [s[c] for c in SUMMARY_COLUMNS] + [", ".join(sorted(lm, key=int))])
    return Section("Real scans", "Imported in millimetres with per-vertex colour and their landmarks (iBUG indices).",
                   figures, ["scan"] + SUMMARY_COLUMNS + ["landmarks"], rows)


def _photos_section(ctx) -> Section:
    figures = []
    for item, path in sorted(ctx.inputs["photos"].items()):
        lm = read_landmarks(ctx.inputs["photo_landmarks"][item])
        image, offset = _crop_around(read_image(path), np.array(list(lm.values())))
        shown = {k: v - offset for k, v in lm.items()}
        figures.append((f"{item} ({len(lm)} landmarks)", landmark_overlay(image, shown, width=300)))
    return Section("Real photographs", "With their hand-placed 68-point landmarks.", figures)


def _crop_around(image: np.ndarray, points: np.ndarray, margin: float = 0.6) -> tuple[np.ndarray, np.ndarray]:
    """The part of ``image`` around ``points`` (K,2) px, grown by ``margin`` of their extent; and its (x,y) offset."""
    lo, hi = points.min(0), points.max(0)
    pad = margin * (hi - lo).max()
    x0, y0 = np.maximum(np.floor(lo - pad), 0).astype(int)
    x1, y1 = np.ceil(hi + pad).astype(int)
    return image[y0:y1, x0:x1], np.array([x0, y0], float)


def _fit_section(ctx, params_key: str, overlays_key: str, title: str, text: str) -> Section:
    """The fits (stage fit / fit_photos): sample | model | model over sample, and a table."""
    figures, rows = [], []
    for item, path in sorted(ctx.inputs.get(params_key, {}).items()):
        d = read_json(path)
        figures.append((item, ctx.inputs[overlays_key][item]))
        rx, ry, rz = np.degrees(d["pose"][:3])
        rows.append([item, d["init"], rx, ry, rz, d["pose"][5], d["cost"], d["iterations"], d["seconds"]["total"],
                     d["bands"], d["ambient_ratio"], "yes" if d["texture_solved"] else "no",
                     "; ".join(d["flags"]) or "-"])
    return Section(title, text, figures, ["image", "initialisation", "rot x (deg)", "rot y (deg)", "rot z (deg)",
                                          "t z (mm)", "cost", "iterations", "seconds", "bands", "ambient ratio",
                                          "texture solved", "flags"], rows)


def _bench_section(path) -> Section:
    records = json.loads(path.read_text())
    rows = [[r["name"], r["value"], r["unit"], r["better"]] for r in records]
    return Section("Benchmarks", "From the last `make bench` (build/bench/results.json).", [],
                   ["record", "value", "unit", "better"], rows)


def _register_section(path) -> Section | None:
    """Registration benchmark (issue 9): methods x classes from results.json, the Fig. 1-like figure."""
    records = {r["name"]: r["value"] for r in json.loads(path.read_text()) if r["name"].startswith("register_")}
    if not records:
        return None
    rows = []
    issue_rows = ("paper", "geodesic", "euclidean", "single_embedding", "single_embedding_worst", "rigid_icp", "nicp")
    ablations = sorted(n[len("register_"):-len("_s_per_scan")] for n in records
                       if n.endswith("_s_per_scan") and n[len("register_"):-len("_s_per_scan")] not in issue_rows)
    for m in [m for m in issue_rows if f"register_{m}_s_per_scan" in records] + ablations:
        row = [m] + [records.get(f"register_{m}_{c}_{k}_mm", float("nan")) for c in ("neutral", "moderate", "extreme")
                     for k in ("mean", "p95")] + [records.get(f"register_{m}_s_per_scan", float("nan"))]
        rows.append(row)
    fig = path.parent / "register_fig1.png"
    return Section("Registration benchmark (paper 3.1 step 1)", "Correspondence error against the truth (mm) on the seen "
                   "prototype vertices, per expression class, and seconds per scan (one core), from `make bench`. "
                   "`geodesic` is the stage's default (code method `dense`: Euclidean TPS + closest point + TPS "
                   "re-warp + ARAP refinement; it computes no geodesics). The geodesic-embedding candidates are "
                   "measured and off by default: `geodesic_embeddings` is the same refinement started from them "
                   "(conditioning-gated); the other `geodesic_*` rows are ablations of the default "
                   "(facepipe/bench/register.py says what each changes), except `geodesic_from_truth`: the "
                   "default's refinement started at the true correspondence, where its energy has its minimum "
                   "(what no better start can remove).",
                   [("one extreme scan: a geodesic embedding; Euclidean-only, paper and project results by error",
                     fig)] if fig.is_file() else [],
                   ["method", "neutral mean", "neutral p95", "moderate mean", "moderate p95", "extreme mean",
                    "extreme p95", "s / scan"], rows)


def _cleanup_section(ctx) -> Section:
    """Scan cleanup (issue 8): real scans before/after, and the numbers every cleaned scan's record holds."""
    figures, rows = [], []
    for item, path in sorted(ctx.inputs["real_meshes"].items()):
        if item not in ctx.inputs["clean_meshes"]:
            continue
        raw, clean = read_mesh(path), read_mesh(ctx.inputs["clean_meshes"][item])
        centre = np.median(clean.vertices, axis=0)
        span = 1.4 * float(np.ptp(clean.vertices[:, 1]))
        views = [render_scan(m.vertices, m.faces, m.colors, yaw_deg=25, pitch_deg=-5, size=256, centre=centre,
                             span_mm=span) for m in (raw, clean)]
        figures.append((f"{item}: raw | cleaned", _png(np.concatenate(views, axis=1))))
    for item, path in sorted(ctx.inputs["clean_records"].items()):
        r = read_json(path)
        before = np.median(list(r["landmark_distance_before_mm"].values()))
        after = np.median(list(r["landmark_distance_after_mm"].values()))
        rows.append([item, r["vertices_in"], r["vertices_out"], r["pieces"], r["components"], r["boundary_loops"],
                     r["mouth"], r["lip_cut_length_mm"], r["filled_area_mm2"], before, after])
    return Section("Scan cleanup (paper section 2)",
                   "Face region from the landmarks (the prototype warped onto them), repaired, holes and shadow gaps "
                   "filled by a faired fit, lips cut apart along their crease, remeshed. Landmark distances: median "
                   "distance (mm) of the landmarks to the raw and to the cleaned surface (after snapping). The "
                   "numbers against the truth are in the benchmarks (cleanup_*).", figures,
                   ["scan", "vertices in", "vertices out", "pieces in", "components", "boundary loops", "mouth",
                    "lip cut (mm)", "filled (mm²)", "landmarks raw (mm)", "landmarks clean (mm)"], rows)


MISSING_RGB = np.array([0.35, 0.55, 0.95])   # registered vertices flagged: no scan under them
DISAGREE_RGB = np.array([0.95, 0.45, 0.2])   # ... and those whose candidates disagreed


def _register_examples(records: dict, real: set[str]) -> list[str]:
    """The items shown as figures: every real scan, and the simulated ones with the fewest, median and most flags."""
    shown = sorted(i for i in records if i in real)
    sim = sorted((records[i]["n_missing"] + records[i]["n_disagree"], i) for i in records if i not in real)
    if sim:
        shown += list(dict.fromkeys(sim[k][1] for k in (0, len(sim) // 2, len(sim) - 1)))
    return shown


def _registration_stage_section(ctx) -> Section:
    """Stage register (issue 9): per scan what the registration used and flagged; cleaned scan | registered prototype."""
    records = {item: read_json(path) for item, path in sorted(ctx.inputs["register_records"].items())}
    rows, figures = [], []
    for item, r in records.items():
        flags = np.asarray(r["flags"])
        seen = flags == 0
        dist = np.asarray(r["distance_mm"])
        rows.append([item, r["method"], len(r["landmarks_used"]), ", ".join(r["landmarks_missing"]) or "-",
                     100.0 * r["n_missing"] / r["vertices"], r["n_disagree"],
                     float(np.percentile(dist[seen], 95)) if seen.any() else float("nan"),
                     float(np.mean(r["confidence"]))])
    for item in _register_examples(records, set(ctx.inputs.get("real_meshes") or {})):
        clean, reg = read_mesh(ctx.inputs["clean_meshes"][item]), read_mesh(ctx.inputs["registered"][item])
        flags = np.asarray(records[item]["flags"])
        bits = records[item]["flag_bits"]
        colours = np.full((len(reg.vertices), 3), 0.8)
        colours[(flags & bits["missing"]) > 0] = MISSING_RGB
        colours[(flags & bits["disagree"]) > 0] = DISAGREE_RGB
        centre = np.median(clean.vertices, axis=0)
        span = 1.4 * float(np.ptp(clean.vertices[:, 1]))
        views = [render_scan(clean.vertices, clean.faces, clean.colors, yaw_deg=25, pitch_deg=-5, size=224,
                             centre=centre, span_mm=span),
                 render_scan(reg.vertices, reg.faces, colours, yaw_deg=25, pitch_deg=-5, size=224, centre=centre,
                             span_mm=span)]
        figures.append((f"{item}: cleaned | registered", _png(np.concatenate(views, axis=1))))
    return Section("Registration (stage register, paper 3.1 step 1)",
                   "The prototype registered onto every cleaned scan, in the prototype's topology. Figures: the "
                   "cleaned scan and the registered prototype (blue: no scan under the vertex, placed by the "
                   "deformation and filled from the model by the PDM stage; orange: the candidates disagreed). "
                   "Table: landmarks used and missing, the share of prototype vertices flagged as unseen, the "
                   "disagreeing ones, the 95th percentile of the seen vertices' distance to the scan surface (mm) and "
                   "the mean confidence. The error against the truth is in the registration benchmark below.",
                   figures, ["scan", "method", "landmarks used", "landmarks missing", "unseen (%)", "disagree",
                             "p95 distance to scan (mm)", "mean confidence"], rows)


def _model_section(ctx) -> list[Section]:
    """PDM and models (issue 10): the stages' figures and numbers, and the bench's truth measures when present."""
    pdm, mod = read_json(ctx.inputs["pdm_summary"]), read_json(ctx.inputs["model_summary"])
    bench_dir = ctx.inputs["bench"].parent if ctx.inputs.get("bench") is not None else None
    figures = [("the 3 strongest expression modes at -2, 0, +2 sd on the mean identity (Fig. 3)", ctx.inputs["model_expression"]),
               ("the same modes on another identity (Fig. 4)", ctx.inputs["model_transfer"]),
               ("cumulative variance of the identity, expression and texture models", ctx.inputs["model_variance"]),
               ("the PDM's mean vertex change per iteration", ctx.inputs["pdm_iterations"]),
               ("final PDM shapes: filled from the model (1) or placed on the scan (0)", ctx.inputs["pdm_shapes"]),
               ("mean texture (prototype UV layout, lighting divided out)", ctx.inputs["model_texture"])]
    header, rows = ["iteration", "mean change (mm)"], [[str(k + 1), c] for k, c in enumerate(pdm["changes_mm"])]
    if bench_dir is not None:
        for name, caption in (("model_fig2.png", "final PDM shapes coloured by correspondence error against the truth (Fig. 2)"),
                              ("model_pdm_iterations.png", "correspondence error per class and iteration (truth)"),
                              ("model_curves.png", "compactness, generalisation, specificity, principal angles")):
            if (bench_dir / name).is_file():
                figures.append((caption, bench_dir / name))
        it_path = bench_dir / "model_pdm_iterations.json"
        if it_path.is_file():
            header = ["iteration", "mean change (mm)"] + [f"{c} {k} (mm)" for c in ("neutral", "moderate", "extreme")
                                                          for k in ("mean", "p95")] + ["unseen mean (mm)"]
            rows = []
            for r in json.loads(it_path.read_text()):
                un = [r[f"{c}_unseen"] for c in ("neutral", "moderate", "extreme") if r[f"{c}_unseen"]["n"]]
                un_mean = sum(u["mean"] * u["n"] for u in un) / max(sum(u["n"] for u in un), 1)
                rows.append([r["iteration"], r["change_mm"]] + [r[f"{c}_seen"][k] for c in ("neutral", "moderate", "extreme")
                                                                 for k in ("mean", "p95")] + [un_mean])
    poor = ", ".join(pdm["poorly_registered"]) or "none"
    text = (f"Stage pdm: {len(pdm['items'])} registered scans, {pdm['iterations']} iterations "
            f"({'converged' if pdm['converged'] else 'stopped at max_iterations'}); poorly registered, left out of the "
            f"model: {poor}; not registered upstream: {', '.join(pdm['left_out_upstream']) or 'none'}. Stage model: "
            f"identity {mod['identity_modes']} modes from {len(mod['identity_items'])} neutral scans "
            f"({', '.join(i for i in mod['identity_items'] if not i.startswith(('id', 'expr'))) or 'no real scans'} "
            f"among them), expression {mod['expression_modes']} modes from {len(mod['expression_items'])} scans "
            f"(3 modes carry {mod['expression_var3_pct']:.1f} % of the variability; paper: 84 %), texture "
            f"{mod['texture_modes']} modes. Iteration 'registration' is the register stage's output, '0' after the "
            "PDM's trust test and prototype fill, before any PCA. Errors against the truth on the prototype vertices "
            "the scanner saw (the registration benchmark's definition), from `make bench`.")
    sections = [Section("PDM and face models (paper 3.1 steps 2-3, 3.2)", text, figures, header, rows)]
    curves_path = None if bench_dir is None else bench_dir / "model_curves.json"
    if curves_path is not None and curves_path.is_file():
        crow = []
        for name, c in json.loads(curves_path.read_text()).items():
            angles = c.get("principal_angle_deg", [float("nan")] * len(c["ks"]))
            for k, cp, g, sp, a in zip(c["ks"], c["compactness_pct"], c["generalisation_mm"], c["specificity_mm"], angles):
                crow.append([name, k, cp, g, sp, a])
        sections.append(Section("Model measures (identity and expression)",
                                "Compactness (cumulative variance), generalisation (leave-one-out reconstruction, mm "
                                "per vertex), specificity (random samples to the nearest training shape, mm per vertex) "
                                "and the largest principal angle between the first k learned modes and the span of "
                                "the true shapes (identity) or the true offsets (expression): 0 = the learned modes lie "
                                "in the true space, 90 = one of them is orthogonal to it (registration error learned as "
                                "a mode). From `make bench` (build/bench/model_curves.json).", [],
                                ["model", "modes k", "compactness (%)", "generalisation (mm)", "specificity (mm)",
                                 "principal angle (deg)"], crow))
    return sections


def run(ctx):
    sections = [_scans_section(ctx), _images_section(ctx), _real_scans_section(ctx), _photos_section(ctx)]
    if ctx.inputs.get("clean_records"):
        sections.append(_cleanup_section(ctx))
    if ctx.inputs.get("register_records"):
        sections.append(_registration_stage_section(ctx))
    if ctx.inputs.get("fit_params"):
        sections.append(_fit_section(ctx, "fit_params", "fit_overlays", "Fits to the synthetic photographs",
                                     "Stage fit (paper 3.3, Figs. 5-6): sample | model | model over the sample, "
                                     "model landmarks in green; pose from 5 landmarks, then the staged fit."))
    if ctx.inputs.get("photo_fit_params"):
        sections.append(_fit_section(ctx, "photo_fit_params", "photo_fit_overlays", "Fits to the real photographs",
                                     "Stage fit_photos: the same fit from the 5 landmarks 36, 45, 30, 48, 54."))
    if ctx.inputs.get("pdm_summary") and ctx.inputs.get("model_summary"):
        sections += _model_section(ctx)
    if ctx.inputs.get("bench") is not None:
        reg = _register_section(ctx.inputs["bench"])
        if reg is not None:
            sections.append(reg)
        sections.append(_bench_section(ctx.inputs["bench"]))
    write_html(ctx.outputs["html"], "facepipe report: sample dataset", sections)
    return {"sections": len(sections), "scans": len(ctx.inputs["scans"]), "left_out": ctx.left_out}
