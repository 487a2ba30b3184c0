"""Registration benchmark (issue 9): every method side by side on the cleaned sample scans,
scored against the ground-truth correspondence (``benchmarks(quick)`` as ``facepipe.bench`` expects).

Truth: each prototype vertex's place on the ICT neutral (``prototype.npz``: ``ict_tri``,
``ict_bary``) evaluated on the scan's true shape (identity, expression, head pose of
``scans/ITEM.truth.npz``, exactly as ``facepipe.synth.scans.make_scan`` poses the model) is
where it truly belongs on the scan. Scored: the prototype vertices whose true point the
scanner saw (within 2 mm of a raw-scan vertex of the model surface, not an outlier; eye-cap
vertices have no model point and are left out). Classes by the true expression's largest
vertex displacement on the narrow face: neutral < 3 mm (all identity scans), moderate
3–10 mm, extreme > 10 mm.

Inputs: the pipeline's build directory (``clean/ITEM.ply|.pp`` and ``scans/ITEM.truth.npz``,
as ``make register`` leaves them; ``facepipe --build-dir X bench`` or ``FACEPIPE_BENCH_BUILD`` picks another folder). Methods
(the issue's record names; :func:`method_params` maps them to ``Params``):
``paper``, ``geodesic`` = the stage's default exactly as ``stages/register.toml`` configures
it (code method ``dense``: Euclidean TPS + closest point + TPS re-warp + ARAP refinement; it
computes no geodesics), ``euclidean``, ``single_embedding`` (each embedding alone; the best
and the worst reported), ``rigid_icp``, ``nicp`` (trimesh's Amberg optimal-step NICP from
the landmark-similarity-aligned prototype, with the same landmarks; settings in the record
context), and the ablations (:data:`ABLATIONS`): ``geodesic_embeddings`` (code method
``geodesic``: the stage's configuration started from the conditioning-gated
geodesic-embedding candidates), ``geodesic_no_refine`` (no ARAP refinement) and
``geodesic_prior02`` (the refinement's first pull towards its start, 0.2), ``geodesic_no_stretch`` (the
refinement's ARAP local step rotations only, no stretch below the nose: the default before day 7), ``geodesic_no_brows``
(no eyebrows from the scan's colour: the default before day 5), ``geodesic_lips`` (the outer-lip
border from the scan's colour as extra soft landmarks, stage param lip_weight 5: measured, off by default),
``geodesic_one_sided`` (the day-3 starting default: no scan-to-prototype term, landmark weight 5) and
``geodesic_border_face`` (the earlier border rule: closest points on a border triangle within
1 mm / 2.5 mm still used, i.e. vertices beyond the scan's border snapped inwards onto it) and
``geodesic_rest13`` (the day-2 starting default, border rule ``face`` included: rest shape aligned on all 13 landmarks,
pull 0.05, uniform ARAP edge weights, unweighted closest-point terms).
Diagnostic row ``geodesic_from_truth``: the stage's configuration with its dense refinement
started AT the true correspondence (``register(start=...)``): where the refinement's energy
has its minimum, i.e. the error no better start can remove. ``geodesic_true_landmarks``: the
stage's configuration given the noise-free landmarks (:func:`true_landmarks`: the true points of
the prototype's landmark vertices, the cleaned scan's landmark names): the error the annotation
noise causes; ``geodesic_from_truth_true_landmarks``: both (the refinement's energy alone). The stage default's error is also
broken down by the true point's distance to the scan's outer border
(``register_geodesic_near_border_mean_mm``, bands in its context).
Sanity check (:func:`truth_check`): the truth itself, put through the scorer, scores ~0,
and the true points computed here agree with the raw scan's own record of where each of
its vertices lies on the model (so the pose, units and correspondence conventions match).
Real scan: ``james`` registered from the canonical 13 of its landmarks (and from 12, the
chin left out); its other 55 annotated landmarks against the registered prototype's. Times: wall seconds per scan on one core, including every per-scan
geodesic solve (the prototype's cached distances excluded: computed once per prototype).
"""

from __future__ import annotations

import time
from functools import lru_cache
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from facepipe import PROJECT_ROOT
from facepipe.bench import build_dir
from facepipe.io import read_landmarks, read_mesh
from facepipe.register import Params, RegistrationError, load_prototype, register
from facepipe.register.registration import ScanSide, similarity

