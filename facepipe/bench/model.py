"""PDM and model measurements against the ground truth (issue 10; bench and tests only, never processing code).

Truth and scoring are the registration benchmark's (:mod:`facepipe.bench.register`, reused,
not copied): each prototype vertex's true place on a simulated scan is its ICT place
(``prototype.npz``: ``ict_tri``, ``ict_bary``) on the scan's true shape and pose
(``scans/ITEM.truth.npz``); a vertex is *seen* when its true point lies within 2 mm of a
raw model-surface vertex of the scan; classes by the true expression's largest displacement
on the narrow face: neutral < 3 mm (all identity scans), moderate 3–10 mm, extreme > 10 mm.
Eye-cap vertices have no ICT place and are left out.

Inputs: the outputs of ``make model`` in the build directory (:func:`facepipe.bench.build_dir`): ``pdm/shapes.npz``,
``pdm/history.npz`` (every iteration's shapes), ``model/model.npz``, ``scans/``.
Writes beside the results (``build/bench/``): ``model_pdm_iterations.png`` (error per class
per iteration), ``model_curves.png`` + ``model_curves.json`` (compactness, generalisation,
specificity, principal angles per mode count), ``model_fig2.png`` (registered shapes
coloured by their per-vertex error, like the paper's Fig. 2).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from facepipe.atomic import write_text
from facepipe.bench import build_dir
from facepipe.bench.register import CLASSES, expression_class, seen_mask, true_points

SPECIFICITY_SAMPLES = 200


def load_truth(build: Path, items: list[str]) -> dict:
    """{item: (true points (N,3) scan frame, seen (N,) bool, class, truth npz)} for the simulated items."""
    from facepipe.io import read_mesh

    out = {}
    for it in items:
        tp = build / "scans" / f"{it}.truth.npz"
        if not tp.is_file():
            continue
        truth = np.load(tp)
        X = true_points(truth)
        seen = seen_mask(read_mesh(build / "scans" / f"{it}.ply").vertices, truth, X)
        out[it] = (X, seen, expression_class(truth)[0], truth)
    return out


def _errors(shapes: np.ndarray, items: list[str], truth: dict) -> dict:
    """{class: {"seen": errors of seen vertices, "unseen": errors of unseen ones}} (mm), shapes (S,N,3)."""
    out = {c: {"seen": [], "unseen": []} for c in CLASSES}
    for k, it in enumerate(items):
        if it not in truth:
            continue
        X, seen, cls, _ = truth[it]
        e = np.linalg.norm(shapes[k] - X, axis=1)
        fin = np.isfinite(e)
        out[cls]["seen"].append(e[seen & fin])
        out[cls]["unseen"].append(e[~seen & fin])
    return {c: {k: (np.concatenate(v) if v else np.array([])) for k, v in d.items()} for c, d in out.items()}


def _stat(a: np.ndarray) -> dict:
    if len(a) == 0:
        return {"mean": float("nan"), "median": float("nan"), "p95": float("nan"), "n": 0}
    return {"mean": float(a.mean()), "median": float(np.median(a)), "p95": float(np.percentile(a, 95)), "n": int(len(a))}


def iteration_table(build: Path, truth: dict) -> list[dict]:
    """Per row (the registration's output, then PDM iteration 0 = trusted placements + prototype
    fill, 1, 2, …): mean vertex change (mm) and per class the seen/unseen error statistics."""
    h = np.load(build / "pdm" / "history.npz")
    items = [str(s) for s in h["items"]]
    rows = []
    stages = [("registration", h["registered"])] + [(str(i), h["shapes"][i]) for i in range(len(h["shapes"]))]
    changes = [float("nan"), float("nan")] + [float(c) for c in h["changes"]]
    for (name, shapes), ch in zip(stages, changes):
        e = _errors(np.asarray(shapes, np.float64), items, truth)
        rows.append({"iteration": name, "change_mm": ch,
                     **{f"{c}_{k}": _stat(e[c][k]) for c in CLASSES for k in ("seen", "unseen")}})
    return rows


def iterations_figure(rows: list[dict], path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    x = np.arange(len(rows))
    fig, ax = plt.subplots(1, 3, figsize=(14, 3.6))
    for c, col in zip(CLASSES, ("C0", "C1", "C3")):
        ax[0].plot(x, [r[f"{c}_seen"]["mean"] for r in rows], "o-", color=col, label=f"{c} mean")
        ax[0].plot(x, [r[f"{c}_seen"]["p95"] for r in rows], "s--", color=col, alpha=0.6, label=f"{c} p95")
        ax[1].plot(x, [r[f"{c}_unseen"]["mean"] for r in rows], "o-", color=col, label=c)
    ax[2].semilogy(x[2:], [r["change_mm"] for r in rows[2:]], "ko-")
    labels = ["reg."] + [r["iteration"] for r in rows[1:]]
    for a, t in zip(ax, ("seen vertices: correspondence error (mm)", "vertices the scanner did not see: error (mm)",
                         "mean vertex change per iteration (mm)")):
        a.set_xticks(x, labels, fontsize=8)
        a.set_title(t, fontsize=9)
        a.grid(alpha=0.3)
    ax[0].legend(fontsize=7, ncol=2)
    ax[1].legend(fontsize=7)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=90)
    plt.close(fig)


def _true_identity(truth: dict, items: list[str], tm_at, ict, R_frame: dict) -> np.ndarray:
    """True neutral shapes (S,N,3) of ``items`` at the prototype vertices, in the model's frame."""
    return np.array([tm_at(ict.shape(truth[it][3]["identity"], None)) @ R_frame[it].T for it in items])


