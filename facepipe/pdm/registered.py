"""Reading the registration stage's outputs (``build/register/ITEM.ply`` + ``ITEM.json``).

``ITEM.ply`` is the prototype registered onto the scan (same vertex count and order, scan
frame, mm). ``ITEM.json`` (issue 9, ``facepipe.register.register_scan``) carries per-vertex
lists ``flags`` (bit 1: no scan under the vertex, bit 2: the candidates disagree; 0 =
trusted), ``spread_mm`` (the candidates' spread; null/NaN for one-candidate methods),
``distance_mm`` (to the scan surface) and, optionally, ``confidence`` (in [0, 1]; 1 where
absent or null).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from facepipe.errors import InputError
from facepipe.io import read_json, read_mesh

QUALITY_FLAG_WEIGHT_MM = 10.0


@dataclass
class Registered:
    """shapes (S,N,3) mm in the scan frames; observed (S,N) bool (flags == 0); quality (S,):
    lower is better = mean candidate spread (mm) over the unflagged vertices +
    QUALITY_FLAG_WEIGHT_MM × the flagged fraction; confidence (S,N) in [0, 1]: the
    record's per-vertex ``confidence`` (1 where the record has none)."""

    shapes: np.ndarray
    observed: np.ndarray
    quality: np.ndarray
    confidence: np.ndarray | None = None


def read_registered(items: list[str], meshes: dict, records: dict, n_vertices: int) -> Registered:
    """Read the registered meshes and records of ``items``; InputError naming the file for a
    wrong vertex count, non-finite coordinates, a record without per-vertex flags, or a
    ``confidence`` list of another length or outside [0, 1]."""
    shapes, observed, quality, confidence = [], [], [], []
    for it in items:
        mpath, rpath = Path(meshes[it]), Path(records[it])
        m = read_mesh(mpath)
        if m.vertices.shape != (n_vertices, 3):
            raise InputError(mpath, f"registered mesh has {len(m.vertices)} vertices, the prototype {n_vertices}", it)
        if not np.isfinite(m.vertices).all():
            raise InputError(mpath, "registered mesh has non-finite coordinates", it)
        rec = read_json(rpath)
        flags = rec.get("flags") if isinstance(rec, dict) else None
        if flags is None or len(flags) != n_vertices:
            raise InputError(rpath, f"needs per-vertex 'flags' ({n_vertices} values)", it)
        obs = np.asarray(flags, np.int64) == 0
        spread = np.asarray([np.nan if s is None else s for s in rec.get("spread_mm") or [np.nan] * n_vertices], float)
        if spread.shape != (n_vertices,):
            spread = np.full(n_vertices, np.nan)
        ok = obs & np.isfinite(spread)
        q = (float(spread[ok].mean()) if ok.any() else 0.0) + QUALITY_FLAG_WEIGHT_MM * float((~obs).mean())
        conf = rec.get("confidence")
        if conf is None:
            conf = np.ones(n_vertices)
        else:
            conf = np.asarray([1.0 if c is None else c for c in conf], float)
            if conf.shape != (n_vertices,) or not np.isfinite(conf).all() or (conf < 0).any() or (conf > 1).any():
                raise InputError(rpath, f"'confidence' must be {n_vertices} values in [0, 1]", it)
        shapes.append(m.vertices)
        observed.append(obs)
        quality.append(q)
        confidence.append(conf)
    return Registered(np.array(shapes), np.array(observed), np.array(quality), np.array(confidence))