PROTO = PROJECT_ROOT / "data" / "prototype"
ICT = PROJECT_ROOT / "data" / "ict-face" / "ict_face_lite.npz"
CLASSES = ("neutral", "moderate", "extreme")
METHODS = ("paper", "geodesic", "euclidean", "single_embedding", "rigid_icp", "nicp")
# ablation rows: the stage's configuration with these parameters changed
ABLATIONS = {"geodesic_embeddings": {"method": "geodesic"},       # started from the gated embeddings
             "geodesic_no_brows": {"brow_weight": 0.0},            # before day 5: no brows from the colour
             "geodesic_lips": {"lip_weight": 5.0},                 # the lips' border from the colour (off by default)
             "geodesic_border_face": {"border": "face"},           # before: near-border closest points snapped inwards
             "geodesic_no_refine": {"refine": "none"},            # TPS + closest point + TPS re-warp only
             # day-3 starting default: one-sided closest-point term, landmark weight 5
             "geodesic_one_sided": {"arap_symmetric_weight": 0.0, "arap_landmark_weight": 5.0, "brow_weight": 0.0},
             "geodesic_prior02": {"arap_prior_weight": 0.2},      # the refinement's pull to its start, day 1
             "geodesic_no_stretch": {"arap_stretch_limit": 0.0},  # before day 7: ARAP's local step rotations only
             # the day-2 starting default: rest shape aligned on all 13 landmarks, pull 0.05, uniform
             # edge weights, unweighted data terms
             "geodesic_rest13": {"rest_landmarks": ("36", "39", "42", "45", "30", "31", "35", "33", "48", "54", "51",
                                                    "57", "8"), "arap_prior_weight": 0.05,
                                 "arap_weights": "uniform", "arap_area_weights": False, "border": "face",
                                 "arap_symmetric_weight": 0.0, "arap_landmark_weight": 5.0, "brow_weight": 0.0}}
# diagnostic rows: the stage's configuration with its dense refinement started AT the true
# correspondence (register's ``start``): how far the refinement's energy has its minimum from the truth
# ``geodesic_true_landmarks``: the stage's configuration given the noise-free landmarks (each used
# landmark at the true point of its prototype vertex, the same names as the cleaned scan's .pp):
# "landmark noise" against "energy/method" as the cause of the error; ``geodesic_from_truth_true_landmarks``:
# both, i.e. the refinement's energy alone (perfect start, perfect landmarks)
DIAGNOSTICS = ("geodesic_from_truth", "geodesic_true_landmarks", "geodesic_from_truth_true_landmarks")
ALL_METHODS = METHODS + tuple(ABLATIONS) + DIAGNOSTICS
BORDER_BANDS_MM = (0.0, 5.0, 10.0, 20.0, 40.0, np.inf)
STAGE_FILE = PROJECT_ROOT / "stages" / "register.toml"
NICP_STEPS = [[0.02, 10, 0.5, 10], [0.007, 5, 0.5, 10], [0.002, 2.5, 0.5, 10], [0.001, 0.5, 0.5, 10]]
NICP_DISTANCE_THRESHOLD = 0.05      # in units of the source mesh's bounding-box diagonal (≈ 12 mm here)


@lru_cache(1)
def _ict():
    try:
        from facepipe.io.ict import load_ict
    except ImportError:                      # before the move of the loader to io/
        from facepipe.synth.ict import load_ict
    return load_ict(ICT)


def true_points(truth) -> np.ndarray:
    """(P,3) mm: each prototype vertex's true place on the scan (NaN on the eye caps)."""
    m = _ict()
    p = np.load(PROTO / "prototype.npz")
    faces = m.faces if hasattr(m, "faces") else m.triangles
    shape = m.shape(truth["identity"], truth["expression"])
    tri = p["ict_tri"]
    ok = tri >= 0
    X = np.full((len(tri), 3), np.nan)
    X[ok] = np.einsum("pk,pkd->pd", p["ict_bary"][ok], shape[faces[tri[ok]]])
    return X @ np.asarray(truth["rotation"]).T + np.asarray(truth["translation"])


def expression_class(truth) -> tuple[str, float]:
    """(class, largest displacement mm) of the true expression on the narrow face."""
    m = _ict()
    d = np.tensordot(np.asarray(truth["expression"], np.float64), m.expression_deltas, 1)
    mx = float(np.linalg.norm(d[m.narrow_face], axis=1).max())
    return ("neutral" if mx < 3 else "moderate" if mx <= 10 else "extreme"), mx


def seen_mask(raw_vertices: np.ndarray, truth, X: np.ndarray) -> np.ndarray:
    """Prototype vertices whose true point lies within 2 mm of a raw model-surface vertex."""
    sel = (np.asarray(truth["kind"]) == 0) & ~np.asarray(truth["outlier"], bool)
    d, _ = cKDTree(raw_vertices[sel]).query(np.nan_to_num(X, nan=1e9))
    return np.isfinite(X[:, 0]) & (d < 2.0)


