"""Landmark names and sets: the iBUG-68 points, the paper's canonical 13, and stacking.

A landmark set is ``dict[str, np.ndarray]``: name -> (3,) (or (2,) in images) float64.
Names are iBUG-68 indices as strings, 0-based: ``"36"`` is the subject's right eye outer
corner (see :data:`IBUG68_NAMES`); any subset of the 68 may be present.
"""

from __future__ import annotations

from pathlib import Path
from typing import Iterable, Sequence

import numpy as np

from facepipe.errors import InputError

CANONICAL_13 = ("36", "39", "42", "45", "30", "31", "35", "33", "48", "54", "51", "57", "8")
"""The paper's 13 landmarks: eye corners, nose tip, alar, subnasale, mouth corners, lips, chin."""

MIRROR_PAIRS = (("36", "45"), ("39", "42"), ("31", "35"), ("48", "54"))
"""Canonical points in (subject's right, subject's left) pairs: outer and inner eye
corners, alar points, mouth corners."""

_JAW = ["right jaw at ear level", "right jaw", "right jaw", "right jaw", "right jaw", "right jaw", "right jaw",
        "right jaw near chin", "chin (menton)", "left jaw near chin", "left jaw", "left jaw", "left jaw",
        "left jaw", "left jaw", "left jaw", "left jaw at ear level"]
IBUG68_NAMES: tuple[str, ...] = tuple(
    [f"jaw {i}: {d}" for i, d in enumerate(_JAW)]
    + [f"right eyebrow {i} (outer to inner)" for i in range(5)]
    + [f"left eyebrow {i} (inner to outer)" for i in range(5)]
    + ["nose bridge top (between the eyes)", "nose bridge", "nose bridge lower", "nose tip (pronasale)"]
    + ["right alar (nostril edge)", "right nostril", "subnasale", "left nostril", "left alar (nostril edge)"]
    + ["right eye outer corner", "right eye upper lid outer", "right eye upper lid inner", "right eye inner corner",
       "right eye lower lid inner", "right eye lower lid outer"]
    + ["left eye inner corner", "left eye upper lid inner", "left eye upper lid outer", "left eye outer corner",
       "left eye lower lid outer", "left eye lower lid inner"]
    + ["right mouth corner", "upper lip outer right", "upper lip outer right-centre", "upper lip top (labrale superius)",
       "upper lip outer left-centre", "upper lip outer left", "left mouth corner", "lower lip outer left",
       "lower lip outer left-centre", "lower lip bottom (labrale inferius)", "lower lip outer right-centre",
       "lower lip outer right"]
    + ["right inner mouth corner", "upper lip inner right", "upper lip inner centre", "upper lip inner left",
       "left inner mouth corner", "lower lip inner left", "lower lip inner centre", "lower lip inner right"]
)
"""Human-readable description of each iBUG-68 point (index = name); right/left = the subject's."""

_IBUG_SET = frozenset(str(i) for i in range(68))


def is_ibug_name(name: str) -> bool:
    """True for the 68 names ``"0"``…``"67"`` (canonical spelling: no sign, no leading zero)."""
    return name in _IBUG_SET


def check_ibug_names(names: Iterable[str], path: str | Path | None = None) -> None:
    """Raise InputError naming ``path`` and every name that is not an iBUG-68 index."""
    bad = [n for n in names if not is_ibug_name(n)]
    if bad:
        shown = ", ".join(repr(n) for n in bad[:8]) + (f" and {len(bad) - 8} more" if len(bad) > 8 else "")
        raise InputError(path, f"landmark names must be iBUG-68 indices '0'..'67' (e.g. '36' = "
                         f"{IBUG68_NAMES[36]}); not: {shown}")


def missing(landmarks: dict[str, np.ndarray], names: Sequence[str]) -> list[str]:
    """The names of ``names`` that ``landmarks`` lacks, in the order given."""
    return [n for n in names if n not in landmarks]


def stack(landmarks: dict[str, np.ndarray], names: Sequence[str], path: str | Path | None = None) -> np.ndarray:
    """The points of ``names`` in that order as a (K, D) float64 array.

    Raises InputError naming ``path`` and every missing point (with its description),
    or when the points' dimensions differ."""
    lack = missing(landmarks, names)
    if lack:
        desc = ", ".join(f"{n} ({IBUG68_NAMES[int(n)]})" if is_ibug_name(n) else repr(n) for n in lack)
        raise InputError(path, f"{len(lack)} of the {len(names)} landmarks needed are missing: {desc}")
    pts = [np.asarray(landmarks[n], dtype=np.float64).reshape(-1) for n in names]
    dims = {len(p) for p in pts}
    if len(dims) > 1:
        raise InputError(path, f"landmarks of mixed dimensions {sorted(dims)}")
    return np.array(pts).reshape(len(names), dims.pop() if dims else 0)
