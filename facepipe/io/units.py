"""Scan units (m, cm, mm) to millimetres, detected from landmark distances when ``auto``.

Each cue is a distance with a plausible adult range in mm. The ranges are narrower than a
factor of 10, so at most one of the scales 1 (mm), 10 (cm), 1000 (m) puts a measured
distance inside its range.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from facepipe.errors import InputError

UNIT_SCALES = {"mm": 1.0, "cm": 10.0, "m": 1000.0}
"""Factor that converts a length in the unit to millimetres."""

# (name a, name b, description, plausible range in mm), in order of preference.
LANDMARK_CUES = (
    ("36", "45", "outer eye corners", (75.0, 125.0)),
    ("39", "42", "inner eye corners", (22.0, 50.0)),
    ("48", "54", "mouth corners", (38.0, 70.0)),
    ("31", "35", "alar points", (25.0, 50.0)),
    ("30", "8", "nose tip to chin", (50.0, 125.0)),
)
BBOX_RANGE_MM = (120.0, 1100.0)
"""Plausible bounding-box diagonal of a face scan (face only up to head and shoulders)."""


def detect_unit_scale(landmarks: dict[str, np.ndarray] | None, path: str | Path | None = None,
                      vertices: np.ndarray | None = None, units: str = "auto") -> float:
    """Factor to multiply scan coordinates by to get millimetres.

    units: "mm", "cm", "m" (returned directly) or "auto": use the first landmark pair of
    ``LANDMARK_CUES`` present in ``landmarks`` (3D, name -> (3,)), else the bounding-box
    diagonal of ``vertices`` (N,3). Raises InputError naming ``path`` and the measured
    distance when no unit gives a plausible size.
    """
    if units in UNIT_SCALES:
        return UNIT_SCALES[units]
    if units != "auto":
        raise InputError(path, f"unknown units {units!r} (expected auto, m, cm or mm)", "units")
    lm = landmarks or {}
    for a, b, what, rng in LANDMARK_CUES:
        if a in lm and b in lm:
            pa, pb = np.asarray(lm[a], np.float64), np.asarray(lm[b], np.float64)
            if pa.shape != (3,) or pb.shape != (3,):
                raise InputError(path, f"unit detection needs 3D landmarks, got shapes {pa.shape}, {pb.shape}", f"landmarks {a}, {b}")
            return _pick(float(np.linalg.norm(pa - pb)), rng, f"{what} ('{a}'-'{b}')", path)
    if vertices is not None and len(vertices):
        v = np.asarray(vertices, np.float64)
        return _pick(float(np.linalg.norm(v.max(axis=0) - v.min(axis=0))), BBOX_RANGE_MM, "bounding-box diagonal", path)
    raise InputError(path, "cannot detect units: no landmark pair of "
                     f"{[(a, b) for a, b, _, _ in LANDMARK_CUES]} and no vertices; set units explicitly", "units")


def _pick(d: float, rng: tuple[float, float], what: str, path) -> float:
    for unit, s in UNIT_SCALES.items():
        if rng[0] <= d * s <= rng[1]:
            return s
    raise InputError(path, f"implausible scale: {what} measure {d:.6g} file units; no unit of m, cm, mm "
                     f"puts that in the expected {rng[0]:g}-{rng[1]:g} mm; set units explicitly", "units")
