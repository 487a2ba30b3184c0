"""Benchmarks of the OpenCL renderer (``benchmarks(quick)`` as ``facepipe.bench`` expects).

Meshes: the paper-resolution ICT face (narrow face decimated to 3,000 triangles, 1,646
vertices) and the full ICT face region (18,461 triangles, the "20k" variants). Camera:
pinhole, 20 deg field of view, face at 600 mm (it fills ~60 % of the image). Parameters:
the paper's 22 (7 pose + 7 light + 8 shape), RGB. Every time is the median of repeats
measured in this one run, ratios side by side.

What bounds the speed (2-core PoCL CPU device, 256², paper mesh, a quiet machine; this VM's
timings vary by up to 2x with load from outside it). PoCL's two pinned worker threads take
both cores while a kernel runs, so host NumPy work and kernels do not overlap and a render
costs their sum, ~4.1-4.9 ms:
  kernels ~2.1 ms: camera raster 0.8 (long8/float8 per 8-pixel tile row; ~0.15 fixed, the
    rest scales with the ~8.7k tile-list entries x 8 rows), shadow raster (depth only,
    light-facing triangles) 0.37, shade 0.9 (float8; dropping exp2/log2 made no measurable
    difference, the per-lane gathers of vertex data dominate: gathering the 27 corner values
    before interpolating, instead of next to their use, made it ~15 % slower), edge setup
    2 x 0.03;
  host ~1.3 ms: vertex_data 0.26, tile binning 0.29 + 0.18, light-facing test 0.08, shadow
    frame 0.1, projections and snapping 0.1;
  transfers and launches ~0.6 ms (about 12 small blocking uploads, 4 blocking downloads of
    1.5 MB in all, 5 kernel launches; the light and shadow constant blocks go to pooled
    buffers, ~4 us per blocking upload where creating a buffer cost 0.4 us, but no new
    device buffers per call).
The NumPy reference render takes ~80-95 ms, so render_speedup_vs_numpy_256 is ~17-19x.
The analytic J^T J, J^T r (~9 ms; 3 alternating full runs, medians: 8.9 ms, FD 254 ms, 28x)
costs, with a queue.finish() after each stage: jacobian kernel ~3.6-3.9 ms (8 pixels per
work-item; per-pixel set-up, light, texture and residual columns ~1.2 ms, the geometric
columns ~2.4 ms: 24 float16 multiply-adds over 16 parameters per pixel and channel, then 45
scalar stores into J's panels), the Gram reduction 0.8-1.0 ms (4x4 column blocks), the raster
passes with their host binning 2.6-2.8 ms (as in a render), the host derivative table
(vertex_derivatives, ~0.8-0.9 ms: NumPy on the ~1.1k of 1.6k vertices that the face
pixels' triangles use, x 15 parameters, the normal derivatives in float32 from the modes'
edge vectors, O(K M) per call; + 0.2 ms to find them) and ~1 ms of
transfers (target 0.8 MB and derivative table 0.8 MB up, triangle ids 0.26 MB down); J itself
never leaves the device. The central-difference Jacobian is 44 renders, so
jacobian_speedup_vs_fd falls as rendering gets faster. On the 18k-triangle face (9.6k
vertices) the Jacobian is ~23-25 ms on a quiet machine (FD ~485 ms, ~20x): the raster passes
7-8 ms, the kernel 5.4 ms, the derivative table of the used vertices ~5.7 ms (NumPy on
MB-sized arrays; normal derivatives 2 ms), vertex_data 1.4 ms, Gram 1.3 ms. Built for all
9.6k vertices the table took 9.5 ms and, no longer cache-resident, doubled the kernel's time.
With all 40 identity modes (``*_20k_40modes``, 54 columns) the first Jacobian no longer
builds the O(K^2 N) quadratic-form constant of the normal sums (367 MB, 4 s quiet, 16-20 s on
this VM under load; now the modes' edge table, 18 MB, 0.3-0.8 s), and the normal derivatives
cost ~40 ms per call instead of ~120 ms (loaded VM). Profiled there, the ~300 ms are the
host derivative table (vertex_derivatives ~125 ms, the normal derivatives 40-75 ms of it),
the jacobian kernel 56 ms (3 chunks of 16 parameters), the Gram reduction 14 ms (55 columns),
and transfers (the derivative table is 10 MB).
The host derivative-table times above predate 0944a34: the table is now built on the device
(kernels/deriv.cl; profiled at 256² on the paper mesh, 0.18 ms for the pose columns and 2.1 ms
with 8 shape modes, against ~0.9 and ~5 ms in NumPy), and for steps with geometric columns only
(pose, pose + up to 8 shape modes) the Gram sum is fused into the jacobian kernel (no J panels;
the rowsum reduction 0.04 ms instead of the 0.95 ms Gram kernel).
"""

from __future__ import annotations

import time

import numpy as np

from facepipe.fit import gauss_newton_step
from facepipe.render import Camera, Params, Renderer, face_model_from_ict
from facepipe.render import reference as ref
from facepipe.render.fd import default_steps, fd_jacobian


def _median_ms(fn, repeats: int) -> float:
    fn()                                            # warm-up (buffer allocation)
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return 1e3 * float(np.median(times))


