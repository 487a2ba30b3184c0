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

/* Phong light factor for one pixel: fills ndotl and returns per-channel light l[c]. */
inline void phong(float3 N, float3 V, __constant float *lp, int lit, int C, float *ndotl, float *l)
{
    float3 L = (float3)(lp[0], lp[1], lp[2]);
    float nl = dot3(N, L);
    float diff = max(nl, 0.0f), spec = 0.0f;
    if (nl > 0.0f) {
        float rv = dot3(2.0f * nl * N - L, V);
        if (rv > 0.0f) spec = exp2(lp[6] * log2(rv));     /* pow() is ~2x slower on PoCL */
    }
    float direct = lit ? lp[4] * diff + lp[5] * spec : 0.0f;
    for (int c = 0; c < C; ++c) l[c] = lp[3] + lp[7 + c] * direct;
    *ndotl = nl;
}

/* Full render: image (H*W*C), lit (H*W: 1 lit, 0 self-shadowed, -1 empty). Y, normals: (N,3) camera frame. */
__kernel void shade(int npx, __global const int *tri_id, __global const float *bary, __global const int *tris,
                    __global const float *Y, __global const float *nrm, __global const float *uv,
                    __global const float *tex, int tw, int th, int C, __constant float *lp, int weak,
                    __global const float *smap, int ssize, __constant float *sm, int use_shadow,
                    __global float *image, __global int *lit_out)
{
    int o = get_global_id(0);
    if (o >= npx) return;
    int t = tri_id[o];
    if (t < 0) {
        for (int c = 0; c < C; ++c) image[o * C + c] = 0.0f;
        lit_out[o] = -1;
        return;
    }
    int v0 = tris[3 * t], v1 = tris[3 * t + 1], v2 = tris[3 * t + 2];
    float3 b = load3(bary, o);
    float3 P = b.x * load3(Y, v0) + b.y * load3(Y, v1) + b.z * load3(Y, v2);
    float3 N = unit3(b.x * load3(nrm, v0) + b.y * load3(nrm, v1) + b.z * load3(nrm, v2));
    float2 s = b.x * load2(uv, v0) + b.y * load2(uv, v1) + b.z * load2(uv, v2);
    float3 V = weak ? (float3)(0.0f, 0.0f, -1.0f) : -unit3(P);
    float3 L = (float3)(lp[0], lp[1], lp[2]);
    int lit = use_shadow ? shadow_lit(smap, ssize, sm, P, dot3(N, L)) : 1;
    float T[MAXC], du[MAXC], dv[MAXC], l[MAXC], nl;
    tex_bilinear(tex, tw, th, C, s, T, du, dv);
    phong(N, V, lp, lit, C, &nl, l);
    for (int c = 0; c < C; ++c) image[o * C + c] = l[c] * T[c];
    lit_out[o] = lit;
}
