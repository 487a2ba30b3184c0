"""Landmark files: MeshLab ``.pp``, menpo ``.ljson``, CSV (3D) and iBUG ``.pts`` (2D).

A landmark set is ``dict[str, np.ndarray]``: name -> (3,) or (2,) float64. Names are iBUG-68
indices as strings (0-based, ``"36"`` = right eye outer corner, see ``IBUG68_NAMES``); any
subset of the 68 is allowed. Formats that store unnamed points in order (``.ljson``, ``.pts``)
name them by position; CSV files without a name column need ``names=``. An ``.ljson`` whose
labels are menpo's seven iBUG-68 groups is named through the labels instead: menpo files may
store the points group by group (``james.ljson``: chin, leye, reye, leyebrow, nose, reyebrow,
mouth), and menpo's "l"/"left" is the image left, i.e. the subject's right (iBUG 36-41).

iBUG ``.pts`` coordinates are 1-based pixel positions (the centre of the top-left pixel is
(1,1)); ``read_landmarks`` returns 0-based (x, y) with origin at the top-left pixel centre
(subtracts 1) and ``write_landmarks`` adds 1 back. 3D coordinates are stored as given.
"""

from __future__ import annotations

import io
import json
import xml.etree.ElementTree as ET
from pathlib import Path
from typing import Sequence

import numpy as np

from facepipe.atomic import write_text
from facepipe.errors import InputError
from facepipe.landmarks import CANONICAL_13, IBUG68_NAMES  # noqa: F401  (re-exported)

# menpo's iBUG-68 groups (its "left" is the image left, i.e. the subject's right): label ->
# first iBUG index and size. Both menpo spellings (old LJSON labels, newer labeller names).
_IBUG_GROUPS = [("chin", 0, 17), ("leyebrow", 17, 22), ("reyebrow", 22, 27), ("nose", 27, 36),
                ("leye", 36, 42), ("reye", 42, 48), ("mouth", 48, 68)]
_MENPO_ALIASES = {"jaw": "chin", "left_eyebrow": "leyebrow", "right_eyebrow": "reyebrow",
                  "left_eye": "leye", "right_eye": "reye"}


def read_landmarks(path: str | Path, names: Sequence[str] | None = None) -> dict[str, np.ndarray]:
    """Read ``.pp``/``.ljson``/``.csv`` (3D) or ``.pts`` (2D) landmarks: name -> (3,)/(2,) float64.

    names: names for the file's points in order; required for CSV without a name column,
    optional for ``.ljson``/``.pts`` (default: position index, or iBUG index via an ``.ljson``'s
    group labels), not allowed for files that name their points.
    """
    path = Path(path)
    ext = path.suffix.lower()
    readers = {".pp": _read_pp, ".ljson": _read_ljson, ".csv": _read_csv, ".pts": _read_pts}
    if ext not in readers:
        raise InputError(path, f"unknown landmark format {ext!r} (expected .pp, .ljson, .csv, .pts)")
    try:
        text = path.read_text(encoding="utf-8", errors="replace")
    except OSError as e:
        raise InputError(path, f"cannot read: {e.strerror or e}") from e
    if not text.strip():
        raise InputError(path, "empty file")
    points, file_names = readers[ext](path, text)
    if file_names is not None:
        if names is not None:
            raise InputError(path, "the file names its points; names= is only for unnamed points")
        out_names = file_names
    elif names is not None:
        if len(names) != len(points):
            raise InputError(path, f"{len(points)} points but {len(names)} names given")
        out_names = [str(n) for n in names]
    elif ext == ".csv":
        raise InputError(path, f"{len(points)} unnamed points: add a name column or pass names=")
    else:
        out_names = [str(i) for i in range(len(points))]
    out: dict[str, np.ndarray] = {}
    for name, p in zip(out_names, points):
        if p is None:
            continue
        if name in out:
            raise InputError(path, "duplicate landmark name", f"point {name!r}")
        p = np.asarray(p, np.float64)
        if not np.isfinite(p).all():
            raise InputError(path, f"non-finite coordinates {p.tolist()}", f"point {name!r}")
        out[name] = p
    if not out:
        raise InputError(path, "no landmarks")
    return out


