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


EXPLICIT_SLACK = 2.0
"""An explicit unit is accepted when it puts each size cue within this factor of its
plausible range (unusual faces, partial scans); "auto" needs the range itself."""


def _cue(landmarks: dict[str, np.ndarray] | None, path) -> tuple[float, tuple[float, float], str] | None:
    """(distance in file units, plausible range mm, description) of the first landmark cue present."""
    lm = landmarks or {}
    for a, b, what, rng in LANDMARK_CUES:
        if a in lm and b in lm:
            pa, pb = np.asarray(lm[a], np.float64), np.asarray(lm[b], np.float64)
            if pa.shape != (3,) or pb.shape != (3,):
                raise InputError(path, f"unit detection needs 3D landmarks, got shapes {pa.shape}, {pb.shape}", f"landmarks {a}, {b}")
            return float(np.linalg.norm(pa - pb)), rng, f"{what} ('{a}'-'{b}')"
    return None


def _bbox_diag(vertices: np.ndarray | None) -> float | None:
    if vertices is None or not len(vertices):
        return None
    v = np.asarray(vertices, np.float64)
    return float(np.linalg.norm(v.max(axis=0) - v.min(axis=0)))


def detect_unit_scale(landmarks: dict[str, np.ndarray] | None, path: str | Path | None = None,
                      vertices: np.ndarray | None = None, units: str = "auto") -> float:
    """Factor to multiply scan coordinates by to get millimetres.

    units: "mm", "cm", "m" or "auto". The size cues are the first landmark pair of
    ``LANDMARK_CUES`` present in ``landmarks`` (3D, name -> (3,)) and the bounding-box
    diagonal of ``vertices`` (N,3) (mesh and landmarks in the same file units).

    * "auto": the one unit that puts the landmark cue in its plausible range (without a
      landmark cue: the bounding-box diagonal in ``BBOX_RANGE_MM``).
    * explicit unit: returned when it puts every cue present within ``EXPLICIT_SLACK``
      of its range (a unit that makes a face 250 m wide is refused).

    Either way the mesh's own extent must then agree: with landmarks and vertices, the
    bounding-box diagonal at the chosen scale must be plausible too (a mesh in metres
    with landmarks in mm is refused, not kept in metres). Raises InputError naming
    ``path`` and the measured size when no unit fits or the cues disagree.
    """
    if units not in UNIT_SCALES and units != "auto":
        raise InputError(path, f"unknown units {units!r} (expected auto, m, cm or mm)", "units")
    cue = _cue(landmarks, path)
    diag = _bbox_diag(vertices)
    if units in UNIT_SCALES:
        s = UNIT_SCALES[units]
        if cue is not None:
            _check(cue[0], s, cue[1], cue[2], path, f"units = {units!r}", EXPLICIT_SLACK)
        if diag is not None:
            _check(diag, s, BBOX_RANGE_MM, "the mesh's bounding-box diagonal", path, f"units = {units!r}",
                   EXPLICIT_SLACK)
        return s
    if cue is not None:
        s = _pick(cue[0], cue[1], cue[2], path)
        if diag is not None:
            _check(diag, s, BBOX_RANGE_MM, "the mesh's bounding-box diagonal", path,
                   f"the scale the landmarks give ({_unit_name(s)}: {cue[2]} {cue[0]:.6g} file units apart); "
                   "mesh and landmarks disagree on units", 1.0)
        return s
    if diag is not None:
        return _pick(diag, BBOX_RANGE_MM, "bounding-box diagonal", path)
    raise InputError(path, "cannot detect units: no landmark pair of "
                     f"{[(a, b) for a, b, _, _ in LANDMARK_CUES]} and no vertices; set units explicitly", "units")


def _unit_name(s: float) -> str:
    return next(u for u, v in UNIT_SCALES.items() if v == s)


def _check(d: float, s: float, rng: tuple[float, float], what: str, path, given: str, slack: float) -> None:
    lo, hi = rng[0] / slack, rng[1] * slack
    if not lo <= d * s <= hi:
        raise InputError(path, f"implausible size: {what} measures {d:.6g} file units = {d * s:.6g} mm at "
                         f"{given}; expected {lo:g}-{hi:g} mm", "units")


def _pick(d: float, rng: tuple[float, float], what: str, path) -> float:
    for unit, s in UNIT_SCALES.items():
        if rng[0] <= d * s <= rng[1]:
            return s
    raise InputError(path, f"implausible scale: {what} measure {d:.6g} file units; no unit of m, cm, mm "
                     f"puts that in the expected {rng[0]:g}-{rng[1]:g} mm; set units explicitly", "units")