def subspace_angles(learned: np.ndarray, true: np.ndarray, ks: list[int]) -> dict[int, float]:
    """{k: largest principal angle (degrees) between the first k learned modes (D,K) and the
    span of all the true data's (S,D) directions (rows, as given: the caller centres identity
    shapes, not expression offsets)}: 0 = every learned mode lies in the true space, 90 =
    some learned mode is orthogonal to it (registration noise learned as a mode)."""
    from facepipe.pdm.pca import principal_angles, thin_svd

    _, Vt = thin_svd(true)
    out = {}
    for k in ks:
        kk = min(k, learned.shape[1])
        out[k] = float(np.degrees(principal_angles(learned[:, :kk], Vt.T).max()))
    return out


def mean_angle(learned: np.ndarray, true: np.ndarray, k: int) -> float:
    """Mean principal angle (degrees) between the first k learned modes and the first k PCA directions of the true data."""
    from facepipe.pdm.pca import principal_angles, thin_svd

    _, Vt = thin_svd(true)
    k = min(k, learned.shape[1], Vt.shape[0])
    return float(np.degrees(principal_angles(learned[:, :k], Vt[:k].T)).mean())


def model_measures(build: Path, truth: dict, model, shapes_npz) -> tuple[dict, list[dict]]:
    """Compactness, generalisation (LOO), specificity per mode count for the identity and the
    expression models; the true-offset/true-identity reconstruction errors and principal angles.
    Returns (curves (JSON-able), records)."""
    from facepipe.io.ict import load_ict
    from facepipe.pdm.model import pooled_expression_offsets
    from facepipe.pdm.pca import fit_pca, generalisation, specificity
    from facepipe.pdm.procrustes import fit_similarity, generalized_procrustes
    from facepipe import DATA_DIR

    proto = np.load(DATA_DIR / "prototype" / "prototype.npz")
    P = proto["vertices"]
    tri, bary = proto["ict_tri"].astype(np.int64), proto["ict_bary"].astype(np.float64)
    on = tri >= 0
    ict = load_ict(DATA_DIR / "ict-face" / "ict_face_lite.npz")
    corners = ict.faces[np.maximum(tri, 0)]

    def at(v):
        x = np.einsum("nk,nkd->nd", bary, v[corners])
        x[~on] = np.nan
        return x

    items = [str(s) for s in shapes_npz["items"]]
    idx = {it: i for i, it in enumerate(items)}
    S, O = shapes_npz["shapes"], shapes_npz["observed"]
    N = len(P)
    info = model.info
    ident_items, expr_items, people = info["identity_items"], info["expression_items"], info["expression_people"]
    curves: dict = {}
    recs: list[dict] = []
    # --- the training data exactly as the model stage builds it
    to_p = {it: fit_similarity(S[idx[it]], P, O[idx[it]].astype(float)) for it in ident_items}
    neutrals = generalized_procrustes(np.array([to_p[it].apply(S[idx[it]]) for it in ident_items])).aligned
    offsets, _ = pooled_expression_offsets(S, O, P, {idx[n]: [idx[it] for it in g] for n, g in people.items()})
    person_of = {it: n for n, g in people.items() for it in g}     # expression item -> its person's neutral item
    for name, pca, data, centred in (("identity", model.identity, neutrals.reshape(len(neutrals), -1), True),
                                     ("expression", model.expression, offsets.reshape(len(offsets), -1), False)):
        K = pca.n_modes
        ks = sorted(set([1, 2, 3, 5, 10, 15, 20, len(data) - 2, K]) & set(range(1, K + 1)))
        loo_ks = [k for k in ks if k <= len(data) - 2]
        gen = generalisation(data, ks=loo_ks, n_points=N) if len(data) >= 3 else {}
        spec = specificity(pca, data, ks, n_samples=SPECIFICITY_SAMPLES, n_points=N)
        curves[name] = {"modes": K, "training_shapes": len(data), "ks": ks,
                        "compactness_pct": [float(100 * pca.cumulative_fraction()[k - 1]) for k in ks],
                        "generalisation_mm": [gen.get(k, float("nan")) for k in ks],
                        "specificity_mm": [spec[k] for k in ks], "centred": centred}
    # --- truth: the same people/expressions, rotated into the model's frame
    sim = [it for it in ident_items if it in truth]
    if len(sim) >= 3:
        # each scan's model frame -> the model's frame: the scan's pose, then the stage's alignment
        R = {it: to_p[it].R @ np.asarray(truth[it][3]["rotation"]) for it in sim}
        T_id = _true_identity(truth, sim, at, ict, R)                     # (S,N,3), NaN on caps
        Xt = T_id[:, on].reshape(len(sim), -1)
        Xt = Xt - Xt.mean(0)
        B = model.identity.basis.reshape(N, 3, -1)[on].reshape(-1, model.identity.n_modes)
        ks = curves["identity"]["ks"]
        ang = subspace_angles(B, Xt, ks)
        # true identity deviations (aligned rigidly to the model mean) reconstructed by the learned modes
        mean = model.identity.mean.reshape(N, 3)
        rec_err = []
        for t in T_id:
            Tt = fit_similarity(np.nan_to_num(t), mean, on.astype(float))
            v = (Tt.apply(np.nan_to_num(t)) - mean)[on].reshape(-1)
            r = v - B @ (B.T @ v)
            rec_err.append(float(np.sqrt((r.reshape(-1, 3) ** 2).sum(1).mean())))
        curves["identity"]["principal_angle_deg"] = [ang[k] for k in ks]
        recs.append({"name": "model_id_true_rms_mm", "value": float(np.mean(rec_err)), "unit": "mm", "better": "lower",
                     "context": {"scans": len(sim), "note": "RMS per vertex of each true neutral (rigidly aligned to "
                                 "the learned mean) minus its projection on the learned identity modes; includes the "
                                 "mean's own error"}})
        k5 = 5 if 5 in ang else max(ks)
        recs.append({"name": "model_id_angle_k5_deg", "value": ang[k5], "unit": "deg", "better": "lower",
                     "context": {"note": f"largest principal angle between the first {k5} learned identity modes and "
                                 "the span of the true neutral shapes", "mean_angle_vs_true_first_k_deg":
                                 round(mean_angle(B, Xt, k5), 1), **{f"k{k}": round(v, 1) for k, v in ang.items()}}})
    exs = [it for it in expr_items if it in truth and person_of[it] in truth]
    if exs:
        def true_offset(it):   # ICT frame of the person -> the model's: the neutral scan's pose, then the stage's alignment
            n = person_of[it]
            Q = to_p[n].R @ np.asarray(truth[n][3]["rotation"])
            ident = truth[n][3]["identity"]
            return (at(ict.shape(ident, truth[it][3]["expression"])) - at(ict.shape(ident, None))) @ Q.T

        T_ex = np.array([true_offset(it) for it in exs])
        Bx = model.expression.basis.reshape(N, 3, -1)[on].reshape(-1, model.expression.n_modes)
        rms = []
        for t in T_ex:
            v = t[on].reshape(-1)
            r = v - Bx @ np.linalg.lstsq(Bx, v, rcond=None)[0]
            rms.append(float(np.sqrt((r.reshape(-1, 3) ** 2).sum(1).mean())))
        learned = offsets[[expr_items.index(it) for it in exs]]
        d = np.linalg.norm(learned - T_ex, axis=2)[:, on]
        ks = curves["expression"]["ks"]
        ang = subspace_angles(Bx, T_ex[:, on].reshape(len(exs), -1), ks)
        curves["expression"]["principal_angle_deg"] = [ang[k] for k in ks]
        recs.append({"name": "model_expr_true_offset_rms_mm", "value": float(np.mean(rms)), "unit": "mm",
                     "better": "lower",
                     "context": {"scans": len(exs), "modes": model.expression.n_modes,
                                 "learned_offset_rms_mm": round(float(np.sqrt((d ** 2).mean())), 3),
                                 "note": "RMS per vertex of each true offset (rotated into the model frame) minus its "
                                         "projection on the learned modes"}})
        k3 = 3 if 3 in ang else max(ks)
        recs.append({"name": "model_expr_angle_k3_deg", "value": ang[k3], "unit": "deg", "better": "lower",
                     "context": {"note": f"largest principal angle between the first {k3} learned expression modes and "
                                 "the span of the true offsets", "mean_angle_vs_true_first_k_deg":
                                 round(mean_angle(Bx, T_ex[:, on].reshape(len(exs), -1), k3), 1),
                                 **{f"k{k}": round(v, 1) for k, v in ang.items()}}})
    for name, key in (("identity", "id"), ("expression", "expr")):
        c = curves[name]
        recs.append({"name": f"model_{key}_specificity_mm", "value": c["specificity_mm"][-1], "unit": "mm",
                     "better": "lower", "context": {"modes": c["ks"][-1], "samples": SPECIFICITY_SAMPLES}})
    return curves, recs


