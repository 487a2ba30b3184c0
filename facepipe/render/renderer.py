"""The OpenCL renderer: visibility buffer, shading, self-shadow map, analytic Jacobian.

One ``Renderer`` owns an OpenCL context and queue (``facepipe.device.create_context``),
the compiled programs (built once per context, source and options, cached at module level;
pyopencl's on-disk binary cache makes later processes start fast) and the
model's constant buffers (triangles, UVs, textures, shape modes). Per call the host computes
the per-vertex state in NumPy (``geometry.vertex_data``: 0.26 ms for 1.6k vertices) and the
tile lists of both raster passes (``geometry.bin_triangles``, ~0.3 ms each), prepared before
either pass is enqueued; the triangle edge functions, the Jacobian's per-vertex derivative
table (kernels/deriv.cl; ``geometry.vertex_derivatives`` is its NumPy twin) and everything per
pixel run in the kernels of ``kernels/*.cl``, and a Jacobian of geometric columns alone sums
its Gram matrix inside the Jacobian kernel (no J written). The Jacobian's lists of used
pixels and vertices are built on the device (kernels/compact.cl, the same lists as NumPy's
flatnonzero), so with a mask a Jacobian waits for the device once, at its final read-back.
Uploads do not block: their events (pyopencl's NannyEvent, which waits when it is dropped,
so a discarded event made every upload blocking) are held until the next blocking download,
which every public method ends with. On PoCL's CPU device the host and the kernels hardly
overlap: a kernel's two pinned worker threads take both cores (the main thread is
descheduled meanwhile, so in a profile an enqueue seems to cost the kernel's time), and
host NumPy time adds directly to a render (see facepipe/bench/render.py for the budget).
PoCL 3's CPU driver splits a kernel of fewer than a few hundred work-groups into one
contiguous range per thread, so a launch wider than the work (idle work-groups at the end)
leaves one thread most of it: launches are sized to the work or map their ids across groups.
"""

from __future__ import annotations

import hashlib

import numpy as np

from facepipe import KERNEL_DIR
from facepipe.errors import InputError
from facepipe.render import constants
from facepipe.render import geometry as geo
from facepipe.render.camera import Camera, Params
from facepipe.render.model import RenderModel
from facepipe.render.results import DepthIds, NormalEquations, RenderResult

__all__ = ["Renderer", "DepthIds", "NormalEquations", "RenderResult", "depth_and_ids", "build_program"]

ROWBLOCK = 128               # rows per panel of the device Jacobian (see kernels/jacobian.cl)
# programs: (kernel files in dependency order, build options). The per-pixel kernels keep IEEE
# semantics (the rasterizer relies on INFINITY) and are vectorized by hand (raster: a work-item
# per 8-pixel tile row as long8/float8; shade and jacobian: 8 pixels per work-item, the
# Jacobian's geometric columns as float16 over parameters), because PoCL's loop vectorizer
# gives up on float3 values and on loops of runtime length (and PoCL calls vload/vstore/select
# out of line: the kernels use typed vector pointers and ?:). Shading and the Jacobian share
# common.cl's shading functions and are built with the same options, so the Jacobian's
# residual column is the rendered image minus the target bit for bit; the reduction allows
# reassociation (-cl-fast-relaxed-math), which lets PoCL vectorize the Gram loop (~15x faster).
# The offsets into the light and shadow constant blocks come from constants.kernel_defines().
PROGRAMS = {
    "render": (("common.cl", "raster.cl", "shade.cl", "image.cl"),
               ["-cl-mad-enable", f"-DTILE={geo.TILE}"] + constants.kernel_defines()),
    "shade": (("common.cl", "shade.cl"), ["-cl-mad-enable"] + constants.kernel_defines()),   # + -DCHANNELS=C
    "jacobian": (("common.cl", "jacobian.cl"),
                 ["-cl-mad-enable", f"-DROWBLOCK={ROWBLOCK}"] + constants.kernel_defines()),  # + -DCHANNELS
    "reduce": (("reduce.cl",), ["-cl-fast-relaxed-math", f"-DROWBLOCK={ROWBLOCK}"]),
    "deriv": (("deriv.cl",), ["-cl-mad-enable"]),
    "compact": (("compact.cl",), []),
}
LOCAL = 128                  # work-group size of the 1-D per-pixel kernels (PoCL: 1 is ~2x slower)
LOCAL_JACOBIAN = 64          # the Jacobian kernel's (PoCL, 256^2 fit: min kernel time 10-15 % below 128's)
GRAM_PANELS = 16             # panels per partial Gram sum
FUSED_CHUNK = 128            # 8-pixel blocks per partial sum of the fused Gram (kernels/reduce.cl rowsum)
COMPACT_CHUNK = 256          # pixels / vertices per work-item of the device lists (kernels/compact.cl)
_PROGRAMS: dict = {}


