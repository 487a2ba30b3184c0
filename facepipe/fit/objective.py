"""The fit's objective (paper §3.3): ``r = I_model(p) - I_sample`` in the chosen bands over a
support ``S``, a 2D landmark term and Mahalanobis priors, with its Gauss-Newton normal
equations from the renderer's analytic Jacobian (or central differences through the same
renderer, ``jacobian="numeric"``).

Cost (dimensionless)::

    E(p) = w_photo / (sigma_I^2 |S| B) * sum_{S,bands} r^2          (r = I_model - I_sample)
         + w_lm / (sigma_lm^2 n) * sum_{landmarks} |proj(X_k(p)) - x_k|^2   (working px)
         + w_guard / sigma_lm^2 * sum_{landmarks} max(0, |proj(X_k(p)) - x_k| - g sigma_lm)^2
         + w_prior * (sum_k c_k^2 / var_k + sum_l t_l^2 / var_l)

**Landmark guard.** The landmark term is a mean, weighed like one observation against the
photometric term's ``w_photo`` (1000), so within the given points' annotation noise the image
decides; but on a real photo the model explains the image only in part (hair, background,
light the model lacks, a trained model from few scans) and the photometric term alone can
pull the face into a wrong minimum (a head turned 40 degrees the wrong way) that leaves the
given points 10-20 px away. The guard adds nothing while every given point lies within
``g = Weights.guard_sigmas`` annotation sigmas of its model point and grows quadratically
beyond, with weight ``w_guard = Weights.landmark_guard`` (100 per point, not averaged).
``g`` is 0.5 (``FitConfig.landmark_guard_sigmas``): on real photos the photometric term's
pull is model mismatch (hair, glasses, beards, light, a texture model from few scans), not
information, and every given point it moved by more than about half its annotation noise
made the other points worse (3 photos, 5 given points, NME of the other 63: g = 3 -> 2 -> 1
-> 0.5: 10.32 -> 10.03 -> 9.41 -> 8.89 %, landmark-only 9.53 %); with g = 0.5 the given
points stay within about 1 px and the photometric term decides what they leave free (the
identity, expression and the other points; on the synthetic photos, from exact landmarks,
it lowered the pose error too, 0.96 -> 0.63 deg). The guard holds the points against the photometric
term: the fit's landmark-only start (``Objective.use_guard`` off there) weighs them against the
priors alone (with the half-sigma guard there, 5 exact points overfit the identity and turn the
pose: test_five_landmarks_pose_fits_identity_with_its_prior).

**Noise level.** ``sigma_I`` is ``Weights.sigma_image`` (0.05), or with ``adaptive_sigma``
(the fit's schedule, ``FitConfig.adaptive_sigma``) at least the residual's robust scale over
the support when the support is chosen (median per-pixel RMS / 0.6745), held for the step: a
sample the model cannot explain (a real photo: hair, light, a face outside the model's span)
weighs less against the priors and the landmarks, one it explains to the noise (the
synthetic photos) as before. Searches that compare candidates by the photometric cost keep
the fixed value.

**Support.** ``S`` is fixed while a schedule step runs: the model's own silhouette at the
start of the step, eroded by ``support_px`` pixels of that pyramid level, and inside the
photo (crop pixels outside the original image are never used). Inside ``S`` a pixel the
model no longer covers counts with the model's background value 0 (``r = -I_sample``), so
moving or shrinking the face off the photo raises the cost instead of lowering it (a cost
over the model's current pixels alone falls to zero as the face leaves the image), and the
normaliser ``|S| B`` stays constant within a step, so costs of trial steps compare. Model
pixels outside ``S`` (the rim, where the sample's background shows through) do not count;
``S`` is re-chosen at each schedule step, so the face may grow or move by more than the
erosion over a fit.

**Outliers.** With ``trim`` a pixel whose residual (RMS over the channels) exceeds ``trim``
times the robust scale (median / 0.6745 over ``S``) leaves ``S``. An occluder the model cannot
make (a fringe of hair over the brows, a moustache, glasses, a hand) is a wide patch of
residuals many of which stay under that test, and the median it inflates: the fit then
shrinks or moves the face off it (8 synthetic images from 5 landmarks with a dark fringe
pasted over the brows: translation error 2.6 -> 39 mm, light 0.7 -> 19 deg, shape 0.46 ->
4.2 mm RMS). With ``blob_trim`` (set by the fit's schedule above its lowest pyramid level:
there, and in the start searches, the misfit of a wrong turn or shift is a wide patch by
construction and the pose's signal; from all levels on, the success from the bench's 16
random starts without landmarks fell 93.75 -> 87.5 %) every
(2 r + 1)^2 window (r = ``blob_px`` at the finest level, scaled per level) whose mean residual
over ``S`` exceeds ``blob_trim`` x the scale marks its pixels above ``blob_keep`` x the scale as
outliers too; a misfit edge's thin band (the signal the pose moves by) and scattered noise
stay (fringe: 12.4 mm, 10.5 deg, 1.5 mm; without an occluder unchanged within the run-to-run
spread).

The photometric part runs on the device (``Renderer.jacobian``: J^T J and J^T r reduced
there) when the bands are the model's own channels (RGB for a colour model, I for the grey
model); other bands (H, S, V, mixes) read the per-pixel Jacobian back and apply the chain
rule through the band formulas on the host.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.ndimage import binary_dilation, binary_erosion, maximum_filter, uniform_filter

from facepipe.fit import bands as bandlib
from facepipe.fit.contour import landmark_basis
from facepipe.render import Camera, Params, Renderer
from facepipe.render.geometry import F_AXES, euler

N_POSE, N_LIGHT = 7, 7


def typical_scales(params: Params) -> np.ndarray:
    """Per-parameter scale D (the size of a 'unit' step, in the parameters' own units) that
    makes pose, light and shape steps comparable in LM's scaled space z = x / D: rotations
    0.05 rad, tx/ty 5 mm, tz 20 mm, f 5 %, light angles 0.1 rad, intensities 0.05,
    shininess 2, balance 0.05, shape and texture coefficients 0.5 (prior sigma 1)."""
    k, l_ = params.shape.size, params.texture.size
    pose = [0.05, 0.05, 0.05, 5.0, 5.0, 20.0, 0.05 * params.pose[6]]
    light = [0.1, 0.1, 0.05, 0.05, 0.05, 2.0, 0.05]
    return np.array(pose + light + [0.5] * (k + l_))


def bounds(params: Params, channels: int) -> tuple[np.ndarray, np.ndarray]:
    """Lower and upper bounds (P,): intensities >= 0, shininess in [1, 200] (> 0: a negative
    exponent gives inf pixels), elevation within +-80 degrees, balance within +-0.5 (0 for a
    one-channel model, where it has no effect), tz > 50 mm, f > 0, coefficients within +-5 sigma."""
    P = params.to_vector().size
    lo, hi = np.full(P, -np.inf), np.full(P, np.inf)
    lo[5], lo[6] = 50.0, 1.0
    lo[8], hi[8] = -np.radians(80), np.radians(80)
    lo[9:12] = 0.0
    lo[12], hi[12] = 1.0, 200.0
    lo[13], hi[13] = (-0.5, 0.5) if channels == 3 else (0.0, 0.0)
    lo[14:], hi[14:] = -5.0, 5.0
    return lo, hi


@dataclass
class Level:
    """One pyramid level: camera (W_l x H_l, focal and centre scaled by ``scale`` = 2^-l),
    target (H,W,C) in the model's channels, target_bands (H,W,B), target_sq (H,W) float64
    sum over channels of target^2 (device path), bands_sq (H,W) (host path), valid (H,W) bool."""

    camera: Camera
    scale: float
    target: np.ndarray
    target_bands: np.ndarray
    target_sq: np.ndarray
    bands_sq: np.ndarray
    valid: np.ndarray


@dataclass
class Evaluation:
    """cost E, A = sum w J^T J (n,n) and b = sum w J^T r (n,) over the ``columns`` (n,)
    (None when only the cost was asked), parts: cost per term, used: model pixels in S."""

    cost: float
    A: np.ndarray | None
    b: np.ndarray | None
    columns: np.ndarray
    parts: dict = field(default_factory=dict)


@dataclass
class Weights:
    """Term weights and noise levels (see module docstring)."""

    photo: float = 1000.0
    sigma_image: float = 0.05
    landmarks: float = 1.0
    sigma_landmarks_px: float = 2.0
    prior: float = 1.0
    landmark_guard: float = 100.0
    guard_sigmas: float = 0.5


class Objective:
    """E(p) on one pyramid level; ``evaluate(x, columns)`` gives E and its normal equations.

    renderer: a Renderer of the fit model (its camera is switched per level); levels: list of
    Level, finest first; bands: tuple of band letters; fine_camera: the working crop's camera
    (landmarks are measured in its pixels); landmarks: (n,2) observed points in working px
    (renderer convention) and their iBUG indices (n,), or None; shape_var, texture_var:
    prior variances; jacobian: "analytic" or "numeric".
    """

    def __init__(self, renderer: Renderer, levels: list[Level], bands: tuple[str, ...], fine_camera: Camera,
                 fit_model, landmarks=None, landmark_index=None, weights: Weights | None = None,
                 jacobian: str = "analytic", support_px: int = 2, support_kind: str = "eroded",
                 trim: float = 0.0, jaw: str = "contour"):
        self.r, self.levels, self.bands, self.fine_camera = renderer, levels, bands, fine_camera
        self.fm = fit_model
        self.w = weights or Weights()
        self.jacobian_mode = jacobian
        self.support_px = support_px
        self.support_kind = support_kind
        self.trim, self.trimmed = trim, 0
        self.blob_trim, self.blob_px = 0.0, 8.0   # wide-outlier trim (choose_support; the fit's schedule)
        self.blob_keep = 1.0
        self.background = None
        self.level = len(levels) - 1
        self.support = None
        self.device_path = renderer is not None and \
            bands == (("R", "G", "B") if renderer.model.channels == 3 else ("I",))
        if jaw not in ("contour", "fixed"):
            raise ValueError(f"jaw must be contour or fixed, got {jaw!r}")
        self.jaw = jaw                   # jaw landmarks 0-16: marched to the outline, or fixed vertices
        self.lm_obs = None if landmarks is None else np.asarray(landmarks, np.float64).reshape(-1, 2)
        self.lm_idx = None if landmark_index is None else np.asarray(landmark_index, np.int64)
        self.use_photo = True
        self.use_guard = True            # the landmark guard (off in the landmark-only start)
        self.adaptive_sigma = False      # sigma_I >= the residual's robust scale (choose_support)
        self.sigma_image = self.w.sigma_image
        self.calls = {"jacobian": 0, "render": 0}
        self.last_used: np.ndarray | None = None

    # ---- levels and support -------------------------------------------------------------
    def set_level(self, level: int, params: Params):
        """Work on pyramid level ``level`` (0 = finest) and choose the support at ``params``."""
        self.level = level
        self.choose_support(params)

    def level_params(self, params: Params) -> Params:
        lev = self.levels[self.level]
        p = Params(params.pose.copy(), params.light, params.shape, params.texture)
        p.pose[6] *= lev.scale
        return p

    def choose_support(self, params: Params) -> np.ndarray:
        """S at ``params`` (see module docstring): ``support = "band"``: the silhouette dilated
        by ``support_px`` pixels of this level, with the background value b = the median
        sample colour over the band outside the silhouette; ``"eroded"``: the silhouette eroded
        by ``support_px``, b = 0. Inside the photo only."""
        lev = self.levels[self.level]
        self.r.camera = lev.camera
        out = self.r.render(self.level_params(params))
        mask, self._last_image = out.mask, out.image
        self.calls["render"] += 1
        box = np.ones((3, 3), bool)
        k = self.support_px
        if self.support_kind == "band":
            S = binary_dilation(mask, box, iterations=k) if k > 0 else mask.copy()
            ring = S & ~mask & lev.valid
            self.background = np.median(lev.target[ring], axis=0) if ring.sum() >= 8 else \
                np.zeros(lev.target.shape[2], np.float32)
        else:
            S = binary_erosion(mask, box, iterations=k) if k > 0 else mask.copy()
            self.background = np.zeros(lev.target.shape[2], np.float32)
        S &= lev.valid
        self.sigma_image = self.w.sigma_image
        if (self.trim > 0 or self.adaptive_sigma) and S.sum() > 50:
            # outliers (hair, glasses, occluders, specular spots the model lacks): pixels whose
            # residual exceeds trim x its robust scale (median |r| / 0.6745) leave the support
            img = np.where(mask[..., None], self._last_image, self.background)
            e = np.sqrt(((img[S] - lev.target[S]) ** 2).mean(axis=1))
            scale = float(np.median(e)) / 0.6745
            if self.adaptive_sigma:
                self.sigma_image = max(self.w.sigma_image, scale)
            if scale > 0 and self.trim > 0:
                keep = np.zeros_like(S)
                keep[S] = e <= self.trim * scale
                if self.blob_trim > 0:
                    # an occluder (hair over the brows, a moustache, glasses, a hand) is a wide patch of
                    # consistently large residuals, many of them under the hard test: where the mean
                    # residual over a (2 blob_px + 1)^2 window (blob_px at the finest level) exceeds
                    # blob_trim x scale, the window's pixels above the scale leave the support too; a
                    # misfit edge's thin band (the signal the fit moves by) and scattered noise do not
                    rad = max(1, int(round(self.blob_px * lev.scale)))
                    emap = np.zeros(S.shape)
                    emap[S] = e
                    win = 2 * rad + 1
                    cnt = uniform_filter(S.astype(np.float64), win)
                    mean = uniform_filter(emap, win) / np.maximum(cnt, 1e-9)
                    core = S & (cnt > 0.5) & (mean > self.blob_trim * scale)
                    if core.any():     # the window's dilation: a separable max filter (binary_dilation: ~13x slower)
                        wide = maximum_filter(core, size=win, mode="constant") & (emap > self.blob_keep * scale)
                        keep &= ~wide
                self.trimmed = int(S.sum() - keep.sum())
                S = keep
        self.support = S
        self.set_background(self.background)
        return self.support

    def set_background(self, b: np.ndarray):
        """Background colour b (C,) of the model image off the face, and the normaliser."""
        lev = self.levels[self.level]
        self.background = np.asarray(b, np.float32)
        if not self.background.any():                   # b = 0: the level's own sum of squares
            self.bg_sq = lev.target_sq
        else:
            self.bg_sq = ((lev.target.astype(np.float64) - self.background) ** 2).sum(axis=2)
        self._norm = self.w.photo / (self.sigma_image ** 2 * max(1, int(self.support.sum())) * len(self.bands))

    # ---- terms ----------------------------------------------------------------------------
    def _photo_analytic(self, p: Params, cols: np.ndarray):
        lev, S = self.levels[self.level], self.support
        self.r.camera = lev.camera
        self.calls["jacobian"] += 1
        if self.device_path:
            ne = self.r.jacobian(p, target=lev.target, mask=S, columns=cols)   # only the step's kinds of column
            self.last_used = ne.used
            rtr = ne.rtr + float(self.bg_sq[S & ~ne.used].sum())
            JtJ, Jtr = ne[0], ne[1]
            return rtr, JtJ[np.ix_(cols, cols)], Jtr[cols]
        out = self.r.render(p)
        img = np.where(out.mask[..., None], out.image, self.background)
        self.calls["render"] += 1
        ne = self.r.jacobian(p, None, mask=S, full=True)
        self.last_used = ne.used
        J = ne[2][S][:, :, cols]                                     # (n,C,k)
        rgb = img[S]
        if rgb.shape[-1] == 1:                                      # grey model, bands of grey
            J = np.repeat(J, 3, axis=1)
        res = bandlib.residual(bandlib.compute(rgb, self.bands), lev.target_bands[S], self.bands)
        D = bandlib.derivative(rgb if rgb.shape[-1] == 3 else np.repeat(rgb, 3, -1), self.bands)
        D[~ne.used[S]] = 0.0
        Jb = np.einsum("nbc,nck->nbk", D, J).reshape(-1, cols.size).astype(np.float64)
        rr = res.reshape(-1).astype(np.float64)
        return float(rr @ rr), Jb.T @ Jb, Jb.T @ rr

    def _photo_values(self, p: Params) -> np.ndarray:
        """Residual per support pixel and band (n*B,) float64 at level params ``p``."""
        lev, S = self.levels[self.level], self.support
        self.r.camera = lev.camera
        self.calls["render"] += 1
        out = self.r.render(p)
        img = np.where(out.mask[..., None], out.image, self.background)[S]
        if self.device_path:
            return (img - lev.target[S]).reshape(-1).astype(np.float64)
        return bandlib.residual(bandlib.compute(img, self.bands), lev.target_bands[S], self.bands
                                ).reshape(-1).astype(np.float64)

    def landmark_residual(self, params: Params, with_jacobian: bool = False):
        """Projected model landmarks minus observed (n,2) working px and d/dx (n,2,P). The jaw
        points (``jaw="contour"``) are marched to the outline at ``params`` (``facepipe.fit.contour``;
        the Jacobian is that of the chosen vertices)."""
        fm, cam = self.fm, self.fine_camera
        idx = self.lm_idx
        k = params.shape.size
        if self.jaw == "contour":
            Lm, Lmodes = landmark_basis(fm, params.pose, params.shape, idx, cam.is_weak)
        else:
            Lm, Lmodes = fm.landmarks_mean[idx], fm.landmarks_modes[:k, idx]
        X = Lm + np.tensordot(params.shape, Lmodes, axes=1)
        R0, dR = euler(params.pose[:3])
        R = R0 @ F_AXES
        Y = X @ R.T + params.pose[3:6]
        f = params.pose[6]
        ratio = cam.fy / cam.fx
        if cam.is_weak:
            q = np.stack([f * Y[:, 0] + cam.cx, f * ratio * Y[:, 1] + cam.cy], axis=1)
        else:
            q = np.stack([f * Y[:, 0] / Y[:, 2] + cam.cx, f * ratio * Y[:, 1] / Y[:, 2] + cam.cy], axis=1)
        res = q - self.lm_obs
        if not with_jacobian:
            return res, None
        n, P = idx.size, params.to_vector().size
        dY = np.zeros((n, 3, P))
        for j in range(3):
            dY[:, :, j] = X @ (dR[j] @ F_AXES).T
        dY[:, :, 3:6] = np.eye(3)[None]
        if k:
            dY[:, :, 14:14 + k] = np.einsum("knd,ed->nek", Lmodes, R)
        J = np.zeros((n, 2, P))
        if cam.is_weak:
            J[:, 0] = f * dY[:, 0]
            J[:, 1] = f * ratio * dY[:, 1]
            J[:, 0, 6], J[:, 1, 6] = Y[:, 0], ratio * Y[:, 1]
        else:
            z = Y[:, 2:3]
            J[:, 0] = f * (dY[:, 0] / z - Y[:, 0:1] / z ** 2 * dY[:, 2])
            J[:, 1] = f * ratio * (dY[:, 1] / z - Y[:, 1:2] / z ** 2 * dY[:, 2])
            J[:, 0, 6], J[:, 1, 6] = Y[:, 0] / Y[:, 2], ratio * Y[:, 1] / Y[:, 2]
        return res, J

    def numeric_steps(self, params: Params) -> np.ndarray:
        """Central-difference steps: 4 % of ``typical_scales`` (about 0.3 px of image motion)."""
        return 0.04 * typical_scales(params)

    # ---- the whole objective ---------------------------------------------------------------
    def evaluate(self, params: Params, columns: np.ndarray | None = None, jac: bool = True) -> Evaluation:
        """E at ``params`` and (``jac``) its normal equations over ``columns`` (default all)."""
        x = params.to_vector()
        P = x.size
        cols = np.arange(P) if columns is None else np.asarray(columns, np.int64)
        A = np.zeros((cols.size, cols.size)) if jac else None
        b = np.zeros(cols.size) if jac else None
        parts = {}
        if self.use_photo:
            lev = self.levels[self.level]
            pl = self.level_params(params)
            colscale = np.ones(cols.size)
            colscale[cols == 6] = lev.scale                  # d/df_fine = scale * d/df_level
            if jac and self.jacobian_mode == "analytic":
                rtr, JtJ, Jtr = self._photo_analytic(pl, cols)
                JtJ, Jtr = JtJ * np.outer(colscale, colscale), Jtr * colscale
            elif jac:
                r0 = self._photo_values(pl)
                rtr = float(r0 @ r0)
                h = self.numeric_steps(params)
                J = np.empty((r0.size, cols.size))
                for a, i in enumerate(cols):
                    xp, xm = x.copy(), x.copy()
                    xp[i] += h[i]
                    xm[i] -= h[i]
                    rp = self._photo_values(self.level_params(params.from_vector(xp)))
                    rm = self._photo_values(self.level_params(params.from_vector(xm)))
                    d = rp - rm
                    if "H" in self.bands and not self.device_path:
                        d = np.mod(d + 0.5, 1.0) - 0.5           # hue differences wrap too
                    J[:, a] = d / (2 * h[i])
                JtJ, Jtr = J.T @ J, J.T @ r0
            else:                                            # cost only: one render
                r0 = self._photo_values(pl)
                rtr = float(r0 @ r0)
            parts["photo"] = self._norm * rtr
            if jac:
                A += self._norm * JtJ
                b += self._norm * Jtr
        if self.lm_obs is not None and self.w.landmarks > 0:
            wl = self.w.landmarks / (self.w.sigma_landmarks_px ** 2 * len(self.lm_idx))
            numeric = jac and self.jacobian_mode == "numeric"
            res, J = self.landmark_residual(params, with_jacobian=jac and not numeric)
            if numeric:
                h = self.numeric_steps(params)
                J = np.empty(res.shape + (P,))
                for i in cols:
                    xp, xm = x.copy(), x.copy()
                    xp[i] += h[i]
                    xm[i] -= h[i]
                    J[..., i] = (self.landmark_residual(params.from_vector(xp))[0]
                                 - self.landmark_residual(params.from_vector(xm))[0]) / (2 * h[i])
            parts["landmarks"] = wl * float((res ** 2).sum())
            if jac:
                Jl = J.reshape(-1, P)[:, cols]
                A += wl * Jl.T @ Jl
                b += wl * Jl.T @ res.reshape(-1)
            if self.w.landmark_guard > 0 and self.use_guard:
                sl = self.w.sigma_landmarks_px
                dist = np.linalg.norm(res, axis=1)
                over = np.maximum(dist - self.w.guard_sigmas * sl, 0.0)        # (n,) px beyond the guard
                wg = self.w.landmark_guard / sl ** 2
                parts["landmark_guard"] = wg * float((over ** 2).sum())
                on = over > 0
                if jac and on.any():
                    u = res[on] / dist[on, None]                              # d|d|/dd, unit (m,2)
                    Jg = np.einsum("mi,mip->mp", u, J[on])[:, cols]           # d over / dx (m,k)
                    A += wg * Jg.T @ Jg
                    b += wg * Jg.T @ over[on]
        if self.w.prior > 0:
            var = np.concatenate([np.full(14, np.inf), self.fm.shape_var[:params.shape.size],
                                  self.fm.texture_var[:params.texture.size]])
            inv = self.w.prior / var
            parts["prior"] = float((inv * x ** 2).sum())
            if jac:
                A += np.diag(inv[cols])
                b += inv[cols] * x[cols]
        cost = float(sum(parts.values()))
        return Evaluation(cost, A, b, cols, parts)