def curves_figure(curves: dict, path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    keys = [("compactness_pct", "compactness: cumulative variance (%)"),
            ("generalisation_mm", "generalisation: leave-one-out error (mm)"),
            ("specificity_mm", "specificity: sample to nearest training shape (mm)"),
            ("principal_angle_deg", "largest angle, learned k modes vs true span (deg)")]
    fig, ax = plt.subplots(1, 4, figsize=(16, 3.4))
    for name, c in curves.items():
        for a, (k, t) in zip(ax, keys):
            if k in c:
                a.plot(c["ks"], c[k], "o-", label=name)
            a.set_title(t, fontsize=9)
            a.set_xlabel("modes")
            a.grid(alpha=0.3)
    ax[0].legend(fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=90)
    plt.close(fig)


def fig2(build: Path, shapes_npz, truth: dict, path: Path) -> None:
    """The paper's Fig. 2: final PDM shapes, top row expression scans, bottom identity scans,
    coloured by their per-vertex error against the truth (mm; eye caps 0)."""
    from facepipe.pdm import figures
    from facepipe.pdm.procrustes import fit_similarity
    from facepipe import DATA_DIR

    P = np.load(DATA_DIR / "prototype" / "prototype.npz")["vertices"]
    items = [str(s) for s in shapes_npz["items"]]
    ext = [it for it in items if it in truth and truth[it][2] == "extreme"]
    ids = [it for it in items if it in truth and it.startswith("id")]
    show = ext[:: max(1, len(ext) // 3)][:3] + ids[:: max(1, len(ids) // 2)][:2]
    panel = {}
    for it in show:
        k = items.index(it)
        X = shapes_npz["shapes"][k]
        e = np.linalg.norm(X - truth[it][0], axis=1)
        panel[f"{it} ({truth[it][2]}): {np.nanmean(e[truth[it][1]]):.2f} mm"] = (X, e, fit_similarity(X, P).R)
    figures.shapes_figure(path, panel, np.load(DATA_DIR / "prototype" / "prototype.npz")["faces"],
                          label="correspondence error (mm)", vmax=8.0)


def benchmarks(quick: bool = False) -> list[dict]:
    """Records of issue 10 on the outputs of ``make model`` (module docstring); none (and a
    message) when they are missing. pdm_iterations; pdm_register_<class>_{mean,p95}_mm after
    the iterations (the issue's: extreme) and pdm_input_<class>_mean_mm (the registration's),
    pdm_unseen_mean_mm (vertices the scanner did not see); model_expr_var3_pct;
    model_id/expr_generalisation_mm (leave-one-out, all modes); model_expr_true_offset_rms_mm;
    principal angles, specificity, the true identity reconstruction."""
    from facepipe.pdm.modelfile import load_model

    build = build_dir()
    shapes_path, model_path = build / "pdm" / "shapes.npz", build / "model" / "model.npz"
    if not shapes_path.is_file() or not model_path.is_file() or not (build / "pdm" / "history.npz").is_file():
        print(f"bench: model: no {shapes_path} / {model_path} / pdm/history.npz (run `make model` first): no records")
        return []
    d = np.load(shapes_path)
    items = [str(s) for s in d["items"]]
    model = load_model(model_path)
    truth = load_truth(build, items)
    out_dir = build / "bench"
    rows = iteration_table(build, truth)
    write_text(out_dir / "model_pdm_iterations.json", json.dumps(rows, indent=1))
    iterations_figure(rows, out_dir / "model_pdm_iterations.png")
    classes = {c: [it for it in truth if truth[it][2] == c] for c in CLASSES}
    summary_path = build / "pdm" / "summary.json"
    summary = json.loads(summary_path.read_text()) if summary_path.is_file() else {}
    ctx = {"build": str(build), "scans": len(items), "simulated": len(truth),
           "class_sizes": {c: len(v) for c, v in classes.items()},
           "poorly_registered": [it for it, a in zip(items, d["accepted"]) if not a],
           # > 0: the iterations are those of the second iterated PDM, after the model-based re-registration
           "model_rest_mix": summary.get("model_rest_mix", 0.0)}
    recs = [{"name": "pdm_iterations", "value": int(len(d["changes"])), "unit": "iterations", "better": "lower",
             "context": {**ctx, "changes_mm": [round(float(c), 3) for c in d["changes"]]}}]
    final, reg = rows[-1], rows[0]
    for c in CLASSES:
        if final[f"{c}_seen"]["n"] == 0:
            continue
        per_it = {r["iteration"]: round(r[f"{c}_seen"]["mean"], 3) for r in rows}
        recs.append({"name": f"pdm_register_{c}_mean_mm", "value": final[f"{c}_seen"]["mean"], "unit": "mm",
                     "better": "lower", "context": {**ctx, "per_iteration_mean_mm": per_it,
                                                    "registration_mean_mm": round(reg[f"{c}_seen"]["mean"], 3)}})
        recs.append({"name": f"pdm_register_{c}_p95_mm", "value": final[f"{c}_seen"]["p95"], "unit": "mm",
                     "better": "lower", "context": {**ctx, "registration_p95_mm": round(reg[f"{c}_seen"]["p95"], 3)}})
        recs.append({"name": f"pdm_input_{c}_mean_mm", "value": reg[f"{c}_seen"]["mean"], "unit": "mm",
                     "better": "lower", "context": {**ctx, "note": "the registration stage's output, before the PDM"}})
    uns = np.concatenate([_errors(np.asarray(np.load(build / "pdm" / "history.npz")["shapes"][-1], float), items, truth)
                          [c]["unseen"] for c in CLASSES])
    uns0 = np.concatenate([_errors(np.asarray(np.load(build / "pdm" / "history.npz")["registered"], float), items, truth)
                           [c]["unseen"] for c in CLASSES])
    recs.append({"name": "pdm_unseen_mean_mm", "value": float(uns.mean()) if len(uns) else float("nan"), "unit": "mm",
                 "better": "lower", "context": {**ctx, "registration_mm": round(float(uns0.mean()), 3) if len(uns0) else None,
                                                "note": "vertices whose true point the scanner did not see"}})
    cum = model.expression.cumulative_fraction()
    recs.append({"name": "model_expr_var3_pct", "value": float(100 * cum[min(2, len(cum) - 1)]), "unit": "%",
                 "better": "higher", "context": {**ctx, "paper": 84.0, "modes": int(model.expression.n_modes)}})
    curves, more = model_measures(build, truth, model, d)
    write_text(out_dir / "model_curves.json", json.dumps(curves, indent=1))
    curves_figure(curves, out_dir / "model_curves.png")
    fig2(build, d, truth, out_dir / "model_fig2.png")
    for name, key in (("identity", "id"), ("expression", "expr")):
        c = curves[name]
        g = [v for v in c["generalisation_mm"] if np.isfinite(v)]
        if g:
            ks = [k for k, v in zip(c["ks"], c["generalisation_mm"]) if np.isfinite(v)]
            recs.append({"name": f"model_{key}_generalisation_mm", "value": float(g[-1]), "unit": "mm",
                         "better": "lower", "context": {**ctx, "modes": ks[-1], "training_shapes": c["training_shapes"],
                                                        "note": "leave-one-out, centred PCA of the others, all their modes"}})
    return recs + more


if __name__ == "__main__":          # python -m facepipe.bench.model: the records on stdout
    for r in benchmarks():
        print(f"{r['name']:40s} {r['value']:9.3f} {r['unit']}")
