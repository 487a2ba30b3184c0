"""Remake ``data/ict-face/ict_face_lite.npz`` from the full ICT-FaceKit arrays.

Usage: ``python tools/vendor_ict.py /path/to/ict_face_model.npz``

The full model (11 MB) does not fit the project's data budget, so the vendored copy
keeps the first ``N_IDENTITY`` identity modes (the largest; each is already scaled by
the square root of its eigenvalue) and all 53 expression shapes, with the modes stored
as float16 (quantisation error below 0.001 cm). Everything else is copied unchanged;
units stay centimetres as in the source (``facepipe.io.ict`` converts to mm).
"""

import sys
from pathlib import Path

import numpy as np

N_IDENTITY = 40
OUT = Path(__file__).resolve().parent.parent / "data" / "ict-face" / "ict_face_lite.npz"


def main(src: str) -> None:
    full = np.load(src)
    arrays = {k: full[k] for k in full.files}
    arrays["identity_modes"] = arrays["identity_modes"][:N_IDENTITY].astype(np.float16)
    arrays["expression_deltas"] = arrays["expression_deltas"].astype(np.float16)
    np.savez_compressed(OUT, **arrays)
    print(f"wrote {OUT} ({OUT.stat().st_size / 1e6:.1f} MB)")


if __name__ == "__main__":
    main(sys.argv[1])
