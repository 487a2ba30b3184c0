"""Reading the registration stage's outputs (``build/register/ITEM.ply`` + ``ITEM.json``).

``ITEM.ply`` is the prototype registered onto the scan (same vertex count and order, scan
frame, mm). ``ITEM.json`` (issue 9, ``facepipe.register.register_scan``) carries per-vertex
lists ``flags`` (bit 1: no scan under the vertex, bit 2: the candidates disagree; 0 =
trusted), ``spread_mm`` (the candidates' spread; null/NaN for one-candidate methods) and
``distance_mm`` (to the scan surface).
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
    QUALITY_FLAG_WEIGHT_MM × the flagged fraction."""

    shapes: np.ndarray
    observed: np.ndarray
    quality: np.ndarray


def read_registered(items: list[str], meshes: dict, records: dict, n_vertices: int) -> Registered:
    """Read the registered meshes and records of ``items``; InputError naming the file for a
    wrong vertex count, non-finite coordinates, or a record without per-vertex flags."""
    shapes, observed, quality = [], [], []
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
        shapes.append(m.vertices)
        observed.append(obs)
        quality.append(q)
    return Registered(np.array(shapes), np.array(observed), np.array(quality))
