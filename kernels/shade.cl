/* Attribute interpolation, texture lookup and Phong shading through the visibility buffer.
 * Light block lp (constant): [L (3), ambient, diffuse, specular, shininess, col (3)]. */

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

/* Bilinear texture value (P, C) and gradient (P, C, 2) = (dT/du, dT/dv) at coordinates s (P, 2). */
__kernel void texture_lookup(__global const float *s, __global const float *tex, int tw, int th, int C,
                             __global float *val, __global float *grad)
{
    int o = get_global_id(0);
    float v[MAXC], du[MAXC], dv[MAXC];
    tex_bilinear(tex, tw, th, C, load2(s, o), v, du, dv);
    for (int c = 0; c < C; ++c) {
        val[o * C + c] = v[c];
        grad[(o * C + c) * 2] = du[c];
        grad[(o * C + c) * 2 + 1] = dv[c];
    }
}

#ifdef CHANNELS
/* Full render: image (H*W*CHANNELS), lit (H*W: 1 lit, 0 self-shadowed, -1 empty). Y, normals:
 * (N,3) camera frame. Built per channel count (-DCHANNELS, program "shade"). One work-item
 * shades 8 consecutive pixels as float8 vectors (per-lane gathers of the vertex data, then
 * SIMD arithmetic incl. sqrt, division, exp2/log2): the per-pixel float3 version ran scalar
 * in PoCL and took 2.0 ms at 256² (this one: see facepipe/bench/render.py). Same operations
 * as the per-pixel helper tex_bilinear of common.cl (value only); shadow test shadow_lit8. */
#define LERP8(a, c) (b0 * G8(a, 3 * v0 + c) + b1 * G8(a, 3 * v1 + c) + b2 * G8(a, 3 * v2 + c))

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
        int8 v0 = GI8(tris, 3 * ts), v1 = GI8(tris, 3 * ts + 1), v2 = GI8(tris, 3 * ts + 2);
        float8 b0 = G8(bary, 3 * o), b1 = G8(bary, 3 * o + 1), b2 = G8(bary, 3 * o + 2);
        float8 Px = LERP8(Y, 0), Py = LERP8(Y, 1), Pz = LERP8(Y, 2);
        float8 nx = LERP8(nrm, 0), ny = LERP8(nrm, 1), nz = LERP8(nrm, 2);
        float8 inv_n = 1.0f / sqrt(nx * nx + ny * ny + nz * nz);
        float8 Nx = nx * inv_n, Ny = ny * inv_n, Nz = nz * inv_n;
        float8 su = b0 * G8(uv, 2 * v0) + b1 * G8(uv, 2 * v1) + b2 * G8(uv, 2 * v2);
        float8 sv = b0 * G8(uv, 2 * v0 + 1) + b1 * G8(uv, 2 * v1 + 1) + b2 * G8(uv, 2 * v2 + 1);
        float8 Vx = 0.0f, Vy = 0.0f, Vz = -1.0f;
        if (!weak) {
            float8 inv_p = 1.0f / sqrt(Px * Px + Py * Py + Pz * Pz);
            Vx = -(Px * inv_p); Vy = -(Py * inv_p); Vz = -(Pz * inv_p);
        }
        float Lx = lp[0], Ly = lp[1], Lz = lp[2];
        float8 nl = Nx * Lx + Ny * Ly + Nz * Lz;
        lit = 1;
        if (use_shadow) lit = select((int8)0, (int8)1, shadow_lit8(smap, ssize, sm, Px, Py, Pz, nl));
        Bilinear8 tb = bilinear8(su, sv, tw, th, CHANNELS);
        /* Phong: diffuse max(N.L, 0), specular (R.V)^shininess with R = 2 (N.L) N - L */
        float8 diff = max(nl, 0.0f);
        float8 rv = (2.0f * nl * Nx - Lx) * Vx + (2.0f * nl * Ny - Ly) * Vy + (2.0f * nl * Nz - Lz) * Vz;
        float8 spec = select((float8)0.0f, exp2(lp[6] * log2(rv)), nl > 0.0f & rv > 0.0f);  /* pow() ~2x slower */
        float8 direct = select((float8)0.0f, lp[4] * diff + lp[5] * spec, lit != 0);
        for (int ch = 0; ch < CHANNELS; ++ch) {
            float8 t00 = G8(tex, tb.i00 + ch), t10 = G8(tex, tb.i00 + CHANNELS + ch);
            float8 t01 = G8(tex, tb.i01 + ch), t11 = G8(tex, tb.i01 + CHANNELS + ch);
            float8 a = t00 + tb.fx * (t10 - t00), b = t01 + tb.fx * (t11 - t01);
            out[ch] = select((float8)0.0f, (lp[3] + lp[7 + ch] * direct) * (a + tb.fy * (b - a)), t >= 0);
        }
        lit = select((int8)-1, lit, t >= 0);
    } else {
        for (int ch = 0; ch < CHANNELS; ++ch) out[ch] = 0.0f;
    }
    for (int l = 0; l < n; ++l) {
        for (int ch = 0; ch < CHANNELS; ++ch) image[(o0 + l) * CHANNELS + ch] = out[ch][l];
        lit_out[o0 + l] = lit[l];
    }
}
#endif
