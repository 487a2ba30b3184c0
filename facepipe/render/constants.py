"""The kernels' constant blocks, built by name: light (``lp``), light derivatives (``dlp``)
and the self-shadow map's frame (``sm``). No OpenCL here.

Each block is a flat float32 array passed to a kernel as ``__constant float *``. The
offsets below are the one definition of each layout: ``kernel_defines()`` hands them to
the kernel build as ``-DLP_AMBIENT=3`` etc., so ``kernels/*.cl`` index ``lp[LP_COLOUR + c]``,
``sm[SM_SCALE]`` and never a bare number.
"""

from __future__ import annotations

import numpy as np

from facepipe.render import geometry as geo
from facepipe.render.camera import Camera

# light block lp: direction towards the light (camera frame, unit, 3), the Phong
# intensities and exponent (camera.py's light parameters 2..5), the light colour (3 channels;
# (1 + b, 1, 1 - b) for RGB, (1, 0, 0) for one channel)
LIGHT = {"L": 0, "AMBIENT": 3, "DIFFUSE": 4, "SPECULAR": 5, "SHININESS": 6, "COLOUR": 7}
LIGHT_SIZE = 10
# light derivative block dlp: dL/d azimuth (3), dL/d elevation (3), d colour / d balance (3)
DLIGHT = {"AZ": 0, "EL": 3, "COLOUR": 6}
DLIGHT_SIZE = 9
# shadow block sm: camera frame -> light frame rotation M (3x3, rows), offset (3), the light
# view's weak camera (scale px/mm, cx, cy) and 1/scale (one shadow-map texel in mm)
SHADOW = {"M": 0, "OFFSET": 9, "SCALE": 12, "CX": 13, "CY": 14, "TEXEL": 15}
SHADOW_SIZE = 16


def kernel_defines() -> list[str]:
    """Build options naming every offset: -DLP_<name>, -DDLP_<name>, -DSM_<name>."""
    out = []
    for prefix, layout in (("LP", LIGHT), ("DLP", DLIGHT), ("SM", SHADOW)):
        out += [f"-D{prefix}_{name}={offset}" for name, offset in layout.items()]
    return out


def light_constants(light: np.ndarray, channels: int) -> tuple[np.ndarray, np.ndarray]:
    """(lp (LIGHT_SIZE,), dlp (DLIGHT_SIZE,)) float32 for the 7 light parameters
    (``camera.LIGHT_NAMES``) of a ``channels``-channel (1 or 3) image."""
    light = np.asarray(light, dtype=np.float64)
    L, dLa, dLe = geo.light_direction(light[0], light[1])
    b = light[6]
    if channels == 3:
        col, dcol = np.array([1 + b, 1.0, 1 - b]), np.array([1.0, 0.0, -1.0])
    else:
        col, dcol = np.array([1.0, 0.0, 0.0]), np.zeros(3)
    lp = np.zeros(LIGHT_SIZE)
    lp[LIGHT["L"]:LIGHT["L"] + 3] = L
    lp[LIGHT["AMBIENT"]], lp[LIGHT["DIFFUSE"]], lp[LIGHT["SPECULAR"]], lp[LIGHT["SHININESS"]] = light[2:6]
    lp[LIGHT["COLOUR"]:LIGHT["COLOUR"] + 3] = col
    dlp = np.zeros(DLIGHT_SIZE)
    dlp[DLIGHT["AZ"]:DLIGHT["AZ"] + 3] = dLa
    dlp[DLIGHT["EL"]:DLIGHT["EL"] + 3] = dLe
    dlp[DLIGHT["COLOUR"]:DLIGHT["COLOUR"] + 3] = dcol
    return lp.astype(np.float32), dlp.astype(np.float32)


def light_vector(lp: np.ndarray) -> np.ndarray:
    """The direction towards the light (3,) float64 of a light block."""
    return lp[LIGHT["L"]:LIGHT["L"] + 3].astype(np.float64)


def shadow_constants(M: np.ndarray | None = None, offset: np.ndarray | None = None,
                     light_camera: Camera | None = None) -> np.ndarray:
    """sm (SHADOW_SIZE,) float32 of a light view (``geometry.shadow_frame``: M (3,3),
    offset (3,), weak ``light_camera``); all zeros when called without one (no shadow map)."""
    sm = np.zeros(SHADOW_SIZE)
    if M is not None:
        sm[SHADOW["M"]:SHADOW["M"] + 9] = np.asarray(M, dtype=np.float64).ravel()
        sm[SHADOW["OFFSET"]:SHADOW["OFFSET"] + 3] = offset
        sm[SHADOW["SCALE"]], sm[SHADOW["CX"]], sm[SHADOW["CY"]] = light_camera.fx, light_camera.cx, light_camera.cy
        sm[SHADOW["TEXEL"]] = 1.0 / light_camera.fx
    return sm.astype(np.float32)