def true_landmarks(lm: dict[str, np.ndarray], X: np.ndarray, proto) -> dict[str, np.ndarray]:
    """The noise-free version of a scan's landmarks ``lm`` {name: (3,)}: each at the true point
    (X (P,3), :func:`true_points`) of its prototype landmark vertex, for the names of ``lm``
    that the prototype has and whose true point exists (mm)."""
    return {n: X[proto.landmarks[n]] for n in lm
            if n in proto.landmarks and np.isfinite(X[proto.landmarks[n]]).all()}


def nicp(V, F, lm, proto, used):
    """Amberg NICP (trimesh) of the similarity-aligned prototype onto the scan, landmarks as constraints."""
    import trimesh
    from trimesh.registration import nricp_amberg

    src = proto.vertices[[proto.landmarks[n] for n in used]]
    dst = np.array([lm[n] for n in used])
    s, R, t = similarity(src, dst)
    source = trimesh.Trimesh(proto.vertices @ R.T * s + t, proto.faces, process=False)
    target = trimesh.Trimesh(V, F, process=False)
    out = nricp_amberg(source, target, source_landmarks=np.array([proto.landmarks[n] for n in used]),
                       target_positions=dst, steps=NICP_STEPS, distance_threshold=NICP_DISTANCE_THRESHOLD)
    return np.asarray(out)


def stage_params(**over) -> Params:
    """The registration parameters exactly as ``stages/register.toml`` sets them (defaults),
    with ``over`` replacing some."""
    import tomllib

    from facepipe.register import params_from_dict

    spec = tomllib.loads(STAGE_FILE.read_text())["params"]
    return params_from_dict({**{k: v["default"] for k, v in spec.items()}, **over})


def method_params(name: str) -> Params:
    """Params of a benchmark method name (``geodesic`` = the stage's default, an ablation =
    the stage's with :data:`ABLATIONS`' changes, others = that code method)."""
    if name == "geodesic" or name in DIAGNOSTICS:
        return stage_params()
    return stage_params(**ABLATIONS[name]) if name in ABLATIONS else stage_params(method=name)


def score(vertices: np.ndarray, X: np.ndarray, seen: np.ndarray) -> np.ndarray:
    """Correspondence errors (S,) mm of registered ``vertices`` (P,3) against the true points
    X (P,3) over the seen vertices (P,) bool; InputError-free: a NaN position counts as NaN."""
    return np.linalg.norm(np.asarray(vertices, np.float64)[seen] - X[seen], axis=1)


def truth_check(build: Path, item: str) -> dict:
    """The scorer's sanity check on one scan: (1) the true points as the registration score
    ~0 (mean < 0.05 mm); (2) the raw scan's model-surface vertices, re-evaluated from their
    recorded model triangle and barycentrics with the same shape and pose code as
    :func:`true_points`, lie within the scan's noise of the raw vertices (the conventions
    agree); (3) how far the true points lie from the cleaned surface (a floor of any
    registration that snaps onto it). Returns the three numbers (mm)."""
    from facepipe.geom.surface import SurfaceQuery

    truth = np.load(build / "scans" / f"{item}.truth.npz")
    raw = read_mesh(build / "scans" / f"{item}.ply")
    X = true_points(truth)
    seen = seen_mask(raw.vertices, truth, X)
    self_mean = float(score(X, X, seen).mean())
    m = _ict()
    faces = m.faces if hasattr(m, "faces") else m.triangles
    shape = m.shape(truth["identity"], truth["expression"])
    sel = (np.asarray(truth["kind"]) == 0) & (np.asarray(truth["model_tri"]) >= 0) & ~np.asarray(truth["outlier"], bool)
    tri = np.asarray(truth["model_tri"])[sel]
    P = np.einsum("pk,pkd->pd", np.asarray(truth["bary"])[sel], shape[faces[tri]])
    P = P @ np.asarray(truth["rotation"]).T + np.asarray(truth["translation"])
    raw_rms = float(np.sqrt(((P - raw.vertices[sel]) ** 2).sum(1).mean()))
    clean = read_mesh(build / "clean" / f"{item}.ply")
    d2 = SurfaceQuery(clean.vertices, clean.faces).query(X[seen])[0]
    return {"truth_self_mean_mm": self_mean, "raw_vertex_rms_mm": raw_rms,
            "noise_sigma_mm": float(truth["noise_sigma"]), "truth_to_clean_mean_mm": float(np.sqrt(d2).mean())}