def _params(camera: Camera) -> Params:
    p = Params.default(camera, 8, 0)
    p.pose[:3] = [0.1, 0.3, 0.05]
    p.light[:] = [0.6, 0.25, 0.3, 0.7, 0.2, 10.0, 0.1]
    p.shape[:] = 0.5 * np.sin(np.arange(8) + 1)
    return p


def _suite(model, size: int, suffix: str, repeats: int, full: bool) -> list[dict]:
    cam = Camera.pinhole_fov(size, size, 20.0)
    r = Renderer(model, cam)
    p = _params(cam)
    target = r.render(p.from_vector(p.to_vector() + 0.01)).image
    face = r.render(p).mask
    ctx = {"device": r.device_info.name, "image": f"{size}x{size}", "triangles": int(model.triangles.shape[0]),
           "vertices": int(model.mean.shape[0]), "face_pixels": int(face.sum()), "params": 22,
           "channels": model.channels, "repeats": repeats}
    rec = lambda name, value, unit="ms", better="lower": {  # noqa: E731
        "name": name + suffix, "value": float(value), "unit": unit, "better": better, "context": ctx}
    out = [rec(f"render_ms_{size}", _median_ms(lambda: r.render(p), repeats))]
    if not full:
        return out
    jac = _median_ms(lambda: r.jacobian(p, target), repeats)
    steps = default_steps(p, cam, scale=100.0)
    fd = _median_ms(lambda: fd_jacobian(r.render, p, steps), max(1, repeats // 5))
    numpy_ms = _median_ms(lambda: ref.render(model, r.topology, p, cam), max(1, repeats // 5))
    gn = _median_ms(lambda: gauss_newton_step(r, p, target), repeats)
    out += [rec(f"jacobian_ms_{size}", jac), rec(f"fd_jacobian_ms_{size}", fd),
            rec(f"jacobian_speedup_vs_fd_{size}", fd / jac, "x", "higher"),
            rec(f"numpy_render_ms_{size}", numpy_ms),
            rec(f"render_speedup_vs_numpy_{size}", numpy_ms / out[0]["value"], "x", "higher"),
            rec(f"gn_step_ms_{size}", gn)]
    return out


def _depth_ids(repeats: int) -> dict:
    """Scanner-style range image: the whole ICT head (22,288 triangles) at 640x480."""
    from facepipe.geom.frames import model_to_opencv
    from facepipe.io.ict import load_ict
    from facepipe.render.model import ICT_LITE

    ict = load_ict(ICT_LITE)
    V = model_to_opencv(ict.neutral) + [0.0, 0.0, 500.0]
    cam = Camera.pinhole_fov(640, 480, 40.0)
    r = Renderer()
    ms = _median_ms(lambda: r.depth_and_ids(V, ict.faces, cam), repeats)
    ctx = {"device": r.device_info.name, "image": "640x480", "triangles": int(ict.faces.shape[0]),
           "repeats": repeats}
    return {"name": "depth_and_ids_ms_640x480", "value": ms, "unit": "ms", "better": "lower", "context": ctx}


def _many_modes(model, repeats: int) -> list[dict]:
    """The analytic JᵀJ, Jᵀr at 256² with all 40 identity modes of the 18k-triangle face: the
    first call (which builds the modes' edge table, ``geometry.Topology.mode_edges``) and
    the following ones."""
    cam = Camera.pinhole_fov(256, 256, 20.0)
    r = Renderer(model, cam)
    p = Params.default(cam, model.n_shape, 0)
    p.pose[:3] = [0.1, 0.3, 0.05]
    p.light[:] = [0.6, 0.25, 0.3, 0.7, 0.2, 10.0, 0.1]
    p.shape[:] = 0.5 * np.sin(np.arange(model.n_shape) + 1)
    target = r.render(p.from_vector(p.to_vector() + 0.01)).image
    t = time.perf_counter()
    r.jacobian(p, target)
    first = 1e3 * (time.perf_counter() - t)
    ctx = {"device": r.device_info.name, "image": "256x256", "triangles": int(model.triangles.shape[0]),
           "vertices": int(model.mean.shape[0]), "params": 14 + model.n_shape, "repeats": repeats}
    rec = lambda name, value: {"name": name, "value": float(value), "unit": "ms", "better": "lower",  # noqa: E731
                               "context": ctx}
    return [rec("jacobian_first_ms_256_20k_40modes", first),
            rec("jacobian_ms_256_20k_40modes", _median_ms(lambda: r.jacobian(p, target), repeats))]


def benchmarks(quick: bool = False) -> list[dict]:
    """Paper mesh at 256² (render, analytic JᵀJ/Jᵀr, FD Jacobian, NumPy render, GN step) and
    512² (render); the scanner's 640x480 visibility buffer of the 22k-triangle head; with
    ``quick=False`` also the 18k-triangle face (``*_20k``) at 256² and 512², and its Jacobian
    with 40 shape modes (``*_20k_40modes``)."""
    repeats = 5 if quick else 15
    paper = face_model_from_ict(n_shape=8, max_triangles=3000)
    records = _suite(paper, 256, "", repeats, True) + _suite(paper, 512, "", repeats, False)
    records.append(_depth_ids(repeats))
    if not quick:
        big = face_model_from_ict(n_shape=8, region="face")
        records += _suite(big, 256, "_20k", repeats, True) + _suite(big, 512, "_20k", repeats, False)
        records += _many_modes(face_model_from_ict(n_shape=40, region="face"), max(3, repeats // 3))
    return records
