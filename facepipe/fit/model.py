"""The model a fit works with (paper §3.2-3.3): a ``RenderModel`` plus its 68 landmarks as a
linear model and the prior variances of its coefficients.

``FitModel.render.shape_modes`` holds the identity modes first, then the expression modes
(paper: ``x = x̄_ID + Φb``, 8 shape parameters in all); both kinds are scaled so that their
coefficients have the prior variances ``shape_var`` (1 for the ICT-derived model). The
landmarks are their own linear model (``landmarks_mean`` (68,3) mm, ``landmarks_modes``
(K,68,3) mm per unit coefficient, the same coefficients as the mesh), so a landmark may
lie outside the rendered region. The jaw landmarks 0-16 follow iBUG's convention, the
face's visible outline, by landmark marching (``facepipe.fit.contour``: ``contour`` holds
their candidate lines, built once from the mean mesh).

``load_fit_model(path)`` picks the builder from the arrays in the file: the ICT-FaceKit
layout (``data/ict-face/ict_face_lite.npz``, with the ``synth_albedo`` texture when given)
or the trained model of ``facepipe.pdm`` (through ``facepipe.pdm.model.to_render_model``);
a file of neither layout is an ``InputError``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from facepipe.errors import InputError
from facepipe.render import RenderModel, face_model_from_ict

ICT_KEYS = ("neutral", "identity_modes", "expression_deltas", "triangles", "uv", "triangles_uv",
            "landmarks68", "narrow_face")
CM_TO_MM = 10.0


@dataclass
class FitModel:
    """render: the RenderModel (K shape modes = n_identity identity + the rest expression,
    L texture modes); landmarks_mean (68,3) mm and landmarks_modes (K,68,3) mm; shape_var
    (K,) and texture_var (L,) prior variances of the coefficients; source: what built it."""

    render: RenderModel
    landmarks_mean: np.ndarray
    landmarks_modes: np.ndarray
    n_identity: int
    shape_var: np.ndarray
    texture_var: np.ndarray
    source: str = ""
    contour: object = None        # facepipe.fit.contour.JawContour (None: built from the mesh)

    def __post_init__(self):
        K, L = self.render.n_shape, self.render.n_texture
        self.landmarks_mean = np.asarray(self.landmarks_mean, np.float64)
        self.landmarks_modes = np.asarray(self.landmarks_modes, np.float64).reshape(K, -1, 3)
        self.shape_var = np.asarray(self.shape_var, np.float64).reshape(-1)
        self.texture_var = np.asarray(self.texture_var, np.float64).reshape(-1)
        checks = [(self.landmarks_mean.shape == (68, 3), "landmarks_mean must be (68,3)"),
                  (self.landmarks_modes.shape == (K, 68, 3), f"landmarks_modes must be ({K},68,3)"),
                  (0 <= self.n_identity <= K, f"n_identity must lie in [0, {K}]"),
                  (self.shape_var.shape == (K,) and (self.shape_var > 0).all(), f"shape_var must be ({K},) > 0"),
                  (self.texture_var.shape == (L,) and (self.texture_var > 0).all(), f"texture_var must be ({L},) > 0")]
        for ok, what in checks:
            if not ok:
                raise InputError(self.source or None, what, "FitModel")
        if self.contour is None:
            from facepipe.fit.contour import build_contour

            self.contour = build_contour(self.render.mean, self.render.shape_modes, self.landmarks_mean,
                                         self.landmarks_modes)

    @property
    def n_expression(self) -> int:
        return self.render.n_shape - self.n_identity

    def landmarks3d(self, shape: np.ndarray) -> np.ndarray:
        """The 68 landmarks (68,3) mm (model frame) for shape coefficients (k <= K,)."""
        c = np.asarray(shape, np.float64)
        return self.landmarks_mean + np.tensordot(c, self.landmarks_modes[:c.size], axes=1)

    def grey(self) -> "FitModel":
        """The same model with a one-channel texture (I = (R+G+B)/3), for the I band."""
        m = self.render
        if m.channels == 1:
            return self
        if getattr(self, "_grey", None) is None:           # one grey model (and so one Renderer) per model
            rm = RenderModel(m.mean, m.shape_modes, m.triangles, m.uv, m.texture_mean.mean(axis=2, keepdims=True),
                             m.texture_modes.mean(axis=3, keepdims=True))
            self._grey = FitModel(rm, self.landmarks_mean, self.landmarks_modes, self.n_identity, self.shape_var,
                                  self.texture_var, self.source + " (grey)", self.contour)
        return self._grey


def _expression_basis(deltas: np.ndarray, n: int):
    """The first ``n`` principal directions of the expression deltas (E,N,3) mm, scaled by
    their standard deviation over the E expressions (so coefficients have unit variance):
    (n,N,3) float64."""
    if n == 0:
        return np.zeros((0,) + deltas.shape[1:])
    D = deltas.reshape(deltas.shape[0], -1).astype(np.float64)
    _, s, vt = np.linalg.svd(D, full_matrices=False)
    return (s[:n, None] / np.sqrt(D.shape[0]) * vt[:n]).reshape((n,) + deltas.shape[1:])


def fit_model_from_ict(path, texture: tuple[np.ndarray, np.ndarray] | None = None, n_identity: int = 8,
                       n_expression: int = 0, n_texture: int | None = None,
                       max_triangles: int | None = None) -> FitModel:
    """The ICT-FaceKit face (``face_model_from_ict``, narrow region) as a FitModel.

    ``texture`` = (mean (Ht,Wt,3), modes (L,Ht,Wt,3)) (the ``synth_albedo`` output; None:
    the procedural albedo without modes); ``n_texture`` keeps the first modes (None: all).
    Identity modes are ICT's (coefficients ~ N(0,1)); ``n_expression`` expression modes are
    the principal directions of ICT's 53 expression shapes (unit variance over them).
    """
    path = Path(path)
    d = _load_npz(path, ICT_KEYS)
    if texture is not None and n_texture is not None:
        texture = (texture[0], texture[1][:n_texture])
    rm = face_model_from_ict(path, n_shape=n_identity, max_triangles=max_triangles, texture=texture)
    neutral = d["neutral"].astype(np.float64) * CM_TO_MM
    from scipy.spatial import cKDTree

    dist, old = cKDTree(neutral).query(rm.mean)
    if dist.max() > 1e-6:
        raise InputError(path, "render mesh vertices do not map back onto the ICT neutral", "neutral")
    lm = d["landmarks68"].astype(np.int64)
    if lm.shape != (68,) or lm.min() < 0 or lm.max() >= neutral.shape[0]:
        raise InputError(path, "needs 68 landmark vertex indices", "landmarks68")
    ident = d["identity_modes"][:n_identity].astype(np.float64) * CM_TO_MM
    expr = _expression_basis(d["expression_deltas"].astype(np.float32) * CM_TO_MM, n_expression)
    modes = np.concatenate([ident, expr], axis=0)
    shape_modes = np.concatenate([rm.shape_modes, expr[:, old]], axis=0)
    rm = RenderModel(rm.mean, shape_modes, rm.triangles, rm.uv, rm.texture_mean, rm.texture_modes)
    return FitModel(rm, neutral[lm], modes[:, lm], n_identity, np.ones(n_identity + n_expression),
                    np.ones(rm.n_texture), f"ICT-FaceKit {path.name}: {n_identity} identity + "
                    f"{n_expression} expression modes, {rm.n_texture} texture modes, {rm.triangles.shape[0]} triangles")


def _load_npz(path: Path, keys) -> dict:
    if not path.is_file():
        raise InputError(path, "model file not found")
    try:
        d = np.load(path, allow_pickle=False)
        files = set(d.files)
    except Exception as e:  # zipfile/ValueError text names the problem
        raise InputError(path, f"not a readable .npz model ({e})") from e
    missing = [k for k in keys if k not in files]
    if missing:
        raise InputError(path, f"not a model of a known layout: the ICT-FaceKit layout needs arrays {missing}")
    return d


def read_texture(path) -> tuple[np.ndarray, np.ndarray]:
    """(texture_mean (Ht,Wt,3), texture_modes (L,Ht,Wt,3)) float32 from an albedo ``.npz``."""
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "texture file not found")
    try:
        d = np.load(path, allow_pickle=False)
        mean, modes = d["texture_mean"].astype(np.float32), d["texture_modes"].astype(np.float32)
    except KeyError as e:
        raise InputError(path, f"texture file lacks {e}") from None
    except Exception as e:
        raise InputError(path, f"not a readable texture .npz ({e})") from e
    if mean.ndim != 3 or modes.shape[1:] != mean.shape:
        raise InputError(path, f"texture_mean {mean.shape} and texture_modes {modes.shape} do not match")
    return mean, modes


def fit_model_from_trained(path, n_identity: int | None = None, n_expression: int | None = None,
                           n_texture: int | None = None) -> FitModel:
    """The trained model (``facepipe.pdm``: ``build/model/model.npz`` or its statismo HDF5) as a
    FitModel, through the pdm package's converter ``to_render_model`` (modes scaled to unit
    variance); its 68 landmarks are its ``landmarks68`` vertices, moving with the same modes."""
    from facepipe.pdm.model import to_render_model
    from facepipe.pdm.modelfile import load_model

    m = load_model(path)
    rm = to_render_model(m, n_identity, n_expression, n_texture)
    lm = np.asarray(m.landmarks68, np.int64)
    if lm.shape != (68,) or lm.min() < 0 or lm.max() >= rm.mean.shape[0]:
        raise InputError(path, "the model needs 68 landmark vertex indices", "landmarks68")
    ki = m.identity.n_modes if n_identity is None else min(n_identity, m.identity.n_modes)
    return FitModel(rm, rm.mean[lm], rm.shape_modes[:, lm], ki, np.ones(rm.n_shape), np.ones(rm.n_texture),
                    f"trained model {Path(path).name}: {ki} identity + {rm.n_shape - ki} expression modes, "
                    f"{rm.n_texture} texture modes, {rm.triangles.shape[0]} triangles")


def _is_ict(path: Path) -> bool:
    if path.suffix != ".npz" or not path.is_file():
        return False
    try:
        with np.load(path, allow_pickle=False) as d:
            return all(k in d.files for k in ICT_KEYS)
    except Exception:
        return False


def load_fit_model(path, texture_path=None, n_identity: int = 8, n_expression: int = 0,
                   n_texture: int | None = None, max_triangles: int | None = None) -> FitModel:
    """A FitModel from a model file, the builder chosen by its layout: the ICT-FaceKit arrays
    (with the texture of ``texture_path``, e.g. ``synth_albedo``'s), else the trained model of
    ``facepipe.pdm`` (its own texture PCA; ``texture_path`` and ``max_triangles`` unused)."""
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "model file not found")
    if _is_ict(path):
        texture = read_texture(texture_path) if texture_path else None
        return fit_model_from_ict(path, texture, n_identity, n_expression, n_texture, max_triangles)
    try:
        return fit_model_from_trained(path, n_identity, n_expression, n_texture)
    except InputError as e:
        raise InputError(path, f"not a model of a known layout (neither the ICT-FaceKit arrays {list(ICT_KEYS)} "
                               f"nor a trained facepipe model: {e})") from None
