"""Multi-channel OpenEXR output of a Jacobian (one float channel per parameter)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from facepipe.errors import InputError


def save_jacobian_exr(path: str | Path, J: np.ndarray, H: int, W: int, names: list[str]) -> None:
    """Write J as FLOAT channels (via ``facepipe.io.write_exr``): J (H*W, P), (H,W,P) or
    (H,W,C,P) (as from ``Renderer.jacobian(full=True)``); channel ``name`` per parameter, or
    ``name.R/G/B`` (or ``name.c<k>``) per image channel when C > 1."""
    from facepipe.io import write_exr

    J = np.asarray(J, dtype=np.float32)
    P = len(names)
    if J.size % (H * W * P) or J.shape[-1] != P:
        raise InputError(path, f"Jacobian of shape {J.shape} does not match {H}x{W} and {P} names", "J")
    J = J.reshape(H, W, -1, P)
    C = J.shape[2]
    suffix = ["R", "G", "B"] if C == 3 else [f"c{k}" for k in range(C)]
    channels = {(name if C == 1 else f"{name}.{suffix[c]}"): J[:, :, c, p]
                for p, name in enumerate(names) for c in range(C)}
    write_exr(path, channels)
