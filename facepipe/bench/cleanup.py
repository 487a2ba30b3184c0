"""The scan cleanup (issue 8) measured against the ground truth of the simulated scans.

For each simulated scan ``build/scans/ITEM.ply`` with its truth ``ITEM.truth.npz`` (identity
and expression coefficients, head pose) the true surface is the ICT model with those
coefficients, closed like the scanner saw it (eye caps, mouth sheet) and posed, plus the
torso. The face region is what the prototype covers: the model's narrow face area and the
eye caps. The cleaned scan is ``build/clean/ITEM.ply|.json`` (the stage's output; an item
without one is cleaned here). Records (per scan class in ``context.class``: neutral =
expr00, expression = expr01.., identity = id..; and over all scans):

- ``cleanup_fidelity_mean_mm`` / ``_p95_mm``: distance of the cleaned vertices that lie
  over scanned data (a raw non-outlier vertex within :data:`OVER_DATA_MM`) to the true surface;
- ``cleanup_fill_mean_mm``: the same for the vertices of filled patches (no raw data near);
- ``cleanup_coverage_pct``: true face-region points the scanner saw within 1 mm of the cleaned mesh;
- ``cleanup_outside_pct``: cleaned area whose nearest true surface is outside the face region;
- ``cleanup_two_loops_pct``: one connected, manifold, consistently oriented surface with
  exactly two boundary loops (outer border and the lip slit or mouth opening);
- ``cleanup_lip_cut_mm``: on closed-mouth scans, mean distance from the slit's edges to the
  true lip contact line: the midpoints of the closest pairs of the posed model's upper- and
  lower-lip points (within 2 mm of the closest); closed = the scanner saw nothing of the
  mouth's inside (the ICT inner-lip boundary loop itself lies several mm inside the mouth
  even when the lips touch in front). Note: this is not the issue's literal wording ("the
  model's inner-lip boundary, posed"), and these pairs too lie behind the outer crease where
  the scanned lips meet and the slit is cut; the literal reading is recorded beside it as
  ``cleanup_lip_cut_inner_boundary_mm`` (mean distance from the slit's edges to the posed
  inner-lip boundary loop), which no cut of the outer surface the scanner saw can reach;
- ``cleanup_s_per_100k_vertices``: cleanup seconds per 10⁵ input vertices (one core): the
  process's CPU time (``cpu_seconds``, which the stage keeps in the item's manifest; the
  cleanup runs on one thread), so that the number does not depend on what else the machine
  runs; without it, the wall-clock ``seconds``.

The build directory is :func:`facepipe.bench.build_dir`'s.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import igl
import numpy as np
from scipy.spatial import cKDTree

from facepipe import DATA_DIR
from facepipe.bench import build_dir
from facepipe.geom.topology import boundary_loops, connected_components, edge_length_graph, manifoldness
from facepipe.geom.triangles import face_areas
from facepipe.io import read_mesh
from facepipe.io.ict import load_ict
from facepipe.synth.closure import KIND_EYE, KIND_MODEL, KIND_MOUTH, Closure
from facepipe.synth.scans import torso

OVER_DATA_MM = 1.5      # a cleaned vertex this close to a raw (non-outlier) vertex lies over scanned data
COVERED_MM = 1.0        # a true face point this close to the cleaned mesh is covered
LIP_MM = 25.0           # model vertices this close (along edges) to an inner-lip edge belong to that lip
CONTACT_SLACK_MM = 2.0  # lip point pairs within this of the closest pair make the true contact line
ICT = DATA_DIR / "ict-face" / "ict_face_lite.npz"


def scan_class(item: str) -> str:
    """neutral (expr00), expression (expr01..), identity (id..)."""
    return "neutral" if item == "expr00" else "expression" if item.startswith("expr") else "identity"


class TrueScene:
    """The true closed, posed surface of a simulated scan, with its face-region triangles."""

    def __init__(self):
        self.model = load_ict(ICT)
        self.closure = Closure(self.model)
        self.tv, self.tt = torso(self.model.neutral)
        # upper / lower lip vertices: nearer (along the model's edges) to the upper or the lower
        # inner-lip edge, within LIP_MM of it
        from scipy.sparse.csgraph import dijkstra

        n = self.model.n_vertices
        A = edge_length_graph(self.model.neutral, self.model.faces)
        du = dijkstra(A, indices=self.closure.mouth_upper, min_only=True, limit=LIP_MM)
        dl = dijkstra(A, indices=self.closure.mouth_lower, min_only=True, limit=LIP_MM)
        label = np.zeros(n, np.int8)
        label[np.isfinite(du) & (du < dl - 1.0)] = 1
        label[np.isfinite(dl) & (dl < du - 1.0)] = 2
        self.lip_label = label

    def build(self, truth) -> dict:
        m = self.model
        shape = m.shape(truth["identity"], truth["expression"])
        closed = self.closure.close(shape)
        R, t = truth["rotation"], truth["translation"]
        head = closed.vertices @ R.T + t
        nm = len(m.faces)
        face = np.zeros(len(closed.faces), bool)
        face[:nm] = m.narrow_face[m.faces].all(1)
        face |= closed.tri_kind == KIND_EYE
        torso_v = self.tv + np.array([0.0, t[1], t[2]])
        V = np.concatenate([head, torso_v])
        F = np.concatenate([closed.faces, self.tt + len(head)]).astype(np.int64)
        region = np.concatenate([face, np.zeros(len(self.tt), bool)])
        return {"V": V, "F": F, "region": region, "head": head}


def measure_scan(scene: TrueScene, raw_path: Path, truth_path: Path, clean_path: Path, record: dict) -> dict:
    """All numbers of one cleaned scan (see the module doc)."""
    truth = np.load(truth_path)
    s = scene.build(truth)
    raw = read_mesh(raw_path)
    clean = read_mesh(clean_path)
    V, F = clean.vertices, clean.faces.astype(np.int64)
    good = ~truth["outlier"].astype(bool)
    d_raw = cKDTree(raw.vertices[good]).query(V)[0]
    over = d_raw <= OVER_DATA_MM
    d2, tri, _ = igl.point_mesh_squared_distance(V, s["V"], s["F"])
    dist = np.sqrt(d2)
    # coverage: true points of the face region that the scanner saw
    seen = good & (truth["kind"] == KIND_MODEL) & (truth["model_tri"] >= 0)
    mt = truth["model_tri"][seen]
    in_face = scene.model.narrow_face[scene.model.faces[mt]].all(1)
    true_pts = np.einsum("pk,pkd->pd", truth["bary"][seen][in_face], s["head"][scene.model.faces[mt[in_face]]])
    dc = np.sqrt(igl.point_mesh_squared_distance(true_pts, V, F)[0])
    # surroundings left: cleaned area whose nearest true surface is outside the region (or nowhere near)
    cen = V[F].mean(1)
    dcen2, ctri, _ = igl.point_mesh_squared_distance(cen, s["V"], s["F"])
    area = face_areas(V, F)
    outside = (~s["region"][ctri]) | (np.sqrt(dcen2) > 5.0)
    # topology
    n = len(V)
    comps = len(np.unique(connected_components(F, n)[np.unique(F)]))
    mf = manifoldness(F, n)
    loops = boundary_loops(F, n)
    ok_manifold = all(v == 0 for v in mf.values())
    two = comps == 1 and ok_manifold and len(loops) == 2
    why = [] if two else [f"{comps} pieces"] * (comps != 1) + [f"{k}={v}" for k, v in mf.items() if v] + \
        [f"{len(loops)} boundary loops"] * (len(loops) != 2)
    # lip cut: closed mouth = the scanner saw nothing inside it; the true contact line = the
    # midpoints of the closest upper-lip / lower-lip point pairs of the posed model (where the
    # lips touch, or come nearest), measured against the slit (the loop that is not the outer
    # border, nearest the mouth)
    head = s["head"]
    up_i, lo_i = np.flatnonzero(scene.lip_label == 1), np.flatnonzero(scene.lip_label == 2)
    d_ul, k_ul = cKDTree(head[lo_i]).query(head[up_i])
    near = d_ul <= d_ul.min() + CONTACT_SLACK_MM
    contact = 0.5 * (head[up_i[near]] + head[lo_i[k_ul[near]]])
    closed_mouth = int((truth["kind"] == KIND_MOUTH).sum()) == 0
    lip_cut = lip_cut_inner = None
    if closed_mouth and len(loops) >= 2:
        border = max(loops, key=len)
        inner = [lp for lp in loops if lp is not border]
        slit = min(inner, key=lambda lp: np.linalg.norm(V[lp].mean(0) - contact.mean(0)))
        lip_cut = float(cKDTree(contact).query(V[slit])[0].mean())
        inner_boundary = head[np.concatenate([scene.closure.mouth_upper, scene.closure.mouth_lower])]
        lip_cut_inner = float(cKDTree(inner_boundary).query(V[slit])[0].mean())
    return {
        "fidelity": dist[over], "fill": dist[~over], "coverage_pct": 100.0 * float((dc <= COVERED_MM).mean()),
        "outside_pct": 100.0 * float(area[outside].sum() / max(area.sum(), 1e-12)),
        "two_loops": two, "why": ", ".join(why), "lip_cut_mm": lip_cut, "closed_mouth": closed_mouth,
        "lip_cut_inner_boundary_mm": lip_cut_inner,
        "s_per_100k": 1e5 * record.get("cpu_seconds", record["seconds"]) / max(record["vertices_in"], 1),
        "mouth_found": record.get("mouth"),
        "clock": "cpu" if "cpu_seconds" in record else "wall",
    }


def measure(build: Path, items: list[str] | None = None) -> dict[str, dict]:
    """Numbers per simulated scan in ``build`` (cleaning any scan that has no output yet)."""
    from facepipe.cleanup import clean_scan
    from facepipe.io import read_landmarks, write_json, write_mesh
    from facepipe.runner import BuildDir, read_record

    scans = sorted(p.name[:-len(".truth.npz")] for p in (build / "scans").glob("*.truth.npz"))
    if items is not None:
        scans = [s for s in scans if s in items]
    scene = TrueScene()
    out = {}
    for item in scans:
        raw = build / "scans" / f"{item}.ply"
        clean = build / "clean" / f"{item}.ply"
        rec_path = clean.with_suffix(".json")
        if clean.is_file() and rec_path.is_file():  # the stage's record; its times are in the item's manifest
            manifest = read_record(BuildDir(build).manifest("cleanup", item)) or {}
            record = {**json.loads(rec_path.read_text()), **manifest.get("numbers", {})}
        else:
            tmp = build / "bench" / "clean"
            tmp.mkdir(parents=True, exist_ok=True)
            res = clean_scan(read_mesh(raw), read_landmarks(raw.with_suffix(".pp")), item=item)
            clean = tmp / f"{item}.ply"
            write_mesh(clean, res.mesh)
            write_json(clean.with_suffix(".json"), res.report)
            record = res.report
        out[item] = measure_scan(scene, raw, build / "scans" / f"{item}.truth.npz", clean, record)
    return out


def summarise(numbers: dict[str, dict]) -> dict[str, dict]:
    """Per class (and "all"): the record values."""
    groups: dict[str, list[str]] = {"all": sorted(numbers)}
    for item in sorted(numbers):
        groups.setdefault(scan_class(item), []).append(item)
    out = {}
    for g, items in groups.items():
        fid = np.concatenate([numbers[i]["fidelity"] for i in items])
        fill = np.concatenate([numbers[i]["fill"] for i in items])
        cuts = [numbers[i]["lip_cut_mm"] for i in items if numbers[i]["closed_mouth"]]
        cut_vals = [c for c in cuts if c is not None]
        inner_vals = [numbers[i]["lip_cut_inner_boundary_mm"] for i in items
                      if numbers[i]["closed_mouth"] and numbers[i]["lip_cut_inner_boundary_mm"] is not None]
        out[g] = {
            "scans": len(items),
            "cleanup_fidelity_mean_mm": float(fid.mean()) if len(fid) else float("nan"),
            "cleanup_fidelity_p95_mm": float(np.percentile(fid, 95)) if len(fid) else float("nan"),
            "cleanup_fill_mean_mm": float(fill.mean()) if len(fill) else 0.0,
            "cleanup_coverage_pct": float(np.mean([numbers[i]["coverage_pct"] for i in items])),
            "cleanup_outside_pct": float(np.mean([numbers[i]["outside_pct"] for i in items])),
            "cleanup_two_loops_pct": 100.0 * float(np.mean([numbers[i]["two_loops"] for i in items])),
            "cleanup_lip_cut_mm": float(np.mean(cut_vals)) if cut_vals else float("nan"),
            "cleanup_lip_cut_inner_boundary_mm": float(np.mean(inner_vals)) if inner_vals else float("nan"),
            "cleanup_s_per_100k_vertices": float(np.mean([numbers[i]["s_per_100k"] for i in items])),
            "closed_mouth_scans": len(cuts), "closed_mouth_uncut": len(cuts) - len(cut_vals),
            "not_two_loops": {i: numbers[i]["why"] for i in items if not numbers[i]["two_loops"]},
            "speed_clock": "+".join(sorted({numbers[i]["clock"] for i in items})),
        }
    return out


UNITS = {"cleanup_fidelity_mean_mm": ("mm", "lower"), "cleanup_fidelity_p95_mm": ("mm", "lower"),
         "cleanup_fill_mean_mm": ("mm", "lower"), "cleanup_coverage_pct": ("%", "higher"),
         "cleanup_outside_pct": ("%", "lower"), "cleanup_two_loops_pct": ("%", "higher"),
         "cleanup_lip_cut_mm": ("mm", "lower"), "cleanup_lip_cut_inner_boundary_mm": ("mm", "lower"),
         "cleanup_s_per_100k_vertices": ("s", "lower")}


def benchmarks(quick: bool = False) -> list[dict]:
    """The records of the module doc; quick: every sixth simulated scan."""
    build = build_dir()
    t0 = time.perf_counter()
    scans = sorted(p.name[:-len(".truth.npz")] for p in (build / "scans").glob("*.truth.npz"))
    if not scans:
        raise RuntimeError(f"no simulated scans in {build / 'scans'}: run `make synth` (or `make cleanup`) first")
    items = scans[::6] if quick else scans
    summary = summarise(measure(build, items))
    records = []
    for g, vals in summary.items():
        ctx = {"class": g, "scans": vals["scans"], "closed_mouth_scans": vals["closed_mouth_scans"],
               "closed_mouth_uncut": vals["closed_mouth_uncut"], "build": str(build),
               "measure_s": round(time.perf_counter() - t0, 1), "speed_clock": vals["speed_clock"]}
        if g == "all":
            ctx["not_two_loops"] = "; ".join(f"{k}: {v}" for k, v in vals["not_two_loops"].items()) or "none"
        for name, (unit, better) in UNITS.items():
            v = vals[name]
            if np.isfinite(v):
                records.append({"name": name, "value": float(v), "unit": unit, "better": better, "context": ctx})
    return records
