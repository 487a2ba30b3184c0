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
as ``make register`` leaves them; ``FACEPIPE_BENCH_BUILD`` overrides the folder). Methods:
``paper``, ``geodesic``, ``euclidean``, ``single_embedding`` (each embedding alone; the best
and the worst reported), ``rigid_icp`` and ``nicp`` (trimesh's Amberg optimal-step NICP
from the landmark-similarity-aligned prototype, with the same landmarks; settings in the
record context). Times: wall seconds per scan on one core, including every per-scan
geodesic solve (the prototype's cached distances excluded: computed once per prototype).
"""

from __future__ import annotations

import os
import time
from functools import lru_cache
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from facepipe import PROJECT_ROOT
from facepipe.io import read_landmarks, read_mesh
from facepipe.register import Params, RegistrationError, load_prototype, register
from facepipe.register.registration import ScanSide, similarity

PROTO = PROJECT_ROOT / "data" / "prototype"
ICT = PROJECT_ROOT / "data" / "ict-face" / "ict_face_lite.npz"
CLASSES = ("neutral", "moderate", "extreme")
METHODS = ("paper", "geodesic", "euclidean", "single_embedding", "rigid_icp", "nicp")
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


def bench_build() -> Path:
    env = os.environ.get("FACEPIPE_BENCH_BUILD")
    if env:
        return Path(env)
    from facepipe.cli import find_pipeline
    from facepipe.config import load_pipeline

    return load_pipeline(find_pipeline(None), None).build_dir


def evaluate(build: Path, items: list[str], methods=METHODS, log=None) -> dict:
    """Errors per method and class: {method: {class: [errors...]}}, times, per-scan notes."""
    proto = load_prototype(PROTO / "prototype.ply", PROTO / "prototype.pp", PROTO / "prototype.npz")
    params = Params()
    for tr in params.triples:                 # the prototype's distances: once per prototype, not timed
        for n in tr:
            proto.distances(n, params.proto_geodesics, params.heat_t_mm2)
    errs = {m: {c: [] for c in CLASSES} for m in list(methods) + ["embedding:0", "embedding:1", "embedding:2"]}
    secs = {m: [] for m in errs}
    classes = {c: [] for c in CLASSES}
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
        if "single_embedding" in methods:
            run += ["embedding:0", "embedding:1", "embedding:2"]
        for m in run:
            t0 = time.perf_counter()
            try:
                reg = register(mesh.vertices, mesh.faces, lm, proto, Params(method=m))
            except RegistrationError as e:    # e.g. an embedding whose triple lost a landmark: counted, skipped
                failed[m].append(f"{item}: {e}")
                continue
            secs[m].append(time.perf_counter() - t0)
            e = np.linalg.norm(reg.vertices - X, axis=1)
            errs[m][cls].append(e[seen])
            flagged[m] += int(np.count_nonzero(reg.flags[seen]))
        if "nicp" in methods:
            t0 = time.perf_counter()
            scan = ScanSide(mesh.vertices, mesh.faces, params)
            from facepipe.register.registration import select_landmarks
            used, _ = select_landmarks(scan, lm, proto, params, [])
            Y = nicp(mesh.vertices, mesh.faces, lm, proto, used)
            secs["nicp"].append(time.perf_counter() - t0)
            errs["nicp"][cls].append(np.linalg.norm(Y - X, axis=1)[seen])
        if log:
            log(item, cls, {m: round(float(errs[m][cls][-1].mean()), 2) for m in errs if errs[m][cls]})
    return {"errors": errs, "seconds": secs, "classes": classes, "flagged_seen": flagged, "failed": failed}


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
    for m in list(METHODS) + (["single_embedding_worst"] if emb else []):
        if m not in secs or not secs[m]:
            continue
        for c in CLASSES:
            if not errs[m][c]:
                continue
            mean, med, p95 = _stats(errs[m][c])
            cctx = dict(ctx, scans=len(errs[m][c]), median_mm=round(med, 3))
            out.append({"name": f"register_{m}_{c}_mean_mm", "value": mean, "unit": "mm", "better": "lower",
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
    params = Params()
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
        reg = register(mesh.vertices, mesh.faces, lm, proto, Params(method=m))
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
    build = bench_build()
    items = sorted(p.stem for p in (build / "clean").glob("*.ply") if (build / "scans" / f"{p.stem}.truth.npz").is_file())
    if not items:
        raise FileNotFoundError(f"{build}/clean has no cleaned simulated scans: run `make register` first")
    if quick:
        items = [i for i in items if i.startswith("expr")][::4] + [i for i in items if i.startswith("id")][::6]
    res = evaluate(build, items)
    extreme = [i.split(" ")[0] for i in res["classes"]["extreme"]]
    if extreme:                       # the Fig. 1 figure beside results.json, shown by the report
        figure(build, extreme[0], build / "bench" / "register_fig1.png")
    ctx = {"build": str(build), "items": len(items), "classes": res["classes"],
           "nicp": {"steps (ws, wl, wn, max_iter)": NICP_STEPS, "distance_threshold (bbox diagonals)":
                    NICP_DISTANCE_THRESHOLD, "init": "similarity from the landmarks"},
           "flagged_seen_vertices": res["flagged_seen"], "failed": res["failed"], "one_core": True}
    return records(res, ctx)


if __name__ == "__main__":      # python -m facepipe.bench.register [--quick]: the table on stdout
    import sys

    build = bench_build()
    items = sys.argv[1].split(",") if len(sys.argv) > 1 and sys.argv[1] != "--quick" else None
    if items is None:
        items = sorted(p.stem for p in (build / "clean").glob("*.ply")
                       if (build / "scans" / f"{p.stem}.truth.npz").is_file())
    res = evaluate(build, items, log=lambda *a: print(*a, flush=True))
    for r in records(res, {}):
        print(f"{r['name']:45s} {r['value']:8.3f}")