def heat_check(build: Path, item: str, every: int = 10) -> dict:
    """The heat method's error against exact geodesics (issue 9, step 1), mm, from each
    landmark of the first triple: on the cleaned scan ``item`` as the stage solves it
    (t = ``heat_t_mm2``; the exact solver to every ``every``-th vertex, on the scan as
    cleaned: on the mouth-bridged domain libigl's exact solver runs out of memory), and on
    the prototype (heat on it upsampled once, the stage's ``proto_geodesics = "heat"``,
    against exact on the bridged prototype)."""
    import igl

    from facepipe.register.geodesic import HeatGeodesics, exact_geodesics

    params = stage_params()
    mesh = read_mesh(build / "clean" / f"{item}.ply")
    lm = read_landmarks(build / "clean" / f"{item}.pp")
    V, F = np.ascontiguousarray(mesh.vertices, np.float64), np.ascontiguousarray(mesh.faces, np.int64)
    heat = HeatGeodesics(V, F, t_mm2=params.heat_t_mm2)
    tg = np.arange(0, len(V), every, dtype=np.int64)
    none = np.array([], np.int64)
    scan_err, proto_err = [], []
    proto = load_prototype(PROTO / "prototype.ply", PROTO / "prototype.pp", PROTO / "prototype.npz")
    PV, PF = proto.domain()
    for n in params.triples[0]:
        v = int(np.argmin(np.linalg.norm(V - lm[n], axis=1)))
        ex = np.asarray(igl.exact_geodesic(V, F, np.array([v], np.int64), none, tg, none), np.float64)
        scan_err.append(np.abs(heat.distances([v])[tg] - ex))
        pe = exact_geodesics(PV, PF, proto.landmarks[n])[: len(proto.vertices)]
        proto_err.append(np.abs(proto.distances(n, "heat", params.heat_t_mm2) - pe))
    a, b = np.concatenate(scan_err), np.concatenate(proto_err)
    return {"scan_mean_mm": float(a.mean()), "scan_p95_mm": float(np.percentile(a, 95)), "scan_max_mm": float(a.max()),
            "proto_mean_mm": float(b.mean()), "proto_p95_mm": float(np.percentile(b, 95)), "proto_max_mm": float(b.max()),
            "item": item, "sources": list(params.triples[0]), "scan_vertices": len(V)}


def james_check(build: Path) -> dict | None:
    """The real check (issue 9): ``james`` (cleaned) registered by the stage's method from
    the canonical 13 of its annotated landmarks, and from 12 (the chin, 8, left out); the
    registered prototype's other 55 landmarks (``prototype.npz`` ``landmarks68``) against
    the annotations (the imported ``real_scans/james.pp``), mm. None without the scan."""
    from facepipe.landmarks import CANONICAL_13

    paths = [build / "clean" / "james.ply", build / "clean" / "james.pp", build / "real_scans" / "james.pp"]
    if not all(p.is_file() for p in paths):
        return None
    proto = load_prototype(PROTO / "prototype.ply", PROTO / "prototype.pp", PROTO / "prototype.npz")
    mesh = read_mesh(paths[0])
    given = read_landmarks(paths[1])
    ann = read_landmarks(paths[2])
    canon = [str(n) for n in CANONICAL_13]
    others = [n for n in ann if n not in canon and n in proto.output_landmarks]
    out = {}
    for key, names in (("13", canon), ("12_no_chin", [n for n in canon if n != "8"])):
        params = stage_params(landmarks=tuple(names))
        reg = register(mesh.vertices, mesh.faces, {n: given[n] for n in names if n in given}, proto, params,
                       scan_colors=mesh.colors)
        e = np.array([np.linalg.norm(reg.vertices[proto.output_landmarks[n]] - ann[n]) for n in others])
        out[key] = {"others": len(others), "mean_mm": float(e.mean()), "median_mm": float(np.median(e)),
                    "max_mm": float(e.max()), "worst": others[int(np.argmax(e))], "seconds": reg.seconds,
                    "per_landmark_mm": {n: round(float(x), 2) for n, x in zip(others, e)},
                    "chin_8_mm": float(np.linalg.norm(reg.vertices[proto.output_landmarks["8"]] - ann["8"])),
                    "landmarks_used": reg.used, "notes": reg.notes}
    return out


