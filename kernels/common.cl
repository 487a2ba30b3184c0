/* Shared helpers of the facepipe kernels (prepended to shade.cl and jacobian.cl).
 * Arrays are flat float/int buffers (no float3 buffers: their 16-byte stride differs from NumPy).
 * Conventions: pixel (row i, col j) centre at (j + 0.5, i + 0.5); texture coordinates
 * s = (u, v) in [0,1], v up: texel (row r, col c) centre at ((c + 0.5)/Wt, 1 - (r + 0.5)/Ht).
 * Build options: the offsets into the constant blocks, -DLP_* (light lp), -DDLP_* (light
 * derivatives dlp) and -DSM_* (shadow frame sm), from facepipe/render/constants.py.
 *
 * The one definition of a pixel's shading: bilinear texture lookup (bilinear8, bilinear8_value,
 * bilinear8_grad), the surface point and unit normal under the pixel (surface8), the
 * self-shadow test (shadow_lit8), Phong's diffuse and specular terms (phong8) and the shaded
 * value (shaded8). shade.cl renders with them and jacobian.cl evaluates its residual column
 * and the factors of its derivatives with them, on the rasterizer's barycentrics, so the
 * residual is the rendered image minus the target bit for bit (both programs are built with
 * the same options; tests/test_render_jacobian.py checks it).
 */

/* select(a, b, m) for lane masks m (-1 / 0, from comparisons) written as ?:, which compiles
 * to an inline blend: PoCL calls its vector select() builtin out of line. */
#define SELECT(a, b, m) ((m) ? (b) : (a))

/* 8-pixel (float8 lane) helpers of the vectorized kernels (shade.cl, jacobian.cl):
 * per-lane gathers a[i.s0], ..., a[i.s7] of a float / int buffer. */
#define G8(a, i) ((float8)(a[(i).s0], a[(i).s1], a[(i).s2], a[(i).s3], a[(i).s4], a[(i).s5], a[(i).s6], a[(i).s7]))
#define GI8(a, i) ((int8)(a[(i).s0], a[(i).s1], a[(i).s2], a[(i).s3], a[(i).s4], a[(i).s5], a[(i).s6], a[(i).s7]))

/* Bilinear lookup (clamp to edge) of a (th, tw, C) texture at 8 coordinates (su, sv): element
 * offsets i00 (texel x0, y0) and i01 (row y0 + 1), fractions fx, fy, and inx, iny = 1 where
 * the lookup is not clamped in x / y (else 0; the gradient is 0 there). */
typedef struct { int8 i00, i01; float8 fx, fy, inx, iny; } Bilinear8;

inline Bilinear8 bilinear8(float8 su, float8 sv, int tw, int th, int C)
{
    Bilinear8 b;
    float8 x = su * tw - 0.5f, y = (1.0f - sv) * th - 0.5f;
    b.inx = SELECT((float8)0.0f, (float8)1.0f, x >= 0.0f & x <= tw - 1.0f);
    b.iny = SELECT((float8)0.0f, (float8)1.0f, y >= 0.0f & y <= th - 1.0f);
    x = clamp(x, 0.0f, tw - 1.0f);
    y = clamp(y, 0.0f, th - 1.0f);
    int8 x0 = min(convert_int8(floor(x)), tw - 2), y0 = min(convert_int8(floor(y)), th - 2);
    b.fx = x - convert_float8(x0);
    b.fy = y - convert_float8(y0);
    b.i00 = (y0 * tw + x0) * C;
    b.i01 = b.i00 + tw * C;
    return b;
}

/* Channel c of the bilinear value at b of texture tex (C channels). */
inline float8 bilinear8_value(__global const float *tex, Bilinear8 b, int C, int c)
{
    float8 t00 = G8(tex, b.i00 + c), t10 = G8(tex, b.i00 + C + c);
    float8 t01 = G8(tex, b.i01 + c), t11 = G8(tex, b.i01 + C + c);
    float8 a = t00 + b.fx * (t10 - t00), e = t01 + b.fx * (t11 - t01);
    return a + b.fy * (e - a);
}

/* Channel c of the bilinear value and its gradient (du, dv) = d value / d s at b. */
inline float8 bilinear8_grad(__global const float *tex, Bilinear8 b, int tw, int th, int C, int c,
                             float8 *du, float8 *dv)
{
    float8 t00 = G8(tex, b.i00 + c), t10 = G8(tex, b.i00 + C + c);
    float8 t01 = G8(tex, b.i01 + c), t11 = G8(tex, b.i01 + C + c);
    *du = b.inx * ((1.0f - b.fy) * (t10 - t00) + b.fy * (t11 - t01)) * tw;
    *dv = -b.iny * ((1.0f - b.fx) * (t01 - t00) + b.fx * (t11 - t10)) * th;
    float8 a = t00 + b.fx * (t10 - t00), e = t01 + b.fx * (t11 - t01);
    return a + b.fy * (e - a);
}

/* The surface under 8 pixels o (triangle corners v[3]), from the rasterizer's barycentrics
 * bary (H*W, 3) and the per-vertex camera points Y (N,3), normals nrm (N,3) and texture
 * coordinates uv (N,2): point P, unit normal N (inv_n = 1 / |interpolated normal|), unit
 * vector V towards the eye ((0, 0, -1) in weak perspective; inv_p = 1 / |P|), texture
 * coordinates s, N.L. (The gathers stay next to their use: gathering the 27 corner values
 * first made shade ~15 % slower.) */
