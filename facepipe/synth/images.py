"""Synthetic photographs with known parameters, for the fitting stage's tests and benchmark.

Each image renders the ICT face ``RenderModel`` (``facepipe.render.face_model_from_ict``:
narrow face, first ``n_shape`` identity modes, texture = the James albedo of
``synth_albedo`` with its per-person modes) with drawn pose, light, shape and texture
coefficients (conventions of ``facepipe.render.camera``), over background clutter
(smooth noise and random shapes), with sensor noise, written as JPEG. The ground truth
(parameters, camera, the model used, the 68 landmark projections) goes into JSON.
"""

from __future__ import annotations

import functools
from pathlib import Path

import numpy as np
from scipy import ndimage

from facepipe.render import Camera, Params, Renderer, face_model_from_ict
from facepipe.geom.frames import FLIP_YZ, render_pose_rotation
from facepipe.render.geometry import project
from facepipe.synth.albedo import load_albedo
from facepipe.synth.scans import rng_for

SENSOR_NOISE = 0.012


def items(n_images: int) -> list[str]:
    """``img00`` … ``img{n-1}``."""
    return [f"img{k:02d}" for k in range(n_images)]


@functools.lru_cache(maxsize=2)
def _renderer(model_path: str, albedo_path: str, n_shape: int, size: int, mtimes: tuple) -> Renderer:
    mean, modes = load_albedo(albedo_path)
    model = face_model_from_ict(model_path, n_shape=n_shape, texture=(mean, modes))
    return Renderer(model, Camera(size, size, 2.4 * size, 2.4 * size, size / 2, size / 2))


def draw_params(item: str, seed: int, size: int, n_shape: int, n_texture: int) -> Params:
    """Pose, light, shape (~N(0,1)) and texture (~N(0,1)) of one image."""
    rng = rng_for(seed, "image:" + item)
    pose = [rng.uniform(-0.25, 0.25), rng.uniform(-0.45, 0.45), rng.uniform(-0.1, 0.1),
            rng.uniform(-15, 15), rng.uniform(-10, 20), rng.uniform(550, 700), 2.4 * size]
    light = [rng.uniform(-0.8, 0.8), rng.uniform(-0.2, 0.7), rng.uniform(0.3, 0.5), rng.uniform(0.5, 0.8),
             rng.uniform(0.05, 0.25), rng.uniform(8, 30), rng.uniform(-0.15, 0.15)]
    return Params(pose, light, rng.standard_normal(n_shape), rng.standard_normal(n_texture))


def clutter(size: int, rng: np.random.Generator) -> np.ndarray:
    """A (size,size,3) background: smooth coloured noise with random rectangles and discs."""
    img = np.stack([ndimage.gaussian_filter(rng.standard_normal((size, size)), size / 16) for _ in range(3)], -1)
    img = 0.45 + 0.25 * img / np.abs(img).max() + rng.uniform(-0.15, 0.15, 3)
    y, x = np.mgrid[0:size, 0:size]
    for _ in range(12):
        col = rng.uniform(0, 1, 3)
        cx, cy, r = rng.uniform(0, size), rng.uniform(0, size), rng.uniform(size / 20, size / 5)
        m = ((x - cx) ** 2 + (y - cy) ** 2 < r * r) if rng.random() < 0.5 else \
            ((np.abs(x - cx) < r) & (np.abs(y - cy) < r * rng.uniform(0.3, 1.5)))
        img[m] = col
    return np.clip(img, 0, 1)


def synth_image(model_path, albedo_path, item: str, seed: int, size: int = 256,
                n_shape: int = 8) -> tuple[np.ndarray, dict[str, np.ndarray], dict]:
    """Render image ``item``: (image (size,size,3) [0,1], 68 landmarks (x,y) 0-based px, truth dict)."""
    mp, ap = Path(model_path), Path(albedo_path)
    r = _renderer(str(mp), str(ap), n_shape, size, (mp.stat().st_mtime_ns, ap.stat().st_mtime_ns))
    p = draw_params(item, seed, size, n_shape, r.model.n_texture)
    out = r.render(p)
    rng = rng_for(seed, "photo:" + item)
    img = np.where(out.mask[..., None], out.image, clutter(size, rng))
    img = np.clip(img + rng.normal(0, SENSOR_NOISE, img.shape), 0, 1)
    # landmarks: the ICT landmark vertices of this shape, projected like the renderer does
    from facepipe.synth.scans import _model_cached
    ict, _ = _model_cached(str(mp), mp.stat().st_mtime_ns)
    X = ict.shape(p.shape)[ict.landmarks68]
    R, _ = render_pose_rotation(p.pose[:3])
    Y = X @ (R @ FLIP_YZ).T + p.pose[3:6]
    cam = r.camera.with_focal(p.pose[6])
    q, z = project(Y, cam)
    ij = np.clip(np.floor(q[:, ::-1]).astype(int), 0, size - 1)
    visible = out.depth[ij[:, 0], ij[:, 1]] > z - 3.0
    pts = {str(k): q[k] - 0.5 for k in range(68)}          # pixel centre (j+0.5) -> 0-based index coords
    truth = {"item": item, "seed": seed, "pose": p.pose.tolist(), "light": p.light.tolist(),
             "shape": p.shape.tolist(), "texture": p.texture.tolist(), "param_names": p.names(),
             "camera": {"width": size, "height": size, "fx": cam.fx, "fy": cam.fy, "cx": cam.cx, "cy": cam.cy,
                        "model": cam.model},
             "model": {"builder": "facepipe.render.face_model_from_ict", "n_shape": n_shape,
                       "texture": "synth_albedo texture_mean + texture_modes"},
             "landmarks_visible": visible.tolist(), "sensor_noise": SENSOR_NOISE}
    return img, pts, truth