def kernel_source(files) -> str:
    """The kernel files concatenated in order."""
    return "\n".join((KERNEL_DIR / name).read_text() for name in files)


def build_program(ctx, name: str, extra: tuple = ()):
    """Program ``name`` of ``PROGRAMS`` (plus build options ``extra``) for ``ctx``, built once
    per (context, source, options)."""
    import pyopencl as cl

    files, options = PROGRAMS[name]
    options = options + list(extra)
    src = kernel_source(files)
    key = (ctx.int_ptr, hashlib.sha1(src.encode()).hexdigest(), tuple(options))
    if key not in _PROGRAMS:
        _PROGRAMS[key] = cl.Program(ctx, src).build(options=["-cl-std=CL1.2"] + options)
    return _PROGRAMS[key]


def _pad(n: int) -> int:
    """n rounded up to a multiple of LOCAL (kernels bound-check their index)."""
    return -(-n // LOCAL) * LOCAL


class Renderer:
    """OpenCL renderer of a ``RenderModel`` seen by a ``Camera``.

    ``Renderer()`` with no model still serves ``depth_and_ids`` (scanner simulation) and the
    image kernels (``pyramid``, ``blur``, ``bands``). ``shadow_size`` is the edge of the
    square self-shadow map (texels); 0 disables self-shadowing.
    """

    def __init__(self, model: RenderModel | None = None, camera: Camera | None = None,
                 device: str | None = None, shadow_size: int = 256):
        import pyopencl as cl

        from facepipe.device import create_context

        self.cl = cl
        self.ctx, self.device, self.device_info = create_context(device)
        self.queue = cl.CommandQueue(self.ctx)
        kernels = {"render": ("edge_setup", "rasterize", "interpolate", "texture_lookup", "blur5", "pyr_down", "bands"),
                   "reduce": ("gram", "rowsum"), "deriv": ("vertex_deriv",),
                   "compact": ("count_pixels", "count_flags", "scan_counts", "compact_pixels", "compact_vertices")}
        self._k = {k: getattr(build_program(self.ctx, prog), k) for prog, ks in kernels.items() for k in ks}
        if model is not None:
            for prog in ("shade", "jacobian"):
                self._k[prog] = getattr(build_program(self.ctx, prog, (f"-DCHANNELS={model.channels}",)), prog)
        self._pool: dict = {}
        self._pending: list = []     # events of enqueued uploads (see _upload)
        self.model, self.camera, self.shadow_size = model, camera, shadow_size
        self._texture_key = None
        self._target_ref = None      # the read-only target array last uploaded (jacobian)
        self._forward_key = None     # (geometry + light + camera key, VertexData) of the device's visibility state
        self._shaded_key = None      # key of the shaded image/lit buffers (the forward key + texture)
        if model is not None:
            if camera is None:
                raise InputError(None, "a Renderer with a model needs a camera", "Renderer")
            self.topology = geo.Topology(model.triangles, model.mean.shape[0])
            self._upload("tris", model.triangles.astype(np.int32))
            self._upload("uv", model.uv.astype(np.float32))
            modes = model.texture_modes if model.n_texture else np.zeros((1,) + model.texture_mean.shape)
            self._upload("tex_modes", modes.astype(np.float32))
            # for the device derivative table (kernels/deriv.cl): shape modes, vertex -> faces
            nv = model.mean.shape[0]
            self._upload("shape_modes", model.shape_modes.astype(np.float32) if model.n_shape
                         else np.zeros((1, nv, 3), np.float32))
            corner = np.asarray(model.triangles, np.int64).ravel()
            order = np.argsort(corner, kind="stable")
            self._upload("vf_face", (order // 3).astype(np.int32))
            vf_start = np.zeros(nv + 1, np.int32)
            np.cumsum(np.bincount(corner, minlength=nv), out=vf_start[1:])
            self._upload("vf_start", vf_start)

    # ---- device buffers -------------------------------------------------------------------
    def _buf(self, name: str, nbytes: int):
        """A pooled device buffer of at least ``nbytes`` (reallocated when too small)."""
        buf = self._pool.get(name)
        if buf is None or buf.size < nbytes:
            buf = self.cl.Buffer(self.ctx, self.cl.mem_flags.READ_WRITE, max(int(nbytes), 4))
            self._pool[name] = buf
        return buf

    def _upload(self, name: str, array: np.ndarray):
        """Copy ``array`` into the pooled buffer ``name`` without waiting (the in-order queue
        runs it before any later command; its event, which keeps the host array alive, is held
        until the next blocking download, which every public method ends with)."""
        a = np.ascontiguousarray(array)
        buf = self._buf(name, a.nbytes)
        if a.nbytes:
            self._pending.append(self.cl.enqueue_copy(self.queue, buf, a, is_blocking=False))
        return buf

    def _download(self, name: str, shape, dtype):
        """Read the pooled buffer ``name`` back (blocking: everything enqueued before is done)."""
        out = np.empty(shape, dtype=dtype)
        if out.nbytes:
            self.cl.enqueue_copy(self.queue, out, self._pool[name])
        self._pending.clear()
        return out

    def _download_later(self, name: str, shape, dtype):
        """Enqueue a read of the pooled buffer ``name`` without waiting: (array, event); the
        array is valid after ``event.wait()`` (or after a later blocking ``_download``)."""
        out = np.empty(shape, dtype=dtype)
        ev = self.cl.enqueue_copy(self.queue, out, self._pool[name], is_blocking=False)
        self._pending.append(ev)
        return out, ev

    def _list_pixels(self, mask: np.ndarray | None, n: int, vertices: bool):
        """List on the device (kernels/compact.cl) the face pixels (tri >= 0) of ``mask`` (H,W)
        bool (None: all) in raster order into buffer pix and their count into npix, and (if
        ``vertices``) the vertices of their triangles into drows, vrow (vertex -> row) and the
        count nrows: the same lists as NumPy's flatnonzero, without waiting for the device."""
        m8 = np.ones(n, np.uint8) if mask is None else np.ascontiguousarray(mask).reshape(-1).view(np.uint8)
        nv = self.model.mean.shape[0]
        ch = COMPACT_CHUNK
        npc, nvc = -(-n // ch), -(-nv // ch)
        mbuf, counts = self._upload("cmask", m8), self._buf("ccounts", 4 * max(npc, nvc))
        vflag = self._buf("vflag", 4 * nv)
        if vertices:
            self._pending.append(self.cl.enqueue_fill_buffer(self.queue, vflag, np.int32(0), 0, 4 * nv))
        tri = self._pool["main_tri"]
        self._k["count_pixels"](self.queue, (npc,), None, mbuf, tri, np.int32(n), np.int32(ch), counts)
        self._k["scan_counts"](self.queue, (1,), None, counts, np.int32(npc), self._buf("npix", 4))
        self._k["compact_pixels"](self.queue, (npc,), None, mbuf, tri, np.int32(n), np.int32(ch), counts,
                                  self._buf("pix", 4 * n), self._pool["tris"], vflag)
        if vertices:
            self._k["count_flags"](self.queue, (nvc,), None, vflag, np.int32(nv), np.int32(ch), counts)
            self._k["scan_counts"](self.queue, (1,), None, counts, np.int32(nvc), self._buf("nrows", 4))
            self._k["compact_vertices"](self.queue, (nvc,), None, vflag, np.int32(nv), np.int32(ch), counts,
                                        self._buf("drows", 4 * nv), self._buf("vrow", 4 * nv))

    # ---- rasterization ---------------------------------------------------------------------
    def _raster(self, prefix: str, q, z, triangles, tris_buf, camera: Camera, keep=None, want_bary=True):
        """Rasterize projected vertices into device buffers ``prefix``_depth and (if
        ``want_bary``) ``prefix``_tri/_bary (only the triangles in ``keep`` (M,) bool, when given)."""
        self._raster_run(self._raster_prepare(prefix, q, z, triangles, tris_buf, camera, keep, want_bary))

    def _raster_prepare(self, prefix: str, q, z, triangles, tris_buf, camera: Camera, keep=None, want_bary=True):
        """The host part of ``_raster`` (tile lists) and its uploads; returns what ``_raster_run``
        enqueues. Uploads are blocking and, in the in-order queue, wait for every kernel
        enqueued before them: preparing both raster passes before enqueueing either keeps a
        render to one wait for the device (on a loaded machine each wait costs a time slice)."""
        w, h = camera.width, camera.height
        valid = geo.vertex_valid(q, z, camera)
        qfix = geo.snap(q)
        start, tile_tris, (tx, ty) = geo.bin_triangles(qfix, valid, triangles, w, h, keep)
        ntri = triangles.shape[0]
        edges = self._buf(prefix + "_edges", 72 * ntri)
        setup = ((_pad(ntri),), (LOCAL,), self._upload(prefix + "_qfix", qfix), tris_buf, np.int32(ntri), edges)
        args = [edges, self._upload(prefix + "_q", q.astype(np.float32)),
                self._upload(prefix + "_z", z.astype(np.float32)), tris_buf,
                self._upload(prefix + "_start", start), self._upload(prefix + "_list", tile_tris)]
        nb = w * h if want_bary else 1
        outs = [self._buf(prefix + "_tri", 4 * nb), self._buf(prefix + "_depth", 4 * w * h),
                self._buf(prefix + "_bary", 12 * nb)]
        n = tx * ty * geo.TILE                         # one work-item per tile row
        raster = ((_pad(n),), (LOCAL,), *args, np.int32(w), np.int32(h), np.int32(tx), np.int32(tx * ty),
                  np.int32(camera.is_weak), np.int32(want_bary), *outs)
        return setup, raster

    def _raster_run(self, prepared):
        setup, raster = prepared
        self._k["edge_setup"](self.queue, *setup)
        self._k["rasterize"](self.queue, *raster)

    def depth_and_ids(self, vertices: np.ndarray, triangles: np.ndarray, camera: Camera) -> DepthIds:
        """Visibility buffer of camera-frame ``vertices`` (N,3) mm and ``triangles`` (M,3).

        Triangles with a vertex at z <= 1e-3 mm (pinhole) or beyond +-16384 px are dropped
        (no clipping). Works on a Renderer without a model.
        """
        v = np.asarray(vertices, dtype=np.float64)
        t = np.asarray(triangles)
        if v.ndim != 2 or v.shape[1] != 3:
            raise InputError(None, f"vertices must be (N,3), got {v.shape}", "depth_and_ids")
        if t.ndim != 2 or t.shape[1] != 3 or (t.size and (t.min() < 0 or t.max() >= v.shape[0])):
            raise InputError(None, f"triangles must be (M,3) indices into {v.shape[0]} vertices",
                             "depth_and_ids")
        q, z = geo.project(v, camera)
        tbuf = self._upload("dz_tris", t.astype(np.int32))
        self._raster("dz", q, z, t, tbuf, camera)
        h, w = camera.height, camera.width
        return DepthIds(self._download("dz_depth", (h, w), np.float32),
                        self._download("dz_tri", (h, w), np.int32),
                        self._download("dz_bary", (h, w, 3), np.float32))

    # ---- rendering ---------------------------------------------------------------------------
    def _check_params(self, params: Params):
        if self.model is None:
            raise InputError(None, "this Renderer has no model", "render")
        if params.shape.size > self.model.n_shape or params.texture.size > self.model.n_texture:
            raise InputError(None, f"params have {params.shape.size} shape / {params.texture.size} texture "
                             f"coefficients, the model {self.model.n_shape} / {self.model.n_texture}", "Params")

    def _texture(self, params: Params):
        """Upload mean + modes . coefficients when the coefficients changed."""
        key = params.texture.tobytes()
        if key != self._texture_key:
            m = self.model
            tex = m.texture_mean + np.tensordot(params.texture.astype(np.float32),
                                                m.texture_modes[:params.texture.size], axes=1)
            self._upload("tex", tex.astype(np.float32))
            self._texture_key = key

    def _forward_state(self, params: Params) -> tuple[tuple, geo.VertexData | None]:
        """(key, VertexData or None): the key of the device's visibility state for ``params``
        (pose, light and shape values, the camera, the shadow map's size, the model) and the
        cached per-vertex data when the buffers already hold that state (the last ``render``
        or ``jacobian`` had the same key), else None."""
        c = self.camera
        key = (id(self.model), params.pose.tobytes(), params.light.tobytes(), params.shape.tobytes(),
               (c.width, c.height, c.fx, c.fy, c.cx, c.cy, c.model), self.shadow_size)
        cached = self._forward_key
        return key, (cached[1] if cached is not None and cached[0] == key else None)

    def _forward(self, params: Params, vd: geo.VertexData, shade: bool = True, key: tuple | None = None):
        """Raster, shadow map and (if ``shade``) shading into device buffers (main_tri,
        main_bary, image, lit) and the constant blocks (pooled buffers lp, dlp, sm; see
        ``constants``). ``key`` (``_forward_state``): the state is remembered, so a second
        render or Jacobian with the same pose, light and shape (the fit's support choice,
        then its first step) skips the per-vertex work and both raster passes."""
        m, cam = self.model, vd.camera
        self._texture(params)
        self._forward_key = self._shaded_key = None
        self._upload("Y", vd.Y.astype(np.float32))
        self._upload("nrm", vd.normals.astype(np.float32))
        passes = [self._raster_prepare("main", vd.q, vd.z, m.triangles, self._pool["tris"], cam)]
        lp, dlp = constants.light_constants(params.light, m.channels)
        S = self.shadow_size
        if S:
            L = constants.light_vector(lp)
            M, offset, lcam = geo.shadow_frame(L, vd.Y, S)
            ql, zl = geo.project(vd.Y @ M.T + offset, lcam)
            passes.append(self._raster_prepare("shadow", ql, zl, m.triangles, self._pool["tris"], lcam,
                                               geo.facing(vd.Y, m.triangles, L), want_bary=False))
            sm = constants.shadow_constants(M, offset, lcam)
        else:
            self._buf("shadow_depth", 4)
            sm = constants.shadow_constants()
        self._upload("lp", lp)
        self._upload("dlp", dlp)
        self._upload("sm", sm)
        for prepared in passes:                         # all uploads done: no wait between the passes
            self._raster_run(prepared)
        if shade:
            self._shade(cam)
        if key is not None:
            self._forward_key = (key, vd)
            self._shaded_key = (key, self._texture_key) if shade else None

    def _shade(self, cam: Camera):
        """The shade kernel on the device's visibility state into the image and lit buffers."""
        m, S = self.model, self.shadow_size
        npx = cam.width * cam.height
        th, tw, C = m.texture_mean.shape
        self._k["shade"](self.queue, (_pad(-(-npx // 8)),), (LOCAL,), np.int32(npx), self._pool["main_tri"],
                         self._pool["main_bary"], self._pool["tris"], self._pool["Y"], self._pool["nrm"],
                         self._pool["uv"], self._pool["tex"], np.int32(tw), np.int32(th),
                         self._pool["lp"], np.int32(cam.is_weak), self._pool["shadow_depth"], np.int32(S),
                         self._pool["sm"], np.int32(S > 0), self._buf("image", 4 * npx * C), self._buf("lit", 4 * npx))

    def _shade_cached(self, params: Params, key: tuple):
        """Shade from the cached visibility state (``key`` is current) unless the image and
        lit buffers already hold this state with this texture."""
        self._texture(params)
        if self._shaded_key != (key, self._texture_key):
            self._shade(self._forward_key[1].camera)
            self._shaded_key = (key, self._texture_key)

    def render(self, params: Params) -> RenderResult:
        """Render the model with ``params`` (see ``facepipe.render.camera`` for conventions)."""
        self._check_params(params)
        key, vd = self._forward_state(params)
        if vd is None:
            vd = geo.vertex_data(self.model, self.topology, params, self.camera)
            self._forward(params, vd, key=key)
        else:
            self._shade_cached(params, key)
        h, w, C = self.camera.height, self.camera.width, self.model.channels
        tri = self._download("main_tri", (h, w), np.int32)
        return RenderResult(self._download("image", (h, w, C), np.float32), tri >= 0, tri,
                            self._download("main_depth", (h, w), np.float32),
                            self._download("lit", (h, w), np.int32))

    def jacobian(self, params: Params, target: np.ndarray | None = None, mask: np.ndarray | None = None,
                 full: bool = False, columns=None) -> NormalEquations:
        """Gauss-Newton normal equations of r = I_model(params) - target over face pixels.

        ``target`` (H,W,C) (None: zeros; a read-only array passed again is not uploaded again),
        ``mask`` (H,W) bool restricts the pixels (it is intersected with the rendered face).
        Columns follow ``Params.to_vector`` order.
        J^T J and J^T r are reduced on the device; the full Jacobian (H,W,C,P) and the
        residual r (H,W,C) are read back only with ``full=True`` (zero outside the used pixels;
        r is ``render(params).image - target`` there, bit for bit).
        ``columns`` (indices in ``Params.to_vector`` order, None: all): when none of them is a
        shape (texture, light) column, the shape (texture, light) columns are not computed (no
        shape derivative table, no texture-mode lookups, fewer stores, a smaller Gram
        reduction) and are 0 in the result; pose columns are computed when a pose or shape
        column is asked (a light or texture step computes no geometric column and no derivative
        table; issue 11: each step of the fit computes only its kinds of column).
        """
        self._check_params(params)
        m, cam = self.model, self.camera
        h, w, C = cam.height, cam.width, m.channels
        key, vd = self._forward_state(params)
        if vd is None:
            vd = geo.vertex_data(m, self.topology, params, cam)
            self._forward(params, vd, shade=False, key=key)
        else:
            self._texture(params)
        if mask is not None:
            mask = np.asarray(mask, dtype=bool)
            if mask.shape != (h, w):
                raise InputError(None, f"mask must be {(h, w)}, got {mask.shape}", "jacobian")
        if target is None:
            target = np.zeros((h, w, C), np.float32)
        target = np.asarray(target, dtype=np.float32)
        if target.shape != (h, w, C):
            raise InputError(None, f"target must be {(h, w, C)}, got {target.shape}", "jacobian")
        K, Lm = params.shape.size, params.texture.size
        ncol = 14 + K + Lm
        Kd, Ld, geometric, light = K, Lm, True, True    # shape / texture / pose / light columns the kernel computes
        if columns is not None:
            cs = np.asarray(columns, np.int64)
            Kd = K if ((cs >= 14) & (cs < 14 + K)).any() else 0
            Ld = Lm if (cs >= 14 + K).any() else 0
            geometric = bool((cs < 7).any() or Kd)
            light = bool(((cs >= 7) & (cs < 14)).any())
        # computed column -> full column (kernels/jacobian.cl: pose, light, shape, texture, each when computed)
        phys = np.concatenate([np.arange(7) if geometric else np.zeros(0, np.int64),
                               np.arange(7, 14) if light else np.zeros(0, np.int64),
                               14 + np.arange(Kd), 14 + K + np.arange(Ld)]).astype(np.int64)
        nc = phys.size + 1                              # + residual column
        # the used pixels (face pixels of the mask) and their triangles' vertices are listed on
        # the device (kernels/compact.cl), so the host does not wait for the raster passes here:
        # the kernels are launched for the mask's pixels (an upper bound; the fit's support is
        # nearly all face) and read the counts. Without a mask the count is read back (one wait):
        # the whole image would be a poor bound (PoCL's CPU threads each take a contiguous range
        # of work-groups, so idle groups at the end leave one thread most of the work)
        self._list_pixels(mask, h * w, geometric)
        nmax = int(np.count_nonzero(mask)) if mask is not None else int(self._download("npix", (1,), np.int32)[0])
        nblk = -(-nmax // 8)                            # 8-pixel blocks (kernels/jacobian.cl), at most
        nrows = nblk * 8 * C                            # device rows, those past the used pixels 0
        npanels = max(1, -(-nrows // ROWBLOCK))
        if geometric:
            # derivative table of the vertices of the used pixels' triangles only (rows and
            # vrow: vertex -> table row, listed on the device)
            self._derivative_table(params, vd, None, Kd)
        else:
            self._buf("vrow", 4)                         # not read by the kernel (G = 0)
            self._buf("deriv", 4)
        # a read-only target passed again (the fit's per-level images) stays on the device (issue 11)
        if not (target is self._target_ref and not target.flags.writeable):
            self._upload("target", target)
            self._target_ref = target if not target.flags.writeable else None
        # geometric columns alone with a free slot in the derivative rows (the fit's pose and
        # identity steps): the Gram matrix summed in the Jacobian kernel, no J (kernels/jacobian.cl)
        G = 7 + Kd
        fused = geometric and not light and Ld == 0 and not full and (G == 7 or 8 < G <= 15)
        width = 8 if G <= 8 else 16                     # derivative row width; residual in its last slot
        jbuf = self._buf("J", 4 if fused else 4 * npanels * ROWBLOCK * nc)
        pbuf = self._buf("P", 4 * width * width * nblk if fused else 4)
        th, tw, _ = m.texture_mean.shape
        if nmax:
            self._k["jacobian"](self.queue, (_pad(nblk),), (LOCAL_JACOBIAN,), self._pool["pix"], self._pool["npix"], np.int32(w),
                                self._pool["main_tri"], self._pool["main_bary"], self._pool["shadow_depth"],
                                np.int32(self.shadow_size), self._pool["sm"], np.int32(self.shadow_size > 0),
                                self._pool["tris"],
                                self._pool["main_q"], self._pool["Y"], self._pool["nrm"], self._pool["uv"],
                                self._pool["vrow"], self._pool["deriv"], np.int32(7 + Kd if geometric else 0), self._pool["tex"], self._pool["tex_modes"],
                                np.int32(Ld), np.int32(tw), np.int32(th), self._pool["lp"],
                                self._pool["dlp"], np.int32(cam.is_weak), np.int32(7 if light else 0),
                                self._pool["target"], jbuf, np.int32(nc), np.int32(fused), pbuf)
        if fused:
            nchunks = max(1, -(-nblk // FUSED_CHUNK))
            w8 = width * width // 8
            self._k["rowsum"](self.queue, (nchunks, w8), None, pbuf, self._pool["npix"], np.int32(w8),
                              np.int32(FUSED_CHUNK), self._buf("partial", 4 * width * width * nchunks))
            tri, done = self._download_later("main_tri", (h, w), np.int32)
            sums = self._download("partial", (nchunks, width, width), np.float32).astype(np.float64).sum(axis=0)
            keep = np.r_[0:G, width - 1]                # the computed columns, then the residual
            g = sums[np.ix_(keep, keep)]
        else:
            nchunks = -(-npanels // GRAM_PANELS)
            npairs = nc * (nc + 1) // 2
            self._k["gram"](self.queue, (nchunks,), (1,), jbuf, np.int32(nc), self._pool["npix"], np.int32(C),
                            np.int32(GRAM_PANELS), self._buf("partial", 4 * nchunks * npairs))
            tri, done = self._download_later("main_tri", (h, w), np.int32)
            partial = self._download("partial", (nchunks, npairs), np.float32)
            g = np.zeros((nc, nc))
            g[np.triu_indices(nc)] = partial.astype(np.float64).sum(axis=0)
            g = g + np.triu(g, 1).T
        done.wait()
        sel = tri >= 0
        if mask is not None:
            sel &= mask
        pix = np.flatnonzero(sel)
        npix = pix.size
        full_idx = np.append(phys, ncol)
        gram = np.zeros((ncol + 1, ncol + 1))
        gram[np.ix_(full_idx, full_idx)] = g
        J = residual = None
        if full:
            nblk = -(-npix // 8)
            nrows = nblk * 8 * C
            npanels = max(1, -(-nrows // ROWBLOCK))
            panels = self._download("J", (npanels, nc, ROWBLOCK), np.float32)
            block = panels.transpose(0, 2, 1).reshape(npanels * ROWBLOCK, nc)[:nrows]
            Jc = block.reshape(nblk, C, 8, nc).transpose(0, 2, 1, 3).reshape(nblk * 8, C, nc)[:npix]
            Jp = np.zeros((npix, C, ncol + 1), np.float32)
            Jp[:, :, full_idx] = Jc
            Jr = np.zeros((h * w, C, ncol + 1), np.float32)
            Jr[pix] = Jp
            J, residual = Jr[..., :ncol].reshape(h, w, C, ncol), Jr[..., ncol].reshape(h, w, C)
        return NormalEquations(gram[:ncol, :ncol], gram[:ncol, ncol], J, float(gram[ncol, ncol]), npix * C, sel,
                               residual)

    def _derivative_table(self, params: Params, vd: geo.VertexData, rows: np.ndarray | None, k: int):
        """The Jacobian's per-vertex derivative table (len(rows), 8, GP) of the vertices ``rows``
        for the pose and the first ``k`` shape modes into the device buffer ``deriv``, computed
        on the device (kernels/deriv.cl; ``geometry.vertex_derivatives`` is its NumPy twin, in
        float64: the tables agree to float32 rounding, tests/test_render_jacobian.py).
        ``rows`` None: the vertices listed on the device by ``_list_pixels`` (buffers drows,
        vrow and the count nrows; the launch covers all vertices)."""
        G = 7 + k
        GP = 8 if G <= 8 else -(-G // 16) * 16
        R, dR = geo.euler(params.pose[:3])
        RF = R @ geo.F_AXES
        dRF = dR @ geo.F_AXES                                           # (3,3,3): d RF / d r_j
        cam = vd.camera
        pc = np.concatenate([RF.ravel(), dRF.ravel(), [cam.fx, cam.fy]]).astype(np.float32)
        if rows is None:
            n = self.model.mean.shape[0]
        else:
            n = rows.size
            self._upload("drows", rows.astype(np.int32))
            self._upload("nrows", np.array([n], np.int32))
        self._k["vertex_deriv"](self.queue, (_pad(n),), (LOCAL,), self._pool["drows"],
                                self._pool["nrows"], self._upload("X", vd.X.astype(np.float32)), self._pool["Y"],
                                self._pool["nrm"], self._upload("nlen", vd.normal_len.astype(np.float32)),
                                self._pool["shape_modes"], np.int32(vd.X.shape[0]), self._pool["tris"],
                                self._pool["vf_start"], self._pool["vf_face"], self._upload("dpc", pc),
                                np.int32(k), np.int32(GP), np.int32(cam.is_weak), self._buf("deriv", 4 * n * 8 * GP))

    def derivative_table(self, params: Params, rows: np.ndarray | None = None, k: int | None = None) -> np.ndarray:
        """The device derivative table (R,8,GP) float32 of ``rows`` (default all vertices) for the
        pose and the first ``k`` (default all of ``params``) shape modes, read back (for tests;
        ``geometry.vertex_derivatives`` is the NumPy twin)."""
        self._check_params(params)
        key, vd = self._forward_state(params)
        if vd is None:
            vd = geo.vertex_data(self.model, self.topology, params, self.camera)
            self._forward(params, vd, shade=False, key=key)
        rows = np.arange(self.model.mean.shape[0]) if rows is None else np.asarray(rows)
        k = params.shape.size if k is None else k
        G = 7 + k
        self._derivative_table(params, vd, rows, k)
        return self._download("deriv", (rows.size, 8, 8 if G <= 8 else -(-G // 16) * 16), np.float32)

    # ---- image kernels ---------------------------------------------------------------------
    def _image_in(self, image):
        im = np.asarray(image, dtype=np.float32)
        if im.ndim == 2:
            im = im[:, :, None]
        if im.ndim != 3:
            raise InputError(None, f"image must be (H,W) or (H,W,C), got {im.shape}", "image")
        return np.ascontiguousarray(im)

    def blur(self, image: np.ndarray) -> np.ndarray:
        """5x5 binomial blur (sigma 1 px, clamp to edge) of (H,W[,C]) -> (H,W,C) float32."""
        im = self._image_in(image)
        h, w, C = im.shape
        self._upload("img_in", im)
        self._k["blur5"](self.queue, (w, h), None, self._pool["img_in"], np.int32(w), np.int32(h), np.int32(C),
                         self._buf("img_out", im.nbytes))
        return self._download("img_out", (h, w, C), np.float32)

    def pyramid(self, image: np.ndarray, levels: int) -> list[np.ndarray]:
        """Gaussian pyramid: [image, down(image), ...] (``levels`` images, each (H_l,W_l,C))."""
        out = [self._image_in(image)]
        for _ in range(levels - 1):
            im = out[-1]
            h, w, C = im.shape
            oh, ow = max(1, h // 2), max(1, w // 2)
            self._upload("img_in", im)
            self._k["pyr_down"](self.queue, (ow, oh), None, self._pool["img_in"], np.int32(w), np.int32(h),
                                np.int32(C), self._buf("img_out", 4 * oh * ow * C), np.int32(ow), np.int32(oh))
            out.append(self._download("img_out", (oh, ow, C), np.float32))
        return out

    def bands(self, image: np.ndarray) -> np.ndarray:
        """Colour bands (H,W,7) = I, R, G, B, H, S, V of an RGB (H,W,3) image in [0,1]
        (a one-channel image is taken as grey)."""
        im = self._image_in(image)
        if im.shape[2] == 1:
            im = np.repeat(im, 3, axis=2)
        if im.shape[2] != 3:
            raise InputError(None, f"bands need 1 or 3 channels, got {im.shape[2]}", "image")
        h, w, _ = im.shape
        self._upload("img_in", np.ascontiguousarray(im))
        self._k["bands"](self.queue, (h * w,), None, self._pool["img_in"], self._buf("img_out", 28 * h * w))
        return self._download("img_out", (h, w, 7), np.float32)

    def interpolate(self, tri_id: np.ndarray, bary: np.ndarray, triangles: np.ndarray,
                    attr: np.ndarray) -> np.ndarray:
        """Per-vertex attributes (N,D) through a visibility buffer -> (H,W,D) (0 where empty)."""
        tri_id = np.ascontiguousarray(tri_id, dtype=np.int32)
        attr = np.asarray(attr, dtype=np.float32).reshape(np.asarray(attr).shape[0], -1)
        h, w = tri_id.shape
        d = attr.shape[1]
        self._k["interpolate"](self.queue, (h * w,), None, self._upload("ip_tri", tri_id),
                               self._upload("ip_bary", np.asarray(bary, np.float32)),
                               self._upload("ip_tris", np.asarray(triangles, np.int32)),
                               self._upload("ip_attr", attr), np.int32(d), self._buf("ip_out", 4 * h * w * d))
        return self._download("ip_out", (h, w, d), np.float32)

    def texture_lookup(self, s: np.ndarray, texture: np.ndarray):
        """Bilinear lookup at coordinates s (...,2) of texture (Ht,Wt,C): value (...,C) and
        gradient (...,C,2) = (dT/du, dT/dv)."""
        s = np.asarray(s, dtype=np.float32)
        tex = self._image_in(texture)
        th, tw, C = tex.shape
        n = s.size // 2
        self._k["texture_lookup"](self.queue, (max(1, -(-n // 8)),), None, np.int32(n),
                                  self._upload("tl_s", s.reshape(n, 2)),
                                  self._upload("tl_tex", tex), np.int32(tw), np.int32(th), np.int32(C),
                                  self._buf("tl_val", 4 * n * C), self._buf("tl_grad", 8 * n * C))
        lead = s.shape[:-1]
        return (self._download("tl_val", lead + (C,), np.float32),
                self._download("tl_grad", lead + (C, 2), np.float32))


_DEFAULT: Renderer | None = None


def depth_and_ids(vertices: np.ndarray, triangles: np.ndarray, camera: Camera) -> DepthIds:
    """``Renderer.depth_and_ids`` on a module-level default Renderer (created on first use,
    on the device chosen by ``$FACEPIPE_DEVICE``)."""
    global _DEFAULT
    if _DEFAULT is None:
        _DEFAULT = Renderer()
    return _DEFAULT.depth_and_ids(vertices, triangles, camera)
