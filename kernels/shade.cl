/* Attribute interpolation, texture lookup and Phong shading through the visibility buffer.
 * Light block lp (constant): offsets LP_* (facepipe/render/constants.py). */

/* out (H*W, D) = sum_i bary_i attr[v_i] (0 where empty) for attr (N, D). */
__kernel void interpolate(__global const int *tri_id, __global const float *bary,
                          __global const int *tris, __global const float *attr, int dim,
                          __global float *out)
{
    int o = get_global_id(0);
    int t = tri_id[o];
    for (int d = 0; d < dim; ++d) {
        float v = 0.0f;
        if (t >= 0)
            for (int k = 0; k < 3; ++k) v += bary[3 * o + k] * attr[tris[3 * t + k] * dim + d];
        out[o * dim + d] = v;
    }
}

/* Bilinear texture value (n, C) and gradient (n, C, 2) = (dT/du, dT/dv) at coordinates
 * s (n, 2): the lookup the shading and the Jacobian use (bilinear8_grad of common.cl), one
 * work-item per 8 coordinates. */
__kernel void texture_lookup(int n, __global const float *s, __global const float *tex, int tw, int th, int C,
                             __global float *val, __global float *grad)
{
    int o0 = 8 * get_global_id(0);
    if (o0 >= n) return;
    int8 o = min(o0 + (int8)(0, 1, 2, 3, 4, 5, 6, 7), n - 1);
    Bilinear8 tb = bilinear8(G8(s, 2 * o), G8(s, 2 * o + 1), tw, th, C);
    for (int c = 0; c < C; ++c) {
        float8 du, dv, v = bilinear8_grad(tex, tb, tw, th, C, c, &du, &dv);
        for (int l = 0; l < min(8, n - o0); ++l) {
            val[(o0 + l) * C + c] = v[l];
            grad[((o0 + l) * C + c) * 2] = du[l];
            grad[((o0 + l) * C + c) * 2 + 1] = dv[l];
        }
    }
}

#ifdef CHANNELS
/* Full render: image (H*W*CHANNELS), lit (H*W: 1 lit, 0 self-shadowed, -1 empty). Y, normals:
 * (N,3) camera frame. Built per channel count (-DCHANNELS, program "shade"). One work-item
 * shades 8 consecutive pixels as float8 vectors (per-lane gathers of the vertex data, then
 * SIMD arithmetic incl. sqrt, division, exp2/log2): the per-pixel float3 version ran scalar
 * in PoCL and took 2.0 ms at 256² (this one: see facepipe/bench/render.py). The shading is
 * common.cl's (surface8, shadow_lit8, phong8, bilinear8_value, shaded8), which the
 * Jacobian's residual shares. */
__kernel void shade(int npx, __global const int *tri_id, __global const float *bary, __global const int *tris,
                    __global const float *Y, __global const float *nrm, __global const float *uv,
                    __global const float *tex, int tw, int th, __constant float *lp, int weak,
                    __global const float *smap, int ssize, __constant float *sm, int use_shadow,
                    __global float *image, __global int *lit_out)
{
    int o0 = 8 * get_global_id(0);
    if (o0 >= npx) return;
    int n = min(8, npx - o0);
    int8 o = min(o0 + (int8)(0, 1, 2, 3, 4, 5, 6, 7), npx - 1);
    int8 t = GI8(tri_id, o);
    float8 out[CHANNELS];
    int8 lit = -1;
    if (any(t >= 0)) {
        int8 ts = max(t, 0);
        int8 v[3] = {GI8(tris, 3 * ts), GI8(tris, 3 * ts + 1), GI8(tris, 3 * ts + 2)};
        Surface8 s = surface8(bary, o, v, Y, nrm, uv, weak, lp);
        int8 vis = use_shadow ? shadow_lit8(smap, ssize, sm, s.Px, s.Py, s.Pz, s.nl) : (int8)(-1);
        Phong8 f = phong8(s, lp, vis);
        Bilinear8 tb = bilinear8(s.su, s.sv, tw, th, CHANNELS);
        for (int ch = 0; ch < CHANNELS; ++ch)
            out[ch] = SELECT((float8)0.0f, shaded8(lp, ch, f.direct, bilinear8_value(tex, tb, CHANNELS, ch)), t >= 0);
        lit = SELECT((int8)-1, SELECT((int8)0, (int8)1, vis), t >= 0);
    } else {
        for (int ch = 0; ch < CHANNELS; ++ch) out[ch] = 0.0f;
    }
    for (int l = 0; l < n; ++l) {
        for (int ch = 0; ch < CHANNELS; ++ch) image[(o0 + l) * CHANNELS + ch] = out[ch][l];
        lit_out[o0 + l] = lit[l];
    }
}
#endif