def write_landmarks(path: str | Path, landmarks: dict[str, np.ndarray], mesh_name: str | None = None) -> None:
    """Write landmarks by extension (``.pp``, ``.ljson``, ``.csv``, ``.pts``), atomically.

    ``.ljson``/``.pts`` store points by position, so names must be integer indices
    (``.pts``: exactly ``"0".."n-1"``; ``.ljson``: missing indices are written as null).
    mesh_name: the mesh file named in a ``.pp``'s ``DataFileName``.
    """
    path = Path(path)
    ext = path.suffix.lower()
    if not landmarks:
        raise InputError(path, "no landmarks to write")
    pts = {str(k): np.asarray(v, np.float64).reshape(-1) for k, v in landmarks.items()}
    dims = {len(v) for v in pts.values()}
    want = 2 if ext == ".pts" else 3
    if dims != {want}:
        raise InputError(path, f"{ext} stores {want}D points, got dimensions {sorted(dims)}")
    if ext == ".pp":
        text = _pp_text(pts, mesh_name)
    elif ext == ".csv":
        text = "name,x,y,z\n" + "".join(f"{k}," + ",".join(repr(float(c)) for c in v) + "\n" for k, v in pts.items())
    elif ext in (".ljson", ".pts"):
        idx = _index_names(path, pts)
        if ext == ".pts":
            if sorted(idx) != list(range(len(idx))):
                raise InputError(path, ".pts stores an ordered list: names must be '0'..'n-1'")
            rows = "".join(f"{v[0] + 1:.6f} {v[1] + 1:.6f}\n" for _, v in sorted(zip(idx, pts.values())))
            text = f"version: 1\nn_points: {len(idx)}\n{{\n{rows}}}\n"
        else:
            text = _ljson_text(dict(zip(idx, pts.values())))
    else:
        raise InputError(path, f"unknown landmark format {ext!r} (expected .pp, .ljson, .csv, .pts)")
    write_text(path, text)


def _index_names(path: Path, pts: dict[str, np.ndarray]) -> list[int]:
    try:
        idx = [int(k) for k in pts]
    except ValueError as e:
        raise InputError(path, f"positional format needs integer landmark names ({e})") from e
    if min(idx) < 0:
        raise InputError(path, "negative landmark index")
    return idx


# ----------------------------------------------------------------------------- readers


def _read_pp(path: Path, text: str):
    try:
        root = ET.fromstring(text)
    except ET.ParseError as e:
        raise InputError(path, f"malformed XML ({e})") from e
    if root.tag != "PickedPoints":
        raise InputError(path, f"root element is <{root.tag}>, expected <PickedPoints>")
    points, names = [], []
    for i, el in enumerate(root.iter("point")):
        name = el.get("name", str(i))
        if el.get("active", "1").strip() in ("0", "false"):
            continue
        try:
            points.append([float(el.attrib[k]) for k in "xyz"])
        except KeyError as e:
            raise InputError(path, f"missing coordinate {e.args[0]!r}", f"point {name!r}") from e
        except ValueError as e:
            raise InputError(path, f"bad coordinate ({e})", f"point {name!r}") from e
        names.append(name)
    return points, names


def _read_ljson(path: Path, text: str):
    try:
        doc = json.loads(text)
        group = next(iter(doc["groups"].values())) if "groups" in doc else doc
        raw = group["landmarks"]["points"]
    except (ValueError, KeyError, StopIteration, TypeError) as e:
        raise InputError(path, f"not a menpo LJSON landmark file ({type(e).__name__}: {e})") from e
    points = []
    for i, p in enumerate(raw if isinstance(raw, list) else []):
        if p is None or (isinstance(p, list) and any(c is None for c in p)):
            points.append(None)  # menpo writes missing points as null
            continue
        if not isinstance(p, list) or len(p) not in (2, 3):
            raise InputError(path, f"point must be a list of 2 or 3 numbers, got {p!r}", f"point {i}")
        points.append(p)
    return points, _ljson_ibug_names(group.get("labels"), len(points))


