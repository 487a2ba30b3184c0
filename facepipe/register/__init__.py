"""Registration of scans onto the prototype (paper §3.1, step 1).

``facepipe.register.registration`` holds the methods; this module the file-level entry
used by the stage and the ``facepipe register`` command: :func:`load_prototype`,
:func:`params_from_dict`, :func:`register_scan` (mesh + landmarks in, registered mesh,
landmarks and record out).
"""

from __future__ import annotations

from dataclasses import asdict, fields
from pathlib import Path

import numpy as np

from facepipe.errors import InputError
from facepipe.io import Mesh, read_landmarks, read_mesh
from facepipe.register.registration import (FLAG_DISAGREE, FLAG_MISSING, Params, Prototype, Registration,
                                            RegistrationError, register)

__all__ = ["Params", "Prototype", "Registration", "RegistrationError", "register", "load_prototype",
           "params_from_dict", "params_as_dict", "register_scan", "FLAG_MISSING", "FLAG_DISAGREE"]


def load_prototype(mesh_path: str | Path, landmarks_path: str | Path, npz_path: str | Path | None = None,
                   max_loop_mm: float = 200.0) -> Prototype:
    """The prototype mesh (mm) with its landmarks, each snapped to its nearest vertex.

    ``npz_path`` (the bundled ``prototype.npz``): its ``landmarks68`` vertex indices give the
    68 iBUG landmarks written at their registered positions; without it, the landmarks of
    ``landmarks_path`` are. InputError when a landmark is more than 2 mm from every vertex.
    """
    mesh = read_mesh(mesh_path)
    lm = read_landmarks(landmarks_path)
    V = mesh.vertices
    idx = {}
    for name, p in lm.items():
        d = np.linalg.norm(V - p, axis=1)
        j = int(np.argmin(d))
        if d[j] > 2.0:
            raise InputError(landmarks_path, f"prototype landmark {name} is {d[j]:.1f} mm from the nearest "
                             "prototype vertex; prototype landmarks must be vertices")
        idx[name] = j
    out = dict(idx)
    if npz_path is not None:
        try:
            l68 = np.load(npz_path)["landmarks68"]
        except (OSError, KeyError, ValueError) as e:
            raise InputError(npz_path, f"cannot read landmarks68: {e}") from None
        if l68.shape != (68,) or l68.min() < 0 or l68.max() >= len(V):
            raise InputError(npz_path, f"landmarks68 must be 68 vertex indices of the prototype, got {l68.shape}")
        out = {str(k): int(v) for k, v in enumerate(l68)}
        idx = {**out, **idx}
    return Prototype(V, mesh.faces, idx, out, max_loop_mm=max_loop_mm)


def params_from_dict(d: dict) -> Params:
    """Registration :class:`Params` from a stage's params dict (unknown keys ignored)."""
    names = {f.name for f in fields(Params)}
    kw = {k: v for k, v in d.items() if k in names}
    if "landmarks" in kw:
        kw["landmarks"] = tuple(str(x) for x in kw["landmarks"])
    if "rest_landmarks" in kw:
        kw["rest_landmarks"] = tuple(str(x) for x in kw["rest_landmarks"])
    if "arap_schedule" in kw:
        kw["arap_schedule"] = tuple(float(x) for x in kw["arap_schedule"])
    if "triples" in kw:
        tr = kw["triples"]
        if not all(isinstance(t, (list, tuple)) and len(t) == 3 for t in tr):
            raise InputError(None, f"triples must be a list of 3-name lists, got {tr!r}", "params.triples")
        kw["triples"] = tuple(tuple(str(x) for x in t) for t in tr)
    return Params(**kw)


def params_as_dict(params: Params) -> dict:
    """The JSON-able form of ``params`` (tuples as lists) that :func:`params_from_dict` reads back."""
    def plain(v):
        return [plain(x) for x in v] if isinstance(v, (list, tuple)) else v
    return {k: plain(v) for k, v in asdict(params).items()}


def register_scan(scan_path: str | Path, landmarks_path: str | Path, proto: Prototype, params: Params,
                  item: str | None = None) -> tuple[Mesh, dict[str, np.ndarray], dict, Registration]:
    """Register one scan file. Returns (REG mesh in the prototype's topology with vertex
    properties ``confidence``, ``distance_mm``, ``spread_mm``, ``flags``; the output landmarks
    {name: (3,)}; the JSON record; the :class:`Registration`). InputError (naming the scan)
    when the scan cannot be registered."""
    mesh = read_mesh(scan_path)
    lm = read_landmarks(landmarks_path)
    try:
        reg = register(mesh.vertices, mesh.faces, lm, proto, params, scan_colors=mesh.colors)
    except RegistrationError as e:
        raise InputError(scan_path, str(e), item) from None
    spread = np.nan_to_num(reg.spread, nan=0.0)
    out = Mesh(reg.vertices, proto.faces.astype(np.int32), vertex_data={
        "confidence": reg.confidence.astype(np.float32), "distance_mm": reg.distance.astype(np.float32),
        "spread_mm": spread.astype(np.float32), "flags": reg.flags.astype(np.float32)})
    landmarks = {n: reg.vertices[v] for n, v in proto.output_landmarks.items()}
    record = {
        "method": params.method, "params": params_as_dict(params), "vertices": len(reg.vertices),
        "landmarks_used": reg.used, "landmarks_missing": reg.missing, "notes": reg.notes,
        "flag_bits": {"missing": FLAG_MISSING, "disagree": FLAG_DISAGREE},
        "n_missing": int(np.count_nonzero(reg.flags & FLAG_MISSING)),
        "n_disagree": int(np.count_nonzero(reg.flags & FLAG_DISAGREE)),
        "distance_mm": np.round(reg.distance, 3).tolist(), "spread_mm": np.round(spread, 3).tolist(),
        "flags": reg.flags.astype(int).tolist(), "confidence": np.round(reg.confidence, 3).tolist(),
        "seconds": round(reg.seconds, 3),
    }
    return out, landmarks, record, reg
