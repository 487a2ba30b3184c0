"""ICT-FaceKit "Light" model loader: the one place where centimetres become millimetres.

``data/ict-face/ict_face_lite.npz`` (made by ``tools/vendor_ict.py``) stores the model in
centimetres with float16 modes; :func:`load_ict` returns it in mm. Everything that needs the
ICT model — the simulated dataset (``facepipe.synth``), the renderer's test and benchmark
mesh (``facepipe.render.face_model_from_ict``), the prototype — reads it through here.
The npz keys ``triangles``/``triangles_uv`` are the file's; in code they are ``faces`` and
``face_uv``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from facepipe.errors import InputError

CM_TO_MM = 10.0
_REQUIRED = ("neutral", "identity_modes", "expression_deltas", "expression_names", "triangles",
             "uv", "triangles_uv", "landmarks68", "region", "narrow_face", "rigid_vertices")


@dataclass(frozen=True)
class IctModel:
    """The ICT face model in millimetres (N = 11248 vertices, M = 22288 triangles).

    neutral (N,3) float64 mm; identity_modes (K,N,3) float32 mm (already scaled by
    sqrt(eigenvalue): coefficients ~ N(0,1)); expression_deltas (53,N,3) float32 mm
    (weights in [0,1]); expression_names (53,) str; faces (M,3) int32;
    uv (T,2) float32 in [0,1] with face_uv (M,3) int32 indexing it per corner;
    landmarks68 (68,) int32 vertex indices (iBUG order); region (N,) uint8 (0 face,
    1 head and neck); narrow_face (N,) bool; rigid_vertices (R,) int32.
    """

    neutral: np.ndarray
    identity_modes: np.ndarray
    expression_deltas: np.ndarray
    expression_names: tuple[str, ...]
    faces: np.ndarray
    uv: np.ndarray
    face_uv: np.ndarray
    landmarks68: np.ndarray
    region: np.ndarray
    narrow_face: np.ndarray
    rigid_vertices: np.ndarray

    @property
    def n_vertices(self) -> int:
        return self.neutral.shape[0]

    def expression_index(self, name: str) -> int:
        """Index of an expression shape by its ARKit-style name (e.g. ``"jawOpen"``)."""
        try:
            return self.expression_names.index(name)
        except ValueError:
            raise KeyError(f"no expression shape named {name!r}") from None

    def shape(self, identity: np.ndarray | None = None, expression: np.ndarray | None = None) -> np.ndarray:
        """Vertices (N,3) float64 mm of ``neutral + Σ identity_i·mode_i + Σ expression_j·delta_j``.

        ``identity`` (≤K,) coefficients (missing trailing ones are 0), ``expression`` (53,) weights.
        """
        v = self.neutral.copy()
        if identity is not None:
            c = np.asarray(identity, np.float64)
            v += np.tensordot(c, self.identity_modes[: c.size], axes=1)
        if expression is not None:
            w = np.asarray(expression, np.float64)
            v += np.tensordot(w, self.expression_deltas[: w.size], axes=1)
        return v


def load_ict(path: str | Path) -> IctModel:
    """Load ``ict_face_lite.npz`` (centimetres, float16 modes) as an :class:`IctModel` in mm.

    The float16 modes times 10 are exact in float32 (11-bit mantissa times 10 < 24 bits),
    so converting them to float64 afterwards gives the same numbers as scaling in float64.
    """
    path = Path(path)
    try:
        data = np.load(path)
    except (OSError, ValueError) as e:
        raise InputError(path, f"cannot read ICT model: {e}") from None
    missing = [k for k in _REQUIRED if k not in data.files]
    if missing:
        raise InputError(path, f"ICT model lacks arrays {missing}")
    neutral = data["neutral"].astype(np.float64) * CM_TO_MM
    n = neutral.shape[0]
    idm = data["identity_modes"].astype(np.float32) * np.float32(CM_TO_MM)
    exd = data["expression_deltas"].astype(np.float32) * np.float32(CM_TO_MM)
    tri = data["triangles"].astype(np.int32)
    if idm.shape[1:] != (n, 3) or exd.shape[1:] != (n, 3) or tri.max() >= n:
        raise InputError(path, "ICT model arrays disagree on the vertex count")
    return IctModel(
        neutral=neutral, identity_modes=idm, expression_deltas=exd,
        expression_names=tuple(str(s) for s in data["expression_names"]),
        faces=tri, uv=data["uv"].astype(np.float32),
        face_uv=data["triangles_uv"].astype(np.int32),
        landmarks68=data["landmarks68"].astype(np.int32), region=data["region"].astype(np.uint8),
        narrow_face=data["narrow_face"].astype(bool), rigid_vertices=data["rigid_vertices"].astype(np.int32),
    )