@lru_cache(1)
def prototype_regions() -> tuple[np.ndarray, tuple[str, ...]]:
    """A region name per prototype vertex (P,) for the error breakdown, from the prototype's
    own geometry and its 68 landmarks (mm, prototype axes: x left, y up): ``border`` (within
    8 mm of the outer boundary), ``mouth`` (8 mm of a lip landmark 48-67), ``chin_jaw``
    (below 5 mm under the lower lip 57), ``eyes`` (12 mm of an eye landmark 36-47), ``nose``
    (12 mm of 27-35), ``forehead`` (above the brows 17-26), ``cheek`` (beside nose and mouth),
    ``other``; later rules win in the order border > chin_jaw > mouth > cheek > eyes > nose >
    forehead."""
    import igl

    p = np.load(PROTO / "prototype.npz")
    V, F, L = p["vertices"], p["faces"], p["landmarks68"]
    lm = V[L]
    outer = max(igl.boundary_loop_all(np.asarray(F, np.int64)), key=len)

    def near(idx, r):
        return cKDTree(lm[list(idx)]).query(V)[0] < r

    reg = np.full(len(V), "other", object)
    reg[V[:, 1] > lm[17:27, 1].mean()] = "forehead"
    reg[near(range(27, 36), 12)] = "nose"
    reg[near(range(36, 48), 12)] = "eyes"
    reg[(V[:, 1] < lm[33, 1]) & (V[:, 1] > lm[57, 1] - 5) & (np.abs(V[:, 0]) > np.abs(lm[48, 0]) + 10)] = "cheek"
    reg[(V[:, 1] < lm[40, 1] - 5) & (V[:, 1] > lm[33, 1]) & (np.abs(V[:, 0]) > np.abs(lm[31, 0]) + 8)] = "cheek"
    reg[near(range(48, 68), 8)] = "mouth"
    reg[V[:, 1] < lm[57, 1] - 5] = "chin_jaw"
    reg[cKDTree(V[outer]).query(V)[0] < 8] = "border"
    return reg, ("border", "chin_jaw", "mouth", "cheek", "eyes", "nose", "forehead", "other")


def error_parts(vertices: np.ndarray, X: np.ndarray, seen: np.ndarray, faces: np.ndarray) -> dict:
    """The registration error split per prototype region and into its component along the
    true surface normal and the tangential rest: {region: (S_r, 3) rows (error, |normal|,
    tangential)} over the seen vertices (mm); under ``"shift:" + region`` (1,3) the region's
    mean error vector on this scan (a coherent shift of the region, mm)."""
    from facepipe.geom.triangles import vertex_normals

    Xt = np.nan_to_num(X)
    n = np.asarray(vertex_normals(Xt, faces), np.float64)
    d = (np.asarray(vertices, np.float64) - Xt)[seen]
    e = np.linalg.norm(d, axis=1)
    en = np.abs((d * n[seen]).sum(1))
    et = np.sqrt(np.maximum(e ** 2 - en ** 2, 0.0))
    reg, names = prototype_regions()
    rs = reg[seen]
    out = {r: np.stack([e[rs == r], en[rs == r], et[rs == r]], 1) for r in names}
    out.update({f"shift:{r}": d[rs == r].mean(0)[None] for r in names if (rs == r).any()})
    return out


def region_records(parts: list[dict], ctx: dict) -> list[dict]:
    """Records of the stage default's error breakdown: per region mean (mm) with its share of
    the total error and mean normal / tangential parts in the context, over all scans."""
    names = prototype_regions()[1]
    cat = {r: np.concatenate([p[r] for p in parts]) for r in names}
    # the length of the region's mean error vector per scan, averaged over the scans: how much
    # of the region's error is one coherent shift (e.g. the chin dragged up, the forehead down)
    shift = {r: float(np.mean([np.linalg.norm(p[f"shift:{r}"]) for p in parts if f"shift:{r}" in p]))
             for r in names if any(f"shift:{r}" in p for p in parts)}
    total = sum(c[:, 0].sum() for c in cat.values())
    allrows = np.concatenate(list(cat.values()))
    out = [{"name": "register_geodesic_tangential_mean_mm", "value": float(allrows[:, 2].mean()), "unit": "mm",
            "better": "lower", "context": dict(ctx, normal_mean_mm=round(float(allrows[:, 1].mean()), 3),
                                               error_mean_mm=round(float(allrows[:, 0].mean()), 3),
                                               what="the stage default's error, all classes: its tangential part")}]
    for r in names:
        c = cat[r]
        if len(c):
            out.append({"name": f"register_geodesic_region_{r}_mean_mm", "value": float(c[:, 0].mean()), "unit": "mm",
                        "better": "lower", "context": dict(ctx, share_of_error=round(float(c[:, 0].sum() / total), 3),
                                                           normal_mm=round(float(c[:, 1].mean()), 3),
                                                           tangential_mm=round(float(c[:, 2].mean()), 3),
                                                           coherent_shift_mm=round(shift.get(r, float("nan")), 3),
                                                           vertices=len(c))})
    return out


