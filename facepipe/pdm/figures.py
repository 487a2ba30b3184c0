"""Figures of the PDM and the models (paper Figs. 2–4), rendered with the project's renderer.

Every function writes one PNG. Renders use :class:`facepipe.render.Renderer` on the model's
:func:`~facepipe.pdm.model.to_render_model` (frontal pinhole camera, the default light).
"""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np

from facepipe.atomic import write_bytes
from facepipe.geom.triangles import face_normals
from facepipe.pdm.model import FaceModel, to_render_model
from facepipe.render import Camera, Params, RenderModel, Renderer

BACKGROUND = np.array([1.0, 1.0, 1.0])


def _png(fig) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=90, bbox_inches="tight")
    return buf.getvalue()


def _renderer(rm: RenderModel, size: int) -> tuple[Renderer, Camera]:
    cam = Camera.pinhole_fov(size, size, 24.0)
    return Renderer(rm, cam), cam


def _render(r: Renderer, cam: Camera, n_shape: int, coeffs: np.ndarray, distance: float) -> np.ndarray:
    p = Params.default(cam, n_shape=n_shape, n_texture=0, distance_mm=distance)
    p.shape[:] = coeffs
    res = r.render(p)
    img = np.asarray(res.image, np.float64)
    mask = np.asarray(res.mask, bool)
    return np.where(mask[..., None], img, BACKGROUND)


def expression_modes_figure(path: Path, model: FaceModel, identity_sd: np.ndarray | None = None,
                            n_modes: int = 3, sds=(-2.0, 0.0, 2.0), size: int = 200, title: str = "") -> None:
    """Rows: the ``n_modes`` strongest expression modes; columns: ``sds`` standard deviations
    (paper Fig. 3). ``identity_sd`` (K_id,): the identity, in identity standard deviations
    (None: the mean identity; Fig. 4 passes another person)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ki, ke = model.identity.n_modes, min(n_modes, model.expression.n_modes)
    rm = to_render_model(model, ki, ke, 0)
    r, cam = _renderer(rm, size)
    distance = _distance(rm)
    base = np.zeros(ki + ke)
    if identity_sd is not None:
        base[:min(ki, len(identity_sd))] = identity_sd[:ki]
    fig, axes = plt.subplots(max(ke, 1), len(sds), figsize=(2.2 * len(sds), 2.2 * max(ke, 1)), squeeze=False)
    for i in range(ke):
        for j, sd in enumerate(sds):
            c = base.copy()
            c[ki + i] = sd
            axes[i, j].imshow(np.clip(_render(r, cam, ki + ke, c, distance), 0, 1))
            axes[i, j].set_axis_off()
            axes[i, j].set_title(f"mode {i + 1}, {sd:+.0f} sd", fontsize=8)
    if ke == 0:
        for ax in axes[0]:
            ax.set_axis_off()
        axes[0, len(sds) // 2].text(0.5, 0.5, "no expression modes\n(no expression scans)", ha="center", va="center")
    if title:
        fig.suptitle(title, fontsize=9)
    write_bytes(path, _png(fig))
    plt.close(fig)


def _distance(rm: RenderModel) -> float:
    """Camera distance (mm) so the face fills ~80 % of a 24° field of view."""
    span = float(np.ptp(rm.mean[:, :2], axis=0).max())
    return float(rm.mean[:, 2].mean() + span / (0.8 * 2 * np.tan(np.radians(12.0))))


def variance_figure(path: Path, curves: dict[str, np.ndarray], paper_point: tuple[int, float] | None = (3, 0.84)) -> None:
    """Cumulative variance fraction per model (curves: name -> (K,) fractions)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 3.2))
    for name, c in curves.items():
        ax.plot(np.arange(1, len(c) + 1), 100 * np.asarray(c), marker=".", label=name)
    if paper_point:
        ax.plot([paper_point[0]], [100 * paper_point[1]], "k*", ms=10, label="paper: expression, 3 modes")
    ax.set_xlabel("modes")
    ax.set_ylabel("cumulative variance (%)")
    ax.set_ylim(0, 101)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    write_bytes(path, _png(fig))
    plt.close(fig)


def iterations_figure(path: Path, changes: list[float], extra: dict[str, list[float]] | None = None) -> None:
    """The PDM's mean vertex change per iteration (and any other per-iteration curves, mm)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 3.2))
    ax.semilogy(np.arange(1, len(changes) + 1), changes, "o-", label="mean vertex change")
    for name, v in (extra or {}).items():
        ax.semilogy(np.arange(len(v)), v, ".-", label=name)
    ax.set_xlabel("iteration")
    ax.set_ylabel("mm")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8)
    write_bytes(path, _png(fig))
    plt.close(fig)


def shapes_figure(path: Path, shapes: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]], faces: np.ndarray,
                  label: str = "mm", vmax: float | None = None, size: int = 200) -> None:
    """Registered shapes coloured per vertex (paper Fig. 2): shapes = name -> (vertices (N,3)
    in any frame, frontalised here by their own PCA-free rigid fit to the first, value (N,) to colour)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib import cm

    from facepipe.render import depth_and_ids

    names = list(shapes)
    cols = min(len(names), 5)
    rows = (len(names) + cols - 1) // cols
    fig, axes = plt.subplots(rows, cols, figsize=(2.3 * cols, 2.5 * rows), squeeze=False)
    vals = np.concatenate([np.asarray(v[1])[np.isfinite(v[1])] for v in shapes.values()])
    vmax = vmax or (float(np.percentile(vals, 98)) if len(vals) else 1.0)
    for ax in axes.ravel():
        ax.set_axis_off()
    for k, name in enumerate(names):
        X, value, R = shapes[name]
        Y = (X - X.mean(0)) @ R.T
        Y = Y * np.array([1.0, -1.0, -1.0]) + np.array([0.0, 0.0, 900.0])
        f = size * 900.0 / (1.25 * np.ptp(Y[:, :2], axis=0).max())
        hit = depth_and_ids(Y, np.asarray(faces, np.int32), Camera(size, size, f, f, size / 2, size / 2))
        img = np.ones((size, size, 3))
        m = hit.tri_id >= 0
        t = np.asarray(faces)[hit.tri_id[m]]
        v = np.einsum("pk,pk->p", hit.bary[m], np.nan_to_num(np.asarray(value, float))[t])
        n = face_normals(Y, t)
        shade = 0.35 + 0.65 * np.abs(n[:, 2])
        img[m] = cm.viridis(np.clip(v / vmax, 0, 1))[:, :3] * shade[:, None]
        ax = axes.ravel()[k]
        ax.imshow(img)
        ax.set_title(name, fontsize=8)
    sm = cm.ScalarMappable(cmap="viridis")
    sm.set_clim(0, vmax)
    fig.colorbar(sm, ax=axes.ravel().tolist(), shrink=0.6, label=label)
    write_bytes(path, _png(fig))
    plt.close(fig)