typedef struct { float8 b0, b1, b2, Px, Py, Pz, Nx, Ny, Nz, inv_n, Vx, Vy, Vz, inv_p, su, sv, nl; } Surface8;

inline Surface8 surface8(__global const float *bary, int8 o, const int8 *v, __global const float *Y,
                         __global const float *nrm, __global const float *uv, int weak, __constant float *lp)
{
    Surface8 s;
    float8 b0 = G8(bary, 3 * o), b1 = G8(bary, 3 * o + 1), b2 = G8(bary, 3 * o + 2);
#define LERP8(a, n, c) (b0 * G8(a, n * v[0] + c) + b1 * G8(a, n * v[1] + c) + b2 * G8(a, n * v[2] + c))
    s.b0 = b0; s.b1 = b1; s.b2 = b2;
    s.Px = LERP8(Y, 3, 0); s.Py = LERP8(Y, 3, 1); s.Pz = LERP8(Y, 3, 2);
    float8 mx = LERP8(nrm, 3, 0), my = LERP8(nrm, 3, 1), mz = LERP8(nrm, 3, 2);
    s.inv_n = 1.0f / sqrt(mx * mx + my * my + mz * mz);
    s.Nx = mx * s.inv_n; s.Ny = my * s.inv_n; s.Nz = mz * s.inv_n;
    s.su = LERP8(uv, 2, 0); s.sv = LERP8(uv, 2, 1);
#undef LERP8
    s.Vx = 0.0f; s.Vy = 0.0f; s.Vz = -1.0f; s.inv_p = 0.0f;
    if (!weak) {
        s.inv_p = 1.0f / sqrt(s.Px * s.Px + s.Py * s.Py + s.Pz * s.Pz);
        s.Vx = -(s.Px * s.inv_p); s.Vy = -(s.Py * s.inv_p); s.Vz = -(s.Pz * s.inv_p);
    }
    s.nl = s.Nx * lp[LP_L] + s.Ny * lp[LP_L + 1] + s.Nz * lp[LP_L + 2];
    return s;
}

/* Self-shadow test of 8 camera-frame points P against the orthographic light-view depth
 * map smap (ssize x ssize) with frame sm; ndotl = N.L sets the slope bias; returns a lane
 * mask (-1 where lit, 0 where shadowed); points outside the map are lit. */
inline int8 shadow_lit8(__global const float *smap, int ssize, __constant float *sm,
                        float8 Px, float8 Py, float8 Pz, float8 ndotl)
{
    __constant float *M = sm + SM_M, *t = sm + SM_OFFSET;
    float8 plx = M[0] * Px + M[1] * Py + M[2] * Pz + t[0];
    float8 ply = M[3] * Px + M[4] * Py + M[5] * Pz + t[1];
    float8 plz = M[6] * Px + M[7] * Py + M[8] * Pz + t[2];
    int8 jj = convert_int8(floor(sm[SM_SCALE] * plx + sm[SM_CX]));
    int8 ii = convert_int8(floor(sm[SM_SCALE] * ply + sm[SM_CY]));
    int8 off = jj < 0 | ii < 0 | jj >= ssize | ii >= ssize;
    float8 c = clamp(ndotl, 0.1f, 1.0f);
    float8 slope = min(sqrt(1.0f - c * c) / c, 8.0f);
    float8 bias = sm[SM_TEXEL] * (1.5f + 2.0f * slope);
    float8 sd = G8(smap, SELECT(ii * ssize + jj, (int8)0, off));
    return off | (plz <= sd + bias);
}

/* Phong terms at a surface s with lane mask lit (-1 lit, 0 shadowed): rv = R.V with
 * R = 2 (N.L) N - L, diffuse max(N.L, 0), specular rv^shininess where N.L > 0 and rv > 0
 * (else 0; as exp2(shininess log2 rv): pow() is ~2x slower on PoCL), log2rv = log2(rv)
 * there (else 0), direct = diffuse * kd + specular * ks where lit (else 0). */
typedef struct { float8 rv, diff, spec, log2rv, direct; int8 front, shiny; } Phong8;

inline Phong8 phong8(Surface8 s, __constant float *lp, int8 lit)
{
    Phong8 f;
    float Lx = lp[LP_L], Ly = lp[LP_L + 1], Lz = lp[LP_L + 2];
    f.diff = max(s.nl, 0.0f);
    f.rv = (2.0f * s.nl * s.Nx - Lx) * s.Vx + (2.0f * s.nl * s.Ny - Ly) * s.Vy + (2.0f * s.nl * s.Nz - Lz) * s.Vz;
    f.front = s.nl > 0.0f;
    f.shiny = f.front & (f.rv > 0.0f);
    f.log2rv = SELECT((float8)0.0f, log2(f.rv), f.shiny);
    f.spec = SELECT((float8)0.0f, exp2(lp[LP_SHININESS] * f.log2rv), f.shiny);
    f.direct = SELECT((float8)0.0f, lp[LP_DIFFUSE] * f.diff + lp[LP_SPECULAR] * f.spec, lit);
    return f;
}

/* The rendered value of channel c: (ambient + colour_c * direct) * texture. */
inline float8 shaded8(__constant float *lp, int c, float8 direct, float8 T)
{
    return (lp[LP_AMBIENT] + lp[LP_COLOUR + c] * direct) * T;
}