def border_records(rows: np.ndarray, ctx: dict) -> list[dict]:
    """Records of the stage default's error by the distance of the true point to the scan's
    outer border: rows (S,2) (distance mm, error mm) over all scans; the value: the mean error
    within 10 mm of the border, the bands of :data:`BORDER_BANDS_MM` in the context."""
    bands = {}
    for lo, hi in zip(BORDER_BANDS_MM[:-1], BORDER_BANDS_MM[1:]):
        m = (rows[:, 0] >= lo) & (rows[:, 0] < hi)
        if m.any():
            bands[f"{lo:g}-{hi:g} mm"] = {"vertices": int(m.sum()), "mean_mm": round(float(rows[m, 1].mean()), 3),
                                          "p95_mm": round(float(np.percentile(rows[m, 1], 95)), 3)}
    near = rows[:, 0] < 10.0
    return [{"name": "register_geodesic_near_border_mean_mm",
             "value": float(rows[near, 1].mean()) if near.any() else float("nan"), "unit": "mm", "better": "lower",
             "context": dict(ctx, what="the stage default's error where the true point lies within 10 mm of the "
                                       "scan's outer border, all classes", bands=bands)}]


def evaluate(build: Path, items: list[str], methods=ALL_METHODS, log=None) -> dict:
    """Errors per method and class: {method: {class: [errors...]}}, times, per-scan notes."""
    proto = load_prototype(PROTO / "prototype.ply", PROTO / "prototype.pp", PROTO / "prototype.npz")
    params = stage_params()
    for tr in params.triples:                 # the prototype's distances: once per prototype, not timed
        for n in tr:
            proto.distances(n, params.proto_geodesics, params.heat_t_mm2)
    errs = {m: {c: [] for c in CLASSES} for m in list(methods) + ["embedding:0", "embedding:1", "embedding:2"]}
    secs = {m: [] for m in errs}
    classes = {c: [] for c in CLASSES}
    parts: list[dict] = []
    border: list[np.ndarray] = []
    flagged = {m: 0 for m in errs}
    failed = {m: [] for m in errs}
    for item in items:
        truth = np.load(build / "scans" / f"{item}.truth.npz")
        mesh = read_mesh(build / "clean" / f"{item}.ply")
        lm = read_landmarks(build / "clean" / f"{item}.pp")
        raw = read_mesh(build / "scans" / f"{item}.ply")
        X = true_points(truth)
        seen = seen_mask(raw.vertices, truth, X)
        cls, mx = expression_class(truth)
        classes[cls].append(f"{item} ({mx:.0f} mm)")
        run = [m for m in methods if m not in ("single_embedding", "nicp")]
        # scan-side work (AABB tree, heat factorisation) is redone per method, inside its time
        if "single_embedding" in methods:
            run += ["embedding:0", "embedding:1", "embedding:2"]
        for m in run:
            t0 = time.perf_counter()
            given = true_landmarks(lm, X, proto) if m.endswith("_true_landmarks") else lm
            try:
                reg = register(mesh.vertices, mesh.faces, given, proto, method_params(m),
                               start=X if m.startswith("geodesic_from_truth") else None, scan_colors=mesh.colors)
            except RegistrationError as e:    # e.g. an embedding whose triple lost a landmark: counted, skipped
                failed[m].append(f"{item}: {e}")
                continue
            secs[m].append(time.perf_counter() - t0)
            errs[m][cls].append(score(reg.vertices, X, seen))
            if m == "geodesic":
                parts.append(error_parts(reg.vertices, X, seen, proto.faces))
                # the error by the true point's distance to the scan's outer border (mm)
                bd = ScanSide(mesh.vertices, mesh.faces, params).outer_border_distance(X[seen])
                border.append(np.stack([bd, errs[m][cls][-1]], 1))
            flagged[m] += int(np.count_nonzero(reg.flags[seen]))
        if "nicp" in methods:
            t0 = time.perf_counter()
            scan = ScanSide(mesh.vertices, mesh.faces, params)
            from facepipe.register.registration import select_landmarks
            used, _ = select_landmarks(scan, lm, proto, params, [])
            try:
                Y = nicp(mesh.vertices, mesh.faces, lm, proto, used)
            except (RuntimeError, ValueError, np.linalg.LinAlgError) as e:  # trimesh's solve: "exactly singular"
                failed["nicp"].append(f"{item}: {e}")
            else:
                secs["nicp"].append(time.perf_counter() - t0)
                errs["nicp"][cls].append(score(Y, X, seen))
        if log:
            log(item, cls, {m: round(float(errs[m][cls][-1].mean()), 2) for m in errs if errs[m][cls]})
    return {"errors": errs, "seconds": secs, "classes": classes, "flagged_seen": flagged, "failed": failed,
            "parts": parts, "border": border}