def _ljson_ibug_names(labels, n: int) -> list[str] | None:
    """iBUG-68 names from menpo's group labels, when they are exactly the 7 iBUG groups
    covering all 68 points (files may store the points group by group, not in iBUG order);
    else None (points are then named by position)."""
    groups = {g: (a, b) for g, a, b in _IBUG_GROUPS}
    names = [None] * n
    try:
        for lab in labels or []:
            a, b = groups[_MENPO_ALIASES.get(lab["label"], lab["label"])]
            if len(lab["mask"]) != b - a:
                return None
            for k, i in enumerate(lab["mask"]):
                names[i] = str(a + k)
    except (KeyError, TypeError, IndexError):
        return None
    return names if n == 68 and None not in names and len(set(names)) == 68 else None


def _is_number(s: str) -> bool:
    try:
        float(s)
        return True
    except ValueError:
        return False


def _read_csv(path: Path, text: str):
    rows = [(n, [c.strip() for c in ln.split(",")]) for n, ln in enumerate(text.splitlines(), start=1)
            if ln.strip() and not ln.lstrip().startswith("#")]
    name_col = None
    if rows and not any(_is_number(c) for c in rows[0][1]):  # header line
        header = [c.lower() for c in rows.pop(0)[1]]
        name_col = next((i for i, c in enumerate(header) if c in ("name", "label", "id")), None)
    elif rows and len(rows[0][1]) == 4 and not _is_number(rows[0][1][0]):
        name_col = 0
    points, names = [], []
    for n, row in rows:
        vals = [c for i, c in enumerate(row) if i != name_col]
        try:
            p = [float(c) for c in vals]
        except ValueError as e:
            raise InputError(path, f"bad number in {','.join(row)!r} ({e})", f"line {n}") from e
        if len(p) not in (2, 3) or (points and len(p) != len(points[0])):
            raise InputError(path, f"expected x,y,z (or x,y) per row, got {len(p)} values", f"line {n}")
        points.append(p)
        if name_col is not None:
            names.append(row[name_col])
    return points, (names if name_col is not None else None)


def _read_pts(path: Path, text: str):
    lines = [ln.strip() for ln in text.splitlines() if ln.strip()]
    try:
        head = dict(ln.split(":", 1) for ln in lines[: lines.index("{")])
        n = int(head["n_points"])
        body = lines[lines.index("{") + 1 : lines.index("}")]
    except (ValueError, KeyError) as e:
        raise InputError(path, f"not an iBUG .pts file: needs 'n_points: N', '{{', points, '}}' ({e})") from e
    if len(body) != n:
        raise InputError(path, f"n_points says {n} but {len(body)} points are listed")
    points = []
    for i, ln in enumerate(body):
        try:
            x, y = (float(t) for t in ln.split())
        except ValueError as e:
            raise InputError(path, f"expected 'x y', got {ln!r}", f"point {i}") from e
        points.append([x - 1.0, y - 1.0])  # iBUG is 1-based
    return points, None


# ----------------------------------------------------------------------------- writers


def _pp_text(pts: dict[str, np.ndarray], mesh_name: str | None) -> str:
    # No <DateTime>: the same points must give the same bytes, or content-hashed reruns
    # would redo everything downstream of an unchanged landmark file.
    root = ET.Element("PickedPoints")
    doc = ET.SubElement(root, "DocumentData")
    ET.SubElement(doc, "User", name="facepipe")
    ET.SubElement(doc, "DataFileName", name=mesh_name or "")
    ET.SubElement(doc, "templateName", name="")
    for k, v in pts.items():
        ET.SubElement(root, "point", x=repr(float(v[0])), y=repr(float(v[1])), z=repr(float(v[2])), active="1", name=k)
    ET.indent(root, space=" ")
    buf = io.StringIO()
    ET.ElementTree(root).write(buf, encoding="unicode")
    return "<!DOCTYPE PickedPoints>\n" + buf.getvalue() + "\n"


def _ljson_text(points: dict[int, np.ndarray]) -> str:
    n = max(points) + 1
    flat = [points[i].tolist() if i in points else [None, None, None] for i in range(n)]
    labels = [{"label": g, "mask": [i for i in range(a, b) if i < n]} for g, a, b in _IBUG_GROUPS if a < n]
    doc = {"groups": {"LJSON": {"landmarks": {"points": flat, "connectivity": []}, "labels": labels}}, "version": 3}
    return json.dumps(doc, indent=1) + "\n"
