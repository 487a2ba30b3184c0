"""Ground truth for the PDM and model measurements (bench and tests only; never processing code).

Each prototype vertex's place on the ICT neutral (``data/prototype/prototype.npz``:
``ict_tri``, ``ict_bary``) evaluated with a simulated scan's identity, expression and pose
(``build/scans/ITEM.truth.npz``) is where that vertex truly belongs on the scan (the
registration issue's definition). The eye-cap vertices have no ICT place and are left out.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import igl
import numpy as np

from facepipe import DATA_DIR
from facepipe.io.ict import IctModel, load_ict

PROTOTYPE = DATA_DIR / "prototype" / "prototype.npz"
ICT = DATA_DIR / "ict-face" / "ict_face_lite.npz"
SEEN_MM = 1.0     # a true point within this distance of the scan surface counts as seen


@dataclass
class Truth:
    """Per scan: true prototype-vertex positions (N,3) mm in the scan frame (NaN on eye caps),
    the same without pose (model frame), identity (K,) and expression weights (53,),
    pose (R (3,3), t (3,)), the largest true expression displacement on the face (mm)."""

    position: np.ndarray
    model_position: np.ndarray
    identity: np.ndarray
    expression: np.ndarray
    R: np.ndarray
    t: np.ndarray
    max_expression_mm: float


class TruthMaker:
    """Evaluates prototype vertices on the ICT model (loaded once)."""

    def __init__(self, ict_path: Path = ICT, prototype_path: Path = PROTOTYPE):
        self.ict: IctModel = load_ict(ict_path)
        p = np.load(prototype_path)
        self.tri = p["ict_tri"].astype(np.int64)
        self.bary = p["ict_bary"].astype(np.float64)
        self.on_ict = self.tri >= 0
        self.corners = self.ict.faces[np.maximum(self.tri, 0)]        # (N,3) ICT vertices

    def at(self, vertices_ict: np.ndarray) -> np.ndarray:
        """Prototype-vertex positions (N,3) on an ICT-topology shape (V,3); NaN on eye caps."""
        x = np.einsum("nk,nkd->nd", self.bary, vertices_ict[self.corners])
        x[~self.on_ict] = np.nan
        return x

    def identity_offsets(self, k: int | None = None) -> np.ndarray:
        """True identity modes at the prototype vertices, (K, N, 3) mm (NaN on eye caps)."""
        modes = self.ict.identity_modes if k is None else self.ict.identity_modes[:k]
        return np.stack([self.at(m.astype(np.float64)) for m in modes])

    def expression_offsets(self, identity: np.ndarray, weights: np.ndarray) -> np.ndarray:
        """True expression offset at the prototype vertices (N,3) mm for one person (blend shapes are additive)."""
        return self.at(self.ict.shape(identity, weights)) - self.at(self.ict.shape(identity, None))

    def load(self, truth_path: Path) -> Truth:
        t = np.load(truth_path)
        shape = self.ict.shape(t["identity"], t["expression"])
        neutral = self.ict.shape(t["identity"], None)
        xm = self.at(shape)
        disp = np.linalg.norm(xm - self.at(neutral), axis=1)
        R, tr = t["rotation"], t["translation"]
        return Truth(xm @ R.T + tr, xm, t["identity"], t["expression"], R, tr, float(np.nanmax(disp)))


def seen_mask(position: np.ndarray, scan_vertices: np.ndarray, scan_faces: np.ndarray) -> np.ndarray:
    """(N,) bool: the true point lies within SEEN_MM of the scan surface (and is not NaN)."""
    ok = np.isfinite(position).all(1)
    seen = np.zeros(len(position), bool)
    d2, _, _ = igl.point_mesh_squared_distance(position[ok], scan_vertices, scan_faces)
    seen[np.nonzero(ok)[0]] = d2 <= SEEN_MM ** 2
    return seen


def expression_class(max_expression_mm: float) -> str:
    """neutral (< 3 mm), moderate (3–10 mm), extreme (> 10 mm), as the registration issue defines."""
    if max_expression_mm < 3.0:
        return "neutral"
    return "moderate" if max_expression_mm <= 10.0 else "extreme"


def _build_dir() -> Path:
    import os

    from facepipe import PROJECT_ROOT

    return Path(os.environ.get("FACEPIPE_BUILD_DIR", PROJECT_ROOT / "build"))


def benchmarks(quick: bool = False) -> list[dict]:
    """Records of issue 10, measured on the outputs of ``make model`` in the build directory
    (``FACEPIPE_BUILD_DIR``, default ``build/``) against the simulated scans' truth:

    pdm_iterations; pdm_register_extreme_mean_mm / _p95_mm (final PDM shapes vs the true
    points, extreme class, over the vertices whose true point the scanner saw);
    model_expr_var3_pct (cumulative variance of 3 expression modes); model_id_generalisation_mm
    and model_expr_generalisation_mm (leave-one-out, all modes, mean per-vertex distance);
    model_expr_true_offset_rms_mm (RMS per vertex of the true expression offsets after
    projection onto the learned expression modes).
    """
    from facepipe.io import read_mesh
    from facepipe.pdm.modelfile import load_model
    from facepipe.pdm.pca import generalisation

    build = _build_dir()
    shapes_path, model_path = build / "pdm" / "shapes.npz", build / "model" / "model.npz"
    if not shapes_path.is_file() or not model_path.is_file():
        print(f"bench: model: no {shapes_path} / {model_path} (run `make model` first): no records")
        return []
    d = np.load(shapes_path)
    items = [str(s) for s in d["items"]]
    model = load_model(model_path)
    tm = TruthMaker()
    errs = {"neutral": [], "moderate": [], "extreme": []}
    offsets_true, offsets_items = [], []
    for k, it in enumerate(items):
        tp = build / "scans" / f"{it}.truth.npz"
        if not tp.is_file():
            continue
        tr = tm.load(tp)
        scan = read_mesh(build / "clean" / f"{it}.ply")
        seen = seen_mask(tr.position, scan.vertices, scan.faces)
        e = np.linalg.norm(d["shapes"][k] - tr.position, axis=1)[seen]
        errs[expression_class(tr.max_expression_mm)].append(e)
        if it in model.info.get("expression_items", []):
            offsets_true.append(tr.model_position - tm.at(tm.ict.shape(tr.identity, None)))
    ctx = {"build": str(build), "scans": len(items)}
    recs = [{"name": "pdm_iterations", "value": int(len(d["changes"])), "unit": "iterations", "better": "lower",
             "context": ctx}]
    ext = np.concatenate(errs["extreme"]) if errs["extreme"] else np.array([np.nan])
    recs += [{"name": "pdm_register_extreme_mean_mm", "value": float(np.mean(ext)), "unit": "mm", "better": "lower",
              "context": ctx},
             {"name": "pdm_register_extreme_p95_mm", "value": float(np.percentile(ext, 95)), "unit": "mm",
              "better": "lower", "context": ctx}]
    cum = model.expression.cumulative_fraction()
    recs.append({"name": "model_expr_var3_pct", "value": float(100 * cum[min(2, len(cum) - 1)]), "unit": "%",
                 "better": "higher", "context": {**ctx, "paper": 84.0}})
    N = model.n_vertices
    idx = {it: i for i, it in enumerate(items)}
    ident = np.array([d["aligned"][idx[it]].reshape(-1) for it in model.info["identity_items"]])
    g_id = generalisation(ident, ks=[len(ident) - 2], n_points=N)
    recs.append({"name": "model_id_generalisation_mm", "value": float(list(g_id.values())[0]), "unit": "mm",
                 "better": "lower", "context": {**ctx, "modes": len(ident) - 2}})
    ex = model.expression
    if offsets_true:
        T = np.array(offsets_true)                       # (E,N,3), NaN on eye caps
        on = np.isfinite(T[0]).all(1)
        B = ex.basis.reshape(N, 3, -1)[on].reshape(-1, ex.n_modes)
        rms = []
        for t in T:
            v = t[on].reshape(-1)
            r = v - B @ np.linalg.lstsq(B, v, rcond=None)[0]
            rms.append(np.sqrt((r.reshape(-1, 3) ** 2).sum(1).mean()))
        recs.append({"name": "model_expr_true_offset_rms_mm", "value": float(np.mean(rms)), "unit": "mm",
                     "better": "lower", "context": ctx})
    from facepipe.pdm.model import expression_offsets
    neutral = d["aligned"][idx[model.info["neutral_item"]]]
    exo = expression_offsets(neutral, np.array([d["aligned"][idx[it]] for it in model.info["expression_items"]]))
    if len(exo) >= 3:
        g_ex = generalisation(exo.reshape(len(exo), -1), ks=[len(exo) - 2], n_points=N)
        recs.append({"name": "model_expr_generalisation_mm", "value": float(list(g_ex.values())[0]), "unit": "mm",
                     "better": "lower", "context": {**ctx, "modes": len(exo) - 2, "note": "centred LOO PCA"}})
    return recs
