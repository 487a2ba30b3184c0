"""Side files written next to a per-item output: landmarks (``.pp``) and a JSON record."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from facepipe.atomic import write_text
from facepipe.errors import InputError


class SidePaths(NamedTuple):
    landmarks: Path  # X.pp
    json: Path       # X.json


def side_paths(out: str | Path) -> SidePaths:
    """For an output ``X.ply`` (any suffix): ``SidePaths(X.pp, X.json)``."""
    out = Path(out)
    return SidePaths(out.with_suffix(".pp"), out.with_suffix(".json"))


def _plain(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, Path):
        return str(obj)
    if isinstance(obj, (set, frozenset)):
        return sorted(obj)
    raise TypeError(f"cannot store {type(obj).__name__} in JSON")


def write_json(path: str | Path, obj: Any) -> None:
    """Write ``obj`` as indented JSON with sorted keys, atomically.

    NumPy scalars and arrays become numbers and lists, Paths strings. NaN/inf are refused
    (ValueError): JSON has no such numbers; store None for a missing value.
    """
    write_text(path, json.dumps(obj, default=_plain, sort_keys=True, indent=2, allow_nan=False) + "\n")


def read_json(path: str | Path) -> Any:
    """Read a JSON file; InputError naming the file when missing or malformed."""
    path = Path(path)
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except OSError as e:
        raise InputError(path, f"cannot read: {e.strerror or e}") from e
    except ValueError as e:
        raise InputError(path, f"malformed JSON ({e})") from e