def _stats(e: list[np.ndarray]) -> tuple[float, float, float]:
    a = np.concatenate(e) if e else np.array([np.nan])
    return float(np.mean(a)), float(np.median(a)), float(np.percentile(a, 95))


def records(res: dict, ctx: dict) -> list[dict]:
    """The issue's record names from :func:`evaluate`'s result."""
    out = []
    errs, secs = res["errors"], res["seconds"]
    emb = [k for k in ("embedding:0", "embedding:1", "embedding:2") if secs[k]]
    if emb:                                   # best and worst single embedding, by their overall mean
        overall = {k: _stats([x for c in CLASSES for x in errs[k][c]])[0] for k in emb}
        best, worst = min(overall, key=overall.get), max(overall, key=overall.get)
        errs = dict(errs, single_embedding=errs[best], single_embedding_worst=errs[worst])
        secs = dict(secs, single_embedding=secs[best], single_embedding_worst=secs[worst])
        ctx = dict(ctx, single_embedding_best=best, single_embedding_worst=worst)
    for m in list(ALL_METHODS) + (["single_embedding_worst"] if emb else []):
        if m not in secs or not secs[m]:
            continue
        for c in CLASSES:
            if not errs[m][c]:
                continue
            mean, med, p95 = _stats(errs[m][c])
            cctx = dict(ctx, scans=len(errs[m][c]), median_mm=round(med, 3))
            out.append({"name": f"register_{m}_{c}_mean_mm", "value": mean, "unit": "mm", "better": "lower",
                        "context": cctx})
            out.append({"name": f"register_{m}_{c}_median_mm", "value": med, "unit": "mm", "better": "lower",
                        "context": cctx})
            out.append({"name": f"register_{m}_{c}_p95_mm", "value": p95, "unit": "mm", "better": "lower",
                        "context": cctx})
        out.append({"name": f"register_{m}_s_per_scan", "value": float(np.mean(secs[m])), "unit": "s",
                    "better": "lower", "context": dict(ctx, scans=len(secs[m]))})
    return out


