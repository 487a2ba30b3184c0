"""Byte-reproducible ``.npz`` files (``numpy.savez`` stamps the current time into the zip)."""

from __future__ import annotations

import io
import zipfile
from pathlib import Path

import numpy as np

from facepipe.atomic import atomic_path
from facepipe.errors import InputError


def save_npz(path: str | Path, compress: bool = True, **arrays: np.ndarray) -> None:
    """Atomically write ``arrays`` as an ``.npz`` (loadable by ``np.load``), same bytes for same arrays."""
    mode = zipfile.ZIP_DEFLATED if compress else zipfile.ZIP_STORED
    with atomic_path(path) as tmp, zipfile.ZipFile(tmp, "w", compression=mode) as zf:
        for name in sorted(arrays):
            buf = io.BytesIO()
            np.lib.format.write_array(buf, np.asarray(arrays[name]), allow_pickle=False)
            info = zipfile.ZipInfo(name + ".npy", date_time=(1980, 1, 1, 0, 0, 0))
            info.compress_type = mode
            zf.writestr(info, buf.getvalue())


def load_npz(path: str | Path, required: tuple[str, ...] = ()) -> dict[str, np.ndarray]:
    """Read an ``.npz`` into a dict; InputError naming the file if unreadable or lacking ``required``."""
    try:
        with np.load(path, allow_pickle=False) as data:
            out = {k: data[k] for k in data.files}
    except (OSError, ValueError, zipfile.BadZipFile) as e:
        raise InputError(path, f"cannot read .npz: {e}") from None
    missing = [k for k in required if k not in out]
    if missing:
        raise InputError(path, f"lacks arrays {missing}")
    return out