def figure(build: Path, item: str, out: Path) -> None:
    """The paper's Fig. 1 (c–h) for one scan: the scan coloured by one geodesic embedding (its
    three distances as RGB), the Euclidean-only result and the project's combined result
    coloured by correspondence error (0–10 mm), frontal view (x, y of the scan frame)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    proto = load_prototype(PROTO / "prototype.ply", PROTO / "prototype.pp", PROTO / "prototype.npz")
    truth = np.load(build / "scans" / f"{item}.truth.npz")
    mesh = read_mesh(build / "clean" / f"{item}.ply")
    lm = read_landmarks(build / "clean" / f"{item}.pp")
    X = true_points(truth)
    seen = seen_mask(read_mesh(build / "scans" / f"{item}.ply").vertices, truth, X)
    params = stage_params()  # the embedding shown: the stage file's first triple
    scan = ScanSide(mesh.vertices, mesh.faces, params)
    D = np.stack([scan.distances(int(np.argmin(np.linalg.norm(mesh.vertices - lm[n], axis=1))))
                  for n in params.triples[0]], 1)
    D = D / D.max(0)
    fig, ax = plt.subplots(1, 4, figsize=(14, 4.2))
    ax[0].tripcolor(mesh.vertices[:, 0], mesh.vertices[:, 1], mesh.faces, np.zeros(len(mesh.faces)),
                    cmap="Greys", shading="flat")
    ax[0].scatter(mesh.vertices[:, 0], mesh.vertices[:, 1], c=np.clip(D, 0, 1), s=0.5)
    ax[0].set_title(f"{item}: embedding {'/'.join(params.triples[0])}")
    for k, m in enumerate(("euclidean", "paper", "geodesic")):
        reg = register(mesh.vertices, mesh.faces, lm, proto, method_params(m), scan_colors=mesh.colors)
        e = np.linalg.norm(reg.vertices - X, axis=1)
        a = ax[k + 1]
        a.triplot(mesh.vertices[:, 0], mesh.vertices[:, 1], mesh.faces[::7], lw=0.1, color="0.8")
        sc = a.scatter(reg.vertices[seen, 0], reg.vertices[seen, 1], c=e[seen], s=4, cmap="inferno_r", vmin=0, vmax=10)
        a.set_title(f"{m}: mean {e[seen].mean():.2f} mm")
    for a in ax:
        a.set_aspect("equal")
        a.axis("off")
    fig.colorbar(sc, ax=ax[1:], shrink=0.8, label="correspondence error (mm)")
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=90)
    plt.close(fig)


def benchmarks(quick: bool = False) -> list[dict]:
    """All methods on the cleaned sample scans (quick: every 4th expression scan and every 6th
    identity scan). Needs ``make register`` (or at least ``make cleanup``) to have run."""
    build = build_dir()
    items = sorted(p.stem for p in (build / "clean").glob("*.ply") if (build / "scans" / f"{p.stem}.truth.npz").is_file())
    if not items:
        raise FileNotFoundError(f"{build}/clean has no cleaned simulated scans: run `make register` first")
    if quick:
        items = [i for i in items if i.startswith("expr")][::4] + [i for i in items if i.startswith("id")][::6]
    checks = {i: truth_check(build, i) for i in items}
    worst = max(checks, key=lambda i: checks[i]["truth_self_mean_mm"])
    if checks[worst]["truth_self_mean_mm"] >= 0.05:
        raise AssertionError(f"register bench: the truth itself scores {checks[worst]['truth_self_mean_mm']:.3f} mm "
                             f"on {worst} (must be ~0): the scorer is broken")
    res = evaluate(build, items)
    extreme = [i.split(" ")[0] for i in res["classes"]["extreme"]]
    if extreme:                       # the Fig. 1 figure beside results.json, shown by the report
        figure(build, extreme[0], build / "bench" / "register_fig1.png")
    ctx = {"build": str(build), "items": len(items), "classes": res["classes"],
           "nicp": {"steps (ws, wl, wn, max_iter)": NICP_STEPS, "distance_threshold (bbox diagonals)":
                    NICP_DISTANCE_THRESHOLD, "init": "similarity from the landmarks"},
           "flagged_seen_vertices": res["flagged_seen"], "failed": res["failed"], "one_core": True}
    out = records(res, ctx)
    if res["parts"]:
        out += region_records(res["parts"], {"items": len(items), "method": "geodesic (the stage default)"})
    if res["border"]:
        out += border_records(np.concatenate(res["border"]), {"items": len(items)})
    rms = [c["raw_vertex_rms_mm"] for c in checks.values()]
    out.append({"name": "register_truth_self_mean_mm", "value": max(c["truth_self_mean_mm"] for c in checks.values()),
                "unit": "mm", "better": "lower", "context": {
                    "what": "the true points scored as a registration (worst scan; must be < 0.05)",
                    "raw_vertex_rms_mm (model point re-evaluated vs raw vertex, per scan max)": round(max(rms), 4),
                    "noise_sigma_mm (max)": max(c["noise_sigma_mm"] for c in checks.values()),
                    "truth_to_clean_mean_mm": {i: round(c["truth_to_clean_mean_mm"], 3) for i, c in checks.items()}}})
    out.append({"name": "register_truth_to_clean_mean_mm",
                "value": float(np.mean([c["truth_to_clean_mean_mm"] for c in checks.values()])), "unit": "mm",
                "better": "lower", "context": {"what": "mean distance of the seen true points from the cleaned "
                                                       "surface, over the scans (a floor for snapping onto it)"}})
    hc = heat_check(build, extreme[0] if extreme else items[0])
    for where in ("scan", "proto"):
        out.append({"name": f"register_heat_vs_exact_{where}_mean_mm", "value": hc[f"{where}_mean_mm"], "unit": "mm",
                    "better": "lower", "context": hc})
    jm = james_check(build)
    if jm is not None:
        for key, r in jm.items():
            out.append({"name": f"register_james_{key}_other55_mean_mm", "value": r["mean_mm"], "unit": "mm",
                        "better": "lower", "context": {k: v for k, v in r.items() if k != "mean_mm"}})
    return out


if __name__ == "__main__":      # python -m facepipe.bench.register [--quick]: the table on stdout
    import sys

    build = build_dir()
    items = sys.argv[1].split(",") if len(sys.argv) > 1 and sys.argv[1] != "--quick" else None
    if items is None:
        items = sorted(p.stem for p in (build / "clean").glob("*.ply")
                       if (build / "scans" / f"{p.stem}.truth.npz").is_file())
    res = evaluate(build, items, log=lambda *a: print(*a, flush=True))
    for r in records(res, {}):
        print(f"{r['name']:45s} {r['value']:8.3f}")
